"""Optimal-control transcriptions of the planning models: the horizon OCP (:mod:`.horizon`) and
its compiled stage derivatives (:mod:`.derivatives`)."""
from .horizon import HorizonOCP, HorizonSolution, Terminal, horizon_ocp

__all__ = ["HorizonOCP", "HorizonSolution", "Terminal", "horizon_ocp"]
