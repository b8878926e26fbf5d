"""``phev-ocp identify`` (issue 20): EXT-BWD's r_c (eq. 17) and Delta t_idle from FWD experiments.

The quick design (two experiments per mode) in CasADi's virtual machine, through the command line.
"""
from __future__ import annotations

import json

import pytest

from phev_ocp.cli import main
from phev_ocp.commands.identify import IDLE_KEY, MODES, design, mode_of
from phev_ocp.models import build_model
from phev_ocp.models.forward import build_forward
from phev_ocp.params import load_params


@pytest.fixture(scope="module")
def fm():
    return build_forward(load_params())


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    folder = tmp_path_factory.mktemp("identify")
    assert main(["--quiet", "identify", "--quick", "--no-codegen", "--out", str(folder)]) == 0
    return folder


def test_modes_of_appendix_c(fm):
    # gear 6 -> 7 changes the m stage of Table 1; 11 -> 12 only the splitter
    assert fm.stage_positions(6)[1] != fm.stage_positions(7)[1]
    assert fm.stage_positions(11)[1] == fm.stage_positions(12)[1]
    assert mode_of(fm, 0, 7, 7) == "engine_on"
    assert mode_of(fm, 0, 6, 7) == "engine_on_shift_m"
    assert mode_of(fm, 0, 11, 12) == "engine_on_shift_no_m"
    assert mode_of(fm, 1, 6, 7) == "shift_m"
    assert mode_of(fm, 1, 11, 12) == "shift_no_m"
    assert mode_of(fm, 1, 7, 7) is None


def test_the_design_covers_every_mode_within_the_engine_speed_range(fm):
    exps = design(fm)
    assert {e.mode for e in exps} == set(MODES)
    c = fm.components
    io, rw = fm.params.vehicle.final_drive_ratio, fm.params.vehicle.wheel_radius_m
    for e in exps:
        w_mg = io * c.ratios[e.gear - 1] * (e.speed_kmh / 3.6 + 0.8) / rw
        assert c.omega_idle < w_mg < c.omega_e_max


def test_identified_values_and_spread(out):
    found = json.loads((out / "identify.json").read_text())
    vals, spread = found["values"], found["spread"]
    assert set(vals) == {k for k, _ in MODES.values()} | {IDLE_KEY}
    tr = load_params().transient
    for key, _ in MODES.values():
        assert 0.0 < vals[key] < 1.0
        assert spread[key]["min"] <= vals[key] <= spread[key]["max"] and spread[key]["n"] == 2
    # the engine delivers nothing while the clutch engages (eq. 14's 0.27 s) nor while its torque
    # ramps, so r_c of an engine start is at least that fraction of the 1 s step
    assert vals["rc_engine_on_fraction"] > tr.clutch_engagement_time_s + tr.engine_torque_ramp_s / 2
    # an m-stage change adds the M/G synchronization and the dog engagement to a shift
    assert vals["rc_shift_m_fraction"] > vals["rc_shift_no_m_fraction"]
    assert vals["rc_engine_on_shift_m_fraction"] > vals["rc_engine_on_shift_no_m_fraction"]
    # the engine reaches idle within the clutch engagement and its lag
    assert 0.1 < vals[IDLE_KEY] < tr.clutch_engagement_time_s + 3 * tr.clutch_actuator_lag_s
    assert (out / "identify_rc.png").stat().st_size > 10_000
    rows = (out / "identify_experiments.csv").read_text().splitlines()
    assert len(rows) == 1 + found["n_experiments"] and rows[0].startswith("mode,speed_kmh")


def test_the_parameter_set_carries_them_with_provenance(out):
    found = json.loads((out / "identify.json").read_text())
    ps = load_params(out / "identify_params.yaml")
    for key, val in found["values"].items():
        assert getattr(ps.transient, key) == pytest.approx(val, rel=1e-3)
        pr = ps.provenance[f"transient.{key}"]
        assert pr.status == "derived" and "phev-ocp identify" in pr.ref
    assert ps.vehicle == load_params().vehicle  # everything else unchanged
    # EXT-BWD built from it uses them: r_c of an engine start in the same gear
    from phev_ocp.models.inputs import point_inputs

    ext = build_model("ext-bwd", ps)
    x = ext.encoder.x(0.3, 0.0, 7)
    u = ext.encoder.u(300.0, 1.0, 7)
    v = point_inputs(ext, speed_kmh=35.0, accel_mps2=0.3)
    assert float(ext.evaluate(x, u, v)["r_c"].ravel()[0]) == pytest.approx(found["values"]["rc_engine_on_fraction"],
                                                                           rel=1e-3)


def test_a_stored_identification_is_reused_only_for_the_same_parameter_values(tmp_path, monkeypatch):
    import shutil

    from phev_ocp.commands import identify as ident
    from phev_ocp.params import DEFAULT_PARAMS_FILE

    base = load_params()
    key = ident.identification_key(base)
    # the same values from a copy elsewhere: the same key (the path is not what counts)
    copy_dir = tmp_path / "copy"
    shutil.copytree(DEFAULT_PARAMS_FILE.parent, copy_dir)
    assert ident.identification_key(load_params(copy_dir / DEFAULT_PARAMS_FILE.name)) == key
    # a changed value, or a changed table, from the same file: another key
    changed = base.replace({"forward.engine_boost_free_torque_fraction": 0.5})
    assert changed.source == base.source and ident.identification_key(changed) != key
    table = copy_dir / "tables" / "engine_full_load.csv"
    lines = table.read_text().splitlines()
    head, first = lines[0], lines[1].split(",")
    first[1] = repr(float(first[1]) * 1.01)  # max_torque_nm
    table.write_text("\n".join([head, ",".join(first), *lines[2:]]) + "\n")
    assert ident.identification_key(load_params(copy_dir / DEFAULT_PARAMS_FILE.name)) != key

    calls = []
    monkeypatch.setattr(ident, "identify", lambda params, quick=False: calls.append(params) or {"new": True})
    stored = {"values": {"rc_engine_on_fraction": 0.4}, "quick": False, "key": key}
    (tmp_path / "identify.json").write_text(json.dumps(stored))
    assert ident.load_or_identify(tmp_path, base)["loaded_from"] == str(tmp_path / "identify.json")
    assert ident.load_or_identify(tmp_path, changed) == {"new": True} and calls == [changed]
    (tmp_path / "identify.json").write_text(json.dumps({**stored, "key": None}))  # made by older code
    assert ident.load_or_identify(tmp_path, base) == {"new": True}
