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
