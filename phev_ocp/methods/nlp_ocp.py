"""The full-cycle OCP as one sparse NLP, built from the model's own ``step`` Function.

The NLP is assembled once per (model, horizon length, kind) and cached; a solve only sets
numbers: the parameter vector (external inputs ``v``, initial state, model parameters and, for
the ``"fixed"`` kind, the integer controls) and the variable bounds (the final-SoC condition
and the per-step mode mask).  This is the build-time / run-time split of the issue.

Decision variables (scaled), column ``k = 0 .. N-1`` is step ``k``:

* ``soc[k]``: SoC at the *end* of step ``k`` (multiple shooting; the start value is a parameter),
* ``tau[k] = tau_eR / TAU_SCALE``,
* ``brk[k]``: wheel-brake torque / TAU_SCALE in [0, max(0, -tau_w)], added to the wheel torque the
  driveline sees; with the margin ``tau_req - tau_MG,min >= MG_MIN_BACKOFF_NM`` it replaces the
  model's brake-blending kink (docs/nlp.md, "Brakes as a variable"),
* ``en[k]`` in [0, 1] and ``g[:, k]`` in [0, 1] with ``sum g = 1`` (kinds ``"relaxed"`` and
  ``"minlp"``; for ``"fixed"`` they are parameters),
* with ``lifted_transients`` (EXT-BWD's relaxation): ``r_c[k]`` and ``tau_transient[k] / TAU_SCALE``,
  which replace the model's transient terms; :mod:`.nlp_transitions` appends the pair weights
  and the linear rows that define them.

For EXT-BWD the model's extra states (previous engine status and gear) are the previous
step's controls (eq. 34), so they are substituted, not optimised: only SoC is a state.

Constraints: ``(step(x_k, u_k).soc_next - soc[k]) / SOC_EQ_SCALE = 0``, every model margin
divided by a per-name scale ``>= 0``, ``sum g = 1``.  ``soc[N-1] = soc_f`` is a variable bound, and
so are the margins of ``BOUND_MARGINS`` (the SoC window on ``soc``, ``tau_eR >= 0``).
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..models.components import Components
from ..models.powertrain import step_outputs
from ..models.signature import MARGIN_NAMES
from ..progress import progress
from .nlp_stage import StageDerivatives, build_stage_derivatives, map_lifted_stage

TAU_SCALE = 1000.0  # N m per scaled unit of tau_eR
SOC_EQ_SCALE = 1e-4  # SoC change in one step is ~1e-4: the defect is expressed in that unit
FUEL_SCALE = 1e-3  # objective in grams of fuel
# The model's brake blending tau_MG = fmax(tau_req, tau_MG,min) is a kink exactly where the
# optimum sits (maximal regeneration).  The NLP instead brakes at the wheel with its own variable
# and keeps the M/G margin tau_MG - tau_MG,min >= this back-off, so every feasible point lies on
# the smooth branch of the fmax.
MG_MIN_BACKOFF_NM = 0.01

# Typical magnitude of each margin; dividing by it puts every constraint near O(1).
MARGIN_SCALES = {
    "soc_min": 0.1, "soc_max": 0.1,
    "battery_discharge_current_a": 100.0, "battery_charge_current_a": 100.0,
    "battery_power_discriminant_v2": 1e5,
    "engine_torque_max_nm": 1e3, "engine_torque_min_nm": 1e3,
    "engine_speed_min_radps": 1e2, "engine_speed_max_radps": 1e2,
    "mg_torque_max_nm": 1e3, "mg_torque_min_nm": 1e3, "mg_speed_max_radps": 1e2,
}
#: The lifted relaxation's engine-speed rows are en * margin_on + slack * (1 - en) >= 0 (docs/nlp.md).
ENGINE_SPEED_ROW_SLACK_RADPS = 1.0
KINDS = ("relaxed", "fixed", "minlp")
# Margins that are simple bounds of NLP variables at every feasible point (SoC(k+1) is the
# variable soc[k] once the dynamics hold; tau_eR >= 0 is its lower bound): they go to lbx/ubx,
# which keeps three rows per step out of IPOPT's KKT system.
BOUND_MARGINS = ("soc_min", "soc_max", "engine_torque_min_nm")
NLP_MARGINS = tuple(m for m in MARGIN_NAMES if m not in BOUND_MARGINS)


@dataclass
class OCPLayout:
    """Positions of the variable blocks in the NLP vector ``w`` and of the parameter blocks."""

    n: int
    n_gears: int
    kind: str
    nx: int
    np_model: int
    lifted_transients: bool = False

    @property
    def integers_are_variables(self) -> bool:
        return self.kind != "fixed"

    @property
    def n_transient(self) -> int:
        """Per-step transient variables (r_c, tau_transient / TAU_SCALE) of the lifted relaxation."""
        return 2 if self.lifted_transients else 0

    @property
    def nv(self) -> int:
        """Per-step entries of the external-input block of ``p``: the model's ``v`` and, for the
        lifted relaxation, the full-load torque of every gear at that step and the engine-speed
        rows' switch."""
        return 3 + (self.n_gears + 1 if self.lifted_transients else 0)

    @property
    def nw(self) -> int:
        return self.n * (3 + (1 + self.n_gears if self.integers_are_variables else 0) + self.n_transient)

    def columns(self) -> dict[str, np.ndarray]:
        """Positions in ``w`` of the per-step blocks ``engine_on`` (N), ``gear_w`` (ng x N) and,
        with lifted transients, ``r_c`` and ``tau_transient`` (N each)."""
        n, ng = self.n, self.n_gears
        k = np.arange(n)
        out = {"engine_on": 3 * n + k, "gear_w": 4 * n + k[None, :] * ng + np.arange(ng)[:, None]}
        if self.lifted_transients:
            out["r_c"], out["tau_transient"] = (4 + ng) * n + k, (5 + ng) * n + k
        return out

    def split_w(self, w: np.ndarray) -> dict[str, np.ndarray]:
        """Unscaled blocks ``soc`` (N, end of step), ``tau_eR_nm`` (N), ``brake_w_nm`` (N, wheel
        brake torque), ``engine_on`` (N) and ``gear_w`` (ng x N); with lifted transients also
        ``r_c`` and ``tau_transient_nm`` (N each)."""
        w = np.asarray(w, dtype=float).ravel()
        n, ng = self.n, self.n_gears
        out = {"soc": w[:n], "tau_eR_nm": w[n:2 * n] * TAU_SCALE, "brake_w_nm": w[2 * n:3 * n] * TAU_SCALE}
        if self.integers_are_variables:
            out["engine_on"] = w[3 * n:4 * n]
            out["gear_w"] = w[4 * n:(4 + ng) * n].reshape(n, ng).T
        if self.lifted_transients:
            out["r_c"] = w[(4 + ng) * n:(5 + ng) * n]
            out["tau_transient_nm"] = w[(5 + ng) * n:(6 + ng) * n] * TAU_SCALE
        return out

    def pack_w(self, soc, tau_eR_nm, brake_w_nm, engine_on=None, gear_w=None, r_c=None,
               tau_transient_nm=None) -> np.ndarray:
        parts = [np.asarray(soc, float).ravel(), np.asarray(tau_eR_nm, float).ravel() / TAU_SCALE,
                 np.asarray(brake_w_nm, float).ravel() / TAU_SCALE]
        if self.integers_are_variables:
            parts += [np.asarray(engine_on, float).ravel(), np.asarray(gear_w, float).T.ravel()]
        if self.lifted_transients:
            parts += [np.broadcast_to(np.asarray(r_c, float).ravel(), (self.n,)),
                      np.broadcast_to(np.asarray(tau_transient_nm, float).ravel(), (self.n,)) / TAU_SCALE]
        return np.concatenate(parts)

    def pack_p(self, v, x0, p_model, engine_on=None, gear_w=None, engine_max_torque_nm=None,
               speed_rows=None) -> np.ndarray:
        """The parameter vector.  The lifted relaxation only: ``engine_max_torque_nm`` (n_gears x
        N) is the engine's full-load torque in every gear at every step, ``speed_rows`` (N, default
        all true) where the engine-speed rows apply (:func:`.nlp_transitions.speed_rows_needed`)."""
        vb = np.asarray(v, float)[:3, :self.n]
        if self.lifted_transients:
            keep = np.ones(self.n) if speed_rows is None else np.asarray(speed_rows, float)[:self.n]
            vb = np.vstack([vb, np.asarray(engine_max_torque_nm, float)[:, :self.n], keep[None, :]])
        parts = [vb.T.ravel(), np.asarray(x0, float).ravel(),
                 np.asarray(p_model, float).ravel()]
        if not self.integers_are_variables:
            parts += [np.asarray(engine_on, float).ravel(), np.asarray(gear_w, float).T.ravel()]
        return np.concatenate(parts)


@dataclass
class BuiltOCP:
    """The symbolic NLP of one (model, N, kind) and its cached solvers."""

    layout: OCPLayout
    nlp: dict
    lbg: np.ndarray
    ubg: np.ndarray
    discrete: list
    build_s: float
    n_g: int
    derivatives: StageDerivatives | None = None
    _solvers: dict = field(default_factory=dict, repr=False)
    _iterations: "_IterationProgress | None" = field(default=None, repr=False)

    @contextmanager
    def progress(self, desc: str):
        """Count the IPOPT iterations of the solves inside this block on stderr (silenced by
        ``--quiet``), with the fuel objective and the largest constraint violation.  There is no
        total: IPOPT stops when it converges, not at ``max_iter``.  (Bonmin has no iteration
        callback; its counter only shows the elapsed time.)"""
        bar = progress(desc=desc, unit="it")
        if self._iterations is not None and not bar.disable:  # quiet: skip the per-iteration work
            self._iterations.bar = bar
        try:
            yield
        finally:
            if self._iterations is not None:
                self._iterations.bar = None
            bar.close()

    def solver(self, plugin: str, opts: dict) -> tuple[ca.Function, float]:
        """An ``nlpsol`` for this NLP (cached by options); returns (solver, creation seconds)."""
        key = (plugin, repr(sorted(_flatten(opts).items())))
        if key not in self._solvers:
            t0 = time.perf_counter()
            full = dict(opts)
            if plugin == "bonmin":
                full["discrete"] = self.discrete
            if self.derivatives is not None:
                full.update(grad_f=self.derivatives.grad_f, jac_g=self.derivatives.jac_g,
                            hess_lag=self.derivatives.hess_lag)
            if plugin == "ipopt":
                if self._iterations is None:
                    self._iterations = _IterationProgress(self.lbg, self.ubg)
                full["iteration_callback"] = self._iterations
            self._solvers[key] = (ca.nlpsol(f"ocp_{self.layout.kind}_{plugin}", plugin, self.nlp, full),
                                  time.perf_counter() - t0)
            return self._solvers[key][0], self._solvers[key][1]
        return self._solvers[key][0], 0.0


class _IterationProgress(ca.Callback):
    """IPOPT's iteration callback: advances ``bar`` (when set) once per iteration.  It reads only
    the objective and the constraint values (the other inputs are declared empty, so CasADi
    copies nothing else)."""

    def __init__(self, lbg: np.ndarray, ubg: np.ndarray):
        ca.Callback.__init__(self)
        self._lbg, self._ubg = np.asarray(lbg, float), np.asarray(ubg, float)
        self._i_f, self._i_g = ca.nlpsol_out().index("f"), ca.nlpsol_out().index("g")
        self.bar = None
        self.construct("nlp_iteration_progress", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name == "g":
            return ca.Sparsity.dense(self._lbg.size)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        if self.bar is not None:
            g = np.asarray(arg[self._i_g]).ravel()
            viol = max(float(np.max(self._lbg - g, initial=0.0)), float(np.max(g - self._ubg, initial=0.0)))
            self.bar.set_postfix_str(f"f {float(arg[self._i_f]):.2f} g, violation {viol:.1e}", refresh=False)
            self.bar.update(1)
        return [0]


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, prefix + k + "."))
        else:
            out[prefix + k] = v
    return out


_CACHE: dict = {}


def _stage_function(model, kind: str, perspective: bool, tau_regularization: float,
                    lifted_transients: bool = False, kink_width: float = 0.0) -> ca.Function:
    """SX Function ``(zp, z, v, pm) -> (f, g)`` of one step of the NLP (module doc).

    ``zp = (soc, engine_on, gear_1..n)`` of the previous step (for step 0: the initial state),
    ``z = (soc, tau / TAU_SCALE, brake / TAU_SCALE, engine_on, gear_1..n)`` of this step (with
    ``lifted_transients`` followed by ``r_c, tau_transient / TAU_SCALE``), ``v`` the external
    inputs, ``pm`` the model parameters.
    """
    zp, z, vk, pm, f, g = _stage_expressions(model, kind, perspective, tau_regularization,
                                             lifted_transients=lifted_transients, kink_width=kink_width)
    return ca.Function("nlp_stage", [zp, z, vk, pm], [f, g], ["zp", "z", "v", "pm"], ["f", "g"])


def _stage_expressions(model, kind, perspective, tau_regularization, step=None, lifted_transients=False,
                       kink_width=0.0):
    """Symbols ``zp, z, v, pm`` and the stage's ``f, g`` at them (:func:`_stage_function`).
    ``step(x, u, v, p, transients)`` returns the model's named outputs; by default it is
    ``model.step`` (:func:`.nlp_stage.map_lifted_stage` passes the same equations with lifted
    maps).  With ``lifted_transients`` the stage's own variables ``r_c`` and ``tau_transient``
    replace the model's transient terms (``powertrain.step_outputs``, argument ``transients``);
    :mod:`.nlp_transitions` ties them to lifted mode transitions.  With ``kink_width`` > 0 the
    model's equations are evaluated with rounded table corners (``Components.kink_width``)."""
    if step is None:
        comp = Components(model.params, kink_width) if kink_width else model.components

        def step(x, u, v, p, transients=None):
            if transients is None and not kink_width:
                return model.step(x=x, u=u, v=v, p=p)
            return step_outputs(comp, model.extended, x, u, v, p, model.dt_s, transients)
    ng = model.n_gears
    integers_var = kind != "fixed"
    zp = ca.SX.sym("zp", 2 + ng)
    z = ca.SX.sym("z", 4 + ng + (2 if lifted_transients else 0))
    vk = ca.SX.sym("v", 3 + (ng + 1 if lifted_transients else 0))
    pm = ca.SX.sym("pm", len(model.signature.p))
    soc_start, en_prev, g_prev = zp[0], zp[1], zp[2:]
    soc, tau, brk, en, g = z[0], z[1], z[2], z[3], z[4:4 + ng]
    transients = (z[4 + ng], z[5 + ng] * TAU_SCALE) if lifted_transients else None
    X = ca.vertcat(soc_start, en_prev, g_prev) if model.extended else soc_start
    # wheel brake torque: the driveline sees tau_w + brake (module doc, "brakes")
    v = ca.vertcat(vk[0] + brk * TAU_SCALE, vk[1], vk[2])
    res = step(X, ca.vertcat(tau * TAU_SCALE, en, g), v, pm, transients)
    margins = res["margins"]
    fuel = res["fuel_kg"]
    if perspective and integers_var:
        # Same step, engine forced on: exact at en in {0, 1}, the perspective between (module doc)
        res_on = step(X, ca.vertcat(tau * TAU_SCALE, 1, g), v, pm, transients)
        fuel = en * res_on["fuel_kg"]
        rows = []
        for i, name in enumerate(MARGIN_NAMES):
            if name == "engine_torque_max_nm" and lifted_transients:
                # convexified over gears: the full-load torque of each gear (a parameter of the
                # step) weighted by the gear weights, instead of the curve at the contracted
                # speed, whose corners stall IPOPT (docs/nlp.md, "Lifted transitions").  The
                # model's margin is tau_e,max(omega) - tau_eR at engine on, so both agree at
                # one-hot gears (tested).
                rows.append(ca.dot(g, vk[3:3 + ng]) - tau * TAU_SCALE)
            elif name == "engine_torque_max_nm":
                rows.append(res_on["margins"][i])
            elif name in ("engine_speed_min_radps", "engine_speed_max_radps") and lifted_transients:
                # only where a gear mix could leave the engine's speed range (a parameter of
                # the step, `nlp_transitions.speed_rows_needed`); elsewhere the row is the constant 1
                # (scaled): inactive, instead of 0 >= 0 or a redundant row at en = 0
                keep = vk[3 + ng]
                # + slack (1 - en): the row is strictly inactive at en = 0 (exact at en = 1), so
                # it is never active together with the bound en >= 0 (docs/nlp.md)
                row = en * res_on["margins"][i] + ENGINE_SPEED_ROW_SLACK_RADPS * (1 - en)
                rows.append(keep * row + (1 - keep) * MARGIN_SCALES[name])
            elif name in ("engine_speed_min_radps", "engine_speed_max_radps"):
                rows.append(en * res_on["margins"][i])
            else:
                rows.append(margins[i])
        margins = ca.vertcat(*rows)
    # tau_req - tau_MG,min from outputs: margin_mg_min - brake_power / omega_MG (eq. 13 inverted).
    # The two fmax branches cancel, so this is smooth and keeps its gradient where the M/G is
    # clipped -- which is what lets IPOPT return from there.
    moving = v[1] > 1e-6  # a parameter: at standstill omega_MG = 0 and no brake term
    i_min = MARGIN_NAMES.index("mg_torque_min_nm")
    req_minus_min = margins[i_min] - moving * res["brake_power_w"] / ca.fmax(res["omega_mg_radps"], 1e-3)
    margins = ca.vertcat(margins[:i_min], req_minus_min, margins[i_min + 1:])
    margins = ca.vertcat(*[margins[MARGIN_NAMES.index(m)] / MARGIN_SCALES[m] for m in NLP_MARGINS])
    blocks = [(res["x_next"][0] - soc) / SOC_EQ_SCALE, margins]
    if integers_var:
        blocks.append(ca.sum1(g) - 1)
    f = fuel / FUEL_SCALE
    if tau_regularization:
        # tau_eR has no effect while the engine is off: a tiny penalty removes that null space
        f = f + tau_regularization * tau ** 2
    return zp, z, vk, pm, f, ca.vertcat(*blocks)


def _stage_args(model, lay: "OCPLayout", w, pvec):
    """Stage inputs of every step, (Zp, Z, V, PM) as matrices with one column per step, from the
    NLP vector ``w`` and parameter vector ``pvec`` (SX or MX)."""
    n, ng, npm = lay.n, lay.n_gears, lay.np_model
    soc, tau, brk = w[:n].T, w[n:2 * n].T, w[2 * n:3 * n].T
    nvb = lay.nv * n
    V = ca.reshape(pvec[:nvb], lay.nv, n)
    x0 = pvec[nvb:nvb + model.nx]
    pm = pvec[nvb + model.nx:nvb + model.nx + npm]
    rest = w[3 * n:(4 + ng) * n] if lay.integers_are_variables else pvec[nvb + model.nx + npm:]
    en = rest[:n].T
    g = ca.reshape(rest[n:], ng, n)
    if model.extended:
        en0, g0 = x0[1], x0[2:2 + ng]
    else:  # BWD has no previous-mode state; the stage ignores these entries
        en0, g0 = ca.DM.zeros(1, 1), ca.DM.zeros(ng, 1)
    Zp = ca.vertcat(ca.horzcat(x0[0], soc[:, :n - 1]), ca.horzcat(en0, en[:, :n - 1]),
                    ca.horzcat(g0, g[:, :n - 1]))
    Z = ca.vertcat(soc, tau, brk, en, g)
    if lay.lifted_transients:
        Z = ca.vertcat(Z, ca.reshape(w[(4 + ng) * n:], n, 2).T)
    return Zp, Z, V, ca.repmat(pm, 1, n)


def build_ocp(model, n: int, kind: str = "relaxed", perspective: bool = True,
              tau_regularization: float = 0.0, compiled_derivatives: bool = True,
              lifted_transients: bool = False, kink_width: float = 0.0) -> BuiltOCP:
    """Build (or fetch from the cache) the full-cycle NLP for ``model`` over ``n`` steps.

    Parameters
    ----------
    model : phev_ocp.models.Model
    n : int
        Number of steps.
    kind : {"relaxed", "fixed", "minlp"}
        ``relaxed``: gears and engine status are continuous variables in [0, 1];
        ``fixed``: they are parameters (the NLP in tau_eR alone);
        ``minlp``: as relaxed, with the integer flags Bonmin needs.
    perspective : bool
        Engine fuel and limits from the engine-on evaluation (module doc).
    tau_regularization : float
        Weight of a small penalty on tau_eR^2 (scaled units).
    compiled_derivatives : bool
        Give the solver the stage-wise derivatives of :mod:`.nlp_stage` (generated C when a
        compiler is available); False lets CasADi differentiate the whole NLP graph.
    lifted_transients : bool
        ``relaxed`` kind only: every step gets the variables ``r_c`` and ``tau_transient`` in
        place of the model's transient terms; :mod:`.nlp_transitions` adds the lifted mode
        transitions that define them.
    kink_width : float
        Round the corners of the model's tables (``Components.kink_width``; 0: the model's own
        piecewise-linear curves and clamps).

    Returns
    -------
    BuiltOCP
    """
    if kind not in KINDS:
        raise ValueError(kind)
    if lifted_transients and kind != "relaxed":
        raise ValueError("lifted transients are a relaxation: kind must be 'relaxed'")
    key = (id(model), model.name, n, kind, perspective, tau_regularization, compiled_derivatives,
           lifted_transients, kink_width)
    hit = _CACHE.get(key)
    if hit is not None and hit[0] is model:
        return hit[1]
    t0 = time.perf_counter()
    ng = model.n_gears
    npm = len(model.signature.p)
    lay = OCPLayout(n=n, n_gears=ng, kind=kind, nx=model.nx, np_model=npm, lifted_transients=lifted_transients)
    nw = lay.nw
    npar = lay.nv * n + model.nx + npm + (0 if lay.integers_are_variables else n * (1 + ng))
    stage = _stage_function(model, kind, perspective, tau_regularization, lifted_transients, kink_width)
    w = ca.SX.sym("w", nw)
    pvec = ca.SX.sym("p", npar)
    Fs, Gs = stage.map(n)(*_stage_args(model, lay, w, pvec))
    m_per = stage.size1_out(1)
    G = ca.vec(Gs)  # per step (dynamics, margins[, sum g - 1]): a banded KKT matrix
    lb_m = np.zeros(len(NLP_MARGINS))
    lb_m[NLP_MARGINS.index("mg_torque_min_nm")] = MG_MIN_BACKOFF_NM / MARGIN_SCALES["mg_torque_min_nm"]
    lb = [np.zeros(1), lb_m] + ([np.zeros(1)] if lay.integers_are_variables else [])
    ub = [np.zeros(1), np.full(len(NLP_MARGINS), np.inf)] + ([np.zeros(1)] if lay.integers_are_variables else [])
    lbg = np.tile(np.concatenate(lb), n)
    ubg = np.tile(np.concatenate(ub), n)
    nlp = {"x": w, "p": pvec, "f": ca.sum2(Fs), "g": G}
    derivs = None
    if compiled_derivatives:
        lifted = map_lifted_stage(model, lambda step: _stage_expressions(
            model, kind, perspective, tau_regularization, step, lifted_transients), kink_width)
        derivs = build_stage_derivatives(stage, n, ng, nw, npar, m_per, lay.integers_are_variables,
                                         lambda x, p: _stage_args(model, lay, x, p), lifted=lifted,
                                         n_transient=lay.n_transient)
    discrete = ([False] * (3 * n) + ([True] * (n * (1 + ng)) if lay.integers_are_variables else [])
                + [False] * (n * lay.n_transient))
    built = BuiltOCP(layout=lay, nlp=nlp, lbg=lbg, ubg=ubg, discrete=discrete,
                     build_s=time.perf_counter() - t0, n_g=m_per * n, derivatives=derivs)
    _CACHE[key] = (model, built)
    return built
