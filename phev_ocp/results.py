"""The one result type of every solver and controller, and its files.

``Result`` holds per-step trajectories, a summary and metadata.  ``Result.write(DIR)`` writes
``result.json`` (status, summary, metadata) and ``trajectory.csv``; every file is written to a
temporary name and renamed, so an interrupted run leaves no partial output.

:func:`rollout` re-simulates a control sequence through a model's ``step`` (one
``mapaccum`` call over the horizon) and is how every method turns its controls into a Result,
so reported fuel and SoC always come from the model itself.
"""
from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

STATUSES = ("ok", "infeasible", "failed")

TRAJECTORY_COLUMNS = (
    "time_s", "speed_kmh", "soc", "gear", "engine_on", "engine_torque_ref_nm", "engine_torque_nm",
    "mg_torque_nm", "battery_power_kw", "fuel_g", "engine_speed_rpm", "mg_speed_rpm",
    "wheel_torque_nm", "brake_power_kw", "p_dyn_loss_kw", "r_c",
)


@dataclass
class Result:
    """Outcome of one solve or simulation.

    Attributes
    ----------
    status : {"ok", "infeasible", "failed"}
    method : str
        e.g. ``"dp"``, ``"nlp-relaxed"``, ``"rb-ecms"``.
    trajectory : dict of str -> ndarray
        Per-step columns (see ``TRAJECTORY_COLUMNS``); ``soc`` is the SoC at the start of each step.
    summary : dict
        Scalar figures: ``fuel_l``, ``soc_initial``, ``soc_final``, ``n_engine_on``, ...
    metadata : dict
        Solver settings, timings, notices, versions.
    message : str
        Human-readable status detail (why infeasible / failed).
    """

    status: str
    method: str
    model: str
    cycle: str
    trajectory: dict[str, np.ndarray] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    metadata: dict[str, Any] = field(default_factory=dict)
    message: str = ""

    def __post_init__(self):
        if self.status not in STATUSES:
            raise ValueError(f"status {self.status!r} not in {STATUSES}")

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def to_json_dict(self) -> dict[str, Any]:
        return _jsonable({"status": self.status, "message": self.message, "cycle": self.cycle,
                          "model": self.model, "method": self.method, **self.summary,
                          "metadata": self.metadata})

    def write(self, out_dir: str | Path, plots: bool = True) -> list[Path]:
        """Write ``result.json``, ``trajectory.csv`` and (optionally) PNG plots into ``out_dir``."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        written = [atomic_write_text(out / "result.json", json.dumps(self.to_json_dict(), indent=2) + "\n")]
        if self.trajectory:
            written.append(atomic_write_text(out / "trajectory.csv", trajectory_csv(self.trajectory)))
        if plots and self.trajectory:
            from .plots import plot_result

            written.extend(plot_result(self, out))
        return written


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj


def atomic_write(path: Path, write) -> Path:
    """Call ``write(tmp_path)`` on a temporary file beside ``path``, then rename it into place.

    An interrupted or failing write leaves no partial output behind.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name + ".", suffix=path.suffix or ".tmp")
    os.close(fd)
    try:
        write(tmp)
        # mkstemp makes the file private (0600); the result should be as readable as any file
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def atomic_write_text(path: Path, text: str) -> Path:
    """Write ``text`` to a temporary file beside ``path`` and rename it into place."""
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def trajectory_csv(traj: dict[str, np.ndarray]) -> str:
    cols = [c for c in TRAJECTORY_COLUMNS if c in traj] + sorted(c for c in traj if c not in TRAJECTORY_COLUMNS)
    n = len(next(iter(traj.values())))
    lines = [",".join(cols)]
    arrays = [np.asarray(traj[c]) for c in cols]
    for i in range(n):
        lines.append(",".join(_fmt(a[i]) for a in arrays))
    return "\n".join(lines) + "\n"


def _fmt(x) -> str:
    if isinstance(x, (np.integer, int)):
        return str(int(x))
    xf = float(x)
    return f"{xf:.6g}" if math.isfinite(xf) else ""


# ------------------------------------------------------------------------------------------
# Re-simulation of a control sequence through the model
# ------------------------------------------------------------------------------------------
def controls_matrix(model, tau_eR_nm, engine_on, gear) -> np.ndarray:
    """Stack per-step (tau_eR, engine status, 1-based gear) into the model's ``u`` columns."""
    return model.encoder.u(np.atleast_1d(tau_eR_nm), np.atleast_1d(engine_on), np.atleast_1d(gear))


def rollout(model, inputs, x0, U, p=None) -> dict[str, np.ndarray]:
    """Simulate ``U`` (nu x N) from ``x0`` through ``model.step``; returns named per-step outputs.

    ``x`` in the result is the state at the start of each step (nx x N) and ``x_final`` the last.
    """
    n = U.shape[1]
    p = model.default_p() if p is None else np.asarray(p, dtype=float)
    key = ("mapaccum", n)
    if key not in model._cache:
        model._cache[key] = _accumulator(model).mapaccum("rollout", n)
    res = model._cache[key](x0=np.asarray(x0, dtype=float), u=U, v=inputs.v[:, :n],
                            p=np.tile(p[:, None], (1, n)))
    out = {k: np.asarray(v) for k, v in res.items()}
    xs = out.pop("x_next_acc")
    out["x"] = np.hstack([np.asarray(x0, dtype=float).reshape(-1, 1), xs[:, :-1]])
    out["x_final"] = xs[:, -1]
    return out


def _accumulator(model) -> ca.Function:
    step = model.step
    x = ca.MX.sym("x", model.nx)
    u = ca.MX.sym("u", model.nu)
    v = ca.MX.sym("v", 3)
    p = ca.MX.sym("p", len(model.signature.p))
    res = step(x=x, u=u, v=v, p=p)
    names = [n for n in step.name_out() if n != "x_next"]
    return ca.Function("acc", [x, u, v, p], [res["x_next"]] + [res[n] for n in names],
                       ["x0", "u", "v", "p"], ["x_next_acc"] + names)


def result_from_controls(model, inputs, x0, U, *, method: str, cycle: str, status: str = "ok",
                         message: str = "", metadata: dict | None = None,
                         summary_extra: dict | None = None, soc_target: float | None = None,
                         feasibility_tol: float = 1e-6, p=None) -> Result:
    """Re-simulate controls and build the standard Result (trajectory + summary).

    A control sequence that violates a model margin by more than ``feasibility_tol`` is reported
    with ``status="infeasible"`` (never as success), naming the first violated bound.  ``p`` are the
    run-time parameters of the plant (default: ``model.default_p()``).
    """
    from .models.signature import MARGIN_NAMES

    sim = rollout(model, inputs, x0, U, p=p)
    prm = model.params
    gear = np.argmax(U[2:], axis=0) + 1
    en = U[1]
    soc = sim["x"][0]
    soc_final = float(sim["x_final"][0])
    fuel_kg = sim["fuel_kg"].ravel()
    traj = {
        "time_s": inputs.time_s[: U.shape[1]],
        "speed_kmh": inputs.speed_mps[: U.shape[1]] * 3.6,
        "soc": soc,
        "gear": gear,
        "engine_on": en,
        "engine_torque_ref_nm": U[0],
        "engine_torque_nm": sim["tau_e_nm"].ravel(),
        "mg_torque_nm": sim["tau_mg_nm"].ravel(),
        "battery_power_kw": sim["p_batt_w"].ravel() / 1e3,
        "fuel_g": fuel_kg * 1e3,
        "engine_speed_rpm": sim["omega_e_radps"].ravel() * 30 / np.pi,
        "mg_speed_rpm": sim["omega_mg_radps"].ravel() * 30 / np.pi,
        "wheel_torque_nm": inputs.v[0, : U.shape[1]],
        "brake_power_kw": sim["brake_power_w"].ravel() / 1e3,
        "p_dyn_loss_kw": sim["p_dyn_loss_w"].ravel() / 1e3,
        "r_c": sim["r_c"].ravel(),
    }
    margins = sim["margins"]
    worst = margins.min(axis=1)
    violated = [(MARGIN_NAMES[i], float(worst[i]), int(np.argmin(margins[i])))
                for i in range(len(MARGIN_NAMES)) if worst[i] < -feasibility_tol]
    en_prev0 = float(x0[1]) if model.extended else 0.0
    en_i = np.rint(en).astype(int)
    starts = int(np.sum((en_i[1:] == 1) & (en_i[:-1] == 0)) + (en_i[0] == 1 and en_prev0 < 0.5))
    gear_prev0 = int(np.argmax(x0[2:]) + 1) if model.extended else int(gear[0])
    shifts = int(np.sum(gear[1:] != gear[:-1]) + (gear[0] != gear_prev0))
    summary = {
        "fuel_l": float(fuel_kg.sum() / prm.engine.fuel_density_kg_per_l),
        "fuel_kg": float(fuel_kg.sum()),
        "soc_initial": float(x0[0]),
        "soc_final": soc_final,
        "n_engine_on": starts,
        "n_gear_shifts": shifts,
        "distance_km": float(inputs.distance_km),
        "n_steps": int(U.shape[1]),
        "n_saturated_steps": int(inputs.n_saturated),
        "speed_deficit_kmh": float(inputs.speed_deficit_kmh),
    }
    if soc_target is not None:
        summary["soc_target"] = float(soc_target)
    summary.update(summary_extra or {})
    meta = dict(metadata or {})
    meta.setdefault("notices", list(inputs.notices))
    if violated and status == "ok":
        name, val, k = violated[0]
        status = "infeasible"
        message = (message + "; " if message else "") + \
            f"re-simulation violates {name} by {val:.4g} at step {k} ({len(violated)} bounds violated)"
    meta["violated_bounds"] = [{"bound": n_, "worst": w_, "step": k_} for n_, w_, k_ in violated]
    return Result(status=status, method=method, model=model.name, cycle=cycle, trajectory=traj,
                  summary=summary, metadata=meta, message=message)
