"""The package's module structure: no import circle, no x/u position literal outside models/."""
import ast
import re
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "phev_ocp"


def _module_graph() -> dict[str, set[str]]:
    mods = {}
    for f in PKG.rglob("*.py"):
        parts = list(f.relative_to(PKG.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = f
    graph = {m: set() for m in mods}
    for m, f in mods.items():
        is_pkg = f.name == "__init__.py"
        for node in ast.walk(ast.parse(f.read_text())):
            targets = []
            if isinstance(node, ast.ImportFrom):
                base = m.split(".") if is_pkg else m.split(".")[:-1]
                if node.level:
                    base = base[:len(base) - (node.level - 1)]
                    name = ".".join(base + ([node.module] if node.module else []))
                else:
                    name = node.module or ""
                targets = [name] + [f"{name}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            graph[m] |= {t for t in targets if t in mods and t != m}
    return graph


def _cycles(graph):
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_the_package_has_no_import_circle():
    """Imports inside functions count too: a lazy import is still a dependency."""
    assert _cycles(_module_graph()) == []


def test_the_cycle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


# literals that index x or u by position: u[0], x[1], U[2:], X[:, 1], 2 + gear - 1, ...
_POSITION = re.compile(r"(?<![.\w])[xXuU](_?\w{0,6})?\[(:, *)?[0-9]+ *[:\]]|\b2 \+ (g|gear)\w* - 1\b")


def test_no_x_u_position_literal_outside_models():
    hits = []
    for f in PKG.rglob("*.py"):
        if f.relative_to(PKG).parts[0] == "models":
            continue
        for i, line in enumerate(f.read_text().splitlines(), 1):
            code = line.split("#", 1)[0]
            if _POSITION.search(code):
                hits.append(f"{f.relative_to(PKG)}:{i}: {line.strip()}")
    assert hits == []


def test_no_fuel_map_axis_end_or_battery_bound_copy_outside_models():
    """The bounds live in the parameter set and are applied by the model's margins only."""
    pattern = re.compile(r"\b950(\.0)?\b|max_discharge_current_a|max_charge_current_a")
    # params.py declares the parameters; models/ applies them
    hits = [f"{f.relative_to(PKG)}:{i}" for f in PKG.rglob("*.py")
            if f.relative_to(PKG).parts[0] not in ("models", "params.py")
            for i, line in enumerate(f.read_text().splitlines(), 1) if pattern.search(line.split("#", 1)[0])]
    assert hits == []
