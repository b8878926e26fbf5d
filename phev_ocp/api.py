"""The Python face of phev-ocp: the same contract as the command line.

>>> import phev_ocp
>>> r = phev_ocp.solve("hdudds_ext_bwd", solver="dp_fast", horizon_steps=120, quiet=True)
>>> r.status, r.summary["n_steps"]
('ok', 120)

Every function raises :class:`phev_ocp.InputError` on bad input, with the same one-line message
the CLI prints (and exits 2 with); solver failures come back as a :class:`~phev_ocp.results.Result`
whose ``status`` is ``infeasible`` or ``failed``.  ``docs/python.md`` walks through it.
"""
from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Any, Mapping

from .errors import InputError
from .progress import is_quiet, set_quiet


@contextmanager
def _quiet(quiet: bool | None):
    if quiet is None:
        yield
        return
    before = is_quiet()
    set_quiet(quiet)
    try:
        yield
    finally:
        set_quiet(before)


def build_model(name: str = "ext-bwd", params=None, time_step_s: float = 1.0):
    """Build a model's CasADi Functions (:func:`phev_ocp.models.build_model`).

    Parameters
    ----------
    name : {"bwd", "ext-bwd"}
    params : VehicleParamSet or str or Path, optional
        A parameter set, or a vehicle YAML path; default: the built-in bus.
    time_step_s : float
        The step length T_d the model is discretised with.

    Returns
    -------
    Model
        ``model.step(x, u, v, p)`` with named outputs; ``model.encoder`` packs ``x`` and ``u``.
    """
    from .models import build_model as _build
    from .params import VehicleParamSet, load_params

    if params is not None and not isinstance(params, VehicleParamSet):
        params = load_params(params)
    return _build(name, params, time_step_s)


def load_problem(problem, sets: Mapping[str, Any] | None = None, **overrides):
    """A :class:`~phev_ocp.problem.Problem` from a name (``problems/NAME.yaml``), a YAML path, a
    mapping with the keys of a problem YAML, or a Problem (returned as it is when nothing is
    overridden).

    ``overrides`` are problem keys (``solver="dp_fast"``, ``soc_final=0.28``,
    ``horizon_steps=100`` ...); ``solver_options={...}`` and ``param_overrides={...}`` set
    preset options and vehicle parameters; ``sets`` takes the CLI's dotted ``--set`` keys
    (``{"solver.soc_levels": 101}``).
    """
    from .problem import Problem, build_problem
    from .problem import load_problem as _load

    merged: dict[str, Any] = dict(sets or {})
    for key, value in overrides.items():
        if key == "solver_options":
            if not isinstance(value, Mapping):
                raise InputError("solve()", "solver_options", value, "a mapping of preset options")
            merged.update({f"solver.{k}": v for k, v in value.items()})
        elif key == "param_overrides":
            if not isinstance(value, Mapping):
                raise InputError("solve()", "param_overrides", value, "a mapping group.key: value")
            merged.update({f"param_overrides.{k}": v for k, v in value.items()})
        else:
            merged[key] = value
    if isinstance(problem, Problem):
        if merged:
            raise InputError("solve()", "overrides", sorted(merged), "none with a built Problem "
                             "(pass its name or path to override keys)")
        return problem
    if isinstance(problem, Mapping):
        data = dict(problem)
        plain = {k: v for k, v in merged.items() if "." not in k}
        data.update(plain)
        for k, v in merged.items():
            if k.startswith("param_overrides."):
                base = data.get("param_overrides") or {}
                if not isinstance(base, Mapping):
                    raise InputError("<problem mapping>", "param_overrides", base, "a mapping group.key: value")
                data["param_overrides"] = {**base, k.split(".", 1)[1]: v}
        prob = build_problem(data, "<problem mapping>")
        solver_sets = {k.split(".", 1)[1]: v for k, v in merged.items() if k.startswith("solver.")}
        if solver_sets:
            from dataclasses import replace

            prob = replace(prob, solver=prob.solver.with_options(solver_sets))
        return prob
    if not isinstance(problem, (str, Path)):
        raise InputError("solve()", "problem", problem, "a problem name, a YAML path, a mapping or a Problem")
    # an error names a keyword argument as such, a CLI-style key as --set
    labels = {k: ("--set" if k in (sets or {}) else "keyword") for k in merged}
    return _load(problem, merged, sets_label=labels)


def solve(problem, sets: Mapping[str, Any] | None = None, *, quiet: bool | None = None, **overrides):
    """Solve a problem with its solver preset's method.

    Parameters
    ----------
    problem : str, Path, Mapping or Problem
        See :func:`load_problem`; e.g. ``"hdudds_ext_bwd"`` or ``"problems/default.yaml"``.
    sets : mapping, optional
        CLI-style dotted overrides (``{"solver.soc_levels": 101}``).
    quiet : bool, optional
        Silence the progress output on stderr for this call.
    **overrides
        Problem keys, ``solver_options`` and ``param_overrides`` (see :func:`load_problem`).

    Returns
    -------
    Result
        ``status`` ``ok``, ``infeasible`` or ``failed``; never raises on a solver failure.

    Raises
    ------
    InputError
        A bad problem, preset, override or cycle.
    """
    import time

    from .problem import solve as _solve

    with _quiet(quiet):
        prob = load_problem(problem, sets, **overrides)
        t0 = time.perf_counter()
        res = _solve(prob)
        res.summary.setdefault("wall_s", time.perf_counter() - t0)
    return res


def simulate(strategy: str, plant: str = "ext-bwd", cycle: str = "hdudds", *, soc_initial: float = 0.30,
             quiet: bool | None = None, **options):
    """Run a controller in closed loop on a plant.

    Parameters
    ----------
    strategy : str
        A registered controller (``rb-ecms``, ``rb-ecms-gsd``, ``rb-ecms-ext``, ``ecms-dp-lambda``).
    plant : {"bwd", "ext-bwd"}
        The backward plant's model.
    cycle : str
        A built-in cycle name or a CSV path.
    soc_initial : float
        Initial SoC.
    quiet : bool, optional
        Silence progress output on stderr.
    **options
        The keys of ``phev-ocp simulate --set`` (controller options, ``fuel_correction``,
        ``params.GROUP.KEY``, ``p.NAME`` ...).  The eq. 41 correction is off unless
        ``fuel_correction=True``.

    Returns
    -------
    Result
    """
    from .closed_loop import simulate_strategy

    with _quiet(quiet):
        return simulate_strategy(strategy, plant, cycle, soc_initial, {"fuel_correction": False, **options},
                                 source="simulate()")
