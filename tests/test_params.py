"""Parameter loader: the built-in set, provenance, overrides and clean errors on bad input."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from phev_ocp.errors import InputError
from phev_ocp.params import DATA_DIR, DEFAULT_PARAMS_FILE, load_params


def test_builtin_set_has_paper_values_and_provenance():
    p = load_params()
    assert p.vehicle.mass_kg == 12635 and p.vehicle.final_drive_ratio == 4.72
    assert p.gearbox.gear_ratios[0] == 14.94 and len(p.gearbox.gear_ratios) == 12
    # Table 1: h = s * m * r for every gear, with the stage ratios implied by the table: r from
    # range_ratios, m from the direct-splitter gears of the high range (8, 10, 12), s from 11 / 12.
    # The printed ratios are rounded to two decimals, hence 1 %.
    gb = p.gearbox
    h = gb.gear_ratios
    s_ratio = (h[10] / h[11], 1.0)
    m_ratio = (h[7], h[9], h[11])
    for g in range(12):
        pred = s_ratio[gb.splitter_positions[g] - 1] * m_ratio[gb.main_positions[g] - 1] \
            * gb.range_ratios[gb.range_positions[g] - 1]
        assert h[g] == pytest.approx(pred, rel=1e-2), g + 1
    assert gb.range_ratios == (4.35, 1.0) and h[11] == 1.0
    assert p.provenance["vehicle.mass_kg"].status == "paper"
    assert p.provenance["mg.inertia_kgm2"].status == "estimated"
    assert p.provenance["transient.rc_engine_on_fraction"].status == "estimated"
    # the usable engine speed comes from the full-load curve (2600 rpm), not the 2200 rpm rating
    assert p.engine.max_speed_rpm == 2600
    assert p.battery.cells_in_series_count == 192


def test_rc_defaults_follow_the_section_3_3_timings():
    """The r_c estimates are dead-time fractions of the 1 s step built from sec. 3.3 timings."""
    p = load_params()
    t = p.transient
    engage = t.clutch_engagement_time_s + t.clutch_actuator_lag_s + t.engine_torque_ramp_s / 2
    dog, msync, sync, clutch_open = 0.06, 0.20, 0.10, 3 * t.clutch_actuator_lag_s
    td = t.rc_reference_step_s
    assert t.rc_engine_on_fraction == pytest.approx(engage / td, abs=5e-3)
    assert t.rc_engine_on_shift_m_fraction == pytest.approx((dog + msync + dog + engage) / td, abs=5e-3)
    assert t.rc_engine_on_shift_no_m_fraction == pytest.approx((sync + engage) / td, abs=5e-3)
    assert t.rc_shift_m_fraction == pytest.approx((clutch_open + dog + msync + dog + engage) / td, abs=5e-3)
    assert t.rc_shift_no_m_fraction == pytest.approx((clutch_open + sync + engage) / td, abs=5e-3)


def test_override_marks_estimated():
    p = load_params(overrides={"vehicle.mass_kg": 14000})
    assert p.vehicle.mass_kg == 14000
    assert p.provenance["vehicle.mass_kg"].status == "estimated"
    assert "12635" in p.provenance["vehicle.mass_kg"].ref


@pytest.fixture()
def bus_copy(tmp_path):
    shutil.copytree(DATA_DIR / "tables", tmp_path / "tables")
    dst = tmp_path / "bus.yaml"
    shutil.copy(DEFAULT_PARAMS_FILE, dst)
    return dst


def _edit(path: Path, group: str | None, key: str, value, delete=False):
    raw = yaml.safe_load(path.read_text())
    node = raw if group is None else raw[group]
    if delete:
        del node[key]
    else:
        node[key] = value
    path.write_text(yaml.safe_dump(raw))


@pytest.mark.parametrize("group,key,value,expect", [
    ("vehicle", "mass_lb", 1.0, "mass_kg"),            # wrong unit suffix -> names the right key
    ("vehicle", "mass_kg", -5.0, "positive"),          # non-physical
    ("gearbox", "efficiency_direct_eff", 1.3, "(0, 1]"),
    ("battery", "soc_min_fraction", 0.9, "soc_max"),
    ("gearbox", "gear_ratios", [1.0, 2.0], "decreasing"),
    ("engine", "colour", "red", "unknown key"),
    (None, "vehicles", {}, "unknown key"),
])
def test_bad_values_name_file_key_and_value(bus_copy, group, key, value, expect):
    _edit(bus_copy, group, key, value)
    with pytest.raises(InputError) as ei:
        load_params(bus_copy)
    msg = str(ei.value)
    assert "\n" not in msg and str(bus_copy) in msg and expect in msg


def test_missing_key(bus_copy):
    _edit(bus_copy, "vehicle", "frontal_area_m2", None, delete=True)
    with pytest.raises(InputError, match="frontal_area_m2.*required"):
        load_params(bus_copy)


def test_non_monotonic_axis_and_nan_in_table(bus_copy):
    t = bus_copy.parent / "tables" / "engine_full_load.csv"
    lines = t.read_text().splitlines()
    lines[2], lines[3] = lines[3], lines[2]
    t.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match="strictly increasing"):
        load_params(bus_copy)
    lines[2], lines[3] = lines[3], lines[2]
    lines[4] = lines[4].replace(lines[4].split(",")[1], "nan", 1)
    t.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match="finite"):
        load_params(bus_copy)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=st.text(max_size=400))
def test_garbage_yaml_never_tracebacks(tmp_path_factory, text):
    d = tmp_path_factory.mktemp("y")
    f = d / "p.yaml"
    f.write_text(text)
    # no text of 400 characters is a whole parameter set: it must be refused, in one line
    with pytest.raises(InputError) as exc:
        load_params(f)
    assert "\n" not in str(exc.value)


@settings(max_examples=200, deadline=None)
@given(x=st.floats(allow_nan=False, allow_infinity=False))
def test_yaml_reads_every_float_python_writes(x):
    """``repr`` writes ``1e-06``, which YAML 1.1 (PyYAML's default) reads as a string."""
    from phev_ocp.problem import parse_value
    from phev_ocp.yamlio import load_yaml_text

    assert load_yaml_text(f"tol: {x!r}") == {"tol": x}
    assert parse_value(repr(x)) == x


def test_yaml_keeps_quoted_and_non_numeric_exponent_text_as_strings():
    from phev_ocp.yamlio import load_yaml_text

    assert load_yaml_text("a: 1e3x\nb: '1e-6'\nc: 12") == {"a": "1e3x", "b": "1e-6", "c": 12}


_leaf = st.one_of(st.none(), st.booleans(), st.integers(-10, 10), st.floats(allow_nan=True),
                  st.text(max_size=8), st.lists(st.floats(-5, 20), max_size=3))


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(group=st.sampled_from(["vehicle", "gearbox", "engine", "mg", "battery", "transient", "control"]),
       value=_leaf, pick=st.integers(0, 50))
def test_mutated_values_give_clean_errors(tmp_path_factory, group, value, pick):
    d = tmp_path_factory.mktemp("m")
    shutil.copytree(DATA_DIR / "tables", d / "tables")
    raw = yaml.safe_load(DEFAULT_PARAMS_FILE.read_text())
    keys = sorted(raw[group])
    raw[group][keys[pick % len(keys)]] = value
    f = d / "bus.yaml"
    f.write_text(yaml.safe_dump(raw))
    try:
        ps = load_params(f)
    except InputError as exc:
        assert "\n" not in str(exc) and str(f) in str(exc)
        return
    # accepted: then the set holds exactly the value given (nothing replaced or defaulted)
    key = keys[pick % len(keys)]
    loaded = getattr(getattr(ps, group), key)
    if isinstance(value, list):
        assert tuple(float(x) for x in loaded) == tuple(float(x) for x in value)
    elif isinstance(value, str) and not isinstance(loaded, (int, float)):
        assert loaded == value
    else:
        assert value is not None and float(loaded) == float(value)
