"""CasADi building blocks of the powertrain: maps, road load, transmission, battery.

Every equation of the paper lives in exactly one function here or in
:mod:`phev_ocp.models.powertrain`.  Maps are CasADi interpolants:

* 2-D engine fuel map and M/G electric-power map: ``bspline`` (cubic).  Their gradients are
  continuous, which IPOPT needs; the source data are smooth measured/scaled maps, so a cubic
  spline through the nodes does not ring.
* 1-D limit curves (full load, drag, M/G torque limits) and battery OCV/R: linear (``casadi.pw_lin``).  The limit
  curves have corners (the 918 Nm plateau, the 150 kW hyperbola) where a cubic spline would
  overshoot the data and promise torque that is not there; OCV has a steep knee below 10 % SoC.
  Linear interpolation is exact at the nodes and never exceeds the table.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from ..params import Curve, Grid2D, VehicleParamSet

RPM = np.pi / 30.0  # rad/s per rpm
DISCRIMINANT_FLOOR_V2 = 1e-6  # battery: floor under the square root of eq. 6 (see ``battery``)


def softplus(u, width: float):
    """``width * ln(1 + exp(u / width))``: a smooth ``max(u, 0)``.  The two branches are the same
    function (so every derivative is right at u = 0 too); each exponent is <= 0, so it never
    overflows."""
    return ca.if_else(u > 0, u + width * ca.log1p(ca.exp(-u / width)), width * ca.log1p(ca.exp(u / width)))


def _interp1(name: str, curve: Curve, xscale: float = 1.0, yscale: float = 1.0,
             kink_width: float = 0.0) -> ca.Function:
    # CasADi's piecewise-linear SX expression rather than a linear ``interpolant``: the same
    # interpolation (to round-off), but inlined into the step's graph, so derivatives need no
    # call into an interpolant per direction (the NLP's Hessian made ~120 such calls per step).
    x = ca.SX.sym("x")
    xs = np.asarray(curve.x, float) * xscale
    ys = np.asarray(curve.y, float) * yscale
    if kink_width == 0.0 or xs.size <= 2:
        return ca.Function(name, [x], [ca.pw_lin(x, ca.DM(xs), ca.DM(ys))])
    # the same line segments as a sum of hinges, each corner rounded by a softplus of width
    # kink_width * (shortest segment); extrapolated like pw_lin, with the end slopes
    slopes = np.diff(ys) / np.diff(xs)
    width = kink_width * float(np.min(np.diff(xs)))
    expr = ys[0] + slopes[0] * (x - xs[0])
    for i in range(1, xs.size - 1):
        expr = expr + (slopes[i] - slopes[i - 1]) * softplus(x - xs[i], width)
    return ca.Function(name, [x], [expr])


def _interp2(name: str, grid: Grid2D, xscale: float, yscale: float, zscale: float) -> ca.Function:
    # CasADi expects column-major (first axis fastest) values.
    return ca.interpolant(name, "bspline", [np.asarray(grid.x) * xscale, np.asarray(grid.y) * yscale],
                          (np.asarray(grid.z) * zscale).ravel(order="F"))


def clamp(x, lo: float, hi: float, width: float = 0.0):
    """Clamp an interpolant argument to its table range (the tables are not extrapolated).
    With ``width`` > 0 (in the units of ``x``) both corners are rounded by a softplus."""
    if width == 0.0:
        return ca.fmin(ca.fmax(x, lo), hi)
    return lo + softplus(x - lo, width) - softplus(x - hi, width)


def _step(nodes, kink_width: float, scale: float = 1.0) -> float:
    """Rounding width of a table axis: kink_width times its shortest step."""
    return kink_width * float(np.min(np.diff(np.asarray(nodes, float)))) * scale


def _clamped_curve(name: str, curve: Curve, in_name: str, out_name: str, kink_width: float = 0.0) -> ca.Function:
    """A linear 1-D map of speed [rad/s] (table in rpm), held constant outside the table."""
    raw = _interp1(name + "_raw", curve, RPM, kink_width=kink_width)
    w = ca.SX.sym(in_name)
    return ca.Function(name, [w], [raw(clamp(w, curve.x[0] * RPM, curve.x[-1] * RPM, _step(curve.x, kink_width, RPM)))],
                       [in_name], [out_name])


@dataclass(frozen=True)
class ClampedMap:
    """A bspline 2-D map of (speed [rad/s], torque [N m]) whose arguments are clamped to its table.

    ``function`` is the map as used by the model; ``raw`` is the bare interpolant of the clamped
    argument vector and :meth:`arguments` the clamp, so that a consumer can treat the interpolant
    as one opaque node (the NLP's Hessian does, see :mod:`phev_ocp.ocp.derivatives`).
    """

    name: str
    grid: Grid2D
    raw: ca.Function
    in_names: tuple
    out_name: str
    kink_width: float = 0.0

    def arguments(self, w, t):
        """The interpolant's argument: ``(w, t)`` clamped to the table (a 2-vector)."""
        g, k = self.grid, self.kink_width
        return ca.vertcat(clamp(w, g.x[0] * RPM, g.x[-1] * RPM, _step(g.x, k, RPM)),
                          clamp(t, g.y[0], g.y[-1], _step(g.y, k)))

    @cached_property
    def function(self) -> ca.Function:
        w, t = ca.SX.sym(self.in_names[0]), ca.SX.sym(self.in_names[1])
        return ca.Function(self.name, [w, t], [self.raw(self.arguments(w, t))], list(self.in_names), [self.out_name])


def _clamped_map(name: str, grid: Grid2D, zscale: float, in_names: list[str], out_name: str,
                 kink_width: float = 0.0) -> ClampedMap:
    return ClampedMap(name, grid, _interp2(name + "_raw", grid, RPM, 1.0, zscale), tuple(in_names), out_name,
                      kink_width)


@dataclass
class Components:
    """SI-unit CasADi maps and constants derived once from a :class:`VehicleParamSet`.

    ``kink_width`` = 0 (the model) interpolates the 1-D curves linearly and clamps map arguments
    to their tables.  A consumer that needs continuous second derivatives (the NLP's lifted
    relaxation, docs/nlp.md "Rounded table corners") builds its own ``Components`` with ``kink_width`` > 0: the same
    tables, with every corner of a 1-D curve and every clamp of a map argument rounded by a
    softplus whose width is kink_width times the shortest step of that table axis.
    """

    params: VehicleParamSet
    kink_width: float = 0.0

    # ---- constants ---------------------------------------------------------------------
    @cached_property
    def ratios(self) -> np.ndarray:
        return np.asarray(self.params.gearbox.gear_ratios, dtype=float)

    @cached_property
    def gearbox_eff(self) -> np.ndarray:
        gb = self.params.gearbox
        # the direct gear (ratio 1) bypasses the gear meshes
        return np.where(np.isclose(self.ratios, 1.0), gb.efficiency_direct_eff, gb.efficiency_indirect_eff)

    @cached_property
    def range_ratio_per_gear(self) -> np.ndarray:
        gb = self.params.gearbox
        return np.asarray([gb.range_ratios[r - 1] for r in gb.range_positions], dtype=float)

    @property
    def omega_idle(self) -> float:
        return self.params.engine.idle_speed_rpm * RPM

    @property
    def omega_e_max(self) -> float:
        return self.params.engine.max_speed_rpm * RPM

    @property
    def omega_mg_max(self) -> float:
        return self.params.mg.max_speed_rpm * RPM

    @property
    def i_mg1(self) -> float:
        """M/G rotor + clutch disc + input shaft: what the splitter synchronizer slips (eq. 26)."""
        i = self.params.inertias
        return self.params.mg.inertia_kgm2 + i.clutch_disc_kgm2 + i.input_shaft_kgm2

    @property
    def i_mg3(self) -> float:
        """I_MG1 + countershaft: what the M/G speeds up for an m-gear change (eq. 28)."""
        return self.i_mg1 + self.params.inertias.countershaft_kgm2

    @cached_property
    def i_mg2_at_mainshaft(self) -> np.ndarray:
        """Per target gear, I_MG3 reflected to the mainshaft plus the mainshaft itself (eq. 27)."""
        upstream = self.ratios / self.range_ratio_per_gear  # input speed / mainshaft speed
        return self.i_mg3 * upstream ** 2 + self.params.inertias.mainshaft_kgm2

    # ---- maps --------------------------------------------------------------------------
    MAP_NAMES = ("fuel_map", "mg_electric_power")

    @cached_property
    def maps(self) -> dict[str, ClampedMap]:
        """The 2-D maps by name (``MAP_NAMES``); ``fuel_map`` and ``mg_electric_power`` are their
        ``function``."""
        return {
            "fuel_map": _clamped_map("fuel_map", self.params.engine.fuel_map_g_per_h, 1e-3 / 3600.0,
                                     ["omega_e_radps", "tau_e_nm"], "fuel_kg_per_s", self.kink_width),
            "mg_electric_power": _clamped_map("mg_electric_power", self.params.mg.electric_power_kw, 1e3,
                                              ["omega_mg_radps", "tau_mg_nm"], "p_el_w", self.kink_width),
        }

    @cached_property
    def fuel_map(self) -> ca.Function:
        """Fuel mass flow [kg/s] of (omega_e [rad/s], tau_e [N m]); eq. 4 as a flow map."""
        return self.maps["fuel_map"].function

    @cached_property
    def engine_max_torque(self) -> ca.Function:
        return _clamped_curve("engine_max_torque", self.params.engine.full_load_torque_nm,
                              "omega_e_radps", "tau_e_max_nm", self.kink_width)

    @property
    def engine_torque_ceiling_nm(self) -> float:
        """The largest full-load torque at any speed: a bound that the full-load margin implies
        for every gear mix (the curve is piecewise linear, so its maximum is a table node)."""
        return float(np.max(self.params.engine.full_load_torque_nm.y))

    @cached_property
    def engine_drag_torque(self) -> ca.Function:
        # Below the first table speed (idle) the drag is held at its idle value.
        return _clamped_curve("engine_drag_torque", self.params.engine.drag_torque_nm,
                              "omega_e_radps", "tau_drag_nm", self.kink_width)

    @cached_property
    def mg_torque_limits(self) -> ca.Function:
        mg = self.params.mg
        k = self.kink_width
        hi = _interp1("mg_tmax_raw", mg.max_motor_torque_nm, RPM, kink_width=k)
        lo = _interp1("mg_tmin_raw", mg.max_generator_torque_nm, RPM, kink_width=k)
        w = ca.SX.sym("omega_mg")
        wc = clamp(w, mg.max_motor_torque_nm.x[0] * RPM, mg.max_motor_torque_nm.x[-1] * RPM,
                   _step(mg.max_motor_torque_nm.x, k, RPM))
        return ca.Function("mg_torque_limits", [w], [hi(wc), lo(wc)], ["omega_mg_radps"],
                           ["tau_mg_max_nm", "tau_mg_min_nm"])

    @cached_property
    def mg_electric_power(self) -> ca.Function:
        """Electric power [W] at the inverter DC side of (omega, tau); replaces eta^k_b of eq. 7."""
        return self.maps["mg_electric_power"].function

    # ---- battery (eq. 6) -----------------------------------------------------------------
    @cached_property
    def battery(self) -> ca.Function:
        """Battery quantities of eq. 6, time-free: the current and the SoC rate.

        Inputs ``(soc, p_batt_w)``; outputs ``current_a, u_oc_v, r_ohm, discriminant_v2,
        soc_rate_per_s`` (dSoC/dt = -I / Q).  A discretised model integrates the rate over its
        step (:func:`phev_ocp.models.powertrain.build_model`); a forward model inside an ODE.
        """
        b = self.params.battery
        n = b.cells_in_series_count
        k = self.kink_width
        ocv = _interp1("cell_ocv", b.cell_ocv_v, kink_width=k)
        res = _interp1("cell_r", b.cell_resistance_ohm, kink_width=k)
        soc, p = ca.SX.sym("soc"), ca.SX.sym("p_batt_w")
        s = clamp(soc, b.cell_ocv_v.x[0], b.cell_ocv_v.x[-1], _step(b.cell_ocv_v.x, k))
        u_oc = n * ocv(s)
        r = n * res(s) + b.interconnect_resistance_ohm
        disc = u_oc ** 2 - 4.0 * r * p
        # fmax keeps the square root real where the bound "discriminant >= 0" is violated; the
        # margin reports the violation, so consumers never see NaN.  The floor is 1 mV^2 rather
        # than 0 so that the derivative stays finite there too (sqrt'(0) * 0 is NaN, which stops
        # IPOPT at a trial point); it moves the current by < 1e-3 V / 2R, only where the margin is
        # below 1e-6 V^2.
        current = (u_oc - ca.sqrt(ca.fmax(disc, DISCRIMINANT_FLOOR_V2))) / (2.0 * r)
        rate = -current / b.capacity_c
        return ca.Function("battery", [soc, p], [current, u_oc, r, disc, rate],
                           ["soc", "p_batt_w"],
                           ["current_a", "u_oc_v", "r_ohm", "discriminant_v2", "soc_rate_per_s"])

    # ---- transmission (eq. 3) --------------------------------------------------------------
    def input_shaft_torque(self, tau_w, omega_w):
        """Per-gear input-shaft torque demand (eq. 3), a length-n column.

        ``eta^k_t`` divides in traction and multiplies in braking; ``P_0(omega_w)/omega_w`` is written
        as the spin-loss torque at the wheel so that it stays finite at standstill.
        """
        p = self.params
        io = p.vehicle.final_drive_ratio
        h = ca.DM(self.ratios)
        eta = ca.DM(self.gearbox_eff * p.final_drive.efficiency_eff)
        n_in_rpm = io * omega_w / RPM * h
        spin_wheel = io * h * (p.gearbox.spin_loss_torque_nm + p.gearbox.spin_loss_torque_per_rpm_nm * n_in_rpm) \
            + io * p.final_drive.drag_torque_nm
        # Standstill: nothing spins, so nothing is lost.
        moving = ca.if_else(omega_w > 1e-6, 1.0, 0.0)
        tau_eff = ca.if_else(tau_w >= 0, tau_w / eta, tau_w * eta)
        return (tau_eff + moving * spin_wheel) / (io * h)

    @cached_property
    def engine_on_energy_j(self) -> float:
        """Constant engine-on loss of eq. 29: kinetic energy at idle plus drag while cranking.

        The drag integral uses constant acceleration to idle over ``time_to_idle_s`` and the
        engine's drag interpolant on a fine grid (trapezoidal rule).
        """
        e = self.params.engine
        dt = self.params.transient.time_to_idle_s
        w_idle = self.omega_idle
        ws = np.linspace(0.0, w_idle, 401)
        drag = np.asarray(self.engine_drag_torque.map(ws.size)(ws)).ravel()
        # dt/w_idle converts d(omega) to dt under constant acceleration
        drag_energy = dt / w_idle * np.trapezoid(ws * np.abs(drag), ws)
        return 0.5 * e.inertia_kgm2 * w_idle ** 2 + float(drag_energy)

    # ---- road load (eq. 1) ----------------------------------------------------------------
    @cached_property
    def road_load(self) -> ca.Function:
        """Wheel torque demand of eq. 1 with an optional added mass on the inertial term.

        Inputs ``(speed_mps, accel_mps2, grade_rad, m_add_kg)``.  The rotating-mass equivalent
        ``m_add`` of eq. 30 multiplies only the acceleration: rotating parts add inertia, not
        tyre load, so it is not added to the rolling-resistance and grade terms.
        """
        vp = self.params.vehicle
        g = self.params.gravity_m_per_s2
        v, a, grade, m_add = (ca.SX.sym(n) for n in ("v", "a", "grade", "m_add"))
        tau = vp.wheel_radius_m * ((vp.mass_kg + m_add) * a
                                   + vp.rolling_resistance_coeff * vp.mass_kg * g * ca.cos(grade) * ca.if_else(v > 0.01, 1.0, 0.0)
                                   + vp.mass_kg * g * ca.sin(grade)
                                   + 0.5 * vp.air_density_kg_per_m3 * vp.frontal_area_m2 * vp.drag_coeff * v ** 2)
        return ca.Function("road_load", [v, a, grade, m_add], [tau],
                           ["speed_mps", "accel_mps2", "grade_rad", "m_add_kg"], ["tau_w_nm"])

    def m_add_kg(self, gear_ratio):
        """Equivalent mass of the rotating parts for gear ratio ``h_hat`` (eq. 30).

        The engine is left out: its inertia counts only while it is connected, which the model
        knows and the cycle does not (see ``p_engine_inertia_w``).  Output-shaft side parts spin
        at ``i_o * omega_w`` and are reflected with ``i_o^2``; input-side parts with
        ``(h_hat i_o)^2`` as in the paper.
        """
        p = self.params
        i = p.inertias
        io = p.vehicle.final_drive_ratio
        input_side = self.i_mg1 + i.countershaft_kgm2 + i.mainshaft_kgm2
        output_side = i.output_shaft_kgm2 + i.propshaft_kgm2
        wheel_side = i.wheels_total_kgm2 + i.final_drive_kgm2
        return (wheel_side + output_side * io ** 2 + input_side * (gear_ratio * io) ** 2) / p.vehicle.wheel_radius_m ** 2
