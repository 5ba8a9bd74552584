"""Architecture rules: the layer contracts in .importlinter and the size limits.

* Layers: spore_ros > msg_bridge > spore_core; spore_core imports nothing ROS (no msg_bridge,
  spore_ros, rclpy, rosbags, mcap_ros2 or message packages); msg_bridge never imports
  spore_ros. Inside spore_core the refinement path is layered too (refine > agent > icp >
  refiner_api | assessment > scene > objects > frame | geometry, training on top) and imports
  nothing of training, synthesis or datasets. `make test` runs `lint-imports` first; the tests
  here check that the contracts hold on the real tree and that they really fail on an injected
  violation.
* No import circle: no two modules of spore_core, msg_bridge and spore_ros reach each other
  (imports inside functions included).
* Size: no function or method longer than MAX_FUNCTION_LINES in spore_ros/, msg_bridge/ and
  the refinement path of spore_core/ (all of it but the offline OFFLINE_CORE packages); no product
  file longer than MAX_FILE_LINES; spore_ros/node/refiner.py at most MAX_NODE_LINES lines.
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import grimp
import pytest

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / ".importlinter"
PACKAGES = ("spore_core", "msg_bridge", "spore_ros")
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"

MAX_FUNCTION_LINES = 80
MAX_FILE_LINES = 500
MAX_NODE_LINES = 300
OFFLINE_CORE = ("training", "synthesis", "datasets")  # spore_core packages run offline only
NODE_FILE = REPO / "spore_ros" / "node" / "refiner.py"

# contract names, as in .importlinter
CORE = "spore_core imports neither msg_bridge, spore_ros nor any ROS package"
BRIDGE = "msg_bridge does not import spore_ros"
LAYERS = "Layers: spore_ros > msg_bridge > spore_core"
CORE_LAYERS = "spore_core layers: refine > agent > icp > assessment > scene > objects"
OFFLINE = "The refinement path imports no training, synthesis, datasets"


def _lint_imports(root: Path) -> subprocess.CompletedProcess:
    """Run lint-imports on the packages under `root` with `root`/.importlinter."""
    if not LINT_IMPORTS.exists():
        pytest.fail(f"{LINT_IMPORTS} missing: run `make install` (import-linter is in requirements.lock)")
    env = dict(os.environ)
    # the copy in `root` must shadow the editable install of the real tree
    env["PYTHONPATH"] = os.pathsep.join([str(root)] + [p for p in [env.get("PYTHONPATH")] if p])
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache", "--no-logo", str(root / ".importlinter")],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def _copy_tree(dst: Path) -> None:
    for pkg in PACKAGES:
        shutil.copytree(
            REPO / pkg,
            dst / pkg,
            ignore=lambda d, names: [
                n for n in names if n == "__pycache__" or (not n.endswith(".py") and not (Path(d) / n).is_dir())
            ],
        )
    shutil.copy(CONFIG, dst / ".importlinter")


def test_real_tree_keeps_the_import_contracts():
    result = _lint_imports(REPO)
    out = result.stdout + result.stderr
    assert result.returncode == 0, out
    for name in (CORE, BRIDGE, LAYERS, CORE_LAYERS, OFFLINE):
        assert f"{name} KEPT" in out, out


@pytest.mark.parametrize(
    "module, line, broken, kept",
    [
        # the core reaching up into the node layer breaks the core contract and the layers (and
        # the bridge contract too, indirectly, while msg_bridge imports spore_core.geometry)
        ("spore_core/geometry.py", "import spore_ros.params", {CORE, LAYERS}, set()),
        # the core reaching ROS directly, through a namespace package's submodule
        ("spore_core/geometry.py", "from rosbags.typesys import Stores", {CORE}, {BRIDGE, LAYERS}),
        # a lazy import inside a function counts too
        ("spore_core/refiner_api.py", "def _late():\n    import rclpy\n", {CORE}, {BRIDGE, LAYERS}),
        # the bridge reaching up into the node layer
        ("msg_bridge/types.py", "import spore_ros.pipeline", {BRIDGE, LAYERS}, {CORE}),
        # the core reaching up into the bridge
        ("spore_core/metrics.py", "import msg_bridge.poses", {CORE, LAYERS}, {BRIDGE}),
        # the scene reaching up into the learned refiner
        ("spore_core/scene/plane.py", "import spore_core.agent.policy", {CORE_LAYERS}, {CORE, LAYERS, OFFLINE}),
        # the ICP reaching up into the learned refiner that polishes with it, lazily
        (
            "spore_core/icp/batched.py",
            "def _late():\n    import spore_core.agent.refiner\n",
            {CORE_LAYERS},
            {CORE, OFFLINE},
        ),
        # one independent sibling importing the other
        ("spore_core/assessment/scoring.py", "import spore_core.refiner_api", {CORE_LAYERS}, {CORE, OFFLINE}),
        # the learned refiner reaching into training
        ("spore_core/agent/rollout.py", "import spore_core.training.rewards", {CORE_LAYERS, OFFLINE}, {CORE}),
    ],
)
def test_injected_violation_is_caught(tmp_path, module, line, broken, kept):
    _copy_tree(tmp_path)
    target = tmp_path / module
    target.write_text(target.read_text() + "\n" + line + "\n")
    result = _lint_imports(tmp_path)
    out = result.stdout + result.stderr
    assert result.returncode != 0, out
    for name in broken:
        assert f"{name} BROKEN" in out, out
    for name in kept:
        assert f"{name} KEPT" in out, out


# ---------------------------------------------------------------------------------------------
# import circles


def _import_circles(graph: grimp.ImportGraph) -> list[tuple[str, ...]]:
    """Every pair of modules of ``graph`` that reach each other, with the chains both ways."""
    upstream = {m: graph.find_upstream_modules(m) for m in sorted(graph.modules)}
    return [
        graph.find_shortest_chain(a, b) + graph.find_shortest_chain(b, a)[1:]
        for a in upstream
        for b in sorted(upstream[a])
        if a < b and a in upstream.get(b, ())
    ]


def test_no_import_circle_between_modules():
    graph = grimp.build_graph(*PACKAGES, cache_dir=None)
    circles = _import_circles(graph)
    assert not circles, "modules that import each other:\n  " + "\n  ".join(" -> ".join(c) for c in circles)


def test_import_circles_are_found_through_any_chain():
    graph = grimp.ImportGraph()
    for importer, imported in [("p.a", "p.b"), ("p.b", "p.c"), ("p.c", "p.a"), ("p.c", "p.d")]:
        graph.add_import(importer=importer, imported=imported)
    circles = _import_circles(graph)
    assert ("p.a", "p.b", "p.c", "p.a") in circles and len(circles) == 3  # (a, b), (a, c), (b, c); d is not on it
    graph.remove_import(importer="p.c", imported="p.a")
    assert _import_circles(graph) == []


# ---------------------------------------------------------------------------------------------
# size rules


def _product_files() -> list[Path]:
    files = [f for pkg in PACKAGES for f in sorted((REPO / pkg).rglob("*.py"))]
    return [f for f in files if "__pycache__" not in f.parts]


def _size_checked_files() -> list[Path]:
    """The refinement path: spore_ros/, msg_bridge/ and spore_core/ without its offline packages."""
    offline = {REPO / "spore_core" / name for name in OFFLINE_CORE}
    return [f for f in _product_files() if not offline & set(f.parents)]


def _long_functions(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    rel = path.relative_to(REPO)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            # from the `def` line to the last line of the body (decorators not counted)
            length = node.end_lineno - node.lineno + 1
            if length > MAX_FUNCTION_LINES:
                found.append((node.lineno, f"{rel}:{node.lineno} {node.name}() is {length} lines"))
    return [text for _, text in sorted(found)]


def test_size_rules_cover_the_refinement_path():
    files = {f.relative_to(REPO).as_posix() for f in _size_checked_files()}
    assert "spore_ros/node/refiner.py" in files
    assert "spore_core/agent/refiner.py" in files
    assert "spore_core/refiner_api.py" in files
    assert "spore_core/scene/surface_distance.py" in files
    assert not any(name.startswith("spore_core/training/") for name in files)


def test_no_product_file_longer_than_the_limit():
    lengths = {f.relative_to(REPO).as_posix(): len(f.read_text().splitlines()) for f in _product_files()}
    assert "spore_core/training/train.py" in lengths
    offenders = [f"{name} is {n} lines" for name, n in sorted(lengths.items()) if n > MAX_FILE_LINES]
    assert not offenders, f"files longer than {MAX_FILE_LINES} lines:\n  " + "\n  ".join(offenders)


def test_no_function_longer_than_the_limit():
    offenders = [text for path in _size_checked_files() for text in _long_functions(path)]
    assert not offenders, f"functions longer than {MAX_FUNCTION_LINES} lines:\n  " + "\n  ".join(offenders)


def test_node_module_size():
    lines = len(NODE_FILE.read_text().splitlines())
    assert lines <= MAX_NODE_LINES, f"{NODE_FILE.relative_to(REPO)} is {lines} lines (limit {MAX_NODE_LINES})"


def test_the_node_classes_set_no_attribute_rclpy_keeps_for_itself():
    """RefinerParts is mixed into rclpy's Node and LifecycleNode: an attribute of theirs assigned by ours (``_timers``
    once) silently replaces what rclpy's executor reads (that node's timers stopped firing)."""
    import ast
    import inspect
    import re

    import rclpy.lifecycle.node
    import rclpy.node

    def assigned(source: str) -> set[str]:
        return set(re.findall(r"\bself\.(\w+)\s*(?::[^=\n]+)?=", source))

    theirs = assigned(inspect.getsource(rclpy.node)) | assigned(inspect.getsource(rclpy.lifecycle.node))
    ours: set[str] = set()
    for path in ("spore_ros/node/refiner.py", "spore_ros/node/lifecycle.py"):
        tree = ast.parse((REPO / path).read_text())
        ours |= {
            t.attr
            for node in ast.walk(tree)
            if isinstance(node, (ast.Assign, ast.AnnAssign))
            for t in (node.targets if isinstance(node, ast.Assign) else [node.target])
            for t in (t.elts if isinstance(t, ast.Tuple) else [t])
            if isinstance(t, ast.Attribute) and isinstance(t.value, ast.Name) and t.value.id == "self"
        }
    assert "_timers" in theirs and "params" not in theirs
    assert not ours & theirs, sorted(ours & theirs)
