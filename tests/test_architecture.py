"""The layering of docs/architecture.md, checked on the source: each layer imports only the layers below it.

Reads every module's imports with ``ast`` (top-level and inside functions) and
compares them with the layer table, so a new upward import fails here with the
module, the line and the layers involved.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("pcflow", "backbones", "viz")

#: layer -> the module-name prefixes that belong to it (the longest matching prefix wins)
LAYERS = {
    "base": ("pcflow.errors", "pcflow.io", "pcflow.progress", "pcflow.optim", "pcflow.registry", "pcflow._optional",
             "pcflow._checks", "pcflow.zoo", "pcflow.locks", "pcflow.signals"),
    "geometry": ("pcflow.geometry", "pcflow"),  # the package's __init__ re-exports the geometry API
    "metrics": ("pcflow.metrics",),
    "data": ("pcflow.data",),
    "sim": ("pcflow.sim",),
    "backbones": ("backbones",),
    "models": ("pcflow.models",),
    "training": ("pcflow.training",),
    "planning": ("pcflow.planning",),
    "viz": ("viz",),
    "jobs": ("pcflow.jobs", "pcflow.__main__"),
}

_BELOW_DATA = {"base", "geometry", "metrics", "data"}
#: layer -> the layers its modules may import (itself included)
ALLOWED = {
    "base": {"base"},
    "geometry": {"base", "geometry"},
    "metrics": {"base", "geometry", "metrics"},
    "data": _BELOW_DATA,
    "sim": _BELOW_DATA | {"sim"},
    "backbones": _BELOW_DATA | {"backbones"},
    "models": _BELOW_DATA | {"backbones", "models"},
    "training": _BELOW_DATA | {"backbones", "models", "training"},
    "planning": _BELOW_DATA | {"sim", "backbones", "models", "training", "planning"},
    "viz": _BELOW_DATA | {"viz"},
    "jobs": set(LAYERS),
}

#: (module, imported module) pairs imported inside a function, each because it guards an optional heavy dependency
LAZY_IMPORTS = {
    # the world model imports diffusers: finding a run's checkpoint, or validating a train config, needs none
    ("pcflow.training.checkpoints", "pcflow.models.world_model"),
    ("pcflow.training.trainer", "pcflow.models"),
}


def _layer(module: str) -> str:
    best = max(((prefix, layer) for layer, prefixes in LAYERS.items() for prefix in prefixes
                if module == prefix or module.startswith(prefix + ".")), key=lambda item: len(item[0]))
    return best[1]


def _modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            parts = path.relative_to(REPO).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def _project_imports(module: str, path: Path) -> list[tuple[str, int, bool]]:
    """``(imported module, line, inside a function)`` for every import of pcflow, backbones or viz."""
    tree = ast.parse(path.read_text(), filename=str(path))
    in_function = {id(sub) for node in ast.walk(tree) if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
                   for sub in ast.walk(node)}
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative import
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            # ``from pcflow.geometry import _kernels`` imports a submodule when the name is one
            names = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in _modules() else base for alias in node.names]
        else:
            continue
        for name in names:
            if name.split(".")[0] in PACKAGES:
                found.append((name, node.lineno, id(node) in in_function))
    return found


MODULES = _modules()


def test_the_layer_table_covers_every_module():
    for module in MODULES:
        assert _layer(module) in ALLOWED, module
    # the table is not vacuous: the geometry core and the jobs sit where the docs say
    assert _layer("pcflow.geometry.points") == "geometry" and _layer("pcflow.jobs.cli") == "jobs"
    assert _layer("pcflow.optim") == "base" and _layer("pcflow.metrics.flow") == "metrics"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_each_layer_imports_only_the_layers_below_it(module):
    layer = _layer(module)
    upward = [f"line {line}: {name} ({_layer(name)})" for name, line, _ in _project_imports(module, MODULES[module])
              if _layer(name) not in ALLOWED[layer]]
    assert not upward, f"{module} ({layer}) may import only {sorted(ALLOWED[layer])}; it imports {upward}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_function_level_imports_guard_an_optional_dependency(module):
    lazy = [f"line {line}: {name}" for name, line, inside in _project_imports(module, MODULES[module])
            if inside and (module, name) not in LAZY_IMPORTS]
    assert not lazy, (f"{module} imports pcflow modules inside functions ({lazy}): import them at the top, or add "
                      "the pair to LAZY_IMPORTS with the optional dependency it guards")


def test_the_checker_sees_an_upward_import(tmp_path):
    """The checker itself: a geometry module importing a job, inside a function, is found by both checks."""
    path = tmp_path / "bad.py"
    path.write_text("def f():\n    from pcflow.jobs.cli import main\n    return main\n")
    imports = _project_imports("pcflow.geometry.bad", path)
    assert imports == [("pcflow.jobs.cli", 2, True)]
    assert _layer(imports[0][0]) not in ALLOWED[_layer("pcflow.geometry.bad")]


def test_docstrings_carry_no_sphinx_roles():
    """Terminal help (tyro reads the docstrings) and the API reference (mkdocstrings) show roles such as
    ``:func:`x``` literally: names are written as code instead."""
    import re

    role = re.compile(r":(?:func|class|meth|mod|data|attr|exc|obj|ref):`")
    found = [f"{path.relative_to(REPO)}:{n}" for path in _modules().values()
             for n, line in enumerate(path.read_text().splitlines(), 1) if role.search(line)]
    assert not found, found
