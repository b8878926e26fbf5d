"""Known-answer, energy-balance, relaxation and no-free-lunch tests of BWD / EXT-BWD.

Expected values are computed here from the paper's equations and the raw parameter values,
independently of the model code.
"""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from phev_ocp.models import MARGIN_NAMES, build_model
from phev_ocp.models.components import RPM
from phev_ocp.params import load_params

P = load_params()
IO = P.vehicle.final_drive_ratio
H = np.array(P.gearbox.gear_ratios)
RW = P.vehicle.wheel_radius_m


@pytest.fixture(scope="module")
def bwd():
    return build_model("bwd")


@pytest.fixture(scope="module")
def ext():
    return build_model("ext-bwd")


@pytest.fixture(scope="module")
def ext_no_madd():
    return build_model("ext-bwd", P.replace({"transient.include_m_add_flag": 0}))


def one(model, x, u, v, p=None):
    r = model.evaluate(x, u, v, p)
    return {k: (float(val.ravel()[0]) if k not in ("margins", "x_next") else val.ravel()) for k, val in r.items()}


# ------------------------------------------------------------------ known answers ---------
def test_eq1_road_load_known_answer(bwd):
    v, a, grade = 12.0, 0.8, math.atan(0.03)
    vp = P.vehicle
    g = P.gravity_m_per_s2
    expected = RW * (vp.mass_kg * a + vp.rolling_resistance_coeff * vp.mass_kg * g * math.cos(grade)
                     + vp.mass_kg * g * math.sin(grade)
                     + 0.5 * vp.air_density_kg_per_m3 * vp.frontal_area_m2 * vp.drag_coeff * v ** 2)
    got = float(bwd.components.road_load(v, a, grade, 0.0))
    assert got == pytest.approx(expected, rel=1e-12)
    # m_add only adds inertia
    assert float(bwd.components.road_load(v, a, grade, 1000.0)) - got == pytest.approx(RW * 1000.0 * a, rel=1e-12)


@pytest.mark.parametrize("gear", [1, 6, 12])
def test_eq2_eq3_speeds_and_input_torque(bwd, gear):
    tau_w, omega_w = 4000.0, 10.0
    r = one(bwd, [0.3], bwd.u_vector(0.0, 0.0, gear), [tau_w, omega_w, omega_w])
    h = H[gear - 1]
    assert r["omega_mg_radps"] == pytest.approx(IO * h * omega_w, rel=1e-12)
    assert r["omega_e_radps"] == 0.0  # engine off: omega_e = 0 (note under eq. 3)
    eta = (P.gearbox.efficiency_direct_eff if h == 1.0 else P.gearbox.efficiency_indirect_eff) \
        * P.final_drive.efficiency_eff
    n_in = IO * h * omega_w * 30 / math.pi
    p0_over_w = IO * h * (P.gearbox.spin_loss_torque_nm + P.gearbox.spin_loss_torque_per_rpm_nm * n_in) \
        + IO * P.final_drive.drag_torque_nm
    expected = (tau_w / eta + p0_over_w) / (IO * h)  # k_t = -1 in traction
    assert r["tau_is_nm"] == pytest.approx(expected, rel=1e-12)
    # braking: k_t = +1
    rb = one(bwd, [0.3], bwd.u_vector(0.0, 0.0, gear), [-tau_w, omega_w, omega_w])
    assert rb["tau_is_nm"] == pytest.approx((-tau_w * eta + p0_over_w) / (IO * h), rel=1e-12)


def test_eq6_soc_dynamics_known_answer(bwd):
    b = P.battery
    soc, p_batt = 0.3, 60e3
    ocv = np.interp(soc, b.cell_ocv_v.x, b.cell_ocv_v.y) * b.cells_in_series_count
    res = np.interp(soc, b.cell_resistance_ohm.x, b.cell_resistance_ohm.y) * b.cells_in_series_count \
        + b.interconnect_resistance_ohm
    soc_dot = (math.sqrt(ocv ** 2 - 4 * res * p_batt) - ocv) / (2 * b.capacity_c * res)
    out = bwd.battery(soc, p_batt)
    assert float(out[0]) == pytest.approx(soc + bwd.dt_s * soc_dot, rel=1e-12)
    assert float(out[1]) == pytest.approx((ocv - math.sqrt(ocv ** 2 - 4 * res * p_batt)) / (2 * res), rel=1e-12)


def test_eq7_battery_power_is_mg_map_at_node(bwd):
    """At a node of the M/G map the electric power equals the table value (eta^k_b of eq. 7)."""
    g = P.mg.electric_power_kw
    i, j = 6, 30  # 1193.7 rpm, +360 Nm
    w, t = g.x[i] * RPM, g.y[j]
    assert float(bwd.components.mg_electric_power(w, t)) == pytest.approx(g.z[i, j] * 1e3, rel=1e-9)
    eta = t * w / (g.z[i, j] * 1e3)
    assert 0.8 < eta < 0.95


def _ext_point(ext, en_prev, gear_prev, en, gear, omega_w, omega_w_prev, tau_eR=200.0, tau_w=1500.0, p=None):
    return one(ext, ext.x_vector(0.3, en_prev, gear_prev), ext.u_vector(tau_eR, en, gear),
               [tau_w, omega_w, omega_w_prev], p)


def test_eq26_splitter_sync_known_answer(ext):
    # 11 -> 12: only the splitter changes (Table 1: s1m3r2 -> s2m3r2)
    w, wp = 20.0, 19.0
    r = _ext_point(ext, 0, 11, 0, 12, w, wp, tau_eR=0.0)
    i_mg1 = P.mg.inertia_kgm2 + P.inertias.clutch_disc_kgm2 + P.inertias.input_shaft_kgm2
    assert r["e_sync_s_j"] == pytest.approx(0.5 * i_mg1 * (IO * H[11] * w - IO * H[10] * wp) ** 2, rel=1e-12)
    assert r["e_sync_r_j"] == 0.0 and r["e_mg_sync_j"] == 0.0


def test_eq27_range_sync_known_answer(ext):
    # 4 -> 10: only the range stage changes (s2m2r1 -> s2m2r2)
    w, wp = 8.0, 8.5
    r = _ext_point(ext, 0, 4, 0, 10, w, wp, tau_eR=0.0)
    rr = P.gearbox.range_ratios
    i_mg3 = P.mg.inertia_kgm2 + P.inertias.clutch_disc_kgm2 + P.inertias.input_shaft_kgm2 + P.inertias.countershaft_kgm2
    i_mg2 = i_mg3 * (H[9] / rr[1]) ** 2 + P.inertias.mainshaft_kgm2
    expected = 0.5 * i_mg2 * (IO * rr[1] * w - IO * rr[0] * wp) ** 2
    assert r["e_sync_r_j"] == pytest.approx(expected, rel=1e-12)
    assert r["e_sync_s_j"] == 0.0 and r["e_mg_sync_j"] == 0.0


def test_eq28_mg_sync_known_answer_and_one_sided(ext):
    i_mg3 = P.mg.inertia_kgm2 + P.inertias.clutch_disc_kgm2 + P.inertias.input_shaft_kgm2 + P.inertias.countershaft_kgm2
    w = 15.0
    down = _ext_point(ext, 0, 9, 0, 8, w, w, tau_eR=0.0)  # m2 -> m1: rotor spins up
    assert down["e_mg_sync_j"] == pytest.approx(0.5 * i_mg3 * ((IO * H[7] * w) ** 2 - (IO * H[8] * w) ** 2), rel=1e-12)
    up = _ext_point(ext, 0, 8, 0, 9, w, w, tau_eR=0.0)
    assert up["e_mg_sync_j"] == 0.0  # the one-sided decision (docs/models.md)


def test_eq29_engine_on_energy(ext):
    w = 20.0
    r = _ext_point(ext, 0, 8, 1, 8, w, w)
    e = P.engine
    w_idle = e.idle_speed_rpm * RPM
    dt_idle = P.transient.time_to_idle_s
    # constant acceleration to idle; drag held at its idle value below the first table speed
    ts = np.linspace(0.0, dt_idle, 4001)
    ws = w_idle * ts / dt_idle
    drag = np.abs(np.interp(ws / RPM, e.drag_torque_nm.x, e.drag_torque_nm.y))
    expected = 0.5 * e.inertia_kgm2 * w_idle ** 2 + np.trapezoid(ws * drag, ts)
    assert r["e_e_on_j"] == pytest.approx(expected, rel=1e-6)


# ------------------------------------------------------ eq. 24 derivation vs eq. 20 ----------
def _clutch_slip_energy_numeric(i_e, omega_start, t_mcl, dt_mcl):
    """Integrate eq. 19 with the clutch torque of eq. 22 and c_mclR of eq. 14 / A2; return eq. 20."""
    tau_max = 1.0  # cancels: c_R * tau_max is what matters
    c_r = i_e * omega_start / (tau_max * (dt_mcl - t_mcl * (1 - math.exp(-dt_mcl / t_mcl))))

    def rhs(t, y):
        tau = tau_max * c_r * (1 - math.exp(-t / t_mcl))
        omega = y[0]
        return [-tau / i_e, tau * omega]

    sol = solve_ivp(rhs, (0, dt_mcl), [omega_start, 0.0], rtol=1e-11, atol=1e-9)
    assert abs(sol.y[0, -1]) < 1e-6 * omega_start  # A2: the slip reaches zero at dt_mcl
    return sol.y[1, -1]


@pytest.mark.parametrize("omega_start,t_mcl,dt_mcl", [(150.0, 0.05, 0.27), (80.0, 0.02, 0.5), (200.0, 0.1, 0.27)])
def test_eq24_k_mcl_matches_integrated_eq20(ext, omega_start, t_mcl, dt_mcl):
    i_e = P.engine.inertia_kgm2
    numeric = _clutch_slip_energy_numeric(i_e, omega_start, t_mcl, dt_mcl)
    assert numeric == pytest.approx(0.5 * i_e * omega_start ** 2, rel=1e-6)
    # the model's engine start: omega_mcl,start = omega_e,k (engine at rest before)
    w = omega_start / (IO * H[7])
    r = _ext_point(ext, 0, 8, 1, 8, w, w)
    assert r["e_mcl_j"] == pytest.approx(numeric, rel=1e-6)


# ------------------------------------------------------------- energy balance -------------
@pytest.mark.parametrize("model_name", ["bwd", "ext-bwd"])
@pytest.mark.parametrize("case", [
    dict(en_prev=1, gp=8, en=1, g=8, tau=350.0, tau_w=3000.0, w=18.0, wp=17.5),
    dict(en_prev=0, gp=9, en=1, g=8, tau=250.0, tau_w=2500.0, w=18.0, wp=18.5),
    dict(en_prev=1, gp=7, en=1, g=9, tau=500.0, tau_w=-3000.0, w=25.0, wp=24.0),
    dict(en_prev=0, gp=10, en=0, g=10, tau=0.0, tau_w=-9000.0, w=20.0, wp=20.5),
])
def test_energy_balance(model_name, case, bwd, ext):
    m = bwd if model_name == "bwd" else ext
    x = m.x_vector(0.35, case["en_prev"], case["gp"])
    r = one(m, x, m.u_vector(case["tau"], case["en"], case["g"]), [case["tau_w"], case["w"], case["wp"]],
            p=np.r_[2000.0, m.default_p()[1:]])
    u_oc = float(m.battery(0.35, r["p_batt_w"])[2])
    lhs = r["tau_e_nm"] * r["omega_e_radps"] + u_oc * r["battery_current_a"]
    rhs = (case["tau_w"] * case["w"] + r["p_tr_loss_w"] + r["p_mg_loss_w"] + r["p_batt_loss_w"]
           + r["brake_power_w"] + r["p_dyn_loss_w"] + r["p_engine_inertia_w"] + 2000.0)
    assert lhs == pytest.approx(rhs, rel=1e-9)


# ---------------------------------------------- EXT-BWD reduces to BWD without transients ----
@pytest.mark.parametrize("gear", [3, 8, 12])
@pytest.mark.parametrize("en", [0, 1])
def test_ext_equals_bwd_without_transient(bwd, ext, ext_no_madd, gear, en):
    tau = 300.0 * en
    v = [2500.0, 12.0 if gear < 8 else 25.0, 11.5 if gear < 8 else 24.5]
    rb = one(bwd, [0.4], bwd.u_vector(tau, en, gear), v)
    for m in (ext_no_madd, ext):
        re = one(m, m.x_vector(0.4, en, gear), m.u_vector(tau, en, gear), v)
        assert re["p_dyn_loss_w"] == 0.0 and re["r_c"] == 0.0 and re["delta_tau_e_nm"] == 0.0
        same = ["fuel_kg", "tau_e_nm", "tau_is_nm", "omega_mg_radps"]
        for k in same:
            assert re[k] == rb[k], k
        if m is ext_no_madd or en == 0:
            for k in ("p_batt_w", "tau_mg_nm"):
                assert re[k] == rb[k], k
            assert re["x_next"][0] == rb["x_next"][0]
        else:
            # with m_add the connected engine's inertia is charged, and nothing else differs
            assert re["p_engine_inertia_w"] != 0.0
            extra_torque = re["p_engine_inertia_w"] / re["omega_mg_radps"]
            assert re["tau_mg_nm"] - rb["tau_mg_nm"] == pytest.approx(extra_torque, rel=1e-9)


def test_m_add_enters_wheel_torque_only_for_ext():
    from phev_ocp.cycles import load_cycle
    from phev_ocp.models.inputs import external_inputs

    cyc = load_cycle("manhattan")
    b = external_inputs(build_model("bwd"), cyc)
    e = external_inputs(build_model("ext-bwd"), cyc)
    e0 = external_inputs(build_model("ext-bwd", P.replace({"transient.include_m_add_flag": 0})), cyc)
    np.testing.assert_array_equal(b.v, e0.v)
    diff = e.v[0] - b.v[0]
    np.testing.assert_allclose(diff, RW * e.m_add_kg * e.accel_mps2, rtol=1e-9, atol=1e-6)
    assert (e.m_add_kg > 0).all()


# ---------------------------------------------------- indicator algebra --------------------
def _stage_changes(i, j):
    gb = P.gearbox
    s = gb.splitter_positions[i] != gb.splitter_positions[j]
    m = gb.main_positions[i] != gb.main_positions[j]
    r = gb.range_positions[i] != gb.range_positions[j]
    return s, m, r


def test_one_hot_transition_table(ext):
    """All 144 gear transitions x engine cases at one-hot points follow the paper's case table."""
    t = P.transient
    n = 12
    w, wp = 14.0, 13.0
    cols = []
    for en_prev, en, i, j in itertools.product((0, 1), (0, 1), range(n), range(n)):
        cols.append((en_prev, en, i, j))
    X = np.column_stack([ext.x_vector(0.3, a, i + 1) for a, _, i, _ in cols])
    U = np.column_stack([ext.u_vector(100.0, b, j + 1) for _, b, _, j in cols])
    V = np.tile(np.array([[1000.0], [w], [wp]]), (1, len(cols)))
    r = ext.evaluate(X, U, V)
    for c, (en_prev, en, i, j) in enumerate(cols):
        s, m, rr = _stage_changes(i, j)
        shift = i != j
        if en == 0:
            rc = 0.0
        elif en_prev == 0:
            rc = t.rc_engine_on_shift_m_fraction if m else (t.rc_engine_on_shift_no_m_fraction if shift else t.rc_engine_on_fraction)
        else:
            rc = t.rc_shift_m_fraction if m else (t.rc_shift_no_m_fraction if shift else 0.0)
        assert r["r_c"][0, c] == pytest.approx(rc, abs=1e-12), (en_prev, en, i, j)
        assert (r["e_sync_s_j"][0, c] > 0) == (s and not m and abs(H[j] * w - H[i] * wp) > 0)
        assert (r["e_sync_r_j"][0, c] > 0) == (rr and not m)
        assert (r["e_mg_sync_j"][0, c] > 0) == (m and H[j] * w > H[i] * wp)
        clutch = en == 1 and (en_prev == 0 or shift)
        assert (r["e_mcl_j"][0, c] > 0) == clutch
        assert (r["e_e_on_j"][0, c] > 0) == (en == 1 and en_prev == 0)
        # eq. 16: tau_e = (1 - r_c) tau_eR when on, 0 when off
        assert r["tau_e_nm"][0, c] == pytest.approx(en * 100.0 * (1 - rc), abs=1e-9)


def test_relaxation_is_continuous_between_one_hot_points(ext):
    """Along a segment between two one-hot controls the outputs change continuously."""
    x = ext.x_vector(0.3, 1, 8)
    ua, ub = ext.u_vector(300.0, 1, 8), ext.u_vector(300.0, 0.0, 9)
    v = [3000.0, 18.0, 17.8]
    for n in (50, 400):
        lam = np.linspace(0.0, 1.0, n + 1)
        U = ua[:, None] * (1 - lam) + ub[:, None] * lam
        r = ext.evaluate(np.tile(x[:, None], (1, n + 1)), U, np.tile(np.array(v)[:, None], (1, n + 1)))
        jumps = {k: np.max(np.abs(np.diff(r[k].ravel()))) for k in ("fuel_kg", "p_batt_w", "p_dyn_loss_w", "tau_mg_nm")}
        if n == 50:
            coarse = jumps
    for k in jumps:
        # a continuous function's largest increment shrinks with the step (roughly 8x here)
        assert jumps[k] <= coarse[k] / 4 + 1e-9, k
    # and the end points are the integer model
    ra = one(ext, x, ua, v)
    assert r["p_batt_w"][0, 0] == pytest.approx(ra["p_batt_w"], rel=1e-12)


# ----------------------------------------------------------- no free lunch ------------------
def test_transient_losses_never_negative(ext):
    cols = []
    for en_prev, en, i, j in itertools.product((0, 1), (0, 1), range(12), range(12)):
        for w, wp in ((3.0, 2.0), (10.0, 10.0), (20.0, 21.0), (30.0, 28.0), (0.0, 0.5)):
            cols.append((en_prev, en, i, j, w, wp))
    X = np.column_stack([ext.x_vector(0.3, c[0], c[2] + 1) for c in cols])
    U = np.column_stack([ext.u_vector(400.0, c[1], c[3] + 1) for c in cols])
    V = np.column_stack([[2000.0, c[4], c[5]] for c in cols])
    r = ext.evaluate(X, U, V)
    for k in ("p_dyn_loss_w", "delta_tau_e_nm", "e_mcl_j", "e_sync_s_j", "e_sync_r_j", "e_mg_sync_j", "e_e_on_j"):
        assert r[k].min() >= 0.0, k


@pytest.mark.parametrize("h,h2", [(8, 9), (9, 8), (6, 7), (11, 12), (4, 10), (12, 5)])
@pytest.mark.parametrize("engine_on", [0, 1])
def test_round_trip_shift_never_saves_energy(ext, h, h2, engine_on):
    """h -> h' -> h at constant speed costs at least what the same gears cost without transients.

    (Compared with staying in h the trip may be cheaper when h' is the better gear; the
    transients themselves must never pay back energy.)
    """
    w = 7.0 if max(h, h2) <= 10 and min(h, h2) <= 5 else 14.0
    v = np.array([[1200.0] * 3, [w] * 3, [w] * 3])
    from phev_ocp.results import controls_matrix, rollout

    class _In:  # rollout only needs v
        def __init__(self, vv):
            self.v = vv

    x0 = ext.x_vector(0.4, engine_on, h)
    U = controls_matrix(ext, [150.0 * engine_on] * 3, [engine_on] * 3, [h2, h, h])
    trip = rollout(ext, _In(v), x0, U)
    p_free = ext.default_p()
    names = [q[0] for q in ext.signature.p]
    for nm in ("rc_scale", "dyn_loss_scale"):  # the same gears without transient losses
        p_free[names.index(nm)] = 0.0
    free = rollout(ext, _In(v), x0, U, p=p_free)
    assert trip["p_dyn_loss_w"].sum() > 0
    assert trip["fuel_kg"].sum() <= free["fuel_kg"].sum() + 1e-15  # r_c only removes engine torque
    assert trip["x_final"][0] < free["x_final"][0]
    # the battery pays for every transient: more electric energy than without them
    assert trip["p_batt_w"].sum() > free["p_batt_w"].sum()


def test_margins_flag_engine_overspeed(ext):
    # 1st gear at 40 km/h: the engine would spin at ~4900 rpm
    r = _ext_point(ext, 1, 1, 1, 1, 40 / 3.6 / RW, 40 / 3.6 / RW)
    assert r["margins"][MARGIN_NAMES.index("engine_speed_max_radps")] < 0


# ------------------------------------------------------------ property tests ---------------
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_EXT = build_model("ext-bwd")


@settings(max_examples=150, deadline=None)
@given(en_prev=st.integers(0, 1), gp=st.integers(1, 12), en=st.integers(0, 1), g=st.integers(1, 12),
       tau=st.floats(0, 900), tau_w=st.floats(-15000, 15000), w=st.floats(1.0, 60.0),
       dw=st.floats(-2.0, 2.0), soc=st.floats(0.2, 0.8))
def test_energy_balance_and_no_free_lunch_everywhere(en_prev, gp, en, g, tau, tau_w, w, dw, soc):
    """Energy balance and non-negative transient losses hold at any one-hot point, feasible or not."""
    m = _EXT
    wp = max(w + dw, 0.0)
    if IO * H[g - 1] * w < 1.0:  # below the 1 rad/s guard P/omega is not P/omega
        return
    r = one(m, m.x_vector(soc, en_prev, gp), m.u_vector(tau * en, en, g), [tau_w, w, wp])
    u_oc = float(m.battery(soc, r["p_batt_w"])[2])
    lhs = r["tau_e_nm"] * r["omega_e_radps"] + u_oc * r["battery_current_a"]
    rhs = (tau_w * w + r["p_tr_loss_w"] + r["p_mg_loss_w"] + r["p_batt_loss_w"] + r["brake_power_w"]
           + r["p_dyn_loss_w"] + r["p_engine_inertia_w"])
    if r["margins"][MARGIN_NAMES.index("battery_power_discriminant_v2")] >= 0:
        assert lhs == pytest.approx(rhs, rel=1e-9, abs=1e-6)
    assert r["p_dyn_loss_w"] >= 0 and r["delta_tau_e_nm"] >= 0 and r["brake_power_w"] >= 0


def test_rounded_table_corners_are_the_tables_away_from_corners_and_smooth_at_them():
    """``Components(kink_width=k)`` (the lifted relaxation's representation, docs/nlp.md "Rounded table corners"):
    a 1-D curve is the linear interpolation of its table beyond a few widths from each corner,
    a corner moves by at most |slope change| * width * ln 2, and the slope is continuous there;
    a clamp is the identity inside its range."""
    import casadi as ca

    from phev_ocp.models.components import Components, clamp

    k = 0.02
    exact, smooth = Components(P), Components(P, kink_width=k)
    curve = P.battery.cell_ocv_v
    x, y = np.asarray(curve.x, float), np.asarray(curve.y, float)
    width = k * np.min(np.diff(x))
    s = ca.SX.sym("s")
    ocv_exact = ca.Function("e", [s], [exact.battery(s, 0.0)[1]])
    ocv_smooth = ca.Function("m", [s], [smooth.battery(s, 0.0)[1]])
    dsmooth = ca.Function("d", [s], [ca.gradient(smooth.battery(s, 0.0)[1], s)])
    n_cells = P.battery.cells_in_series_count
    mid = 0.5 * (x[1:] + x[:-1])
    far = mid[np.diff(x) > 60 * width]
    assert far.size > 5
    assert np.allclose(np.asarray(ocv_smooth(far)).ravel(), np.asarray(ocv_exact(far)).ravel(), rtol=0, atol=1e-9)
    slopes = np.diff(y) / np.diff(x)
    for i in range(1, x.size - 1):
        shift = abs(float(ocv_smooth(x[i])) - float(ocv_exact(x[i]))) / n_cells
        assert shift == pytest.approx(abs(slopes[i] - slopes[i - 1]) * width * math.log(2), rel=1e-6)
        left, right = float(dsmooth(x[i] - 1e-9)), float(dsmooth(x[i] + 1e-9))
        assert left == pytest.approx(right, rel=1e-5)
    # the clamp: the identity inside its range, its bounds beyond, rounded only at the edges
    c = ca.Function("c", [s], [clamp(s, 600.0, 2200.0, 2.0)])
    inside = np.linspace(700.0, 2100.0, 8)
    assert np.allclose(np.asarray(c(inside)).ravel(), inside, atol=1e-9)
    edge = np.asarray(c(np.array([0.0, 600.0, 2200.0, 5000.0]))).ravel()
    assert edge[0] == pytest.approx(600.0, abs=1e-9) and edge[3] == pytest.approx(2200.0, abs=1e-9)
    assert edge[1] == pytest.approx(600.0 + 2.0 * math.log(2), rel=1e-12)
    # right at a corner the curvature is the softplus's 1 / (4 width), from either branch
    d2 = ca.Function("d2", [s], [ca.hessian(clamp(s, 600.0, 2200.0, 2.0), s)[0]])
    assert float(d2(600.0)) == pytest.approx(1.0 / 8.0, rel=1e-9)
    assert float(d2(600.0 + 1e-9)) == pytest.approx(1.0 / 8.0, rel=1e-6)


# ------------------------------------- EXT-BWD transient power per transition class ---------
# Expected values from the paper's eqs 15-30 and the raw parameters, with the model's documented
# readings (docs/models.md, "Decisions" 6-10): k_mcl = I_e / 2 (eq. 24 from the integral of eq. 20,
# checked by test_eq24_k_mcl_matches_integrated_eq20), eq. 26 when s changes and m does not, eq. 27
# when r changes and m does not, eq. 28 one-sided whenever m changes, the engine part of eq. 30
# charged while the engine stays connected in the same gear.
def _paper_transient(en_prev, gp, en, g, w, wp, td=1.0, tau_eR=200.0, tau_w=1500.0):
    gb, inr, t = P.gearbox, P.inertias, P.transient
    i_e = P.engine.inertia_kgm2
    i_mg1 = P.mg.inertia_kgm2 + inr.clutch_disc_kgm2 + inr.input_shaft_kgm2
    i_mg3 = i_mg1 + inr.countershaft_kgm2
    om, om_prev = IO * H[g - 1] * w, IO * H[gp - 1] * wp
    s_ch = gb.splitter_positions[g - 1] != gb.splitter_positions[gp - 1]
    m_ch = gb.main_positions[g - 1] != gb.main_positions[gp - 1]
    r_ch = gb.range_positions[g - 1] != gb.range_positions[gp - 1]
    shift = g != gp
    start, stays = en == 1 and en_prev == 0, en == 1 and en_prev == 1
    # eq. 21 (omega_e = 0 while the engine is off) and eq. 23
    om_e, om_e_prev = en * om, en_prev * om_prev
    e_mcl = 0.5 * i_e * (om_e - om_e_prev) ** 2 if (start or (stays and shift)) else 0.0
    e_s = 0.5 * i_mg1 * (om - om_prev) ** 2 if (s_ch and not m_ch) else 0.0  # eq. 26
    rr_k, rr_p = gb.range_ratios[gb.range_positions[g - 1] - 1], gb.range_ratios[gb.range_positions[gp - 1] - 1]
    i_mg2 = i_mg3 * (H[g - 1] / rr_k) ** 2 + inr.mainshaft_kgm2
    e_r = 0.5 * i_mg2 * (IO * rr_k * w - IO * rr_p * wp) ** 2 if (r_ch and not m_ch) else 0.0  # eq. 27
    e_mg = 0.5 * i_mg3 * max(om ** 2 - om_prev ** 2, 0.0) if m_ch else 0.0  # eq. 28
    # eq. 29: kinetic energy at idle + drag over a constant-acceleration run-up
    e = P.engine
    w_idle = e.idle_speed_rpm * RPM
    ts = np.linspace(0.0, t.time_to_idle_s, 4001)
    ws = w_idle * ts / t.time_to_idle_s
    drag = np.abs(np.interp(ws / RPM, e.drag_torque_nm.x, e.drag_torque_nm.y))
    e_on = (0.5 * i_e * w_idle ** 2 + np.trapezoid(ws * drag, ts)) if start else 0.0
    p_dyn = (e_mcl + e_s + e_r + e_mg + e_on) / td  # eq. 18
    p_inertia = 0.5 * i_e * (om ** 2 - om_prev ** 2) / td if (stays and not shift) else 0.0  # eq. 30, engine
    # Appendix C: the five transient modes; fractions of the 1 s reference step
    if not en:
        rc = 0.0
    elif start:
        rc = t.rc_engine_on_shift_m_fraction if m_ch else (
            t.rc_engine_on_shift_no_m_fraction if shift else t.rc_engine_on_fraction)
    else:
        rc = t.rc_shift_m_fraction if m_ch else (t.rc_shift_no_m_fraction if shift else 0.0)
    rc = min(rc * t.rc_reference_step_s / td, 1.0)
    tau_e = en * tau_eR * (1 - rc)  # eq. 16
    # eq. 3 (traction: divided by eta), eq. 15
    eta = (gb.efficiency_direct_eff if H[g - 1] == 1.0 else gb.efficiency_indirect_eff) * P.final_drive.efficiency_eff
    n_in = IO * H[g - 1] * w * 30 / math.pi
    p0_over_w = IO * H[g - 1] * (gb.spin_loss_torque_nm + gb.spin_loss_torque_per_rpm_nm * n_in) \
        + IO * P.final_drive.drag_torque_nm
    tau_is = (tau_w / eta + p0_over_w) / (IO * H[g - 1])
    tau_tr = (p_dyn + p_inertia) / max(om, 1.0)
    return {"e_mcl_j": e_mcl, "e_sync_s_j": e_s, "e_sync_r_j": e_r, "e_mg_sync_j": e_mg, "e_e_on_j": e_on,
            "p_dyn_loss_w": p_dyn, "p_engine_inertia_w": p_inertia, "r_c": rc, "tau_e_nm": tau_e,
            "delta_tau_e_nm": tau_eR - tau_e, "tau_is_nm": tau_is,
            "tau_transient_nm": tau_tr, "tau_mg_nm": tau_is + tau_tr - tau_e}


TRANSITION_CASES = {
    # name: (en_prev, gear_prev, en, gear, omega_w, omega_w_prev)
    "in gear, accelerating (engine inertia charged)": (1, 8, 1, 8, 18.0, 17.0),
    "in gear, decelerating (engine inertia returned)": (1, 8, 1, 8, 17.0, 18.0),
    "engine stop": (1, 8, 0, 8, 18.0, 17.5),
    "engine start": (0, 8, 1, 8, 18.0, 17.5),
    "engine start + m-shift (downshift)": (0, 9, 1, 8, 18.0, 18.0),
    "engine start + s-shift": (0, 7, 1, 8, 18.0, 17.5),
    "engine start + r-shift": (0, 4, 1, 10, 8.0, 8.5),
    "engine on, m-shift (downshift)": (1, 9, 1, 8, 15.0, 15.0),
    "engine on, m-shift (upshift)": (1, 8, 1, 9, 15.0, 14.0),
    "engine on, s-shift": (1, 7, 1, 8, 18.0, 17.5),
    "engine on, r-shift": (1, 4, 1, 10, 8.0, 8.5),
    "engine off, s+r shift": (0, 3, 0, 10, 8.0, 7.5),
    "engine off, m-shift (upshift, no credit)": (0, 8, 0, 9, 15.0, 15.0),
    "engine off, in gear": (0, 8, 0, 8, 15.0, 14.0),
}


@pytest.fixture(scope="module")
def ext_half_step():
    return build_model("ext-bwd", dt_s=0.5)


@pytest.mark.parametrize("td", [1.0, 0.5])
@pytest.mark.parametrize("case", list(TRANSITION_CASES))
def test_ext_bwd_transient_power_per_transition_class(ext, ext_half_step, case, td):
    """Every EXT-BWD transient output of one step, each transition class, against eqs 15-30."""
    en_prev, gp, en, g, w, wp = TRANSITION_CASES[case]
    m = ext if td == 1.0 else ext_half_step
    tau_eR = 200.0 * en
    r = _ext_point(m, en_prev, gp, en, g, w, wp, tau_eR=tau_eR)
    want = _paper_transient(en_prev, gp, en, g, w, wp, td=td, tau_eR=tau_eR)
    assert r["mg_torque_request_min_nm"] > 0  # not saturated: eq. 15 holds as written
    for k, val in want.items():
        if k == "e_e_on_j":
            assert r[k] == pytest.approx(val, rel=1e-6), k  # the drag integral's quadrature
        elif k in ("p_dyn_loss_w", "tau_transient_nm", "tau_mg_nm", "delta_tau_e_nm"):
            assert r[k] == pytest.approx(val, rel=1e-6, abs=1e-9), k
        else:
            assert r[k] == pytest.approx(val, rel=1e-12, abs=1e-12), k
    # the previous mode is what was applied (eq. 34)
    assert list(r["x_next"][1:]) == list(m.x_vector(0.0, en, g)[1:])


def test_transient_cases_cover_every_loss_term():
    """The cases above exercise each energy of eq. 18, both signs of eq. 30's engine term and
    every r_c mode of Appendix C (so a dropped term cannot hide behind a zero)."""
    seen = {k: set() for k in ("e_mcl_j", "e_sync_s_j", "e_sync_r_j", "e_mg_sync_j", "e_e_on_j")}
    signs, rcs = set(), set()
    t = P.transient
    for en_prev, gp, en, g, w, wp in TRANSITION_CASES.values():
        want = _paper_transient(en_prev, gp, en, g, w, wp)
        for k in seen:
            seen[k].add(want[k] > 0)
        signs.add(np.sign(want["p_engine_inertia_w"]))
        rcs.add(want["r_c"])
    assert all(v == {True, False} for v in seen.values()), seen
    assert signs == {-1.0, 0.0, 1.0}
    assert rcs == {0.0, t.rc_engine_on_fraction, t.rc_engine_on_shift_m_fraction, t.rc_engine_on_shift_no_m_fraction,
                   t.rc_shift_m_fraction, t.rc_shift_no_m_fraction}


def test_p_dyn_scales_and_engine_inertia_scale_act_on_their_terms(ext):
    """Run-time knobs ``dyn_loss_scale``, ``engine_inertia_scale``, ``rc_scale`` scale exactly
    their term of eq. 18 / 30 / 16."""
    names = [q[0] for q in ext.signature.p]
    p = ext.default_p()
    p[names.index("dyn_loss_scale")], p[names.index("engine_inertia_scale")] = 0.5, 2.0
    p[names.index("rc_scale")] = 0.5
    start = _paper_transient(0, 7, 1, 8, 18.0, 17.5)
    r = _ext_point(ext, 0, 7, 1, 8, 18.0, 17.5, p=p)
    assert r["p_dyn_loss_w"] == pytest.approx(0.5 * start["p_dyn_loss_w"], rel=1e-9)
    assert r["r_c"] == pytest.approx(0.5 * start["r_c"], rel=1e-12)
    steady = _paper_transient(1, 8, 1, 8, 18.0, 17.0)
    r = _ext_point(ext, 1, 8, 1, 8, 18.0, 17.0, p=p)
    assert r["p_engine_inertia_w"] == pytest.approx(2.0 * steady["p_engine_inertia_w"], rel=1e-12)


def test_eq30_m_add_known_answer():
    """m_add of eq. 30 from the raw inertias: wheels and final drive at the wheel, output shaft and
    propshaft through i_o, the input side (M/G, clutch disc, input shaft, countershaft, mainshaft)
    through h_hat i_o; the engine is charged apart (docs/models.md, decision 6)."""
    from phev_ocp.models.components import Components

    i = P.inertias
    comp = Components(P)
    for h in (H[0], H[7], 1.0):
        want = (i.wheels_total_kgm2 + i.final_drive_kgm2 + (i.output_shaft_kgm2 + i.propshaft_kgm2) * IO ** 2
                + (P.mg.inertia_kgm2 + i.clutch_disc_kgm2 + i.input_shaft_kgm2 + i.countershaft_kgm2
                   + i.mainshaft_kgm2) * (h * IO) ** 2) / RW ** 2
        assert float(comp.m_add_kg(h)) == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("gear", [2, 12])
def test_eq4_fuel_is_fuel_map_at_node(bwd, gear):
    """At a node of the fuel map the step's fuel is the table value [g/h] over T_d."""
    f = P.engine.fuel_map_g_per_h
    i, j = 5, 7
    w_e, tau = f.x[i] * RPM, f.y[j]
    r = one(bwd, [0.3], bwd.u_vector(tau, 1, gear), [2000.0, w_e / (IO * H[gear - 1]), w_e / (IO * H[gear - 1])])
    assert r["omega_e_radps"] == pytest.approx(w_e, rel=1e-12)
    assert r["fuel_kg"] == pytest.approx(f.z[i, j] * 1e-3 / 3600.0 * bwd.dt_s, rel=1e-9)
