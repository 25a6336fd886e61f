"""The house plan (docs/architecture.md), checked on the source: every import goes down a floor or
stays in its room, no modules import each other round a loop, no private names across modules."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "fleetmerge"

FLOORS = {
    "symmetry": 0,
    "threads": 0,
    "merge": 1,
    "policies": 1,
    "comm": 1,
    "data": 2,
    "envs": 3,
    "fleet": 4,
    "fleet.rl": 4.5,
    "benchmarks": 5,
    "eval": 6,
    "runs": 7,
    "flower": 8,
    "cli": 9,
    "__init__": -1,  # the package root holds only the version: every floor may read it
}


def _module(path: Path) -> str:
    return ".".join(path.relative_to(SRC).with_suffix("").parts).removesuffix(".__init__")


def _room(module: str) -> str:
    return "fleet.rl" if module.startswith("fleet.rl") else module.split(".")[0] or "__init__"


def _imports(path: Path) -> list[tuple[str, list[str]]]:
    """``(module, names)`` of every ``fleetmerge`` import in ``path``, anywhere in the file."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("fleetmerge"):
            out.append((node.module.removeprefix("fleetmerge").lstrip("."), [a.name for a in node.names]))
        elif isinstance(node, ast.Import):
            out += [
                (a.name.removeprefix("fleetmerge").lstrip("."), [])
                for a in node.names
                if a.name.startswith("fleetmerge")
            ]
    return out


MODULES = {_module(p): p for p in SRC.rglob("*.py")}


def _resolve(name: str) -> str | None:
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def test_every_package_has_a_floor() -> None:
    rooms = {_room(m) for m in MODULES}
    assert rooms <= set(FLOORS), f"packages without a floor in docs/architecture.md: {rooms - set(FLOORS)}"


def test_no_import_goes_up_a_floor() -> None:
    upward = [
        f"{m} imports fleetmerge.{target}"
        for m, path in MODULES.items()
        for target, _ in _imports(path)
        if FLOORS[_room(target)] > FLOORS[_room(m)]
    ]
    assert not upward, "imports from a lower floor to a higher one:\n" + "\n".join(sorted(upward))


def test_no_private_name_is_imported_across_modules() -> None:
    private = [
        f"{m} imports {name} from fleetmerge.{target}"
        for m, path in MODULES.items()
        for target, names in _imports(path)
        for name in names
        if name.startswith("_") and not name.startswith("__") and _resolve(target) != m
    ]
    assert not private, "\n".join(private)


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for m, path in MODULES.items():
        for target, names in _imports(path):
            for name in [target, *(f"{target}.{n}" for n in names)]:
                r = _resolve(name)
                if r is not None and r != m and MODULES[r].name != "__init__.py":
                    graph[m].add(r)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iteratively)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on.add(root)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                component = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    component.append(w)
                    if w == v:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def test_no_modules_import_each_other() -> None:
    cycles = _cycles(_graph())
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_the_cycle_finder_finds_a_cycle() -> None:
    """The check above can fail: a loop of three and a pair are found, a chain is not."""
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"e"}, "e": {"d"}, "f": {"a"}}
    assert sorted(_cycles(graph)) == [["a", "b", "c"], ["d", "e"]]


@pytest.mark.parametrize("module", ["fleet.phases", "runs.run", "cli.main"])
def test_the_modules_named_in_the_plan_exist(module: str) -> None:
    assert module in MODULES
