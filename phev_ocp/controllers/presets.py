"""Controller presets: named sets of controller options in ``solvers/controllers/*.yaml``.

A preset says which strategy it is for and the options it sets::

    strategy: rb-ecms-ext
    options: {a_ek_g_per_kwh: 212.4, k_soc_w: 6.1e5, adaptation: pi, ...}
    calibration: {cycle: hdudds, model: ext-bwd, ...}   # provenance, not read back

``phev-ocp calibrate ecms`` writes them (:mod:`phev_ocp.controllers.calibration`).  The option
``preset`` loads one, ``phev-ocp simulate --set preset=NAME`` or
``build_controller(name, options={"preset": NAME})``; ``NAME`` is a file of ``solvers/controllers/``
(without ``.yaml``) or a path to a YAML file.  Options given beside it override the preset's.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from ..errors import InputError, project_root


def presets_dir() -> Path:
    """``solvers/controllers/``: controller presets beside the solver presets."""
    return project_root() / "solvers" / "controllers"


def preset_path(name: str) -> Path:
    """The file of preset ``name`` (a name in :func:`presets_dir` or a path)."""
    p = Path(name)
    if p.suffix in (".yaml", ".yml") or p.parent != Path("."):
        return p
    return presets_dir() / f"{name}.yaml"


def available() -> list[str]:
    d = presets_dir()
    return sorted(p.stem for p in d.glob("*.yaml")) if d.is_dir() else []


def load_preset(name: str, strategy: str, source: str = "options") -> dict[str, Any]:
    """The options of preset ``name``, checked to be for ``strategy``.

    Raises
    ------
    InputError
        Unknown preset (the message lists the available ones), a preset for another strategy,
        or a file without an ``options`` mapping.
    """
    from ..yamlio import read_yaml_mapping

    path = preset_path(name)
    if not path.is_file():
        raise InputError(source, f"{strategy}.preset", name,
                         "a YAML path or a preset in solvers/controllers/: " + (", ".join(available()) or "(none yet)"))
    data = read_yaml_mapping(path, "controller preset")
    unknown = set(data) - {"strategy", "options", "calibration", "description"}
    if unknown:
        raise InputError(path, sorted(unknown)[0], data[sorted(unknown)[0]],
                         "unknown key; allowed: calibration, description, options, strategy")
    if data.get("strategy") != strategy:
        raise InputError(path, "strategy", data.get("strategy"), f"{strategy} (the strategy it is used with)")
    opts = data.get("options")
    if not isinstance(opts, Mapping):
        raise InputError(path, "options", opts, "a mapping of controller options")
    if "preset" in opts:
        raise InputError(path, "options.preset", opts["preset"], "no nested preset")
    return dict(opts)


def with_preset(strategy: str, options: Mapping[str, Any] | None, source: str = "options") -> dict[str, Any]:
    """``options`` with the options of its ``preset`` (if any) filled in under them."""
    opts = dict(options or {})
    name = opts.get("preset")
    if name is None:
        return opts
    if not isinstance(name, str):
        raise InputError(source, f"{strategy}.preset", name, "a preset name or YAML path")
    return {**load_preset(name, strategy, source), **opts}
