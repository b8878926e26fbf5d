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

from conftest import MODEL_SCOPE

P = load_params()
IO = P.vehicle.final_drive_ratio
H = np.array(P.gearbox.gear_ratios)
RW = P.vehicle.wheel_radius_m


@pytest.fixture(scope=MODEL_SCOPE)
def bwd():
    return build_model("bwd")


@pytest.fixture(scope=MODEL_SCOPE)
def ext():
    return build_model("ext-bwd")


@pytest.fixture(scope=MODEL_SCOPE)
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


@pytest.mark.parametrize("n", [2, 3])
def test_evaluate_on_columns_is_each_point(bwd, n):
    """``evaluate`` on n columns (every input n columns, or one column shared by all): eq. 2's M/G
    speed i_o h omega_w and eq. 3's engine-off input torque of each point."""
    gears, omega_w = np.array([1, 6, 12])[:n], np.array([10.0, 20.0, 5.0])[:n]
    tau_w = 1000.0
    expected = [IO * H[g - 1] * w for g, w in zip(gears, omega_w)]
    r = bwd.evaluate(np.full((1, n), 0.3), bwd.encoder.u(np.zeros(n), np.zeros(n), gears),
                     np.vstack([np.full(n, tau_w), omega_w, omega_w]))
    np.testing.assert_allclose(r["omega_mg_radps"].ravel(), expected, rtol=1e-12)
    shared = bwd.evaluate([0.3], bwd.encoder.u(np.zeros(n), np.zeros(n), gears), [tau_w, 10.0, 10.0])
    np.testing.assert_allclose(shared["omega_mg_radps"].ravel(), IO * H[gears - 1] * 10.0, rtol=1e-12)
    assert r["tau_is_nm"].shape == (1, n) and np.all(r["tau_is_nm"] > tau_w / (IO * H[gears - 1]))
    # only v, or only x, has n columns
    only_v = bwd.evaluate([0.3], bwd.u_vector(0.0, 0, 3), np.vstack([np.full(n, tau_w), omega_w, omega_w]))
    np.testing.assert_allclose(only_v["omega_mg_radps"].ravel(), IO * H[2] * omega_w, rtol=1e-12)
    soc = np.array([0.3, 0.4, 0.5])[:n]
    only_x = bwd.evaluate(soc[None, :], bwd.u_vector(0.0, 0, 3), [tau_w, 10.0, 10.0])
    p_batt = only_x["p_batt_w"].ravel()
    np.testing.assert_allclose(p_batt, p_batt[0], rtol=1e-12)  # the same drive at every SoC
    np.testing.assert_allclose(only_x["x_next"].ravel(), [_eq6_soc_next(s, p_batt[0], bwd.dt_s) for s in soc], rtol=1e-12)


def _eq6_soc_next(soc, p_batt, dt):
    """Eq. 6 over one forward-Euler step, from the raw battery tables."""
    b = P.battery
    ocv = np.interp(soc, b.cell_ocv_v.x, b.cell_ocv_v.y) * b.cells_in_series_count
    res = np.interp(soc, b.cell_resistance_ohm.x, b.cell_resistance_ohm.y) * b.cells_in_series_count \
        + b.interconnect_resistance_ohm
    return soc + dt * (math.sqrt(ocv ** 2 - 4 * res * p_batt) - ocv) / (2 * b.capacity_c * res)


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


@pytest.mark.parametrize("gear_prev, gear", [(4, 10), (10, 4)])
def test_eq27_range_sync_known_answer(ext, gear_prev, gear):
    # 4 <-> 10: only the range stage changes (s2m2r1 <-> s2m2r2); into gear 4 the new gear's range
    # ratio is not 1, so the mainshaft speed's use of it shows
    w, wp = 8.0, 8.5
    r = _ext_point(ext, 0, gear_prev, 0, gear, w, wp, tau_eR=0.0)
    rr = P.gearbox.range_ratios
    r_new, r_old = (rr[1], rr[0]) if gear == 10 else (rr[0], rr[1])
    assert rr[0] != 1.0
    i_mg3 = P.mg.inertia_kgm2 + P.inertias.clutch_disc_kgm2 + P.inertias.input_shaft_kgm2 + P.inertias.countershaft_kgm2
    i_mg2 = i_mg3 * (H[gear - 1] / r_new) ** 2 + P.inertias.mainshaft_kgm2
    expected = 0.5 * i_mg2 * (IO * r_new * w - IO * r_old * wp) ** 2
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


@pytest.fixture(scope=MODEL_SCOPE)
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


def test_output_index_names_the_step_outputs(bwd, ext):
    for m in (bwd, ext):
        names = m.step.name_out()
        assert [m.output_index(n) for n in names] == list(range(len(names)))


# ------------------------------------------------------------ the electric shift map (eq. 9) ---------
def _eq9_gear(bwd, omega_w, tau_w, soc=0.5):
    """Eq. 9 at one (speed, torque) node, worked out gear by gear: the model evaluated once per
    gear with the engine off; the gear of least ``P_batt + I^2 R`` among those within the M/G
    torque and speed limits, else (none is) the one of largest M/G torque margin among those
    within the speed limit (build_shift_map's docstring)."""
    gears = np.arange(1, H.size + 1)
    r = bwd.evaluate(np.full((1, H.size), soc), bwd.encoder.u(0.0, 0.0, gears),
                     np.tile([[tau_w], [omega_w], [omega_w]], H.size))
    tq, sp = r["margins"][MARGIN_NAMES.index("mg_torque_max_nm")], r["margins"][MARGIN_NAMES.index("mg_speed_max_radps")]
    cost = r["p_batt_w"].ravel() + r["p_batt_loss_w"].ravel()
    ok = (tq >= 0) & (sp >= 0)
    return int(gears[ok][np.argmin(cost[ok])] if ok.any() else gears[sp >= 0][np.argmax(tq[sp >= 0])])


def test_eq9_electric_shift_map_known_answers(bwd):
    """build_shift_map on a 3 x 3 grid: the grid spans standstill to the wheel speed at which the
    top gear spins the M/G at its limit, and -25 to 25 kN m; every node below the top speed is
    eq. 9 worked out gear by gear (the top row: the xfail test below)."""
    from phev_ocp.models.inputs import build_shift_map

    sm = build_shift_map(bwd, n_speed=3, n_torque=3)
    w_max = P.mg.max_speed_rpm * RPM / (IO * H[-1])
    np.testing.assert_allclose(sm.omega_w_radps, [0.0, w_max / 2, w_max], rtol=1e-12)
    np.testing.assert_array_equal(sm.tau_w_nm, [-25000.0, 0.0, 25000.0])
    np.testing.assert_array_equal(sm.ratios, H)
    assert sm.gear.shape == (3, 3)
    for i, j in itertools.product(range(2), range(3)):
        assert sm.gear[i, j] == _eq9_gear(bwd, sm.omega_w_radps[i], sm.tau_w_nm[j]), (i, j)
    # by hand: at standstill without torque every gear costs the same (the auxiliaries): gear 1.
    # At half the top speed only h <= 2 h_12 (gears 10-12) keeps the M/G within its speed, and no
    # gear delivers 25 kN m; in the M/G's constant-power range the torque margin, roughly
    # P_max / omega_mg - tau_w / (i_o h) = (P_max / omega_w - tau_w) / (i_o h) < 0, is the largest
    # in the lowest of those gears, 10.
    assert (sm.gear[0, 1], sm.gear[1, 2]) == (1, 10)
    assert set(np.flatnonzero(H <= 2 * H[-1]) + 1) == {10, 11, 12}


def test_eq9_electric_shift_map_top_speed_with_an_exact_final_drive():
    """With i_o = 4 and h_12 = 1 (exact in binary) the map's top wheel speed runs the M/G in gear
    12 exactly at its limit (speed margin 0), the only gear within it: eq. 9 takes gear 12 there,
    within the torque limit (-25 kN m, 0) or as the only fallback within speed (25 kN m)."""
    from phev_ocp.models.inputs import build_shift_map

    assert H[-1] == 1.0
    sm = build_shift_map(build_model("bwd", P.replace({"vehicle.final_drive_ratio": 4.0})), n_speed=3, n_torque=3)
    assert sm.omega_w_radps[-1] == P.mg.max_speed_rpm * RPM / 4.0
    assert sm.gear[2].tolist() == [12, 12, 12]


def test_eq9_electric_shift_map_top_speed_is_the_top_gear(bwd):
    """At the top wheel speed of the map the top gear runs the M/G exactly at its limit, the only
    gear that does not exceed it: eq. 9 must take gear 12 there (within torque, or as the only
    fallback within speed), and the map's lookup beyond it (about 118 km/h and faster) too."""
    from phev_ocp.models.inputs import build_shift_map

    sm = build_shift_map(bwd, n_speed=3, n_torque=3)
    assert sm.gear[2].tolist() == [12, 12, 12]


# ------------------------------------------------------------ mode screen and candidates (modes.py) ---------
def test_mode_screen_and_candidates_known_answers(bwd):
    """At standstill, at 15 rad/s at the wheel and beyond the top gear's M/G speed limit: the
    usable gears worked out by hand from the raw limits (M/G speed io h omega_w <= its maximum;
    engine on also idle <= io h omega_w <= engine maximum, P2: the engine turns with the M/G)."""
    from phev_ocp.models.modes import candidates, screen_modes, torque_fractions

    rpm = math.pi / 30.0
    w_mg, w_idle, w_e = P.mg.max_speed_rpm * rpm, P.engine.idle_speed_rpm * rpm, P.engine.max_speed_rpm * rpm
    omega_w = [0.0, 15.0, 1.5 * w_mg / (IO * H[-1])]
    v = np.array([[500.0, 800.0, 0.0], omega_w, omega_w])
    s = screen_modes(bwd, v)
    for k, w in enumerate(omega_w):
        off = [g for g in range(1, 13) if IO * H[g - 1] * w <= w_mg]
        on = [g for g in range(1, 13) if w_idle <= IO * H[g - 1] * w <= min(w_e, w_mg)]
        assert s.engine_off_gears(k).tolist() == off, k
        assert s.engine_on_gears(k).tolist() == on, k
    assert (s.engine_off_gears(1).tolist(), s.engine_on_gears(1).tolist()) == (list(range(6, 13)), list(range(7, 13)))
    assert s.engine_on_gears(0).size == 0 and s.engine_off_gears(2).size == 0
    # every output at every (engine status, gear, step); the M/G speed is io h omega_w
    assert s.outputs["fuel_kg"].shape == (2, 12, 3) and s.outputs["margins"].shape == (len(MARGIN_NAMES), 2, 12, 3)
    np.testing.assert_allclose(s.outputs["omega_mg_radps"][1, :, 1], IO * H * 15.0, rtol=1e-12)
    np.testing.assert_allclose(s.outputs["omega_mg_radps"][0, :, 2], IO * H * omega_w[2], rtol=1e-12)
    # the full-load torque of the engine-on gears: positive, and the candidates take fractions of it
    tmax = s.engine_max_torque_nm[6:, 1]
    assert (tmax > 0).all()
    c = candidates(s, 1, 3)
    assert c.engine_on.tolist() == [0] * 7 + [1] * 18
    assert c.gear.tolist() == list(range(6, 13)) + [g for g in range(7, 13) for _ in range(3)]
    np.testing.assert_allclose(c.tau_eR_nm, np.r_[np.zeros(7), np.outer(tmax, [0.0, 0.5, 1.0]).ravel()], rtol=1e-12)
    # no mode at all: every gear with the engine off, unless the caller wants none
    c = candidates(s, 2, 3)
    assert (c.gear.tolist(), c.engine_on.tolist(), c.tau_eR_nm.tolist()) == (list(range(1, 13)), [0] * 12, [0.0] * 12)
    assert candidates(s, 2, 3, all_gears_if_none=False).size == 0
    np.testing.assert_array_equal(torque_fractions(5), [0.0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_array_equal(torque_fractions(5, include_zero=False), [0.25, 0.5, 0.75, 1.0])


# ------------------------------------------------------------ delivery check and the cycle's inputs (inputs.py) ---------
def test_delivery_check_is_the_best_mode_of_the_model_in_chunks(bwd):
    """A wheel torque is deliverable when, in some gear, the engine at full load or the electric
    drive keeps every delivery bound (the model evaluated mode by mode here); ``many`` gives the
    same answers whatever its chunk size."""
    from phev_ocp.models.inputs import DELIVERY_BOUNDS, DeliveryCheck

    check = DeliveryCheck(bwd)
    soc = P.battery.soc_min_fraction
    rows = [MARGIN_NAMES.index(b) for b in DELIVERY_BOUNDS]
    gears = np.arange(1, 13)
    w = 15.0
    tau = np.array([2000.0, 8000.0, 12000.0, 16000.0, 20000.0, 30000.0])

    def best_mode_ok(t):
        v = np.tile([[t], [w], [w]], 12)
        full = bwd.evaluate(np.full((1, 12), soc), bwd.encoder.u(0.0, 1, gears), v)["margins"]
        tmax = full[MARGIN_NAMES.index("engine_torque_max_nm")]  # full-load torque at tau_eR = 0
        on = bwd.evaluate(np.full((1, 12), soc), bwd.encoder.u(tmax, 1, gears), v)["margins"]
        off = bwd.evaluate(np.full((1, 12), soc), bwd.encoder.u(0.0, 0, gears), v)["margins"]
        return bool(((on[rows] >= -1e-9).all(axis=0) | (off[rows] >= -1e-9).all(axis=0)).any())

    want = [best_mode_ok(t) for t in tau]
    assert True in want and False in want  # the torques span the limit
    assert check.many(tau, np.full(6, w), np.full(6, w)).tolist() == want
    assert check.many(tau, np.full(6, w), np.full(6, w), chunk=4).tolist() == want
    assert [check(t, w, w) for t in tau] == want


def test_external_inputs_refuse_a_cycle_at_another_step():
    from phev_ocp.cycles import Cycle
    from phev_ocp.errors import InputError
    from phev_ocp.models.inputs import external_inputs

    cyc = Cycle("half-second", np.arange(5) * 0.5, np.zeros(5), np.zeros(5), source="half.csv")
    with pytest.raises(InputError, match=r"^half\.csv: time step = 0\.5: the model's time step 1 s "
                                         r"\(load the cycle with dt_s=1\)$"):
        external_inputs(build_model("bwd"), cyc)


def test_external_inputs_cut_an_undeliverable_acceleration_to_the_largest_deliverable(bwd, ext):
    """0 -> 20 m/s in one second cannot be delivered: step 1 is cut to the largest acceleration
    the powertrain delivers (bisection: deliverable there, not 1 % above), the speed lags behind
    the cycle, and the demand stays what the cycle asked for."""
    from phev_ocp.cycles import Cycle
    from phev_ocp.models.inputs import DeliveryCheck, external_inputs

    speed = np.array([0.0, 0.0, 20.0, 20.0, 20.0, 20.0])
    e = external_inputs(bwd, Cycle("jump", np.arange(6.0), speed, np.zeros(6)))
    road, rw = bwd.components.road_load, P.vehicle.wheel_radius_m
    assert e.saturated[1] and not e.saturated[0]
    a = e.accel_mps2[1]
    assert 0.0 < a < 20.0
    vm = 0.5 * a
    assert e.v[0, 1] == pytest.approx(float(road(vm, a, 0.0, 0.0)), rel=1e-9)
    assert e.demand_tau_w_nm[1] == pytest.approx(float(road(10.0, 20.0, 0.0, 0.0)), rel=1e-9)
    check = DeliveryCheck(bwd)
    assert check(float(road(vm, a, 0.0, 0.0)), vm / rw, 0.0)
    assert not check(float(road(0.5 * 1.01 * a, 1.01 * a, 0.0, 0.0)), 0.5 * 1.01 * a / rw, 0.0)
    assert e.speed_deficit_kmh > 0.0
    # EXT-BWD: the cut step's wheel torque includes eq. 30's m_add of the shift map's gear
    e = external_inputs(ext, Cycle("jump", np.arange(6.0), speed, np.zeros(6)))
    a = e.accel_mps2[1]
    assert e.saturated[1] and 0.0 < a < 20.0 and e.m_add_kg[1] > 0.0
    assert e.v[0, 1] == pytest.approx(float(road(0.5 * a, a, 0.0, e.m_add_kg[1])), rel=1e-9)


def test_external_inputs_known_answers_at_half_second_steps():
    """v_k of a deliverable ramp at T_d = 0.5 s worked out from the samples: the step's mean speed
    (s_k + s_k+1) / 2, acceleration (s_k+1 - s_k) / T_d, the mean grade, the road load of eq. 1 at
    them; omega_prev is the step before's mean speed (step 0: its own).  Then a jump of 20 m/s^2,
    which the powertrain cannot deliver: cut to the largest acceleration it delivers."""
    from phev_ocp.cycles import Cycle
    from phev_ocp.models.inputs import DeliveryCheck, external_inputs

    m = build_model("bwd", dt_s=0.5)
    road, rw = m.components.road_load, P.vehicle.wheel_radius_m
    speed, grade = np.array([0.0, 1.0, 2.0, 2.5, 2.5]), np.array([0.0, 0.01, 0.02, 0.02, 0.0])
    e = external_inputs(m, Cycle("ramp", np.arange(5) * 0.5, speed, grade))
    vm, a, g = [0.5, 1.5, 2.25, 2.5], [2.0, 2.0, 1.0, 0.0], [0.005, 0.015, 0.02, 0.01]
    np.testing.assert_allclose(e.speed_mps, vm, rtol=1e-12)
    np.testing.assert_allclose(e.accel_mps2, a, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(e.grade_rad, g, rtol=1e-12)
    np.testing.assert_allclose(e.v[0], [float(road(*z, 0.0)) for z in zip(vm, a, g)], rtol=1e-9)
    np.testing.assert_allclose(e.v[1], np.array(vm) / rw, rtol=1e-12)
    np.testing.assert_allclose(e.v[2], np.array([0.5, 0.5, 1.5, 2.25]) / rw, rtol=1e-12)
    np.testing.assert_array_equal(e.time_s, [0.0, 0.5, 1.0, 1.5])
    assert e.cycle_name == "ramp" and e.n_steps == 4
    assert e.distance_km == pytest.approx(sum(vm) * 0.5 / 1000.0, rel=1e-12)
    assert not e.saturated.any() and e.speed_deficit_kmh == 0.0
    # the jump: step 1 is cut, the achieved speed follows the cut acceleration
    e = external_inputs(m, Cycle("jump", np.arange(6) * 0.5, np.array([0.0, 0.0, 10.0, 10.0, 10.0, 10.0]), np.zeros(6)))
    a1 = e.accel_mps2[1]
    assert e.saturated[1] and 0.0 < a1 < 20.0
    assert e.speed_mps[1] == pytest.approx(0.25 * a1, rel=1e-12)
    check = DeliveryCheck(m)
    assert check(float(road(0.25 * a1, a1, 0.0, 0.0)), 0.25 * a1 / rw, 0.0)
    assert not check(float(road(0.25 * 1.01 * a1, 1.01 * a1, 0.0, 0.0)), 0.25 * 1.01 * a1 / rw, 0.0)
    np.testing.assert_allclose(e.v[2, 1:], e.v[1, :-1], rtol=1e-12)
    # every step, cut or not, is driven from where the step before ended: the achieved speed
    # integrates the accelerations, and each step's torque is the road load at its own motion
    achieved = np.r_[0.0, np.cumsum(e.accel_mps2) * 0.5]
    np.testing.assert_allclose(e.speed_mps, 0.5 * (achieved[:-1] + achieved[1:]), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(e.v[0], [float(road(w, acc, 0.0, 0.0)) for w, acc in zip(e.speed_mps, e.accel_mps2)],
                               rtol=1e-9)
    lag = np.array([0.0, 0.0, 10.0, 10.0, 10.0, 10.0]) - achieved
    assert e.speed_deficit_kmh == pytest.approx(lag.max() * 3.6, rel=1e-9) and lag.max() > 0.0


def test_external_inputs_back_on_a_changing_cycle_after_a_cut(bwd):
    """After the cut steps of a jump the bus is back on the cycle at sample 4 (step 3 brakes to it)
    and follows the deceleration to the end: from there on every step is the cycle's own."""
    from phev_ocp.cycles import Cycle
    from phev_ocp.models.inputs import external_inputs

    speed = np.array([0.0, 0.0, 10.0, 10.0, 8.0, 6.0, 4.0, 2.0])
    e = external_inputs(bwd, Cycle("jump-and-stop", np.arange(8.0), speed, np.zeros(8)))
    assert e.saturated[1] and not e.saturated[3:].any()
    achieved3 = 2.0 * e.speed_mps[2] - 2.0 * e.speed_mps[1]  # sample 3 from the mean speeds (sample 1 is 0)
    assert 8.0 < achieved3 < 10.0
    assert e.accel_mps2[3] == pytest.approx(8.0 - achieved3, rel=1e-9)
    np.testing.assert_allclose(e.speed_mps[4:], [7.0, 5.0, 3.0], rtol=1e-12)
    np.testing.assert_allclose(e.accel_mps2[4:], [-2.0] * 3, rtol=1e-12)


# ------------------------------------------------------------ the signature and its encoder ---------
def test_signature_names_units_and_run_time_defaults(bwd, ext):
    gears = tuple((f"gear_{j}", "-") for j in range(1, 13))
    v = (("tau_w_nm", "N m"), ("omega_w_radps", "rad/s"), ("omega_w_prev_radps", "rad/s"))
    s = ext.signature
    assert s.x == (("soc", "-"), ("engine_on_prev", "-")) + tuple((f"gear_prev_{j}", "-") for j in range(1, 13))
    assert s.u == (("tau_eR_nm", "N m"), ("engine_on", "-")) + gears + (("brake_w_nm", "N m"),)
    assert s.v == v and bwd.signature.v == v
    assert s.p == (("aux_power_w", "W", 0.0), ("rc_scale", "-", 1.0), ("dyn_loss_scale", "-", 1.0),
                   ("engine_inertia_scale", "-", 1.0))
    np.testing.assert_array_equal(ext.default_p(), [P.battery.aux_power_w, 1.0, 1.0, 1.0])
    assert bwd.signature.x == (("soc", "-"),) and bwd.signature.u == ext.signature.u


def test_default_p_takes_the_aux_power_of_the_parameter_set():
    """``default_p`` carries ``battery.aux_power_w`` of the model's parameter set (the built-in bus
    has 0 W, the signature's default), and ``evaluate`` without ``p`` adds it to the battery power."""
    m = build_model("bwd", P.replace({"battery.aux_power_w": 1500.0}))
    np.testing.assert_array_equal(m.default_p(), [1500.0])  # BWD's only run-time parameter
    x, u, v = [0.3], m.u_vector(0.0, 0, 3), [800.0, 12.0, 12.0]
    assert one(m, x, u, v)["p_batt_w"] - one(m, x, u, v, [0.0])["p_batt_w"] == pytest.approx(1500.0, rel=1e-12)


def test_encoder_columns_of_scalars_arrays_and_nothing(ext):
    enc = ext.encoder
    assert enc.x(0.3).shape == (14,) and enc.u(10.0, 1, 3).shape == (15,)
    X = enc.x([0.3, 0.4], 1, 2)  # arrays broadcast against scalars: one column each
    np.testing.assert_array_equal(X[:, 1], np.r_[0.4, 1.0, np.eye(12)[1]])
    assert X.shape == (14, 2)
    U = enc.u([10.0, 20.0], 1, 3)
    np.testing.assert_array_equal(U[:, 1], np.r_[20.0, 1.0, np.eye(12)[2], 0.0])
    assert enc.u([], [], []).shape == (15, 0) and enc.x([], [], []).shape == (14, 0)


def test_x_vector_defaults_to_engine_off_in_gear_1(bwd, ext):
    """``x_vector(soc)`` is the state of a bus whose engine was off in gear 1 before the step (the
    defaults of ``Encoder.x``); given, the previous engine status and gear are one-hot encoded."""
    np.testing.assert_array_equal(ext.x_vector(0.3), np.r_[0.3, 0.0, np.eye(12)[0]])
    np.testing.assert_array_equal(ext.x_vector(0.3, 1, 4), np.r_[0.3, 1.0, np.eye(12)[3]])
    np.testing.assert_array_equal(bwd.x_vector(0.3), [0.3])


def test_rounded_engine_curves_round_their_interior_corners():
    """``Components(kink_width=k)``: the engine's full-load and drag curves are rounded at every
    interior node like any 1-D curve (the corner moves by |slope change| * width * ln 2, width = k
    times the shortest step), not only clamped at their ends."""
    from phev_ocp.models.components import Components

    k = 0.02
    exact, smooth = Components(P), Components(P, kink_width=k)
    for curve, name in ((P.engine.full_load_torque_nm, "engine_max_torque"), (P.engine.drag_torque_nm, "engine_drag_torque")):
        x, y = np.asarray(curve.x, float), np.asarray(curve.y, float)
        width = k * np.min(np.diff(x))
        slopes = np.diff(y) / np.diff(x)
        f_exact, f_smooth = getattr(exact, name), getattr(smooth, name)
        assert np.any(np.diff(slopes) != 0.0)
        for i in range(1, x.size - 1):
            shift = abs(float(f_smooth(x[i] * RPM)) - float(f_exact(x[i] * RPM)))
            assert shift == pytest.approx(abs(slopes[i] - slopes[i - 1]) * width * math.log(2), rel=1e-6, abs=1e-12), (name, i)


def test_step_function_names_name_the_generated_c(bwd, ext):
    """``phev-ocp model KIND --codegen DIR`` writes ``<step name>.c``: step_bwd.c, step_ext_bwd.c."""
    assert (bwd.step.name(), ext.step.name()) == ("step_bwd", "step_ext_bwd")
    assert bwd.step.name_in() == ext.step.name_in() == ["x", "u", "v", "p"]


def test_step_outputs_with_given_transients_use_them_in_the_torque_balance(ext):
    """``step_outputs(..., transients=(r_c, tau))``, the NLP's lifted relaxation: the delivered
    engine torque is (1 - r_c) tau_eR (eq. 15) and the M/G takes tau_is + tau - tau_e (eq. 16), at
    a point where the model's own r_c and transient torque are 0 (engine on in gear 6 before and
    after, constant speed)."""
    import casadi as ca

    from phev_ocp.models.powertrain import step_outputs

    own = _ext_point(ext, 1, 6, 1, 6, 20.0, 20.0, tau_eR=200.0)
    assert own["r_c"] == 0.0 and own["tau_transient_nm"] == 0.0 and own["tau_e_nm"] == 200.0
    s = ext.signature
    x, u, v, p = (ca.SX.sym(n, len(getattr(s, n))) for n in "xuvp")
    out = step_outputs(ext.components, True, x, u, v, p, ext.dt_s, (0.25, 10.0))
    names = ("tau_e_nm", "delta_tau_e_nm", "tau_mg_nm", "tau_is_nm")
    f = ca.Function("f", [x, u, v, p], [out[n] for n in names])
    got = dict(zip(names, (float(r) for r in f(ext.x_vector(0.3, 1, 6), ext.u_vector(200.0, 1, 6),
                                                [1500.0, 20.0, 20.0], ext.default_p()))))
    assert (got["tau_e_nm"], got["delta_tau_e_nm"]) == (pytest.approx(150.0, rel=1e-12), pytest.approx(50.0, rel=1e-12))
    assert got["tau_is_nm"] == pytest.approx(own["tau_is_nm"], rel=1e-12)
    assert got["tau_mg_nm"] == pytest.approx(own["tau_is_nm"] + 10.0 - 150.0, rel=1e-12)


def test_engine_braking_cut_delivers_no_engine_torque_while_braking():
    """With ``transient.engine_braking_cut_flag = 1`` EXT-BWD delivers no engine torque in a step
    whose wheel torque is negative (sec. 3.3.1) and the whole reference otherwise (engine stays on,
    same gear: no torque reduction)."""
    cut = build_model("ext-bwd", P.replace({"transient.engine_braking_cut_flag": 1}))
    braking = _ext_point(cut, 1, 6, 1, 6, 20.0, 20.0, tau_eR=300.0, tau_w=-1500.0)
    driving = _ext_point(cut, 1, 6, 1, 6, 20.0, 20.0, tau_eR=300.0, tau_w=1500.0)
    assert (braking["tau_e_nm"], braking["delta_tau_e_nm"]) == (0.0, 300.0)
    assert driving["tau_e_nm"] == pytest.approx(300.0, rel=1e-12)
