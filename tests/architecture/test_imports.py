"""The import graph points one way (README, Layout): common ← gallery ← service ← clients, evaluation, bench.

Every import counts, at module level, inside functions and under ``TYPE_CHECKING``: a type-only import
still makes a reader (and mypy) load the other module first, so a circle through one is still a
circle in the build order. Imports are read from the source (``ast``), so nothing is executed.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
#: The layers, bottom first; a package may import its own layer and those below it, never above.
LAYERS = (("common",), ("gallery",), ("service",), ("clients", "evaluation", "bench"))
#: Where clients/ may load the service's code: the CLI's commands that run it in this process
#: (serve, make a key, calibrate, re-embed or augment a stopped gallery, evaluate in-process).
CLI_IN_PROCESS = frozenset(
    {"_cmd_serve", "_cmd_new_key", "_cmd_calibrate", "_cmd_reembed", "_cmd_augment", "_cmd_eval"}
)


#: What clients/ may use of the evaluation outside those commands: the datasets and the virtual robot
#: over them (the robot example drives it over HTTP); neither runs the service's code.
CLIENT_SIDE_EVALUATION = frozenset({"evaluation", "evaluation.datasets", "evaluation.simulator"})


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _sources(*packages: str) -> Iterator[Path]:
    for package in packages:
        yield from sorted((ROOT / package).rglob("*.py"))


def _imports(path: Path) -> Iterator[tuple[str, ast.AST, str | None]]:
    """(imported module, node, enclosing function) of every import in ``path``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    module = _module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]

    def visit(node: ast.AST, function: str | None) -> Iterator[tuple[str, ast.AST, str | None]]:
        for child in ast.iter_child_nodes(node):
            inner = child.name if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef) else function
            if isinstance(child, ast.Import):
                for alias in child.names:
                    yield alias.name, child, function
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    anchor = package.split(".")[: len(package.split(".")) - (child.level - 1)]
                    base = ".".join([*anchor, *([base] if base else [])])
                yield base, child, function
                # ``from pkg import sub`` imports the submodule pkg.sub when there is one.
                for alias in child.names:
                    yield f"{base}.{alias.name}", child, function
            yield from visit(child, inner)

    yield from visit(tree, None)


def _known_modules(*packages: str) -> set[str]:
    return {_module_name(path) for path in _sources(*packages)}


def _graph(*packages: str) -> dict[str, set[str]]:
    known = _known_modules(*packages)
    graph: dict[str, set[str]] = {}
    for path in _sources(*packages):
        name = _module_name(path)
        graph[name] = {target for target, _, _ in _imports(path) if target in known and target != name}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def connect(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in sorted(graph.get(node, ())):
            if target not in index:
                connect(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            connect(node)
    return found


def test_no_import_circle_in_the_service_the_gallery_or_common() -> None:
    assert _cycles(_graph("common", "gallery", "service")) == []


def test_the_cycle_finder_finds_a_circle() -> None:
    # A check that never fails proves nothing: the same finder on a known circle and a known chain.
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


@pytest.mark.parametrize("layer", range(len(LAYERS)), ids=["/".join(names) for names in LAYERS])
def test_each_layer_imports_only_its_own_and_lower_layers(layer: int) -> None:
    above = {package for names in LAYERS[layer + 1 :] for package in names}
    wrong = [
        f"{path.relative_to(ROOT)}:{node.lineno} imports {target}"
        for path in _sources(*LAYERS[layer])
        for target, node, _ in _imports(path)
        if target.split(".")[0] in above
    ]
    assert wrong == []


def test_clients_reach_the_service_only_through_its_http_api() -> None:
    # The SDK, the robot example and the load test talk HTTP; only the CLI's in-process commands load the
    # service (or the evaluation, which runs the service's code in this process).
    wrong = [
        f"{path.relative_to(ROOT)}:{node.lineno} ({function or 'module'}) imports {target}"
        for path in _sources("clients")
        for target, node, function in _imports(path)
        if target.split(".")[0] in ("service", "gallery")
        or (
            target.split(".")[0] == "evaluation"
            and ".".join(target.split(".")[:2]) not in CLIENT_SIDE_EVALUATION
        )
        if not (path.name == "cli.py" and path.parent.name == "clients" and function in CLI_IN_PROCESS)
    ]
    assert wrong == []


def test_importing_the_clients_loads_nothing_of_the_service() -> None:
    # What the source says, checked by running it: imports pulled in by the evaluation's datasets and
    # virtual robot (which the robot example uses) would not show in the lines above.
    code = (
        "import sys, clients.cli, clients.sdk, clients.loadtest, clients.robot_example;"
        "clients.cli.build_parser();"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('service', 'gallery')))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
