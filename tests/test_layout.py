"""The package layout: no import goes from a lower package to a higher one, not even a function-local one.

Order: rm_msgs_py < rm_sim < rm_policy < rm_discriminator. Inside rm_discriminator the learning core (``core``)
imports none of its other subpackages, and the learner node imports neither the experiments nor the
orchestrator. Every module's imports are read with ``ast`` (module level, function-local, ``TYPE_CHECKING``).
"""

from __future__ import annotations

import ast
import collections
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGES = ("rm_msgs_py", "rm_sim", "rm_policy", "rm_discriminator")
RANK = {name: i for i, name in enumerate(PACKAGES)}
FORBIDDEN_INSIDE = {
    "rm_discriminator.core": (
        "rm_discriminator.node",
        "rm_discriminator.experts",
        "rm_discriminator.experiments",
        "rm_discriminator.system",
    ),
    "rm_discriminator.node": ("rm_discriminator.experiments", "rm_discriminator.system"),
}
"""Subpackage -> the subpackages of the same package it must not import."""


def modules() -> list[tuple[str, Path]]:
    found = []
    for pkg in PACKAGES:
        root = SRC / pkg
        for path in sorted((root / pkg).rglob("*.py")):
            rel = path.relative_to(root).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            found.append((".".join(parts), path))
    return found


def _names(node: ast.Import | ast.ImportFrom, module: str, is_pkg: bool) -> list[str]:
    """The dotted names one import statement imports, a relative one resolved against ``module``."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if node.level:
        base = module.split(".")
        base = base[: len(base) - node.level + (1 if is_pkg else 0)]
        name = ".".join([*base, node.module] if node.module else base)
    else:
        name = node.module or ""
    # ``from pkg import sub`` imports the submodule pkg.sub when it is one
    return [f"{name}.{alias.name}" for alias in node.names]


def imported_names(path: Path, module: str) -> list[tuple[int, str]]:
    """(line, dotted module name) of every import in ``path``, relative ones resolved against ``module``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    return [(node.lineno, name) for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom))
            for name in _names(node, module, is_pkg)]  # fmt: skip


def function_local_imports(path: Path, module: str) -> list[tuple[int, str]]:
    """(line, dotted name) of every import inside a function body of ``path`` (nested functions included)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    found: list[tuple[int, str]] = []

    def visit(node: ast.AST, inside: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if inside and isinstance(child, (ast.Import, ast.ImportFrom)):
                found.extend((child.lineno, name) for name in _names(child, module, is_pkg))
            visit(child, inside or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    visit(tree, False)
    return found


def violations() -> list[str]:
    bad = []
    for module, path in modules():
        for line, name in imported_names(path, module):
            bad += [f"{path.relative_to(SRC)}:{line}: {v}" for v in check_one(module, name)]
    return bad


def test_every_package_is_found() -> None:
    names = {m for m, _ in modules()}
    for expected in ("rm_msgs_py.run_folder", "rm_discriminator.core.learner", "rm_discriminator.node.learner_node",
                     "rm_discriminator.experts.record", "rm_discriminator.experiments.evaluate",
                     "rm_discriminator.system.orchestrator"):  # fmt: skip
        assert expected in names


def test_no_import_goes_up() -> None:
    bad = violations()
    assert not bad, "imports against the layout:\n" + "\n".join(bad)


@pytest.mark.parametrize(
    ("source", "module", "message"),
    [
        (
            "def f():\n    from rm_discriminator.core.learner import Learner\n",
            "rm_policy.x",
            "higher package",
        ),
        ("import rm_policy.nets\n", "rm_sim.x", "higher package"),
        ("from rm_discriminator.system import orchestrator\n", "rm_discriminator.core.y", "must not import"),
        ("from ..experiments import report\n", "rm_discriminator.core.y", "must not import"),
    ],
)
def test_the_check_sees_lazy_and_relative_imports(tmp_path, source, module, message) -> None:
    """The checker itself: a function-local, a plain and a relative import against the layout are each found."""
    pkg = module.split(".")[0]
    path = tmp_path / pkg / pkg / (module.split(".", 1)[1].replace(".", "/") + ".py")
    path.parent.mkdir(parents=True)
    path.write_text(source)
    found = [v for _line, name in imported_names(path, module) for v in check_one(module, name)]
    assert found and message in found[0]


def check_one(module: str, name: str) -> list[str]:
    """What is wrong with ``module`` importing ``name`` (nothing: an empty list)."""
    top, target = module.split(".")[0], name.split(".")[0]
    out = []
    if target in RANK and RANK[target] > RANK[top]:
        out.append(f"{module} imports {name} from the higher package {target}")
    for inside, forbidden in FORBIDDEN_INSIDE.items():
        if module == inside or module.startswith(inside + "."):
            out += [f"{module} imports {name} ({inside} must not import {f})" for f in forbidden
                    if name == f or name.startswith(f + ".")]  # fmt: skip
    return out


LAZY_IMPORTS: dict[str, tuple[str, ...]] = {
    # commands: config + main import nothing heavy; the implementation comes in at one place
    "rm_discriminator.experiments.evaluate": ("rm_discriminator.experiments.evaluation",),
    "rm_discriminator.experiments.report": ("rm_discriminator.experiments.report_plots",),
    "rm_discriminator.experiments.sweep_ray": ("ray",),
    "rm_sim.demos.__main__": ("rm_sim.demos.record.RecordConfig", "rm_sim.demos.record.record",
                              "rm_sim.demos.importer.ImportConfig", "rm_sim.demos.importer.import_demos",
                              "rm_sim.demos.info.InfoConfig", "rm_sim.demos.info.run_info"),
    # run_system.py: ROS, matplotlib, torch and the demo tools only once a run starts (never for --help)
    "rm_discriminator.system.orchestrator": (
        "rm_discriminator.experts.record.default_demos", "rm_sim.demos.read_info", "rclpy",
        "diagnostic_msgs.msg.DiagnosticArray", "rclpy.executors.SingleThreadedExecutor", "rm_msgs_py.qos",
        "rm_msgs_py.convert.diagnostic_to_stats", "matplotlib", "matplotlib.pyplot", "rm_sim.demos.errors.DemoError",
    ),
    "rm_discriminator.system.multihost": ("torch.distributed.TCPStore",),
    # the default demonstrations' cache is looked up without torch; the expert comes in only to record them
    "rm_discriminator.experts.record": ("rm_discriminator.experts.trainer.load_expert",),
    # one accessor per heavy dependency, so that the simulator and the commands' --help stay light
    "rm_msgs_py.convert": ("cv2", "torch", "safetensors.SafetensorError", "safetensors.torch"),
    "rm_msgs_py.run_folder": ("safetensors.SafetensorError", "safetensors.torch"),
    "rm_msgs_py.runtime": ("torch", "domain_coordinator", "rclpy", "rclpy.executors.ExternalShutdownException",
                           "rclpy.executors.MultiThreadedExecutor", "rclpy.executors.SingleThreadedExecutor",
                           "rclpy.experimental.EventsExecutor"),
    "rm_msgs_py.config": ("rcl_interfaces.msg.ParameterDescriptor",),
    "rm_policy.overlay": ("cv2",),
    "rm_policy.attention": ("sensor_msgs.msg.Image",),
    "rm_sim.demos.importer": ("cv2",),
    "rm_sim.demos.defaults": ("rm_sim.render.RenderSettings", "rm_sim.specs.get_spec"),
    "rm_sim.demos.storage": ("mcap.writer.CompressionType", "mcap.writer.Writer", "mcap.reader.make_reader"),
    # a choice made at run time: the GL backend, gymnasium's MuJoCo environments only when a task is built
    "rm_sim.render": ("mujoco.egl.GLContext", "mujoco.osmesa.GLContext"),
    "rm_sim.specs": ("gymnasium.envs.mujoco",),
}  # fmt: skip
"""Module -> the names it may import inside a function (each occurrence listed). Only imports that keep a heavy or
optional dependency (torch, rclpy, OpenCV, MuJoCo, matplotlib, ray, ...) out of a light command or module may be
function-local; anything else goes to the top of the module."""


def lazy_import_differences(
    found: dict[str, list[tuple[int, str]]], allowed: dict[str, tuple[str, ...]]
) -> list[str]:
    """Where the function-local imports ``found`` (module -> (line, name)) differ from ``allowed``."""
    out = []
    for module in sorted(set(found) | set(allowed)):
        lines: dict[str, list[int]] = collections.defaultdict(list)
        for line, name in found.get(module, []):
            lines[name].append(line)
        ok = collections.Counter(allowed.get(module, ()))
        for name in sorted(set(lines) | set(ok)):
            n, m = len(lines[name]), ok[name]
            if n > m:
                out.append(
                    f"{module}: {n} function-local import(s) of {name} (line {', '.join(map(str, lines[name]))}), "
                    f"{m} allowed: move it to the top of the module (or, for a heavy or optional dependency that a "
                    "light command must not load, import it in one place and list it in LAZY_IMPORTS)"
                )
            elif n < m:
                out.append(f"{module}: LAZY_IMPORTS allows {m} of {name}, the module has {n}: drop the entry")
    return out


def test_function_local_imports_are_the_allowed_ones() -> None:
    found = {
        module: imports for module, path in modules() if (imports := function_local_imports(path, module))
    }
    bad = lazy_import_differences(found, LAZY_IMPORTS)
    assert not bad, "function-local imports:\n" + "\n".join(bad)


def test_the_lazy_import_check_sees_a_new_one(tmp_path) -> None:
    """The checker itself: an import in a nested function and a method is found, a module-level one is not, and
    one more than allowed fails with the fix."""
    path = tmp_path / "m.py"
    path.write_text("import os\n\nclass A:\n    def f(self):\n        def g():\n            from . import sub\n"
                    "        import cv2\n        import cv2\n")  # fmt: skip
    found = function_local_imports(path, "pkg.m")
    assert found == [(6, "pkg.sub"), (7, "cv2"), (8, "cv2")]
    assert lazy_import_differences({"pkg.m": found}, {"pkg.m": ("pkg.sub", "cv2", "cv2")}) == []
    bad = lazy_import_differences({"pkg.m": found}, {"pkg.m": ("pkg.sub", "cv2")})
    assert len(bad) == 1 and bad[0].startswith(
        "pkg.m: 2 function-local import(s) of cv2 (line 7, 8), 1 allowed: move"
    )
    assert lazy_import_differences({}, {"pkg.m": ("cv2",)}) == [
        "pkg.m: LAZY_IMPORTS allows 1 of cv2, the module has 0: drop the entry"
    ]
