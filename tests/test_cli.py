"""The foundation's command-line: cycles, inspect (with --eval/--jacobian/--codegen), errors."""
from __future__ import annotations

import subprocess
import sys

import pytest

from phev_ocp import codegen
from phev_ocp.cli import main
from phev_ocp.models import build_model

EXT = build_model("ext-bwd")


def test_cycles_lists_builtins(capsys):
    assert main(["cycles"]) == 0
    out = capsys.readouterr().out
    for name in ("hdudds", "manhattan", "orange_county"):
        assert name in out
    assert "8.935" in out and "3.324" in out and "10.526" in out


@pytest.mark.parametrize("argv", [["--quiet", "cycles"], ["cycles", "--quiet"]])
def test_quiet_is_accepted_before_or_after_the_command(argv, capsys):
    assert main(argv) == 0
    assert "hdudds" in capsys.readouterr().out


def test_a_closed_pipe_is_not_a_traceback():
    # the reader closes before the child has imported anything, so its first write meets EPIPE
    proc = subprocess.Popen([sys.executable, "-m", "phev_ocp.cli", "cycles"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait() == 0
    assert "Traceback" not in err


def test_inspect_eval_prints_breakdown(capsys):
    rc = main(["inspect", "ext-bwd", "--eval",
               "soc=0.3,gear=8,gear_prev=9,engine_on=1,engine_on_prev=0,tau_eR_nm=300,speed_kmh=35,accel_mps2=0.4"])
    assert rc == 0
    out = capsys.readouterr().out
    for key in ("tau_is_nm", "omega_e_radps", "tau_mg_nm", "p_batt_w", "delta_tau_e_nm", "e_mcl_j",
                "e_sync_s_j", "e_sync_r_j", "e_mg_sync_j", "e_e_on_j", "p_dyn_loss_w", "SX nodes",
                f"x ({EXT.nx})", f"u ({EXT.nu})", "v (3)"):
        assert key in out, key
    line = next(ln for ln in out.splitlines() if ln.strip().startswith("e_e_on_j") and "=" in ln)
    assert float(line.split("=")[1].split()[0]) > 0  # an engine start was asked for


def test_inspect_params_table_shows_provenance(capsys):
    assert main(["inspect", "bwd", "--params-table"]) == 0
    out = capsys.readouterr().out
    assert "vehicle.mass_kg" in out and "paper" in out and "estimated" in out


def test_inspect_jacobian_and_codegen(tmp_path, capsys):
    png = tmp_path / "jac.png"
    assert main(["inspect", "bwd", "--jacobian", str(png), "--codegen", str(tmp_path / "c")]) == 0
    assert png.stat().st_size > 1000
    csrc = list((tmp_path / "c").glob("*.c"))
    assert csrc and "casadi" in csrc[0].read_text()[:2000].lower()


@pytest.mark.skipif(codegen.compiler() is None, reason="no C compiler")
def test_inspect_codegen_c_compiles_and_agrees_with_the_function(tmp_path, capsys):
    """The exported C of ``step`` compiles, and the library gives the Function's numbers."""
    import casadi as ca
    import numpy as np

    out = tmp_path / "c"
    assert main(["inspect", "ext-bwd", "--codegen", str(out)]) == 0
    assert f"C code written to {out / (EXT.step.name() + '.c')}" in capsys.readouterr().out
    src = out / f"{EXT.step.name()}.c"
    assert sorted(p.name for p in out.iterdir()) == sorted([src.name, src.with_suffix(".h").name])
    lib = tmp_path / "step.so"
    proc = subprocess.run([codegen.compiler(), "-O1", "-fPIC", "-shared", str(src), "-o", str(lib), "-lm"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    ext = ca.external(EXT.step.name(), str(lib))
    rng = np.random.default_rng(5)
    n = 64
    X = EXT.encoder.x(rng.uniform(0.2, 0.8, n), rng.integers(0, 2, n), rng.integers(1, 13, n))
    U = EXT.encoder.u(rng.uniform(0, 900, n), rng.integers(0, 2, n), rng.integers(1, 13, n))
    V = np.vstack([rng.uniform(-8000, 8000, n), rng.uniform(0.0, 30.0, n), rng.uniform(0.0, 30.0, n)])
    P = np.tile(EXT.default_p()[:, None], (1, n))
    got, want = ext.map(n)(X, U, V, P), EXT.step.map(n)(X, U, V, P)
    assert len(got) == len(want) == EXT.step.n_out()
    for j, (a, b) in enumerate(zip(got, want)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-9, err_msg=EXT.step.name_out(j))


@pytest.mark.parametrize("argv", [
    ["inspect", "nope"],
    ["inspect", "bwd", "--eval", "gear=99"],
    ["inspect", "bwd", "--eval", "colour=3"],
    ["frobnicate"],
])
def test_bad_input_is_one_line_and_exit_2(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("phev-ocp: error:") and "\n" not in err


def test_an_ipopt_option_ipopt_rejects_is_one_line_exit_2_and_no_output(tmp_path, capsys):
    out = tmp_path / "never"
    argv = ["--quiet", "solve", "problems/hdudds_bwd.yaml", "--out", str(out), "--set", "solver=ipopt_relaxed",
            "--set", "solver.ipopt.tol=small"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("phev-ocp: error:") and "\n" not in err and "ipopt.tol = 'small'" in err
    assert "ipopt_relaxed.yaml with --set solver.ipopt.tol:" in err  # where the value came from
    assert not out.exists()


def test_console_script_exit_code():
    r = subprocess.run([sys.executable, "-m", "phev_ocp.cli", "inspect", "nope"], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_demo_models_only(capsys):
    assert main(["demo", "--models-only", "--cycle", "manhattan"]) == 0
    out = capsys.readouterr().out
    # one line per model, named at its start ("bwd" alone is also inside "ext-bwd")
    models = [ln.split()[0] for ln in out.splitlines() if "electric drive" in ln]
    assert models == ["bwd", "ext-bwd"]


def test_solve_soc_final_sweep_in_parallel(tmp_path, capsys):
    """--soc-final A:B:STEP solves each target in its own process and tabulates them."""
    import csv
    import json

    import os

    out = tmp_path / "sweep"
    env = {k: os.environ.get(k) for k in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "MALLOC_TRIM_THRESHOLD_")}
    rc = main(["--quiet", "solve", "problems/manhattan_bwd.yaml", "--out", str(out), "--set", "solver=dp_fast",
               "--set", "horizon_steps=150", "--soc-final", "0.29:0.30:0.01", "--jobs", "2", "--no-plots"])
    # the workers' thread limits stay theirs: a changed NUMBA_NUM_THREADS here breaks numba's next compile
    assert {k: os.environ.get(k) for k in env} == env
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert [float(r["soc_final"]) for r in rows] == [0.29, 0.30]
    for r in rows:
        res = json.loads((out / "runs" / r["run"] / "result.json").read_text())
        assert res["status"] == r["status"]
        if res["status"] == "ok":
            assert abs(res["soc_final"] - float(r["soc_final"])) <= 0.005
    # both targets are reachable on this cycle: every run is ok and so is the exit code
    assert [r["status"] for r in rows] == ["ok", "ok"] and rc == 0
    # a lower final SoC never needs more fuel
    fuel = [float(r["fuel_l"]) for r in rows]
    assert fuel[0] <= fuel[1] + 1e-9


@pytest.mark.parametrize("spec", ["0.3", "0.32:0.28:0.01", "a:b:c", "0.28:0.32:0"])
def test_bad_soc_final_sweep(spec, tmp_path, capsys):
    assert main(["solve", "problems/manhattan_bwd.yaml", "--out", str(tmp_path), "--soc-final", spec]) == 2
    assert "--soc-final" in capsys.readouterr().err


def test_outputs_are_world_readable_and_no_temp_files_left(tmp_path):
    """Atomic writes go through private temporary files; the results must not stay private."""
    import os
    import stat

    from phev_ocp.fileio import atomic_write_text

    old = os.umask(0o022)
    try:
        p = atomic_write_text(tmp_path / "a.json", "{}\n")
        png = tmp_path / "jac.png"
        assert main(["inspect", "bwd", "--jacobian", str(png)]) == 0
    finally:
        os.umask(old)
    for f in (p, png):
        assert stat.S_IMODE(f.stat().st_mode) == 0o644
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.json", "jac.png"]
