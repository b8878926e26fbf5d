"""Apply each mutation listed in issue 21 to a copy of the tree and show the test that fails.

    python tests/mutation/listed_mutations.py [NAME ...]      # the issue's mutations (default)
    python tests/mutation/listed_mutations.py --gaps          # the gaps the mutmut run showed

For every mutation: copy ``phev_ocp/``, ``tests/``, ``problems/``, ``cycles/``, ``solvers/`` and
``pyproject.toml`` into a temporary folder, replace one piece of source text there (the original
must occur exactly once), and run the named tests against that copy.  The working tree is never
written.  Exit code 0 when every mutation is caught (its tests fail), 1 otherwise.  Not part of
CI; docs/testing.md lists the output.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
COPY = ("phev_ocp", "tests", "problems", "cycles", "solvers", "pyproject.toml")

#: name: (file, original text, mutated text, tests that must fail)
MUTATIONS = {
    "eq41-sign": (
        "phev_ocp/closed_loop.py", "    delta_v_f = -slope\n", "    delta_v_f = slope\n",
        ["tests/test_soc_correction.py"]),
    "n-engine-on-no-initial-start": (
        "phev_ocp/results.py", " + (n > 0 and en_i[0] == 1 and en_prev0 < 0.5))", ")",
        ["tests/test_results.py::test_counts_with_the_previous_mode_known"]),
    "n-engine-on-every-toggle": (
        "phev_ocp/results.py", "np.sum((en_i[1:] == 1) & (en_i[:-1] == 0))", "np.sum(en_i[1:] != en_i[:-1])",
        ["tests/test_results.py::test_counts_with_the_previous_mode_known"]),
    "dp-exact-band-ignored": (
        "phev_ocp/methods/dp/solver.py", "vN = np.where((grid >= lo_n) & (grid <= hi_n), vN, np.inf)",
        "vN = vN", ["tests/test_dp.py::test_dp_exact_terminal_with_k_f_equals_brute_force"]),
    "dp-exact-quadratic-zeroed": (
        "phev_ocp/methods/dp/solver.py", "vN = np.where((grid >= lo_n) & (grid <= hi_n), vN, np.inf)",
        "vN = np.where((grid >= lo_n) & (grid <= hi_n), 0.0, np.inf)",
        ["tests/test_dp.py::test_dp_exact_terminal_with_k_f_equals_brute_force"]),
    "dp-exact-boundary-values-zeroed": (
        "phev_ocp/methods/dp/solver.py",
        "B[N, :, 2], B[N, :, 3] = o.k_f * (lo_n - problem.soc_final) ** 2, o.k_f * (hi_n - problem.soc_final) ** 2",
        "B[N, :, 2], B[N, :, 3] = 0.0, 0.0",
        ["tests/test_dp.py::test_dp_exact_terminal_with_k_f_equals_brute_force"]),
    "eq30-engine-inertia-sign": (
        "phev_ocp/models/powertrain.py", "* 0.5 * i_e * (omega_mg ** 2 - omega_mg_prev ** 2) / td)",
        "* 0.5 * i_e * (omega_mg_prev ** 2 - omega_mg ** 2) / td)",
        ["tests/test_models.py::test_ext_bwd_transient_power_per_transition_class"]),
    "p-dyn-without-e-e-on": (
        "phev_ocp/models/powertrain.py", "(e_mcl + e_sync_s + e_sync_r + e_mg + e_on) / td",
        "(e_mcl + e_sync_s + e_sync_r + e_mg) / td",
        ["tests/test_models.py::test_ext_bwd_transient_power_per_transition_class"]),
}

#: surviving mutants of the mutmut run (docs/testing.md) that showed a gap, and the test that now
#: catches each: ``python tests/mutation/listed_mutations.py --gaps``
_EDGES = ["tests/test_dp.py::test_value_function_lookup_at_the_grid_and_interval_edges"]
_VALUE = ["tests/test_dp.py::test_value_function_known_answers"]
_BAND = ["tests/test_dp.py::test_dp_exact_terminal_band_defaults_to_one_grid_step"]
_CELL = "left node.\"\"\"\n    if t < 0.0:\n        t = 0.0\n"
GAP_MUTATIONS = {
    "cell-first-cell-clamped": ("phev_ocp/methods/dp/kernels.py", _CELL, _CELL.replace("t < 0.0", "t < 1.0"), _EDGES),
    "cell-below-grid-to-node-1": ("phev_ocp/methods/dp/kernels.py", _CELL, _CELL.replace("t = 0.0", "t = 1.0"), _EDGES),
    "cell-last-cell-clamped": ("phev_ocp/methods/dp/kernels.py", "    if t > n - 1:\n", "    if t > n - 2:\n", _EDGES),
    "cell-above-grid-extrapolated": ("phev_ocp/methods/dp/kernels.py", "        t = n - 1.0\n", "        t = n + 1.0\n",
                                     _EDGES),
    "cell-last-node-index": ("phev_ocp/methods/dp/kernels.py", "    if m > n - 2:\n        m = n - 2\n",
                             "    if m > n - 2:\n        m = n - 3\n", _EDGES),
    "lookup-upper-end-rejected": ("phev_ocp/methods/dp/kernels.py", "sn > hi + BOUND_TOL:", "sn > hi - BOUND_TOL:", _EDGES),
    "lookup-cut-cell-as-common": ("phev_ocp/methods/dp/kernels.py", "if vl < np.inf and vr < np.inf:",
                                  "if vl < np.inf and vr <= np.inf:", _EDGES),
    "dv-dsoc-default-engine-on": ("phev_ocp/methods/dp/value.py",
                                  "def dV_dsoc(self, k: int, soc: float, engine_on_prev: float = 0,",
                                  "def dV_dsoc(self, k: int, soc: float, engine_on_prev: float = 1,", _VALUE),
    "dv-dsoc-bottom-end-not-one-sided": ("phev_ocp/methods/dp/value.py", "lo, hi = max(i - 1, 0), min(i + 1, n - 1)",
                                         "lo, hi = max(i - 1, 1), min(i + 1, n - 1)", _VALUE),
    "dv-dsoc-fallback-always-forward": ("phev_ocp/methods/dp/value.py",
                                        "lo, hi = (i, hi) if fin[i] and fin[hi] else (lo, i)",
                                        "lo, hi = (i, hi) if fin[i] or fin[hi] else (lo, i)", _VALUE),
    "dp-bwd-states-as-ext": ("phev_ocp/methods/dp/solver.py", "nd = model.encoder.n_modes if model.extended else 1\n        V = ",
                             "nd = model.encoder.n_modes if model.extended else 2\n        V = ",
                             ["tests/test_dp.py::test_dp_exact_terminal_with_k_f_equals_brute_force[bwd-0.00147-1000.0]"]),
    "dp-penalty-terminal-interval-cut": ("phev_ocp/methods/dp/solver.py", "lo_n, hi_n = grid[0], grid[-1]",
                                         "lo_n, hi_n = grid[1], grid[-1]",
                                         ["tests/test_dp.py::test_dp_equals_brute_force_and_error_shrinks[bwd]"]),
    "dp-exact-band-cut-inside-grid": ("phev_ocp/methods/dp/solver.py", "lo_n = max(grid[0], problem.soc_final - band)",
                                      "lo_n = max(grid[1], problem.soc_final - band)", _BAND),
    "dp-exact-band-edge-node-excluded": ("phev_ocp/methods/dp/solver.py", "vN = np.where((grid >= lo_n) & (grid <= hi_n)",
                                         "vN = np.where((grid > lo_n) & (grid <= hi_n)", _BAND),
    "eq41-plant-not-passed": ("phev_ocp/closed_loop.py", "simulate(make_controller(soc_reference + d), plant, initial_state,",
                              "simulate(make_controller(soc_reference + d), None, initial_state,",
                              ["tests/test_soc_correction.py"]),
}


def _copy_tree(dest: Path) -> None:
    ignore = shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc", ".hypothesis")
    for name in COPY:
        src = ROOT / name
        (shutil.copytree(src, dest / name, ignore=ignore) if src.is_dir() else shutil.copy2(src, dest / name))


def run_one(name: str) -> bool:
    path, old, new, tests = {**MUTATIONS, **GAP_MUTATIONS}[name]
    with tempfile.TemporaryDirectory(prefix=f"phev_ocp_mut_{name}_") as tmp:
        work = Path(tmp)
        _copy_tree(work)
        f = work / path
        text = f.read_text()
        if text.count(old) != 1:
            print(f"{name}: the original text occurs {text.count(old)} times in {path}; update MUTATIONS")
            return False
        f.write_text(text.replace(old, new))
        env = {**os.environ, "PYTHONPATH": str(work), "PHEV_OCP_CACHE": str(work / "cache"), "MPLBACKEND": "Agg"}
        where = subprocess.run([sys.executable, "-c", "import phev_ocp; print(phev_ocp.__file__)"], cwd=work,
                               env=env, capture_output=True, text=True).stdout.strip()
        assert where.startswith(str(work)), f"the copy is not what is imported: {where}"
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
                              cwd=work, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
    failed = [ln.split(" ", 1)[1].split(" - ")[0] for ln in proc.stdout.splitlines() if ln.startswith("FAILED ")]
    caught = proc.returncode == 1 and bool(failed)
    print(f"{name}: {path}: {old.strip()!r} -> {new.strip()!r}")
    print(f"    {'caught by ' + ', '.join(failed) if caught else 'NOT CAUGHT (pytest exit ' + str(proc.returncode) + ')'}"
          f" [{wall:.0f} s]")
    return caught


def main(argv: list[str]) -> int:
    known = {**MUTATIONS, **GAP_MUTATIONS}
    names = list(GAP_MUTATIONS) if argv == ["--gaps"] else (argv or list(MUTATIONS))
    unknown = [n for n in names if n not in known]
    if unknown:
        print("unknown mutation(s): " + ", ".join(unknown) + "; known: " + ", ".join(known))
        return 2
    results = [run_one(n) for n in names]
    print(f"{sum(results)} of {len(results)} mutations caught")
    return 0 if all(results) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
