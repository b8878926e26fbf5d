"""External inputs ``v_k = (tau_w,k, omega_w,k, omega_w,k-1)`` of eq. 33 from a driving cycle.

Discretisation: step ``k`` runs from sample ``k`` to sample ``k+1`` (``N = n_samples - 1``
steps).  The speed of step ``k`` is the mean of its two samples and its acceleration the
difference quotient, so the distance of the steps equals the cycle's trapezoidal distance.

Where a cycle asks for more wheel torque than the powertrain can deliver at that speed, the
demand is saturated at the limit (the paper's driver model saturates ``tau_wd`` the same way),
the achieved speed then lags the cycle, and the deficit is reported; no step is dropped.
The limit is asked of the model's own ``step`` (eq. 3, the engine and M/G full-load curves, the
battery current limits and, for EXT-BWD, the connected engine's inertia), and the engine's usable
speed range is the one of its full-load curve.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .components import Components
from .modes import MARGIN_TOL
from .powertrain import Model, build_model
from .signature import MARGIN_NAMES


@dataclass(frozen=True)
class ExternalInputs:
    """Per-step external inputs of one cycle for one model.

    Attributes
    ----------
    v : ndarray, shape (3, N)
        Rows ``tau_w_nm``, ``omega_w_radps``, ``omega_w_prev_radps``.
    time_s : ndarray, shape (N,)
        Start time of each step.
    speed_mps, accel_mps2, grade_rad, m_add_kg : ndarray, shape (N,)
        Achieved mean speed, acceleration, grade and the rotating-mass term of each step.
    demand_tau_w_nm : ndarray, shape (N,)
        Wheel torque the cycle asked for (before saturation).
    saturated : ndarray of bool, shape (N,)
        Steps where the demand was cut to the powertrain limit.
    speed_deficit_kmh : float
        Largest lag of the achieved speed behind the cycle.
    worst_deficit_step : int
        The step at whose end that lag occurs.
    speed_deficit_tol_kmh : float
        The largest lag a run may have and still be ``ok`` (the problem's
        ``max_speed_deficit_kmh``); beyond it a Result is ``infeasible``.
    """

    cycle_name: str
    v: np.ndarray
    time_s: np.ndarray
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    grade_rad: np.ndarray
    m_add_kg: np.ndarray
    demand_tau_w_nm: np.ndarray
    saturated: np.ndarray
    speed_deficit_kmh: float
    distance_km: float
    notices: tuple = field(default=())
    worst_deficit_step: int = 0
    speed_deficit_tol_kmh: float = 2.0

    @property
    def n_steps(self) -> int:
        return self.v.shape[1]

    @property
    def n_saturated(self) -> int:
        return int(self.saturated.sum())

    def window(self, start: int, length: int) -> np.ndarray:
        """``v`` for steps ``start .. start+length-1``, padded with the last step (MPC preview)."""
        idx = np.minimum(np.arange(start, start + length), self.n_steps - 1)
        return self.v[:, idx]


# ------------------------------------------------------------------------------------------
# Powertrain wheel-torque limit, asked of the model itself
# ------------------------------------------------------------------------------------------
#: the bounds that decide whether a wheel torque can be delivered at all (SoC bounds excluded:
#: they are the solver's business, not the step's)
DELIVERY_BOUNDS = tuple(n for n in MARGIN_NAMES if not n.startswith("soc_"))


class DeliveryCheck:
    """Can the powertrain deliver ``tau_w`` at ``omega_w``?  Asked of the model's ``step``.

    For every gear, two candidates are evaluated in one batched call: engine on at full load with
    no transient (previous state = same gear, engine on: the best case EXT-BWD allows, which includes
    the connected engine's inertia), and electric drive.  A demand is deliverable when any candidate
    satisfies every bound of ``DELIVERY_BOUNDS`` (M/G torque and speed, engine speed, battery current
    at ``soc_reference``).  The low SoC end of the window is the reference: it has the lowest
    voltage, so what is deliverable there is deliverable at any SoC of the window.
    """

    def __init__(self, model: Model, soc_reference: float | None = None):
        self.model = model
        n = model.n_gears
        soc = model.params.battery.soc_min_fraction if soc_reference is None else soc_reference
        gears = np.r_[np.arange(1, n + 1), np.arange(1, n + 1)]
        engine = np.r_[np.ones(n), np.zeros(n)]
        self.X = model.encoder.x(np.full(2 * n, soc), engine, gears)
        self.U = model.encoder.u(np.zeros(2 * n), engine, gears)
        self.engine = engine.astype(bool)
        self.omega_factor = model.params.vehicle.final_drive_ratio * model.components.ratios[gears - 1]
        self.rows = [MARGIN_NAMES.index(b) for b in DELIVERY_BOUNDS]
        self.p = model.default_p()
        self._tau_row = model.encoder.u_rows["tau_eR_nm"].start
        self._margins = model.memo(("delivery_margins",), lambda: _delivery_evaluator(model, self.rows))

    def __call__(self, tau_w: float, omega_w: float, omega_w_prev: float) -> bool:
        return bool(self.many([tau_w], [omega_w], [omega_w_prev])[0])

    def many(self, tau_w, omega_w, omega_w_prev, chunk: int = 8192) -> np.ndarray:
        """:meth:`__call__` for many steps at once (batched, ``chunk`` steps per call)."""
        tau_w, omega_w, omega_w_prev = (np.asarray(a, dtype=float).ravel() for a in (tau_w, omega_w, omega_w_prev))
        n, c = tau_w.size, self.U.shape[1]
        out = np.zeros(n, dtype=bool)
        for s0 in range(0, n, chunk):
            sl = slice(s0, min(s0 + chunk, n))
            m = sl.stop - sl.start
            w = np.repeat(omega_w[sl], c)
            U = np.tile(self.U, (1, m))
            tmax_f = self.model.memo(("engine_max_torque_map", m * c),
                                     lambda: self.model.components.engine_max_torque.map(m * c))
            tmax = np.asarray(tmax_f(np.tile(self.omega_factor, m) * w)).ravel()
            U[self._tau_row] = np.where(np.tile(self.engine, m), tmax, 0.0)
            V = np.column_stack([np.repeat(tau_w[sl], c), w, np.repeat(omega_w_prev[sl], c)])
            (marg,) = self._margins((self.X.T, np.tile(np.arange(c), m)), U.T, V, self.p)
            out[sl] = np.any(np.all(marg.reshape(m, c, -1) >= -1e-9, axis=2), axis=1)
        return out


def _delivery_evaluator(model: Model, rows: list[int]):
    """The delivery bounds' margins of ``step`` alone, compiled (:class:`~phev_ocp.codegen.ColumnEvaluator`)."""
    import casadi as ca

    from ..codegen import ColumnEvaluator

    x, u, v, p = (ca.SX.sym(n, k) for n, k in (("x", model.nx), ("u", model.nu), ("v", 3),
                                                ("p", len(model.signature.p))))
    margins = model.step(x=x, u=u, v=v, p=p)["margins"][rows]
    return ColumnEvaluator(ca.Function(f"delivery_margins_{model.name.replace('-', '_')}", [x, u, v, p], [margins]),
                           "inputs")


# ------------------------------------------------------------------------------------------
# Shift map h_hat(omega_w, tau_wd) for m_add (eq. 30), from eq. 9 on the BWD model
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ShiftMap:
    """Electric-drive gear map: ``gear[i, j]`` (1-based) at ``omega_w[i]``, ``tau_w[j]``."""

    omega_w_radps: np.ndarray
    tau_w_nm: np.ndarray
    gear: np.ndarray
    ratios: np.ndarray

    def lookup(self, omega_w, tau_w) -> np.ndarray:
        """Gear ratio h_hat at the nearest grid node (the map is discrete-valued)."""
        i = np.clip(np.rint(np.interp(omega_w, self.omega_w_radps, np.arange(self.omega_w_radps.size))), 0,
                    self.omega_w_radps.size - 1).astype(int)
        j = np.clip(np.rint(np.interp(tau_w, self.tau_w_nm, np.arange(self.tau_w_nm.size))), 0,
                    self.tau_w_nm.size - 1).astype(int)
        return self.ratios[self.gear[i, j] - 1]


def build_shift_map(bwd: Model, n_speed: int = 61, n_torque: int = 81, soc: float = 0.5) -> ShiftMap:
    """Minimise eq. 9, ``P_batt + I^2 R``, over gears with the engine off, on a grid.

    Every (speed, torque, gear) point is one column of a single batched call of the BWD
    ``step``.  Infeasible gears (M/G torque or speed limits) get an infinite cost; where no gear
    is feasible electrically, the gear with the largest M/G torque margin is taken.
    """
    comp = bwd.components
    n = bwd.n_gears
    w_max = comp.omega_mg_max / (comp.params.vehicle.final_drive_ratio * comp.ratios[-1])
    ws = np.linspace(0.0, w_max, n_speed)
    ts = np.linspace(-25000.0, 25000.0, n_torque)
    W, T, G = np.meshgrid(ws, ts, np.arange(n), indexing="ij")
    cols = W.size
    u = np.zeros((bwd.nu, cols))
    u[2 + G.ravel(), np.arange(cols)] = 1.0
    v = np.vstack([T.ravel(), W.ravel(), W.ravel()])
    x = np.full((1, cols), soc)
    res = bwd.evaluate(x, u, v)
    cost = res["p_batt_w"].ravel() + res["p_batt_loss_w"].ravel()
    m = res["margins"]
    tq = m[MARGIN_NAMES.index("mg_torque_max_nm")]
    sp = m[MARGIN_NAMES.index("mg_speed_max_radps")]
    # the map's top speed runs the top gear exactly at the M/G's limit: a margin of -6e-14 there is
    # round-off, not overspeed (without the tolerance no gear qualified and the fallback took gear 1)
    feasible = (tq >= -MARGIN_TOL) & (sp >= -MARGIN_TOL)
    cost = np.where(feasible, cost, np.inf).reshape(W.shape)
    fallback = np.where(sp >= -MARGIN_TOL, tq, -np.inf).reshape(W.shape)
    gear = np.where(np.isfinite(cost).any(axis=2), np.argmin(cost, axis=2), np.argmax(fallback, axis=2)) + 1
    return ShiftMap(ws, ts, gear.astype(int), comp.ratios.copy())


# ------------------------------------------------------------------------------------------
#: Default of a problem's ``max_speed_deficit_kmh``.
DEFAULT_SPEED_DEFICIT_TOL_KMH = 2.0


def external_inputs(model: Model, cycle, soc_reference: float | None = None,
                    speed_deficit_tol_kmh: float = DEFAULT_SPEED_DEFICIT_TOL_KMH) -> ExternalInputs:
    """Compute ``v_k`` for every step of ``cycle`` (a :class:`phev_ocp.cycles.Cycle`).

    For EXT-BWD with ``transient.include_m_add_flag = 1`` the wheel torque includes the
    rotating-mass term of eq. 30 with the gear ``h_hat`` of the electric shift map.  Deliverability
    is judged by :class:`DeliveryCheck` at ``soc_reference`` (default: the bottom of the SoC window).
    """
    comp = model.components
    prm = model.params
    dt = model.dt_s
    rw = prm.vehicle.wheel_radius_m
    speed = np.asarray(cycle.speed_mps, dtype=float)
    grade_s = np.asarray(cycle.grade_rad, dtype=float)
    notices = list(getattr(cycle, "notices", ()))
    if speed.size > 1 and abs(cycle.dt_s - dt) > 1e-9:
        # the cycle must be loaded at the model's step (load_cycle(..., dt_s)): resampling here
        # from the file would undo whatever the caller did to it (a horizon cut)
        from ..errors import InputError
        raise InputError(cycle.source or cycle.name, "time step", cycle.dt_s,
                         f"the model's time step {dt:g} s (load the cycle with dt_s={dt:g})")
    n = speed.size - 1
    grade = 0.5 * (grade_s[:-1] + grade_s[1:])
    use_m_add = model.extended and prm.transient.include_m_add_flag > 0
    # kept with the model: a sweep's runs on one model build the BWD model and its map once
    shift_map = model.memo(("electric_shift_map",), lambda: build_shift_map(build_model("bwd", prm, dt))) \
        if use_m_add else None
    road = comp.road_load
    deliverable = DeliveryCheck(model, soc_reference)

    def torque(v0, a, k):
        vm = v0 + 0.5 * a * dt
        t0 = float(road(vm, a, grade[k], 0.0))
        ma = 0.0
        if use_m_add:
            ma = float(comp.m_add_kg(shift_map.lookup(vm / rw, t0)))
        return float(road(vm, a, grade[k], ma)), vm, ma

    def ok(t, vm, v_prev):
        return t <= 0 or deliverable(t, vm / rw, v_prev / rw)

    # Pass 1, in batches: every step as if the cycle's speed were achieved.  Only where that
    # cannot be delivered does the achieved speed part from the cycle's; those stretches are
    # walked step by step below, until the achieved speed is back on the cycle.
    achieved = speed.copy()
    accel = np.diff(speed) / dt
    vm0 = speed[:-1] + 0.5 * accel * dt
    m_add = np.zeros(n)
    tau = np.zeros(n)
    if n:
        road_n = road.map(n)
        tau = np.asarray(road_n(vm0, accel, grade, m_add)).ravel()
        if use_m_add:
            m_add = np.asarray(comp.m_add_kg(shift_map.lookup(vm0 / rw, tau)), dtype=float).ravel()
            tau = np.asarray(road_n(vm0, accel, grade, m_add)).ravel()
    demand = tau.copy()
    v_prev0 = np.concatenate([vm0[:1], 0.5 * (speed[:-2] + speed[1:-1])]) if n else np.zeros(0)
    positive = np.flatnonzero(tau > 0)
    bad = positive[~deliverable.many(tau[positive], vm0[positive] / rw, v_prev0[positive] / rw)]
    sat = np.zeros(n, dtype=bool)

    from ..progress import progress

    # long saturated stretches take seconds: show it (short ones would only flicker)
    walk = progress(total=len(bad), desc=f"{cycle.name}: saturated steps", mininterval=0.5) if len(bad) > 100 else None
    k_done = 0  # steps before k_done are final
    for k_bad in bad:
        if walk is not None:
            walk.update(1)
        if k_bad < k_done:
            continue
        k = int(k_bad)
        while k < n:
            a = (speed[k + 1] - achieved[k]) / dt
            t, vm, ma = torque(achieved[k], a, k)
            demand[k] = t
            v_prev = 0.5 * (achieved[k - 1] + achieved[k]) if k > 0 else vm
            if not ok(t, vm, v_prev):
                # bisection on the acceleration: the largest one the powertrain can deliver
                lo, hi = min(0.0, a), a
                for _ in range(30):
                    mid = 0.5 * (lo + hi)
                    tm, vmm, _ = torque(achieved[k], mid, k)
                    if ok(tm, vmm, v_prev):
                        lo = mid
                    else:
                        hi = mid
                a = lo
                t, vm, ma = torque(achieved[k], a, k)
                sat[k] = True
            achieved[k + 1] = max(achieved[k] + a * dt, 0.0)
            tau[k], accel[k], m_add[k] = t, (achieved[k + 1] - achieved[k]) / dt, ma
            k += 1
            # back on the cycle for two samples: from step k on, pass 1 assumed the right state
            if abs(achieved[k] - speed[k]) <= 1e-12 and abs(achieved[k - 1] - speed[k - 1]) <= 1e-12:
                achieved[k] = speed[k]
                break
        k_done = k
    if walk is not None:
        walk.close()
    v_mean = 0.5 * (achieved[:-1] + achieved[1:])
    omega = v_mean / rw
    omega_prev = np.concatenate([[omega[0] if n else 0.0], omega[:-1]])
    lag = speed - achieved
    deficit = float(np.max(lag) * 3.6) if n else 0.0
    worst = int(max(np.argmax(lag) - 1, 0)) if n else 0  # the step that ends at that sample
    if sat.any():
        notices.append(f"{cycle.name}: {int(sat.sum())} steps asked for more wheel torque than the powertrain "
                       f"delivers; saturated at the limit, largest speed deficit {deficit:.2f} km/h")
    for a in (tau, omega, omega_prev):
        a.flags.writeable = False
    return ExternalInputs(
        cycle_name=cycle.name, v=np.vstack([tau, omega, omega_prev]),
        time_s=np.asarray(cycle.time_s[:-1], dtype=float), speed_mps=v_mean, accel_mps2=accel,
        grade_rad=grade, m_add_kg=m_add, demand_tau_w_nm=demand, saturated=sat,
        speed_deficit_kmh=max(deficit, 0.0), distance_km=float(np.sum(v_mean) * dt / 1000.0),
        notices=tuple(notices), worst_deficit_step=worst, speed_deficit_tol_kmh=float(speed_deficit_tol_kmh))


def point_inputs(model: Model, speed_kmh: float, speed_prev_kmh: float | None = None,
                 accel_mps2: float | None = None, grade_pct: float = 0.0,
                 tau_w_nm: float | None = None) -> np.ndarray:
    """External inputs ``v = (tau_w, omega_w, omega_w_prev)`` of one step from a vehicle state.

    The previous speed and the acceleration imply each other over the model's step
    (``accel = (speed - speed_prev) / T_d``; both absent: steady speed).  The wheel torque is
    the road load of eq. 1 (without eq. 30's rotating masses) unless ``tau_w_nm`` is given.
    """
    dt = model.dt_s
    rw = model.params.vehicle.wheel_radius_m
    if speed_prev_kmh is None:
        speed_prev_kmh = speed_kmh - (accel_mps2 or 0.0) * 3.6 * dt
    if accel_mps2 is None:
        accel_mps2 = (speed_kmh - speed_prev_kmh) / 3.6 / dt
    grade = float(np.arctan(grade_pct / 100.0))
    if tau_w_nm is None:
        tau_w_nm = float(model.components.road_load(speed_kmh / 3.6, accel_mps2, grade, 0.0))
    return np.array([tau_w_nm, speed_kmh / 3.6 / rw, speed_prev_kmh / 3.6 / rw])
