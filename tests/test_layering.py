"""The package's import layering: every module imports; training and evaluation form no cycle;
the diffusion core imports nothing else of the package."""

from __future__ import annotations

import ast
import importlib
import pkgutil
from pathlib import Path

import pytest

import cdstraj_jax

PACKAGE = Path(cdstraj_jax.__file__).parent


def module_names() -> list[str]:
    return ["cdstraj_jax"] + [
        m.name for m in pkgutil.walk_packages([str(PACKAGE)], prefix="cdstraj_jax.")
    ]


def source(name: str) -> Path:
    path = PACKAGE.parent.joinpath(*name.split("."))
    return path / "__init__.py" if path.is_dir() else path.with_suffix(".py")


def imports_of(name: str, known: set[str]) -> set[str]:
    """The package modules ``name``'s source imports, anywhere in it (a function's own
    import too): ``from a.b import c`` names ``a.b`` and, where it is a module, ``a.b.c``."""
    path = source(name)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)
    return {m for m in out if m in known and m != name}


def import_graph() -> dict[str, set[str]]:
    names = set(module_names())
    return {n: imports_of(n, names) for n in names}


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for m in graph[todo.pop()] - seen:
            seen.add(m)
            todo.append(m)
    return seen


@pytest.mark.parametrize("name", module_names())
def test_every_module_imports(name):
    importlib.import_module(name)


def test_training_and_evaluation_import_each_other_in_one_direction_only():
    graph = import_graph()
    sides = ("cdstraj_jax.training", "cdstraj_jax.evaluation")
    ours = [n for n in graph if n.startswith(sides)]
    for name in ours:
        assert name not in reachable(graph, name), f"{name} imports itself through a cycle"
    # Evaluation loads runs through training.runs and never reaches the training loop.
    for name in ours:
        if name.startswith("cdstraj_jax.evaluation"):
            assert "cdstraj_jax.training.loop" not in reachable(graph, name), name
    assert "cdstraj_jax.training.runs" in graph["cdstraj_jax.evaluation.evaluate"]
    assert not any(m.startswith(sides[1]) for m in reachable(graph, "cdstraj_jax.training.runs"))


def test_the_diffusion_core_imports_nothing_else_of_the_package():
    graph = import_graph()
    core = [
        n for n in graph if n == "cdstraj_jax.diffusion" or n.startswith("cdstraj_jax.diffusion.")
    ]
    assert len(core) > 3
    for name in core:
        others = {m for m in graph[name] if not m.startswith("cdstraj_jax.diffusion")}
        assert not others, f"{name} imports {sorted(others)}"
