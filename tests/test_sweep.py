"""Sweeps on Dask (phev_ocp.sweeps, ``phev-ocp sweep``): a 2-worker LocalCluster gives the
serial runs' summary; a failed run and a killed worker are recorded and a rerun does only them;
bad sweep files are one line and exit 2."""
from __future__ import annotations

import csv
import json
import logging
import os
import signal
import sys
import time

import pytest

from phev_ocp.cli import main
from phev_ocp.sweeps import load_sweep, run_sweep, validate_sweep
from phev_ocp.sweeps.engine import LOCAL_CONFIG
from phev_ocp.sweeps.runner import THREAD_ENV, run_task

SWEEP = """\
problem: manhattan_bwd
set:
  solver: dp_fast
  horizon_steps: 40
axes:
  model: [bwd, ext-bwd]
  soc_final: [0.29, 0.30, 0.31]
"""
TIMING = {"wall_s", "cpu_s", "reused"}


@pytest.fixture(scope="module")
def cluster():
    import cloudpickle
    import dask
    from distributed import LocalCluster

    # the runner below is sent to the workers by value (they need not import this test module)
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    with dask.config.set(LOCAL_CONFIG):
        cl = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                          silence_logs=logging.CRITICAL, env=dict(THREAD_ENV))
    yield cl
    cl.close()
    cloudpickle.unregister_pickle_by_value(sys.modules[__name__])


@pytest.fixture()
def sweep(tmp_path):
    path = tmp_path / "small.yaml"
    path.write_text(SWEEP)
    sw = load_sweep(path)
    validate_sweep(sw)
    return sw


def _rows(path):
    return list(csv.DictReader(path.open()))


def _strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def test_two_workers_give_the_serial_summary_and_reuse_their_models(cluster, sweep, tmp_path):
    par = run_sweep(sweep, tmp_path / "dask", scheduler=cluster.scheduler_address)
    ser = run_sweep(sweep, tmp_path / "serial", serial=True)
    assert len(par.rows) == 6 and par.ok, par.rows
    # the same numbers, bit for bit, in grid order, under the same run hashes
    assert _strip(_rows(tmp_path / "dask" / "summary.csv")) == _strip(_rows(tmp_path / "serial" / "summary.csv"))
    rows = _rows(tmp_path / "dask" / "summary.csv")
    assert [(r["model"], float(r["soc_final"])) for r in rows] == \
        [(m, s) for m in ("bwd", "ext-bwd") for s in (0.29, 0.30, 0.31)]
    for r in rows:
        res = json.loads((tmp_path / "dask" / "runs" / r["run"] / "result.json").read_text())
        assert res["status"] == "ok" and res["fuel_l"] == float(r["fuel_l"])
        assert res["metadata"]["sweep"]["values"] == {"model": r["model"], "soc_final": float(r["soc_final"])}
        assert abs(res["soc_final"] - float(r["soc_final"])) <= 0.005
    # both workers ran; a worker builds each model once and reuses it (and its compiled
    # tabulation) for the next runs: some worker did more runs than it built models
    stats = list(par.workers.values())
    assert len(stats) == 2 and all(s["models_built"] <= 2 for s in stats)
    assert any(s["runs"] > s["models_built"] for s in stats)
    # a rerun finds every Result and runs nothing
    again = run_sweep(sweep, tmp_path / "dask", scheduler=cluster.scheduler_address)
    assert again.computed == [] and len(again.reused) == 6
    assert _strip(_rows(tmp_path / "dask" / "summary.csv")) == _strip(rows)


def _flaky(task):
    """One run fails in its solver (a SoC grid that excludes the initial SoC, an error only the
    solve finds); one kills its worker process while it runs."""
    v = task["values"]
    if v == {"model": "bwd", "soc_final": 0.31}:
        task = {**task, "sets": {**task["sets"], "solver.soc_min": 0.35, "solver.soc_max": 0.40}}
    if v == {"model": "ext-bwd", "soc_final": 0.29}:
        os.kill(os.getpid(), signal.SIGKILL)
        time.sleep(60)
    return run_task(task)


def test_a_failed_run_and_a_killed_worker_are_recorded_and_a_rerun_does_only_them(cluster, sweep, tmp_path):
    from distributed import Client

    out = tmp_path / "out"
    first = run_sweep(sweep, out, scheduler=cluster.scheduler_address, runner=_flaky)
    by = {(r["model"], r["soc_final"]): r for r in first.rows}
    failed, killed = by[("bwd", 0.31)], by[("ext-bwd", 0.29)]
    assert failed["status"] == "error" and "soc_initial" in failed["error"]
    assert killed["status"] == "error" and "worker died" in killed["error"]
    others = [r for r in first.rows if r not in (failed, killed)]
    assert len(others) == 4 and all(r["status"] == "ok" for r in others)
    runs = out / "runs"
    assert sorted(p.name for p in runs.iterdir() if not p.name.startswith(".")) == sorted(r["run"] for r in others)
    summary = _rows(out / "summary.csv")
    assert [r["status"] for r in summary].count("error") == 2
    assert all(r["error"] and "\n" not in r["error"] for r in summary if r["status"] == "error")
    with Client(cluster.scheduler_address) as c:  # the nanny has restarted the killed worker
        c.wait_for_workers(2, timeout=60)
    second = run_sweep(sweep, out, scheduler=cluster.scheduler_address)
    assert sorted(second.computed) == sorted([failed["run"], killed["run"]])
    assert sorted(second.reused) == sorted(r["run"] for r in others)
    assert second.ok


BAD = [
    ("problem: nowhere\naxes: {model: [bwd]}\n", "problem", "nowhere"),
    ("problem: manhattan_bwd\naxes: {model: [bwd]}\nworkers: 3\n", "workers", "unknown key"),
    ("problem: manhattan_bwd\naxes: {strategy: [rb-ecms]}\n", "axes.strategy", "a problem key"),
    ("problem: manhattan_bwd\naxes: {model: bwd}\n", "axes.model", "a non-empty list"),
    ("problem: manhattan_bwd\naxes: {model: [bwd, bwd]}\n", "axes.model", "each value once"),
    ("problem: manhattan_bwd\naxes: {model: [bwd, fwd]}\n", "axes.model", "'fwd'"),
    ("problem: manhattan_bwd\naxes: {cycle: [manhattan, mars]}\n", "axes.cycle", "'mars'"),
    ("problem: manhattan_bwd\naxes: {vehicle.battery.n_cells_series: [150]}\n",
     "axes.vehicle.battery.n_cells_series", "150"),
    ("problem: manhattan_bwd\naxes: {vehicle.battery.cells_in_series_count: [192, -5]}\n",
     "axes.vehicle.battery.cells_in_series_count", "-5"),
    ("problem: manhattan_bwd\nset: {solver: dp_fast}\naxes: {solver.soc_levels: [81, 1]}\n",
     "axes.solver.soc_levels", "1"),
    ("problem: manhattan_bwd\nset: {soc_final: 1.5}\naxes: {model: [bwd]}\n", "set.soc_final", "1.5"),
]


@pytest.mark.parametrize("text,field,value", BAD, ids=[b[1] + "-" + str(i) for i, b in enumerate(BAD)])
def test_a_bad_sweep_file_is_one_line_and_exit_2(text, field, value, tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    out = tmp_path / "out"
    rc = main(["sweep", str(path), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert str(path) in lines[0] and field in lines[0] and value in lines[0], lines[0]
    assert not out.exists()
