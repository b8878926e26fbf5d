"""``phev-ocp bench dp``: DP timing and memory at paper resolution on HD-UDDS (BWD, EXT-BWD)."""
from __future__ import annotations

import json
import os
import resource
import time
from pathlib import Path

from ..registry import BENCH

TARGETS_S = {"bwd": 3.0, "ext-bwd": 20.0}
#: extra problem keys of the timed runs (empty for the benchmark; a test sets a short ``horizon_steps``)
PROBLEM_SETS: dict = {}


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


@BENCH.register("dp")
def bench_dp(args) -> dict:
    """Wall time, time per step (tabulation and recursion separately) and peak memory.

    A short warm-up solve first loads the numba kernels and the compiled tabulation library
    (their one-off cost is reported as ``warmup_s``).  ``--fast`` uses ``dp_fast``.
    """
    from ..methods.dp import DPSolver
    from ..problem import load_problem, problems_dir
    from ..fileio import atomic_write_text

    preset = "dp_fast" if getattr(args, "fast", False) else "dp_paper"
    t0 = time.perf_counter()
    warm = load_problem(problems_dir() / "hdudds_ext_bwd.yaml", {"solver": preset, "horizon_steps": 5})
    DPSolver.from_options(warm.solver.options, warm.solver.source).solve(warm)
    warmup = time.perf_counter() - t0
    report = {"preset": preset, "cycle": "hdudds", "cpu_count": os.cpu_count(),
              "load_average_1min": os.getloadavg()[0], "warmup_s": warmup, "runs": {}}
    for model in ("bwd", "ext-bwd"):
        prob = load_problem(problems_dir() / f"hdudds_{model.replace('-', '_')}.yaml", {"solver": preset, **PROBLEM_SETS})
        solver = DPSolver.from_options(prob.solver.options, prob.solver.source)
        t = time.perf_counter()
        res = solver.solve(prob)
        wall = time.perf_counter() - t
        m, s = res.metadata, res.summary
        tab, rec = m["tabulation"], m["recursion"]
        n = prob.n_steps
        report["runs"][model] = {
            "status": res.status,
            "wall_s": wall,
            "target_s": TARGETS_S[model] if preset == "dp_paper" else None,
            "n_steps": n,
            "tabulation_s": tab["wall_s"],
            "tabulation_battery_table_s": tab["battery_table_s"],
            "tabulation_ms_per_step": 1e3 * tab["wall_s"] / n,
            "tabulation_columns": tab["columns"],
            "tabulation_us_per_column": 1e6 * (tab["wall_s"] - tab["battery_table_s"]) / max(tab["columns"], 1),
            "tabulation_backend": tab["backend"],
            "recursion_s": rec["wall_s"],
            "recursion_ms_per_step": rec["per_step_ms"],
            "recursion_threads": m.get("recursion_threads"),
            "forward_and_resim_s": m.get("forward_resim_s"),
            "other_s": wall - tab["wall_s"] - rec["wall_s"] - (m.get("forward_resim_s") or 0.0),
            "peak_rss_mb_so_far": _maxrss_mb(),
            "fuel_l": s.get("fuel_l"),
            "dp_fuel_rel_diff": s.get("dp_fuel_rel_diff"),
            "soc_final": s.get("soc_final"),
        }
    out = Path(getattr(args, "out", None) or "out/bench")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "bench_dp.json", json.dumps(report, indent=2) + "\n")
    return report
