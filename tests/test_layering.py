"""The package's import graph: no new import cycle between its modules, and no new private name
imported from another module (issue 16's rules, which hold for every change).

The graph is read from the source (``ast``: every ``import``/``from … import`` of an ``opere_rl``
module, at any depth of the file, ``TYPE_CHECKING`` blocks included). Tolerated exceptions would be
listed below (none are): the test fails on any other, and on a listed one that has gone.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "opere_rl"

#: Strongly connected components of the graph of modules (files) and of folders that are tolerated: none.
KNOWN_MODULE_CYCLES: set[frozenset[str]] = set()
KNOWN_FOLDER_CYCLES: set[frozenset[str]] = set()
#: (importer, module, name) of private names imported across modules that are tolerated: none.
KNOWN_PRIVATE_IMPORTS: set[tuple[str, str, str]] = set()


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path) -> list[tuple[str, str | None]]:
    """(module, imported name or None) of every opere_rl import in ``path``, relative imports resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = module_name(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, None) for alias in node.names if alias.name.split(".")[0] == "opere_rl"]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
            if base.split(".")[0] == "opere_rl":
                found += [(base, alias.name) for alias in node.names]
    return found


def graph() -> tuple[dict[str, set[str]], set[tuple[str, str, str]]]:
    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    edges: dict[str, set[str]] = {m: set() for m in modules}
    private = set()
    for importer, path in modules.items():
        for module, name in imports_of(path):
            target = f"{module}.{name}" if name and f"{module}.{name}" in modules else module
            if target in modules and target != importer:
                edges[importer].add(target)
            if name and name.startswith("_") and not name.startswith("__") and module != importer:
                private.add((importer, module, name))
    return edges, private


def cycles(edges: dict[str, set[str]]) -> set[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), set()
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                found.add(frozenset(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_planted_cycle_and_nothing_in_a_chain() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == {frozenset("abc")}
    assert cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == set()


def folders(edges: dict[str, set[str]]) -> dict[str, set[str]]:
    """The graph between the package's folders (``opere_rl.io``, ...; a top-level file is its own node)."""
    def folder(module: str) -> str:
        return ".".join(module.split(".")[:2])
    out: dict[str, set[str]] = {folder(m): set() for m in edges}
    for source, targets in edges.items():
        out[folder(source)] |= {folder(t) for t in targets if folder(t) != folder(source)}
    return out


def test_no_new_import_cycle_between_modules_or_folders() -> None:
    edges, _ = graph()
    for found, known, name in ((cycles(edges), KNOWN_MODULE_CYCLES, "KNOWN_MODULE_CYCLES"),
                               (cycles(folders(edges)), KNOWN_FOLDER_CYCLES, "KNOWN_FOLDER_CYCLES")):
        assert found == known, (
            f"new cycles: {[sorted(c) for c in found - known]}; "
            f"cycles gone (remove them from {name}): {[sorted(c) for c in known - found]}"
        )


def test_no_new_private_import_across_modules() -> None:
    _, private = graph()
    assert private == KNOWN_PRIVATE_IMPORTS, (
        f"new private imports: {sorted(private - KNOWN_PRIVATE_IMPORTS)}; "
        f"gone (remove them from KNOWN_PRIVATE_IMPORTS): {sorted(KNOWN_PRIVATE_IMPORTS - private)}"
    )
