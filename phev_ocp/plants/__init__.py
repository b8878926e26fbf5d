"""Plants: what a controller's decisions are applied to, and the record of what happened.

:mod:`.base` holds the :class:`~.base.Plant` protocol and its log; :mod:`.backward` the backward
plant that steps a planning model (BWD or EXT-BWD); :mod:`.forward` the forward-looking dynamic
model with its low-level controller and driver (FWD).

``--model NAME`` names a plant: :data:`PLANT_NAMES`, built by :func:`make_plant`.  A backward
plant is its own planning model; the forward plant is not one, so the controller plans on the
model of its own kind (:func:`planning_model_kind`).
"""
from __future__ import annotations

#: The plants ``--model`` can name.
PLANT_NAMES = ("bwd", "ext-bwd", "fwd")
FORWARD = "fwd"


def check_plant_name(name: str, source: str = "--model") -> str:
    """``name`` if it names a plant; otherwise an InputError listing them."""
    from ..errors import InputError

    if name not in PLANT_NAMES:
        raise InputError(source, "model", name, "one of " + ", ".join(PLANT_NAMES))
    return name


def planning_model_kind(plant: str, controller_cls=None) -> str:
    """The backward model a run's controller plans on: the plant's own for a backward plant,
    the controller's ``model_kind`` (default EXT-BWD) for the forward plant."""
    check_plant_name(plant)
    if plant != FORWARD:
        return plant
    return getattr(controller_cls, "model_kind", None) or "ext-bwd"


def make_plant(plant: str, model, inputs, p, cycle, codegen: bool = True):
    """The plant ``plant`` of a run whose planning model is ``model`` (with its ``inputs`` and
    run-time ``p``) on ``cycle`` (a name, a path or a :class:`~phev_ocp.cycles.Cycle`);
    ``codegen``: the forward model's interval compiled to C (else CasADi's VM)."""
    check_plant_name(plant)
    if plant != FORWARD:
        from .backward import BackwardPlant

        return BackwardPlant(model, inputs, p)
    from ..cycles import Cycle, load_cycle
    from ..models.forward import build_forward
    from .forward import ForwardPlant

    cyc = cycle if isinstance(cycle, Cycle) else load_cycle(cycle, dt_s=model.dt_s)
    fm = model.memo(("forward_model",), lambda: build_forward(model.params))
    names = [e[0] for e in model.signature.p]
    aux = float(p[names.index("aux_power_w")]) if p is not None and "aux_power_w" in names else None
    return ForwardPlant(fm, inputs, cyc, aux_power_w=aux, codegen=codegen)


def finish_run(plant, result):
    """What a plant adds to the Result of a run on it, right after the run: for the forward plant
    the RMS speed error, the integrator's statistics, the energy balance, a ``failed`` status
    when its integration failed, and the 20 ms trace (``result.extra_csv["trace.csv"]``, which
    ``Result.write`` puts into the run's folder)."""
    from .forward import ForwardPlant, forward_finish

    if isinstance(plant, ForwardPlant):
        return forward_finish(plant, result)
    return result
