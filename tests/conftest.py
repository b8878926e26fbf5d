"""Shared test helpers."""
from __future__ import annotations

import os

from phev_ocp.cycles import BUILTIN_CYCLES, load_cycle

#: scope of the fixtures that build a model.  Under the mutation check
#: (tests/mutation/run_mutmut.sh sets PHEV_OCP_MUTATION) every test builds its own: mutmut runs a
#: mutant against the tests it saw reach the mutated function, and a model built once per module
#: is seen by the module's first test only.
MODEL_SCOPE = "function" if os.environ.get("PHEV_OCP_MUTATION") else "module"


def builtin_cycle_head(tmp_path_factory, name: str, seconds: int):
    """The first ``seconds`` of a built-in cycle, as a cycle loaded from its own CSV file."""
    lines = BUILTIN_CYCLES[name].read_text().splitlines()
    path = tmp_path_factory.mktemp("cyc") / f"{name}_{seconds}s.csv"
    path.write_text("\n".join(lines[:seconds + 2]) + "\n")
    return load_cycle(path)


def pytest_collection_modifyitems(config, items):
    """With ``PHEV_OCP_FAST_FIRST=1`` (the mutation check, tests/mutation/run_mutmut.sh) the DP
    tests run last, so that a mutant is killed by the fast known-answer tests when they can."""
    import os

    if os.environ.get("PHEV_OCP_FAST_FIRST"):
        items.sort(key=lambda item: item.nodeid.startswith("tests/test_dp.py"))
