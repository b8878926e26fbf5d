"""docs/problems.md documents every key of a problem file, and no other."""
import re
from pathlib import Path

from phev_ocp.problem import PROBLEM_KEYS, REQUIRED

DOC = Path(__file__).resolve().parent.parent / "docs" / "problems.md"


def _rows():
    rows = {}
    for line in DOC.read_text().splitlines():
        m = re.match(r"\|\s*`([a-z_]+)`\s*\|\s*(yes|no)\s*\|", line)
        if m:
            rows[m.group(1)] = m.group(2) == "yes"
    return rows


def test_the_doc_and_problem_keys_name_the_same_keys():
    rows = _rows()
    assert set(rows) == set(PROBLEM_KEYS)


def test_the_doc_marks_exactly_the_required_keys():
    rows = _rows()
    assert {k for k, req in rows.items() if req} == set(REQUIRED)
