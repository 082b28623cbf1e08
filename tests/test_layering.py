"""mapsam's layers, read from the source: the stages' libraries (segmentation, mapping,
refinement, data) never import what is built on them (pipeline, adaptation, report, cli), the
product never imports the benches, and no module imports itself round a circle.

Every ``import`` counts, in a function or under TYPE_CHECKING too, and so does a module named
in a string (``importlib.import_module``): a lazy import hides a dependency from the import
system, not from the design."""

from __future__ import annotations

import ast
from collections.abc import Callable
from pathlib import Path

import mapsam

ROOT = Path(mapsam.__file__).parent
LOWER = ("segmentation", "mapping", "refinement", "data")
UPPER = ("pipeline", "adaptation", "report", "cli")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[str, int]]:
    """The mapsam modules (or packages) ``path`` imports, with the line of each import."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert not node.level, f"{path}:{node.lineno}: mapsam imports by absolute names"
            # ``from pkg import name`` imports the module pkg.name when there is one
            found += [(f"{node.module}.{alias.name}", node.lineno) for alias in node.names]
            found.append((node.module, node.lineno))
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            # a module named in a string is imported through importlib (the CLI's command and
            # bench tables): it counts as an import of the module that names it
            found.append((node.value, node.lineno))
    return [(name, line) for name, line in found if name.split(".")[0] == "mapsam"]


def _graph() -> dict[str, list[tuple[str, int]]]:
    """Module -> the mapsam modules and packages it imports (names that are neither, such as
    the class in ``from mapsam.mapping import SemanticMap``, are dropped)."""
    files = {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}
    return {
        module: [(name, line) for name, line in _imports(path) if name in files]
        for module, path in files.items()
    }


def _layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _arrows(allowed: Callable[[str, str], bool]) -> list[str]:
    """Every import ``module:line -> target`` that ``allowed(module's layer, target's layer)``
    refuses."""
    return [
        f"{module}:{line} -> {target}"
        for module, targets in _graph().items()
        for target, line in targets
        if not allowed(_layer(module), _layer(target))
    ]


def test_lower_layers_import_nothing_above_them():
    arrows = _arrows(lambda source, target: source not in LOWER or target not in UPPER)
    assert not arrows, "lower layers import upper ones:\n" + "\n".join(arrows)


def test_stage_libraries_stand_on_data_alone():
    """data reads scenes and knows no stage; segmentation, mapping and refinement each build on
    data (and the shared helpers), never on one another."""
    stages = ("segmentation", "mapping", "refinement")
    arrows = _arrows(
        lambda source, target: source not in LOWER or target not in stages or target == source
    )
    assert not arrows, "a stage library imports another stage:\n" + "\n".join(arrows)


def test_only_the_cli_imports_the_benches():
    arrows = _arrows(lambda source, target: target != "bench" or source in ("bench", "cli"))
    assert not arrows, "product modules import mapsam.bench:\n" + "\n".join(arrows)


def test_the_benches_import_nothing_from_the_cli():
    """The CLI dispatches to the benches; a bench that reached back into a command would run
    the command's code under the bench's name (the library holds what both run)."""
    arrows = _arrows(lambda source, target: source not in ("bench", "testing") or target != "cli")
    assert not arrows, "benches import the CLI:\n" + "\n".join(arrows)


def test_only_tests_and_benches_use_the_testing_fixtures():
    arrows = _arrows(lambda source, target: target != "testing" or source in ("bench", "testing"))
    assert not arrows, "product modules import mapsam.testing:\n" + "\n".join(arrows)


def test_no_import_cycles():
    """A package's ``__init__`` re-exporting its modules is not a cycle: its own imports are
    left out, the imports of it stay."""
    edges = {
        module: {target for target, _ in targets if target != module}
        for module, targets in _graph().items()
        if not (ROOT.parent / module.replace(".", "/") / "__init__.py").is_file()
    }
    done: set[str] = set()

    def cycle_from(module: str, path: list[str]) -> list[str] | None:
        if module in path:
            return [*path[path.index(module) :], module]
        if module in done:
            return None
        for target in sorted(edges.get(module, ())):
            if found := cycle_from(target, [*path, module]):
                return found
        done.add(module)
        return None

    for module in sorted(edges):
        cycle = cycle_from(module, [])
        assert cycle is None, "import cycle: " + " -> ".join(cycle)
