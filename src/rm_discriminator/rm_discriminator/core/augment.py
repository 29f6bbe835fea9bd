"""Random-shift augmentation of stacked states (DrQ, Kostrikov et al. 2020; RAD, Laskin et al. 2020).

Beyond the paper, off by default (``LearnerConfig.augment = "none"``): ``reward`` shifts the reward network's
inputs (agent and expert stacks alike, before the gradient penalty interpolates between them), ``policy`` the
states of PPO's policy/value minibatches, ``all`` both.

:func:`random_shift` pads each stacked state by ``pad`` pixels, replicating its border, and crops a random
``H x W`` window back out, i.e. it translates the image by up to ``pad`` pixels in each direction. All ``C*k``
channels of one stack (its k frames) get the same shift, so that the motion between the frames is kept; every
stack of a batch gets its own. It is computed by indexing (the clamped source row and column of every output
pixel), so uint8 stays uint8 and nothing is rounded.
"""

from __future__ import annotations

import torch

DEFAULT_PAD = 4
"""Pixels of replicate padding (DrQ / RAD on 84x84 frames: 4)."""


def random_shift(stacks: torch.Tensor, generator: torch.Generator, pad: int = DEFAULT_PAD) -> torch.Tensor:
    """Shift every stacked state of ``stacks (N, C*k, H, W)`` by its own random offset in [-pad, pad]^2.

    Equivalent to replicate-padding by ``pad`` and cropping a uniformly drawn ``H x W`` window (one per stack,
    the same for all its channels). Returns a new tensor of the same shape, dtype, device and memory format;
    ``generator`` (on the device of ``stacks``) draws the offsets: 2 integers per stack.
    """
    if stacks.dim() != 4:
        raise ValueError(
            f"random_shift: stacks of shape {tuple(stacks.shape)}; expected (N, C*k, H, W) stacked states"
        )
    if not isinstance(generator, torch.Generator):
        raise TypeError(
            f"random_shift: generator {generator!r}; expected a torch.Generator (the caller's own stream)"
        )
    if pad < 0:
        raise ValueError(f"random_shift: pad {pad!r}; expected an integer >= 0")
    n, _, h, w = stacks.shape
    device = stacks.device
    shifts = torch.randint(0, 2 * pad + 1, (n, 2), generator=generator, device=device) - pad  # (N, 2): dy, dx
    rows = (torch.arange(h, device=device)[None, :] + shifts[:, :1]).clamp_(0, h - 1)  # (N, H)
    cols = (torch.arange(w, device=device)[None, :] + shifts[:, 1:]).clamp_(0, w - 1)  # (N, W)
    batch = torch.arange(n, device=device)[:, None, None, None]  # (N, 1, 1, 1)
    chans = torch.arange(stacks.shape[1], device=device)[None, :, None, None]  # (1, C*k, 1, 1)
    shifted = stacks[batch, chans, rows[:, None, :, None], cols[:, None, None, :]]  # (N, C*k, H, W)
    out = torch.empty_like(stacks)  # the input's memory format (channels_last stays channels_last)
    out.copy_(shifted)
    return out
