"""Checkpoints of the whole learner state: written atomically, loaded without unpickling.

The file itself (save / read / load, format tag, atomic replace) is ``rm_msgs_py.run_folder``'s; this module maps
a :class:`~rm_discriminator.core.learner.Learner` onto it. One checkpoint is ONE safetensors file: every tensor (policy, value and reward networks with their spectral-norm
vectors, optimiser moments, torch RNG states) as a safetensors tensor, and everything else (configuration,
counters, optimiser hyperparameters, Python / NumPy RNG states, caller's extra state such as normalisation
statistics) as JSON in the file's header metadata under the key ``rm_checkpoint``. One file means one
``os.replace``: a reader sees the old checkpoint or the new one, never a mix. Writing goes to a temporary file in
the same folder, which is flushed and ``fsync``-ed, then renamed over the target (and the folder is fsync-ed).

Loading uses ``safetensors`` (no pickle anywhere); a truncated or corrupt file raises :class:`CheckpointError`
naming the file and the problem. ``python -m json.tool`` is not needed to inspect one: :func:`read_meta` returns
the JSON part without reading the tensors.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rm_discriminator.core.config import LearnerConfig, PPOConfig
from rm_discriminator.core.learner import Learner
from rm_msgs_py.config import from_dict, to_dict
from rm_msgs_py.run_folder import CHECKPOINT_FORMAT as FORMAT
from rm_msgs_py.run_folder import (
    CheckpointError,
    load_checkpoint,
    read_meta,
    save_checkpoint,
)
from rm_policy.loading import StateDictMismatch, check_state_dict

__all__ = [
    "FORMAT",
    "CheckpointError",
    "capture_rng_state",
    "load_checkpoint",
    "load_learner",
    "read_meta",
    "restore_learner",
    "restore_rng_state",
    "save_checkpoint",
    "save_learner",
]

# ------------------------------------------------------------------------------------------------ pieces


def _flatten_optimizer(prefix: str, opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Optimiser state as tensors ``{prefix}.{param_index}.{name}`` plus JSON (param groups, scalar states)."""
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for idx, state in sd["state"].items():
        for name, value in state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{prefix}.{idx}.{name}"] = value
            else:
                scalars.setdefault(str(idx), {})[name] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _unflatten_optimizer(prefix: str, tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state: dict[int, dict[str, Any]] = {}
    head = prefix + "."
    for key, value in tensors.items():
        if key.startswith(head):
            idx, name = key[len(head) :].split(".", 1)
            state.setdefault(int(idx), {})[name] = value
    for idx, values in meta["scalars"].items():
        state.setdefault(int(idx), {}).update(values)
    return {"state": state, "param_groups": meta["param_groups"]}


def capture_rng_state(
    np_rng: np.random.Generator | None = None, generators: dict[str, torch.Generator] | None = None
) -> tuple[dict[str, torch.Tensor], dict]:
    """Python, NumPy (global and ``np_rng``) and torch (global, CUDA, ``generators``) RNG states."""
    tensors = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng.cuda.{i}"] = s
    for name, g in (generators or {}).items():
        tensors[f"rng.gen.{name}"] = g.get_state()
    py_version, py_state, py_gauss = random.getstate()
    np_global = np.random.get_state()  # noqa: NPY002  (the legacy global state third-party code uses)
    meta = {
        "python": [py_version, list(py_state), py_gauss],
        "numpy_global": [np_global[0], np_global[1].tolist(), *np_global[2:]],
        "numpy_generator": np_rng.bit_generator.state if np_rng is not None else None,
    }
    return tensors, meta


def restore_rng_state(
    tensors: dict[str, torch.Tensor],
    meta: dict,
    np_rng: np.random.Generator | None = None,
    generators: dict[str, torch.Generator] | None = None,
) -> None:
    """Inverse of :func:`capture_rng_state`."""
    torch.set_rng_state(tensors["rng.torch"].cpu())
    cuda = [tensors[k].cpu() for k in sorted(k for k in tensors if k.startswith("rng.cuda."))]
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda[: torch.cuda.device_count()])
    for name, g in (generators or {}).items():
        g.set_state(tensors[f"rng.gen.{name}"].cpu())
    version, state, gauss = meta["python"]
    random.setstate((version, tuple(state), gauss))
    g0, keys, *rest = meta["numpy_global"]
    np.random.set_state((g0, np.asarray(keys, dtype=np.uint32), *rest))  # noqa: NPY002
    if np_rng is not None and meta["numpy_generator"] is not None:
        np_rng.bit_generator.state = meta["numpy_generator"]


def _state_in_parameter_layout(opt: torch.optim.Optimizer) -> None:
    """Give every per-parameter state tensor (Adam's moments) its parameter's memory layout. The file stores every
    tensor contiguous, and the fused Adam kernel walks a parameter, its gradient and its moments as flat buffers:
    a channels_last convolution's moments must be channels_last too."""
    for group in opt.param_groups:
        for p in group["params"]:
            state = opt.state.get(p, {})
            for key, value in state.items():
                if (
                    isinstance(value, torch.Tensor)
                    and value.shape == p.shape
                    and value.stride() != p.stride()
                ):
                    state[key] = torch.empty_like(p, dtype=value.dtype).copy_(value)


def _check_optimizer_state(name: str, opt: torch.optim.Optimizer, sd: dict) -> None:
    """Raise ValueError unless ``sd`` fits ``opt``: the same parameter groups and sizes, and every per-parameter
    state tensor (Adam's moments) of its parameter's shape and finite."""
    groups = sd["param_groups"]
    if len(groups) != len(opt.param_groups) or any(
        len(g["params"]) != len(mine["params"]) for g, mine in zip(groups, opt.param_groups)
    ):
        raise ValueError(f"optimiser {name}: parameter groups of other sizes than the learner's")
    params = {i: p for g, mine in zip(groups, opt.param_groups) for i, p in zip(g["params"], mine["params"])}
    for idx, state in sd["state"].items():
        if idx not in params:
            raise ValueError(f"optimiser {name}: state for parameter {idx}, which the learner does not have")
        for key, value in state.items():
            if not isinstance(value, torch.Tensor) or value.dim() == 0:
                continue  # a step counter
            if tuple(value.shape) != tuple(params[idx].shape):
                raise ValueError(
                    f"optimiser {name}: {key} of parameter {idx} is {tuple(value.shape)}, expected "
                    f"{tuple(params[idx].shape)}"
                )
            if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                raise ValueError(f"optimiser {name}: NaN or inf in {key} of parameter {idx}")


def _check_rng_state(tensors: dict[str, torch.Tensor], meta: dict) -> None:
    """Raise KeyError/ValueError unless the RNG part of a checkpoint is complete."""
    for key in ("rng.torch", "rng.gen.torch", "rng.gen.device"):
        if key not in tensors:
            raise KeyError(key)
    if len(meta["python"]) != 3 or len(meta["numpy_global"]) < 2:
        raise ValueError("incomplete Python/NumPy RNG state")


# ------------------------------------------------------------------------------------------------ learner


def save_learner(path: str | Path, learner, extra: dict[str, Any] | None = None) -> Path:
    """Checkpoint everything of a :class:`~rm_discriminator.core.learner.Learner` (+ JSON ``extra``) to ``path``."""
    tensors: dict[str, torch.Tensor] = {}
    meta: dict[str, Any] = {
        "learner_config": to_dict(learner.config),
        "ppo_config": to_dict(learner.ppo_config),
        "action_dim": learner.action_dim,
        "counters": learner.counters(),
        "optimizers": {},
        "extra": extra or {},
    }
    for name, module in (("actor", learner.actor), ("critic", learner.critic), ("disc", learner.disc)):
        if module is not None:
            tensors.update({f"{name}.{k}": v for k, v in module.state_dict().items()})
    for name, opt in learner.optimizers.items():
        t, m = _flatten_optimizer(f"opt.{name}", opt)
        tensors.update(t)
        meta["optimizers"][name] = m
    rng_t, rng_m = capture_rng_state(learner.rng, _learner_generators(learner))
    tensors.update(rng_t)
    meta["rng"] = rng_m
    return save_checkpoint(path, tensors, meta)


def _learner_generators(learner) -> dict[str, torch.Generator]:
    gens = {"torch": learner.torch_generator, "device": learner.device_generator}
    if getattr(learner, "augment_generator", None) is not None:  # LearnerConfig.augment != none
        gens["augment"] = learner.augment_generator
    return gens


def restore_learner(path: str | Path, learner) -> dict[str, Any]:
    """Load the checkpoint at ``path`` into ``learner`` (built with the same configuration); returns ``extra``.

    The tensors are read onto the CPU (the map_location) and copied into the learner's modules and optimisers on
    whatever device it was built for: a checkpoint written on a GPU loads on a CPU-only machine and the other way
    round (the checkpoint's own ``device`` field is not used)."""
    tensors, meta = load_checkpoint(path, device="cpu")  # map_location: CPU, then onto the learner's device

    saved = from_dict(LearnerConfig, meta["learner_config"], source=str(path))
    for key in ("variant", "arch", "reward_mode", "k", "colors", "disc_spectral_norm"):
        if getattr(saved, key) != getattr(learner.config, key):
            raise CheckpointError(
                f"checkpoint {path} was written with {key}={getattr(saved, key)!r} but the learner has "
                f"{key}={getattr(learner.config, key)!r}; build the learner from the checkpoint's configuration "
                "(load_learner) or start a new run"
            )
    if int(meta["action_dim"]) != learner.action_dim:
        raise CheckpointError(
            f"checkpoint {path} has action_dim {meta['action_dim']} but the learner has {learner.action_dim}"
        )
    # all or nothing: every network, optimiser state and RNG state is checked before anything is copied
    try:
        module_sds = {}
        for name, module in (("actor", learner.actor), ("critic", learner.critic), ("disc", learner.disc)):
            if module is None:
                continue
            head = name + "."
            module_sds[name] = sd = {k[len(head) :]: v for k, v in tensors.items() if k.startswith(head)}
            try:
                check_state_dict(module, sd)
            except StateDictMismatch as exc:
                raise ValueError(f"{name}: {exc}") from None
        opt_sds = {
            name: _unflatten_optimizer(f"opt.{name}", tensors, meta["optimizers"][name])
            for name, opt in learner.optimizers.items()
        }
        for name, opt in learner.optimizers.items():
            _check_optimizer_state(name, opt, opt_sds[name])
        _check_rng_state(tensors, meta["rng"])
    except (KeyError, ValueError, TypeError) as exc:
        raise CheckpointError(
            f"checkpoint {path} does not match the learner ({exc}); build the learner from the checkpoint's "
            "configuration (load_learner) or start a new run"
        ) from None
    for name, sd in module_sds.items():
        getattr(learner, name).load_state_dict(sd, strict=True)
    for name, opt in learner.optimizers.items():
        opt.load_state_dict(opt_sds[name])
        _state_in_parameter_layout(opt)
    restore_rng_state(tensors, meta["rng"], learner.rng, _learner_generators(learner))
    learner.set_counters(meta["counters"])
    return meta["extra"]


def load_learner(path: str | Path, device: str | None = None, group=None):
    """A new :class:`~rm_discriminator.core.learner.Learner` built from the checkpoint's configuration and state.

    ``device`` overrides the saved device (e.g. resume a GPU run on CPU). Returns ``(learner, extra)``.
    """

    meta = read_meta(path)
    values = dict(meta["learner_config"])
    if device is not None:
        values["device"] = device
    config = from_dict(LearnerConfig, values, source=str(path))
    ppo = from_dict(PPOConfig, meta["ppo_config"], source=str(path))
    learner = Learner(config, int(meta["action_dim"]), ppo=ppo, group=group)
    extra = restore_learner(path, learner)
    return learner, extra
