"""The rule-based (RB) layer of RB+ECMS (paper sec. 3.2, Figure 9, Appendix A).

* Proportional SoC controller: ``P_batt* = K_SoC e_SoC``, ``e_SoC = SoC_R - SoC``;
  ``P_batt* > 0`` asks the engine for charging power.  The paper gives ``K_SoC`` and
  ``Delta_SoC`` but not the law.  ``Delta_SoC`` is used as the SoC-error scale of the ECMS
  torque-window weighting ``w(e_SoC)`` (:mod:`.ecms`), not as a saturation: a saturation at
  ``K_SoC Delta_SoC`` = 14.7 kW could never lift ``P_e*`` over ``P_on`` = 80 kW in light driving,
  and the SoC drifted 0.1 below its reference on HDUDDS (checked, docs/ecms.md).  The request
  is limited only by ``max_abs_error`` (default: none).
* Engine power demand ``P_e* = P_d + P_batt*`` with the propulsion demand ``P_d`` including the
  transmission loss of eq. 3; ``P_d`` comes from the model (``tau_is_nm * omega_mg_radps`` of a
  step evaluation), never from a re-coded eq. 3.
* Start/stop with hysteresis: on if ``P_e* > P_on``, off if ``P_e* <= P_off``, otherwise keep
  the previous status.
* Exception: the engine stays (or goes) on whatever ``P_e*`` is when the M/G alone cannot
  deliver ``P_d`` (no engine-off candidate satisfies the model's bounds).

These are plain functions of scalars so tests can check them against hand calculations.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RuleBasedParams:
    """RB parameters (Appendix A defaults come from ``params.control``)."""

    p_on_w: float
    p_off_w: float
    k_soc_w: float
    delta_soc: float

    @classmethod
    def from_params(cls, params) -> "RuleBasedParams":
        c = params.control
        return cls(p_on_w=float(c.p_on_w), p_off_w=float(c.p_off_w), k_soc_w=float(c.k_soc_w),
                   delta_soc=float(c.delta_soc_fraction))


def rb_params(params, options, source: str = "options", name: str = "controller") -> RuleBasedParams:
    """The RB parameters of ``params.control`` with the controller options ``k_soc_w``,
    ``p_on_w``, ``p_off_w`` in their place where set (``P_off < P_on`` checked)."""
    from ..errors import InputError

    rb = RuleBasedParams.from_params(params)
    vals = {k: float(options[k]) if options.get(k) is not None else getattr(rb, k)
            for k in ("p_on_w", "p_off_w", "k_soc_w")}
    if not vals["p_off_w"] < vals["p_on_w"]:
        raise InputError(source, f"{name}.p_off_w", vals["p_off_w"], f"a threshold below P_on = {vals['p_on_w']:g} W")
    return RuleBasedParams(delta_soc=rb.delta_soc, **vals)


def soc_error(soc_reference: float, soc: float) -> float:
    """``e_SoC = SoC_R - SoC`` (positive: the battery is below its reference)."""
    return float(soc_reference) - float(soc)


def battery_power_demand(rb: RuleBasedParams, e_soc: float, max_abs_error: float | None = None) -> float:
    """P-type SoC controller: ``P_batt* = K_SoC * e_SoC`` [W] (``e`` clipped to
    ``+-max_abs_error`` when given)."""
    e = float(e_soc) if max_abs_error is None else float(np.clip(e_soc, -max_abs_error, max_abs_error))
    return rb.k_soc_w * e


def engine_power_demand(p_d_w: float, p_batt_star_w: float) -> float:
    """``P_e* = P_d + P_batt*``."""
    return float(p_d_w) + float(p_batt_star_w)


def engine_request(rb: RuleBasedParams, p_e_star_w: float, engine_on_prev: int,
                   electric_feasible: bool = True) -> int:
    """Engine start/stop logic with hysteresis and the M/G-cannot-deliver exception.

    Parameters
    ----------
    p_e_star_w : float
        Engine power demand ``P_e*``.
    engine_on_prev : int
        Status in the previous step (kept inside the hysteresis band).
    electric_feasible : bool
        False when the M/G alone cannot deliver the demand; forces the engine on.
    """
    if not electric_feasible:
        return 1
    if p_e_star_w > rb.p_on_w:
        return 1
    if p_e_star_w <= rb.p_off_w:
        return 0
    return int(bool(engine_on_prev))


def propulsion_demand(p_d_per_gear_w: np.ndarray, gear_usable: np.ndarray, gear_prev: int) -> float:
    """The propulsion demand ``P_d`` the start/stop logic sees.

    ``P_d`` depends on the gear through the transmission loss; the RB layer has no gear yet, so
    it takes the smallest demand over the gears the M/G can turn at this speed (the most
    efficient gear), or the previous gear's demand when no gear is usable (standstill).
    """
    usable = np.asarray(gear_usable, dtype=bool)
    if usable.any():
        return float(np.min(np.asarray(p_d_per_gear_w)[usable]))
    return float(np.asarray(p_d_per_gear_w)[gear_prev - 1])
