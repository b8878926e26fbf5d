"""Reading YAML input files with one-line errors."""
from __future__ import annotations

import re
from pathlib import Path

import yaml

from .errors import InputError


class ProjectLoader(yaml.SafeLoader):
    """PyYAML's safe loader, which also reads ``1e-6`` as a float.

    PyYAML follows YAML 1.1, where a float needs a dot (``1.0e-6``); ``1e-6`` would be the string
    ``"1e-6"`` and, passed on as an IPOPT tolerance, a type error deep inside the solver.
    """


ProjectLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float", re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"))


def load_yaml_text(text: str):
    """Parse YAML text with :class:`ProjectLoader` (raises ``yaml.YAMLError``)."""
    return yaml.load(text, Loader=ProjectLoader)


def read_yaml_mapping(path: str | Path, what: str = "YAML file") -> dict:
    """Parse a YAML file whose top level must be a mapping.

    Raises
    ------
    InputError
        For a missing file, invalid YAML (naming the line) or a non-mapping top level.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file", str(path), f"an existing {what}")
    try:
        data = load_yaml_text(path.read_text(errors="replace"))
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise InputError(path, f"line {mark.line + 1}" if mark else "yaml",
                         str(getattr(exc, "problem", exc)), "valid YAML") from None
    if not isinstance(data, dict):
        raise InputError(path, "<top level>", type(data).__name__, "a mapping of keys")
    return data
