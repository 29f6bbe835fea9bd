#!/usr/bin/env python3
"""Relational Mimic as a ROS 2 system: ``python run_system.py [--help]``.

Starts the simulator, policy and learner nodes as separate processes on an isolated ROS_DOMAIN_ID, supervises
them, shows progress and stops them cleanly (Ctrl-C or end of the budget) with a final checkpoint. The code
lives in ``rm_discriminator.rm_system``; this file only makes sure the project's interpreter runs it.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path


def _reexec_with_venv() -> None:
    """Started with a system python without rclpy? Re-run with ``.venv/bin/python`` next to this file."""
    try:
        import rclpy  # noqa: F401
    except ImportError:
        venv = Path(__file__).resolve().parent / ".venv"
        venv_python = venv / "bin" / "python"
        # compare prefixes, not interpreters: a venv's python is a symlink to the very interpreter it was made from
        if venv_python.exists() and Path(sys.prefix).resolve() != venv.resolve():
            os.execv(str(venv_python), [str(venv_python), str(Path(__file__).resolve()), *sys.argv[1:]])
        print(
            "run_system.py: rclpy is not importable and there is no .venv next to this file; "
            "run ./setup.sh first (see README, Quick start)",
            file=sys.stderr,
        )
        raise SystemExit(2) from None


if __name__ == "__main__":
    _reexec_with_venv()
    from rm_discriminator.rm_system import main

    raise SystemExit(main())
