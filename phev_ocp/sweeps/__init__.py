"""Sweeps: a grid of runs over problem keys, preset options and vehicle parameters, run on
Dask (``phev-ocp sweep``, docs/sweeps.md).

:func:`load_sweep` reads a sweep file, :func:`validate_sweep` checks every key and value,
:func:`run_sweep` runs what is not done yet and writes ``summary.csv``.
"""
from .engine import SweepOutcome, run_sweep, summary_csv
from .spec import Run, Sweep, load_sweep, run_key, validate_sweep

__all__ = ["Sweep", "Run", "SweepOutcome", "load_sweep", "validate_sweep", "run_sweep", "run_key",
           "summary_csv"]
