"""Preview sources: what a controller is told about the coming external inputs.

A preview source is a callable ``source(inputs, k, horizon) -> Preview`` that
:func:`phev_ocp.closed_loop.simulate` calls at every step instead of the perfect
:meth:`Preview.of <phev_ocp.controllers.base.Preview.of>` when the controller has a
``preview_source`` attribute.  Column 0 (the current step) is always the true ``v_k``: the demand
the plant serves now is measured; columns ``1 .. H-1`` are the prediction.

Kinds (:func:`preview_source`):

``perfect``
    The cycle's own inputs (the default).
``constant``
    The current speed held: zero acceleration, the road load at the current mean speed.
``noisy``
    The true speed trace scaled by ``1 + e_i``, ``e`` a random walk over the look-ahead ``i``
    (``e_i = amplitude * sum_{l<=i} z_l / sqrt(H)``, ``z`` standard normal, a new draw every step
    from ``seed``): the prediction error grows with the distance ahead, its size at the end of the
    horizon is ``amplitude`` (one standard deviation).
``trace``
    A user-given predicted speed trace (a cycle file with the same time step), read at the
    previewed steps.

Every predicted column is the model's road load (``Components.road_load``) at the predicted speed
and acceleration, with the cycle's grade and rotating-mass term; nothing is saturated (a predicted
demand the powertrain cannot meet costs the horizon its penalty, not the plant).
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from .base import Preview

KINDS = ("perfect", "constant", "noisy", "trace")


class PerfectPreview:
    """The cycle's own inputs."""

    kind = "perfect"

    def __call__(self, inputs, k: int, horizon: int) -> Preview:
        return Preview.of(inputs, k, horizon)


class _RoadLoadPreview:
    """A source that predicts speeds and accelerations and asks the model's road load for v."""

    def __init__(self, model):
        self.model = model
        self.rw = float(model.params.vehicle.wheel_radius_m)
        self._maps: dict[int, object] = {}

    def _road(self, n: int):
        f = self._maps.get(n)
        if f is None:
            f = self._maps[n] = self.model.components.road_load.map(n)
        return f

    def _columns(self, inputs, idx: np.ndarray, speed: np.ndarray, accel: np.ndarray,
                 omega_before: float) -> np.ndarray:
        """v of the steps ``idx`` at mean speeds ``speed`` and accelerations ``accel``."""
        tau = np.asarray(self._road(idx.size)(speed, accel, inputs.grade_rad[idx], inputs.m_add_kg[idx])).ravel()
        omega = speed / self.rw
        return np.vstack([tau, omega, np.concatenate([[omega_before], omega[:-1]])])

    def __call__(self, inputs, k: int, horizon: int) -> Preview:
        pv = Preview.of(inputs, k, horizon)
        if horizon < 2:
            return pv
        idx = np.minimum(np.arange(k + 1, k + horizon), inputs.n_steps - 1)
        speed, accel = self.predict(inputs, k, idx)
        v = pv.v.copy()
        v[:, 1:] = self._columns(inputs, idx, speed, accel, float(pv.v[1, 0]))
        return Preview(k=pv.k, time_s=pv.time_s, v=v)


class ConstantSpeedPreview(_RoadLoadPreview):
    """The current mean speed held over the horizon."""

    kind = "constant"

    def predict(self, inputs, k, idx):
        return np.full(idx.size, float(inputs.speed_mps[k])), np.zeros(idx.size)


class NoisyPreview(_RoadLoadPreview):
    """The true speed trace with a multiplicative error growing along the look-ahead (module doc)."""

    kind = "noisy"

    def __init__(self, model, amplitude: float = 0.1, seed: int = 0):
        super().__init__(model)
        self.amplitude, self.seed = float(amplitude), int(seed)
        self.rng = np.random.default_rng(self.seed)

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def predict(self, inputs, k, idx):
        e = self.amplitude * np.cumsum(self.rng.standard_normal(idx.size)) / np.sqrt(idx.size)
        scale = np.maximum(1.0 + e, 0.0)
        return inputs.speed_mps[idx] * scale, inputs.accel_mps2[idx] * scale


class TracePreview(_RoadLoadPreview):
    """A user-given predicted speed trace (:class:`phev_ocp.cycles.Cycle` at the model's step)."""

    kind = "trace"

    def __init__(self, model, cycle):
        super().__init__(model)
        s = np.asarray(cycle.speed_mps, float)
        if abs(float(cycle.dt_s) - float(model.dt_s)) > 1e-9 or s.size < 2:
            raise InputError(getattr(cycle, "source", None) or cycle.name, "time step", cycle.dt_s,
                             f"a predicted trace with the model's time step {model.dt_s:g} s and >= 2 samples")
        self.cycle = cycle
        self._mean = 0.5 * (s[:-1] + s[1:])
        self._accel = np.diff(s) / float(model.dt_s)

    def predict(self, inputs, k, idx):
        j = np.minimum(idx, self._mean.size - 1)
        return self._mean[j], self._accel[j]


def preview_source(kind: str, model, *, amplitude: float = 0.1, seed: int = 0, trace: str | None = None,
                   source: str = "preview"):
    """The preview source of ``kind`` (one of ``KINDS``) for ``model``.

    Raises
    ------
    InputError
        Unknown kind, a missing or unreadable trace.
    """
    if kind == "perfect":
        return PerfectPreview()
    if kind == "constant":
        return ConstantSpeedPreview(model)
    if kind == "noisy":
        return NoisyPreview(model, amplitude, seed)
    if kind == "trace":
        if not trace:
            raise InputError(source, "preview_trace", trace, "a predicted speed trace: a built-in cycle name or a CSV path")
        from ..cycles import load_cycle

        return TracePreview(model, load_cycle(trace, dt_s=model.dt_s))
    raise InputError(source, "preview", kind, "one of " + ", ".join(KINDS))
