"""``phev-ocp reproduce fig15``: EXT-BWD validated against the forward model (paper sec. 5.3, Fig. 15).

For every built-in cycle, DP's optimal controls of BWD and of EXT-BWD (CS 0.30 -> 0.30) are fed
open loop to the forward plant (``phev-ocp simulate --model fwd --controls DP/trajectory.csv``),
and each model's own prediction of SoC and fuel is compared with what FWD did.  EXT-BWD runs
twice: with the parameter set's estimated r_c and Delta t_idle, and with the values that
``phev-ocp identify`` extracts from FWD experiments (Appendix C), which is how the paper builds
EXT-BWD: those of ``OUT/identify.json`` when ``phev-ocp identify --out OUT`` wrote it from the same
parameter values and code (``identification_key``), else a new identification.

Writes ``fig15.md``, ``fig15.csv`` and ``fig15.png`` (default folder ``docs/results``);
``--fast`` uses ``dp_fast`` and the quick identification.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from ..registry import REPRODUCE

CYCLES = ("hdudds", "manhattan", "orange_county")
#: run key -> (model, uses the identified EXT-BWD constants, label)
RUNS = {
    "bwd": ("bwd", False, "BWD"),
    "ext-bwd": ("ext-bwd", False, "EXT-BWD (estimated r_c)"),
    "ext-bwd-id": ("ext-bwd", True, "EXT-BWD (identified r_c)"),
}
#: the paper's claim (sec. 5.3): EXT-BWD and FWD final SoC and fuel within 1.5 %
CLAIM_PCT = 1.5
#: EXT-BWD terms that this validation showed missing (docs/models.md, "Terms from the FWD
#: validation"); the EXT-BWD runs use them.  Off in the parameter set's defaults for now.
EXT_BWD_TERMS = {"transient.engine_braking_cut_flag": 1.0, "transient.engine_kinetic_energy_flag": 1.0}
#: extra problem keys of every DP run (a test shortens the horizon)
PROBLEM_SETS: dict = {}


def _rel_pct(model_value, fwd_value):
    return 100.0 * (model_value - fwd_value) / fwd_value if fwd_value else float("nan")


def identified_overrides(found: dict) -> dict:
    """``param_overrides`` keys of the identified constants."""
    return {f"transient.{k}": float(v) for k, v in found["values"].items()}


def problem_sets(overrides: dict) -> dict:
    """``--set`` keys of a problem that override these vehicle parameters."""
    return {f"param_overrides.{k}": v for k, v in overrides.items()}


def validate_cycle(cycle: str, preset: str, overrides: dict, work: Path, codegen: bool = True,
                   cycle_path: str | None = None) -> dict:
    """DP of each run of ``RUNS`` on ``cycle``, its controls replayed on FWD; returns per run the
    model's and FWD's trajectories and final values."""
    from ..plants.forward_replay import replay_controls
    from ..problem import load_problem, problems_dir, solve
    from ..progress import note

    out = {}
    for key, (model, ident, _) in RUNS.items():
        sets = {"solver": preset, **PROBLEM_SETS}
        if cycle_path:
            sets["cycle"] = cycle_path
        if model == "ext-bwd":
            sets.update(problem_sets(EXT_BWD_TERMS))
        if ident:
            sets.update(problem_sets(overrides))
        prob = load_problem(problems_dir() / f"{cycle}_{model.replace('-', '_')}.yaml", sets)
        t0 = time.perf_counter()
        dp = solve(prob)
        folder = work / f"{cycle}_{key}"
        dp.write(folder, plots=False)
        fwd = replay_controls(folder / "trajectory.csv", "fwd", cycle_path or cycle, float(prob.soc_initial),
                              {"engine_on_initial": int(prob.engine_on_initial),
                               "gear_initial": int(prob.gear_initial)}, source=f"fig15 {cycle} {key}",
                              codegen=codegen)
        out[key] = {"dp": dp, "fwd": fwd, "wall_s": time.perf_counter() - t0}
        note(f"fig15: {cycle} {key}: DP {dp.status}, FWD {fwd.status}: SoC(tf) {dp.summary.get('soc_final', 0):.4f} vs "
             f"{fwd.summary['soc_final']:.4f}, fuel {dp.summary.get('fuel_l', 0):.3f} vs {fwd.summary['fuel_l']:.3f} L")
    return out


def rows_of(cycle: str, runs: dict) -> list[dict]:
    rows = []
    for key, r in runs.items():
        dp, fwd = r["dp"].summary, r["fwd"].summary
        rows.append({
            "cycle": cycle, "run": key, "dp_status": r["dp"].status, "fwd_status": r["fwd"].status,
            "fwd_message": r["fwd"].message,
            "model_fuel_l": dp["fuel_l"], "fwd_fuel_l": fwd["fuel_l"],
            "fuel_err_pct": _rel_pct(dp["fuel_l"], fwd["fuel_l"]),
            "model_soc_final": dp["soc_final"], "fwd_soc_final": fwd["soc_final"],
            "soc_err_pct": _rel_pct(dp["soc_final"], fwd["soc_final"]),
            "fwd_rms_speed_error_kmh": fwd.get("rms_speed_error_kmh"),
            "fwd_energy_balance_closure": fwd.get("energy_balance_closure"),
            "model_n_engine_on": dp["n_engine_on"], "fwd_n_engine_on": fwd["n_engine_on"],
            "model_n_gear_shifts": dp["n_gear_shifts"], "fwd_n_gear_shifts": fwd["n_gear_shifts"],
            "fwd_mean_r_c_engine_on": _mean_rc(r), "wall_s": r["wall_s"],
        })
    return rows


def _mean_rc(run) -> float:
    """Mean r_c (eq. 17) that FWD showed in the steps where the model applied an engine start."""
    tm, tf = run["dp"].trajectory, run["fwd"].trajectory
    en = np.rint(np.asarray(tm["engine_on"]))
    start = np.flatnonzero((en[1:] == 1) & (en[:-1] == 0)) + 1
    rc = np.asarray(tf["r_c"])[start] if start.size else np.array([])
    return float(rc.mean()) if rc.size else float("nan")


def plot_fig15(all_runs: dict, path) -> None:
    """SoC and cumulative fuel against distance, per cycle (rows), like Fig. 15."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..fileio import atomic_write

    cycles = list(all_runs)
    fig, ax = plt.subplots(len(cycles), 2, figsize=(11, 3.3 * len(cycles)), squeeze=False)
    colors = {"bwd": "tab:blue", "ext-bwd": "tab:orange", "ext-bwd-id": "tab:green"}
    for i, cyc in enumerate(cycles):
        for key, r in all_runs[cyc].items():
            label = RUNS[key][2]
            for res, style, who in ((r["dp"], "--", label), (r["fwd"], "-", f"FWD (u of {label})")):
                tr = res.trajectory
                dist = np.cumsum(np.asarray(tr["speed_kmh"]) / 3.6) / 1e3  # 1 s steps
                soc = np.append(np.asarray(tr["soc"])[1:], res.summary["soc_final"])
                kg_per_l = res.summary["fuel_kg"] / res.summary["fuel_l"] if res.summary["fuel_l"] else 1.0
                fuel = np.cumsum(np.asarray(tr["fuel_g"])) / (1e3 * kg_per_l)
                ax[i, 0].plot(dist, 100 * soc, style, color=colors[key], lw=1.2, label=who)
                ax[i, 1].plot(dist, fuel, style, color=colors[key], lw=1.2, label=who)
        ax[i, 0].set_ylabel(f"{cyc}\nSoC [%]")
        ax[i, 1].set_ylabel("fuel [L]")
        for a in ax[i]:
            a.grid(True, alpha=0.3)
    for a in ax[-1]:
        a.set_xlabel("distance [km]")
    ax[0, 0].legend(fontsize=7, ncol=2)
    fig.suptitle("Model predictions (dashed) and FWD (solid) fed with DP's controls of BWD and EXT-BWD (cf. Fig. 15)")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=80, format="png"))
    plt.close(fig)


def _f(x, nd=3):
    return "" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{nd}f}"


def markdown(rows: list[dict], found: dict, preset: str, wall_s: float) -> str:
    L = ["# Fig. 15: EXT-BWD and BWD validated against the forward model (sec. 5.3)", "",
         f"Generated by `phev-ocp reproduce fig15` (DP preset `{preset}`; "
         f"identification: {found['n_experiments']} FWD experiments"
         f"{', from ' + Path(found['loaded_from']).name if found.get('loaded_from') else ''}; {wall_s / 60:.1f} min).",
         "DP's optimal controls of each model (CS 0.30 -> 0.30) are replayed open loop on FWD "
         "(`phev-ocp simulate --model fwd --controls DP/trajectory.csv`). Errors are (model - FWD) / FWD "
         "of the final values. EXT-BWD includes the terms of docs/models.md, \"Terms from the FWD "
         "validation\" (" + ", ".join(f"`{k}`" for k in EXT_BWD_TERMS) + " = 1).", "", "![fig15](fig15.png)", "",
         "## Final values", "",
         "| cycle | controls and model | model V_f [L] | FWD V_f [L] | error V_f | model SoC(t_f) | FWD SoC(t_f) | "
         "error SoC(t_f) | N_e model/FWD | N_g model/FWD | FWD status |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['cycle']} | {RUNS[r['run']][2]} | {_f(r['model_fuel_l'])} | {_f(r['fwd_fuel_l'])} | "
                 f"{r['fuel_err_pct']:+.1f} % | {_f(r['model_soc_final'], 4)} | {_f(r['fwd_soc_final'], 4)} | "
                 f"{r['soc_err_pct']:+.1f} % | {r['model_n_engine_on']}/{r['fwd_n_engine_on']} | "
                 f"{r['model_n_gear_shifts']}/{r['fwd_n_gear_shifts']} | {r['fwd_status']} |")
    L += ["", "## Paper (sec. 5.3, Fig. 15; DUB, HDUDDS, WHVC, JE05)", "",
          "- EXT-BWD with u_EXT-BWD: SoC and fuel trajectories very close to FWD's; the final values "
          f"match within {CLAIM_PCT} %.",
          "- BWD with u_BWD: BWD underestimates by at least -10 % in SoC(t_f) and 30 % in V_f, most on the "
          "dynamic DUB cycle (the neglected transient losses).", "",
          "## The identified constants (`phev-ocp identify`)", "",
          "| parameter | estimated default | identified | n | std |", "|---|---|---|---|---|"]
    for k, v in found["values"].items():
        sp = found["spread"][k]
        L.append(f"| transient.{k} | {found['defaults'][k]:.3f} | {v:.3f} | {sp['n']} | {sp['std']:.3f} |")
    return "\n".join(L) + "\n"


@REPRODUCE.register("fig15")
def reproduce_fig15(args) -> int:
    from ..commands.identify import load_or_identify
    from ..errors import project_root
    from ..fileio import atomic_write_text
    from ..params import load_params

    fast = bool(getattr(args, "fast", False))
    preset = "dp_fast" if fast else "dp_paper"
    out = Path(getattr(args, "out", None) or project_root() / "docs" / "results")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    found = load_or_identify(out, load_params(), quick=fast)
    overrides = identified_overrides(found)
    all_runs, rows = {}, []
    with tempfile.TemporaryDirectory(prefix="fig15_") as work:
        for cyc in CYCLES:
            all_runs[cyc] = validate_cycle(cyc, preset, overrides, Path(work))
            rows += rows_of(cyc, all_runs[cyc])
    wall = time.perf_counter() - t0
    cols = list(rows[0])
    lines = [",".join(cols)] + [",".join(_csv(r[c]) for c in cols) for r in rows]
    atomic_write_text(out / "fig15.csv", "\n".join(lines) + "\n")
    plot_fig15(all_runs, out / "fig15.png")
    atomic_write_text(out / "fig15.md", markdown(rows, found, preset, wall) + kept_findings(out / "fig15.md"))
    print(f"wrote {out / 'fig15.md'}, fig15.csv, fig15.png ({wall / 60:.1f} min)")
    for r in rows:
        print(f"{r['cycle']:14s} {r['run']:11s} fuel {r['fuel_err_pct']:+6.2f} %  SoC(tf) {r['soc_err_pct']:+6.2f} %  "
              f"FWD {r['fwd_status']}")
    return 0


def kept_findings(path: Path) -> str:
    """The hand-written ``## Findings`` section of an existing results page such as ``fig15.md``
    (kept on a rewrite)."""
    if not path.is_file():
        return ""
    text = path.read_text()
    at = text.find("\n## Findings")
    return "" if at < 0 else text[at:]


def _csv(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}" if np.isfinite(v) else ""
    return str(v).replace(",", ";")
