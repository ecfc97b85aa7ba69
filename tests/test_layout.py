"""The package's layering: no import cycle, lower layers never import higher ones, every module imports.

The import graph is read from the source (ast), so the checks need no ROS and run in well under a second;
importing every module is done once in a child process (node modules set environment defaults and the
import pulls torch and rclpy, none of which should leak into the test process).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "dfc_ros"

# Lowest first. A module may import its own layer and those below it, never one above. Imports inside
# functions count (they run sooner or later); imports under ``if TYPE_CHECKING`` do not (never run).
LAYERS: list[set[str]] = [
    {"dfc_ros", "dfc_ros.checkpoint", "dfc_ros.config", "dfc_ros.models_registry", "dfc_ros.topics"},
    {"dfc_ros.sim", "dfc_ros.codec"},  # physics and rendering; the codecs on frames and features
    {"dfc_ros.bag", "dfc_ros.agents"},  # MCAP bags; the robot, observer and estimator networks
    {"dfc_ros.envs"},  # the remote system the agents act in
    {"dfc_ros.train", "dfc_ros.eval"},
    {"dfc_ros.nodes", "dfc_ros.net"},  # the ROS 2 processes and the two-host network tools
    {"dfc_ros.cli"},
]


@dataclass(frozen=True)
class Import:
    source: str
    target: str
    line: int
    module_level: bool  # runs when the source is imported (not inside a function)


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES: dict[str, Path] = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def layer_of(module: str) -> int:
    """The layer of the longest LAYERS name that is ``module`` or a package above it."""
    found = [(len(name), i) for i, layer in enumerate(LAYERS) for name in layer
             if module == name or (name != "dfc_ros" and module.startswith(name + "."))]
    assert found, f"{module} is in no layer: add it to LAYERS in {Path(__file__).name}"
    return max(found)[1]


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _targets(source: str, is_package: bool, node: ast.Import | ast.ImportFrom) -> list[str]:
    """The dfc_ros modules an import statement loads (``from pkg import sub`` loads ``pkg.sub``)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.split(".")[0] == "dfc_ros"]
    if node.level:  # relative: resolved against the importing module's package
        package = source.split(".") if is_package else source.split(".")[:-1]
        base = ".".join(package[: len(package) - node.level + 1])
        base = f"{base}.{node.module}" if node.module else base
    else:
        base = node.module or ""
    if base.split(".")[0] != "dfc_ros":
        return []
    subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in MODULES]
    return subs if len(subs) == len(node.names) else [base, *subs]


def imports_in(source: str, text: str, is_package: bool = False) -> list[Import]:
    """The dfc_ros imports in module ``source`` whose code is ``text``."""
    tree = ast.parse(text, source)
    found: list[Import] = []

    def visit(node: ast.AST, module_level: bool) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.orelse:
                visit(child, module_level)
            return
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            found.extend(Import(source, t, node.lineno, module_level) for t in _targets(source, is_package, node))
            return
        inner = module_level and not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
        for child in ast.iter_child_nodes(node):
            visit(child, inner)

    visit(tree, True)
    return found


ALL_IMPORTS: list[Import] = [
    i for m, p in MODULES.items() for i in imports_in(m, p.read_text(), is_package=p.name == "__init__.py")]


def test_every_import_names_a_module():
    for imp in ALL_IMPORTS:
        assert imp.target in MODULES, f"{imp.source}:{imp.line} imports {imp.target}, which is not a module here"


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` (its first node repeated at the end), or None: depth-first search,
    where a node met again while still on the current path closes a cycle."""
    on_path: dict[str, bool] = {}  # True while on the current path, False once done
    path: list[str] = []

    def walk(m: str) -> list[str] | None:
        on_path[m] = True
        path.append(m)
        for t in sorted(graph.get(m, ())):
            if on_path.get(t):
                return path[path.index(t):] + [t]
            if t not in on_path and (cycle := walk(t)):
                return cycle
        path.pop()
        on_path[m] = False
        return None

    for m in sorted(graph):
        if m not in on_path and (cycle := walk(m)):
            return cycle
    return None


def test_no_import_cycle():
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for imp in ALL_IMPORTS:
        if imp.module_level and imp.target != imp.source:
            graph[imp.source].add(imp.target)
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_find_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set(), "d": {"b", "c"}}) is None
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"b"}}) == ["b", "c", "b"]


def test_lower_layers_never_import_higher_ones():
    wrong = [f"{i.source}:{i.line} imports {i.target} (layer {layer_of(i.source)} -> {layer_of(i.target)})"
             for i in ALL_IMPORTS if layer_of(i.target) > layer_of(i.source)]
    assert not wrong, "\n".join(wrong)


def test_layer_of():
    names = ("dfc_ros", "dfc_ros.topics", "dfc_ros.sim.cartpole", "dfc_ros.bag", "dfc_ros.cli")
    assert [layer_of(m) for m in names] == [0, 0, 1, 2, 6]
    with pytest.raises(AssertionError, match="in no layer"):
        layer_of("dfc_ros.newpackage.module")


def test_the_walker_reads_imports_right():
    """Module-level, class-level, lazy, relative, TYPE_CHECKING and ``from pkg import sub`` imports."""
    text = (
        "from typing import TYPE_CHECKING\n"
        "import numpy\n"
        "from dfc_ros import checkpoint, topics\n"
        "from dfc_ros.sim.cartpole import TAU\n"
        "from . import jpeg\n"
        "from .vqvae import VQVAE\n"
        "if TYPE_CHECKING:\n"
        "    from dfc_ros.envs.system import RemoteSystem\n"
        "else:\n"
        "    from dfc_ros import config\n"
        "class C:\n"
        "    from dfc_ros.bag import traffic\n"
        "def f():\n"
        "    from dfc_ros.train import collect\n"
    )
    got = {(i.target, i.module_level) for i in imports_in("dfc_ros.codec.wire", text)}
    assert got == {("dfc_ros.checkpoint", True), ("dfc_ros.topics", True), ("dfc_ros.sim.cartpole", True),
                   ("dfc_ros.codec.jpeg", True), ("dfc_ros.codec.vqvae", True), ("dfc_ros.config", True),
                   ("dfc_ros.bag.traffic", True), ("dfc_ros.train.collect", False)}


@pytest.mark.timeout(180)
def test_every_module_imports():
    code = ("import importlib, sys\n"
            "for m in sys.argv[1:]:\n"
            "    importlib.import_module(m)\n")
    r = subprocess.run([sys.executable, "-c", code, *MODULES], cwd=ROOT, capture_output=True, text=True,
                       timeout=170)
    assert r.returncode == 0, r.stderr[-4000:]


def test_ros_free_modules_do_not_load_rclpy():
    """The per-step cores, the process helpers and the launcher work without ROS: importing them
    (as the benchmarks, replay and the bag tools do) loads no rclpy."""
    code = ("import sys; import dfc_ros.nodes.cores, dfc_ros.nodes.process, dfc_ros.nodes.launch, dfc_ros.bag.info; "
            "sys.exit('rclpy' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr or "rclpy was imported"
