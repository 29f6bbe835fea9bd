"""Old ``python -m rm_discriminator.<name>`` commands keep working: each old module only forwards to its new home."""

from __future__ import annotations

import runpy
import sys


def forward(old: str, new: str, module_name: str) -> None:
    """Run ``new`` as ``__main__`` when ``old`` is run with ``python -m``; an import of ``old`` names ``new``."""
    if module_name != "__main__":
        raise ImportError(f"{old} moved to {new}: import it from there")
    print(f"note: {old} is now {new} (python -m {new})", file=sys.stderr)
    runpy.run_module(new, run_name="__main__", alter_sys=True)
