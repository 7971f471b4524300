"""The import graph of ``cmba_opt/`` (imports inside functions included) has no circle, and no room
imports a room of a higher layer. The layers, bottom up (DESIGN.md's order; ``dynamics`` holds the
dynamics model and its loader, used by the attacks, so it sits just above ``agents``):

    ground (errors, quiet, device) -> tasks -> nn -> agents -> dynamics -> formulations
    -> solvers, certify -> attacks -> evaluation -> training, experiments -> report -> cli, demo
"""

from __future__ import annotations

import ast
import collections
from pathlib import Path

ROOT = Path(__file__).parents[1] / "cmba_opt"
LAYERS = [("cmba_opt", "errors", "quiet", "device"), ("tasks",), ("nn",), ("agents",), ("dynamics",),
          ("formulations",), ("solvers", "certify"), ("attacks",), ("evaluation",), ("training", "experiments"),
          ("report",), ("cli", "demo")]  # fmt: skip
LAYER = {room: k for k, rooms in enumerate(LAYERS) for room in rooms}


def _modules() -> dict[str, Path]:
    out = {}
    for f in ROOT.rglob("*.py"):
        parts = f.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


def import_graph() -> dict[str, set[str]]:
    """``module -> modules of cmba_opt it imports`` (every ``import`` statement, at any depth)."""
    mods = _modules()
    edges: dict[str, set[str]] = collections.defaultdict(set)
    for name, f in mods.items():
        package = name if f.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                edges[name] |= {a.name for a in node.names if a.name.startswith("cmba_opt")}
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if target.startswith("cmba_opt"):
                    for a in node.names:  # ``from package import module`` imports the module
                        edges[name].add(f"{target}.{a.name}" if f"{target}.{a.name}" in mods else target)
    return edges


def room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def _cycle(edges: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(v: str) -> list[str] | None:
        state[v] = 1
        stack.append(v)
        for w in sorted(edges.get(v, ())):
            if state.get(w) == 1:
                return stack[stack.index(w):] + [w]
            if w not in state and (found := visit(w)):
                return found
        state[v] = 2
        stack.pop()
        return None

    for v in sorted(edges):
        if v not in state and (found := visit(v)):
            return found
    return None


def test_every_room_has_a_layer():
    rooms = {room(m) for m in _modules()}
    assert rooms <= set(LAYER), f"rooms without a layer: {sorted(rooms - set(LAYER))}"


def test_no_module_imports_in_a_circle():
    found = _cycle(import_graph())
    assert found is None, " -> ".join(found)


def test_no_room_imports_a_higher_layer():
    up = sorted({(room(a), room(b), a, b) for a, bs in import_graph().items() for b in bs
                 if LAYER[room(b)] > LAYER[room(a)]})  # fmt: skip
    assert not up, "\n".join(f"{ra} imports {rb}: {a} -> {b}" for ra, rb, a, b in up)
    rooms: dict[str, set[str]] = collections.defaultdict(set)
    for a, bs in import_graph().items():
        rooms[room(a)] |= {room(b) for b in bs if room(b) != room(a)}
    found = _cycle(rooms)
    assert found is None, "rooms in a circle: " + " -> ".join(found)


def test_the_checker_finds_a_circle_and_an_upward_import():
    """The checks can fail: a circle and an arrow up are found in a graph made to have them."""
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None
    assert LAYER[room("cmba_opt.evaluation.evaluator")] > LAYER[room("cmba_opt.agents.team")]
