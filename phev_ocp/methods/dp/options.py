"""DP options: defaults, one-line help per option, validation (:func:`parse_options`)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ...errors import InputError

#: Every option and its default (a preset names only what it changes).
DEFAULTS: dict[str, Any] = {
    "soc_min": 0.20,
    "soc_max": 0.40,
    "soc_levels": 200,
    "torque_levels": 200,
    "constraints": "exclude",
    "k_g": 1e12,
    "terminal": "penalty",
    "k_f": 1e6,
    "terminal_band": None,
    "terminal_tol": 0.005,
    "p_levels": 2001,
    "codegen": True,
    "threads": 0,
}
#: One line per option: what it is and which values are allowed (shown by a bad value).
OPTION_HELP = {
    "soc_min": "lowest SoC grid node, a fraction in (0, 1)",
    "soc_max": "highest SoC grid node, a fraction in (0, 1), > soc_min",
    "soc_levels": "number of SoC grid nodes, a whole number >= 2",
    "torque_levels": "engine-torque levels per gear, a whole number >= 2",
    "constraints": "exclude (infeasible controls skipped) or penalty (K_g per violated bound, eq. 39)",
    "k_g": "penalty per violated bound, a positive number",
    "terminal": "penalty (K_f (SoC_N - SoC_f)^2, eq. 40) or exact (hard band around SoC_f)",
    "k_f": "terminal SoC weight, a number >= 0",
    "terminal_band": "half-width of the exact terminal band (default: one SoC grid step), a positive number",
    "terminal_tol": "largest |SoC(t_f) - SoC_f| reported as ok, a positive number",
    "p_levels": "battery-power nodes of the battery table, a whole number >= 101",
    "codegen": "true: compile the tabulation Function to C (cached); false: CasADi VM",
    "threads": "threads for the compiled tabulation, 0 = all cores",
}
CONSTRAINT_MODES = ("exclude", "penalty")
TERMINAL_MODES = ("penalty", "exact")


@dataclass(frozen=True)
class DPOptions:
    """Validated DP options (see ``OPTION_HELP``)."""

    soc_min: float = DEFAULTS["soc_min"]
    soc_max: float = DEFAULTS["soc_max"]
    soc_levels: int = DEFAULTS["soc_levels"]
    torque_levels: int = DEFAULTS["torque_levels"]
    constraints: str = DEFAULTS["constraints"]
    k_g: float = DEFAULTS["k_g"]
    terminal: str = DEFAULTS["terminal"]
    k_f: float = DEFAULTS["k_f"]
    terminal_band: float | None = DEFAULTS["terminal_band"]
    terminal_tol: float = DEFAULTS["terminal_tol"]
    p_levels: int = DEFAULTS["p_levels"]
    codegen: bool = DEFAULTS["codegen"]
    threads: int = DEFAULTS["threads"]

    @property
    def soc_grid(self) -> np.ndarray:
        return np.linspace(self.soc_min, self.soc_max, self.soc_levels)

    @property
    def soc_step(self) -> float:
        return (self.soc_max - self.soc_min) / (self.soc_levels - 1)


def _num(src, key, val, allowed, *, integer=False, lo=None, hi=None, lo_open=False, hi_open=False):
    if isinstance(val, str):  # YAML 1.1 reads "1e4" as a string
        try:
            val = float(val)
        except ValueError:
            raise InputError(src, key, val, allowed) from None
    if isinstance(val, bool) or not isinstance(val, (int, float)):
        raise InputError(src, key, val, allowed)
    try:
        f = float(val)
    except OverflowError:  # an int beyond the float range
        raise InputError(src, key, val, allowed) from None
    # finite first: a huge float is "integer" and would become an int numpy cannot test
    if not np.isfinite(f) or (integer and not f.is_integer()):
        raise InputError(src, key, val, allowed)
    v = int(val) if integer else f
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise InputError(src, key, val, allowed)
    if hi is not None and (v >= hi if hi_open else v > hi):
        raise InputError(src, key, val, allowed)
    return v


def parse_options(options: Mapping[str, Any], source: str = "<dp options>") -> DPOptions:
    """Validate a preset's options (``DEFAULTS`` fill the missing ones).

    Parameters
    ----------
    options : mapping
        The preset's options.
    source : str
        Where they came from, for messages.

    Returns
    -------
    DPOptions

    Raises
    ------
    InputError
        An unknown key or a bad value (the message says what is allowed, ``OPTION_HELP``).
    """
    src = str(source)
    for k in options:
        if k not in DEFAULTS:
            raise InputError(src, k, options[k], "unknown dp option; allowed: " + ", ".join(DEFAULTS))
    o = {**DEFAULTS, **dict(options)}
    h = OPTION_HELP
    out = dict(
        soc_min=_num(src, "soc_min", o["soc_min"], h["soc_min"], lo=0, hi=1, lo_open=True, hi_open=True),
        soc_max=_num(src, "soc_max", o["soc_max"], h["soc_max"], lo=0, hi=1, lo_open=True, hi_open=True),
        soc_levels=_num(src, "soc_levels", o["soc_levels"], h["soc_levels"], integer=True, lo=2),
        torque_levels=_num(src, "torque_levels", o["torque_levels"], h["torque_levels"], integer=True, lo=2),
        k_g=_num(src, "k_g", o["k_g"], h["k_g"], lo=0, lo_open=True),
        k_f=_num(src, "k_f", o["k_f"], h["k_f"], lo=0),
        terminal_tol=_num(src, "terminal_tol", o["terminal_tol"], h["terminal_tol"], lo=0, lo_open=True),
        p_levels=_num(src, "p_levels", o["p_levels"], h["p_levels"], integer=True, lo=101),
        threads=_num(src, "threads", o["threads"], h["threads"], integer=True, lo=0),
    )
    if out["soc_max"] <= out["soc_min"]:
        raise InputError(src, "soc_max", o["soc_max"], f"> soc_min = {out['soc_min']} (inverted SoC bounds)")
    for key, modes in (("constraints", CONSTRAINT_MODES), ("terminal", TERMINAL_MODES)):
        if o[key] not in modes:
            raise InputError(src, key, o[key], "one of " + ", ".join(modes))
        out[key] = o[key]
    tb = o["terminal_band"]
    out["terminal_band"] = None if tb is None else _num(src, "terminal_band", tb, h["terminal_band"],
                                                         lo=0, lo_open=True)
    if not isinstance(o["codegen"], bool):
        raise InputError(src, "codegen", o["codegen"], h["codegen"])
    out["codegen"] = o["codegen"]
    return DPOptions(**out)
