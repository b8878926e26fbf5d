"""A stratified random sample of the mutation check's mutants (docs/testing.md, "Mutation check").

Reads mutmut's list of mutants (``mutmut results --all true`` in the run's folder) on stdin and
prints the names of a sample: in each mutated function, the fraction ``--fraction`` of its mutants
(at least one), the first ones of a random permutation drawn with a fixed seed, among the mutants
the default selection names (``DEFAULT``, the globs of ``run_mutmut.sh``).  The same mutmut
version, tree and seed give the same sample, so the score of a sample can be checked by anyone,
and a smaller fraction's sample is part of a larger one's.

    mutmut results --all true | python tests/mutation/sample.py --fraction 0.1 --seed 21

``--pending`` keeps only the mutants whose status is ``not checked``, and ``--globs`` replaces the
default selection: ``run_mutmut.sh`` resumes a run with them, because ``mutmut run`` re-runs every
mutant it is given by name or glob, checked or not.
"""
from __future__ import annotations

import argparse
import fnmatch
import random
import sys
from collections import defaultdict

#: the default selection of run_mutmut.sh (keep the two in step)
DEFAULT = ("phev_ocp.models.*", "phev_ocp.results.*", "phev_ocp.closed_loop.x_soc_corrected_fuel__mutmut_*",
           "phev_ocp.methods.dp.kernels.*", "phev_ocp.methods.dp.value.*",
           "phev_ocp.methods.dp.solver.xǁDPSolverǁ_backward__mutmut_*")
#: outside the check: the forward model is the validation plant, checked by its own tests
#: (tests/test_forward*.py: energy closure, tracking, transients), whose runs are too slow for a
#: per-mutant test subset (docs/testing.md).  pyproject.toml's ``do_not_mutate`` keeps mutmut from
#: generating these; the filter keeps the sample the same on a list that still has them.
EXCLUDE = ("phev_ocp.models.forward.*",)


def sample(names, fraction: float, seed: int, globs=DEFAULT) -> list[str]:
    """The sample of ``names`` (mutant names), stratified by the mutated function."""
    by_function = defaultdict(list)
    for name in names:
        if any(fnmatch.fnmatchcase(name, g) for g in globs) and not any(
                fnmatch.fnmatchcase(name, g) for g in EXCLUDE):
            by_function[name.rsplit("__mutmut_", 1)[0]].append(name)
    rng = random.Random(seed)
    out = []
    for function in sorted(by_function):
        members = sorted(by_function[function], key=lambda n: int(n.rsplit("_", 1)[1]))
        # a whole permutation whatever the fraction, so that samples are nested: the 5 % sample is
        # part of the 10 % one, and a later, larger run reuses what a smaller one checked
        order = rng.sample(members, len(members))
        k = max(1, round(fraction * len(members)))
        out += sorted(order[:k], key=lambda n: int(n.rsplit("_", 1)[1]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fraction", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--pending", action="store_true", help="only the mutants not checked yet")
    ap.add_argument("--globs", nargs="+", default=list(DEFAULT), help="the selection (default: run_mutmut.sh's)")
    args = ap.parse_args(argv)
    if not 0.0 < args.fraction <= 1.0:
        print(f"sample.py: --fraction {args.fraction} is outside (0, 1]", file=sys.stderr)
        return 2
    status = {}
    for ln in sys.stdin:
        if "__mutmut_" in ln:
            name, _, st = ln.partition(": ")
            status[name.strip()] = st.strip()
    picked = sample(list(status), args.fraction, args.seed, tuple(args.globs))
    if args.pending:
        picked = [n for n in picked if status[n] == "not checked"]
    print("\n".join(picked))
    return 0


if __name__ == "__main__":
    sys.exit(main())
