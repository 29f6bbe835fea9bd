"""All-or-nothing weight loading: every key, shape, dtype and value is checked before one tensor is copied.

``torch.nn.Module.load_state_dict(strict=True)`` is not atomic: it copies every tensor whose shape fits before
it raises for the ones that do not, so a rejected state dict leaves a half-overwritten network. Every load of
weights from a topic or a file (the policy node's weights, learner checkpoints, evaluation, experts) goes
through :func:`load_state_dict_checked`, which raises :class:`StateDictMismatch` with the network untouched.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

MAX_LISTED = 3
"""Problems of one kind named in the error text (the rest are counted)."""


class StateDictMismatch(ValueError):
    """A state dict that does not fit the network it is loaded into (nothing was copied)."""


def _listed(items: list[str]) -> str:
    head = ", ".join(items[:MAX_LISTED])
    return head + (f" and {len(items) - MAX_LISTED} more" if len(items) > MAX_LISTED else "")


def check_state_dict(
    module: torch.nn.Module, state_dict: Mapping[str, object], *, finite: bool = True
) -> None:
    """Raise :class:`StateDictMismatch` unless ``state_dict`` has exactly ``module``'s keys, each a tensor of
    the same shape and dtype (and, with ``finite``, no NaN or inf in a floating-point tensor)."""
    expected = module.state_dict()
    missing = [k for k in expected if k not in state_dict]
    unexpected = [k for k in state_dict if k not in expected]
    problems = []
    if missing:
        problems.append(f"missing key(s) {_listed(missing)}")
    if unexpected:
        problems.append(f"unexpected key(s) {_listed(unexpected)}")
    wrong_type, wrong_shape, wrong_dtype, not_finite = [], [], [], []
    for key, want in expected.items():
        got = state_dict.get(key)
        if got is None:
            continue
        if not isinstance(got, torch.Tensor):
            wrong_type.append(f"{key} ({type(got).__name__})")
        elif tuple(got.shape) != tuple(want.shape):
            wrong_shape.append(f"{key} {tuple(got.shape)} instead of {tuple(want.shape)}")
        elif got.dtype != want.dtype:
            wrong_dtype.append(f"{key} {got.dtype} instead of {want.dtype}")
        elif finite and got.is_floating_point() and not bool(torch.isfinite(got).all()):
            not_finite.append(key)
    if wrong_type:
        problems.append(f"not a tensor: {_listed(wrong_type)}")
    if wrong_shape:
        problems.append(f"wrong shape: {_listed(wrong_shape)}")
    if wrong_dtype:
        problems.append(f"wrong dtype: {_listed(wrong_dtype)}")
    if not_finite:
        problems.append(f"NaN or inf in {_listed(not_finite)}")
    if problems:
        raise StateDictMismatch("; ".join(problems))


def load_state_dict_checked(
    module: torch.nn.Module, state_dict: Mapping[str, object], *, finite: bool = True
) -> None:
    """Check ``state_dict`` against ``module`` (:func:`check_state_dict`), then copy it in; on a mismatch
    :class:`StateDictMismatch` is raised and ``module`` is unchanged."""
    check_state_dict(module, state_dict, finite=finite)
    module.load_state_dict(dict(state_dict), strict=True)
