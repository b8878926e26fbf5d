"""``phev-ocp calibrate ecms`` on a tiny problem, and controller presets."""
from __future__ import annotations

import pytest
import yaml
from conftest import builtin_cycle_head

from phev_ocp.cli import main
from phev_ocp.controllers.base import build_controller
from phev_ocp.controllers.calibration import calibrate
from phev_ocp.errors import InputError


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    cyc = builtin_cycle_head(tmp_path_factory, "manhattan", 150)
    return cyc.source if getattr(cyc, "source", None) else cyc


def test_calibration_improves_its_objective_on_a_cycle_head(tiny):
    cal = calibrate("rb-ecms", str(tiny), "bwd", parameters=["a_ek_g_per_kwh", "k_soc_w"], max_evaluations=8)
    assert cal.n_evaluations >= 6
    assert cal.objective < cal.initial_objective
    assert set(cal.options) >= {"a_ek_g_per_kwh", "k_soc_w"}
    assert min(h["objective"] for h in cal.history) == pytest.approx(cal.objective)


def test_calibrate_command_writes_a_preset_that_simulate_loads(tiny, tmp_path):
    rc = main(["--quiet", "calibrate", "ecms", "--cycle", str(tiny), "--strategy", "rb-ecms", "--model", "bwd",
               "--parameters", "p_on_w", "--adaptation", "none", "--max-evaluations", "3",
               "--out-dir", str(tmp_path), "--name", "tiny"])
    assert rc == 0
    path = tmp_path / "tiny.yaml"
    data = yaml.safe_load(path.read_text())
    assert data["strategy"] == "rb-ecms" and "p_on_w" in data["options"]
    ctrl = build_controller("rb-ecms", options={"preset": str(path), "soc_reference": 0.3})
    assert ctrl.rb.p_on_w == pytest.approx(data["options"]["p_on_w"])
    # an option beside the preset overrides it
    ctrl = build_controller("rb-ecms", options={"preset": str(path), "p_on_w": 99e3})
    assert ctrl.rb.p_on_w == 99e3
    with pytest.raises(InputError, match="strategy"):
        build_controller("rb-ecms-ext", options={"preset": str(path)})


def test_unknown_preset_and_parameter_are_named(tiny):
    with pytest.raises(InputError, match="preset"):
        build_controller("rb-ecms", options={"preset": "no_such_preset"})
    with pytest.raises(InputError, match="parameters"):
        calibrate("rb-ecms", str(tiny), "bwd", parameters=["k_soc"], max_evaluations=2)


def test_dp_reference_objective_is_the_excess_over_dp_at_the_runs_own_final_soc(tiny):
    """``reference="dp"``: every evaluation scores V_f / V_f*(SoC(t_f)) - 1 plus the band penalty
    against a DP sweep (SoC_R +- band) solved once; the held-out cycle gets its own sweep."""
    from phev_ocp.studies.table3 import interpolate_optimum

    band = 0.01
    cal = calibrate("rb-ecms", str(tiny), "bwd", parameters=["a_ek_g_per_kwh"], max_evaluations=2,
                    soc_band=band, reference="dp", reference_preset="dp_fast", holdout=[str(tiny)])
    (name, pts), = cal.dp_points.items()
    assert len(pts) == 3 and all(p[1] >= 0 for p in pts)  # SoC_f 0.29, 0.30, 0.31
    assert len(cal.history) >= 2
    for rec in cal.history:
        c = rec["cycles"][name]
        opt, _ = interpolate_optimum([tuple(p) for p in pts], c["soc_final"])
        assert c["excess_pct"] == pytest.approx(100 * (c["fuel_l"] / opt - 1))
        over = max(0.0, abs(c["soc_final"] - 0.30) - band) / band
        assert rec["objective"] == pytest.approx(c["excess_pct"] / 100 + 10.0 * over ** 2)
    # the held-out run (here the same cycle) is the best point's run, scored against its own sweep
    assert cal.holdout[name]["excess_pct"] == pytest.approx(cal.best["cycles"][name]["excess_pct"])
    pre = cal.preset()["calibration"]
    assert pre["reference"] == "dp" and pre["reference_preset"] == "dp_fast"
    with pytest.raises(InputError, match="reference"):
        calibrate("rb-ecms", str(tiny), "bwd", parameters=["a_ek_g_per_kwh"], reference="dpp")


def test_no_dp_reference_is_a_failed_calibration_and_writes_no_preset(tiny, tmp_path, monkeypatch, capsys):
    """A DP reference with no solution scores every run as failed (never a NaN in the search),
    and the command exits 1 with one line and no preset."""
    from phev_ocp.controllers import calibration

    monkeypatch.setattr(calibration, "dp_reference", lambda *a, **k: {"points": [], "runs": []})
    cal = calibrate("rb-ecms", str(tiny), "bwd", parameters=["a_ek_g_per_kwh"], max_evaluations=2,
                    reference="dp")
    assert cal.objective == 1e3 and all(h["objective"] == 1e3 for h in cal.history)
    rc = main(["--quiet", "calibrate", "ecms", "--cycle", str(tiny), "--strategy", "rb-ecms", "--model", "bwd",
               "--parameters", "a_ek_g_per_kwh", "--max-evaluations", "2", "--reference", "dp",
               "--out-dir", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and list(tmp_path.iterdir()) == []
    assert err[-1].startswith("phev-ocp: calibrate: the DP reference (dp_paper) found no solution on")
