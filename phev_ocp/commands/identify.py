"""``phev-ocp identify``: EXT-BWD's FWD-derived constants from forward-model experiments
(paper sec. 4.2-4.3.4 and Appendix C).

The EXT-BWD model takes two kinds of constants from the forward model:

* the engine torque reduction coefficient ``r_c`` of eq. 16 for the five transient modes of
  Appendix C: (i) engine on, no shift; (ii) engine on with a shift that changes the m stage;
  (iii) engine on with a shift that does not; (iv) a shift with the engine on in both steps,
  changing m; (v) the same without m.  Each experiment measures eq. 17,
  ``r_c = 1 - tau_e,avg / tau_eR`` over the high-level step of the transient, and the mode's value
  is the mean over its experiments (sec. 4.2);
* ``Delta t_idle`` of eq. 29: the mean time from the engine-on command to the engine reaching idle.

An experiment is a few seconds of a gentle acceleration at a chosen speed: the previous mode
(engine off, or on and connected, in gear ``h_prev``) for ``PRE_STEPS`` steps, then the new mode
(engine on, gear ``h``, engine torque reference ``tau_eR``) from step ``PRE_STEPS`` on, applied open
loop to the forward plant with its low-level controller and driver.  The grid covers the speeds,
torques and gear pairs where the new mode is feasible: the engine between idle and its maximum
speed, ``tau_eR`` below full load and within what the M/G can absorb.

Outputs (``--out DIR``): ``identify.json`` (values, spread, counts, defaults, provenance),
``identify_experiments.csv`` (one row per experiment), ``identify_rc.png`` (like Fig. A1) and
``identify_params.yaml``, the parameter set with the identified values (status ``derived``),
usable as ``params:`` of a problem or ``--params`` of ``inspect``.
"""
from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..registry import COMMANDS

#: mode key -> (parameter of ``transient:``, label)
MODES = {
    "engine_on": ("rc_engine_on_fraction", "(i) engine on"),
    "engine_on_shift_m": ("rc_engine_on_shift_m_fraction", "(ii) engine on + shift, m changes"),
    "engine_on_shift_no_m": ("rc_engine_on_shift_no_m_fraction", "(iii) engine on + shift, m stays"),
    "shift_m": ("rc_shift_m_fraction", "(iv) shift, m changes"),
    "shift_no_m": ("rc_shift_no_m_fraction", "(v) shift, m stays"),
}
IDLE_KEY = "time_to_idle_s"
PRE_STEPS = 4  # steps in the previous mode (an engine that was on is connected by then)
POST_STEPS = 2
ACCEL_MPS2 = 0.2
SPEEDS_KMH = (15.0, 25.0, 35.0, 50.0, 65.0)
TORQUES_NM = (150.0, 300.0, 500.0, 700.0, 900.0)
QUICK = {"speeds": (30.0,), "torques": (400.0,), "max_per_mode": 2}


@dataclass(frozen=True)
class Experiment:
    """One transient: the previous mode, the new one and the operating point."""

    mode: str
    speed_kmh: float
    tau_eR_nm: float
    gear_prev: int
    gear: int
    engine_prev: int


def mode_of(fm, engine_prev: int, gear_prev: int, gear: int) -> str | None:
    """The Appendix C mode of a step into (engine on, ``gear``) from (``engine_prev``,
    ``gear_prev``); None when nothing transient happens."""
    m_change = fm.stage_positions(gear)[1] != fm.stage_positions(gear_prev)[1]
    if not engine_prev:
        if gear == gear_prev:
            return "engine_on"
        return "engine_on_shift_m" if m_change else "engine_on_shift_no_m"
    if gear == gear_prev:
        return None
    return "shift_m" if m_change else "shift_no_m"


def design(fm, speeds=SPEEDS_KMH, torques=TORQUES_NM, max_per_mode: int | None = None) -> list[Experiment]:
    """The experiment grid: every speed, torque and gear pair (one or two gears apart) where the
    new mode is feasible (see the module docstring)."""
    c = fm.components
    p = fm.params
    io, rw = p.vehicle.final_drive_ratio, p.vehicle.wheel_radius_m
    n = fm.n_gears
    w_lo, w_hi = 1.1 * c.omega_idle, 0.85 * c.omega_e_max
    out: list[Experiment] = []
    for v in speeds:
        # the speed at the transient step (the cycle accelerates from v over the pre steps)
        w_w = (v / 3.6 + ACCEL_MPS2 * PRE_STEPS) / rw
        for g in range(1, n + 1):
            w_mg = io * c.ratios[g - 1] * w_w
            if not w_lo <= w_mg <= w_hi:
                continue
            t_full = float(c.engine_max_torque(w_mg))
            t_gen = -float(c.mg_torque_limits(w_mg)[1])
            for tq in torques:
                if tq > 0.95 * t_full or tq > 0.8 * t_gen + 150.0:
                    continue
                out.append(Experiment("engine_on", v, tq, g, g, 0))
                for gp in (g - 2, g - 1, g + 1, g + 2):
                    if not 1 <= gp <= n:
                        continue
                    w_prev = io * c.ratios[gp - 1] * (v / 3.6 + ACCEL_MPS2 * (PRE_STEPS - 1)) / rw
                    if w_prev > c.omega_mg_max:
                        continue
                    for en_prev in (0, 1):
                        if en_prev and not w_lo <= w_prev <= w_hi:
                            continue
                        m = mode_of(fm, en_prev, gp, g)
                        out.append(Experiment(m, v, tq, gp, g, en_prev))
    if max_per_mode is not None:
        kept, count = [], {}
        for e in out:
            if count.get(e.mode, 0) < max_per_mode:
                kept.append(e)
                count[e.mode] = count.get(e.mode, 0) + 1
        out = kept
    return out


def run_experiment(fm, model, exp: Experiment, codegen: bool = True) -> dict:
    """Run one experiment on the forward plant; returns its measured r_c (eq. 17), the time to
    idle (engine-on modes) and what the plant did in the transient step."""
    from ..cycles import Cycle
    from ..models.inputs import external_inputs
    from ..plants.base import Action, State
    from ..plants.forward import ForwardPlant

    n = PRE_STEPS + 1 + POST_STEPS
    t = np.arange(0.0, n + 1.0)
    v = exp.speed_kmh / 3.6 + ACCEL_MPS2 * t
    cyc = Cycle(name="identify", time_s=t, speed_mps=v, grade_rad=np.zeros_like(t), source="identify")
    inputs = external_inputs(model, cyc)
    plant = ForwardPlant(fm, inputs, cyc, codegen=codegen)
    state = plant.reset(State(0.5, exp.engine_prev, exp.gear_prev))
    k0 = PRE_STEPS
    rep = None
    for k in range(n):
        if k < k0:
            a = Action(exp.tau_eR_nm if exp.engine_prev else 0.0, exp.engine_prev, exp.gear_prev)
        else:
            a = Action(exp.tau_eR_nm, 1, exp.gear)
        r = plant.advance(state, a, k)
        state = r.state
        if k == k0:
            rep = r.values
    if plant.failure is not None:
        return {"ok": False, "why": "integration failed"}
    tr = plant.trace()
    tt = tr["time_s"]
    idle = fm.components.omega_idle
    after = (tt >= k0) & (tr["omega_e_radps"] >= idle)
    t_idle = float(tt[after][0] - k0) if (not exp.engine_prev and after.any()) else float("nan")
    done = int(state.gear_prev) == exp.gear and state.engine_on_prev == 1
    return {"ok": bool(done), "why": "" if done else "the transient did not complete within the run",
            "r_c": float(rep["r_c"]), "tau_e_avg_nm": float(rep["tau_e_nm"]), "time_to_idle_s": t_idle,
            "fuel_g": 1e3 * float(rep["fuel_kg"]), "p_dyn_loss_w": float(rep["p_dyn_loss_w"])}


def identify(params=None, quick: bool = False, codegen: bool = True) -> dict:
    """Run the experiments and extract the constants.

    Returns
    -------
    dict
        ``values`` (parameter -> identified value), ``spread`` (per parameter: n, std, min, max),
        ``defaults`` (the parameter set's values), ``experiments`` (one dict per experiment).
    """
    from ..models import build_model
    from ..models.forward import build_forward
    from ..params import load_params
    from ..progress import progress

    params = params or load_params()
    model = build_model("bwd", params)
    fm = model.memo(("forward_model",), lambda: build_forward(params))
    exps = design(fm, QUICK["speeds"], QUICK["torques"], QUICK["max_per_mode"]) if quick else design(fm)
    rows = []
    t0 = time.perf_counter()
    for e in progress(exps, desc="identify: FWD experiments"):
        r = run_experiment(fm, model, e, codegen)
        rows.append({"mode": e.mode, "speed_kmh": e.speed_kmh, "tau_eR_nm": e.tau_eR_nm, "gear_prev": e.gear_prev,
                     "gear": e.gear, "engine_prev": e.engine_prev, **r})
    tr = params.transient
    values, spread, defaults = {}, {}, {}
    for mode, (key, _) in MODES.items():
        rc = np.array([r["r_c"] for r in rows if r["mode"] == mode and r["ok"]])
        defaults[key] = float(getattr(tr, key))
        if rc.size:
            values[key] = float(np.clip(rc.mean(), 0.0, 1.0))
            spread[key] = {"n": int(rc.size), "std": float(rc.std()), "min": float(rc.min()), "max": float(rc.max())}
    ti = np.array([r["time_to_idle_s"] for r in rows if r["ok"] and np.isfinite(r.get("time_to_idle_s", np.nan))])
    defaults[IDLE_KEY] = float(tr.time_to_idle_s)
    if ti.size:
        values[IDLE_KEY] = float(ti.mean())
        spread[IDLE_KEY] = {"n": int(ti.size), "std": float(ti.std()), "min": float(ti.min()), "max": float(ti.max())}
    return {"values": values, "spread": spread, "defaults": defaults, "experiments": rows,
            "n_experiments": len(rows), "n_failed": sum(not r["ok"] for r in rows),
            "wall_s": time.perf_counter() - t0, "quick": quick, "params_source": params.source,
            "key": identification_key(params),
            "reference_step_s": float(tr.rc_reference_step_s)}


#: the code an identification runs through: a change to any of it makes a stored one stale
_KEY_SOURCES = ("models", "plants", "commands/identify.py", "codegen.py")


def identification_key(params) -> str:
    """A hash of everything an identification depends on: every parameter value and table of
    ``params`` (not the file's path) and the source of the models, the plants and this module."""
    import dataclasses
    import hashlib

    from ..params import OPTIONAL_GROUPS, _GROUPS

    h = hashlib.sha256()

    def feed(name, value):
        h.update(name.encode())
        if dataclasses.is_dataclass(value):  # a table: its arrays, bit for bit
            for f in dataclasses.fields(value):
                h.update(np.ascontiguousarray(getattr(value, f.name), float).tobytes())
        elif isinstance(value, np.ndarray):  # repr() elides the middle of a long array
            h.update(np.ascontiguousarray(value, float).tobytes())
        else:
            h.update(repr(value).encode())

    feed("gravity_m_per_s2", params.gravity_m_per_s2)
    for gname in _GROUPS:
        group = getattr(params, gname)
        if group is None and gname in OPTIONAL_GROUPS:
            feed(gname, None)
            continue
        for f in dataclasses.fields(group):
            feed(f"{gname}.{f.name}", getattr(group, f.name))
    root = Path(__file__).resolve().parent.parent
    for rel in _KEY_SOURCES:
        target = root / rel
        for src in sorted(target.rglob("*.py")) if target.is_dir() else [target]:
            h.update(str(src.relative_to(root)).encode())
            h.update(src.read_bytes())
    return h.hexdigest()[:32]


def load_or_identify(folder: Path, params, quick: bool = False) -> dict:
    """The identification in ``folder/identify.json`` when it was made (not quick) from the same
    parameter values and code (:func:`identification_key`) as ``params``; otherwise a new one
    (:func:`identify`)."""
    path = Path(folder) / "identify.json"
    if path.is_file() and not quick:
        found = json.loads(path.read_text())
        if found.get("key") == identification_key(params) and not found.get("quick") and found.get("values"):
            found["loaded_from"] = str(path)
            return found
    return identify(params, quick=quick)


def identified_yaml(base_yaml: Path, found: dict, note: str, dest_dir: Path) -> str:
    """The text of ``base_yaml`` with the identified ``transient:`` values (status ``derived``)
    and its table paths made relative to ``dest_dir``, where the file is written."""
    text = base_yaml.read_text()
    for key, val in found["values"].items():
        sp = found["spread"][key]
        ref = (f"phev-ocp identify: mean of {sp['n']} FWD experiments (std {sp['std']:.3g}, "
               f"range {sp['min']:.3g}..{sp['max']:.3g}); {note}")
        pat = re.compile(rf"^(  {key}:) .*$", re.M)
        if not pat.search(text):
            raise ValueError(f"{base_yaml}: no line for transient.{key}")
        text = pat.sub(lambda m: f'{m.group(1)} {{value: {val:.4g}, status: derived, ref: "{ref}"}}', text)
    import os

    base = base_yaml.parent.resolve()
    text = re.sub(r"(_table: \{value: )(?!/)([^,]+)",
                  lambda m: f"{m.group(1)}{os.path.relpath(base / m.group(2), Path(dest_dir).resolve())}", text)
    return text


def plot_rc(found: dict, path) -> None:
    """Identified r_c per mode against the spread of the experiments, like Fig. A1."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..fileio import atomic_write

    rows = [r for r in found["experiments"] if r["ok"]]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for i, (mode, (key, label)) in enumerate(MODES.items()):
        rc = np.array([r["r_c"] for r in rows if r["mode"] == mode])
        tq = np.array([r["tau_eR_nm"] for r in rows if r["mode"] == mode])
        if not rc.size:
            continue
        x = i + 0.6 * (tq - 500.0) / 900.0  # spread the points by torque within the mode's column
        sc = ax.scatter(x, rc, c=[r["speed_kmh"] for r in rows if r["mode"] == mode], s=10, cmap="viridis",
                        vmin=10, vmax=70, alpha=0.7)
        ax.hlines(found["values"][key], i - 0.35, i + 0.35, colors="k", lw=2,
                  label="identified (mean)" if i == 0 else None)
        ax.hlines(found["defaults"][key], i - 0.35, i + 0.35, colors="r", lw=1.5, linestyles="--",
                  label="estimated default" if i == 0 else None)
    ax.set_xticks(range(len(MODES)))
    ax.set_xticklabels([lab for _, lab in MODES.values()], rotation=15, fontsize=8)
    ax.set_ylabel("r_c (eq. 17) [-]")
    ax.set_ylim(-0.05, 1.05)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    cb = fig.colorbar(sc, ax=ax)
    cb.set_label("speed [km/h] (x within a column: tau_eR)")
    ax.set_title("r_c per transient mode from FWD experiments (cf. Fig. A1)")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=90, format="png"))
    plt.close(fig)


def write_outputs(found: dict, out: Path, base_yaml: Path) -> list[Path]:
    """``identify.json``, ``identify_experiments.csv``, ``identify_rc.png``, ``identify_params.yaml``."""
    from ..fileio import atomic_write_text, staged_dir

    cols = ["mode", "speed_kmh", "tau_eR_nm", "gear_prev", "gear", "engine_prev", "ok", "r_c", "tau_e_avg_nm",
            "time_to_idle_s", "fuel_g", "p_dyn_loss_w", "why"]
    lines = [",".join(cols)] + [",".join(str(r.get(c, "")) for c in cols) for r in found["experiments"]]
    summary = {k: v for k, v in found.items() if k != "experiments"}
    note = f"{found['n_experiments']} experiments, identify_experiments.csv"
    names = ["identify.json", "identify_experiments.csv", "identify_rc.png", "identify_params.yaml"]
    out.mkdir(parents=True, exist_ok=True)
    # the four files are one unit: staged aside, then moved in together
    with staged_dir(out / ".identify_new") as tmp:
        atomic_write_text(tmp / names[0], json.dumps(summary, indent=2) + "\n")
        atomic_write_text(tmp / names[1], "\n".join(lines) + "\n")
        plot_rc(found, tmp / names[2])
        atomic_write_text(tmp / names[3], identified_yaml(base_yaml, found, note, out))
    for nm in names:
        (out / ".identify_new" / nm).replace(out / nm)
    (out / ".identify_new").rmdir()
    return [out / nm for nm in names]


class IdentifyCommand:
    help = "identify EXT-BWD's r_c (eq. 17) and Delta t_idle from forward-model transients (Appendix C)"

    def add_arguments(self, parser) -> None:
        parser.add_argument("--out", default="out/identify", help="output folder (default out/identify)")
        parser.add_argument("--params", help="vehicle parameter YAML (default: the built-in bus)")
        parser.add_argument("--quick", action="store_true", help="two experiments per mode (a smoke test)")
        parser.add_argument("--no-codegen", action="store_true",
                            help="run the forward model in CasADi's virtual machine (no C compilation)")

    def run(self, args) -> int:
        from ..fileio import check_output_dir
        from ..params import DEFAULT_PARAMS_FILE, load_params

        out = Path(check_output_dir(args.out))
        params = load_params(args.params) if args.params else load_params()
        base = Path(args.params) if args.params else DEFAULT_PARAMS_FILE
        found = identify(params, quick=args.quick, codegen=not args.no_codegen)
        paths = write_outputs(found, out, base)
        for key, val in found["values"].items():
            sp = found["spread"][key]
            print(f"{key:36s} {val:8.4f}  (n {sp['n']}, std {sp['std']:.3f}; default {found['defaults'][key]:.4g})")
        print(f"{found['n_experiments']} experiments ({found['n_failed']} incomplete) in {found['wall_s']:.1f} s -> "
              + ", ".join(str(p) for p in paths))
        return 0 if found["values"] else 1


COMMANDS.register("identify")(IdentifyCommand())
