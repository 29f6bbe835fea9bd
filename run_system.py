#!/usr/bin/env python3
"""Relational Mimic as a ROS 2 system: ``python run_system.py [--help]``.

Starts the simulator, policy and learner nodes as separate processes on an isolated ROS_DOMAIN_ID, supervises
them, shows progress and stops them cleanly (Ctrl-C or end of the budget) with a final checkpoint. The code
lives in ``rm_discriminator.system.orchestrator``; this file only makes sure the project's interpreter runs it (setting up
``.venv`` first when it is missing or out of date).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path


def _setup_then_reexec() -> None:
    """Set up ``.venv`` next to this file if it is missing or out of date (bootstrap.py: the steps of ./setup.sh,
    one progress line each), then re-run with its python unless this already is it."""
    here = Path(__file__).resolve().parent
    sys.path.insert(0, str(here))
    import bootstrap  # standard library only: runs under any python3

    try:
        bootstrap.setup(here, quiet_if_current=True)
    except bootstrap.SetupError as exc:
        print(f"run_system.py: set-up: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    venv = here / ".venv"
    # compare prefixes, not interpreters: a venv's python is a symlink to the very interpreter it was made from
    if Path(sys.prefix).resolve() != venv.resolve():
        venv_python = venv / "bin" / "python"
        os.execv(str(venv_python), [str(venv_python), str(Path(__file__).resolve()), *sys.argv[1:]])


if __name__ == "__main__":
    _setup_then_reexec()
    from rm_discriminator.system.orchestrator import main

    raise SystemExit(main())
