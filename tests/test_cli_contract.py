"""The CLI contract under random bad input: random cycle files and random ``--set`` overrides.

Whatever the input, ``phev-ocp`` exits with 0, 1 or 2, never prints a traceback, and leaves the
output folder either absent (bad input) or complete.  An exit code of 2 comes with one line that
names the source of the bad value.
"""
from __future__ import annotations

import warnings

import yaml
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from phev_ocp.cli import main

_COMPLETE = (["result.json"], ["result.json", "trajectory.csv"])


def _contract(capsys, argv, out, source: str | None = None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(argv)
    err = capsys.readouterr().err
    event(f"exit code {rc}")  # pytest --hypothesis-show-statistics shows the mix
    assert rc in (0, 1, 2), (rc, err)
    assert "Traceback" not in err, err
    if rc == 2:
        lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("phev-ocp: warning:")]
        assert len(lines) == 1 and lines[0].startswith("phev-ocp: error:"), err
        if source is not None:
            assert source in lines[0], (source, lines[0])
        assert not out.exists(), sorted(p.name for p in out.iterdir())
    else:
        assert sorted(p.name for p in out.iterdir()) in _COMPLETE, sorted(p.name for p in out.iterdir())
    return rc


# ---- random cycle files -----------------------------------------------------------------------
_NUMBER = st.one_of(st.floats(-50, 150, allow_nan=False), st.integers(-5, 200),
                    st.sampled_from(["nan", "inf", "-inf", "", "1e400", "abc", "1,5", " 7 ", "0x10"]))
_HEADER = st.sampled_from(["time_s,speed_kmh", "speed_kmh,time_s", "time_s,speed_kmh,grade_pct", "time,speed",
                           "time_s;speed_kmh", "time_s,speed_kmh,speed_kmh", "time_s,speed_mps", "",
                           "\ufefftime_s,speed_kmh", "time_s,speed_kmh,bogus"])


@st.composite
def _cycle_text(draw) -> bytes:
    """A good cycle with 0-3 defects: a header, a cell, a row's length, the time grid, the bytes."""
    n = draw(st.integers(2, 30))
    dt = draw(st.sampled_from([1.0, 0.5, 2.0]))
    header = "time_s,speed_kmh"
    rows = [[f"{i * dt:g}", f"{draw(st.floats(0, 60)):.3f}"] for i in range(n)]
    tail, junk = "\n", b""
    for kind in draw(st.lists(st.sampled_from(["header", "cell", "row", "time", "bytes", "empty", "tail"]),
                              max_size=3)):
        if kind in ("cell", "row", "time") and not rows:
            continue
        if kind == "header":
            header = draw(_HEADER)
        elif kind == "cell":
            rows[draw(st.integers(0, len(rows) - 1))][0 if draw(st.booleans()) else -1] = str(draw(_NUMBER))
        elif kind == "row":
            i = draw(st.integers(0, len(rows) - 1))
            rows[i] = rows[i][:1] if draw(st.booleans()) else rows[i] + ["1"]
        elif kind == "time":
            rows[draw(st.integers(0, len(rows) - 1))][0] = f"{draw(st.floats(-10, 100)):g}"
        elif kind == "bytes":
            junk = b"\xff\xfe"  # not UTF-8
        elif kind == "empty":
            rows = rows[:draw(st.integers(0, 1))]
        else:
            tail = draw(st.sampled_from(["", "\n\n", "\n# end\n", "\n,\n"]))
    return ("\n".join([header, *(",".join(r) for r in rows)]) + tail).encode() + junk


@given(_cycle_text(), st.sampled_from(["solve", "simulate"]))
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_any_cycle_file_keeps_the_contract(capsys, tmp_path_factory, raw, command):
    tmp = tmp_path_factory.mktemp("cyc")
    cyc = tmp / "c.csv"
    cyc.write_bytes(raw)
    out = tmp / "out"
    if command == "solve":
        prob = tmp / "p.yaml"
        prob.write_text(yaml.safe_dump({"cycle": "c.csv", "model": "bwd", "soc_initial": 0.3, "soc_final": 0.3,
                                        "solver": "dp_fast", "horizon_steps": 20}))
        argv = ["--quiet", "solve", str(prob), "--out", str(out), "--no-plots"]
    else:
        argv = ["--quiet", "simulate", "--strategy", "rb-ecms", "--model", "bwd", "--cycle", str(cyc),
                "--out", str(out), "--no-plots", "--set", "fuel_correction=false"]
    # the only bad input here is the cycle file: its error names it
    _contract(capsys, argv, out, source="c.csv")


# ---- random --set overrides -------------------------------------------------------------------
_SET_KEYS = ["soc_initial", "soc_final", "horizon_steps", "time_step_s", "model", "cycle", "solver",
             "engine_on_initial", "gear_initial", "max_speed_deficit_kmh", "bogus",
             "solver.soc_levels", "solver.soc_min", "solver.soc_max", "solver.bogus", "solver.codegen",
             "param_overrides.vehicle.mass_kg", "param_overrides.battery.aux_power_w",
             "param_overrides.vehicle", "param_overrides.nope.x", "param_overrides.sample_time_s"]
_SET_VALUES = st.one_of(
    st.sampled_from(["", "nan", "inf", "-1", "0", "1", "0.5", "1e9", "1e-9", "true", "null", "[1, 2]", "{a: 1}",
                     "bwd", "ext-bwd", "fwd", "hdudds", "manhattan", "nope", "dp_fast", "bonmin", "'0.3'",
                     "[", "{", "!!python/object:os.system", "&a [*a]", "0.30", "12", "13", "3.5"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10, 10**6).map(str),
    st.text(max_size=5))


@given(st.lists(st.tuples(st.sampled_from(_SET_KEYS), _SET_VALUES), min_size=1, max_size=3))
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_any_set_override_keeps_the_contract(capsys, tmp_path_factory, pairs):
    tmp = tmp_path_factory.mktemp("set")
    out = tmp / "out"
    # a small problem, so that an override that happens to be good solves in well under a second;
    # the horizon comes last so that no drawn override lengthens the run
    argv = ["--quiet", "solve", "hdudds_bwd", "--out", str(out), "--no-plots", "--set", "solver=dp_fast"]
    for k, v in pairs:
        if k in ("horizon_steps", "time_step_s", "solver.soc_levels", "cycle"):
            continue  # lengths and grids are exercised by the loader tests; here they would only cost time
        argv += ["--set", f"{k}={v}"]
    argv += ["--set", "horizon_steps=15"]
    _contract(capsys, argv, out)


@given(st.sampled_from(["horizon_steps", "time_step_s", "solver.soc_levels"]), _SET_VALUES)
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_any_size_override_keeps_the_contract(capsys, tmp_path_factory, key, value):
    """Sizes and steps, bounded from above so that a good one stays a short run."""
    try:
        big = float(value) > 60
    except ValueError:
        big = False
    tmp = tmp_path_factory.mktemp("size")
    out = tmp / "out"
    argv = ["--quiet", "solve", "hdudds_bwd", "--out", str(out), "--no-plots", "--set", "solver=dp_fast"]
    if key != "horizon_steps":
        argv += ["--set", "horizon_steps=12"]
    if not big:
        argv += ["--set", f"{key}={value}"]
    _contract(capsys, argv, out, source="--set" if not big else None)
