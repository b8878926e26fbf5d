"""The backward plant: a planning model's ``step`` (BWD or EXT-BWD) driven with the cycle's
external inputs.

Each step evaluates ``model.step`` at the plant's state, the applied action and the step's
``v_k``, and reports every named output of ``step`` (``REPORTED`` and the rest), its margins and
whether the cycle's demand was saturated in that step.  Where the action cannot deliver a
traction demand within the delivery bounds, the plant delivers what it can: the wheel torque is
cut through the model's brake control and the step is reported as saturated, with its torque
deficit and speed lag (:mod:`.saturation`).  Any other violated margin (the SoC window, a speed
bound) is recorded as it is, and the log says which bound did not hold.

:meth:`BackwardPlant.replay` runs a whole open-loop control sequence in one ``mapaccum`` call
(:func:`rollout`) and gives the same log as stepping it, to round-off.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..errors import InputError
from ..models.signature import MARGIN_NAMES
from .base import Action, Packer, PlantInfo, PlantLog, State, StepReport
from .saturation import deliverable_fraction, delivery_ok, speed_lag_mps


class BackwardPlant:
    """A backward model as a plant (:class:`~.base.Plant`).

    Parameters
    ----------
    model : Model
        BWD or EXT-BWD.
    inputs : ExternalInputs
        The cycle's external inputs for ``model`` (:func:`phev_ocp.models.inputs.external_inputs`).
    p : array_like, optional
        Run-time parameters of ``model`` (default ``model.default_p()``).
    """

    def __init__(self, model, inputs, p=None):
        self.model = model
        self.inputs = inputs
        self.p = model.default_p() if p is None else np.asarray(p, dtype=float)
        enc = model.encoder
        self.info = PlantInfo(
            name=model.name, cycle=inputs.cycle_name, dt_s=float(model.dt_s), n_steps=int(inputs.n_steps),
            margin_names=MARGIN_NAMES, previous_mode_known="gear_prev" in enc.x_rows,
            fuel_density_kg_per_l=float(model.params.engine.fuel_density_kg_per_l),
            speed_deficit_kmh=float(inputs.speed_deficit_kmh), notices=tuple(inputs.notices),
            worst_deficit_step=int(inputs.worst_deficit_step), speed_deficit_tol_kmh=float(inputs.speed_deficit_tol_kmh))
        self._outputs = model.step.name_out()
        self._pack = Packer(enc)
        self._flat, rows = model.memo(("plant_step_flat",), lambda: _flat_step(model))
        self._scalars = [name for name in self._outputs if name not in ("x_next", "margins")]
        self._i_scalars = np.concatenate([np.arange(rows[name].start, rows[name].stop) for name in self._scalars])
        self._margin_rows = rows["margins"]
        self._soc_next_row = rows["x_next"].start + enc.x_rows["soc"].start
        self._brake_row = enc.u_rows["brake_w_nm"].start
        #: a delivery margin below -saturation_tol makes the plant cut the traction demand
        self.saturation_tol = 1e-6

    def reset(self, initial_state: State) -> State:
        """The state at the start of step 0 (``soc`` in (0, 1), a valid gear)."""
        soc, en, g = initial_state.soc, initial_state.engine_on_prev, initial_state.gear_prev
        if not 0.0 < float(soc) < 1.0:
            raise InputError("plant", "initial_state.soc", soc, "a SoC fraction in (0, 1)")
        if en not in (0, 1):
            raise InputError("plant", "initial_state.engine_on_prev", en, "0 or 1")
        if isinstance(g, bool) or int(g) != g or not 1 <= int(g) <= self.model.n_gears:
            raise InputError("plant", "initial_state.gear_prev", g, f"a gear number 1..{self.model.n_gears}")
        return State(float(soc), int(en), int(g))

    def advance(self, state: State, action: Action, k: int) -> StepReport:
        """One ``model.step`` from ``state`` with ``action`` and ``v_k``."""
        x, u, v = self._pack.x(state), self._pack.u(action), self.inputs.v[:, k]
        out = np.asarray(self._flat(x, u, v, self.p)).ravel()
        cut = self._traction_cut(x, u, v, out)
        if cut is not None:  # the action cannot deliver the demand: deliver what it can
            u[self._brake_row] = -(1.0 - cut) * v[0]
            out = np.asarray(self._flat(x, u, v, self.p)).ravel()
        values = dict(zip(self._scalars, out[self._i_scalars].tolist()))
        soc_next = float(out[self._soc_next_row])
        values.update(self._step_inputs(k), soc=float(state.soc), soc_next=soc_next,
                      tau_eR_nm=float(action.tau_eR_nm), engine_on=float(action.engine_on),
                      gear=int(action.gear), **self._cut_report(cut, v, k))
        # eq. 34: the applied mode is the next step's previous mode (EXT-BWD's x_next holds it)
        nxt = State(soc_next, int(action.engine_on), int(action.gear))
        return StepReport(state=nxt, values=values, margins=out[self._margin_rows])

    def _traction_cut(self, x, u, v, out) -> float | None:
        """The fraction of a traction demand the action delivers, when it cannot deliver all of
        it within the delivery bounds (:mod:`.saturation`); None when nothing is cut."""
        if v[0] <= 0 or delivery_ok(out[self._margin_rows], self.saturation_tol)[0]:
            return None
        return deliverable_fraction(self.model, x, u, v, self.p, self.saturation_tol)

    def _cut_report(self, cut, v, k) -> dict:
        if cut is None or cut >= 1.0:
            return {"torque_deficit_nm": 0.0, "speed_lag_kmh": 0.0}
        deficit = (1.0 - cut) * float(v[0])
        return {"saturated": True, "wheel_torque_nm": float(v[0]) - deficit, "torque_deficit_nm": deficit,
                "speed_lag_kmh": 3.6 * speed_lag_mps(self.model, self.inputs, k, deficit)}

    def replay(self, initial_state: State, U: np.ndarray) -> PlantLog:
        """The log of the open-loop controls ``U`` (``nu x n``, columns of ``model.encoder.u``,
        relaxed gear weights allowed) from ``initial_state``, in one batched call."""
        state = self.reset(initial_state)
        enc = self.model.encoder
        U = np.asarray(U, dtype=float)
        n = U.shape[1]
        sim = rollout(self.model, self.inputs, enc.x_of(state), U, p=self.p)
        dec = enc.decode_u(U)
        soc = enc.decode_x(sim["x"])["soc"]
        soc_final = float(enc.decode_x(sim["x_final"])["soc"])
        cols = {name: sim[name] for name in self._outputs if name not in ("x_next", "margins")}
        cols.update(self._step_inputs(slice(0, n)), soc=soc, soc_next=np.append(soc[1:], soc_final),
                    tau_eR_nm=dec["tau_eR_nm"], engine_on=dec["engine_on"], gear=dec["gear"])
        cols.update(self._replayed_cuts(U, n))
        final = state if n == 0 else State(soc_final, int(np.rint(dec["engine_on"][-1])), int(dec["gear"][-1]))
        log = PlantLog(self.info, state)
        log.extend(cols, sim["margins"], final)
        return log

    def _replayed_cuts(self, U: np.ndarray, n: int) -> dict:
        """The traction cuts that ``U``'s brake row carries (what :meth:`advance` reports when it
        cuts): the same columns as a stepped log."""
        tau_w = self.inputs.v[0, :n]
        brake = U[self._brake_row, :n]
        deficit = np.where(tau_w > 0, np.clip(-brake, 0.0, np.maximum(tau_w, 0.0)), 0.0)
        lag = np.zeros(n)
        for k in np.flatnonzero(deficit > 0):
            lag[k] = 3.6 * speed_lag_mps(self.model, self.inputs, int(k), float(deficit[k]))
        return {"torque_deficit_nm": deficit, "speed_lag_kmh": lag, "wheel_torque_nm": tau_w - deficit,
                "saturated": np.asarray(self.inputs.saturated[:n], dtype=bool) | (deficit > 0)}

    def _step_inputs(self, k) -> dict:
        inp = self.inputs
        return {"time_s": inp.time_s[k], "speed_mps": inp.speed_mps[k], "wheel_torque_nm": inp.v[0, k],
                "saturated": inp.saturated[k]}


def rollout(model, inputs, x0, U, p=None) -> dict[str, np.ndarray]:
    """Simulate ``U`` (nu x N) from ``x0`` through ``model.step``; returns named per-step outputs.

    ``x`` in the result is the state at the start of each step (nx x N) and ``x_final`` the last.
    One ``mapaccum`` call over the horizon (built once per model and length).
    """
    n = U.shape[1]
    p = model.default_p() if p is None else np.asarray(p, dtype=float)
    acc = model.memo(("mapaccum", n), lambda: _accumulator(model).mapaccum("rollout", n))
    res = acc(x0=np.asarray(x0, dtype=float), u=U, v=inputs.v[:, :n], p=np.tile(p[:, None], (1, n)))
    out = {k: np.asarray(v) for k, v in res.items()}
    xs = out.pop("x_next_acc")
    out["x"] = np.hstack([np.asarray(x0, dtype=float).reshape(-1, 1), xs[:, :-1]])
    out["x_final"] = xs[:, -1]
    return out


def _mx_step(model):
    """MX symbols ``x, u, v, p`` and ``step``'s named outputs at them (one call node, which a
    ``mapaccum`` or a stacked-output wrapper keeps as one call)."""
    x = ca.MX.sym("x", model.nx)
    u = ca.MX.sym("u", model.nu)
    v = ca.MX.sym("v", len(model.signature.v))
    p = ca.MX.sym("p", len(model.signature.p))
    return x, u, v, p, model.step(x=x, u=u, v=v, p=p)


def _flat_step(model) -> tuple[ca.Function, dict[str, slice]]:
    """``step`` with its outputs stacked in one column (one conversion per call instead of one
    per output), and the rows of every output in it."""
    step = model.step
    x, u, v, p, res = _mx_step(model)
    rows, start = {}, 0
    for i, name in enumerate(step.name_out()):
        rows[name] = slice(start, start + step.size1_out(i))
        start = rows[name].stop
    f = ca.Function(f"{step.name()}_flat", [x, u, v, p], [ca.vertcat(*[res[n] for n in step.name_out()])])
    return f, rows


def _accumulator(model) -> ca.Function:
    x, u, v, p, res = _mx_step(model)
    names = [n for n in model.step.name_out() if n != "x_next"]
    return ca.Function("acc", [x, u, v, p], [res["x_next"]] + [res[n] for n in names],
                       ["x0", "u", "v", "p"], ["x_next_acc"] + names)
