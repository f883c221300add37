"""The import floors: the dataset builder, the policies and the env never import the benchmark, the
analysis tools or the commands above them.

Every module's imports are read with `ast` (module-level and function-local, absolute and relative,
`importlib.import_module("...")` with a literal name), so a lazy import inside a function cannot
climb a floor unnoticed either.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "lerobot_endowam"
ENV = REPO / "envs" / "lerobot_env_endoscope"

# The floors that must not look up, and what lies above them.
LOWER = {
    "lerobot_endowam.endomotion": PACKAGE / "endomotion",
    "lerobot_endowam.policies": PACKAGE / "policies",
    "lerobot_env_endoscope": ENV,
}
UPPER = ("lerobot_endowam.benchmark", "lerobot_endowam.analysis", "lerobot_endowam.cli")


def module_name(path: Path, package: str, root: Path) -> str:
    parts = [*package.split("."), *path.relative_to(root).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported(tree: ast.AST, module: str, is_package: bool) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in `tree`, relative ones resolved against `module`."""
    here = module.split(".") if is_package else module.split(".")[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - node.level + 1]
                name = ".".join([*base, *([node.module] if node.module else [])])
            else:
                name = node.module or ""
            out.append((node.lineno, name))
            if not climbs(name):  # `from pkg import sub` may name a submodule: `from .. import benchmark`
                out += [(node.lineno, f"{name}.{alias.name}") for alias in node.names]
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            out.append((node.lineno, node.args[0].value))
    return out


def climbs(name: str) -> bool:
    return any(name == up or name.startswith(up + ".") for up in UPPER)


def violations(package: str, root: Path, repo: Path = REPO) -> list[str]:
    """`path:line: module imports name` for every import under `root` (package `package`) that climbs."""
    found = []
    for path in sorted(root.rglob("*.py")):
        module = module_name(path, package, root)
        tree = ast.parse(path.read_text(), filename=str(path))
        for line, name in sorted(imported(tree, module, path.name == "__init__.py")):
            if climbs(name):
                found.append(f"{path.relative_to(repo)}:{line}: {module} imports {name}")
    return found


@pytest.mark.parametrize("package", sorted(LOWER))
def test_no_lower_floor_imports_the_benchmark_the_analysis_or_the_commands(package):
    root = LOWER[package]
    assert any(root.rglob("*.py")), f"{root} holds no modules: the walk would pass vacuously"
    found = violations(package, root)
    assert not found, "imports that climb a floor:\n" + "\n".join(found)


@pytest.mark.parametrize(
    "source,expected",
    [
        ("from ..benchmark.policy_speed import x", ["lerobot_endowam.benchmark.policy_speed"]),
        ("from .. import analysis", ["lerobot_endowam.analysis"]),
        ("def f():\n    import lerobot_endowam.cli.args", ["lerobot_endowam.cli.args"]),
        (
            "import importlib\nimportlib.import_module('lerobot_endowam.analysis.onpolicy')",
            ["lerobot_endowam.analysis.onpolicy"],
        ),
        ("from .schema import IMAGE\nfrom lerobot_env_endoscope.env import PHASES", []),
    ],
)
def test_the_walk_sees_every_kind_of_import(source, expected):
    """The walker resolves relative imports against the module's package and finds function-local ones."""
    tree = ast.parse(source)
    names = [n for _, n in imported(tree, "lerobot_endowam.endomotion.dagger", False) if climbs(n)]
    assert sorted(set(names)) == expected


def test_a_climbing_import_is_named_with_its_module_and_line(tmp_path):
    pkg = tmp_path / "endomotion"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "good.py").write_text("from .schema import IMAGE\n")
    (pkg / "bad.py").write_text(
        "import numpy\n\n\ndef f():\n    from ..benchmark.pixel_probe import load_probe\n"
    )
    found = violations("lerobot_endowam.endomotion", pkg, repo=tmp_path)
    assert found == [
        "endomotion/bad.py:5: lerobot_endowam.endomotion.bad imports lerobot_endowam.benchmark.pixel_probe"
    ]
