"""The ECMS candidate grid as one CasADi Function (one call per control step).

Columns (fixed at build time, nothing is rebuilt per step) follow the order of
:func:`phev_ocp.models.modes.candidates`:

* engine off, ``tau_eR = 0``, every gear ``g = 1..n`` (eq. 9 candidates);
* engine on, every gear ``g``, torque levels ``j = -m..m`` (eq. 8 candidates), ``L = 2 m + 1``
  per gear.

The engine-on torque levels depend on the model's own outputs of the same step: the RB
engine torque ``tau* = P_e*/omega_e`` with ``P_e* = P_d(g) + P_batt*`` and
``P_d(g) = tau_is(g) omega_MG(g)`` (eq. 3 through the model's ``tau_is_nm`` output).  The
levels are ``tau* + w (tau_hi - tau*) j/m`` above and ``tau* - w (tau* - tau_lo) j/m`` below
``tau*``, with ``tau_lo = P_low/omega_e`` and ``tau_hi = tau_e,max(omega_e)`` (sec. 3.2).  So
``w = 1`` is the free 2-D search between the absolute limits and ``w = 0`` collapses every
gear's levels onto the RB point: the 1-D search along ``P_e* = const``.  ``tau*`` itself is
always a candidate.

Everything is one SX graph calling ``model.step`` once per column (and the battery Function
for ``U_oc``), so the physics stays in the model and a step costs one Function call.  ``x`` and
``u`` are packed by ``model.encoder``.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..models.modes import MARGIN_TOL, SPEED_MARGINS
from ..models.signature import MARGIN_NAMES

OUT_ROWS = ("tau_eR_nm", "engine_on", "fuel_kg", "p_batt_w", "battery_current_a", "p_batt_loss_w",
            "u_oc_v", "soc_next", "p_dyn_loss_w", "r_c")
_SPEED_ROWS = [MARGIN_NAMES.index(n) for n in SPEED_MARGINS]


@dataclass
class CandidateGrid:
    """A built candidate Function for one model.

    Attributes
    ----------
    model : Model
        The controller's internal model (BWD or EXT-BWD).
    n_side : int
        ``m``: torque levels on each side of the RB point (``L = 2 m + 1`` per gear).
    function : casadi.Function
        ``(x, v, p, p_batt_star_w, w, p_low_w) -> (cand[len(OUT_ROWS) x Nc], margins[12 x Nc],
        p_d_w[1 x n], omega_mg_radps[1 x n], tau_star_nm[1 x n])``.
    gear : ndarray of int, shape (Nc,)
        1-based gear of every column.
    engine_on : ndarray of int, shape (Nc,)
    """

    model: object
    n_side: int
    function: ca.Function
    gear: np.ndarray
    engine_on: np.ndarray

    @property
    def n_columns(self) -> int:
        return int(self.gear.size)

    @property
    def n_levels(self) -> int:
        return 2 * self.n_side + 1

    @property
    def engine_off(self) -> slice:
        """The engine-off columns (one per gear, gear order)."""
        return slice(0, self.model.n_gears)

    @property
    def engine_on_columns(self) -> slice:
        """The engine-on columns (gear by gear, torque levels within a gear)."""
        return slice(self.model.n_gears, self.n_columns)

    def engine_off_speed_ok(self, margins: np.ndarray) -> np.ndarray:
        """Per gear: can the M/G turn at this speed with the engine off?  The speed screen of
        :mod:`phev_ocp.models.modes` (``SPEED_MARGINS``, ``MARGIN_TOL``), read from the grid's own
        engine-off columns, which are the screen's points."""
        return np.all(margins[_SPEED_ROWS, self.engine_off] >= -MARGIN_TOL, axis=0)

    def __call__(self, x, v, p, p_batt_star_w: float, w: float, p_low_w: float) -> dict[str, np.ndarray]:
        """Evaluate every candidate; returns named rows (``OUT_ROWS``), ``margins``, ``p_d_w``,
        ``omega_mg_radps``, ``tau_star_nm``."""
        res = self.function(x, v, p, p_batt_star_w, w, p_low_w)
        cand = np.asarray(res[0])
        out = {name: cand[i] for i, name in enumerate(OUT_ROWS)}
        out["margins"] = np.asarray(res[1])
        out["p_d_w"] = np.asarray(res[2]).ravel()
        out["omega_mg_radps"] = np.asarray(res[3]).ravel()
        out["tau_star_nm"] = np.asarray(res[4]).ravel()
        return out


def grid_modes(n_gears: int, n_side: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(engine_on, gear, level)`` of every column: engine off per gear (level 0), then engine on
    per gear and torque level ``-m .. m``."""
    gears = np.arange(1, n_gears + 1)
    levels = np.arange(-n_side, n_side + 1)
    en = np.concatenate([np.zeros(n_gears, int), np.ones(n_gears * levels.size, int)])
    gear = np.concatenate([gears, np.repeat(gears, levels.size)])
    level = np.concatenate([np.zeros(n_gears, int), np.tile(levels, n_gears)])
    return en, gear, level


def candidate_grid(model, n_side: int) -> CandidateGrid:
    """The candidate Function of ``model`` (built once per model and ``n_side``)."""
    return model.memo(("ecms_candidates", int(n_side)), lambda: _build(model, int(n_side)))


def _build(model, m: int) -> CandidateGrid:
    comp = model.components
    enc = model.encoder
    x = ca.SX.sym("x", model.nx)
    v = ca.SX.sym("v", len(model.signature.v))
    p = ca.SX.sym("p", len(model.signature.p))
    p_batt_star = ca.SX.sym("p_batt_star_w")
    w = ca.SX.sym("w")
    p_low = ca.SX.sym("p_low_w")
    soc = enc.split_x(x)["soc"]
    tau_row = enc.u_rows["tau_eR_nm"]

    def column(tau, en, g):
        u = ca.SX(enc.u(0.0, en, g))  # the discrete part, packed by the encoder
        u[tau_row] = tau
        r = model.step(x=x, u=u, v=v, p=p)
        u_oc = model.battery(soc=soc, p_batt_w=r["p_batt_w"])["u_oc_v"]
        rows = [tau, en, r["fuel_kg"], r["p_batt_w"], r["battery_current_a"], r["p_batt_loss_w"],
                u_oc, enc.split_x(r["x_next"])["soc"], r["p_dyn_loss_w"], r["r_c"]]
        return ca.vertcat(*rows), r["margins"], r

    en_cols, gear_cols, level_cols = grid_modes(model.n_gears, m)
    cols, margins = [], []
    per_gear = {}  # gear -> (P_d, omega_MG, tau*, tau_lo, tau_hi), from its engine-off column

    def levels_of(r):
        omega = r["omega_mg_radps"]
        pd = r["tau_is_nm"] * omega  # eq. 3 demand from the model, never re-coded
        om = ca.fmax(omega, 1.0)
        hi = comp.engine_max_torque(omega)
        lo = ca.fmin(p_low / om, hi)
        return pd, omega, ca.fmin(ca.fmax((pd + p_batt_star) / om, lo), hi), lo, hi

    for en, g, j in zip(en_cols.tolist(), gear_cols.tolist(), level_cols.tolist()):
        if not en:
            c, mg, r = column(ca.SX(0), 0.0, g)
            per_gear[g] = levels_of(r)
        else:
            _, _, tstar, lo, hi = per_gear[g]
            if j < 0:
                tau = tstar - w * (tstar - lo) * (-j / m)
            elif j > 0:
                tau = tstar + w * (hi - tstar) * (j / m)
            else:
                tau = tstar
            c, mg, _ = column(tau, 1.0, g)
        cols.append(c)
        margins.append(mg)
    gears = sorted(per_gear)
    f = ca.Function(f"ecms_candidates_{model.name.replace('-', '_')}_{m}",
                    [x, v, p, p_batt_star, w, p_low],
                    [ca.horzcat(*cols), ca.horzcat(*margins),
                     ca.horzcat(*[per_gear[g][0] for g in gears]), ca.horzcat(*[per_gear[g][1] for g in gears]),
                     ca.horzcat(*[per_gear[g][2] for g in gears])],
                    ["x", "v", "p", "p_batt_star_w", "w", "p_low_w"],
                    ["cand", "margins", "p_d_w", "omega_mg_radps", "tau_star_nm"])
    assert len(MARGIN_NAMES) == f.size1_out(1)
    return CandidateGrid(model=model, n_side=m, function=f, gear=gear_cols, engine_on=en_cols)
