"""The DP regression cases and their stored answers (tests/data/dp_regression.csv).

``tests/test_dp.py::test_regression_against_stored_csv`` recomputes the cases and compares every
stored column.  After an intended change of the model or the DP, regenerate the file with

    python tests/dp_regression.py --write

and commit the CSV with the change: its diff is what a reviewer sees.  The file's ``#`` lines say
where its numbers came from (command, commit, CasADi version, date); ``python
tests/dp_regression.py`` alone prints the recomputed rows next to the stored ones and writes
nothing.
"""
from __future__ import annotations

import csv
import datetime
import io
import subprocess
import sys
from pathlib import Path

PATH = Path(__file__).parent / "data" / "dp_regression.csv"
CASES = [("hdudds", "bwd", 200), ("hdudds", "ext_bwd", 90), ("manhattan", "ext_bwd", 200)]
PRESET = "dp_fast"
FIELDS = ["cycle", "model", "horizon_steps", "preset", "status", "fuel_kg", "soc_final", "n_engine_on",
          "n_gear_shifts"]
#: how far a recomputed value may be from the stored one (the DP is deterministic: the compiled C
#: and the CasADi VM give the same numbers to the last digit; the margin is for another machine's
#: floating point)
TOLERANCES = {"fuel_kg": ("rel", 1e-6), "soc_final": ("abs", 1e-6)}


def compute_rows() -> list[dict]:
    """Solve every case (about 15 s) and return its row, values as Python numbers."""
    from phev_ocp.errors import project_root
    from phev_ocp.methods.dp import DPSolver
    from phev_ocp.problem import load_problem
    from phev_ocp.progress import set_quiet

    set_quiet(True)
    rows = []
    for cyc, model, hz in CASES:
        p = load_problem(project_root() / "problems" / f"{cyc}_{model}.yaml", {"solver": PRESET, "horizon_steps": hz})
        res = DPSolver.from_options(p.solver.options).solve(p)
        s = res.summary
        rows.append({"cycle": cyc, "model": model, "horizon_steps": hz, "preset": PRESET, "status": res.status,
                     "fuel_kg": s.get("fuel_kg"), "soc_final": s.get("soc_final"),
                     "n_engine_on": s.get("n_engine_on"), "n_gear_shifts": s.get("n_gear_shifts")})
    return rows


def read_rows(path: Path = PATH) -> tuple[list[str], list[dict]]:
    """``(header fields, rows as strings)`` of the stored file, without its ``#`` lines."""
    lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    reader = csv.DictReader(io.StringIO("\n".join(lines) + "\n"))
    return list(reader.fieldnames or []), list(reader)


def _provenance() -> list[str]:
    import casadi

    root = Path(__file__).resolve().parents[1]

    def git(*args):
        try:
            return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    commit = git("rev-parse", "--short", "HEAD") or "unknown"
    dirty = " (with uncommitted changes)" if git("status", "--porcelain", "--", "phev_ocp") else ""
    return [f"# DP regression answers: preset {PRESET} on the first horizon_steps steps of problems/<cycle>_<model>.yaml",
            "# written by: python tests/dp_regression.py --write",
            f"# from commit {commit}{dirty}, CasADi {casadi.__version__}, "
            f"{datetime.date.today().isoformat()}",
            "# checked by tests/test_dp.py::test_regression_against_stored_csv (fuel_kg rel 1e-6, soc_final abs 1e-6,"
            " the rest exactly)"]


def write_rows(rows: list[dict], path: Path = PATH) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=FIELDS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.12g}" if isinstance(v, float) else v) for k, v in r.items()})
    path.write_text("\n".join(_provenance()) + "\n" + buf.getvalue())


def main(argv: list[str]) -> int:
    rows = compute_rows()
    if argv == ["--write"]:
        write_rows(rows)
        print(f"wrote {PATH}; review it with: git diff {PATH.relative_to(Path.cwd()) if PATH.is_relative_to(Path.cwd()) else PATH}")
        return 0
    if argv:
        print(__doc__)
        return 2
    _, stored = read_rows()
    for old, new in zip(stored, rows):
        print("stored:    " + ",".join(old[k] for k in FIELDS))
        print("recomputed:" + ",".join(str(new[k]) for k in FIELDS))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main(sys.argv[1:]))
