"""Shared test helpers."""
from __future__ import annotations

from phev_ocp.cycles import BUILTIN_CYCLES, load_cycle


def builtin_cycle_head(tmp_path_factory, name: str, seconds: int):
    """The first ``seconds`` of a built-in cycle, as a cycle loaded from its own CSV file."""
    lines = BUILTIN_CYCLES[name].read_text().splitlines()
    path = tmp_path_factory.mktemp("cyc") / f"{name}_{seconds}s.csv"
    path.write_text("\n".join(lines[:seconds + 2]) + "\n")
    return load_cycle(path)
