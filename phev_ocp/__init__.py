"""phev-ocp: optimal energy management of hybrid vehicles, built on CasADi.

The first vehicle is the P2 parallel plug-in hybrid city bus of Soldo, Cvok & Deur,
Energies 2022, 15, 8152.  Models are written once as CasADi Functions
(:mod:`phev_ocp.models`) and every consumer (DP, NLP, ECMS, MPC) calls them.

The Python API (:mod:`phev_ocp.api`) is the same contract as the ``phev-ocp`` command line:
``solve``, ``simulate``, ``build_model``, ``load_problem``; bad input raises :class:`InputError`.
"""
from .errors import InputError

__version__ = "0.1.0"
__all__ = ["solve", "simulate", "build_model", "load_problem", "Result", "InputError", "__version__"]

_LAZY = {"solve": "api", "simulate": "api", "build_model": "api", "load_problem": "api", "Result": "results"}


def __getattr__(name):
    # the API pulls in CasADi; importing the package (and the CLI's --help) stays fast
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
