"""The code of another git revision beside this checkout, for benchmarks that time both in one run."""

from __future__ import annotations

import os
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("rm_msgs_py", "rm_sim", "rm_policy", "rm_discriminator")
"""The project's packages, each under ``src/<name>/`` of a checkout."""


def commit(rev: str) -> str:
    """The commit hash of revision ``rev``; SystemExit when it is not a commit of this repository."""
    found = subprocess.run(
        ["git", "-C", str(REPO), "rev-parse", "--verify", f"{rev}^{{commit}}"], capture_output=True, text=True
    )
    if found.returncode != 0:
        raise SystemExit(f"unknown --baseline-rev {rev!r}: expected a commit of {REPO} (git log --oneline)")
    return found.stdout.strip()


@contextmanager
def worktree(rev: str) -> Iterator[Path]:
    """A temporary detached ``git worktree`` of revision ``rev``, removed afterwards, running in this checkout's
    ``.venv`` (a link: ``run_system.py`` would otherwise set up an environment of its own in the worktree first, a
    minute or two counted in the old code's wall-clock). SystemExit when ``rev`` is not a commit of this
    repository."""
    sha = commit(rev)
    with tempfile.TemporaryDirectory(prefix="rm_baseline_") as tmp:
        tree = Path(tmp) / "baseline"
        subprocess.run(
            ["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree), sha],
            check=True,
            capture_output=True,
        )
        try:
            if (REPO / ".venv").exists():
                (tree / ".venv").symlink_to((REPO / ".venv").resolve())
            yield tree
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)], check=False)


def pythonpath(tree: Path) -> str:
    """PYTHONPATH that imports the project's packages from checkout ``tree``."""
    return os.pathsep.join(str(tree / "src" / p) for p in PACKAGES)
