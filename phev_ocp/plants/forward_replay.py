"""Open-loop replay of stored controls on a plant (paper sec. 5.3: DP's controls fed to FWD).

:class:`StoredControls` is a :class:`~phev_ocp.controllers.base.Controller` whose decisions are
the rows of a ``trajectory.csv`` (any Result's: ``engine_torque_ref_nm``, ``engine_on``, ``gear``,
one row per step); it ignores the state it is shown, so the run is open loop.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .base import Action

COLUMNS = ("engine_torque_ref_nm", "engine_on", "gear")


def read_controls(path, n_gears: int) -> dict[str, np.ndarray]:
    """The control columns of a trajectory CSV, checked (one-line InputError naming the file)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("--controls", "--controls", str(path), "an existing trajectory.csv")
    lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    if len(lines) < 2:
        raise InputError(path, "rows", len(lines) - 1 if lines else 0, "a header and at least one row")
    header = [h.strip() for h in lines[0].split(",")]
    for c in COLUMNS:
        if c not in header:
            raise InputError(path, "column", c, "missing; a trajectory.csv has " + ", ".join(COLUMNS))
    idx = [header.index(c) for c in COLUMNS]
    out = {c: np.empty(len(lines) - 1) for c in COLUMNS}
    for r, line in enumerate(lines[1:], start=2):
        cells = line.split(",")
        for c, i in zip(COLUMNS, idx):
            try:
                v = float(cells[i])
            except (IndexError, ValueError):
                raise InputError(path, f"line {r} column {c}", cells[i] if i < len(cells) else "", "a number") from None
            if not np.isfinite(v):
                raise InputError(path, f"line {r} column {c}", v, "a finite number")
            out[c][r - 2] = v
    g = out["gear"]
    if np.any(g != np.rint(g)) or g.min() < 1 or g.max() > n_gears:
        bad = g[(g != np.rint(g)) | (g < 1) | (g > n_gears)][0]
        raise InputError(path, "gear", bad, f"whole gear numbers 1..{n_gears}")
    e = out["engine_on"]
    if np.any((e != 0) & (e != 1)):
        raise InputError(path, "engine_on", e[(e != 0) & (e != 1)][0], "0 or 1")
    if np.any(out["engine_torque_ref_nm"] < 0):
        raise InputError(path, "engine_torque_ref_nm", float(out["engine_torque_ref_nm"].min()), "values >= 0")
    return out


class StoredControls:
    """Replays stored controls step by step (a Controller; not registered as a strategy)."""

    name = "stored-controls"
    horizon = 1
    tracks_soc_reference = False

    def __init__(self, controls: dict[str, np.ndarray], dt_s: float, source: str = "controls"):
        self.controls = controls
        self.dt_s = float(dt_s)
        self.source = source
        self.options = {"controls": source}

    @classmethod
    def prepare(cls, run, options, source: str = "options"):
        from ..controllers.base import Prepared

        ctrl = cls(options["controls"], run.model.dt_s, source)
        return Prepared(ctrl, run.model, run.inputs, run.initial, {"controls": source})

    def reset(self, initial_state) -> None:
        pass

    def step(self, state, preview) -> Action:
        k = preview.k
        c = self.controls
        return Action(tau_eR_nm=float(c["engine_torque_ref_nm"][k]), engine_on=int(c["engine_on"][k]),
                      gear=int(c["gear"][k]), mode="stored")


def replay_controls(path, plant: str = "fwd", cycle: str = "hdudds", soc_initial: float = 0.30,
                    sets=None, source: str = "--controls", codegen: bool = True):
    """Replay the controls of ``path`` open loop on ``plant`` over ``cycle``; returns a Result
    (with the 20 ms ``trace.csv`` in ``result.extra_csv`` for the forward plant)."""
    import time

    from ..closed_loop import simulate, split_sets
    from ..controllers.base import model_p_vector
    from ..cycles import load_cycle
    from ..models import build_model
    from ..models.inputs import external_inputs
    from ..params import load_params
    from . import finish_run, make_plant, planning_model_kind
    from .base import State

    if isinstance(soc_initial, bool) or not isinstance(soc_initial, (int, float)) or not 0.0 < soc_initial < 1.0:
        raise InputError(source, "soc_initial", soc_initial, "a SoC fraction in (0, 1)")
    par, pp, sim, ctrl = split_sets(dict(sets or {}))
    if ctrl:
        k = sorted(ctrl)[0]
        raise InputError(source, k, ctrl[k], "no controller options with --controls (params.*, p.*, "
                         "engine_on_initial, gear_initial, plant_codegen only)")
    if "plant_codegen" in sim:
        if not isinstance(sim["plant_codegen"], bool):
            raise InputError(source, "plant_codegen", sim["plant_codegen"], "true or false")
        codegen = codegen and sim["plant_codegen"]
    params = load_params(overrides=par)
    model = build_model(planning_model_kind(plant, None), params)
    cyc = load_cycle(cycle, dt_s=model.dt_s)
    inputs = external_inputs(model, cyc)
    controls = read_controls(path, params.n_gears)
    n = inputs.n_steps
    if controls["gear"].size < n:
        raise InputError(path, "rows", int(controls["gear"].size), f"one row per step of {cyc.name}: {n}")
    g0 = int(sim.get("gear_initial", int(controls["gear"][0])))
    en0 = int(sim.get("engine_on_initial", 0))
    p = model_p_vector(model, pp, source, "p")
    pl = make_plant(plant, model, inputs, p, cyc, codegen=codegen)
    t0 = time.perf_counter()
    res = simulate(StoredControls(controls, model.dt_s, str(path)), pl, State(float(soc_initial), en0, g0),
                   method="stored-controls", metadata={"controls": str(path)})
    res = finish_run(pl, res)
    res.summary["wall_s"] = time.perf_counter() - t0
    return res
