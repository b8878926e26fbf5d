"""The mutation score of a run, with every surviving mutant's verdict (docs/testing.md).

Reads mutmut's statuses (``mutmut results --all true`` in the run's folder, a file or stdin) and the
verdicts of ``tests/mutation/verdicts.csv`` (``name,verdict,note``; ``verdict`` one of
``equivalent``, ``round-off``, ``gap``, ``caught``; a gap's note names its entry of
``listed_mutations.GAP_MUTATIONS``; ``caught`` is a mutant mutmut stopped at its time limit that a
named test fails on when run without one), and prints, per module of the default selection (``sample.DEFAULT``):
the mutants, how many mutmut killed, how many survived (or timed out, or no test reached), how
many are not checked yet, and the survivors' verdicts.  The scores:

* raw: killed / checked;
* with the verdicts: (killed + gaps, each now caught by a named test, + caught) / (checked -
  equivalent); a round-off survivor stays a survivor.

``--strict`` exits 1 when a checked mutant that mutmut did not kill has no verdict, or when a
mutant is not checked yet.

    (cd RUN && mutmut results --all true) | python tests/mutation/score.py [--sample sample.txt] [--strict]
"""
from __future__ import annotations

import argparse
import csv
import fnmatch
import sys
from collections import Counter, defaultdict
from pathlib import Path

from sample import DEFAULT, EXCLUDE  # noqa: E402  (run as a script from this folder)

HERE = Path(__file__).resolve().parent
VERDICTS = ("equivalent", "round-off", "gap", "caught")


def read_statuses(lines) -> dict[str, str]:
    """``name -> status`` of the mutants of the default selection."""
    out = {}
    for ln in lines:
        if "__mutmut_" not in ln or ":" not in ln:
            continue
        name, status = (p.strip() for p in ln.rsplit(": ", 1)) if ": " in ln else (ln.strip(), "")
        if any(fnmatch.fnmatchcase(name, g) for g in DEFAULT) and not any(
                fnmatch.fnmatchcase(name, g) for g in EXCLUDE):
            out[name] = status
    return out


def read_verdicts(path: Path) -> dict[str, tuple[str, str]]:
    """``name -> (verdict, note)``; a verdict outside ``VERDICTS`` is an error naming the row."""
    out = {}
    with path.open(newline="") as fh:
        for i, row in enumerate(csv.DictReader(fh), start=2):
            v = row["verdict"].strip()
            if v not in VERDICTS:
                raise SystemExit(f"{path}:{i}: verdict {v!r} is not one of {', '.join(VERDICTS)}")
            out[row["name"].strip()] = (v, row.get("note", "").strip())
    return out


def module_of(name: str) -> str:
    """``phev_ocp.models.powertrain.x_f__mutmut_3`` -> ``models/powertrain.py``."""
    parts = name.split(".")
    i = next(j for j, p in enumerate(parts) if p.startswith("x"))
    return "/".join(parts[1:i]) + ".py"


def score(statuses: dict[str, str], verdicts: dict[str, tuple[str, str]]) -> dict:
    rows = defaultdict(Counter)
    missing, unchecked = [], []
    for name, status in statuses.items():
        r = rows[module_of(name)]
        r["mutants"] += 1
        if status == "not checked":
            r["not checked"] += 1
            unchecked.append(name)
            continue
        r["checked"] += 1
        if status == "killed":
            r["killed"] += 1
            continue
        r["not killed"] += 1
        v = verdicts.get(name, (None, ""))[0]
        if v is None:
            missing.append(name)
            r["no verdict"] += 1
        else:
            r[v] += 1
    total = sum(rows.values(), Counter())
    return {"rows": dict(sorted(rows.items())), "total": total, "missing": missing, "unchecked": unchecked}


def _pct(a, b):
    return f"{100.0 * a / b:.1f} %" if b else "n/a"


def markdown(result: dict) -> str:
    cols = ("mutants", "checked", "killed", "not killed", "gap", "caught", "equivalent", "round-off", "no verdict",
            "not checked")
    L = ["| module | " + " | ".join(cols) + " | score (raw) | score (verdicts) |",
         "|---" * (len(cols) + 3) + "|"]
    for mod, r in list(result["rows"].items()) + [("**all**", result["total"])]:
        adj = _pct(r["killed"] + r["gap"] + r["caught"], r["checked"] - r["equivalent"])
        L.append(f"| {mod} | " + " | ".join(str(r[c]) for c in cols) + f" | {_pct(r['killed'], r['checked'])} | {adj} |")
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", nargs="?", help="mutmut results --all true output (default: stdin)")
    ap.add_argument("--verdicts", default=str(HERE / "verdicts.csv"))
    ap.add_argument("--sample", help="only the mutants named in this file (one per line)")
    ap.add_argument("--strict", action="store_true")
    args = ap.parse_args(argv)
    lines = Path(args.results).read_text().splitlines() if args.results else sys.stdin.read().splitlines()
    statuses = read_statuses(lines)
    if args.sample:
        keep = set(Path(args.sample).read_text().split())
        statuses = {k: v for k, v in statuses.items() if k in keep}
    result = score(statuses, read_verdicts(Path(args.verdicts)))
    print(markdown(result))
    for name in result["missing"]:
        print(f"no verdict: {name} ({statuses[name]})")
    if result["unchecked"]:
        print(f"not checked yet: {len(result['unchecked'])} mutants")
    return 1 if args.strict and (result["missing"] or result["unchecked"]) else 0


if __name__ == "__main__":
    sys.exit(main())
