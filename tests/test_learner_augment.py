"""rm_discriminator.core.augment: the random shift of stacked states (shape, dtype, one shift per stack, equal to
replicate padding + crop), and its use in the learner: off by default, its own RNG stream, bit-identical results
when off, and a real effect on the reward network (augment reward) and on PPO (augment all)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from rm_discriminator.core.augment import random_shift
from rm_discriminator.core.checkpoint import load_learner, save_learner
from rm_discriminator.core.config import LearnerConfig
from rm_discriminator.core.learner import Learner
from rm_msgs_py.config import from_dict, to_dict
from rm_msgs_py.errors import ConfigError
from tests.test_learner import ACTION_DIM, flat_params, random_rollout, random_sampler, tiny_config, tiny_ppo


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def stacks(n: int = 16, c: int = 4, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.from_numpy(rng.integers(0, 256, (n, c, 84, 84), dtype=np.uint8))


def reference_crops(x: torch.Tensor, pad: int = 4) -> dict[tuple[int, int], torch.Tensor]:
    """Every (dy, dx) -> replicate pad by ``pad`` then the crop at (pad + dy, pad + dx), in float."""
    padded = F.pad(x.float(), (pad, pad, pad, pad), mode="replicate")
    h, w = x.shape[-2:]
    return {
        (dy, dx): padded[..., pad + dy : pad + dy + h, pad + dx : pad + dx + w]
        for dy in range(-pad, pad + 1)
        for dx in range(-pad, pad + 1)
    }


def test_random_shift_keeps_shape_dtype_device_and_memory_format():
    x = stacks()
    y = random_shift(x, gen())
    assert y.shape == x.shape and y.dtype == torch.uint8 and y.device == x.device and y.is_contiguous()
    cl = x.contiguous(memory_format=torch.channels_last)
    y_cl = random_shift(cl, gen())
    assert y_cl.is_contiguous(memory_format=torch.channels_last) and not y_cl.is_contiguous()
    torch.testing.assert_close(y_cl, y, rtol=0, atol=0)  # the same shifts, whatever the layout
    f = random_shift(x.float() / 255, gen())
    assert f.dtype == torch.float32 and f.shape == x.shape


def test_one_shift_per_stack_equal_to_replicate_pad_then_crop():
    x = stacks(n=32, c=4, seed=3)
    y = random_shift(x, gen(7)).float()
    seen = set()
    for i in range(x.shape[0]):
        crops = reference_crops(x[i : i + 1])
        # the shift that reproduces the first frame of the stack reproduces all k frames (channels) of it
        match = [s for s, c in crops.items() if torch.equal(c[0, 0], y[i, 0])]
        assert len(match) == 1, (i, match)
        assert torch.equal(crops[match[0]][0], y[i]), f"stack {i}: channels shifted differently"
        seen.add(match[0])
    assert len(seen) > 10, seen  # each stack draws its own shift (81 possible)
    assert max(max(abs(dy), abs(dx)) for dy, dx in seen) <= 4


def test_random_shift_is_reproducible_from_its_generator_and_changes_the_pixels():
    x = stacks()
    assert torch.equal(random_shift(x, gen(5)), random_shift(x, gen(5)))
    assert not torch.equal(random_shift(x, gen(5)), random_shift(x, gen(6)))
    assert torch.equal(random_shift(x, gen(5), pad=0), x)


def test_random_shift_errors_are_clear():
    with pytest.raises(ValueError, match=r"stacks of shape \(4, 84, 84\); expected \(N, C\*k, H, W\)"):
        random_shift(torch.zeros(4, 84, 84, dtype=torch.uint8), gen())
    with pytest.raises(TypeError, match="expected a torch.Generator"):
        random_shift(stacks(), None)


def test_augment_is_off_by_default_and_validated():
    assert LearnerConfig().augment == "none"
    assert from_dict(LearnerConfig, {"augment": "all"}, source="test").augment == "all"  # a YAML key
    with pytest.raises(
        ConfigError, match=r"invalid augment 'shift': expected one of none, reward, policy, all"
    ):
        LearnerConfig(augment="shift")
    with pytest.raises(
        ConfigError, match=r"invalid augment 'reward' with reward_mode 'env'.*use augment policy"
    ):
        LearnerConfig(augment="reward", reward_mode="env")
    assert LearnerConfig().augment_pad == 4
    for bad in (-1, 43, 2.5):
        with pytest.raises(
            ConfigError, match=r"invalid augment_pad .*expected an integer number of pixels in \[0, 42\]"
        ):
            LearnerConfig(augment_pad=bad)


def test_the_learner_shifts_by_up_to_its_augment_pad():
    """A stack with one bright pixel at the centre: the learner's shifts move it by at most augment_pad, and a
    pad of 12 moves it further than 4 ever can."""
    stacks = torch.zeros(256, 4, 84, 84, dtype=torch.uint8)
    stacks[:, :, 42, 42] = 255
    for pad in (4, 12):
        learner = Learner(tiny_config(augment="reward", augment_pad=pad), ACTION_DIM, tiny_ppo())
        shifted = learner.augment(stacks)
        rows, cols = (shifted[:, 0] == 255).nonzero()[:, 1:].T
        assert (rows - 42).abs().max() == pad and (cols - 42).abs().max() == pad


def rng_streams(learner: Learner) -> tuple:
    return (
        str(learner.rng.bit_generator.state),
        learner.torch_generator.get_state(),
        learner.device_generator.get_state(),
    )


def test_augment_none_is_bit_identical_and_draws_from_no_stream():
    torch.manual_seed(123)
    global_before = torch.get_rng_state()
    default = Learner(tiny_config(), ACTION_DIM, tiny_ppo())
    assert default.augment_generator is None  # random_shift refuses a missing generator: it is never called
    m_default = default.update(random_rollout(1), random_sampler(2))
    assert torch.equal(torch.get_rng_state(), global_before)  # nothing drew from torch's global RNG
    explicit_cfg = from_dict(LearnerConfig, {**to_dict(tiny_config()), "augment": "none"}, source="test")
    explicit = Learner(explicit_cfg, ACTION_DIM, tiny_ppo())
    m_explicit = explicit.update(random_rollout(1), random_sampler(2))

    def results(m: dict) -> dict:  # everything but the wall-clock timings
        timing = ("charts/learner_seconds", "charts/learner_steps_per_s")
        return {k: v for k, v in m.items() if k not in timing and not k.startswith("time/")}

    assert results(m_default) == results(m_explicit) and "losses/disc_bce" in results(m_default)
    assert torch.equal(flat_params(default), flat_params(explicit))
    for a, b in zip(rng_streams(default), rng_streams(explicit), strict=True):
        assert a == b if isinstance(a, str) else torch.equal(a, b)


@pytest.mark.parametrize("mode", ["reward", "policy", "all"])
def test_augment_changes_the_update_from_its_own_stream_only(mode):
    off = Learner(tiny_config(), ACTION_DIM, tiny_ppo())
    on = Learner(tiny_config(augment=mode), ACTION_DIM, tiny_ppo())
    assert torch.equal(flat_params(off), flat_params(on))  # the same start
    aug_before = on.augment_generator.get_state()
    m_off = off.update(random_rollout(1), random_sampler(2))
    m_on = on.update(random_rollout(1), random_sampler(2))
    assert not torch.equal(on.augment_generator.get_state(), aug_before)
    # the minibatches, the gradient penalty's interpolation and the actions drew exactly as without augmentation
    for a, b in zip(rng_streams(off), rng_streams(on), strict=True):
        assert a == b if isinstance(a, str) else torch.equal(a, b)
    disc_off = torch.cat([p.flatten() for p in off.disc.parameters()])
    disc_on = torch.cat([p.flatten() for p in on.disc.parameters()])
    if mode == "policy":
        # the reward network saw the stacks as they are, so it and the rewards are those of augment none
        assert m_on["losses/disc_bce"] == m_off["losses/disc_bce"] and torch.equal(disc_off, disc_on)
        assert m_on["reward/mean"] == m_off["reward/mean"]
    else:
        assert m_on["losses/disc_bce"] != m_off["losses/disc_bce"]  # the reward network saw shifted stacks
        assert not torch.equal(disc_off, disc_on)
    if mode == "reward":
        return
    # with the same rewards the policy/value minibatches alone differ: compare against augment reward / none
    same_rewards = Learner(tiny_config(augment="reward" if mode == "all" else "none"), ACTION_DIM, tiny_ppo())
    m_same = same_rewards.update(random_rollout(1), random_sampler(2))
    assert m_same["losses/disc_bce"] == m_on["losses/disc_bce"]
    assert m_same["ppo/value_loss"] != m_on["ppo/value_loss"]
    actor_same = torch.cat([p.flatten() for p in same_rewards.actor.parameters()])
    actor_on = torch.cat([p.flatten() for p in on.actor.parameters()])
    assert not torch.equal(actor_same, actor_on)


def test_checkpoint_keeps_the_augment_stream(tmp_path):
    a = Learner(tiny_config(augment="reward"), ACTION_DIM, tiny_ppo())
    a.update(random_rollout(1), random_sampler(2))
    save_learner(tmp_path / "c.safetensors", a)
    b, _ = load_learner(tmp_path / "c.safetensors", device="cpu")
    assert b.config.augment == "reward" and torch.equal(
        b.augment_generator.get_state(), a.augment_generator.get_state()
    )
    a.update(random_rollout(3), random_sampler(4))
    b.update(random_rollout(3), random_sampler(4))
    assert torch.equal(flat_params(a), flat_params(b))
