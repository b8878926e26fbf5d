"""NLP (relaxed, rounded, Bonmin) versus DP: ``phev-ocp reproduce nlp`` and ``phev-ocp bench nlp``."""
from __future__ import annotations

import json
import time
from pathlib import Path

from ..errors import project_root
from ..fileio import atomic_write_text
from ..progress import note
from ..registry import BENCH, REPRODUCE

CYCLES = ("hdudds", "manhattan", "orange_county")
MODELS = (("ext-bwd", "ext_bwd"), ("bwd", "bwd"))
# hdudds and orange_county stand still for their first ~20 steps (nothing to optimise there);
# manhattan moves from step 12, so its first steps are the short-horizon test bed.
SHORT_CYCLE = "manhattan"
#: extra problem keys of the full-cycle runs and of ``bench nlp`` (empty for the study; a test
#: sets a short ``horizon_steps``)
PROBLEM_SETS: dict = {}
# Settings per path.  Every IPOPT / Bonmin call is bounded by a wall-time limit, so a solve that
# does not converge in time is a *failed* row with IPOPT's status (Maximum_WallTime_Exceeded).
# The DP reference of the full cycles is the paper's resolution (dp_fast with --fast); short
# horizons use a fine SoC grid (dp_fine), since SoC moves by only ~1e-3 over 20 steps.  Every
# method is asked for the DP reference's own SoC(t_f), so fuel is compared at the same final SoC.
SETTINGS = {
    True: {"dp_preset": "dp_fast", "warm_dp_preset": "dp_fast", "short_dp_preset": "dp_fine",
           "ipopt_wall_s": 30.0, "rounding_attempts": 2,
           "short_horizons": (15, 20, 30), "bonmin_time_s": 45.0},
    False: {"dp_preset": "dp_paper", "warm_dp_preset": "dp_fast", "short_dp_preset": "dp_fine",
            "ipopt_wall_s": 900.0, "rounding_attempts": 2,
            "short_horizons": (15, 20, 30, 60), "bonmin_time_s": 200.0},
}


def _fuel_l(prob, grams):
    return None if grams is None else grams * 1e-3 / prob.model.params.engine.fuel_density_kg_per_l


def _row_dp(res, wall):
    return {"status": res.status, "fuel_l": res.summary.get("fuel_l"), "soc_final": res.summary.get("soc_final"),
            "wall_s": wall, "detail": res.message}


def _nlp_rows(prob_path, sets, cfg):
    """One nlp-rounded solve gives both the relaxed row (its first stage) and the rounded row."""
    from ..problem import load_problem, solve

    sets = {**sets, "solver": "nlp_rounded", "solver.warm_start": "dp", "solver.dp_preset": cfg["warm_dp_preset"],
            "solver.ipopt.max_wall_time": cfg["ipopt_wall_s"],
            "solver.max_rounding_attempts": cfg["rounding_attempts"]}
    prob = load_problem(prob_path, sets)
    t0 = time.perf_counter()
    r = solve(prob)
    wall = time.perf_counter() - t0
    rel = r.metadata.get("relaxed", {})
    fixed = r.metadata.get("fixed", {})
    relaxed = {"status": "ok" if rel.get("success") else "failed",
               "fuel_l": _fuel_l(prob, rel.get("objective_fuel_g")), "soc_final": prob.soc_final,
               "wall_s": (rel.get("build_s") or 0) + (rel.get("solver_create_s") or 0) + (rel.get("solve_s") or 0),
               "detail": f"{rel.get('return_status')}, {rel.get('iter_count')} it, warm start {rel.get('warm_start')}"
                         + (f", transients {rel['relaxed_transients']}" if prob.model.extended else "")
                         + (f" ({rel['lifted_pairs']} pairs)" if rel.get("lifted_pairs") else "")}
    rounded = {"status": r.status, "fuel_l": r.summary.get("fuel_l"), "soc_final": r.summary.get("soc_final"),
               "wall_s": wall,
               "detail": f"{(r.metadata.get('rounding') or {}).get('method', '-')} recovery "
                         f"(price: {(r.metadata.get('rounding') or {}).get('price_source', '-')}), "
                         f"fixed NLP {fixed.get('return_status')}, {fixed.get('iter_count')} it" +
                         (f"; {r.message}" if r.message else "")}
    return relaxed, rounded


def _bonmin_row(prob_path, sets, cfg):
    from ..problem import load_problem, solve

    prob = load_problem(prob_path, {**sets, "solver": "bonmin", "solver.bonmin.time_limit": cfg["bonmin_time_s"]})
    t0 = time.perf_counter()
    r = solve(prob)
    return {"status": r.status, "fuel_l": r.summary.get("fuel_l"), "soc_final": r.summary.get("soc_final"),
            "wall_s": time.perf_counter() - t0,
            "detail": r.metadata.get("return_status") or r.message}


def _pct(a, b):
    if a is None or b is None or not b:
        return ""
    return f"{100.0 * (a - b) / b:+.2f}"


def _f(x, nd=4):
    return "" if x is None else f"{x:.{nd}f}"


@REPRODUCE.register("nlp")
def reproduce_nlp(args) -> int:
    """Full-cycle table (EXT-BWD and BWD, CS mode): DP, relaxed NLP and rounded NLP; and a
    short-horizon Bonmin / rounded / DP comparison.  Writes docs/results/nlp_vs_dp.md and .csv.

    Every IPOPT and Bonmin call has a wall-time limit (see ``SETTINGS``), so the study is
    bounded; non-converged solves are rows with status ``failed`` and the solver's status."""
    from ..methods.nlp import dp_reference
    from ..problem import load_problem

    cfg = SETTINGS[bool(args.fast)]
    out = Path(args.out) if args.out else project_root() / "docs" / "results"
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    rows = []  # (section, cycle, model, horizon, soc_f, {method: row})
    for cyc in CYCLES:
        for mname, suffix in MODELS:
            path = str(project_root() / "problems" / f"{cyc}_{suffix}.yaml")
            note(f"nlp study: {cyc} {mname} (full cycle)")
            prob = load_problem(path, {"solver": "nlp_rounded", **PROBLEM_SETS})
            t0 = time.perf_counter()
            dp_res = dp_reference(prob, cfg["dp_preset"])
            dp = _row_dp(dp_res, time.perf_counter() - t0)
            socf = float(dp_res.summary["soc_final"]) if dp_res.status == "ok" else prob.soc_final
            relaxed, rounded = _nlp_rows(path, {**PROBLEM_SETS, "soc_final": socf}, cfg)
            rows.append(("full", cyc, mname, prob.inputs.n_steps, socf,
                         {"dp": dp, "relaxed": relaxed, "rounded": rounded}))
    path = str(project_root() / "problems" / f"{SHORT_CYCLE}_bwd.yaml")
    for n in cfg["short_horizons"]:
        note(f"nlp study: {SHORT_CYCLE} bwd {n} steps")
        prob = load_problem(path, {"solver": "nlp_rounded", "horizon_steps": n})
        t0 = time.perf_counter()
        dp_res = dp_reference(prob, cfg["short_dp_preset"])
        dp = _row_dp(dp_res, time.perf_counter() - t0)
        # DP's terminal penalty has a tolerance: every method is asked for DP's own SoC(t_f),
        # which DP's controls reach (so the target is reachable) and which makes fuel comparable.
        socf = float(dp_res.summary["soc_final"]) if dp_res.status == "ok" else prob.soc_final
        sets = {"horizon_steps": n, "soc_final": socf}
        relaxed, rounded = _nlp_rows(path, sets, cfg)
        bon = _bonmin_row(path, sets, cfg)
        rows.append(("short", SHORT_CYCLE, "bwd", n, socf,
                     {"dp": dp, "relaxed": relaxed, "rounded": rounded, "bonmin": bon}))
    total_min = (time.perf_counter() - t_start) / 60.0

    meths = ("dp", "relaxed", "rounded", "bonmin")
    hdr = ["section", "cycle", "model", "n_steps", "soc_final_target"]
    for mth in meths:
        hdr += [f"{mth}_status", f"{mth}_fuel_l", f"{mth}_soc_final", f"{mth}_vs_dp_pct", f"{mth}_wall_s", f"{mth}_detail"]
    lines = [",".join(hdr)]
    for sec, cyc, mdl, n, socf, r in rows:
        vals = [sec, cyc, mdl, n, socf]
        for mth in meths:
            x = r.get(mth)
            if x is None:
                vals += [""] * 6
            else:
                vals += [x["status"], x["fuel_l"], x["soc_final"], _pct(x["fuel_l"], r["dp"]["fuel_l"]) if mth != "dp" else "",
                         f"{x['wall_s']:.1f}", '"' + str(x["detail"]).replace('"', "'") + '"']
        lines.append(",".join("" if v is None else str(v) for v in vals))

    cmd = "phev-ocp reproduce nlp" + (" --fast" if args.fast else "")
    md = ["# Relaxed / rounded NLP and Bonmin vs DP", "",
          f"Generated by `{cmd}` ({total_min:.1f} min on the shared 2-core machine).  Every number below is written by "
          "that command (raw values: `nlp_vs_dp.csv`).",
          f"DP reference: preset `{cfg['dp_preset']}` (full cycles), `{cfg['short_dp_preset']}` (short horizons); every "
          "NLP / Bonmin solve is asked for the DP reference's own SoC(t_f), so fuel is compared at the same final SoC.  "
          f"NLP: `nlp_rounded` preset (costate recovery) with `warm_start: dp` (preset `{cfg['warm_dp_preset']}`), "
          f"IPOPT `max_wall_time` {cfg['ipopt_wall_s']:.0f} s per IPOPT solve, "
          f"{cfg['rounding_attempts']} rounding attempt(s).  Bonmin (B-BB) `time_limit` {cfg['bonmin_time_s']:.0f} s.",
          "'relaxed' is the NLP objective of the relaxation (gears/engine in [0,1]; for EXT-BWD the transient "
          "terms as the detail says: `dropped` or `lifted`, docs/nlp.md 'EXT-BWD's transient terms'); 'rounded' is the integer "
          "solution re-simulated through the model.  A row with status `failed` did not converge: the detail "
          "column gives the solver's return status; its fuel is that of the last iterate and is not a valid result.",
          "", "## Full cycles, CS mode (SoC 0.30 -> DP's SoC(t_f) for the target 0.30)", "",
          "| cycle | model | DP L (status, SoC_f) | relaxed L (vs DP) status | rounded L (vs DP) status, SoC_f | relaxed detail | rounded detail | wall s DP / relaxed / rounded total |",
          "|---|---|---|---|---|---|---|---|"]
    for sec, cyc, mdl, n, socf, r in rows:
        if sec != "full":
            continue
        dp, rel, rnd = r["dp"], r["relaxed"], r["rounded"]
        md.append(f"| {cyc} | {mdl} | {_f(dp['fuel_l'])} ({dp['status']}, {_f(dp['soc_final'])}) | "
                  f"{_f(rel['fuel_l'])} ({_pct(rel['fuel_l'], dp['fuel_l'])} %) **{rel['status']}** | "
                  f"{_f(rnd['fuel_l'])} ({_pct(rnd['fuel_l'], dp['fuel_l'])} %) **{rnd['status']}**, {_f(rnd['soc_final'])} | "
                  f"{rel['detail']} | {rnd['detail']} | {dp['wall_s']:.0f} / {rel['wall_s']:.0f} / {rnd['wall_s']:.0f} |")
    md += ["", f"## Short horizons: {SHORT_CYCLE}, BWD, first N steps", "",
           "SoC_f target = DP's own SoC(t_f) for the CS target 0.30 (reachable by construction; DP's terminal "
           "penalty has a tolerance).  Bonmin is time-limited; `LIMIT_EXCEEDED` means it did not prove optimality "
           "in time (its fuel, if any, is its incumbent or last iterate).",
           "", "| N | SoC_f target | DP L | relaxed L (vs DP) | rounded L (vs DP) | Bonmin L (vs DP) | statuses DP / relaxed / rounded / Bonmin | Bonmin detail | wall s rounded / Bonmin |",
           "|---|---|---|---|---|---|---|---|---|"]
    practical = None
    for sec, cyc, mdl, n, socf, r in rows:
        if sec != "short":
            continue
        dp, rel, rnd, bon = r["dp"], r["relaxed"], r["rounded"], r["bonmin"]
        if bon["status"] != "ok" and practical is None:
            practical = n
        md.append(f"| {n} | {socf:.6f} | {_f(dp['fuel_l'], 5)} | {_f(rel['fuel_l'], 5)} ({_pct(rel['fuel_l'], dp['fuel_l'])}) | "
                  f"{_f(rnd['fuel_l'], 5)} ({_pct(rnd['fuel_l'], dp['fuel_l'])}) | {_f(bon['fuel_l'], 5)} ({_pct(bon['fuel_l'], dp['fuel_l'])}) | "
                  f"{dp['status']} / {rel['status']} / {rnd['status']} / {bon['status']} | {bon['detail']} | "
                  f"{rnd['wall_s']:.0f} / {bon['wall_s']:.0f} |")
    md += ["", ("Bonmin first fails (time limit or no solution) at N = "
                f"{practical} steps with a {cfg['bonmin_time_s']:.0f} s limit." if practical is not None else
                "Bonmin finished every short horizon above within its time limit.")]
    atomic_write_text(out / "nlp_vs_dp.csv", "\n".join(lines) + "\n")
    atomic_write_text(out / "nlp_vs_dp.md", "\n".join(md) + "\n")
    return 0


@BENCH.register("nlp")
def bench_nlp(args) -> dict:
    """hdudds (BWD), full cycle: relaxed NLP warm-started from DP (dp_fast), then rounding and
    the fixed-integer re-solve.  Bounded by IPOPT's ``max_wall_time`` (120 s per IPOPT solve with
    ``--fast``, else 300 s); a solve that hits it is reported with its IPOPT status."""
    from ..problem import load_problem, solve

    wall = 120.0 if args.fast else 300.0
    sets = {"solver": "nlp_rounded", "solver.warm_start": "dp", "solver.dp_preset": "dp_fast",
            "solver.ipopt.max_wall_time": wall, "solver.max_rounding_attempts": 2}
    prob = load_problem(str(project_root() / "problems" / "hdudds_bwd.yaml"), {**sets, **PROBLEM_SETS})
    t0 = time.perf_counter()
    r = solve(prob)
    total = time.perf_counter() - t0
    rel = r.metadata.get("relaxed", {})
    fixed = r.metadata.get("fixed", {})
    dens = prob.model.params.engine.fuel_density_kg_per_l
    out = {"command": "phev-ocp bench nlp" + (" --fast" if args.fast else ""),
           "cycle": "hdudds", "model": "bwd", "n_steps": prob.inputs.n_steps, "ipopt_max_wall_time_s": wall,
           "status": r.status, "message": r.message,
           "warm_start": rel.get("warm_start"), "dp_warm_start_fuel_l": rel.get("dp_fuel_l"),
           "mode_table_plus_dp_warm_start_s": rel.get("warm_start_s"),
           "relaxed_build_s": rel.get("build_s"), "relaxed_solver_create_s": rel.get("solver_create_s"),
           "relaxed_solve_s": rel.get("solve_s"), "relaxed_iterations": rel.get("iter_count"),
           "relaxed_return_status": rel.get("return_status"),
           "relaxed_s_per_iteration": (rel["solve_s"] / rel["iter_count"]) if rel.get("iter_count") else None,
           "derivatives": rel.get("derivatives"),
           "relaxed_function_wall_s": rel.get("function_wall_s"),
           "relaxed_ipopt_internal_s": ((rel["solve_s"] - sum(rel["function_wall_s"].values()))
                                        if rel.get("function_wall_s") else None),
           "relaxed_fuel_l": (rel.get("objective_fuel_g") * 1e-3 / dens) if rel.get("objective_fuel_g") is not None else None,
           "rounding_s": r.metadata.get("rounding_s"),
           "fixed_solver_create_s": fixed.get("solver_create_s"), "fixed_solve_s": fixed.get("solve_s"),
           "fixed_iterations": fixed.get("iter_count"), "fixed_return_status": fixed.get("return_status"),
           "rounding_attempts": r.metadata.get("rounding_attempts"),
           "rounded_fuel_l": r.summary.get("fuel_l"), "rounded_soc_final": r.summary.get("soc_final"),
           "total_wall_s": total}
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        atomic_write_text(Path(args.out) / "bench_nlp.json", json.dumps(out, indent=2) + "\n")
    return out
