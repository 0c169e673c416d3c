"""Data flows one way: no import circle in src/skyloc, and no module importing one of a later layer.

The graph is read from the source with `ast` (nothing is imported or run), counting every import: at the top,
inside functions and under TYPE_CHECKING.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

# Earlier layers never import later ones; a module may import its own layer as long as no circle forms.
# A module is placed by its longest matching prefix (a package places everything in it).
LAYERS: list[tuple[str, ...]] = [
    ("skyloc", "skyloc.errors", "skyloc.config", "skyloc.flight", "skyloc.hint", "skyloc.strict_json",
     "skyloc.cluster"),  # plain values; the optional Ray cluster
    ("skyloc.io", "skyloc.mapversion", "skyloc.mapstore", "skyloc.sim"),  # frames in, the map on disk, simulation
    ("skyloc.descriptor", "skyloc.backbones", "skyloc.describe", "skyloc.heading"),  # a frame → its description
    ("skyloc.submap", "skyloc.registration"),  # frames → sub-maps, registration
    ("skyloc.estimators", "skyloc.search"),  # the registries: per-sub-map models, sub-map search
    ("skyloc.configure", "skyloc.confidence", "skyloc.learnt", "skyloc.learner",
     "skyloc.sim.priorplan", "skyloc.sim.prior"),  # checked configs; learning; prior maps
    ("skyloc.tiles", "skyloc.held", "skyloc.fallback", "skyloc.localiser"),  # a map (or the part of it about the aircraft) → positions
    ("skyloc.evaluate", "skyloc.bench", "skyloc.live", "skyloc.demo"),  # what uses positions
    ("skyloc.commands", "skyloc.cli"),  # what each command does; the command line over them
]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Module → the skyloc modules it imports (`from a import b` counts a, and a.b when that is a module)."""
    files = {module_name(p): p for p in (SRC / "skyloc").rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        found: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = package[:len(package) - node.level + 1] if node.level else []
                module = ".".join(base + ([node.module] if node.module else []))
                found |= {module} | {f"{module}.{a.name}" for a in node.names}
        graph[name] = {m for m in found if m in files and m != name}
    return graph


def layer(module: str) -> int:
    best, where = -1, None
    for i, names in enumerate(LAYERS):
        for prefix in names:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, where = len(prefix), i
    assert where is not None, f"{module} is in no layer: add it to LAYERS in {Path(__file__).name}"
    return where


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_the_graph_sees_real_imports():
    graph = import_graph()
    assert "skyloc.config" in graph["skyloc.localiser"] or "skyloc.configure" in graph["skyloc.localiser"]
    assert "skyloc.io.frames" in graph["skyloc.io.rosbag"] and "skyloc.localiser" in graph["skyloc.commands"]


def test_no_import_circle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import circle: " + " → ".join(cycle)


def test_no_import_runs_back_up_the_pipeline():
    back = [f"{a} (layer {layer(a)}) imports {b} (layer {layer(b)})"
            for a, deps in sorted(import_graph().items()) for b in sorted(deps) if layer(b) > layer(a)]
    assert not back, "imports against the flow:\n" + "\n".join(back)


def test_the_checks_catch_a_circle_and_a_back_edge():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
    assert layer("skyloc.search.sequence") < layer("skyloc.localiser") < layer("skyloc.live.fly")
