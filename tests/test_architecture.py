"""Specification of the package layout (ARCHITECTURE.md): each folder of ``jaxvs`` is a layer
that imports only from its own layer and those below; ``jaxvs`` imports none of the packages
built on it; modules and functions stay small enough to read."""

from __future__ import annotations

import ast
import importlib
import pathlib

import pytest

import jaxvs

ROOT = pathlib.Path(jaxvs.__file__).parent
LAYERS = ("lie", "sensing", "estimation", "control", "episodes", "evaluation", "interfaces")
"""The layers from the bottom; the modules directly in ``jaxvs/`` are layer 0."""
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80  # of code, the docstring aside
LONG_REASON = "Long because"  # a longer function says why in its docstring


def _layer(module: str) -> int:
    parts = module.split(".")
    return 1 + LAYERS.index(parts[1]) if len(parts) >= 2 and parts[1] in LAYERS else 0


def _modules():
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        name = ".".join(rel.parts)
        yield name.removesuffix(".__init__"), path


def _resolve(name: str) -> str:
    """A ``jaxvs`` module name as the code imports it -> the module in its layer."""
    parts = name.split(".")
    if len(parts) >= 2 and parts[1] in jaxvs.MODULES:
        return jaxvs.MODULES[parts[1]] + ("." + ".".join(parts[2:]) if len(parts) > 2 else "")
    return name


def _imports(tree: ast.AST, module: str):
    """Every module the code imports (at the top or inside a function), absolute."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = module.split(".")[: -node.level]
                base = ".".join(pkg + ([base] if base else []))
            for a in node.names:
                full = f"{base}.{a.name}"
                yield full if _is_module(full) else base


def _is_module(name: str) -> bool:
    if not name.startswith("jaxvs."):
        return False
    return (
        _resolve(name) != name
        or (ROOT.parent / (name.replace(".", "/") + ".py")).exists()
        or (ROOT.parent / name.replace(".", "/") / "__init__.py").exists()
    )


MODULES = list(_modules())


@pytest.mark.parametrize("module, path", MODULES, ids=[m for m, _ in MODULES])
def test_a_module_imports_only_from_its_layer_and_below(module, path):
    tree = ast.parse(path.read_text())
    own = _layer(module)
    for name in _imports(tree, module):
        if not name.startswith("jaxvs") or module == "jaxvs":
            continue
        target = _resolve(name)
        assert _layer(target) <= own, (
            f"{module} (layer {own}) imports {target} (layer {_layer(target)})"
        )


@pytest.mark.parametrize("module, path", MODULES, ids=[m for m, _ in MODULES])
def test_jaxvs_imports_none_of_the_packages_built_on_it(module, path):
    for name in _imports(ast.parse(path.read_text()), module):
        top = name.split(".")[0]
        assert top not in ("keypoint_net", "experiments", "benchmarks", "tests"), (module, name)


@pytest.mark.parametrize("module, path", MODULES, ids=[m for m, _ in MODULES])
def test_modules_and_functions_are_small_or_say_why(module, path):
    src = path.read_text()
    assert src.count("\n") <= MAX_MODULE_LINES, f"{module}: {src.count(chr(10))} lines"
    for node in ast.walk(ast.parse(src)):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        body = node.body
        doc = ast.get_docstring(node) or ""
        if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
            body = body[1:]
        n = (body[-1].end_lineno - body[0].lineno + 1) if body else 0
        assert n <= MAX_FUNCTION_LINES or LONG_REASON in doc, (
            f"{module}.{node.name}: {n} lines of code, and its docstring says no "
            f"'{LONG_REASON} ...'"
        )


@pytest.mark.parametrize("name", sorted(jaxvs.MODULES))
def test_every_public_module_name_is_its_module_in_its_layer(name):
    via_from = getattr(importlib.import_module("jaxvs"), name)
    assert via_from is importlib.import_module(f"jaxvs.{name}")
    assert via_from is importlib.import_module(jaxvs.MODULES[name])
    assert _layer(jaxvs.MODULES[name]) == _layer(via_from.__name__)


def test_the_layer_check_sees_a_violation():
    """The check itself: an import from a layer above is caught."""
    tree = ast.parse("from jaxvs import servo\nfrom jaxvs.lie import so3\n")
    found = [_resolve(n) for n in _imports(tree, "jaxvs.lie.se3")]
    assert "jaxvs.episodes.servo" in found
    assert max(_layer(n) for n in found) > _layer("jaxvs.lie.se3")
