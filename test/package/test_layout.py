"""The package's rooms: the public API at short paths, and imports that run one way.

The import graph is read from the source (every ``import`` / ``from ... import``, including
those inside functions), so a lazy import cannot hide a circle or a dependency against the rules.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("gpv_pose_core", "msg_adapters", "gpv_pose_ros")


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {
        _module_name(p): p
        for pkg in PACKAGES
        for p in sorted((REPO / pkg).rglob("*.py"))
    }


def _imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """Modules of this repository (or outside names, kept as written) that ``path`` imports."""
    this = _module_name(path)
    package = this if path.name == "__init__.py" else this.rpartition(".")[0]
    found: set[str] = set()
    tree = ast.parse(path.read_text(), str(path))
    # Imports under ``if TYPE_CHECKING:`` never run: they are annotations, not dependencies.
    typing_only = {
        id(inner)
        for node in ast.walk(tree)
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING"
        for stmt in node.body
        for inner in ast.walk(stmt)
    }
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            for alias in node.names:
                candidate = f"{base}.{alias.name}"
                found.add(candidate if candidate in modules else base)
    return found


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(path, modules) for name, path in modules.items()}


def _internal(graph: dict[str, set[str]], name: str) -> set[str]:
    return {d for d in graph[name] if d in graph and d != name}


def test_public_api_from_short_paths() -> None:
    from gpv_pose_core import CATEGORIES, PoseEstimator, load_network, recover_pose
    from gpv_pose_core.categories import CATEGORIES as categories_list
    from gpv_pose_core.estimator import PoseEstimator as estimator_class
    from gpv_pose_core.geometry import recover_pose as recover
    from gpv_pose_core.model.checkpoints import load_network as loader

    assert PoseEstimator is estimator_class and load_network is loader
    assert CATEGORIES is categories_list and recover_pose is recover
    import gpv_pose_core

    for name in gpv_pose_core.__all__:
        assert getattr(gpv_pose_core, name) is not None, name
    assert set(gpv_pose_core._LAZY) <= set(gpv_pose_core.__all__)
    with pytest.raises(AttributeError, match="no attribute 'nothing_here'"):
        gpv_pose_core.nothing_here  # noqa: B018


def test_importing_categories_stays_light() -> None:
    code = "import sys, gpv_pose_core.categories; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=REPO, check=True).stdout.strip()
    assert out == "False"


def test_no_import_cycles(graph: dict[str, set[str]]) -> None:
    # A package's __init__ runs before its submodules; edges into an __init__ from its own
    # submodules are not cycles of the kind that break imports, so leave package inits out.
    packages = {name for name, path in _modules().items() if path.name == "__init__.py"}
    edges = {n: _internal(graph, n) - packages for n in graph if n not in packages}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for dep in sorted(edges.get(node, ())):
            if state.get(dep) == 1:
                cycle = stack[stack.index(dep):] + [dep]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if dep not in state:
                visit(dep)
        stack.pop()
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node)


@pytest.mark.parametrize(
    ("room", "forbidden"),
    [
        ("gpv_pose_core", ("gpv_pose_ros", "msg_adapters", "rclpy", "rosbags")),
        ("gpv_pose_core.model", ("gpv_pose_core.training", "gpv_pose_core.data",
                                 "gpv_pose_core.evaluation")),
        ("gpv_pose_core.data", ("gpv_pose_core.training", "gpv_pose_core.evaluation")),
        ("gpv_pose_core.evaluation", ("gpv_pose_core.training",)),
        # the steps after the network are numpy on points: no torch, no network, no estimator
        ("gpv_pose_core.refinement", ("torch", "gpv_pose_core.model", "gpv_pose_core.training",
                                      "gpv_pose_core.data", "gpv_pose_core.evaluation",
                                      "gpv_pose_core.estimator")),
        ("msg_adapters", ("gpv_pose_ros", "rclpy")),
    ],
)
def test_dependencies_run_one_way(graph, room: str, forbidden: tuple[str, ...]) -> None:
    bad = [
        f"{name} imports {dep}"
        for name, deps in graph.items()
        if name == room or name.startswith(room + ".")
        for dep in deps
        if any(dep == f or dep.startswith(f + ".") for f in forbidden)
    ]
    assert not bad, "\n".join(bad)


def test_top_level_holds_only_the_first_imports() -> None:
    top = sorted(p.stem for p in (REPO / "gpv_pose_core").glob("*.py"))
    # the estimator and its numpy steps: sampling -> (network) -> geometry -> refinement/
    assert top == ["__init__", "categories", "estimator", "geometry", "rotations", "sampling"]
    rooms = sorted(p.name for p in (REPO / "gpv_pose_core").iterdir()
                   if p.is_dir() and p.name != "__pycache__")
    assert rooms == ["data", "evaluation", "model", "refinement", "training"]
    steps = sorted(p.stem for p in (REPO / "gpv_pose_core" / "refinement").glob("*.py"))
    assert steps == ["__init__", "axis", "box", "checks", "faces", "handle", "heading", "laptop",
                     "planes", "up"]
