"""The A-ECMS PI adaptation (controllers/adaptation.py) on hand-made SoC errors, and in a controller."""
from __future__ import annotations

import numpy as np
import pytest

from phev_ocp.controllers.adaptation import PiAdaptation, PiGains
from phev_ocp.controllers.base import Preview, State
from phev_ocp.controllers.ecms import RbEcmsExt
from phev_ocp.errors import InputError

G = PiGains(ti_s=100.0, k_s=10.0, s_min=0.5, s_max=2.0, integral_limit=0.05)


def test_pi_signal_is_error_plus_integral_over_ti():
    a = PiAdaptation(G)
    u, s = a.update(0.01, 1.0)  # returns the signal before integrating
    assert (u, s) == pytest.approx((0.01, 1.1))
    u, s = a.update(0.01, 1.0)
    assert u == pytest.approx(0.01 + 0.01 / 100.0) and s == pytest.approx(1 + 10 * u)


def test_anti_windup_holds_the_integral_at_the_limit_and_releases_at_once():
    """A long positive error drives s to s_max; the integrator then stops (conditional
    integration), so when the error reverses s leaves the limit in the first step.  A plain
    integrator would have wound up to 0.05 * 1000 = 50 SoC s and held s_max for hundreds of steps."""
    a = PiAdaptation(G)
    for _ in range(1000):
        a.update(0.05, 1.0)
    held = a.integral
    # s = 1 + 10 (0.05 + I/100) reaches 2 at I = 5: the integral stops there
    assert held == pytest.approx(5.0, abs=0.05 + 1e-9)
    u, s = a.update(-0.02, 1.0)
    assert s < G.s_max


def test_the_integral_share_is_bounded():
    """Without a saturating multiplier (k_s = 0) the integral's share of u stops at
    integral_limit."""
    a = PiAdaptation(PiGains(ti_s=100.0, k_s=0.0, s_min=0.5, s_max=2.0, integral_limit=0.05))
    for _ in range(10000):
        a.update(0.05, 1.0)
    assert a.integral / 100.0 == pytest.approx(0.05)
    assert a.signal(0.0) == pytest.approx(0.05)


def test_controller_adapts_and_reset_clears_it():
    c = RbEcmsExt(options={"adaptation": "pi", "anticipation_steps": 0})
    v = np.array([[800.0], [10.0 / 0.481], [10.0 / 0.481]])
    for k in range(5):
        a = c.step(State(0.28, 0, 4), Preview(k=k, time_s=float(k), v=v))
    assert c.adaptation.integral == pytest.approx(5 * 0.02)
    assert a.info["a_ek_multiplier"] == pytest.approx(1 + 10 * (0.02 + 4 * 0.02 / 150.0))
    c.reset(State(0.30))
    assert c.adaptation.integral == 0.0


def test_bad_adaptation_options_are_named():
    with pytest.raises(InputError, match="adaptation"):
        RbEcmsExt(options={"adaptation": "pid"})
    with pytest.raises(InputError, match="adapt_s_min"):
        RbEcmsExt(options={"adaptation": "pi", "adapt_s_min": 1.5})
