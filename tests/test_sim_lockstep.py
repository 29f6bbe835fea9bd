"""The simulator's lockstep matching of actions to frames, case by case (rm_sim.lockstep, pure)."""

from __future__ import annotations

import pytest

from rm_sim.lockstep import DUPLICATE, FUTURE, OLDER, TAKE, match_action

# (action key, current frame, current frame accepting, last applied) -> verdict
CASES = [
    ((3, 5), (3, 5), True, (3, 4), TAKE),  # the current frame's action
    ((0, 0), (0, 0), True, None, TAKE),  # the very first action
    ((4, 0), (4, 0), True, (3, 9), TAKE),  # t=0 of a new episode after the last step of the previous one
    ((3, 5), (3, 5), False, (3, 4), DUPLICATE),  # the current frame's action, already handed to the stepper
    ((3, 9), (3, 9), False, (3, 8), DUPLICATE),  # a terminal frame takes no action
    ((3, 4), (3, 5), True, (3, 4), DUPLICATE),  # the action just applied, sent again
    ((3, 9), (4, 0), True, (3, 9), DUPLICATE),  # the last action of an episode, sent again after the reset
    ((3, 3), (3, 5), True, (3, 4), OLDER),  # an earlier step of this episode
    (
        (0, 0),
        (1, 0),
        True,
        (0, 7),
        OLDER,
    ),  # ep=0 t=0 after a reset to ep=1: matching on t alone would take it
    ((0, 9), (1, 2), True, (1, 1), OLDER),  # a later t of an earlier episode is still older
    ((3, 6), (3, 5), True, (3, 4), FUTURE),  # a step that does not exist yet
    ((4, 0), (3, 5), True, (3, 4), FUTURE),  # the next episode's first frame before this one ended
    ((2, 5), (1, 5), False, None, FUTURE),  # same t, later episode, before any action was applied
    ((1, 0), (1, 5), False, None, OLDER),  # nothing applied yet: key == last_applied cannot match None
]


@pytest.mark.parametrize("key, current, accepting, last_applied, verdict", CASES)
def test_match_action_verdicts(key, current, accepting, last_applied, verdict):
    def fresh(k):  # a new tuple, as the node builds from each message: equal, never the same object
        return None if k is None else (k[0] + 0, k[1] + 0)

    assert match_action(fresh(key), fresh(current), accepting, fresh(last_applied)) == verdict
