"""``phev-ocp sweep SWEEP.yaml --out DIR``: a grid of runs on Dask (docs/sweeps.md)."""
from __future__ import annotations

from ..errors import InputError
from ..registry import COMMANDS


def print_outcome(outcome, what: str = "runs") -> None:
    """One line per run that is not ok, then the counts (stdout)."""
    for r in outcome.rows:
        if r.get("status") != "ok":
            print(f"run {r['run']}: {r.get('status')}: {r.get('error') or ''}".rstrip(": "))
    n_ok = sum(r.get("status") == "ok" for r in outcome.rows)
    n = len(outcome.rows)
    print(f"{n} {what if n != 1 else what.rstrip('s')}: {n_ok} ok, {n - n_ok} not ok "
          f"({len(outcome.computed)} run now, {len(outcome.reused)} reused); summary: {outcome.summary}")


class SweepCommand:
    """Run every combination of a sweep file's axes; skip the runs already in DIR."""

    help = "run a grid of problems (problems/sweeps/*.yaml) on Dask"

    def add_arguments(self, parser) -> None:
        parser.add_argument("sweep", help="a sweep YAML, e.g. problems/sweeps/battery_cycle_model.yaml")
        parser.add_argument("--out", required=True, help="output folder (summary.csv, runs/<hash>/)")
        parser.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                            help="a running Dask scheduler (default: a local cluster)")
        parser.add_argument("--workers", type=int, default=2, help="worker processes of the local cluster")
        parser.add_argument("--serial", action="store_true",
                            help="run here, one run after another, without Dask")

    def run(self, args) -> int:
        from ..fileio import check_output_dir
        from ..sweeps import load_sweep, run_sweep, validate_sweep
        from ..sweeps.engine import check_scheduler

        if args.workers < 1:
            raise InputError("--workers", "--workers", args.workers, "a whole number of worker processes >= 1")
        if args.scheduler is not None:
            check_scheduler(args.scheduler)
            if args.serial:
                raise InputError("--serial", "--serial", True, "either --serial or --scheduler")
        out = check_output_dir(args.out)
        sweep = load_sweep(args.sweep)
        validate_sweep(sweep)  # every key and value, before any run or output
        outcome = run_sweep(sweep, out, scheduler=args.scheduler, workers=args.workers, serial=args.serial,
                            desc=f"sweep {sweep.n_runs} runs")
        print_outcome(outcome)
        return 0 if outcome.ok else 1


COMMANDS.register("sweep")(SweepCommand())
