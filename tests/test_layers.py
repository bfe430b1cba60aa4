"""Package layering: every module under common/ and services/ imports only the layers its
own layer may use (ALLOWED below), parsed with ``ast`` so lazy imports inside functions
count too, and neither the layer table nor the import graph of the modules has a cycle.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

DEPENDS: dict[str, tuple[str, ...]] = {
    "common": (),
    "services.planner": ("common",),
    "services.blocks": ("common",),
    "services.learner": ("common",),
    "services.router": ("common",),
    "services.methods": ("services.planner",),
    "services.replay": ("services.methods",),
    "services.actor": ("services.methods", "services.blocks"),
    "services.report": ("services.actor",),
    "services.evaluation": ("services.actor", "services.learner"),
    "services.inference": ("services.actor",),
    "services.abstraction": ("services.evaluation",),
    "services.local": ("services.evaluation", "services.replay"),
    "services.cluster": ("services.local", "services.inference"),
    "services.bench": ("services.cluster", "services.abstraction"),
    "services.experiment": ("services.bench",),
    "services.cli": ("services.experiment", "services.report", "services.router"),
}
"""Layer (package prefix) -> the layers right below it; it may use those and all they may."""


def _below(layer: str) -> frozenset[str]:
    found: set[str] = set()
    for lower in DEPENDS[layer]:
        found |= {lower, *_below(lower)}
    return frozenset(found)


ALLOWED: dict[str, frozenset[str]] = {layer: _below(layer) for layer in DEPENDS}
"""Layer -> every layer it may import; a layer may always import itself."""

ROOT = Path(__file__).resolve().parent.parent
SCANNED = ("common", "services")
# Top-level names that are ours: importing any of them is a dependency the table must allow
# (tests/ belongs to no layer, so no shipped module may import it).
OURS = frozenset({"common", "services", "tests"})
# Bare packages above the layers: their __init__ imports nothing of ours, nobody imports them.
NAMESPACES = frozenset({"services"})


def module_name(path: Path, root: Path = ROOT) -> str:
    """Dotted module name of a .py file under ``root``; a package's __init__ is the package."""
    parts = path.relative_to(root).with_suffix("").parts
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def layer_of(module: str) -> str | None:
    """The longest ALLOWED key that is ``module`` or a package above it; None for none."""
    best = None
    for layer in ALLOWED:
        if (module == layer or module.startswith(layer + ".")) and (
            best is None or len(layer) > len(best)
        ):
            best = layer
    return best


def imported_modules(
    source: str, module: str, is_package: bool, known: frozenset[str] = frozenset()
) -> Iterator[tuple[int, str]]:
    """(line, absolute module) for every import in ``source``, wherever it sits.

    Relative imports are resolved against ``module``. ``from pkg import name`` yields
    ``pkg.name`` when that is a module in ``known``, else ``pkg``.
    """
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".") if package else []
                up = node.level - 1
                if up > len(base):
                    raise ValueError(f"{module}: relative import beyond the top package")
                base = base[: len(base) - up]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                yield node.lineno, sub if sub in known else target


def violations(
    source: str, module: str, is_package: bool, where: str, known: frozenset[str] = frozenset()
) -> list[str]:
    """One message per import in ``source`` that ``module``'s layer may not make."""
    if module in NAMESPACES:
        layer, allowed = module, frozenset()
    else:
        layer = layer_of(module)
        if layer is None:
            return [f"{where}: module {module} belongs to no layer; add its package to ALLOWED"]
        allowed = ALLOWED[layer]
    found = []
    for line, target in imported_modules(source, module, is_package, known):
        if target.split(".")[0] not in OURS:
            continue  # stdlib or third party
        target_layer = layer_of(target)
        if target_layer == layer:
            continue
        if target_layer is None:
            rule = "it belongs to no layer"
        elif target_layer in allowed:
            continue
        else:
            may = ", ".join(sorted(allowed)) or "nothing of ours"
            rule = f"layer {layer} may not depend on layer {target_layer} (it may use: {may})"
        found.append(f"{where}:{line}: imports {target}; {rule}")
    return found


def _sources() -> list[Path]:
    return sorted(p for top in SCANNED for p in (ROOT / top).rglob("*.py"))


def _known() -> frozenset[str]:
    return frozenset(module_name(p) for p in _sources())


# --- the self-checks: the parser and the rules catch what they should -----------------------


def test_every_import_form_is_seen() -> None:
    source = (
        "import os\n"
        "import services.replay.store\n"
        "from common.wire import encode\n"
        "from . import geometry\n"
        "from .env import BlockEnv\n"
        "from .. import planner\n"
        "from ..replay.store import ReplayStore\n"
        "def lazy():\n"
        "    from services.learner import ddqn\n"
        "    import services.cli.main as m\n"
    )
    known = frozenset({"services.blocks.geometry", "services.planner", "services.learner.ddqn"})
    got = [t for _, t in imported_modules(source, "services.blocks.env", False, known)]
    assert got == [
        "os",
        "services.replay.store",
        "common.wire",
        "services.blocks.geometry",
        "services.blocks.env",
        "services.planner",
        "services.replay.store",
        "services.learner.ddqn",
        "services.cli.main",
    ]
    # In a package's __init__, "." is the package itself.
    got = [t for _, t in imported_modules("from .store import X", "services.replay", True)]
    assert got == ["services.replay.store"]


def test_a_violation_is_caught_and_named() -> None:
    source = (
        "import numpy\n"
        "from common.config import Config\n"
        "\n"
        "def f():\n"
        "    from ..replay import store\n"
    )
    known = frozenset({"services.replay.store"})
    found = violations(source, "services.learner.bench", False, "services/learner/bench.py", known)
    assert len(found) == 1
    message = found[0]
    assert message.startswith("services/learner/bench.py:5: imports services.replay.store;")
    assert "layer services.learner may not depend on layer services.replay" in message


@pytest.mark.parametrize(
    ("module", "source"),
    [
        ("common.wire", "from services.blocks.env import BlockEnv"),
        ("services.cluster.up", "from services.cli.main import app"),
        ("services.local.trainer", "import services.cluster.supervisor"),
        ("services.replay.core", "from services.learner.ddqn import DDQNLearner"),
        ("services.blocks.env", "from tests.cluster_testing import helper"),
        ("services.planner.search", "import services"),
    ],
)
def test_forbidden_imports_are_caught(module: str, source: str) -> None:
    assert violations(source, module, False, module)


def test_unmapped_modules_are_reported() -> None:
    assert "belongs to no layer" in violations("", "services.newpkg.x", False, "x.py")[0]
    assert violations("import common", "services", True, "services/__init__.py")


def test_the_layer_table_is_acyclic_and_closed() -> None:
    for layer, uses in ALLOWED.items():
        assert layer not in uses, f"{layer} lists itself"
        assert uses <= ALLOWED.keys(), f"{layer} may use unknown layers {uses - ALLOWED.keys()}"
    assert _cycle({k: set(v) for k, v in ALLOWED.items()}) is None


def test_the_scan_covers_the_tree() -> None:
    modules = _known()
    assert {"common.wire", "services.learner.ddqn", "services.cli.main"} <= modules
    assert all(layer_of(m) is not None for m in modules - NAMESPACES)


# --- the real tree -----------------------------------------------------------------------


def test_no_module_imports_a_layer_it_may_not_use() -> None:
    known = _known()
    found = []
    for path in _sources():
        where = str(path.relative_to(ROOT))
        found += violations(
            path.read_text(), module_name(path), path.name == "__init__.py", where, known
        )
    assert not found, "layering broken:\n" + "\n".join(found)


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a path (first node repeated at the end), or None."""
    state: dict[str, int] = {}  # 1 = on the stack, 2 = done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_cycle_finder_finds_a_cycle() -> None:
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_modules_do_not_import_each_other_in_a_cycle() -> None:
    known = _known()
    graph: dict[str, set[str]] = {}
    for path in _sources():
        module = module_name(path)
        targets = {
            t
            for _, t in imported_modules(
                path.read_text(), module, path.name == "__init__.py", known
            )
            if t in known and t != module
        }
        # Importing a.b.c runs a/__init__ and a/b/__init__ too; those are not our edges.
        graph[module] = {t for t in targets if not module.startswith(t + ".")}
    cycle = _cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])
