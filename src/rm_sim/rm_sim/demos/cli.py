"""What every demonstration command shares: its exit codes, its error lines and its closing line."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

from rm_msgs_py.errors import ConfigError
from rm_msgs_py.runtime import take_back_ctrl_c
from rm_sim.demos.errors import DemoError

if TYPE_CHECKING:
    from rm_sim.demos.storage import DemoInfo


def run_command(prog: str, body: Callable[[], None]) -> int:
    """Run a command's ``body``: 0 when it returns; a bad file or option is one line and status 2; Ctrl-C is 130
    (the writers leave nothing partial behind); a reader that left the pipe (``... info DIR | head``) is 0."""
    take_back_ctrl_c()
    try:
        body()
    except (DemoError, ConfigError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; nothing was written", file=sys.stderr)
        return 130
    except BrokenPipeError:
        sys.stdout = None
        return 0
    return 0


def wrote(out: str, info: DemoInfo) -> str:
    """The closing line of a command that wrote a demo folder."""
    return f"wrote {out}: {len(info.episodes)} episodes, {info.num_frames} frames, {info.frame_rate_hz:g} Hz"
