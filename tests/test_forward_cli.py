"""``phev-ocp simulate --model fwd`` from the command line: a closed-loop run on a user CSV cycle,
and the open-loop replay (``--controls``) of a DP solution's trajectory.csv (paper sec. 5.3).

The forward plant runs in CasADi's virtual machine (``--set plant_codegen=false``), so no C is
compiled; the cycle is the first 40 s of HD-UDDS as a user file.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from phev_ocp.cli import main
from phev_ocp.cycles import BUILTIN_CYCLES

SECONDS = 40


@pytest.fixture(scope="module")
def user_cycle(tmp_path_factory):
    lines = BUILTIN_CYCLES["hdudds"].read_text().splitlines()
    path = tmp_path_factory.mktemp("cyc") / "my_launch.csv"
    path.write_text("\n".join(lines[:SECONDS + 2]) + "\n")
    return path


@pytest.fixture(scope="module")
def dp_out(tmp_path_factory, user_cycle):
    out = tmp_path_factory.mktemp("dp") / "dp"
    rc = main(["--quiet", "solve", "problems/hdudds_ext_bwd.yaml", "--out", str(out), "--no-plots",
               "--set", "solver=dp_fast", "--set", f"cycle={user_cycle}"])
    assert rc == 0
    return out


def _read(folder):
    res = json.loads((folder / "result.json").read_text())
    traj = np.genfromtxt(folder / "trajectory.csv", delimiter=",", names=True)
    trace = np.genfromtxt(folder / "trace.csv", delimiter=",", names=True)
    return res, traj, trace


def test_closed_loop_on_a_user_cycle(tmp_path, user_cycle, capsys):
    out = tmp_path / "fwd"
    rc = main(["--quiet", "simulate", "--model", "fwd", "--strategy", "rb-ecms-gsd", "--cycle", str(user_cycle),
               "--out", str(out), "--no-plots", "--set", "fuel_correction=false", "--set", "plant_codegen=false"])
    res, traj, trace = _read(out)
    assert rc == 0 and res["status"] == "ok", res["message"]
    assert res["model"] == "fwd" and res["cycle"] == "my_launch"
    assert traj.size == SECONDS and trace.size == SECONDS * 50  # 1 Hz and 20 ms
    assert res["metadata"]["integrator"]["backend"] == "casadi-vm"
    assert abs(res["energy_balance_closure"]) < 0.005
    assert traj["speed_kmh"].max() > 20.0
    # the folder is one unit: nothing but what Result.write staged
    assert sorted(p.name for p in out.iterdir()) == ["result.json", "trace.csv", "trajectory.csv"]


def test_replay_of_a_dp_solution(tmp_path, dp_out, user_cycle):
    dp = json.loads((dp_out / "result.json").read_text())
    assert dp["status"] == "ok" and dp["model"] == "ext-bwd"
    dp_traj = np.genfromtxt(dp_out / "trajectory.csv", delimiter=",", names=True)
    out = tmp_path / "fwd_dp"
    rc = main(["--quiet", "simulate", "--model", "fwd", "--controls", str(dp_out / "trajectory.csv"),
               "--cycle", str(user_cycle), "--out", str(out), "--no-plots", "--set", "plant_codegen=false"])
    res, traj, trace = _read(out)
    assert rc == 0 and res["status"] == "ok", res["message"]
    assert res["method"] == "stored-controls" and res["metadata"]["controls"].endswith("trajectory.csv")
    assert traj.size == SECONDS and trace.size == SECONDS * 50
    # open loop: the plant is handed DP's engine commands and gears; a shift waits while the
    # clutch engages the engine, so a gear may come a step or two late (37 of 40 agree here)
    assert np.array_equal(trace["engine_on_request"][::50], dp_traj["engine_on"])
    assert np.array_equal(trace["gear_target"][::50], dp_traj["gear"])
    assert np.mean(traj["gear"] == dp_traj["gear"]) >= 0.85 and traj["gear"][-1] == dp_traj["gear"][-1]
    # and ends near DP's planned SoC (EXT-BWD plans what FWD does, sec. 5.3)
    assert abs(res["soc_final"] - dp["soc_final"]) < 0.01


def test_controls_and_strategy_are_exclusive(tmp_path, user_cycle, capsys):
    rc = main(["simulate", "--model", "fwd", "--cycle", str(user_cycle), "--out", str(tmp_path / "x")])
    assert rc == 2
    assert "--strategy/--controls" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_plant_codegen_must_be_a_boolean(tmp_path, user_cycle, capsys):
    rc = main(["simulate", "--model", "fwd", "--strategy", "rb-ecms", "--cycle", str(user_cycle),
               "--out", str(tmp_path / "x"), "--set", "plant_codegen=3"])
    assert rc == 2
    assert "plant_codegen" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_fig15_validation_plumbing(tmp_path, user_cycle):
    """The sec. 5.3 validation of `reproduce fig15` on the short user cycle: DP of BWD, EXT-BWD and
    EXT-BWD with given r_c, each replayed on FWD; the rows and the figure."""
    from phev_ocp.studies.fig15 import RUNS, plot_fig15, rows_of, validate_cycle

    from phev_ocp.commands.identify import MODES

    over = {f"transient.{key}": 0.7 for key, _ in MODES.values()}
    runs = validate_cycle("hdudds", "dp_fast", over, tmp_path, codegen=False, cycle_path=str(user_cycle))
    assert set(runs) == set(RUNS)
    # the EXT-BWD of the "identified" run has the given r_c in its transient steps
    rc = np.asarray(runs["ext-bwd-id"]["dp"].trajectory["r_c"])
    partial = rc[(rc > 0) & (rc < 1)]
    assert partial.size and np.allclose(partial, 0.7)
    rows = rows_of("my_launch", runs)
    for r in rows:
        assert r["dp_status"] == "ok"
        assert r["fuel_err_pct"] == pytest.approx(100 * (r["model_fuel_l"] - r["fwd_fuel_l"]) / r["fwd_fuel_l"])
        assert r["fwd_soc_final"] == runs[r["run"]]["fwd"].summary["soc_final"]
    plot_fig15({"my_launch": runs}, tmp_path / "fig15.png")
    assert (tmp_path / "fig15.png").stat().st_size > 10_000
