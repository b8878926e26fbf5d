"""Keeping a controller's actions within the plant's bounds, and looking ahead for surges.

Two checks, each one batched CasADi call, both asked of a model's own ``step``:

:class:`BoundsCheck`
    The margins of candidate actions on the *plant's* model from the plant's actual previous
    state.  A controller that plans on BWD (RB+ECMS) does not see EXT-BWD's engine-start torque
    loss ``r_c``; before it applies an action it checks it on the plant's model
    (:meth:`phev_ocp.controllers.ecms.EcmsController.bind_plant`), and where the action fails it
    takes the cheapest of its candidates that passes.
:class:`SurgeCheck`
    For the next ``J`` steps of the preview, per gear: can electric drive deliver the demand, can
    an engine started in that step (from electric drive in the same gear), and can an engine
    that is already running in that gear (full load)?  Before a step that electric drive cannot
    serve, the controller holds a gear from which the engine can start into it, or, where only
    a running engine serves it, keeps or starts the engine now in a gear that serves it: a start
    or a shift in the surge step itself would lose ``r_c`` of the engine torque.  The SoC of the
    coming steps is taken as the current one.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..models.inputs import DELIVERY_BOUNDS
from ..models.modes import SPEED_MARGINS
from ..models.signature import MARGIN_NAMES
from ..plants.base import Packer

_DELIVERY = [MARGIN_NAMES.index(n) for n in DELIVERY_BOUNDS]
_SPEED = [MARGIN_NAMES.index(n) for n in SPEED_MARGINS]
_SOC = [MARGIN_NAMES.index(n) for n in ("soc_min", "soc_max")]


def _margin_function(model) -> ca.Function:
    x, u, v, p, out = model.symbolic_step()
    return ca.Function(f"margins_{model.name.replace('-', '_')}", [x, u, v, p], [out["margins"]])


class BoundsCheck:
    """Margins of actions on ``model`` (the plant's) from a plant state, one call per batch.

    Parameters
    ----------
    model : Model
        The plant's model.
    p : array_like
        The plant's run-time parameters.
    n_columns : int
        The batch size of :meth:`margins_many` (the controller's candidate count).
    """

    def __init__(self, model, p, n_columns: int):
        self.model = model
        self.p = np.asarray(p, dtype=float)
        self.n_columns = int(n_columns)
        self._pack = Packer(model.encoder)
        f = model.memo(("margins_only",), lambda: _margin_function(model))
        self._one = f
        self._many = model.memo(("margins_only", self.n_columns), lambda: f.map(self.n_columns))
        self._tau_row = model.encoder.u_rows["tau_eR_nm"].start
        self._U = {}

    def margins_one(self, state, action) -> np.ndarray:
        """``(12,)`` margins of one action."""
        return np.asarray(self._one(self._pack.x(state), self._pack.u(action), self._v, self.p)).ravel()

    def margins_many(self, state, tau_eR_nm, engine_on, gear) -> np.ndarray:
        """``(12, n_columns)`` margins of the candidate columns."""
        key = (engine_on.tobytes(), gear.tobytes())
        U = self._U.get(key)
        if U is None:
            U = self._U[key] = self.model.encoder.u(np.zeros(gear.size), engine_on, gear)
        U = U.copy()
        U[self._tau_row] = tau_eR_nm
        return np.asarray(self._many(self._pack.x(state), U, self._v, self.p))

    def at(self, v) -> "BoundsCheck":
        """Set the step's external inputs ``v`` (3,) for the next calls."""
        self._v = np.asarray(v, dtype=float)
        return self


def delivery_violation(margins: np.ndarray, tol: float) -> np.ndarray:
    """Per column: the summed violation of the delivery bounds, +inf where a speed bound fails
    (no torque cut by the plant restores a speed)."""
    m = np.asarray(margins)
    viol = np.sum(np.maximum(-m[_DELIVERY], 0.0), axis=0)
    speed_bad = np.any(m[_SPEED] < -tol, axis=0)
    return np.where(speed_bad, np.inf, viol)


def soc_window_violation(margins: np.ndarray) -> np.ndarray:
    """Per column: how far the next SoC lies outside the SoC window (0 inside)."""
    m = np.asarray(margins)
    return np.sum(np.maximum(-m[_SOC], 0.0), axis=0)


def _surge_function(model, n_steps: int) -> ca.Function:
    """``(soc, V[3 x J], p) -> min delivery margin [3 x (G J)]``: rows electric, start, running."""
    enc = model.encoder
    G = model.n_gears
    soc = ca.SX.sym("soc")
    V = ca.SX.sym("v", 3, n_steps)
    p = ca.SX.sym("p", len(model.signature.p))
    soc_row = enc.x_rows["soc"].start
    tau_row = enc.u_rows["tau_eR_nm"].start

    def x_of(en_prev, g):
        x = ca.SX(enc.x(0.0, en_prev, g))
        x[soc_row] = soc
        return x

    def worst(r):
        return ca.mmin(r["margins"][_DELIVERY])

    rows = [[], [], []]
    for j in range(n_steps):
        v = V[:, j]
        for g in range(1, G + 1):
            r_el = model.step(x=x_of(0, g), u=ca.SX(enc.u(0.0, 0, g)), v=v, p=p)
            # the full-load torque at this gear's speed: the model's "as if on" margin at tau_eR = 0
            tmax = ca.fmax(r_el["engine_on_torque_max_nm"], 0.0)
            u_on = ca.SX(enc.u(0.0, 1, g))
            u_on[tau_row] = tmax
            r_start = model.step(x=x_of(0, g), u=u_on, v=v, p=p)
            r_run = model.step(x=x_of(1, g), u=u_on, v=v, p=p)
            speed_on = ca.mmin(r_run["margins"][_SPEED])
            rows[0].append(worst(r_el))
            rows[1].append(ca.fmin(worst(r_start), speed_on))
            rows[2].append(ca.fmin(worst(r_run), speed_on))
    out = ca.vertcat(*[ca.horzcat(*r) for r in rows])
    return ca.Function(f"surge_{model.name.replace('-', '_')}_{n_steps}", [soc, V, p], [out])


class SurgeCheck:
    """Which of the next ``n_steps`` preview steps electric drive cannot serve, and how they can be.

    Parameters
    ----------
    model : Model
        The model whose bounds count (the plant's when the controller knows it).
    p : array_like
        Its run-time parameters.
    n_steps : int
        ``J``: preview steps ``k+1 .. k+J`` checked.
    tol : float
        Margin tolerance.
    """

    def __init__(self, model, p, n_steps: int, tol: float = 1e-6):
        self.n_steps = int(n_steps)
        self.p = np.asarray(p, dtype=float)
        self.tol = float(tol)
        self.n_gears = model.n_gears
        self._f = model.memo(("surge_check", self.n_steps), lambda: _surge_function(model, self.n_steps))

    def plan(self, soc: float, v_ahead: np.ndarray):
        """The first coming step that electric drive cannot serve in any gear, and how it can be.

        Returns
        -------
        None or (j, start_gears, run_gears)
            ``j`` in ``1..J``; per gear (bool, shape ``(n_gears,)``), whether an engine started in
            that step from electric drive in the same gear delivers the demand, and whether an
            engine already running in that gear does.  None when electric drive serves every
            step ahead (or the demand is not traction).
        """
        m = np.asarray(self._f(soc, v_ahead, self.p)).reshape(3, self.n_steps, self.n_gears) >= -self.tol
        need = ~m[0].any(axis=1) & (np.asarray(v_ahead)[0] > 0)
        if not need.any():
            return None
        j = int(np.argmax(need))
        return j + 1, m[1, j], m[2, j]
