"""The package layout: no import goes from a lower package to a higher one, not even a function-local one.

Order: rm_msgs_py < rm_sim < rm_policy < rm_discriminator. Inside rm_discriminator the learning core (``core``)
imports none of its other subpackages, and the learner node imports neither the experiments nor the
orchestrator. Every module's imports are read with ``ast`` (module level, function-local, ``TYPE_CHECKING``).
"""

from __future__ import annotations

import ast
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


def imported_names(path: Path, module: str) -> list[tuple[int, str]]:
    """(line, dotted module name) of every import in ``path``, relative ones resolved against ``module``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base[: len(base) - node.level + (1 if is_pkg else 0)]
                name = ".".join([*base, node.module] if node.module else base)
            else:
                name = node.module or ""
            # ``from pkg import sub`` imports the submodule pkg.sub when it is one
            out += [(node.lineno, f"{name}.{alias.name}") for alias in node.names]
    return out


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
        ("def f():\n    from rm_discriminator.core.learner import Learner\n", "rm_policy.x", "higher package"),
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
