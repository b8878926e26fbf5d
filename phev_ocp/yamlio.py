"""Reading YAML input files with one-line errors."""
from __future__ import annotations

import re
from pathlib import Path

import yaml

from .errors import InputError


class DuplicateKeyError(yaml.YAMLError):
    """A mapping names the same key twice (PyYAML would keep the last one silently)."""

    def __init__(self, key, mark):
        self.problem = f"duplicate key {key!r}"
        self.problem_mark = mark
        super().__init__(self.problem)


class AliasError(yaml.YAMLError):
    """An alias (``*name``): refused, since a few aliases can expand into a huge value."""

    def __init__(self, mark):
        self.problem = "an alias (*name); anchors and aliases are not supported in input files"
        self.problem_mark = mark
        super().__init__(self.problem)


class ProjectLoader(yaml.SafeLoader):
    """PyYAML's safe loader, which also reads ``1e-6`` as a float, refuses duplicate keys and
    refuses aliases.

    PyYAML follows YAML 1.1, where a float needs a dot (``1.0e-6``); ``1e-6`` would be the string
    ``"1e-6"`` and, passed on as an IPOPT tolerance, a type error deep inside the solver.
    """

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            raise AliasError(self.peek_event().start_mark)
        return super().compose_node(parent, index)

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            try:
                dup = key in seen
            except TypeError:  # an unhashable key: PyYAML reports it itself below
                dup = False
            if dup:
                raise DuplicateKeyError(key, key_node.start_mark)
            if not isinstance(key, (list, dict)):
                seen.add(key)
        return super().construct_mapping(node, deep=deep)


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
