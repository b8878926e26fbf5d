"""``phev-ocp reproduce table3``: RB+ECMS (w/o and w/ GSD) and RB+ECMS-EXT on EXT-BWD vs DP.

For every built-in cycle (``problems/<cycle>_ext_bwd.yaml``):

1. closed-loop runs of the three strategies from the problem's initial state (SoC_R = SoC_0), of
   their A-ECMS variants (``adaptation: pi``, default parameters) and, when the preset
   ``solvers/controllers/rb-ecms-ext_hdudds.yaml`` exists (``phev-ocp calibrate ecms --cycle hdudds
   --strategy rb-ecms-ext``), of RB+ECMS-EXT with it (fitted on hdudds, cross-validated on the
   others); every row also on the BWD plant (status, bounds, saturation);
2. eq. 41 SoC-corrected fuel of each strategy (regression over SoC_R + {-0.04 .. +0.04});
3. a DP sweep over SoC_f covering the strategies' final SoCs (0.01 steps, always including the
   CS target), the DP optimum ``V_f*`` linearly interpolated at each strategy's own SoC(t_f)
   (paper sec. 6), and the excess ``V_f / V_f*(SoC(t_f)) - 1``;
4. ECMS with ``lambda(t) = dV/dSoC`` along the DP path at SoC_f = SoC_0 (``ecms-dp-lambda``).

Writes ``docs/results/table3.md``, ``table3.csv``, ``table3.json`` and ``table3_soc.png`` (SoC(t)
of every row, adaptive against proportional).  ``--fast`` uses the
``dp_fast`` preset, otherwise ``dp_paper``.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from ..registry import REPRODUCE

#: the cycles of the table (None: every built-in one) and ``--set``-style overrides of every
#: problem it loads; a test shortens the runs with them
CYCLES: tuple | None = None
PROBLEM_SETS: dict = {}

STRATEGIES = (("rb-ecms", "RB+ECMS, w/o GSD"), ("rb-ecms-gsd", "RB+ECMS, w/GSD"),
              ("rb-ecms-ext", "RB+ECMS-EXT"))
#: the adaptive variants (A-ECMS, controllers/adaptation.py), default parameters: (row key,
#: strategy, label, options)
ADAPTIVE = (("rb-ecms-pi", "rb-ecms", "RB+ECMS, w/o GSD, A-ECMS (PI)", {"adaptation": "pi"}),
            ("rb-ecms-gsd-pi", "rb-ecms-gsd", "RB+ECMS, w/GSD, A-ECMS (PI)", {"adaptation": "pi"}),
            ("rb-ecms-ext-pi", "rb-ecms-ext", "RB+ECMS-EXT, A-ECMS (PI)", {"adaptation": "pi"}),
            ("rb-ecms-ext-pi-sd", "rb-ecms-ext", "RB+ECMS-EXT, A-ECMS (PI), stop delay 3 s",
             {"adaptation": "pi", "stop_delay_s": 3.0}))
#: calibrated presets (phev-ocp calibrate ecms), when present: (row key, strategy, label, preset,
#: cycles it was fitted on); on the other cycles the row is a cross-validation (held out)
CALIBRATED = (("rb-ecms-ext-cal", "rb-ecms-ext", "RB+ECMS-EXT, A-ECMS calibrated on hdudds", "rb-ecms-ext_hdudds",
               ("hdudds",)),
              ("rb-ecms-ext-cal2", "rb-ecms-ext", "RB+ECMS-EXT, A-ECMS calibrated on hdudds+manhattan",
               "rb-ecms-ext_hdudds_manhattan", ("hdudds", "manhattan")))

# Paper Table 3 (EXT-BWD plant): V_f [L] (excess), SoC(t_f) [%], N_e, N_g (change vs w/o GSD).
PAPER_TABLE3 = {
    "DUB": [("RB+ECMS, w/o GSD", 2.11, 9.0, 28.91, 48, 696, 0.0), ("RB+ECMS, w/GSD", 2.10, 8.7, 28.93, 48, 383, -45.0),
            ("RB+ECMS-EXT", 2.04, 5.2, 28.95, 45, 371, -46.7)],
    "HDUDDS": [("RB+ECMS, w/o GSD", 2.33, 3.2, 32.99, 11, 167, 0.0), ("RB+ECMS, w/GSD", 2.34, 3.4, 33.14, 11, 88, -47.3),
               ("RB+ECMS-EXT", 2.31, 2.1, 33.12, 12, 79, -52.7)],
    "WHVC": [("RB+ECMS, w/o GSD", 4.64, 3.8, 31.35, 21, 327, 0.0), ("RB+ECMS, w/GSD", 4.63, 3.7, 31.35, 22, 187, -42.8),
             ("RB+ECMS-EXT", 4.61, 3.1, 31.38, 22, 188, -42.5)],
    "JE05": [("RB+ECMS, w/o GSD", 2.72, 4.6, 28.15, 24, 480, 0.0), ("RB+ECMS, w/GSD", 2.72, 4.6, 28.18, 24, 220, -54.2),
             ("RB+ECMS-EXT", 2.68, 3.0, 28.24, 24, 236, -50.8)],
}


def sweep_targets(soc_finals, soc_target: float, step: float = 0.01) -> list[float]:
    """SoC_f grid (multiples of ``step``) bracketing every strategy's SoC(t_f) and the target."""
    lo = min(min(soc_finals), soc_target)
    hi = max(max(soc_finals), soc_target)
    a = math.floor(lo / step + 1e-9) * step
    b = math.ceil(hi / step - 1e-9) * step
    n = int(round((b - a) / step)) + 1
    return [round(a + i * step, 6) for i in range(max(n, 2))]


def interpolate_optimum(points: list[tuple[float, float]], soc: float) -> tuple[float, bool]:
    """Linear interpolation of ``V_f*`` over achieved DP final SoCs; extrapolates linearly from
    the two nearest points outside the range (flagged)."""
    pts = sorted(points)
    s = np.array([p[0] for p in pts])
    v = np.array([p[1] for p in pts])
    if s.size == 0:
        return float("nan"), True
    if s.size == 1:
        return float(v[0]), True
    if s[0] <= soc <= s[-1]:
        return float(np.interp(soc, s, v)), False
    i = (0, 1) if soc < s[0] else (-2, -1)
    slope = (v[i[1]] - v[i[0]]) / (s[i[1]] - s[i[0]])
    return float(v[i[0]] + slope * (soc - s[i[0]])), True


@REPRODUCE.register("table3")
def reproduce_table3(args) -> int:
    from ..commands import identify
    from ..cycles import BUILTIN_CYCLES
    from ..errors import project_root
    from ..fileio import atomic_write_text
    from ..params import load_params
    from ..registry import load_plugins
    from .fig15 import identified_overrides, problem_sets

    load_plugins()
    preset = "dp_fast" if args.fast else "dp_paper"
    out = Path(args.out) if args.out else project_root() / "docs" / "results"
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    found = identify.load_or_identify(out, load_params(), quick=bool(args.fast))
    ident = problem_sets(identified_overrides(found))
    report = {"dp_preset": preset, "cycles": {},
              "identified": {"values": found["values"], "defaults": found["defaults"],
                             "n_experiments": found.get("n_experiments"), "quick": bool(found.get("quick")),
                             "cycles": {}}}
    for cyc in CYCLES or sorted(BUILTIN_CYCLES):
        report["cycles"][cyc] = _cycle_report(cyc, preset, PROBLEM_SETS, full=True)
    for cyc in CYCLES or sorted(BUILTIN_CYCLES):
        report["identified"]["cycles"][cyc] = _cycle_report(cyc, preset, {**PROBLEM_SETS, **ident}, full=False)
    report["wall_s"] = time.perf_counter() - t_start
    _plot_soc(report, out / "table3_soc.png")
    for part in (report["cycles"], report["identified"]["cycles"]):
        for c in part.values():
            for r in c["strategies"]:
                r.pop("soc_t", None)
                r.pop("time_s", None)
    atomic_write_text(out / "table3.json", json.dumps(_clean(report), indent=2) + "\n")
    atomic_write_text(out / "table3.csv", _csv(report))
    atomic_write_text(out / "table3.md", _markdown(report))
    print((out / "table3.md").read_text())
    return 0


def _cycle_report(cyc: str, preset: str, sets: dict, full: bool) -> dict:
    """Table 3 on one cycle: the closed-loop rows with eq. 41, the DP sweep over SoC_f and each
    row's excess over the DP optimum at its own SoC(t_f).  ``sets`` are the problem's ``--set``
    keys (the identified constants among them); ``full`` adds the calibrated presets, the BWD
    plant check and ECMS with the DP's lambda."""
    from ..controllers.ecms import EcmsDpLambda, dp_lambda_along_path
    from ..errors import project_root
    from ..plants.backward import BackwardPlant
    from ..problem import load_problem, make_solver
    from ..progress import note
    from ..registry import CONTROLLERS, SOLVERS
    from ..closed_loop import simulate, soc_corrected_fuel

    tag = "" if full else " (identified)"
    prob_path = project_root() / "problems" / f"{cyc}_ext_bwd.yaml"
    prob = load_problem(prob_path, {"solver": preset, **sets})
    model, inputs = prob.model, prob.inputs
    plant, start = BackwardPlant(model, inputs), model.encoder.state_of(prob.x0())
    soc_r = prob.soc_initial

    def closed_loop_row(key, name, label, opts):
        cls = CONTROLLERS.get(name)
        shared = model if cls.model_kind == model.name else None

        def make(sr, cls=cls, shared=shared, opts=opts):
            return cls(params=model.params, options={**opts, "soc_reference": sr}, model=shared)

        res = simulate(make(soc_r), plant, start, method=name, soc_target=soc_r, desc=f"{cyc} {key}{tag}")
        corr = soc_corrected_fuel(make, plant, start, soc_r, res)
        s = res.summary
        return {"strategy": key, "label": label, "status": res.status, "fuel_l": s["fuel_l"],
                "soc_final": s["soc_final"], "n_engine_on": s["n_engine_on"],
                "n_gear_shifts": s["n_gear_shifts"], "n_violating_steps": s["n_violating_steps"],
                "n_saturated_steps": s["n_saturated_steps"],
                "n_plant_saturated_steps": s.get("n_plant_saturated_steps", 0),
                "speed_deficit_kmh": s["speed_deficit_kmh"],
                "fuel_corr_l": corr["fuel_corr_l"], "delta_v_f_l": corr["fuel_corr_delta_v_f_l"],
                "step_ms_median": res.metadata["step_time_ms_median"],
                "soc_t": res.trajectory["soc"].tolist(), "time_s": res.trajectory["time_s"].tolist()}

    rows = [closed_loop_row(*v) for v in _variants(cyc, presets=False)]
    targets = sweep_targets([r["soc_final"] for r in rows], prob.soc_final)
    solver = make_solver(prob)
    penalty_solver = None
    dp_pts, dp_runs, lam_ctrls = [], [], []
    for sf in targets:
        note(f"table3: {cyc}{tag} DP ({preset}) SoC_f = {sf:.2f}")
        t0 = time.perf_counter()
        p_sf = prob.with_soc_final(sf)
        at_target = abs(sf - prob.soc_final) < 1e-9
        dres, vf, mode = None, None, prob.solver.options.get("constraints", "exclude")
        for attempt in ("preset", "penalty"):
            if attempt == "penalty":
                # eq. 39 as in the paper: violated bounds cost K_g instead of being excluded.
                # Used only when no sequence keeps every bound (EXT-BWD steps that no state
                # can serve); the closed loops violate bounds in the same steps.
                if mode == "penalty":
                    break
                if penalty_solver is None:
                    penalty_solver = SOLVERS.get(prob.solver.method).from_options(
                        {**prob.solver.options, "constraints": "penalty"}, prob.solver.source)
                slv, mode = penalty_solver, "penalty"
            else:
                slv = solver
            if at_target and full:
                dres, vf = slv.solve_with_value(p_sf)
            else:
                dres = slv.solve(p_sf)
            if "fuel_l" in dres.summary and dres.trajectory:
                break
        usable = "fuel_l" in dres.summary and bool(dres.trajectory)
        dp_runs.append({"soc_f_target": sf, "status": dres.status, "constraints": mode,
                        "fuel_l": dres.summary.get("fuel_l"), "soc_final": dres.summary.get("soc_final"),
                        "n_engine_on": dres.summary.get("n_engine_on"),
                        "n_gear_shifts": dres.summary.get("n_gear_shifts"),
                        "n_violated_bounds": len(dres.metadata.get("violated_bounds", [])),
                        "wall_s": time.perf_counter() - t0, "message": dres.message})
        if usable:
            dp_pts.append((float(dres.summary["soc_final"]), float(dres.summary["fuel_l"])))
            if at_target and vf is not None:
                lam = dp_lambda_along_path(dres, vf, model)
                for at in ("path", "state"):
                    c = EcmsDpLambda(params=model.params, options={"lambda_kg": lam.tolist(),
                                                                   "lambda_at": at}, model=model)
                    c.attach_value_function(vf, dres)
                    lam_ctrls.append((at, c))
    if full:
        # the calibrated presets last: a preset written while this study runs is still picked up
        rows += [closed_loop_row(*v) for v in _variants(cyc, presets=True)[len(rows):]]
    for r in rows:
        opt, extrap = interpolate_optimum(dp_pts, r["soc_final"])
        r["dp_fuel_at_soc_l"] = opt
        r["dp_extrapolated"] = extrap
        r["excess_pct"] = 100.0 * (r["fuel_l"] / opt - 1.0) if opt and math.isfinite(opt) else float("nan")
    base_ng = rows[0]["n_gear_shifts"]
    for r in rows:
        r["n_g_change_pct"] = 100.0 * (r["n_gear_shifts"] / base_ng - 1.0) if base_ng else float("nan")
    bwd_rows = _bwd_plant_check(cyc, soc_r) if full else []
    lam_rows = []
    for at, lam_ctrl in lam_ctrls:
        lres = simulate(lam_ctrl, plant, start, method="ecms-dp-lambda", soc_target=soc_r,
                        desc=f"{cyc} ecms-dp-lambda ({at})")
        s = lres.summary
        opt, extrap = interpolate_optimum(dp_pts, s["soc_final"])
        lam_rows.append({"strategy": f"ecms-dp-lambda-{at}",
                         "label": f"ECMS, lambda = dV/dSoC of DP ({'along DP path' if at == 'path' else 'at true SoC'})",
                         "status": lres.status, "fuel_l": s["fuel_l"], "soc_final": s["soc_final"],
                         "n_engine_on": s["n_engine_on"], "n_gear_shifts": s["n_gear_shifts"],
                         "n_violating_steps": s["n_violating_steps"], "dp_fuel_at_soc_l": opt,
                         "n_saturated_steps": s["n_saturated_steps"],
                         "n_plant_saturated_steps": s.get("n_plant_saturated_steps", 0),
                         "dp_extrapolated": extrap,
                         "excess_pct": 100.0 * (s["fuel_l"] / opt - 1.0) if math.isfinite(opt) else float("nan")})
    dp30 = next((d for d in dp_runs if abs(d["soc_f_target"] - prob.soc_final) < 1e-9), None)
    return {"strategies": rows, "dp_sweep": dp_runs, "ecms_dp_lambda": lam_rows, "bwd_plant": bwd_rows,
            "dp_at_target": dp30, "n_steps": inputs.n_steps, "n_saturated_steps": inputs.n_saturated}


def _variants(cycle: str, presets: bool = True):
    """(row key, strategy, label, options) of every closed-loop row of the table on ``cycle``: the
    paper's controllers, the adaptive ones and (``presets``) the calibrated presets present."""
    from ..controllers.presets import preset_path

    rows = [(name, name, label, {}) for name, label in STRATEGIES] + list(ADAPTIVE)
    if presets:
        for key, name, label, preset, fitted in CALIBRATED:
            if preset_path(preset).is_file():
                tag = "fitted" if cycle in fitted else "held out"
                rows.append((key, name, f"{label} [{tag}]", {"preset": preset}))
    return rows


def _bwd_plant_check(cyc: str, soc_r: float) -> list[dict]:
    """Every closed-loop row on the BWD plant too (status, bounds, saturation, SoC(t_f), fuel)."""
    from ..closed_loop import simulate
    from ..problem import load_problem
    from ..errors import project_root
    from ..plants.backward import BackwardPlant
    from ..registry import CONTROLLERS

    prob = load_problem(project_root() / "problems" / f"{cyc}_bwd.yaml", {"solver": "dp_fast", **PROBLEM_SETS})
    model = prob.model
    plant, start = BackwardPlant(model, prob.inputs), model.encoder.state_of(prob.x0())
    out = []
    for key, name, label, opts in _variants(cyc):
        cls = CONTROLLERS.get(name)
        ctrl = cls(params=model.params, options={**opts, "soc_reference": soc_r},
                   model=model if cls.model_kind == model.name else None)
        r = simulate(ctrl, plant, start, method=name, soc_target=soc_r, desc=f"{cyc} {key} (BWD plant)")
        s = r.summary
        out.append({"strategy": key, "label": label, "status": r.status, "fuel_l": s["fuel_l"],
                    "soc_final": s["soc_final"], "n_violating_steps": s["n_violating_steps"],
                    "n_saturated_steps": s["n_saturated_steps"],
                    "n_plant_saturated_steps": s.get("n_plant_saturated_steps", 0),
                    "speed_deficit_kmh": s["speed_deficit_kmh"]})
    return out


def _plot_soc(report, path: Path) -> None:
    """SoC(t) of the proportional and the adaptive controllers, one panel per cycle."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..fileio import atomic_write

    cycles = list(report["cycles"])
    fig, axes = plt.subplots(len(cycles), 1, figsize=(9, 2.8 * len(cycles)), squeeze=False)
    for ax, cyc in zip(axes[:, 0], cycles):
        rows = report["cycles"][cyc]["strategies"]
        soc_r = None
        for r in rows:
            if "soc_t" not in r:
                continue
            style = "-" if r["strategy"].endswith(("-pi", "-sd", "-cal", "-cal2")) else "--"
            ax.plot(r["time_s"], 100 * np.asarray(r["soc_t"]), style, lw=1.1, label=r["label"])
            soc_r = report.get("soc_reference", 0.30)
        if soc_r is not None:
            ax.axhspan(100 * soc_r - 1, 100 * soc_r + 1, color="0.85", zorder=0, label="SoC_R +- 1 %")
        ax.set_title(f"{cyc}: SoC(t), EXT-BWD plant (dashed: the paper's proportional SoC controller)")
        ax.set_ylabel("SoC [%]")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=7, ncol=2, loc="lower left")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)


def _clean(obj):
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, (np.floating,)):
        return _clean(float(obj))
    if isinstance(obj, (np.integer,)):
        return int(obj)
    return obj


def _csv(report) -> str:
    hdr = ("cycle,strategy,status,fuel_l,dp_fuel_at_soc_l,excess_pct,soc_final,n_engine_on,n_gear_shifts,"
           "n_g_change_pct,n_violating_steps,fuel_corr_l,ext_bwd_constants")
    lines = [hdr]
    parts = [(report["cycles"], "estimated"), (report.get("identified", {}).get("cycles", {}), "identified")]
    for cycles, constants in parts:
        for cyc, c in cycles.items():
            for r in c["strategies"] + list(c["ecms_dp_lambda"]):
                lines.append(",".join([cyc, r["strategy"]] + [str(_clean(r.get(k, ""))) for k in (
                    "status", "fuel_l", "dp_fuel_at_soc_l", "excess_pct", "soc_final", "n_engine_on",
                    "n_gear_shifts", "n_g_change_pct", "n_violating_steps", "fuel_corr_l")] + [constants]))
    return "\n".join(lines) + "\n"


def _f(x, fmt="{:.3f}"):
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)


def _markdown(report) -> str:
    L = ["# Table 3: RB+ECMS, RB+ECMS w/GSD and RB+ECMS-EXT on the EXT-BWD model vs DP", "",
         "Generated by `phev-ocp reproduce table3" + (" --fast`" if report["dp_preset"] == "dp_fast" else "`") +
         f" (DP preset `{report['dp_preset']}`, {report['wall_s'] / 60:.1f} min).  Plant: EXT-BWD, "
         "SoC(0) = SoC_R = 0.30, engine off, gear 1.  The DP optimum V_f* is linearly interpolated at "
         "each strategy's own SoC(t_f) over a DP sweep of SoC_f (0.01 steps; '*' = extrapolated).  "
         "N_g change is relative to RB+ECMS w/o GSD.  V_f,corr is eq. 41 (regression over "
         "SoC_R = 0.30 + {-0.04, -0.02, 0, 0.02, 0.04}).  'viol.' = steps outside a bound of the "
         "plant (a real failure: the Result is then 'infeasible'); 'sat.' = steps whose traction demand "
         "was cut to what the powertrain delivers (the cycle's own saturated steps, which no state serves, "
         "plus those the plant cut because the applied action could not deliver them from the plant's "
         "state, in parentheses), as DP's external inputs report theirs.  A-ECMS (PI) = the adaptive "
         "equivalence factor of docs/ecms.md with its default parameters; 'stop delay 3 s' = the same with "
         "the engine stopped only once the RB layer has asked for it for 3 s; 'calibrated on ...' = the "
         "presets `solvers/controllers/rb-ecms-ext_hdudds.yaml` and `rb-ecms-ext_hdudds_manhattan.yaml` "
         "(phev-ocp calibrate ecms), [fitted] on the cycles named, [held out] (cross-validation) on the "
         "others.  SoC(t) of every row: `table3_soc.png`.", ""]
    for cyc, c in report["cycles"].items():
        L += [f"## {cyc}", "",
              "| strategy | status | V_f [L] (excess vs DP) | V_f* at SoC(t_f) [L] | V_f,corr [L] | SoC(t_f) [%] | N_e | N_g (change) | viol. | sat. (plant) |",
              "|---|---|---|---|---|---|---|---|---|---|"]
        for r in c["strategies"] + list(c["ecms_dp_lambda"]):
            L.append(f"| {r['label']} | {r['status']} | {_f(r['fuel_l'])} ({_f(r.get('excess_pct'), '{:+.1f}')}%) | "
                     f"{_f(r.get('dp_fuel_at_soc_l'))}{'*' if r.get('dp_extrapolated') else ''} | "
                     f"{_f(r.get('fuel_corr_l'))} | {_f(100 * r['soc_final'], '{:.2f}')} | {r['n_engine_on']} | "
                     f"{r['n_gear_shifts']} ({_f(r.get('n_g_change_pct'), '{:+.1f}')}%) | {r['n_violating_steps']} | "
                     f"{r.get('n_saturated_steps', 'n/a')} ({r.get('n_plant_saturated_steps', 'n/a')}) |")
        if c.get("bwd_plant"):
            L += ["", "Same controllers on the BWD plant (no DP comparison):", "",
                  "| strategy | status | V_f [L] | SoC(t_f) [%] | viol. | sat. (plant) | speed deficit [km/h] |",
                  "|---|---|---|---|---|---|---|"]
            for r in c["bwd_plant"]:
                L.append(f"| {r['label']} | {r['status']} | {_f(r['fuel_l'])} | {_f(100 * r['soc_final'], '{:.2f}')} | "
                         f"{r['n_violating_steps']} | {r['n_saturated_steps']} ({r['n_plant_saturated_steps']}) | "
                         f"{_f(r['speed_deficit_kmh'], '{:.2f}')} |")
        L += ["", "DP sweep: " + "; ".join(
            f"SoC_f {d['soc_f_target']:.2f}: {d['status']} ({d['constraints']}) {_f(d['fuel_l'])} L, "
            f"SoC(t_f) {_f(d['soc_final'], '{:.4f}')}, N_e {d['n_engine_on']}, N_g {d['n_gear_shifts']}"
            for d in c["dp_sweep"]), ""]
    L += _identified_section(report)
    L += ["## Paper, Table 3 (EXT-BWD plant)", "",
          "| cycle | strategy | V_f [L] (excess) | SoC(t_f) [%] | N_e | N_g (change) |", "|---|---|---|---|---|---|"]
    for cyc, rows in PAPER_TABLE3.items():
        for lab, vf, ex, sf, ne, ng, ch in rows:
            L.append(f"| {cyc} | {lab} | {vf:.2f} ({ex:+.1f}%) | {sf:.2f} | {ne} | {ng} ({ch:+.1f}%) |")
    L += ["", "Only HDUDDS is common to both tables (the paper's DUB, WHVC and JE05 are not built in; our "
          "Manhattan and Orange County are not in the paper).", "", "## Discussion", ""] + _discussion(report) + [""]
    return "\n".join(L)


def _identified_section(report) -> list[str]:
    """The paper's controllers and the A-ECMS rows again, plant and DP on EXT-BWD with the
    constants ``phev-ocp identify`` extracts from FWD, beside the estimated constants' rows."""
    ident = report.get("identified")
    if not ident or not ident["cycles"]:
        return []
    src = "the quick identification" if ident.get("quick") else f"{ident.get('n_experiments', '?')} FWD experiments"
    L = ["## On the identified EXT-BWD", "",
         "The same rows (without the calibrated presets, which were fitted on the estimated constants, and "
         "without ECMS with the DP's lambda) with plant, controllers and DP on EXT-BWD with the transient "
         f"constants `phev-ocp identify` extracts from the forward model ({src}; Appendix C):", "",
         "| parameter | estimated default | identified |", "|---|---|---|"]
    L += [f"| transient.{k} | {ident['defaults'][k]:.3f} | {v:.3f} |" for k, v in ident["values"].items()]
    L += ["", "| cycle | strategy | status | V_f [L] (excess vs DP) | V_f,corr [L] | SoC(t_f) [%] | N_e | N_g (change) | "
          "viol. | estimated constants: V_f [L] (excess) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for cyc, c in ident["cycles"].items():
        est = {r["strategy"]: r for r in report["cycles"].get(cyc, {}).get("strategies", [])}
        for r in c["strategies"]:
            e = est.get(r["strategy"])
            e_txt = f"{_f(e['fuel_l'])} ({_f(e.get('excess_pct'), '{:+.1f}')}%)" if e else "n/a"
            L.append(f"| {cyc} | {r['label']} | {r['status']} | {_f(r['fuel_l'])} ({_f(r.get('excess_pct'), '{:+.1f}')}%) | "
                     f"{_f(r.get('fuel_corr_l'))} | {_f(100 * r['soc_final'], '{:.2f}')} | {r['n_engine_on']} | "
                     f"{r['n_gear_shifts']} ({_f(r.get('n_g_change_pct'), '{:+.1f}')}%) | {r['n_violating_steps']} | {e_txt} |")
    L += [""]
    for cyc, c in ident["cycles"].items():
        d, e = c.get("dp_at_target"), report["cycles"].get(cyc, {}).get("dp_at_target")
        if d and e and d.get("fuel_l") and e.get("fuel_l"):
            L.append(f"* {cyc}: DP at SoC_f = 0.30 {_f(d['fuel_l'])} L (estimated constants {_f(e['fuel_l'])} L, "
                     f"{100 * (d['fuel_l'] / e['fuel_l'] - 1):+.1f} %), N_e {d['n_engine_on']} ({e['n_engine_on']}), "
                     f"N_g {d['n_gear_shifts']} ({e['n_gear_shifts']}).")
    rows = [r for c in ident["cycles"].values() for r in c["strategies"]]
    by = {k: [r["excess_pct"] for r in rows if r["strategy"] == k] for k, _ in STRATEGIES}
    L.append(f"* Excess over DP: RB+ECMS {_rng(by['rb-ecms'])} %, w/GSD {_rng(by['rb-ecms-gsd'])} %, RB+ECMS-EXT "
             f"{_rng(by['rb-ecms-ext'])} %, RB+ECMS-EXT with A-ECMS "
             f"{_rng([r['excess_pct'] for r in rows if r['strategy'] == 'rb-ecms-ext-pi'])} %; "
             f"{sum(r['status'] == 'ok' for r in rows)} of {len(rows)} runs 'ok', "
             f"{sum(r['n_violating_steps'] for r in rows)} steps outside a plant bound.")
    return L + [""]


def _rng(vals, fmt="{:+.1f}"):
    vals = [v for v in vals if v is not None and math.isfinite(v)]
    if not vals:
        return "n/a"
    return fmt.format(min(vals)) + " ... " + fmt.format(max(vals))


def _discussion(report) -> list[str]:
    cyc = report["cycles"]
    by = {name: [c["strategies"][i] for c in cyc.values()] for i, (name, _) in enumerate(STRATEGIES)}
    gsd_ng = _rng([r["n_g_change_pct"] for r in by["rb-ecms-gsd"]])
    ext_ng = _rng([r["n_g_change_pct"] for r in by["rb-ecms-ext"]])
    ex = {k: _rng([r["excess_pct"] for r in v]) for k, v in by.items()}
    best = [min(c["strategies"], key=lambda r: r["excess_pct"] if math.isfinite(r["excess_pct"] or float("nan"))
                else 1e9)["strategy"] for c in cyc.values()]
    socs = _rng([100 * r["soc_final"] for v in by.values() for r in v], "{:.1f}")
    viol = sum(r["n_violating_steps"] for c in cyc.values() for r in c["strategies"] + c.get("bwd_plant", []))
    rows_all = [r for c in cyc.values() for r in c["strategies"] + c.get("bwd_plant", []) + c["ecms_dp_lambda"]]
    viol += sum(r["n_violating_steps"] for c in cyc.values() for r in c["ecms_dp_lambda"])
    n_ok = sum(r["status"] == "ok" for r in rows_all)
    cut = sum(r.get("n_plant_saturated_steps", 0) for r in rows_all)
    pick = {key: [next((r for r in c["strategies"] if r["strategy"] == key), None) for c in cyc.values()]
            for key in ("rb-ecms-pi", "rb-ecms-gsd-pi", "rb-ecms-ext-pi", "rb-ecms-ext-pi-sd", "rb-ecms-ext-cal",
                        "rb-ecms-ext-cal2")}
    ad = [r for k in ("rb-ecms-pi", "rb-ecms-gsd-pi", "rb-ecms-ext-pi", "rb-ecms-ext-pi-sd") for r in pick[k] if r]
    ad_socs = _rng([100 * r["soc_final"] for r in ad], "{:.2f}")
    ext_pi = _rng([r["excess_pct"] for r in pick["rb-ecms-ext-pi"] if r])
    cal = {c: r for c, r in zip(cyc, pick["rb-ecms-ext-cal"]) if r}
    def per_cycle(rows):
        return ", ".join(f"{c} {_f(r['excess_pct'], '{:+.1f}')} % at SoC(t_f) {_f(100 * r['soc_final'], '{:.2f}')} %"
                         for c, r in rows.items())

    cal_txt = "; calibrated on hdudds: " + per_cycle(cal) if cal else ""
    sd = {c: r for c, r in zip(cyc, pick["rb-ecms-ext-pi-sd"]) if r}
    if sd:
        cal_txt += "; with a 3 s stop delay (the engine stops once the RB layer has asked for it for 3 s): " + per_cycle(sd)
    cal2 = {c: r for c, r in zip(cyc, pick["rb-ecms-ext-cal2"]) if r}
    if cal2:
        cal_txt += ("; calibrated on hdudds and manhattan together (`phev-ocp calibrate ecms --cycle hdudds,manhattan --holdout orange_county`, orange_county held out): " + per_cycle(cal2))
    return [
        f"* **Feasibility**: {n_ok} of {len(rows_all)} closed-loop runs (EXT-BWD and BWD plants) end 'ok'; "
        f"{viol} steps outside a plant bound.  Controllers apply only actions that meet every bound of the "
        "plant's model from the plant's state (RB+ECMS, which plans on BWD, checks its pick on the "
        "plant's model), hold a gear or keep/start the engine before a surge in the preview that electric "
        "drive cannot serve, and where no candidate delivers the demand the plant cuts the traction torque "
        f"to what it delivers ({cut} such steps in all runs), recorded with the speed lag.",
        f"* **Adaptation** (A-ECMS, PI on the SoC error, default parameters): SoC(t_f) {ad_socs} % "
        f"(SoC_R 30 %); RB+ECMS-EXT with it {ext_pi} % above DP{cal_txt}.",
        f"* **GSD** changes N_g by {gsd_ng} % (paper: -43 ... -54 %): reproduced.",
        f"* **RB+ECMS-EXT** changes N_g by only {ext_ng} % (paper: -43 ... -53 %, i.e. comparable to "
        "GSD): *not* reproduced.  Most steps are electric (engine off), where the only shift cost "
        "EXT-BWD knows is the synchroniser / M/G inertia energy (eqs 26-28): 1-5 kJ per shift, "
        "i.e. 1-5 kW in a 1 s step, small against the eq. 9 differences between neighbouring "
        "gears.  With the engine on, r_c (eq. 16) removes engine torque but the model also "
        "evaluates the fuel map at the delivered torque, so the lost torque burns no fuel and "
        "the M/G replaces it from the battery at the A_ek price: eq. 8 sees only the conversion "
        "losses, not a lost engine output.  Our r_c values are estimated dead-time fractions "
        "(the paper identifies them on its FWD model).  GSD's r_0 = 0.6 on the other hand "
        "discounts 40 % of a kept gear's whole cost, a far stronger hold.",
        f"* **Excess over DP**: RB+ECMS {ex['rb-ecms']} %, w/GSD {ex['rb-ecms-gsd']} %, "
        f"RB+ECMS-EXT {ex['rb-ecms-ext']} % (paper +2 ... +9 %).  Smallest excess per cycle: "
        f"{', '.join(f'{c}: {b}' for c, b in zip(cyc, best))} (paper: RB+ECMS-EXT everywhere).  "
        "GSD raises V_f on every cycle (paper: neutral); holding a gear in electric drive keeps the "
        "M/G at a worse efficiency point in every held step.  Where GSD's excess is lower than "
        "without it, that comes from its higher SoC(t_f) meeting a steeper part of the DP curve.",
        f"* **Final SoC** {socs} % (paper 28-33 %).  The SoC controller is proportional only; "
        "with A_ek = 195 g/kWh, about the engine's best BSFC, ECMS prices battery energy low, so "
        "it drives electrically whenever the RB layer lets it, and the SoC settles 2-5 % below "
        "SoC_R.  The comparison with DP is made at each strategy's own SoC(t_f), as in the paper, "
        "so this shifts V_f but not the excess.  Parameters were not tuned.",
        "* **Saturated steps**: where a torque surge follows an electric-drive step, an engine start "
        "or shift on EXT-BWD cuts the engine torque by r_c, and from that previous state no candidate "
        "satisfies the M/G torque and battery current limits.  The preview check removes most of them "
        "(it holds the gear the start needs, or starts early); the rest are the cycle's own saturated "
        "steps, which only the best state serves, and the plant delivers what it can there.",
        ("* **DP resolution**: `--fast` uses `dp_fast` (81 SoC x 30 torque levels); a strategy "
         "within about 1-2 % of it is within the coarse DP's own error; the default `dp_paper` "
         "(200 x 200, sec. 5.1) is the reference." if report["dp_preset"] == "dp_fast" else
         "* **DP resolution**: `dp_paper` (200 SoC x 200 torque levels, sec. 5.1).  `--fast` "
         "(`dp_fast`) finds optima 1-4 % higher, so excesses against it are correspondingly "
         "smaller."),
        "* **ECMS with the DP equivalence factor** (no RB layer, engine status free): with "
        "lambda_k taken along the DP path (open loop) the SoC drifts far below the DP's (an ECMS "
        "is neutrally stable in SoC, so a small lambda error accumulates), its final SoC lies "
        "outside the DP sweep and the excess is an extrapolation; evaluated at the true SoC "
        "(feedback through the convexity of V) it ends nearer its target, "
        f"{_rng([r['excess_pct'] for c in cyc.values() for r in c['ecms_dp_lambda'] if r['strategy'].endswith('state')])} % "
        "above DP.  That gap is the instantaneous structure itself: on EXT-BWD an engine start or a "
        "shift is paid in one step and pays back in later ones, which a scalar lambda cannot express "
        "(V also depends on the previous engine status and gear).  DP's path uses the whole SoC "
        "window and carries no reserve, so near SoC_min lambda_k is raised (x(1 + 6 d), d rising from 0 "
        "to 1 over the 5 % above SoC_min) and discharging into the last 1 % is refused where a "
        "candidate that does not discharge meets the bounds; it also has the RB controllers' "
        "preview check for surges.  Status: "
        + ", ".join(f"{c} {r['strategy'].rsplit('-', 1)[1]} {r['status']} ({r['n_violating_steps']} viol.)"
                    for c, v in cyc.items() for r in v["ecms_dp_lambda"]) + ".",
    ] + _dp_notes(report)


def _dp_notes(report) -> list[str]:
    bad = [(c, d) for c, v in report["cycles"].items() for d in v["dp_sweep"] if d["status"] != "ok"]
    if not bad:
        return []
    cycles = sorted({c for c, _ in bad})
    return [f"* **DP status**: the DP sweep of {', '.join(cycles)} returned status 'infeasible' "
            f"({len(bad)} runs; e.g. '{bad[0][1]['message']}'): its re-simulated path violates "
            "bounds in those steps (as the strategies' do), so V_f* on that cycle is the optimum of "
            "the penalised problem, not of a fully feasible one."]
