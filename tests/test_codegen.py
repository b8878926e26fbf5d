"""Tests of phev_ocp.codegen: the compiled column evaluator against CasADi's VM and the
Function itself, on random columns."""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from phev_ocp import codegen
from phev_ocp.codegen import ColumnEvaluator

needs_cc = pytest.mark.skipif(codegen.compiler() is None, reason="no C compiler")


def _fun() -> ca.Function:
    """Three inputs (the last one shared by all points), outputs of sizes 1, 3 and 1."""
    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u", 3), ca.SX.sym("p", 2)
    a = ca.sin(x[0]) * ca.exp(u[1]) + p[0] * ca.sqrt(x[1] ** 2 + 1)
    b = ca.vertcat(x[0] * u[0], ca.fmax(u[2], p[1]), ca.atan2(x[1], 1 + u[0] ** 2))
    c = ca.if_else(a > 0.5, 1, 0) + ca.if_else(u[2] < -0.2, 1, 0)
    return ca.Function("cg_test", [x, u, p], [a, b, c], ["x", "u", "p"], ["a", "b", "count"])


def _reference(fun, X, U, p):
    n = X.shape[0]
    res = fun.map(n)(X.T, U.T, np.tile(p[:, None], (1, n)))
    return [np.asarray(r).T.squeeze() if r.shape[0] == 1 else np.asarray(r).T for r in res]


@needs_cc
def test_compiled_and_vm_agree_on_random_columns(tmp_path, monkeypatch):
    monkeypatch.setenv("PHEV_OCP_CACHE", str(tmp_path))
    fun = _fun()
    rng = np.random.default_rng(7)
    n = 2 * ColumnEvaluator.CHUNK + 123  # not a multiple of the VM's chunk: padding is exercised
    X, U, p = rng.normal(size=(n, 2)), rng.normal(size=(n, 3)), np.array([0.7, -0.1])
    c = ColumnEvaluator(fun, "test", codegen=True, threads=2)
    vm = ColumnEvaluator(fun, "test", codegen=False)
    assert c.backend in ("c-openmp", "c") and vm.backend == "casadi-vm"
    assert list((tmp_path / "test").glob("cg_test_*.so"))
    ref = _reference(fun, X, U, p)
    out_c, out_vm = c(X, U, p), vm(X, U, p)
    assert [o.shape for o in out_c] == [(n,), (n, 3), (n,)]
    for a, b, r in zip(out_c, out_vm, ref):
        np.testing.assert_allclose(a, r, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(b, r, rtol=1e-13, atol=1e-14)
    assert 0 < out_c[2].sum() < 2 * n  # the branches go both ways


@needs_cc
@pytest.mark.parametrize("use_c", [True, False])
def test_output_selection_shared_inputs_and_empty(tmp_path, monkeypatch, use_c):
    monkeypatch.setenv("PHEV_OCP_CACHE", str(tmp_path))
    fun = _fun()
    ev = ColumnEvaluator(fun, "test", codegen=use_c, threads=1)
    rng = np.random.default_rng(3)
    X, U, p = rng.normal(size=(50, 2)), rng.normal(size=(50, 3)), np.array([0.2, 0.3])
    full = ev(X, U, p)
    count, a = ev(X, U, p, outputs=("count", "a"))
    np.testing.assert_array_equal(count, full[2])
    np.testing.assert_array_equal(a, full[0])
    # a shared input given per point, and inputs given as gathers of rows, give the same numbers
    np.testing.assert_array_equal(ev(X, U, np.tile(p, (50, 1)))[1], full[1])
    idx = rng.integers(0, 7, 50)
    for got, want in zip(ev((X[:7], idx), (U, np.arange(50)), p), ev(X[idx], U, p)):
        np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError):
        ev((X[:7], np.full(50, 7)), U, p)  # row 7 of 7
    assert [o.shape for o in ev(X[:0], U[:0], p)] == [(0,), (0, 3), (0,)]
    with pytest.raises(ValueError):
        ev(X, U[:10], p)


@needs_cc
def test_dp_tabulation_function_compiled_equals_vm():
    """The DP's tabulation of EXT-BWD: generated C and the CasADi VM on random modes."""
    from phev_ocp.methods.dp import tabulation_evaluator
    from phev_ocp.problem import load_problem, problems_dir

    prob = load_problem(problems_dir() / "hdudds_ext_bwd.yaml", {"solver": "dp_fast", "horizon_steps": 300})
    m, enc = prob.model, prob.model.encoder
    rng = np.random.default_rng(11)
    n = 4000
    k = rng.integers(0, prob.n_steps, n)
    X = enc.x(rng.uniform(0.2, 0.4, n), rng.integers(0, 2, n), rng.integers(1, m.n_gears + 1, n)).T
    U = enc.u(rng.uniform(0, 900, n), rng.integers(0, 2, n), rng.integers(1, m.n_gears + 1, n)).T
    V = prob.inputs.v[:, k].T
    c = tabulation_evaluator(m, codegen=True)
    vm = tabulation_evaluator(m, codegen=False)
    assert c.backend != "casadi-vm"
    out_c, out_vm = c(X, U, V, m.default_p()), vm(X, U, V, m.default_p())
    for name, a, b in zip(c.names_out, out_c, out_vm):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9, err_msg=name)
    ref = m.evaluate(X.T, U.T, V.T)
    np.testing.assert_allclose(out_c[c.names_out.index("fuel_kg")], ref["fuel_kg"].ravel(), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(out_c[c.names_out.index("margins")], ref["margins"].T, rtol=1e-12, atol=1e-9)


# ---------------------------------------------------------- the cache and the fallbacks ------
def _fake_cc(tmp_path, body: str) -> str:
    """An executable standing in for the C compiler."""
    cc = tmp_path / "fake-cc"
    cc.write_text("#!/bin/sh\n" + body + "\n")
    cc.chmod(0o755)
    return str(cc)


def test_no_compiler_means_the_casadi_vm(tmp_path, monkeypatch):
    """A machine without a C compiler: no $CC, no gcc, no cc on PATH."""
    monkeypatch.setenv("PHEV_OCP_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", "no-such-compiler")
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    assert codegen.compiler() is None
    assert codegen.compile_source("int f(void) { return 1; }", "x", "test", [["-O2"]]) is None
    assert codegen.compiled_functions([_fun()], "cg_none", "test") is None
    ev = ColumnEvaluator(_fun(), "test", codegen=True)
    assert ev.backend == "casadi-vm"
    rng = np.random.default_rng(2)
    X, U, p = rng.normal(size=(40, 2)), rng.normal(size=(40, 3)), np.array([0.4, 0.1])
    for a, r in zip(ev(X, U, p), _reference(_fun(), X, U, p)):
        np.testing.assert_allclose(a, r, rtol=1e-14, atol=1e-15)
    assert not (tmp_path / "cache").exists()  # nothing was written


def test_dp_without_a_compiler_tabulates_in_the_vm_with_the_same_answer(tmp_path, monkeypatch, tmp_path_factory):
    """The DP's tabulation and battery table fall back to the CasADi VM and give the same
    solution (docs/architecture.md, "Generated C")."""
    from phev_ocp.methods.dp import DPSolver
    from phev_ocp.problem import load_problem, problems_dir
    from phev_ocp.progress import set_quiet

    set_quiet(True)
    sets = {"solver": "dp_fast", "horizon_steps": 25}
    prob = load_problem(problems_dir() / "manhattan_ext_bwd.yaml", sets)
    with_cc = DPSolver.from_options(prob.solver.options).solve(prob) if codegen.compiler() else None
    monkeypatch.setenv("PHEV_OCP_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", "no-such-compiler")
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    prob = load_problem(problems_dir() / "manhattan_ext_bwd.yaml", sets)  # a fresh model: nothing memoised
    vm = DPSolver.from_options(prob.solver.options).solve(prob)
    assert vm.status == "ok", vm.message
    assert vm.metadata["tabulation"]["backend"] == "casadi-vm"
    assert not (tmp_path / "cache").exists()
    if with_cc is not None:
        assert with_cc.metadata["tabulation"]["backend"] != "casadi-vm"
        for k in ("fuel_kg", "soc_final", "n_engine_on", "n_gear_shifts"):
            assert vm.summary[k] == with_cc.summary[k], k


@needs_cc
def test_cache_key_covers_source_flags_machine_and_casadi(tmp_path, monkeypatch):
    monkeypatch.setenv("PHEV_OCP_CACHE", str(tmp_path))
    src = "double f(double x) { return 2 * x; }\n"
    a = codegen.compile_source(src, "k", "test", [["-O2"]])
    assert a is not None and a.parent == tmp_path / "test" and a.name.startswith("k_")
    stamp = a.stat().st_mtime_ns
    assert codegen.compile_source(src, "k", "test", [["-O2"]]) == a and a.stat().st_mtime_ns == stamp  # reused
    keys = {a.name}
    keys.add(codegen.compile_source(src + "\n", "k", "test", [["-O2"]]).name)
    keys.add(codegen.compile_source(src, "k", "test", [["-O1"]]).name)
    monkeypatch.setattr(codegen.platform, "machine", lambda: "another-machine")
    keys.add(codegen.compile_source(src, "k", "test", [["-O2"]]).name)
    monkeypatch.undo()
    monkeypatch.setenv("PHEV_OCP_CACHE", str(tmp_path))
    monkeypatch.setattr(codegen.ca, "__version__", "0.0.0-other")
    keys.add(codegen.compile_source(src, "k", "test", [["-O2"]]).name)
    assert len(keys) == 5
    # no temporary file is left next to the libraries
    assert sorted(p.name.startswith(".") for p in (tmp_path / "test").iterdir()) == [False] * 5


@needs_cc
def test_a_changed_function_never_loads_the_stale_library(tmp_path, monkeypatch):
    """Two Functions with the same name and different expressions: each evaluator gets its own
    library (the key hashes the generated source), so the old one is never used."""
    monkeypatch.setenv("PHEV_OCP_CACHE", str(tmp_path))
    x = ca.SX.sym("x")
    old = ca.Function("same_name", [x], [2 * x], ["x"], ["y"])
    new = ca.Function("same_name", [x], [3 * x], ["x"], ["y"])
    ev_old = ColumnEvaluator(old, "test", codegen=True, threads=1)
    ev_new = ColumnEvaluator(new, "test", codegen=True, threads=1)
    assert ev_old.backend != "casadi-vm" and ev_new.backend != "casadi-vm"
    pts = np.array([1.0, 2.0, 5.0])
    np.testing.assert_array_equal(ev_old(pts)[0], 2 * pts)
    np.testing.assert_array_equal(ev_new(pts)[0], 3 * pts)
    assert len(list((tmp_path / "test").glob("same_name_*.so"))) == 2


def test_a_failing_compiler_means_the_vm_and_leaves_no_files(tmp_path, monkeypatch):
    monkeypatch.setenv("PHEV_OCP_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", _fake_cc(tmp_path, "echo 'error: broken' >&2; exit 1"))
    assert codegen.compiler() == str(tmp_path / "fake-cc")
    ev = ColumnEvaluator(_fun(), "test", codegen=True)
    assert ev.backend == "casadi-vm"
    rng = np.random.default_rng(4)
    X, U, p = rng.normal(size=(10, 2)), rng.normal(size=(10, 3)), np.array([0.1, 0.2])
    for a, r in zip(ev(X, U, p), _reference(_fun(), X, U, p)):
        np.testing.assert_allclose(a, r, rtol=1e-14, atol=1e-15)
    assert list((tmp_path / "cache" / "test").iterdir()) == []  # no source, no partial library


@needs_cc
def test_a_compiler_without_openmp_gives_the_serial_c_loop(tmp_path, monkeypatch):
    real = codegen.compiler()
    monkeypatch.setenv("PHEV_OCP_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", _fake_cc(tmp_path, 'for a in "$@"; do [ "$a" = -fopenmp ] && exit 1; done\n'
                                                f'exec {real} "$@"'))
    ev = ColumnEvaluator(_fun(), "test", codegen=True, threads=2)
    assert ev.backend == "c"
    rng = np.random.default_rng(6)
    X, U, p = rng.normal(size=(100, 2)), rng.normal(size=(100, 3)), np.array([0.3, -0.3])
    for a, r in zip(ev(X, U, p), _reference(_fun(), X, U, p)):
        np.testing.assert_allclose(a, r, rtol=1e-13, atol=1e-14)


def test_an_unusable_compiler_is_a_warning_and_the_vm(tmp_path, monkeypatch):
    """A compiler that cannot even be started (OSError) is the VM, with a warning."""
    monkeypatch.setenv("PHEV_OCP_CACHE", str(tmp_path / "cache"))
    bad = tmp_path / "not-executable-cc"
    bad.write_text("#!/nonexistent/interpreter\n")
    bad.chmod(0o755)
    monkeypatch.setenv("CC", str(bad))
    with pytest.warns(UserWarning, match="using the CasADi VM"):
        ev = ColumnEvaluator(_fun(), "test", codegen=True)
    assert ev.backend == "casadi-vm"


@needs_cc
def test_a_damaged_cached_library_is_a_warning_and_the_vm(tmp_path, monkeypatch):
    """A library file that cannot be loaded (truncated, wrong format) does not crash a run."""
    monkeypatch.setenv("PHEV_OCP_CACHE", str(tmp_path))
    x = ca.SX.sym("x")
    f = ca.Function("damaged", [x], [4 * x], ["x"], ["y"])
    lib = codegen.compile_columns(f, "test")  # compiled, not loaded: a loaded file is mapped
    lib.write_bytes(b"not a shared library")
    with pytest.warns(UserWarning, match="cannot load"):
        ev = ColumnEvaluator(f, "test", codegen=True, threads=1)
    assert ev.backend == "casadi-vm"
    np.testing.assert_array_equal(ev(np.array([1.0, 2.0]))[0], [4.0, 8.0])
