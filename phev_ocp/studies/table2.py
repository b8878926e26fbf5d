"""``phev-ocp reproduce table2``: BWD vs EXT-BWD DP on every built-in cycle (paper Table 2).

EXT-BWD is solved twice: with the parameter set's estimated transient constants and with those
``phev-ocp identify`` extracts from the forward model (Appendix C; ``OUT/identify.json`` when it
matches the parameters and code, else a new identification), which is how the paper builds it."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..registry import REPRODUCE

#: The paper's Table 2 (CS mode, SoC_i = SoC_f = 30 %): V_f [L], SoC(t_f) [%], N_e, N_g.
PAPER_TABLE2 = {
    "DUB": {"bwd": (1.80, 29.75, 64, 967), "ext-bwd": (1.96, 29.76, 28, 555)},
    "HDUDDS": {"bwd": (2.02, 29.74, 25, 168), "ext-bwd": (2.12, 29.89, 13, 92)},
    "WHVC": {"bwd": (4.22, 29.85, 51, 365), "ext-bwd": (4.40, 29.69, 26, 190)},
    "JE05": {"bwd": (2.54, 29.80, 54, 466), "ext-bwd": (2.66, 29.61, 22, 224)},
}
CYCLES = ("hdudds", "manhattan", "orange_county")
MODELS = ("bwd", "ext-bwd")
#: run key -> (model, uses the identified EXT-BWD constants, label)
RUNS = {"bwd": ("bwd", False, "BWD"), "ext-bwd": ("ext-bwd", False, "EXT-BWD"),
        "ext-bwd-id": ("ext-bwd", True, "EXT-BWD (identified)")}
#: extra problem keys of every run (empty for the study; a test sets a short ``horizon_steps``)
PROBLEM_SETS: dict = {}


def _pct(a, b):
    return 100.0 * (a - b) / b if b else float("nan")


@REPRODUCE.register("table2")
def reproduce_table2(args) -> int:
    """Run BWD and EXT-BWD DP (CS 0.30 -> 0.30) on every built-in cycle and write
    ``table2.md`` and ``table2.csv`` (default folder ``docs/results``), EXT-BWD with the estimated
    and with the identified transient constants.  ``--fast`` uses ``dp_fast`` and the quick
    identification."""
    from ..commands import identify
    from ..errors import project_root
    from ..params import load_params
    from ..problem import load_problem, problems_dir, solve
    from ..progress import note
    from ..fileio import atomic_write_text
    from .fig15 import identified_overrides, problem_sets

    fast = bool(getattr(args, "fast", False))
    preset = "dp_fast" if fast else "dp_paper"
    out = Path(getattr(args, "out", None) or project_root() / "docs" / "results")
    out.mkdir(parents=True, exist_ok=True)
    found = identify.load_or_identify(out, load_params(), quick=fast)
    ident = problem_sets(identified_overrides(found))
    rows = []
    for cyc in CYCLES:
        for model, (model_name, use_id, _) in RUNS.items():
            sets = {"solver": preset, **PROBLEM_SETS, **(ident if use_id else {})}
            prob = load_problem(problems_dir() / f"{cyc}_{model_name.replace('-', '_')}.yaml", sets)
            t0 = time.perf_counter()
            res = solve(prob)
            wall = time.perf_counter() - t0
            s, m = res.summary, res.metadata
            v = prob.inputs.v
            dt = prob.model.dt_s
            wheel_kwh = float(np.sum(np.maximum(v[0] * v[1], 0.0)) * dt / 3.6e6)
            tr = res.trajectory
            dyn_kwh = float(np.sum(tr["p_dyn_loss_kw"]) * dt / 3600.0) if "p_dyn_loss_kw" in tr else None
            shifts_off = None
            if "gear" in tr:
                gear, en = np.asarray(tr["gear"]), np.rint(np.asarray(tr["engine_on"]))
                sh = np.flatnonzero(gear[1:] != gear[:-1]) + 1
                shifts_off = int(np.sum((en[sh] == 0) & (en[sh - 1] == 0)))
            rows.append({"wheel_traction_kwh": wheel_kwh, "transient_loss_kwh": dyn_kwh,
                         "n_shifts_engine_off": shifts_off,"cycle": cyc, "model": model, "status": res.status, "fuel_l": s.get("fuel_l"),
                         "soc_final_pct": 100 * s["soc_final"] if "soc_final" in s else None,
                         "n_engine_on": s.get("n_engine_on"), "n_gear_shifts": s.get("n_gear_shifts"),
                         "distance_km": s.get("distance_km"), "relaxed_steps": m.get("relaxed_steps", []),
                         "dp_fuel_rel_diff": s.get("dp_fuel_rel_diff"), "wall_s": wall,
                         "message": res.message})
            note(f"table2: {cyc} {model}: {res.status} fuel {s.get('fuel_l')} L ({wall:.1f} s)")

    hdr = "cycle,model,status,fuel_l,soc_final_pct,n_engine_on,n_gear_shifts,distance_km,relaxed_steps,dp_fuel_rel_diff,wall_s"
    lines = [hdr]
    for r in rows:
        lines.append(",".join(str(x) for x in (
            r["cycle"], r["model"], r["status"], _f(r["fuel_l"], 4), _f(r["soc_final_pct"], 3), r["n_engine_on"],
            r["n_gear_shifts"], _f(r["distance_km"], 3), " ".join(map(str, r["relaxed_steps"])),
            _f(r["dp_fuel_rel_diff"], 6), _f(r["wall_s"], 1))))
    atomic_write_text(out / "table2.csv", "\n".join(lines) + "\n")
    atomic_write_text(out / "table2.md", _markdown(rows, preset, found))
    print(f"wrote {out / 'table2.md'} and {out / 'table2.csv'}")
    return 0


def _f(x, n):
    return "" if x is None else f"{x:.{n}f}"


def _markdown(rows, preset, found) -> str:
    by = {(r["cycle"], r["model"]): r for r in rows}
    L = ["# Table 2: DP-optimal fuel, BWD vs EXT-BWD (CS mode, SoC 0.30 -> 0.30)", "",
         f"Generated by `phev-ocp reproduce table2{' --fast' if preset == 'dp_fast' else ''}` "
         f"(solver preset `{preset}`).  Fuel is the re-simulation of the DP's control sequence through "
         "the model; percentages are EXT-BWD relative to BWD on the same cycle, as in the paper.  "
         "EXT-BWD: the parameter set's estimated transient constants; EXT-BWD (identified): those "
         "`phev-ocp identify` extracts from the forward model (below; "
         + ("the quick identification" if found.get("quick") else
            f"{found.get('n_experiments', '?')} FWD experiments") + ").", "",
         "## Ours", "",
         "| Cycle | Model | status | V_f [L] | SoC(t_f) [%] | N_e [-] | N_g [-] |",
         "|---|---|---|---|---|---|---|"]
    for cyc in CYCLES:
        b = by[(cyc, "bwd")]
        for model, (_, _, label) in RUNS.items():
            r = by[(cyc, model)]
            if r["fuel_l"] is None:
                L.append(f"| {cyc} | {label} | {r['status']} | - | - | - | - |")
                continue
            rel = model != "bwd" and b["fuel_l"] is not None

            def cell(key, fmt):
                v = r[key]
                txt = format(v, fmt)
                if rel and b[key]:
                    txt += f" ({_pct(v, b[key]):+.1f} %)"
                return txt
            flag = " *" if r["relaxed_steps"] else ""
            L.append(f"| {cyc} | {label} | {r['status']}{flag} | {cell('fuel_l', '.3f')} | "
                     f"{r['soc_final_pct']:.2f} | {cell('n_engine_on', 'd')} | {cell('n_gear_shifts', 'd')} |")
    L += ["", "## The identified constants (`phev-ocp identify`)", "",
          "| parameter | estimated default | identified |", "|---|---|---|"]
    for k, v in found["values"].items():
        L.append(f"| transient.{k} | {found['defaults'][k]:.3f} | {v:.3f} |")
    L += ["", "With them, against the estimated constants: " + "; ".join(
        f"{cyc} V_f {_pct(e['fuel_l'], d['fuel_l']):+.1f} %, N_e {d['n_engine_on']} -> {e['n_engine_on']}, "
        f"N_g {d['n_gear_shifts']} -> {e['n_gear_shifts']}"
        for cyc in CYCLES for d, e in [(by[(cyc, "ext-bwd")], by[(cyc, "ext-bwd-id")])]
        if d["fuel_l"] is not None and e["fuel_l"] is not None) + "."]
    L += ["", "## Paper (Soldo et al. 2022, Table 2)", "",
          "| Cycle | Model | V_f [L] | SoC(t_f) [%] | N_e [-] | N_g [-] |", "|---|---|---|---|---|---|"]
    for cyc, d in PAPER_TABLE2.items():
        b = d["bwd"]
        for model in MODELS:
            v = d[model]
            if model == "bwd":
                L.append(f"| {cyc} | BWD | {v[0]:.2f} | {v[1]:.2f} | {v[2]} | {v[3]} |")
            else:
                L.append(f"| {cyc} | EXT-BWD | {v[0]:.2f} ({_pct(v[0], b[0]):+.1f} %) | {v[1]:.2f} | "
                         f"{v[2]} ({_pct(v[2], b[2]):+.1f} %) | {v[3]} ({_pct(v[3], b[3]):+.1f} %) |")
    # the comparison, in numbers
    L += ["", "## Pattern", ""]
    for cyc in CYCLES:
        b, e = by[(cyc, "bwd")], by[(cyc, "ext-bwd")]
        if b["fuel_l"] is None or e["fuel_l"] is None:
            continue
        i = by[(cyc, "ext-bwd-id")]
        with_id = ("" if i["fuel_l"] is None else
                   f"; identified: {_pct(i['fuel_l'], b['fuel_l']):+.1f} %, {_pct(i['n_engine_on'], b['n_engine_on']):+.0f} %, "
                   f"{_pct(i['n_gear_shifts'], b['n_gear_shifts']):+.0f} %")
        L.append(f"* **{cyc}**: EXT-BWD fuel {_pct(e['fuel_l'], b['fuel_l']):+.1f} %, engine starts "
                 f"{_pct(e['n_engine_on'], b['n_engine_on']):+.0f} %, gear shifts "
                 f"{_pct(e['n_gear_shifts'], b['n_gear_shifts']):+.0f} %{with_id} "
                 f"(paper: +4.3 ... +8.9 % fuel, about -50 % starts and shifts).")
    L += ["", "Where the extra fuel of EXT-BWD goes (from the model's own outputs along each optimum):", "",
          "| Cycle | traction energy at the wheels, BWD inputs [kWh] | EXT-BWD inputs [kWh] | "
          "transient loss (eq. 18) along the EXT-BWD optimum [kWh] | the same, identified constants [kWh] |",
          "|---|---|---|---|---|"]

    def kwh(x):
        return "-" if x is None else format(x, ".3f")
    for cyc in CYCLES:
        b, e = by[(cyc, "bwd")], by[(cyc, "ext-bwd")]
        L.append(f"| {cyc} | {b['wheel_traction_kwh']:.3f} | {e['wheel_traction_kwh']:.3f} "
                 f"({_pct(e['wheel_traction_kwh'], b['wheel_traction_kwh']):+.1f} %) | "
                 f"{kwh(e['transient_loss_kwh'])} | {kwh(by[(cyc, 'ext-bwd-id')]['transient_loss_kwh'])} |")
    L += ["", "EXT-BWD's cycle demand includes the rotating-mass term m_add of eq. 30, so it asks for "
          "more traction energy than BWD on the same cycle; on top come the slip, synchronizer and "
          "engine-on losses of eq. 18 and the engine's own inertia while connected (not in the table), "
          "and the torque reduction r_c during starts and m-shifts."]
    relaxed = [(r["cycle"], r["model"], r["relaxed_steps"]) for r in rows if r["relaxed_steps"]]
    L += ["", "## Why the numbers differ from the paper", "",
          "* **Cycles.** Only HD-UDDS is common; the paper's DUB, WHVC and JE05 are not built in.  Manhattan "
          "and Orange County are slow, stop-and-go bus cycles, so their absolute fuel is not comparable "
          "with any paper row; only the BWD -> EXT-BWD pattern is.",
          "* **Maps and parameters.** Our fuel, M/G and battery maps are public stand-ins scaled to the "
          "paper's bus (phev_ocp/data/SOURCES.md), not the authors' measured maps; no parameter was tuned to "
          "match Table 2.  A higher BSFC or M/G loss shifts every row, which is why the HD-UDDS BWD fuel "
          "differs from the paper's 2.02 L.",
          "* **Grid and terminal cost.** Same resolution as the paper (200 SoC levels x 2 x 12, 200 torque "
          "levels x 12 gears) on SoC 0.20 ... 0.40 (the paper does not give its range).  The terminal weight "
          "is K_f = 1e4 per unit SoC squared instead of the paper's 1e6, whose unit is not stated: with 1e6 the "
          "linearly interpolated terminal cost is so steep between 0.001-spaced SoC nodes that the DP's "
          "predicted cost is inflated by ~15 % on HD-UDDS BWD and its fuel gets ~0.2 % worse (docs/dp.md).  "
          "SoC(t_f) therefore ends a few 0.01 % below 30 %, like the paper's 29.6 ... 29.9 %.",
          "* **Gear shifts and starts.** BWD has no cost for shifting or starting, so among gears with "
          "(nearly) equal fuel the DP picks whichever is cheapest by a hair and shifts often (ties go to "
          "the previous gear).  EXT-BWD prices every start and shift.  Here that cuts the starts by "
          + ", ".join(f"{_pct(by[(c, 'ext-bwd')]['n_engine_on'], by[(c, 'bwd')]['n_engine_on']):+.0f} %"
                      for c in CYCLES)
          + " but the shifts only by "
          + ", ".join(f"{_pct(by[(c, 'ext-bwd')]['n_gear_shifts'], by[(c, 'bwd')]['n_gear_shifts']):+.0f} %"
                      for c in CYCLES)
          + " (paper: about -50 % for both).  Of the EXT-BWD shifts, "
          + ", ".join(f"{by[(c, 'ext-bwd')]['n_shifts_engine_off']} of {by[(c, 'ext-bwd')]['n_gear_shifts']}"
                      for c in CYCLES)
          + " (" + ", ".join(CYCLES) + ") happen in electric drive, where the model charges a shift only "
          "the synchronizer slip energy (eqs. 26-28) -- no clutch slip, no torque reduction -- so many "
          "of them stay.  That this is why our N_g falls less than the paper's is a hypothesis from these "
          "counts, not a decomposition of the paper's data.",
          "* **Engine torque reference at start-up.** EXT-BWD reduces the delivered torque during starts "
          "and m-gear shifts (r_c of eq. 16) and adds the slip, synchronizer and inertia losses; these "
          "come from the model, not from the DP."]
    if relaxed:
        txt = "; ".join(f"{c} {m}: steps {s}" for c, m, s in relaxed)
        L += ["* **Rows marked \\*.** At some steps the cycle's (already saturated) wheel-torque demand "
              "exceeds what the model can deliver in every state: the input saturation "
              "(phev_ocp/models/inputs.py) checks engine and M/G full load but not the battery discharge "
              "current limit nor EXT-BWD's engine-inertia and transient torque terms.  The DP solves those "
              f"steps with the eq. 39 penalty (fewest violated bounds, then fuel), so the row is reported "
              f"`infeasible`; its fuel is still the model's re-simulation ({txt}).  The fix belongs in the "
              "input saturation (see the DP report)."]
    return "\n".join(L) + "\n"
