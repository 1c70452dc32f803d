"""The layers of docs/architecture.md, read off the source: flows -> tasks -> lift_core and never back, lift_core free of
Prefect, its ground modules importing no stage, and no import cycle inside lift_core (imports inside functions
included, and the package `__init__` every import runs)."""

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
GROUND = ("lift_core.cameras", "lift_core.config", "lift_core.store", "lift_core.images", "lift_core.checkpoints")


def modules(package: str) -> dict[str, Path]:
    found = {}
    for path in (REPO / package).rglob("*.py"):
        name = ".".join(path.relative_to(REPO).with_suffix("").parts)
        found[name.removesuffix(".__init__")] = path
    return found


def imported(name: str, path: Path) -> set[str]:
    """Every module `path` imports, anywhere in it, as absolute dotted names."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([node.module] if node.module else []))
            out.add(base)
            out |= {f"{base}.{alias.name}" for alias in node.names}
    return out


def graph(package: str) -> dict[str, set[str]]:
    """Module -> the package's modules it runs on import (each imported module and its parent packages)."""
    mods = modules(package)
    edges = {}
    for name, path in mods.items():
        targets = set()
        for target in imported(name, path):
            parts = target.split(".")
            for k in range(1, len(parts) + 1):
                prefix = ".".join(parts[:k])
                if prefix in mods and prefix != name and not name.startswith(prefix + "."):
                    targets.add(prefix)
        edges[name] = targets
    return edges


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    index, low, stack, on_stack, found, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_layers_import_downwards_only():
    for package, forbidden in (("lift_core", ("prefect", "tasks", "flows")), ("tasks", ("flows",))):
        for name, path in modules(package).items():
            bad = sorted(t for t in imported(name, path) if t.split(".")[0] in forbidden)
            assert bad == [], f"{name} imports {bad}"


def test_ground_modules_import_no_stage():
    edges = graph("lift_core")
    for name in GROUND:
        assert sorted(t for t in edges[name] if t != "lift_core") == [], f"{name} imports a stage"


def test_lift_core_has_no_import_cycle():
    assert cycles(graph("lift_core")) == []


def test_the_check_finds_cycles_and_imports_inside_functions(tmp_path):
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == [["a", "b", "c"]]
    source = tmp_path / "flow.py"
    source.write_text("from .pairs import pair_graph\n\ndef f():\n    import prefect\n")
    assert imported("lift_core.matching.flow", source) == {"lift_core.matching.pairs",
                                                           "lift_core.matching.pairs.pair_graph", "prefect"}
