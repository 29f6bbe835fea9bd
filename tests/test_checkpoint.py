"""rm_discriminator.core.checkpoint: resume equals the uninterrupted run; atomic writes; corrupt files fail clearly."""

from __future__ import annotations

import json
import random

import numpy as np
import pytest
import torch
from test_learner import ACTION_DIM, flat_params, random_rollout, random_sampler, tiny_config, tiny_ppo

from rm_discriminator.core.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_learner,
    read_meta,
    restore_learner,
    save_checkpoint,
    save_learner,
)
from rm_discriminator.core.learner import Learner


def _optim_moments(learner: Learner) -> torch.Tensor:
    out = []
    for opt in learner.optimizers.values():
        states = opt.state_dict()["state"]
        for idx in sorted(states):
            out += [states[idx]["exp_avg"].flatten(), states[idx]["exp_avg_sq"].flatten()]
    return torch.cat(out)


def test_resume_continues_with_the_same_state(tmp_path):
    """save after one update, load into a fresh learner, one more update == two uninterrupted updates."""
    sampler = random_sampler(2)
    r1, r2 = random_rollout(1), random_rollout(5)
    straight = Learner(tiny_config(), ACTION_DIM, tiny_ppo())
    straight.update(r1, sampler)
    path = save_learner(tmp_path / "ckpt" / "learner.safetensors", straight, extra={"obs_stats": [1.0, 2.0]})
    m_straight = straight.update(r2, sampler)

    # a different process-wide RNG state must not matter: everything the update draws is restored
    torch.manual_seed(123)
    random.seed(5)
    resumed, extra = load_learner(path)
    assert extra == {"obs_stats": [1.0, 2.0]}
    assert resumed.iteration == 1 and resumed.env_steps == r1.num_transitions
    m_resumed = resumed.update(r2, sampler)
    assert torch.equal(flat_params(straight), flat_params(resumed))
    assert torch.equal(_optim_moments(straight), _optim_moments(resumed))
    for key in ("losses/disc_bce", "ppo/policy_loss", "reward/mean", "charts/env_steps"):
        assert m_straight[key] == m_resumed[key]
    assert resumed.iteration == 2
    # spectral-norm power-iteration vectors are part of the state
    u_straight = [b for n, b in straight.disc.named_buffers() if n.endswith("_u")]
    u_resumed = [b for n, b in resumed.disc.named_buffers() if n.endswith("_u")]
    assert u_straight and all(torch.equal(a, b) for a, b in zip(u_straight, u_resumed))


def test_checkpoint_is_safetensors_plus_json_and_written_atomically(tmp_path):
    learner = Learner(tiny_config(reward_mode="constant"), ACTION_DIM, tiny_ppo())
    path = tmp_path / "learner.safetensors"
    save_learner(path, learner)
    first = path.read_bytes()
    meta = read_meta(path)
    assert meta["format"] == "relational-mimic-learner/1"
    assert meta["learner_config"]["reward_mode"] == "constant" and meta["counters"]["iteration"] == 0
    # the file is safetensors: an 8-byte header length, a JSON header naming every tensor, and the JSON part
    n = int.from_bytes(first[:8], "little")
    header = json.loads(first[8 : 8 + n])
    assert set(header["__metadata__"]) == {"rm_checkpoint"}
    assert json.loads(header["__metadata__"]["rm_checkpoint"]) == meta
    names = set(header) - {"__metadata__"}
    assert {f"actor.{k}" for k in learner.actor.state_dict()} | {"rng.torch"} <= names
    assert all(header[f"actor.{k}"]["shape"] == list(v.shape) for k, v in learner.actor.state_dict().items())
    learner.update(random_rollout(1))
    save_learner(path, learner)  # overwrite in place
    assert path.read_bytes() != first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["learner.safetensors"]  # no temporary left behind
    # a failing write leaves the previous checkpoint intact and no temporary file
    with pytest.raises(TypeError):
        save_checkpoint(path, {"x": torch.zeros(2)}, {"bad": object()})
    assert read_meta(path)["counters"]["iteration"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["learner.safetensors"]


def test_truncated_or_corrupt_checkpoint_names_the_file(tmp_path):
    learner = Learner(tiny_config(reward_mode="constant"), ACTION_DIM, tiny_ppo())
    good = save_learner(tmp_path / "good.safetensors", learner)
    data = good.read_bytes()
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"checkpoint .*truncated\.safetensors is corrupt or truncated"):
        load_learner(truncated)
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"\x00" * 5)
    with pytest.raises(CheckpointError, match=r"garbage\.safetensors is corrupt or truncated .*8-byte"):
        load_learner(garbage)
    with pytest.raises(CheckpointError, match=r"missing\.safetensors does not exist"):
        load_learner(tmp_path / "missing.safetensors")
    # a checkpoint of another configuration is refused with the fix
    other = Learner(tiny_config(reward_mode="env"), ACTION_DIM, tiny_ppo())
    with pytest.raises(CheckpointError, match=r"written with reward_mode='constant' but the learner has"):
        restore_learner(good, other)


def test_rng_states_are_restored(tmp_path):
    learner = Learner(tiny_config(reward_mode="constant"), ACTION_DIM, tiny_ppo())
    random.seed(1)
    np.random.seed(2)  # noqa: NPY002
    torch.manual_seed(3)
    path = save_learner(tmp_path / "l.safetensors", learner)
    expected = (random.random(), np.random.random(), torch.rand(1), learner.rng.random())  # noqa: NPY002
    random.seed(9)
    np.random.seed(9)  # noqa: NPY002
    torch.manual_seed(9)
    restore_learner(path, learner)
    got = (random.random(), np.random.random(), torch.rand(1), learner.rng.random())  # noqa: NPY002
    assert got[0] == expected[0] and got[1] == expected[1] and torch.equal(got[2], expected[2])
    assert got[3] == expected[3]


@pytest.mark.parametrize(
    "fault",
    ["disc shape", "critic missing", "actor NaN", "optimiser moment shape", "rng missing"],
)
def test_a_rejected_checkpoint_leaves_the_learner_untouched(tmp_path, fault):
    """restore_learner checks every network, optimiser and RNG state before it copies anything."""
    sampler = random_sampler(2)
    source = Learner(tiny_config(), ACTION_DIM, tiny_ppo())
    source.update(random_rollout(1), sampler)
    tensors, meta = load_checkpoint(save_learner(tmp_path / "good.safetensors", source))
    meta.pop("format")
    disc_key = next(k for k in tensors if k.startswith("disc.") and tensors[k].dim() == 2)
    if fault == "disc shape":
        tensors[disc_key] = torch.zeros(tensors[disc_key].shape[0] + 1, tensors[disc_key].shape[1])
    elif fault == "critic missing":
        tensors.pop(next(k for k in tensors if k.startswith("critic.")))
    elif fault == "actor NaN":
        tensors["actor.mean.bias"] = torch.full_like(tensors["actor.mean.bias"], float("nan"))
    elif fault == "optimiser moment shape":
        key = next(k for k in tensors if k.startswith("opt.") and k.endswith(".exp_avg"))
        tensors[key] = torch.zeros(tensors[key].numel() + 1)
    else:
        tensors.pop("rng.gen.torch")
    bad = save_checkpoint(tmp_path / "bad.safetensors", tensors, meta)
    target = Learner(tiny_config(), ACTION_DIM, tiny_ppo())
    target.update(random_rollout(7), sampler)
    params, moments, counters = flat_params(target), _optim_moments(target), target.counters()
    with pytest.raises(CheckpointError, match=r"bad\.safetensors does not match the learner"):
        restore_learner(bad, target)
    assert torch.equal(flat_params(target), params) and torch.equal(_optim_moments(target), moments)
    assert target.counters() == counters


def test_checkpoint_written_on_another_device_loads_here(tmp_path):
    """The device a checkpoint was written on does not matter (map_location): a checkpoint whose configuration
    says cuda (rewritten here, as a GPU machine would write it) restores into a CPU learner with the same state."""
    from safetensors.torch import load_file

    sampler = random_sampler(2)
    learner = Learner(tiny_config(), ACTION_DIM, tiny_ppo())
    learner.update(random_rollout(1), sampler)
    path = save_learner(tmp_path / "gpu.safetensors", learner)
    meta, tensors = read_meta(path), load_file(str(path))
    meta.pop("format")
    meta["learner_config"]["device"] = "cuda"
    save_checkpoint(path, tensors, meta)
    assert read_meta(path)["learner_config"]["device"] == "cuda"
    here = Learner(tiny_config(), ACTION_DIM, tiny_ppo())
    restore_learner(path, here)
    assert torch.equal(flat_params(learner), flat_params(here))
    assert torch.equal(_optim_moments(learner), _optim_moments(here))
    moved, _ = load_learner(path, device="cpu")
    assert moved.device.type == "cpu" and torch.equal(flat_params(learner), flat_params(moved))
