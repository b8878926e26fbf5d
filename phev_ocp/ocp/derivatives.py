"""Exact derivatives of a horizon OCP, compiled once per stage.

The OCP's objective and constraints are a sum / stack of identical stages: stage ``k`` reads the
variables of step ``k`` and the SoC, engine status and gear weights of step ``k - 1`` (EXT-BWD's
previous-state inputs), plus an optional terminal term of the last SoC.  Differentiating the whole
SX graph of a 1060-step NLP made every Hessian evaluation run ~190 calls into
interpolant-derivative Functions per step through CasADi's virtual machine (0.25 s per Hessian on
hdudds).  Here the stage's gradient, Jacobian and Lagrangian Hessian are built once from the
*same* model ``step`` expression, generated as C (:mod:`phev_ocp.codegen`), mapped over the
horizon and scattered into the global sparse matrices by constant selection matrices.  IPOPT
receives them through ``nlpsol``'s ``grad_f``, ``jac_g`` and ``hess_lag`` options; the values are
those CasADi's own AD would give (tested).

Which stage inputs are NLP variables (and where they sit in the NLP vector) is the caller's
layout (:mod:`.horizon`); this module only assembles.

Map lifting
-----------
The 2-D bspline maps are calls into interpolant Functions, and CasADi's AD differentiates a call
once per seed direction: the stage's Hessian made ~67 interpolant calls.  :func:`map_lifted_stage`
builds the same stage (the model's own :func:`~phev_ocp.models.powertrain.step_outputs`) with every
interpolant ``phi`` replaced by its second-order Taylor polynomial around a symbolic point ``a0``,
``phi0 + g.(a - a0) + (a - a0)' H (a - a0) / 2``.  Differentiating that polynomial is pure SX;
substituting ``a0 = a(y)``, ``phi0 = phi(a0)``, ``g = grad phi(a0)``, ``H = hess phi(a0)`` afterwards
gives exactly the value, gradient and Hessian of the original at every point (``a - a0 = 0``),
with one value / gradient / Hessian evaluation per map.
"""
from __future__ import annotations

import functools
import os
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sps

from .. import codegen
from ..models.components import Components
from ..models.powertrain import step_outputs


@dataclass
class StageDerivatives:
    """Mapped, compiled stage functions of one horizon OCP and the NLP Functions made of them."""

    grad_f: ca.Function
    jac_g: ca.Function
    hess_lag: ca.Function
    backend: str
    stage_grad: ca.Function  # (y, zp, z, v, pm) -> (f, grad_f), one stage
    stage_jac: ca.Function   # (y, zp, z, v, pm) -> (g, jac_g nonzeros), one stage
    stage_hess: ca.Function  # (y, zp, z, v, pm, sigma, lam) -> Hessian nonzeros, one stage


@dataclass(frozen=True)
class StageVariables:
    """Which entries of the stage inputs ``zp`` and ``z`` are NLP variables, and where they sit.

    Attributes
    ----------
    zp_mask, z_mask : tuple of bool
        Per entry of ``zp`` / ``z``: an NLP variable (True) or a parameter of the stage.
    index : ndarray of int, shape (n_stage_vars, N)
        Global index into ``w`` of every stage variable (``zp``'s then ``z``'s, masked) at every
        step; -1 where it is not a variable at that step (the previous step of step 0).
    """

    zp_mask: tuple
    z_mask: tuple
    index: np.ndarray

    def vector(self, zp, z):
        """The stage-variable vector (``zp``'s then ``z``'s variables)."""
        return ca.vertcat(*[zp[i] for i, m in enumerate(self.zp_mask) if m],
                          *[z[i] for i, m in enumerate(self.z_mask) if m])

    def split_back(self, ys, zp, z):
        """``zp`` and ``z`` with their variable entries replaced by those of ``ys``."""
        it = iter(range(ys.size1()))
        zp_s = ca.vertcat(*[ys[next(it)] if m else zp[i] for i, m in enumerate(self.zp_mask)])
        z_s = ca.vertcat(*[ys[next(it)] if m else z[i] for i, m in enumerate(self.z_mask)])
        return zp_s, z_s

    def vector_mx(self, Zp, Z):
        """The stage-variable rows of the per-step input matrices (one column per step)."""
        return ca.vertcat(*[Zp[i, :] for i, m in enumerate(self.zp_mask) if m],
                          *[Z[i, :] for i, m in enumerate(self.z_mask) if m])


@dataclass(frozen=True)
class TerminalTerm:
    """A term ``T(w[index], p[p_rows])`` of one NLP variable added to the objective.

    ``fun(s, pt) -> value`` is an SX Function of one scalar and the parameter rows ``p_rows``.
    """

    fun: ca.Function
    index: int
    p_rows: slice


def _scatter(idx_local: np.ndarray, glob: np.ndarray, n_local: int, n_glob: int, n: int) -> sps.csc_matrix:
    """0/1 matrix summing stage contributions (column ``k * n_local + i``) into global entries."""
    keep = glob >= 0
    cols = (np.arange(n)[None, :] * n_local + idx_local[:, None])[keep]
    return sps.csc_matrix((np.ones(cols.size), (glob[keep], cols)), shape=(n_glob, n * n_local))


@dataclass
class LiftedStage:
    """The stage with its maps as Taylor polynomials (module doc, "Map lifting").

    ``taylor(zp, z, v, pm, q) -> (f, g)`` is polynomial in the maps' arguments; ``point(zp, z, v,
    pm) -> q`` gives the coefficients at which ``taylor`` equals the stage with its derivatives.
    """

    taylor: ca.Function
    point: ca.Function


class _TaylorMapComponents(Components):
    """Components whose 2-D maps (every name of ``MAP_NAMES``) are Taylor polynomials in fresh
    coefficient symbols."""

    def __init__(self, params, kink_width: float = 0.0):
        super().__init__(params, kink_width)
        self.coefficients: list = []  # (symbols, definition) per map evaluation
        self._coeff_fun = {}
        for name in self.MAP_NAMES:
            # an instance attribute shadows the base class's cached Function of that name
            self.__dict__[name] = functools.partial(self._taylor, name)

    def _coefficients_of(self, name: str) -> ca.Function:
        if name not in self._coeff_fun:
            raw = self.maps[name].raw
            a = ca.SX.sym("a", 2)
            phi = raw(a)
            gr, hs = ca.gradient(phi, a), ca.hessian(phi, a)[0]
            self._coeff_fun[name] = ca.Function(name + "_taylor_point", [a],
                                                [ca.vertcat(a, phi, gr, hs[0, 0], hs[0, 1], hs[1, 1])])
        return self._coeff_fun[name]

    def _taylor(self, name, w, t):
        a = self.maps[name].arguments(w, t)
        q = ca.SX.sym(f"q_{name}_{len(self.coefficients)}", 8)
        self.coefficients.append((q, self._coefficients_of(name)(a)))
        d0, d1 = a[0] - q[0], a[1] - q[1]
        return q[2] + q[3] * d0 + q[4] * d1 + 0.5 * (q[5] * d0 ** 2 + 2 * q[6] * d0 * d1 + q[7] * d1 ** 2)


def map_lifted_stage(model, stage_expressions, kink_width: float = 0.0) -> LiftedStage:
    """The stage of ``stage_expressions(step) -> (zp, z, v, pm, f, g)`` with its 2-D maps lifted
    (module doc).  ``step(x, u, v, p, transients)`` is handed the model's equations with Taylor
    maps (and the rounded corners of ``Components.kink_width``)."""
    comp = _TaylorMapComponents(model.params, kink_width)

    def step(x, u, v, p, transients=None):
        return step_outputs(comp, model.extended, x, u, v, p, model.dt_s, transients)

    zp, z, vk, pm, f, g = stage_expressions(step)
    q = ca.vertcat(*[c[0] for c in comp.coefficients])
    qdef = ca.vertcat(*[c[1] for c in comp.coefficients])
    return LiftedStage(taylor=ca.Function("ocp_stage_taylor", [zp, z, vk, pm, q], [f, g]),
                       point=ca.Function("ocp_stage_taylor_point", [zp, z, vk, pm], [qdef]))


def build_stage_derivatives(stage_fun: ca.Function, variables: StageVariables, nw: int, n_p: int,
                            args_mx, *, compile_c: bool = True, lifted: LiftedStage | None = None,
                            terminal: TerminalTerm | None = None) -> StageDerivatives:
    """Compile the stage derivatives of ``stage_fun`` and assemble the NLP's derivative Functions.

    Parameters
    ----------
    stage_fun : casadi.Function
        SX Function ``(zp, z, v, pm) -> (f, g)`` of one stage.
    variables : StageVariables
        Which stage inputs are NLP variables, and their global indices per step.
    nw, n_p : int
        NLP variables and NLP parameters.
    args_mx : callable
        ``args_mx(x, p) -> (Zp, Z, V, PM)``: the stage inputs of every step as MX matrices.
    compile_c : bool
        Generate and compile C (cached); without it, or without a compiler, the same stage
        Functions run in CasADi's virtual machine.
    lifted : LiftedStage, optional
        The same stage with lifted maps (:func:`map_lifted_stage`): the derivatives are taken of
        it, with one evaluation per map instead of one per seed direction.
    terminal : TerminalTerm, optional
        A term of one variable added to the objective (its derivatives by CasADi's AD).
    """
    n = variables.index.shape[1]
    m_per = stage_fun.size1_out(1)
    zp = ca.SX.sym("zp", stage_fun.size1_in(0))
    z = ca.SX.sym("z", stage_fun.size1_in(1))
    v = ca.SX.sym("v", stage_fun.size1_in(2))
    pm = ca.SX.sym("pm", stage_fun.size1_in(3))
    sigma = ca.SX.sym("sigma")
    lam = ca.SX.sym("lam", m_per)
    nv = variables.vector(zp, z).size1()
    # derivatives w.r.t. the stage-variable vector built from zp and z: substitute through a
    # fresh symbol so that ca.jacobian sees a purely symbolic argument
    ys = ca.SX.sym("y", nv)
    zp_s, z_s = variables.split_back(ys, zp, z)
    if lifted is None:
        f_y, g_y = stage_fun(zp_s, z_s, v, pm)
        grad = ca.gradient(f_y, ys)
        jac = ca.jacobian(g_y, ys)
        hess = ca.triu(ca.hessian(sigma * f_y + ca.dot(lam, g_y), ys)[0])
    else:
        # differentiate the Taylor form with its coefficients held fixed, then put in the
        # coefficients at the point itself: the same values and derivatives (module doc)
        qs = ca.SX.sym("q", lifted.taylor.size1_in(4))
        f_q, g_q = lifted.taylor(zp_s, z_s, v, pm, qs)
        grad_q = ca.gradient(f_q, ys)
        jac_q = ca.jacobian(g_q, ys)
        hess_q = ca.triu(ca.hessian(sigma * f_q + ca.dot(lam, g_q), ys)[0])
        q_at = lifted.point(zp_s, z_s, v, pm)
        f_y, g_y, grad, jac, hess = ca.substitute([f_q, g_q, grad_q, jac_q, hess_q], [qs], [q_at])
    sp_j, sp_h = jac.sparsity(), hess.sparsity()

    def nzs(ex):
        return ca.vertcat(*ex.nonzeros()) if ex.nnz() else ca.SX(0, 1)

    ins_y = [ys, zp, z, v, pm]
    # IPOPT asks for the gradient and the Jacobian separately: one Function each
    d0 = ca.Function("ocp_stage_grad", ins_y, [f_y, ca.densify(grad)])
    d1 = ca.Function("ocp_stage_jac", ins_y, [g_y, nzs(jac)])
    d2 = ca.Function("ocp_stage_hess", ins_y + [sigma, lam], [nzs(hess)])
    compiled = codegen.compiled_functions([d0, d1, d2], "ocp_stage", "nlp") if compile_c else None
    backend = "c" if compiled else "casadi-vm"
    if compiled:
        d0, d1, d2 = (compiled[f.name()] for f in (d0, d1, d2))
    threads = max(1, min(os.cpu_count() or 1, 8))
    d0m, d1m, d2m = (d.map(n, "thread", threads) for d in (d0, d1, d2))

    gidx = variables.index  # (nv, n)
    # gradient: entry i of stage k adds to w[gidx[i, k]]
    A_grad = _scatter(np.arange(nv), gidx, nv, nw, n)
    # Jacobian: stage k's rows are k*m_per + r; columns are global; no two stages share an entry
    jr, jc = (np.asarray(a) for a in sp_j.get_triplet())
    J_rows = jr[:, None] + m_per * np.arange(n)[None, :]
    J_cols = gidx[jc, :]
    keep = J_cols >= 0
    sp_J = ca.Sparsity.triplet(m_per * n, nw, J_rows[keep].tolist(), J_cols[keep].tolist())
    # position of every kept contribution among sp_J's (column-major) nonzeros
    order_J = _nz_positions(sp_J, J_cols[keep] * (m_per * n) + J_rows[keep])
    sel_J = (np.arange(n)[None, :] * jr.size + np.arange(jr.size)[:, None])[keep]
    perm = np.empty(order_J.size, dtype=np.int64)
    perm[order_J] = sel_J
    # Hessian: (i, j) of stage k adds to (min, max) of the global pair; stages overlap in the
    # previous-step block, hence a summing matrix
    hr, hc = (np.asarray(a) for a in sp_h.get_triplet())
    GI, GJ = gidx[hr, :], gidx[hc, :]
    keep_h = (GI >= 0) & (GJ >= 0)
    lo, hi = np.minimum(GI, GJ)[keep_h], np.maximum(GI, GJ)[keep_h]
    pairs = np.unique(hi * nw + lo)
    sp_H = ca.Sparsity.triplet(nw, nw, (pairs % nw).tolist(), (pairs // nw).tolist())
    pos_H = _nz_positions(sp_H, hi * nw + lo)
    src_H = (np.arange(n)[None, :] * hr.size + np.arange(hr.size)[:, None])[keep_h]
    A_H = sps.csc_matrix((np.ones(src_H.size), (pos_H, src_H)), shape=(sp_H.nnz(), n * hr.size))

    x = ca.MX.sym("x", nw)
    p = ca.MX.sym("p", n_p)
    Zp, Z, V, PM = args_mx(x, p)
    Y = variables.vector_mx(Zp, Z)
    F, GR = d0m(Y, Zp, Z, V, PM)
    G, JV = d1m(Y, Zp, Z, V, PM)
    f_all = ca.sum2(F)
    grad_all = ca.mtimes(ca.DM(A_grad), ca.vec(GR))
    lam_f = ca.MX.sym("lam_f")
    lam_g = ca.MX.sym("lam_g", m_per * n)
    HV = d2m(Y, Zp, Z, V, PM, ca.repmat(lam_f, 1, n), ca.reshape(lam_g, m_per, n))
    hess_all = ca.MX(sp_H, ca.mtimes(ca.DM(A_H), ca.vec(HV)))
    if terminal is not None:
        s = ca.SX.sym("s")
        pt = ca.SX.sym("pt", terminal.fun.size1_in(1))
        t_val = terminal.fun(s, pt)
        t_fun = ca.Function("ocp_terminal", [s, pt], [t_val, ca.gradient(t_val, s), ca.hessian(t_val, s)[0]])
        tv, tg, th = t_fun(x[terminal.index], p[terminal.p_rows])
        e = ca.DM(ca.Sparsity.triplet(nw, 1, [terminal.index], [0]), 1.0)
        f_all = f_all + tv
        grad_all = grad_all + e * tg
        hess_all = hess_all + ca.mtimes(e, e.T) * (lam_f * th)
    grad_f = ca.Function("nlp_grad_f", [x, p], [f_all, ca.densify(grad_all)], ["x", "p"], ["f", "grad_f_x"])
    jv = ca.vec(JV)
    jac_g = ca.Function("nlp_jac_g", [x, p], [ca.vec(G), ca.MX(sp_J, jv[perm.tolist()])],
                        ["x", "p"], ["g", "jac_g_x"])
    hess_lag = ca.Function("nlp_hess_l", [x, p, lam_f, lam_g], [hess_all],
                           ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
    return StageDerivatives(grad_f=grad_f, jac_g=jac_g, hess_lag=hess_lag, backend=backend,
                            stage_grad=d0, stage_jac=d1, stage_hess=d2)


def _nz_positions(sp: ca.Sparsity, lin: np.ndarray) -> np.ndarray:
    """Position among ``sp``'s nonzeros of each column-major linear index in ``lin``."""
    r, c = (np.asarray(a) for a in sp.get_triplet())
    keys = c * sp.size1() + r  # column-major order == CasADi's nonzero order
    pos = np.searchsorted(keys, lin)
    assert np.all(keys[pos] == lin)
    return pos
