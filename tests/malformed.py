"""Malformed messages shared by the bad-input tables of the node tests, and the helpers that check a rejection.

Each table row is ``(kind, factory, text)``: the factory makes the message, and the one log line the receiving
node writes for it must contain ``text``.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

SAFETY_S = 60.0  # a guard against a hung node on a loaded machine; nothing here measures time


PIXELS = np.random.default_rng(0).integers(0, 256, size=(1, 84, 84), dtype=np.uint8)


def frame_msg(tag: str, pixels: np.ndarray = PIXELS):
    from rm_msgs_py.convert import frame_to_image

    return frame_to_image(pixels, 0, tag)


def _image(fn, tag="env=0 ep={ep} t=0 status=running"):
    def make(ep):
        msg = frame_msg(tag.format(ep=ep))
        fn(msg)
        return msg

    return make


def _encoding(msg):
    msg.encoding = "bgr8"
    msg.step = msg.width * 3
    msg.data = bytes(msg.step * msg.height)


def _rgb(msg):
    msg.encoding = "rgb8"
    msg.step = msg.width * 3
    msg.data = bytes(msg.step * msg.height)


def _small(msg):
    msg.height = msg.width = msg.step = 64
    msg.data = bytes(64 * 64)


def _short(msg):
    msg.data = bytes(msg.data)[:-84]


def _empty(msg):
    msg.height = msg.width = msg.step = 0
    msg.data = b""


BAD_FRAMES = [  # (kind, factory(ep) -> Image, text the log line must contain)
    ("non-integer ep", lambda ep: frame_msg("env=0 ep=x t=0 status=running"), "ep='x' is not an integer"),
    ("not key=value", lambda ep: frame_msg("env 0"), "token 'env' is not key=value"),
    ("missing t", lambda ep: frame_msg(f"env=0 ep={ep} status=running"), "missing t"),
    ("unknown status", lambda ep: frame_msg(f"env=0 ep={ep} t=0 status=walking"), "status 'walking'"),
    ("negative t", lambda ep: frame_msg(f"env=0 ep={ep} t=-1 status=running"), "t=-1 is negative"),
    ("unsupported encoding", _image(_encoding), "frame encoding 'bgr8': expected 'mono8'"),
    ("wrong colours", _image(_rgb), "has 3 channel(s): expected mono8 (colors=1)"),
    ("wrong size", _image(_small), "frame is 64x64: expected 84x84"),
    ("data shorter than step*height", _image(_short), "expected step*height = 84*84"),
    ("empty", _image(_empty), "image is empty (0x0)"),
]  # fmt: skip


def _joint_state(frame_id: str, effort, names=("hinge",)):
    from sensor_msgs.msg import JointState

    msg = JointState()
    msg.header.frame_id = frame_id
    msg.name = list(names)
    msg.effort = [float(x) for x in effort]
    return msg


OK_ACTION_TAG = "env=0 ep=0 t=0 v=0 logp=0.0"

BAD_ACTIONS = [  # for a 1-actuator environment with 1 env (InvertedPendulum-v5)
    ("wrong size", lambda: _joint_state(OK_ACTION_TAG, [0.0, 0.0], names=()), "action effort has 2 values: expected 1"),
    ("NaN", lambda: _joint_state(OK_ACTION_TAG, [float("nan")]), "action effort contains NaN or inf"),
    ("inf", lambda: _joint_state(OK_ACTION_TAG, [float("-inf")]), "action effort contains NaN or inf"),
    ("empty", lambda: _joint_state(OK_ACTION_TAG, []), "empty effort array: expected 1 values"),
    ("non-integer t", lambda: _joint_state("env=0 ep=0 t=zero v=0 logp=0.0", [0.0]), "t='zero' is not an integer"),
    ("not key=value", lambda: _joint_state("not a tag", [0.0]), "token 'not' is not key=value"),
    ("missing version", lambda: _joint_state("env=0 ep=0 t=0 logp=0.0", [0.0]), "missing v"),
    ("negative version", lambda: _joint_state("env=0 ep=0 t=0 v=-1 logp=0.0", [0.0]), "v=-1 is negative"),
    ("NaN log-probability", lambda: _joint_state("env=0 ep=0 t=0 v=0 logp=nan", [0.0]), "logp is NaN"),
    ("too many joint names", lambda: _joint_state(OK_ACTION_TAG, [0.0], names=("a", "b")), "names 2 joints: expected 1"),
]  # fmt: skip
"""Rows of malformed action messages; the wrong env index is node-specific (its text names the node's range)."""


def wait_for(predicate, what: str) -> None:
    deadline = time.monotonic() + SAFETY_S
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.01)


def assert_one_rejection(count, before: int, capfd, fragment: str, kind: str, markers=("rejected",)) -> None:
    """The counter ``count()`` went from ``before`` up by exactly one, and the captured output has exactly one
    line containing one of ``markers``, and it contains ``fragment``."""
    wait_for(lambda: count() > before, f"the rejection of {kind}")
    time.sleep(0.1)  # a second count for the same message would show up here
    assert count() == before + 1, kind
    err = capfd.readouterr().err
    lines = [line for line in err.splitlines() if any(m in line for m in markers)]
    assert len(lines) == 1 and fragment in lines[0], (
        f"{kind}: expected one log line naming {fragment!r}:\n{err}"
    )
