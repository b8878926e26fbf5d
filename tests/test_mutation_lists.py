"""The mutations of ``tests/mutation/listed_mutations.py`` still apply to the code.

Each entry replaces a piece of source text that must occur exactly once; when the code moves on,
an entry whose text no longer exists would be reported as not applicable only when someone runs
the (slow) script.  This check runs in CI and fails at once instead.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _lists():
    spec = importlib.util.spec_from_file_location("listed_mutations", ROOT / "tests" / "mutation" / "listed_mutations.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return {**mod.MUTATIONS, **mod.GAP_MUTATIONS}


@pytest.mark.parametrize("name", sorted(_lists()))
def test_each_mutation_applies_to_exactly_one_place_and_names_existing_tests(name):
    path, original, mutated, tests = _lists()[name]
    text = (ROOT / path).read_text()
    assert text.count(original) == 1, f"{name}: {original!r} occurs {text.count(original)} times in {path}"
    assert mutated != original
    for node in tests:
        file, _, func = node.partition("::")
        assert (ROOT / file).is_file(), f"{name}: no test file {file}"
        if func:
            assert f"def {func.split('[')[0]}(" in (ROOT / file).read_text(), f"{name}: no test {node}"
