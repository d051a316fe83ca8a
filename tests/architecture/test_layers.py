"""The package's layers point one way, and its modules import each other without a circle.

Every import is read from the source (``ast``), eager or lazy (inside a function), so an import
hidden from start-up still counts.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "torchrl_srpo"

LAYERS: dict[str, set[str]] = {
    # layer -> the layers of ours it may import (itself always)
    "envs": set(),
    "transforms": set(),
    "modules": {"transforms"},
    "eval": {"envs", "transforms", "modules"},
    "training": {"eval", "envs", "transforms", "modules"},
    "studies": {"training", "eval", "envs", "transforms", "modules"},
    "recipes": {"studies", "training", "eval", "envs", "transforms", "modules"},
}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path) -> set[str]:
    """The ``torchrl_srpo`` modules ``path`` imports anywhere in its code (relative imports resolved)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)  # `from pkg import module`
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "import_module" and node.args:
            argument = node.args[0]
            if isinstance(argument, ast.Constant) and isinstance(argument.value, str):
                found.add(argument.value)
    return {name for name in found if name == "torchrl_srpo" or name.startswith("torchrl_srpo.")}


SOURCES = {module_name(path): path for path in sorted(PACKAGE.rglob("*.py"))}
GRAPH = {name: {m for m in imported_modules(path) if m in SOURCES and m != name} for name, path in SOURCES.items()}


def layer(name: str) -> str | None:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in LAYERS else None


@pytest.mark.parametrize("name", sorted(name for name in SOURCES if layer(name)))
def test_imports_point_down_the_layers(name):
    own = layer(name)
    allowed = LAYERS[own] | {own}
    wrong = sorted(m for m in imported_modules(SOURCES[name]) if layer(m) and layer(m) not in allowed)
    assert not wrong, f"{name} ({own}) imports {wrong}: {own} may import only {sorted(allowed)}"


def test_the_module_graph_has_no_circle():
    # the package __init__ files re-export their modules: an edge module -> its own package's __init__ is
    # what "from torchrl_srpo.envs.highway import config" resolves through, not a dependency on its siblings
    def edges(name):
        return {m for m in GRAPH[name] if not (name.startswith(m + ".") and SOURCES[m].name == "__init__.py")}

    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(name):
        state[name] = 1
        stack.append(name)
        for other in sorted(edges(name)):
            if state.get(other) == 1:
                cycle = stack[stack.index(other):] + [other]
                pytest.fail("import circle: " + " -> ".join(cycle))
            if other not in state:
                visit(other)
        stack.pop()
        state[name] = 2

    for name in sorted(GRAPH):
        if name not in state:
            visit(name)


def test_the_reader_sees_lazy_and_relative_imports(tmp_path):
    fake = PACKAGE / "eval" / "_layer_probe.py"
    tree_text = "def f():\n    from torchrl_srpo.training import config\n    from ..studies import report\n"
    tree = ast.parse(tree_text)
    assert tree  # the probe text parses
    try:
        fake.write_text(tree_text)
        found = imported_modules(fake)
    finally:
        fake.unlink()
    assert {"torchrl_srpo.training.config", "torchrl_srpo.studies.report"} <= found


@pytest.mark.slow
def test_the_batched_env_and_config_load_without_highway_env():
    import subprocess
    import sys

    code = ("import sys; from torchrl_srpo.envs.highway import BatchedHighwayEnv, HighwayConfig; "
            "import torchrl_srpo.training.config; "
            "print(sorted(m for m in ('highway_env', 'pygame') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize("name", sorted(name for name in SOURCES if layer(name)))
def test_no_package_imports_another_packages_private_module(name):
    private = sorted(m for m in imported_modules(SOURCES[name])
                     if layer(m) and layer(m) != layer(name) and any(part.startswith("_") for part in m.split(".")))
    assert not private, f"{name} imports private modules of another package: {private} (make them public)"


def test_the_readme_layout_arrows_are_the_layers():
    """The README's layout says which packages each may import: its arrows, followed through, are LAYERS."""
    import re

    readme = (PACKAGE.parent / "README.md").read_text()
    block = readme.split("## Layout", 1)[1].split("```", 2)[1]
    arrows = {}
    for line in block.splitlines():
        match = re.match(r"^  (\w+)/\s", line)  # the package's own folders, two spaces in
        if match:
            found = re.search(r"\(→ ([\w, ]+)\)\s*$", line)
            arrows[match.group(1)] = set(found.group(1).split(", ")) if found else set()
    assert set(arrows) == set(LAYERS), "the README's layout lists other packages than the layer table"

    def reach(name):
        found = set(arrows[name])
        for other in arrows[name]:
            found |= reach(other)
        return found

    assert {name: reach(name) for name in arrows} == LAYERS
