"""Per-environment, reset-aware frame stacking: :class:`FrameStack` lives in :mod:`rm_sim.framestack` (one home,
so that the simulator's gymnasium face stacks frames exactly as the policy does); this module keeps the name
``rm_policy.framestack.FrameStack`` working."""

from rm_sim.framestack import FrameStack

__all__ = ["FrameStack"]
