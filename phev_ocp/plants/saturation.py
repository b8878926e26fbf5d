"""What a backward plant delivers when an action cannot meet the demand: a cut wheel torque.

A backward plant is handed the cycle's wheel torque.  When, from the plant's actual previous
state, the applied action cannot deliver it (a torque surge right after electric drive: an
engine start on EXT-BWD loses ``r_c`` of the engine torque, and the M/G or the battery current
is at its limit), the plant delivers the largest fraction ``s`` of the traction demand that
keeps every delivery bound (``DELIVERY_BOUNDS``: all margins but the SoC window).  The cut goes
through the model's own control ``brake_w_nm`` (``tau_wd = tau_w + brake_w``, here
``brake_w = -(1 - s) tau_w``), so the physics stays the model's, and the step is reported as
saturated, with its torque deficit and the speed the vehicle loses in it, as the cycle's
external inputs report a demand the powertrain cannot deliver at all
(:func:`phev_ocp.models.inputs.external_inputs`).

The lost speed is ``dv = dtau_w T_d / (d tau_w / d a)``, the slope taken from the model's road
load (eq. 1, :attr:`Components.road_load`).  A backward plant follows the cycle's speed in the
next step again, so the lag of a cut step is not carried on; it is recorded per step
(``speed_lag_kmh``) and the Result's ``speed_deficit_kmh`` is the largest of them and of the
cycle's own.

Only traction is cut (``tau_w > 0``); a braking step never needs it (the M/G's generator limit
is blended with the mechanical brakes inside the model, eq. 13).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..models.inputs import DELIVERY_BOUNDS
from ..models.signature import MARGIN_NAMES

#: fractions of the demand tried in one batched call, then once more between the two best
N_FRACTIONS = 33
DELIVERY_ROWS = np.array([MARGIN_NAMES.index(n) for n in DELIVERY_BOUNDS])


def delivery_ok(margins: np.ndarray, tol: float) -> np.ndarray:
    """Per column of ``margins`` (12 x n): does every delivery bound hold within ``tol``?"""
    m = np.asarray(margins).reshape(len(MARGIN_NAMES), -1)
    return np.all(m[DELIVERY_ROWS] >= -tol, axis=0)


def _cut_function(model) -> ca.Function:
    """``(x, u, v, p, s[1 x K]) -> margins[12 x K]`` of ``u`` with the traction demand cut to
    ``s tau_w`` through the brake control."""
    K = N_FRACTIONS
    x = ca.SX.sym("x", model.nx)
    u = ca.SX.sym("u", model.nu)
    v = ca.SX.sym("v", len(model.signature.v))
    p = ca.SX.sym("p", len(model.signature.p))
    s = ca.SX.sym("s", 1, K)
    row = model.encoder.u_rows["brake_w_nm"].start
    cols = []
    for j in range(K):
        uj = ca.vertcat(u[:row], -(1 - s[j]) * v[0], u[row + 1:])
        cols.append(model.step(x=x, u=uj, v=v, p=p)["margins"])
    return ca.Function(f"traction_cut_{model.name.replace('-', '_')}", [x, u, v, p, s], [ca.horzcat(*cols)])


def _accel_slope(model) -> ca.Function:
    rl = model.components.road_load
    return rl.factory("road_load_slope", rl.name_in(), ["jac:tau_w_nm:accel_mps2"])


def deliverable_fraction(model, x: np.ndarray, u: np.ndarray, v: np.ndarray, p: np.ndarray,
                         tol: float = 1e-6) -> float | None:
    """The largest fraction ``s`` in [0, 1] of the traction demand ``v[0] > 0`` that ``u`` delivers
    from ``x`` within every delivery bound (to 1/1000 of the demand), or None when not even
    ``s = 0`` does (a bound that no torque cut restores, e.g. an engine speed)."""
    f = model.memo(("traction_cut",), lambda: _cut_function(model))
    grid = np.linspace(0.0, 1.0, N_FRACTIONS)
    ok = delivery_ok(np.asarray(f(x, u, v, p, grid[None, :])), tol)
    if not ok[0]:
        return None
    i = int(np.flatnonzero(ok).max())
    if i == N_FRACTIONS - 1:
        return 1.0
    fine = np.linspace(grid[i], grid[i + 1], N_FRACTIONS)
    ok = delivery_ok(np.asarray(f(x, u, v, p, fine[None, :])), tol)
    return float(fine[int(np.flatnonzero(ok).max())]) if ok.any() else float(grid[i])


def speed_lag_mps(model, inputs, k: int, torque_deficit_nm: float) -> float:
    """Speed lost in step ``k`` by delivering ``torque_deficit_nm`` less wheel torque."""
    f = model.memo(("road_load_slope",), lambda: _accel_slope(model))
    slope = float(f(inputs.speed_mps[k], inputs.accel_mps2[k], inputs.grade_rad[k], inputs.m_add_kg[k]))
    return float(torque_deficit_nm) * model.dt_s / slope if slope > 0 else float("inf")
