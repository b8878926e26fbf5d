"""Adaptive equivalence factor (A-ECMS): a PI on the SoC error with anti-windup.

The paper's RB layer is a proportional SoC controller, ``P_batt* = K_SoC e``, ``e = SoC_R - SoC``,
with a constant equivalence factor ``A_ek``.  Both leave a steady SoC offset: ECMS with ``A_ek``
near the best BSFC prices battery energy low, and a P controller only asks for charge once the
SoC is already below its reference.  The adaptive option (``adaptation: pi``) replaces the
error by a PI signal

    ``u_k = e_k + I_k / T_i``,  ``I_{k+1} = I_k + e_k T_d``

and uses it in both places:

* the RB layer's battery power demand, ``P_batt* = K_SoC u_k``;
* the equivalence factor, ``A_ek,k = A_ek s_k`` with ``s_k = clip(1 + k_s u_k, s_min, s_max)``
  (battery energy dearer when the SoC is below its reference).

Anti-windup: the integral's share is bounded, ``|I / T_i| <= u_I,max``, and the integrator
holds (conditional integration) while ``s`` is at a limit and the error would push it further.
The torque window's weighting ``w(e)`` keeps the plain error.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PiGains:
    """Parameters of the PI adaptation (see module docstring).

    Attributes
    ----------
    ti_s : float
        Integral time ``T_i`` [s].
    k_s : float
        Gain of the equivalence-factor multiplier on ``u`` [1 per unit SoC].
    s_min, s_max : float
        Limits of the multiplier ``s``.
    integral_limit : float
        ``u_I,max``: the largest share of ``u`` the integral may hold [SoC].
    """

    ti_s: float
    k_s: float
    s_min: float
    s_max: float
    integral_limit: float


class PiAdaptation:
    """The PI state of one run: the integral ``I`` [SoC s].  :meth:`reset` clears it."""

    def __init__(self, gains: PiGains):
        self.gains = gains
        self.integral = 0.0

    def reset(self) -> None:
        self.integral = 0.0

    def signal(self, e_soc: float) -> float:
        """``u = e + I / T_i`` at the current integral."""
        return float(e_soc) + self.integral / self.gains.ti_s

    def multiplier(self, u: float) -> float:
        """``s = clip(1 + k_s u, s_min, s_max)``."""
        g = self.gains
        return float(np.clip(1.0 + g.k_s * u, g.s_min, g.s_max))

    def update(self, e_soc: float, dt_s: float) -> tuple[float, float]:
        """Return ``(u, s)`` of this step, then integrate ``e`` over ``dt_s`` with anti-windup."""
        g = self.gains
        u = self.signal(e_soc)
        s = self.multiplier(u)
        pushing_out = (s >= g.s_max and e_soc > 0) or (s <= g.s_min and e_soc < 0)
        if not pushing_out:
            lim = g.integral_limit * g.ti_s
            self.integral = float(np.clip(self.integral + e_soc * dt_s, -lim, lim))
        return u, s
