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


def _score_module():
    import sys

    sys.path.insert(0, str(ROOT / "tests" / "mutation"))
    try:
        spec = importlib.util.spec_from_file_location("score", ROOT / "tests" / "mutation" / "score.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.pop(0)
    return mod


def test_every_verdict_is_known_and_every_gap_names_its_listed_mutation():
    """tests/mutation/verdicts.csv (the surviving mutants' verdicts of docs/testing.md): one row per
    mutant, a verdict score.py knows, and a gap's note opens with ``[entry]`` of GAP_MUTATIONS."""
    import csv
    import re

    score = _score_module()
    rows = list(csv.DictReader((ROOT / "tests" / "mutation" / "verdicts.csv").open(newline="")))
    names = [r["name"] for r in rows]
    assert len(names) == len(set(names)), "a mutant has two verdicts"
    entries = _lists()
    for r in rows:
        assert "__mutmut_" in r["name"], r
        assert r["verdict"] in score.VERDICTS, r
        assert r["note"].strip(), f"{r['name']}: a verdict needs its reason"
        if r["verdict"] == "gap":
            m = re.match(r"\[([^\]]+)\]", r["note"])
            assert m and m.group(1) in entries, f"{r['name']}: a gap's note opens with [entry] of listed_mutations"


def test_score_counts_a_known_results_list():
    """score.py on a hand-made results list: killed, survivors with and without a verdict, a
    mutant outside the selection, one not checked yet."""
    score = _score_module()
    lines = ["    phev_ocp.results.x_f__mutmut_1: killed", "    phev_ocp.results.x_f__mutmut_2: survived",
             "    phev_ocp.results.x_f__mutmut_3: survived", "    phev_ocp.results.x_f__mutmut_4: timeout",
             "    phev_ocp.results.x_f__mutmut_5: not checked", "    phev_ocp.plots.x_g__mutmut_1: survived",
             "    phev_ocp.models.forward.x_h__mutmut_1: survived"]
    st = score.read_statuses(lines)
    assert sorted(st) == [f"phev_ocp.results.x_f__mutmut_{i}" for i in range(1, 6)]
    res = score.score(st, {"phev_ocp.results.x_f__mutmut_2": ("equivalent", "why"),
                           "phev_ocp.results.x_f__mutmut_4": ("gap", "[x] t")})
    r = res["rows"]["results.py"]
    assert (r["mutants"], r["checked"], r["killed"], r["not killed"], r["equivalent"], r["gap"], r["no verdict"],
            r["not checked"]) == (5, 4, 1, 3, 1, 1, 1, 1)
    assert res["missing"] == ["phev_ocp.results.x_f__mutmut_3"]
    assert "| results.py | 5 | 4 | 1 | 3 | 1 | 0 | 1 | 0 | 1 | 1 | 25.0 % | 66.7 % |" in score.markdown(res)
