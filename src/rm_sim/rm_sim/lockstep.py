"""Lockstep matching: what the simulator does with an action tagged ``(ep, t)`` for one environment (pure).

An environment steps once per action whose ``(ep, t)`` is its current frame's while that frame waits for its
action. Anything else is ignored, as a *duplicate* (the action just applied, or the current frame's once it is
taken or is terminal) or as *out of date*: an *older* frame, or a *future* one that does not exist yet.
``(ep, t)`` order is episode first, then step (a later episode's ``t=0`` is newer than any earlier step).
"""

from __future__ import annotations

TAKE = "take"
"""Step the environment with this action."""
DUPLICATE = "duplicate"
"""The action of this frame was already taken (or the frame takes none): ignore, count ``actions_duplicate``."""
OLDER = "older"
"""A frame before the current one: ignore, count ``actions_out_of_date``."""
FUTURE = "future"
"""A frame that does not exist yet: ignore, count ``actions_out_of_date``."""


def match_action(
    key: tuple[int, int],
    current: tuple[int, int],
    accepting: bool,
    last_applied: tuple[int, int] | None,
) -> str:
    """The verdict on an action for frame ``key = (ep, t)``: ``TAKE``, ``DUPLICATE``, ``OLDER`` or ``FUTURE``.

    Args:
        key: ``(ep, t)`` of the action's tag.
        current: ``(ep, t)`` of the environment's current frame.
        accepting: the current frame still waits for its action (False once taken, or for a terminal frame).
        last_applied: ``(ep, t)`` of the last action applied to this environment (None before the first).
    """
    if key == current:
        return TAKE if accepting else DUPLICATE
    if key == last_applied:
        return DUPLICATE
    return OLDER if key < current else FUTURE
