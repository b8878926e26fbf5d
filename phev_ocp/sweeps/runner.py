"""What a worker does with one run: load, solve held to its thread budget, write the Result.

The worker keeps the models it built (:data:`_MODELS`): a model carries its compiled DP
tabulation and NLP derivatives (``Model.memo``), so the runs of a sweep that share a model
(same model, parameters and step) on one worker build and load them once, not once per run.
The compiled libraries themselves are cached on disk (:mod:`phev_ocp.codegen`): one compile
per machine.
"""
from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Mapping

#: Environment that holds OpenMP, numba and BLAS to one thread.  Set before a worker process
#: starts (the libraries read it when they load).
THREAD_ENV = {
    "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1", "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1",
}
#: Result summary fields copied into a summary row (``soc_final_reached``: the Result's
#: ``soc_final``, the SoC at t_f, apart from the target ``soc_final`` a sweep may vary).
RESULT_FIELDS = ("fuel_l", "fuel_kg", "soc_final_reached", "n_engine_on", "n_gear_shifts", "n_steps",
                 "n_saturated_steps", "distance_km", "wall_s", "cpu_s")
_SUMMARY_NAME = {"soc_final_reached": "soc_final"}
#: base problem path -> the models_cache of :func:`phev_ocp.problem.build_problem`
_MODELS: dict[str, dict] = {}
#: models this process built, and runs it did (reported with each row)
_STATS = {"runs": 0, "models_built": 0}
_MAX_MODELS = 32


def _held(problem, threads: int):
    """The problem with its method's ``threads`` option set to ``threads`` when the method has
    one and the sweep did not set it; the method's own validation says whether it has one."""
    from ..errors import InputError
    from ..problem import make_solver

    if not threads or "threads" in problem.solver.options:
        return make_solver(problem)
    held = replace(problem, solver=replace(problem.solver, options={**problem.solver.options,
                                                                    "threads": int(threads)}))
    try:
        return make_solver(held)
    except InputError:  # no such option: the environment (THREAD_ENV) is what holds it
        return make_solver(problem)


def row_from_result(d: Mapping[str, Any]) -> dict:
    """The result columns of a summary row from a ``result.json`` mapping."""
    row = {"status": d.get("status"), **{f: d.get(_SUMMARY_NAME.get(f, f)) for f in RESULT_FIELDS}}
    row["error"] = "" if d.get("status") == "ok" else (d.get("message") or "")
    return row


def run_task(task: Mapping[str, Any]) -> dict:
    """Solve one run and write its Result to ``task["dir"]`` (assembled aside, then renamed).

    ``task``: ``problem`` (the base problem path), ``sets`` (its ``--set`` overrides), ``dir``,
    ``key``, ``values`` (the axis values), ``plots``, ``threads`` (0: no limit).  Returns the
    summary row; bad input or an exception of the solver comes back as a row with status
    ``error``, and no Result is written (a rerun tries the run again).
    """
    from ..errors import InputError
    from ..problem import load_problem
    from ..progress import set_quiet

    # the thread limits of THREAD_ENV are set in a worker's environment before it starts (engine.py,
    # bench_sweep.py); changing os.environ here, in a process whose numba threads may already run,
    # would make numba refuse its next compilation
    set_quiet(True)
    t0, c0 = time.perf_counter(), time.process_time()
    host = {"pid": os.getpid()}
    models = _MODELS.setdefault(str(task["problem"]), {})
    if len(models) > _MAX_MODELS:
        models.clear()
    n_models = len(models)
    try:
        problem = load_problem(task["problem"], dict(task["sets"]), models_cache=models, sets_label="sweep")
        _STATS["models_built"] += len(models) - n_models
        solver = _held(problem, int(task.get("threads") or 0))
        t1 = time.perf_counter()
        res = solver.solve(problem)
        res.summary.setdefault("wall_s", time.perf_counter() - t1)
        res.metadata["sweep"] = {"run": task["key"], "values": dict(task["values"]),
                                 "sets": dict(task["sets"]), "problem": str(task["problem"])}
        res.summary.setdefault("cpu_s", time.process_time() - c0)
        res.write(Path(task["dir"]), plots=bool(task.get("plots")))
        row = row_from_result(res.to_json_dict())
    except InputError as exc:
        row = {"status": "error", "error": str(exc)}
    except Exception as exc:  # noqa: BLE001 - a crashing run is recorded, the sweep goes on
        row = {"status": "error", "error": f"{type(exc).__name__}: {exc}"}
    _STATS["runs"] += 1
    row.setdefault("wall_s", time.perf_counter() - t0)
    row.setdefault("cpu_s", time.process_time() - c0)
    row["worker"] = {**host, **_STATS, "run_s": time.perf_counter() - t0}
    return row
