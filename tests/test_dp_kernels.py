"""Known answers of the DP's kernels (phev_ocp.methods.dp.kernels): the off-grid helpers
(``_p_index``, ``_p_ok_at``, ``_control_at``, ``_step_cost_at``), one Bellman step
(``_backward_step``: penalty mode, exclude mode with an interval cut inside a cell, next states
per column) and the forward pass (``_forward``) on a hand-made battery table, called as plain
Python functions (fast, and the code the numba build compiles); and :func:`kernels`, the build.

The table: SoC nodes 0.2, 0.3, 0.4; power nodes -1000, 0, 1000 W; ``soc_next = soc - 1e-5 P``
(exactly linear, so every interpolation of it is exact); feasible battery power per SoC node
[-500, 500], [-800, 700], [-900, 900] W.  One next discrete state with the cost-to-go 3.0, 2.0,
1.5 on the nodes, feasible on the whole grid.
"""
from __future__ import annotations

import numpy as np
import pytest

from phev_ocp.methods.dp import kernels as K

S0, INV_HS, NS = 0.2, 10.0, 3
GRID = np.array([0.2, 0.3, 0.4])
P_NODES = np.array([-1000.0, 0.0, 1000.0])
P0, INV_DP, NPN = -1000.0, 1e-3, 3
BT = GRID[None, :] - 1e-5 * P_NODES[:, None]
P_LO = np.array([-500.0, -800.0, -900.0])
P_HI = np.array([500.0, 700.0, 900.0])
VNEXT = np.array([[3.0, 2.0, 1.5]])
BNEXT = np.array([[0.2, 0.4, 3.0, 1.5]])
# _backward_step's branch-free sweep makes inf - inf on purpose (comment in the kernel); run as
# Python, numpy warns about it
pytestmark = pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
_NAMES = ("_cell", "_lookup_v", "_p_index", "_soc_step_at", "_p_ok_at", "_control_at", "_step_cost_at",
          "_backward_step", "_forward")


@pytest.fixture
def k(monkeypatch):
    """The kernels module with its helpers as plain Python, even after :func:`kernels` compiled
    them (an out-of-range index then raises instead of reading past an array)."""
    for name in _NAMES:
        f = getattr(K, name)
        monkeypatch.setattr(K, name, getattr(f, "py_func", f))
    return K


def test_p_index_clamps_powers_beyond_the_battery_table(k):
    """(power cell, weight in it, beyond the table): beyond it the end node, flagged."""
    assert k._p_index(500.0, P0, INV_DP, NPN) == pytest.approx((1, 0.5, 0.0))
    assert k._p_index(1000.0, P0, INV_DP, NPN) == pytest.approx((1, 1.0, 0.0))  # the last node, inside
    assert k._p_index(-1500.0, P0, INV_DP, NPN) == pytest.approx((0, 0.0, 1.0))
    assert k._p_index(1500.0, P0, INV_DP, NPN) == pytest.approx((1, 1.0, 1.0))
    assert k._p_index(3500.0, P0, INV_DP, NPN) == pytest.approx((1, 1.0, 1.0))


def test_p_ok_at_between_nodes_and_at_the_grid_ends(k):
    """A power is feasible at an off-grid SoC when both bracketing nodes allow it; at a node (and
    within BOUND_TOL beyond the grid's ends) that node's interval alone."""
    ok = lambda p, soc: k._p_ok_at(p, soc, P_LO, P_HI, S0, INV_HS, NS)  # noqa: E731
    assert ok(-800.0, 0.3) and not ok(-850.0, 0.3)  # the node 0.3: [-800, 700]
    assert ok(-800.0, 0.35) and not ok(800.0, 0.35)  # between 0.3 and 0.4: [-800, 700]
    assert not ok(600.0, 0.25) and ok(500.0, 0.25)  # between 0.2 and 0.3: [-500, 500]
    assert ok(800.0, 0.4) and not ok(950.0, 0.4)  # the last node: [-900, 900]
    assert ok(800.0, 0.4 + 5e-10) and not ok(950.0, 0.4 + 5e-10)
    assert ok(500.0, 0.2 - 5e-10) and not ok(600.0, 0.2 - 5e-10)


def test_control_at_known_answers_in_both_modes(k):
    """(fuel, penalty count, soc_next) of one column at SoC 0.3.  Penalty mode counts the
    column's own violated bounds, a battery power outside the node's interval and one beyond the
    battery table (whose soc_next is the table's end node's); exclude mode drops those columns."""
    fuel = np.array([0.5, np.inf, 1.0, 2.0, 3.0])
    pb = np.array([0.0, 0.0, -1500.0, 1500.0, 500.0])
    pen = np.array([1, 0, 0, 2, 0])

    def at(col, exclude):
        return k._control_at(0.3, col, fuel, pb, pen, BT, P0, INV_DP, P_LO, P_HI, S0, INV_HS, NS, NPN, exclude)

    assert at(0, False) == pytest.approx((0.5, 1, 0.3), abs=1e-12)
    assert at(1, False)[0] == np.inf
    assert at(2, False) == pytest.approx((1.0, 2, 0.3 + 0.01), abs=1e-12)  # soc_next of -1000 W
    assert at(3, False) == pytest.approx((2.0, 2 + 2, 0.3 - 0.01), abs=1e-12)  # soc_next of +1000 W
    assert at(4, False) == pytest.approx((3.0, 0, 0.3 - 0.005), abs=1e-12)
    assert at(0, True) == pytest.approx((0.5, 0, 0.3), abs=1e-12)
    assert at(2, True)[0] == np.inf and at(3, True)[0] == np.inf
    assert at(4, True) == pytest.approx((3.0, 0, 0.3 - 0.005), abs=1e-12)


def _best(soc, fuel, pb, pen, kg, exclude, gear=(1, 2, 3), prefer=-1):
    nc = len(fuel)
    return K._step_cost_at(soc, 0, nc, np.asarray(fuel, float), np.asarray(pb, float), np.asarray(pen),
                           np.zeros(nc, dtype=np.int64), VNEXT, BNEXT, BT, P0, INV_DP, P_LO, P_HI, S0, INV_HS,
                           kg, exclude, np.asarray(gear, dtype=np.int64), prefer)


def test_step_cost_at_penalty_mode_known_answers(k):
    """(cost, control, soc_next, penalty count) of the best control at an off-grid SoC: fuel +
    K_g per penalty + the cost-to-go at soc_next.  At SoC 0.3: control 0 (0.5 kg, one violated
    bound, lands on 0.3 where V = 2.0), control 1 (1.0 kg, -1000 W outside [-800, 700]: one
    penalty, lands on 0.31, V = 1.95), control 2 (3.0 kg, 500 W, lands on 0.295, V = 2.05)."""
    fuel, pb, pen = [0.5, 1.0, 3.0], [0.0, -1000.0, 500.0], [1, 0, 0]
    assert _best(0.3, fuel, pb, pen, 100.0, False) == pytest.approx((5.05, 2, 0.295, 0), abs=1e-12)
    assert _best(0.3, fuel, pb, pen, 1.0, False) == pytest.approx((0.5 + 1.0 + 2.0, 0, 0.3, 1), abs=1e-12)
    # exclude mode: the column's penalty count ignored (its bounds hold), control 1 excluded
    assert _best(0.3, fuel, pb, pen, 0.0, True) == pytest.approx((2.5, 0, 0.3, 0), abs=1e-12)
    assert _best(0.3, [np.inf, 0.1, 3.0], pb, pen, 0.0, True) == pytest.approx((5.05, 2, 0.295, 0), abs=1e-12)
    # a landing beyond the grid is clamped to its end and costs one more penalty: 0.395 -> 0.405
    # (and -1000 W outside [-800, 700]); 0.205 -> 0.195 (1000 W outside [-500, 500])
    inf = np.inf
    assert _best(0.395, [inf, 1.0, inf], pb, pen, 1.0, False) == pytest.approx((1.0 + 2 + 1.5, 1, 0.4, 2), abs=1e-12)
    assert _best(0.205, [inf, 1.0, inf], [0.0, 1000.0, 0.0], pen, 1.0, False) == \
        pytest.approx((1.0 + 2 + 3.0, 1, 0.2, 2), abs=1e-12)
    # nothing usable: no control, the cost +inf
    assert _best(0.3, [inf, inf, inf], pb, pen, 1.0, False)[:2] == (inf, -1)


def test_step_cost_at_ties_go_to_the_previous_gear(k):
    """Costs within TIE_KG (1e-9 kg) are a tie, won by a control in the previous gear; a
    difference beyond it is not."""
    fuel, pb, pen, gear = [1.0, 1.0 + 5e-10], [0.0, 0.0], [0, 0], (2, 3)
    assert _best(0.3, fuel, pb, pen, 0.0, True, gear, prefer=3)[1] == 1  # dearer by 5e-10, in gear
    assert _best(0.3, fuel, pb, pen, 0.0, True, gear, prefer=2)[1] == 0
    assert _best(0.3, fuel, pb, pen, 0.0, True, gear, prefer=7)[1] == 0  # neither: the first stays
    assert _best(0.3, fuel[::-1], pb, pen, 0.0, True, gear, prefer=2)[1] == 0
    assert _best(0.3, [1.0, 1.0 + 2e-9], pb, pen, 0.0, True, gear, prefer=3)[1] == 0  # not a tie
    assert _best(0.3, fuel, pb, pen, 0.0, True, gear, prefer=3)[0] == pytest.approx(1.0 + 5e-10 + 2.0, abs=1e-15)


def _step(vnext, bnext, prev, fuel, pb, pen, nextd, kg, exclude, percol=False, nblk=1, p_lo=P_LO, p_hi=P_HI):
    """One ``_backward_step`` into fresh tables: (V, bounds) of the step, +inf where not written."""
    vout = np.full(vnext.shape, np.inf)
    bout = np.tile(np.array([np.inf, -np.inf, np.inf, np.inf]), (vnext.shape[0], 1))
    K._backward_step(vnext, bnext, vout, bout, np.asarray(prev, dtype=np.int64), np.asarray(fuel, float),
                     np.asarray(pb, float), np.asarray(pen, float), np.asarray(nextd, dtype=np.int64), BT, P0, INV_DP,
                     p_lo, p_hi, S0, INV_HS, kg, exclude, nblk, percol)
    return vout, bout


@pytest.mark.parametrize("nblk", [1, 2])
def test_backward_step_penalty_mode_known_answers(k, nblk):
    """Penalty mode (K_g = 1 kg here) on the nodes 0.2, 0.3, 0.4, one control at a time:
    control 0 (0.5 kg, one violated bound, 0 W: lands on its node), control 1 (1.0 kg, -1000 W:
    outside every node's battery interval, lands 0.01 higher, clamped at 0.4 with one more
    penalty), control 2 (0.2 kg, two violated bounds, 1500 W: beyond the battery table (one
    penalty, the table's 1000 W row: lands 0.01 lower) and outside every node's interval, clamped
    at 0.2 with one more penalty).  The interval is the whole grid, its end values the nodes'."""
    fuel, pb, pen = np.array([0.5, 1.0, 0.2]), [0.0, -1000.0, 1500.0], [1, 0, 2]
    want = {0: [1.5 + 3.0, 1.5 + 2.0, 1.5 + 1.5],
            1: [2.0 + 2.9, 2.0 + 1.95, 3.0 + 1.5],  # V(0.21) = 2.9, V(0.31) = 1.95
            2: [0.2 + 5 + 3.0, 0.2 + 4 + 2.1, 0.2 + 4 + 1.55]}  # V(0.29) = 2.1, V(0.39) = 1.55
    for c, row in want.items():
        only = np.where(np.arange(3) == c, fuel, np.inf)
        v, b = _step(VNEXT, BNEXT, [0], only, pb, pen, [0, 0, 0], 1.0, False, nblk=nblk)
        np.testing.assert_allclose(v[0], row, rtol=0, atol=1e-12, err_msg=f"control {c}")
        np.testing.assert_allclose(b[0], [0.2, 0.4, row[0], row[2]], rtol=0, atol=1e-12)
    v, b = _step(VNEXT, BNEXT, [0], fuel, pb, pen, [0, 0, 0], 1.0, False, nblk=nblk)
    np.testing.assert_allclose(v[0], np.min(list(want.values()), axis=0), rtol=0, atol=1e-12)


def test_backward_step_per_column_next_states(k):
    """``percol``: the next discrete state per (previous state, control) column (an augmented
    state).  Next states' cost-to-go: V0 = 3.0, 2.0, 1.5 and V1 = 1.0 on the whole grid; V2 = 5.0,
    0.0 on [0.3, 0.4] (+inf at 0.2).  Every control at 0 W (lands on its node), so a node's value
    is min over controls of fuel + V_next, and the interval is the hull of the next intervals."""
    inf = np.inf
    vnext = np.array([[3.0, 2.0, 1.5], [1.0, 1.0, 1.0], [inf, 5.0, 0.0]])
    bnext = np.array([[0.2, 0.4, 3.0, 1.5], [0.2, 0.4, 1.0, 1.0], [0.3, 0.4, 5.0, 0.0]])
    zero = np.zeros(4)
    for exclude, kg in ((True, 0.0), (False, 1.0)):
        # previous states 0 and 2; state 0: (0.1 kg -> 2, 0.2 kg -> 1), state 2: (0.3 kg -> 2, 0.4 kg -> 2)
        v, b = _step(vnext, bnext, [0, 2], [0.1, 0.2, 0.3, 0.4], zero, zero, [2, 1, 2, 2], kg, exclude, True)
        np.testing.assert_allclose(v[0], [1.2, 1.2, 0.1], rtol=0, atol=1e-8)
        np.testing.assert_allclose(v[2], [inf, 5.3, 0.3], rtol=0, atol=1e-8)
        assert np.all(v[1] == inf)  # not a previous state of this step: not written
        np.testing.assert_allclose(b[0], [0.2, 0.4, 1.2, 0.1], rtol=0, atol=1e-8)
        # exclude mode: the interval of state 2 is V2's, [0.3, 0.4]; penalty mode: the grid
        np.testing.assert_allclose(b[2], [0.3, 0.4, 5.3, 0.3] if exclude else [0.2, 0.4, inf, 0.3], rtol=0, atol=1e-8)
        # one previous state (1): 0.5 kg -> 0, 0.1 kg -> 2
        v, b = _step(vnext, bnext, [1], [0.5, 0.1], zero[:2], zero[:2], [0, 2], kg, exclude, True)
        np.testing.assert_allclose(v[1], [3.5, 2.5, 0.1], rtol=0, atol=1e-8)
        np.testing.assert_allclose(b[1], [0.2, 0.4, 3.5, 0.1], rtol=0, atol=1e-8)

def test_backward_step_exclude_mode_interval_cut_inside_a_cell(k):
    """Exclude mode with the next interval [0.25, 0.4] (V(0.25) = 2.5; the node 0.2 outside it,
    +inf) and one control, 1.0 kg at 500 W (half-way between the table's 0 and 1000 W rows: it
    lands 0.005 lower; feasible at every node).  The node 0.3 lands on 0.295, in the cell cut by
    the interval's end: V = 2.5 + 0.9 (2.0 - 2.5); 0.4 lands on 0.395; 0.2 lands outside.  The
    step's interval is the control's preimage, [0.255, 0.4], with its cost-to-go at the ends."""
    vnext = np.array([[np.inf, 2.0, 1.5]])
    bnext = np.array([[0.25, 0.4, 2.5, 1.5]])
    v, b = _step(vnext, bnext, [0], [1.0], [500.0], [0], [0], 0.0, True)
    np.testing.assert_allclose(v[0], [np.inf, 1.0 + 2.05, 1.0 + 1.525], rtol=0, atol=1e-12)
    np.testing.assert_allclose(b[0], [0.255, 0.4, 1.0 + 2.5, 1.0 + 1.525], rtol=0, atol=1e-12)
    # the same control twice (a tie everywhere, also at the interval's ends): the same answers
    v2, b2 = _step(vnext, bnext, [0], [1.0, 1.0], [500.0, 500.0], [0, 0], [0, 0], 0.0, True)
    np.testing.assert_array_equal(v2, v)
    np.testing.assert_array_equal(b2, b)
    # with a cheaper column whose power (-950 W) no node allows: the same answers
    v3, b3 = _step(vnext, bnext, [0], [1.0, 0.1], [500.0, -950.0], [0, 0], [0, 0], 0.0, True)
    np.testing.assert_array_equal(v3, v)
    np.testing.assert_array_equal(b3, b)
    # 600 W: infeasible at the node 0.2 ([-500, 500]), so the preimage [0.256, 0.406] is cut to
    # the feasible nodes' [0.3, 0.4]; 0.3 lands on 0.294, 0.4 on 0.394
    v, b = _step(vnext, bnext, [0], [1.0], [600.0], [0], [0], 0.0, True)
    np.testing.assert_allclose(v[0], [np.inf, 1.0 + 2.06, 1.0 + 1.53], rtol=0, atol=1e-12)
    np.testing.assert_allclose(b[0], [0.3, 0.4, 1.0 + 2.06, 1.0 + 1.53], rtol=0, atol=1e-12)
    # battery intervals that shrink for charging at high SoC ([-900, 500], [-800, 700], [-500, 900]):
    # -600 W (lands 0.006 higher) is infeasible at the last node, so the preimage [0.194, 0.394]
    # is cut to [0.2, 0.3]; V(0.206) = 2.94, V(0.306) = 1.97
    v, b = _step(VNEXT, BNEXT, [0], [1.0], [-600.0], [0], [0], 0.0, True, p_lo=P_LO[::-1].copy())
    np.testing.assert_allclose(v[0], [1.0 + 2.94, 1.0 + 1.97, np.inf], rtol=0, atol=1e-12)
    np.testing.assert_allclose(b[0], [0.2, 0.3, 1.0 + 2.94, 1.0 + 1.97], rtol=0, atol=1e-12)
    # a power infeasible at every node: nothing reaches the interval
    v, b = _step(vnext, bnext, [0], [1.0], [950.0], [0], [0], 0.0, True)
    assert np.all(v[0] == np.inf) and b[0, 0] > b[0, 1]


def _forward(percol, d0=0, exk=(1, 1, 1), kgk=(0.0, 0.0, 0.0), pen=(0,) * 10, ball0=None):
    """``_forward`` over three steps with hand-made cost-to-go tables (they need not come from a
    backward pass: the forward pass re-optimises each step against them).

    Step 0: one previous state (0), controls (gear 1: 0.3 kg, 0 W, -> state 0) and (gear 2: 0.1 kg,
    500 W, -> state 1).  Step 1: previous states 0 and 1, controls in gears 2 and 3, to state 0
    (per control), or per column: from state 0 both to state 1, from state 1 (0.2 kg, 0 W, -> 1)
    and (0.25 kg, -500 W, -> 0).  Step 2: previous states 0 and 1, gears 3 and 4 at 0 W to state 0;
    from state 0 0.05 or 0.5 kg, from state 1 7 or 6 kg.  V_1: state 0 = 1.0 everywhere, state 1 =
    2.0, 1.0, 0.5; V_2: state 0 = 1.0, 0.5, 0.0, state 1 = 9.0 everywhere; V_3 = 0.
    """
    vall = np.array([np.zeros((2, 3)), [[1.0, 1.0, 1.0], [2.0, 1.0, 0.5]], [[1.0, 0.5, 0.0], [9.0, 9.0, 9.0]],
                     np.zeros((2, 3))])
    ball = np.array([[[0.2, 0.4, r[0], r[-1]] for r in step] for step in vall])
    if ball0 is not None:
        ball[0, :] = ball0
    nextd = [0, 1, 1, 1, 1, 0, 0, 0, 0, 0] if percol else [0, 1, 0, 0, 0, 0]
    return K._forward(np.array([0, 0, 1, 0, 1]), np.array([0, 1, 3, 5]), np.array(nextd), np.array([0, 2, 4, 6]),
                      np.array([0.3, 0.1, 5.0, 5.0, 0.2, 0.25, 0.05, 0.5, 7.0, 6.0]),
                      np.array([0.0, 500.0, 0.0, 0.0, 0.0, -500.0, 0.0, 0.0, 0.0, 0.0]),
                      np.array(pen), np.array([0, 2, 6, 10]), vall, ball, BT, P0, INV_DP, P_LO, P_HI, S0, INV_HS,
                      np.array(kgk), np.array(exk, dtype=np.uint8), 0.3, d0, np.array([1, 2, 2, 3, 3, 4]), 1, percol)


def test_forward_known_answers(k):
    """Step 0 at SoC 0.3: 0.3 + V_1[0](0.3) = 1.3 or 0.1 + V_1[1](0.295) = 1.15: control 1, to
    state 1 at 0.295.  Step 1 from state 1: 0.2 + V_2[0](0.295) = 0.725 or 0.25 + V_2[0](0.3) =
    0.75: control 0 (per column: 0.2 + 9.0 or 0.75: control 1); both to state 0.  Step 2 from
    state 0: 0.05 kg, control 0."""
    ctrl, socs, fuel, npen, k_stop = _forward(False)
    assert ctrl.tolist() == [1, 0, 0] and k_stop == 3 and npen == 0
    np.testing.assert_allclose(socs, [0.3, 0.295, 0.295, 0.295], rtol=0, atol=1e-12)
    assert fuel == pytest.approx(0.1 + 0.2 + 0.05, abs=1e-12)
    ctrl, socs, fuel, npen, k_stop = _forward(True)
    assert ctrl.tolist() == [1, 1, 0] and k_stop == 3 and npen == 0
    np.testing.assert_allclose(socs, [0.3, 0.295, 0.3, 0.3], rtol=0, atol=1e-12)
    assert fuel == pytest.approx(0.1 + 0.25 + 0.05, abs=1e-12)
    # step 1 in penalty mode (K_g = 1 kg), both columns of state 1 with one violated bound:
    # 1.725 or 1.75, control 0 and its penalty counted
    pen = (0, 0, 0, 0, 1, 1, 0, 0, 0, 0)
    ctrl, socs, fuel, npen, k_stop = _forward(False, exk=(1, 0, 1), kgk=(0.0, 1.0, 0.0), pen=pen)
    assert ctrl.tolist() == [1, 0, 0] and npen == 1 and fuel == pytest.approx(0.35, abs=1e-12)
    # a start in a state the first step does not hold: stopped at step 0
    ctrl, socs, fuel, npen, k_stop = _forward(False, d0=1)
    assert k_stop == 0 and ctrl.tolist() == [-1, -1, -1] and fuel == 0.0


def test_kernels_builds_every_kernel(monkeypatch):
    """:func:`kernels` from an empty cache (the numba build, or plain Python with
    ``NUMBA_DISABLE_JIT=1``): the four kernels, the serial and the parallel Bellman step giving
    the same known answers (those of the penalty-mode test, all three controls).  The argument
    types are the solver's, so that numba's on-disk cache serves this build too."""
    for name in _NAMES + ("_backward_step_serial", "prange"):
        f = getattr(K, name, None)
        monkeypatch.setattr(K, name, getattr(f, "py_func", f), raising=False)
    monkeypatch.setattr(K, "_KERNELS", {})
    got = K.kernels()
    assert sorted(got) == ["backward_step", "backward_step_serial", "forward", "lookup_v"]
    assert K.kernels() is got  # built once
    for step in (got["backward_step"], got["backward_step_serial"]):
        vout = np.full((1, 3), np.inf)
        bout = np.zeros((1, 4))
        step(VNEXT, BNEXT, vout, bout, np.array([0]), np.array([0.5, 1.0, 0.2]), np.array([0.0, -1000.0, 1500.0]),
             np.array([1, 0, 2], dtype=np.uint8), np.array([0, 0, 0]), BT, P0, INV_DP, P_LO, P_HI, S0, INV_HS,
             1.0, False, 2, False)
        np.testing.assert_allclose(vout[0], [1.5 + 3.0, 1.5 + 2.0, 1.5 + 1.5], rtol=0, atol=1e-12)
        np.testing.assert_allclose(bout[0], [0.2, 0.4, 4.5, 3.0], rtol=0, atol=1e-12)
    assert got["lookup_v"](VNEXT[0], BNEXT[0], 0.31, S0, INV_HS, NS) == pytest.approx(1.95, abs=1e-12)


# a battery table whose SoC increment varies with SoC (x1, x2, x4 on the nodes 0.2, 0.3, 0.4), so
# that interpolating it between SoC nodes matters: soc_next - soc = -1e-5 P c(soc)
_C = np.array([1.0, 2.0, 4.0])
BT_VAR = GRID[None, :] - 1e-5 * P_NODES[:, None] * _C[None, :]


def test_soc_step_at_interpolates_an_increment_that_varies_with_soc(k):
    """(soc_next, cell) at off-grid SoCs: the increment interpolated linearly between the
    bracketing nodes (the power rows are exact, the table being linear in P).  500 W (row 1, half
    way to 1000 W): at 0.25 the increments -0.005 and -0.01 of the nodes 0.2 and 0.3 give -0.0075;
    at 0.35 -0.01 and -0.02 give -0.015; beyond the grid the end node's increment."""
    at = lambda soc: k._soc_step_at(BT_VAR, 1, 0.5, soc, S0, INV_HS, NS)  # noqa: E731
    assert at(0.25) == pytest.approx((0.25 - 0.0075, 0), abs=1e-12)
    assert at(0.35) == pytest.approx((0.35 - 0.015, 1), abs=1e-12)
    assert at(0.3)[0] == pytest.approx(0.3 - 0.01, abs=1e-12)  # a node: its own increment
    assert at(0.05) == pytest.approx((0.05 - 0.005, 0), abs=1e-12)
    assert at(0.55) == pytest.approx((0.55 - 0.02, 1), abs=1e-12)


def test_p_ok_at_between_the_upper_nodes_and_far_beyond_the_grid(k):
    """Between 0.3 and 0.4 the interval is [-800, 700] (both nodes'); far beyond the grid (the
    plant's SoC that the receding-horizon DP starts from may lie there) the end node's."""
    ok = lambda p, soc: k._p_ok_at(p, soc, P_LO, P_HI, S0, INV_HS, NS)  # noqa: E731
    assert ok(650.0, 0.35) and ok(-800.0, 0.35) and not ok(750.0, 0.35)
    assert ok(500.0, 0.05) and not ok(600.0, 0.05) and ok(-500.0, 0.05) and not ok(-600.0, 0.05)
    assert ok(900.0, 0.55) and not ok(950.0, 0.55)


def test_step_cost_at_a_tie_in_the_previous_gear_keeps_the_first_control(k):
    """Two controls in the previous gear that cost the same within TIE_KG: the first stays (as
    it does for a tie in no preferred gear)."""
    fuel, pb, pen = [1.0, 1.0 + 5e-10], [0.0, 0.0], [0, 0]
    assert _best(0.3, fuel, pb, pen, 0.0, True, (3, 3), prefer=3)[:2] == pytest.approx((3.0, 0), abs=1e-12)
    assert _best(0.3, fuel, pb, pen, 1.0, False, (3, 3), prefer=3)[1] == 0


def test_backward_step_without_per_column_next_states_for_two_previous_states(k):
    """Next states per control (``percol`` False) with two previous states: each state's columns
    are its own (fuel[a nc + c]) and the control's next state is ``nextd[c]``.  Next states: V0 =
    3.0, 2.0, 1.5, V1 = 1.0 everywhere.  State 0: 0.5 kg -> 0 or 0.1 kg -> 1; state 1: 0.3 kg -> 0
    or 2.6 kg -> 1.  Every control at 0 W lands on its node."""
    inf = np.inf
    vnext = np.array([[3.0, 2.0, 1.5], [1.0, 1.0, 1.0], [inf, inf, inf]])
    bnext = np.array([[0.2, 0.4, 3.0, 1.5], [0.2, 0.4, 1.0, 1.0], [inf, -inf, inf, inf]])
    zero = np.zeros(4)
    for exclude, kg in ((True, 0.0), (False, 1.0)):
        v, b = _step(vnext, bnext, [0, 1], [0.5, 0.1, 0.3, 2.6], zero, zero, [0, 1], kg, exclude)
        np.testing.assert_allclose(v[0], [1.1, 1.1, 1.1], rtol=0, atol=1e-12)
        np.testing.assert_allclose(v[1], [3.3, 2.3, 1.8], rtol=0, atol=1e-12)
        np.testing.assert_allclose(b[1], [0.2, 0.4, 3.3, 1.8], rtol=0, atol=1e-12)


def test_backward_step_exclude_mode_skips_columns_into_an_unreachable_state(k):
    """Exclude mode: a column whose next state is unreachable (empty interval [inf, -inf], +inf
    everywhere) adds nothing, wherever it stands among the columns."""
    inf = np.inf
    vnext = np.array([[inf, inf, inf], [3.0, 2.0, 1.5]])
    bnext = np.array([[inf, -inf, inf, inf], [0.2, 0.4, 3.0, 1.5]])
    for fuel, nextd in (([0.1, 1.0], [0, 1]), ([1.0, 0.1], [1, 0])):
        v, b = _step(vnext, bnext, [0], fuel, [0.0, 0.0], [0, 0], nextd, 0.0, True)
        np.testing.assert_allclose(v[0], [4.0, 3.0, 2.5], rtol=0, atol=1e-12)
        np.testing.assert_allclose(b[0], [0.2, 0.4, 4.0, 2.5], rtol=0, atol=1e-12)


def test_backward_step_exclude_mode_on_a_grid_of_eleven_nodes(k):
    """Exclude mode on the SoC nodes 0, 0.1, ..., 1 (``soc_next = soc - 1e-5 P``, powers within
    +-1000 W everywhere), so that the nodes 3..7 lie more than two grid steps from either end of
    the next interval and are served by the branch-free sweep alone.  Next state: V(s) = 0.1
    (s - 0.5)^2 on the nodes 0.1..1 (the interval [0.1, 1.0]; +inf at 0).  One control, 0.2 kg at
    500 W: the node s lands on s - 0.005, V there interpolated linearly between the nodes (by
    hand: np.interp); the node 0.1 lands outside the interval; the step's interval is [0.105, 1]."""
    grid = np.linspace(0.0, 1.0, 11)
    bt = grid[None, :] - 1e-5 * P_NODES[:, None]
    vn = 0.1 * (grid - 0.5) ** 2
    vnext = np.where(grid >= 0.1 - 1e-12, vn, np.inf)[None, :]
    bnext = np.array([[0.1, 1.0, vn[1], vn[10]]])
    vout = np.full((1, 11), np.inf)
    bout = np.zeros((1, 4))
    K._backward_step(vnext, bnext, vout, bout, np.array([0]), np.array([0.2]), np.array([500.0]), np.array([0.0]),
                     np.array([0]), bt, P0, INV_DP, np.full(11, -1000.0), np.full(11, 1000.0), 0.0, 10.0, 0.0,
                     True, 1, False)
    want = 0.2 + np.interp(grid - 0.005, grid[1:], vn[1:])
    want[:2] = np.inf
    np.testing.assert_allclose(vout[0], want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(bout[0], [0.105, 1.0, 0.2 + vn[1], want[10]], rtol=0, atol=1e-12)


def _forward_two_steps(gear0, fuel, pb, exk=(1, 1), kgk=(0.0, 0.0)):
    """``_forward`` over two steps of one discrete state, two controls each (step 0: gears 2 and
    3, step 1: gears 3 and 2, all to the state), from SoC 0.3, with the cost-to-go 0 on the whole
    grid."""
    vall = np.zeros((3, 1, 3))
    ball = np.tile(np.array([0.2, 0.4, 0.0, 0.0]), (3, 1, 1))
    return K._forward(np.array([0, 0]), np.array([0, 1, 2]), np.array([0, 0, 0, 0]), np.array([0, 2, 4]),
                      np.asarray(fuel, float), np.asarray(pb, float), np.zeros(4), np.array([0, 2, 4]), vall, ball,
                      BT, P0, INV_DP, P_LO, P_HI, S0, INV_HS, np.array(kgk), np.array(exk, dtype=np.uint8), 0.3, 0,
                      np.array([2, 3, 3, 2]), gear0, False)


def test_forward_ties_go_to_the_previous_gear_from_the_first_step_on(k):
    """Both steps' controls cost the same: the first step keeps the initial gear, the second the
    gear the first chose."""
    for gear0, want in ((3, [1, 0]), (2, [0, 1])):
        ctrl, socs, fuel, npen, k_stop = _forward_two_steps(gear0, [1.0] * 4, [0.0] * 4)
        assert ctrl.tolist() == want and k_stop == 2 and fuel == pytest.approx(2.0, abs=1e-12), gear0


def test_forward_exclude_mode_never_takes_a_control_outside_the_battery_window(k):
    """Exclude mode: the cheaper control (0.1 kg at -1000 W, outside [-800, 700] at SoC 0.3) is
    not taken, 1.0 kg at 0 W (gear 3) is; in penalty mode with K_g = 1 kg it costs 1.1 kg and is taken
    with its penalty at the first step."""
    fuel, pb = [0.1, 1.0, 1.0, 1.0], [-1000.0, 0.0, 0.0, 0.0]
    ctrl, socs, fuel_kg, npen, k_stop = _forward_two_steps(2, fuel, pb)
    assert ctrl.tolist() == [1, 0] and npen == 0 and fuel_kg == pytest.approx(2.0, abs=1e-12)  # then gear 3
    ctrl, socs, fuel_kg, npen, k_stop = _forward_two_steps(2, [0.1, 1.5, 1.0, 1.0], pb, exk=(0, 1), kgk=(1.0, 0.0))
    assert ctrl.tolist() == [0, 1] and npen == 1 and fuel_kg == pytest.approx(1.1, abs=1e-12)  # then gear 2
    np.testing.assert_allclose(socs, [0.3, 0.31, 0.31], rtol=0, atol=1e-12)


def test_forward_penalties_and_bounds_of_the_step_it_is_at(k):
    """A penalty-mode third step (K_g = 1 kg): from state 0 control 0 (0.05 kg) has a violated
    bound, 1.05 kg, so control 1 (0.5 kg) is taken.  And the bounds of V_0 (never read by the
    forward pass, which looks up V_{k+1} with its own bounds) do not matter, here an interval
    that no landing reaches."""
    pen = (0, 0, 0, 0, 0, 0, 1, 0, 0, 0)
    ctrl, socs, fuel, npen, k_stop = _forward(False, exk=(1, 1, 0), kgk=(0.0, 0.0, 1.0), pen=pen)
    assert ctrl.tolist() == [1, 0, 1] and npen == 0 and k_stop == 3 and fuel == pytest.approx(0.8, abs=1e-12)
    ctrl, socs, fuel, npen, k_stop = _forward(False, ball0=[0.35, 0.4, np.inf, np.inf])
    assert ctrl.tolist() == [1, 0, 0] and k_stop == 3 and fuel == pytest.approx(0.35, abs=1e-12)


@pytest.mark.parametrize("nblk", [1, 2])
def test_backward_step_exclude_mode_interval_ends_inside_cells_of_a_fine_grid(k, nblk):
    """Exclude mode on the SoC nodes 0.200, 0.202, ..., 0.220 (``soc_next = soc - 1e-5 P``, powers
    within +-1000 W everywhere) with the next interval [0.2045, 0.2171], both ends inside a cell
    (V(s) = 50 (s - 0.21)^2 + 0.01 on the nodes inside it and at its ends, +inf on the nodes
    outside).  One control, 0.2 kg at -500 W, lands 0.005 (2.5 grid steps) higher: the nodes 0.200
    and 0.212 land in the cells cut by the interval's ends (0.205 and 0.217), where the cost-to-go
    interpolates between the end and the nearest node inside (by hand: np.interp over those
    points); the nodes from 0.214 up land above it.  The step's interval is the preimage
    [0.1995, 0.2121] cut to the grid."""
    grid = 0.2 + 0.002 * np.arange(11)
    bt = grid[None, :] - 1e-5 * P_NODES[:, None]
    lo, hi = 0.2045, 0.2171
    vf = lambda s: 50.0 * (s - 0.21) ** 2 + 0.01  # noqa: E731
    inside = (grid >= lo) & (grid <= hi)
    vnext = np.where(inside, vf(grid), np.inf)[None, :]
    bnext = np.array([[lo, hi, vf(lo), vf(hi)]])
    vout = np.full((1, 11), np.inf)
    bout = np.zeros((1, 4))
    K._backward_step(vnext, bnext, vout, bout, np.array([0]), np.array([0.2]), np.array([-500.0]), np.array([0.0]),
                     np.array([0]), bt, P0, INV_DP, np.full(11, -1000.0), np.full(11, 1000.0), 0.2, 500.0, 0.0,
                     True, nblk, False)
    xs = np.concatenate([[lo], grid[inside], [hi]])
    sn = grid + 0.005
    want = np.where(sn <= hi, 0.2 + np.interp(sn, xs, vf(xs)), np.inf)
    assert np.isfinite(want[:7]).all() and np.isinf(want[7:]).all()
    np.testing.assert_allclose(vout[0], want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(bout[0], [0.2, hi - 0.005, want[0], 0.2 + vf(hi)], rtol=0, atol=1e-9)


def test_lookup_v_next_to_interval_ends_at_a_node_or_of_infinite_cost(k):
    """The cost-to-go lookup where the interval's end is a grid node (as an end cut to the
    feasible nodes is: ``s0 + i / inv_hs``) and a landing within BOUND_TOL below it: the end's
    value, not 0/0.  And next to an end whose cost-to-go is +inf (nothing reaches it): +inf, not
    NaN, inside the interval as outside it."""
    inf = np.inf
    lo = S0 + 1 / INV_HS
    vrow = np.array([inf, 2.0, 1.5])
    assert k._lookup_v(vrow, np.array([lo, 0.4, 2.0, 1.5]), lo - 5e-10, S0, INV_HS, NS) == 2.0
    assert k._lookup_v(vrow, np.array([lo, 0.4, 2.0, 1.5]), 0.35, S0, INV_HS, NS) == pytest.approx(1.75, abs=1e-12)
    for sn in (0.25, 0.27, 0.3 - 5e-10):
        assert k._lookup_v(vrow, np.array([0.25, 0.4, inf, 1.5]), sn, S0, INV_HS, NS) == inf, sn
    assert k._lookup_v(np.array([3.0, 2.0, inf]), np.array([0.2, 0.35, 3.0, inf]), 0.33, S0, INV_HS, NS) == inf


def test_backward_step_exclude_mode_interval_from_the_usable_columns_only(k):
    """The step's interval (exclude mode) is the hull of the usable columns' preimages only: the
    case of the interval-cut test (next interval [0.25, 0.4], 1.0 kg at 500 W: [0.255, 0.4]) with a
    column of fuel +inf at -400 W (whose preimage, [0.246, 0.396], reaches lower) and a dearer
    copy of the 500 W column, or with a column first whose power (-950 W) no node allows."""
    inf = np.inf
    vnext = np.array([[inf, 2.0, 1.5]])
    bnext = np.array([[0.25, 0.4, 2.5, 1.5]])
    want_v, want_b = [inf, 1.0 + 2.05, 1.0 + 1.525], [0.255, 0.4, 1.0 + 2.5, 1.0 + 1.525]
    for fuel, pb in (([1.0, inf, 2.0], [500.0, -400.0, 500.0]), ([0.1, 1.0], [-950.0, 500.0])):
        n = len(fuel)
        v, b = _step(vnext, bnext, [0], fuel, pb, [0] * n, [0] * n, 0.0, True)
        np.testing.assert_allclose(v[0], want_v, rtol=0, atol=1e-12)
        np.testing.assert_allclose(b[0], want_b, rtol=0, atol=1e-12)


def test_kernels_build_serves_exclude_mode_and_the_forward_pass(monkeypatch):
    """:func:`kernels` from an empty cache: the Bellman step in exclude mode (which evaluates the
    interval's ends with ``_step_cost_at``) gives the interval-cut test's known answers, and the
    forward pass the two-step tie test's."""
    for name in _NAMES + ("_backward_step_serial", "prange"):
        f = getattr(K, name, None)
        monkeypatch.setattr(K, name, getattr(f, "py_func", f), raising=False)
    monkeypatch.setattr(K, "_KERNELS", {})
    got = K.kernels()
    vnext = np.array([[np.inf, 2.0, 1.5]])
    bnext = np.array([[0.25, 0.4, 2.5, 1.5]])
    for step in (got["backward_step"], got["backward_step_serial"]):
        vout = np.full((1, 3), np.inf)
        bout = np.zeros((1, 4))
        step(vnext, bnext, vout, bout, np.array([0]), np.array([1.0]), np.array([500.0]), np.array([0], dtype=np.uint8),
             np.array([0]), BT, P0, INV_DP, P_LO, P_HI, S0, INV_HS, 0.0, True, 1, False)
        np.testing.assert_allclose(vout[0], [np.inf, 1.0 + 2.05, 1.0 + 1.525], rtol=0, atol=1e-12)
        np.testing.assert_allclose(bout[0], [0.255, 0.4, 1.0 + 2.5, 1.0 + 1.525], rtol=0, atol=1e-12)
    monkeypatch.setattr(K, "_forward", got["forward"])
    ctrl, socs, fuel, npen, k_stop = _forward_two_steps(3, [1.0] * 4, [0.0] * 4)
    assert ctrl.tolist() == [1, 0] and k_stop == 2 and fuel == pytest.approx(2.0, abs=1e-12)


def test_backward_step_exclude_mode_interval_cut_at_the_last_feasible_node_and_unreachable(k):
    """On the nodes 0, 0.1, ..., 1 with V = 1.0 on the whole grid, one control at 500 W (lands
    0.005 lower) allowed up to 400 W at the nodes 0.9 and 1.0: the preimage [0.005, 1.005] is cut
    to the last feasible node, [0.005, 0.8].  A power no node allows: an empty interval with
    +inf end values."""
    grid = np.linspace(0.0, 1.0, 11)
    bt = grid[None, :] - 1e-5 * P_NODES[:, None]
    p_hi = np.where(grid > 0.85, 400.0, 1000.0)
    for pb, want in ((500.0, [0.005, 0.8, 1.2, 1.2]), (1500.0, [np.inf, -np.inf, np.inf, np.inf])):
        vout = np.full((1, 11), np.inf)
        bout = np.zeros((1, 4))
        K._backward_step(np.ones((1, 11)), np.array([[0.0, 1.0, 1.0, 1.0]]), vout, bout, np.array([0]),
                         np.array([0.2]), np.array([pb]), np.array([0.0]), np.array([0]), bt, P0, INV_DP,
                         np.full(11, -1000.0), p_hi, 0.0, 10.0, 0.0, True, 1, False)
        np.testing.assert_array_equal(np.isinf(vout[0]), ~((grid > 0.0) & (grid < 0.85)) if pb < 1000 else True)
        np.testing.assert_allclose(bout[0], want, rtol=0, atol=1e-9)
