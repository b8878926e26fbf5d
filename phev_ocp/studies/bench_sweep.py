"""``phev-ocp bench sweep``: a sweep's throughput on a local 2-worker Dask cluster against the
same runs done one after another, each run held to one thread in both cases.

The sweep: Manhattan, EXT-BWD and BWD x ten final SoC targets, DP at the paper's resolution
(``dp_paper``): 20 runs of about 3 s (BWD) and 15 s (EXT-BWD) of one core, the size of run the
sweeps are for; each worker's start-up (imports, its own models) is a few seconds of it.  The long runs are listed first, so that the short ones fill the end.
``--fast``: ``dp_fast`` on the first 300 s (a quick look: start-up costs dominate it, so it does
not show the speedup).

Both sides start cold in a fresh process (imports, numba kernels loaded, models built on first
use, once per worker on the Dask side); the compiled C libraries are on disk for both (a warm-up
first).  Reported: the time of the runs alone and end to end (with the cluster's start and
stop), the ratio of each, the CPU time each side used, the machine's load average before and
after, and whether the two summaries agree.  ``bench_sweep.json`` and both summaries
(``bench_sweep_serial.csv``, ``bench_sweep_dask.csv``, with each run's ``wall_s`` and ``cpu_s``)
go to ``--out`` (default ``out/bench``).
"""
from __future__ import annotations

import csv
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ..registry import BENCH

SWEEP = """\
problem: manhattan_ext_bwd
set:
  solver: {solver}
{extra}axes:
  model: [ext-bwd, bwd]
  soc_final: [0.26, 0.27, 0.28, 0.29, 0.30, 0.31, 0.32, 0.33, 0.34, 0.35]
"""
TARGET_SPEEDUP = 1.7
_CHILD = """\
import json, sys, time
t0 = time.perf_counter()
from phev_ocp.progress import set_quiet
from phev_ocp.sweeps import load_sweep, run_sweep
set_quiet(True)
sw = load_sweep(sys.argv[1])
o = run_sweep(sw, sys.argv[2], serial=sys.argv[3] == "serial", workers=int(sys.argv[4]))
print(json.dumps({"runs_s": o.wall_s, "start_s": o.start_s, "total_s": time.perf_counter() - t0,
                  "n_runs": len(o.rows), "ok": o.ok, "workers": len(o.workers)}))
"""


def _run(mode: str, sweep: Path, out: Path, workers: int) -> dict:
    from ..sweeps.runner import THREAD_ENV

    env = {**os.environ, **THREAD_ENV}  # the serial baseline is held to one thread like a worker
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(sweep), str(out), mode, str(workers)],
                          capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"bench sweep ({mode}) failed: {proc.stderr[-2000:]}")
    rep = json.loads(proc.stdout.strip().splitlines()[-1])
    rep["process_s"] = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    # CPU of the process and of the workers it waited for: the work done, whatever the load
    rep["cpu_s"] = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return rep


def _run_cpu(path: Path) -> float:
    return sum(float(r["cpu_s"] or 0.0) for r in csv.DictReader(path.open()))


def _numbers(path: Path) -> list[tuple]:
    return [(r["run"], r["status"], r["fuel_l"], r["soc_final_reached"]) for r in csv.DictReader(path.open())]


@BENCH.register("sweep")
def bench_sweep(args) -> dict:
    """Serial vs 2-worker LocalCluster on the same 20 runs; writes ``bench_sweep.json``."""
    from ..fileio import atomic_write_text
    from ..progress import note

    fast = bool(getattr(args, "fast", False))
    workers = 2
    with tempfile.TemporaryDirectory(prefix="phev_ocp_bench_sweep.") as tmp:
        tmp = Path(tmp)
        sweep = tmp / "bench.yaml"
        sweep.write_text(SWEEP.format(solver="dp_fast" if fast else "dp_paper",
                                      extra="  horizon_steps: 300\n" if fast else ""))
        warm = tmp / "warm.yaml"  # compiles (or finds on disk) the C tabulation of both models
        warm.write_text(SWEEP.format(solver="dp_fast" if fast else "dp_paper", extra="  horizon_steps: 3\n")
                        .replace("[0.26, 0.27, 0.28, 0.29, 0.30, 0.31, 0.32, 0.33, 0.34, 0.35]", "[0.30]"))
        note("bench sweep: warm-up")
        _run("serial", warm, tmp / "warm", 1)
        load0 = os.getloadavg()
        note("bench sweep: serial")
        ser = _run("serial", sweep, tmp / "serial", 1)
        load1 = os.getloadavg()
        note(f"bench sweep: LocalCluster, {workers} workers")
        par = _run("dask", sweep, tmp / "dask", workers)
        load2 = os.getloadavg()
        same = _numbers(tmp / "serial" / "summary.csv") == _numbers(tmp / "dask" / "summary.csv")
        # CPU inside the runs (loading, solving) apart from the rest (imports, Dask, start, stop)
        ser["runs_cpu_s"] = _run_cpu(tmp / "serial" / "summary.csv")
        par["runs_cpu_s"] = _run_cpu(tmp / "dask" / "summary.csv")
        out = Path(getattr(args, "out", None) or "out/bench")
        out.mkdir(parents=True, exist_ok=True)
        for side in ("serial", "dask"):  # the per-run times, to look into
            atomic_write_text(out / f"bench_sweep_{side}.csv", (tmp / side / "summary.csv").read_text())
    report = {
        "sweep": "manhattan: ext-bwd, bwd x soc_final 0.26 .. 0.35, "
                 + ("dp_fast, 300 steps" if fast else "dp_paper"),
        "n_runs": ser["n_runs"], "workers": workers, "threads_per_run": 1, "cpu_count": os.cpu_count(),
        "serial": ser, "dask": par,
        "speedup_runs": ser["runs_s"] / par["runs_s"],
        "speedup_end_to_end": ser["process_s"] / par["process_s"],
        # the work of the Dask side over that of the serial one: what parallel runs cost extra
        # (each worker's imports and models, the scheduler); the bound on the speedup is
        # workers / this ratio on an otherwise idle machine
        "cpu_ratio_dask_over_serial": par["cpu_s"] / ser["cpu_s"],
        "target_speedup": TARGET_SPEEDUP,
        "summaries_equal": same,
        "load_average_1min": {"before": load0[0], "after_serial": load1[0], "after_dask": load2[0]},
        "note": "the load average counts this bench's own processes (1 serial, 2 workers) and any "
                "other work on the machine; above ~2 on 2 cores the cores were shared, and with the "
                "kernel's autogroup scheduling a session's processes share one session's CPU share, "
                "so a loaded machine hides the parallel speedup",
    }
    atomic_write_text(out / "bench_sweep.json", json.dumps(report, indent=2) + "\n")
    return report
