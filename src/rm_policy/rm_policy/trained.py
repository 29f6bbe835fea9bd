"""A trained policy read from a learner checkpoint (or a run folder): its actor, environment, k and colors.

Used by evaluation, reports and the policy's deploy mode (``rm_policy.deploy``). The checkpoint file is read
through ``rm_msgs_py.run_folder`` (safetensors + JSON; nothing is unpickled); the actor is built by
``rm_policy.variants.build_actor`` exactly as the learner builds it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import yaml

from rm_msgs_py.run_folder import CHECKPOINTS, RUN_CONFIG, latest_checkpoint, load_checkpoint
from rm_policy.loading import StateDictMismatch, load_state_dict_checked
from rm_policy.variants import build_actor


class PolicyLoadError(ValueError):
    """A checkpoint (or run folder) that holds no policy this code can build."""


@dataclass(frozen=True)
class PolicyShape:
    """What builds the actor, from a checkpoint's ``learner_config`` (validated when the checkpoint was written)."""

    policy_arch: str
    """The plain-RL arch, or the variant (the name given to ``build_actor``)."""
    k: int
    """Frames per stacked state."""
    colors: int
    """Channels per frame."""

    @property
    def in_channels(self) -> int:
        """Input channels of the actor: colors x k."""
        return self.colors * self.k

    @classmethod
    def of(cls, learner_config: dict[str, Any], ckpt: Path) -> PolicyShape:
        try:
            arch = str(learner_config.get("arch") or learner_config["variant"])
            return cls(arch, int(learner_config["k"]), int(learner_config["colors"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise PolicyLoadError(
                f"checkpoint {ckpt}: its learner_config lacks {exc}: expected a learner checkpoint (variant, k, colors)"
            ) from None


@dataclass
class LoadedPolicy:
    """A policy read from a learner checkpoint."""

    actor: Any
    """The ``rm_policy.nets.Actor`` (eval mode)."""
    env_id: str
    """Environment the policy was trained on."""
    k: int
    """Frames per stacked state."""
    colors: int
    """Channels per frame."""
    variant: str
    """Variant (or plain-RL arch) of the policy network."""
    checkpoint: Path
    """The checkpoint file."""
    global_step: int
    """Environment steps of training when the checkpoint was written (-1 unknown)."""
    run_dir: Path | None
    """The run folder the checkpoint belongs to, if it is in one."""


def resolve_checkpoint(path: str | Path) -> tuple[Path, Path | None]:
    """``(checkpoint file, run folder or None)`` of a checkpoint file or a run folder (its latest checkpoint)."""
    p = Path(path)
    if p.is_dir():
        ckpt = latest_checkpoint(p / CHECKPOINTS) or latest_checkpoint(p)
        if ckpt is None:
            raise PolicyLoadError(
                f"no checkpoint in {p}: expected a run folder of run_system.py with checkpoints/iter_*.safetensors, "
                "or the path of a checkpoint file"
            )
        return ckpt, (p if (p / CHECKPOINTS).is_dir() else None)
    if not p.is_file():
        raise PolicyLoadError(
            f"no such checkpoint {str(p)!r}: expected a checkpoint file (checkpoints/iter_*.safetensors) or a run folder"
        )
    run = p.parent.parent if p.parent.name == CHECKPOINTS else None
    return p, run


def load_policy(path: str | Path, device: str = "cpu", env_id: str = "") -> LoadedPolicy:
    """Build the actor of a learner checkpoint and load its weights (safetensors; nothing is unpickled)."""
    ckpt, run_dir = resolve_checkpoint(path)
    tensors, meta = load_checkpoint(ckpt, device="cpu")
    cfg = PolicyShape.of(meta.get("learner_config") or {}, ckpt)
    extra = meta.get("extra") or {}
    env = env_id or extra.get("env_id") or _run_env(run_dir)
    if not env:
        raise PolicyLoadError(
            f"checkpoint {ckpt} does not say which environment it was trained on: pass --env ENV_ID"
        )
    actor = build_actor(cfg.policy_arch, cfg.in_channels, int(meta["action_dim"]))
    sd = {k[len("actor.") :]: v for k, v in tensors.items() if k.startswith("actor.")}
    try:
        load_state_dict_checked(actor, sd)
    except StateDictMismatch as exc:
        raise PolicyLoadError(
            f"checkpoint {ckpt}: the actor weights do not fit a {cfg.policy_arch} policy with k={cfg.k}, "
            f"colors={cfg.colors} ({exc}); expected a learner checkpoint"
        ) from None
    actor = actor.to(torch.device(device)).eval()
    # run_system checkpoints carry the system's global step; others (rm_discriminator.experiments.rl) the learner's counter
    steps = extra.get("global_step", (meta.get("counters") or {}).get("env_steps", -1))
    return LoadedPolicy(actor, str(env), cfg.k, cfg.colors, cfg.policy_arch, ckpt, int(steps), run_dir)


def _run_env(run_dir: Path | None) -> str:
    if run_dir is None or not (run_dir / RUN_CONFIG).is_file():
        return ""
    data = yaml.safe_load((run_dir / RUN_CONFIG).read_text()) or {}
    return str(data.get("env", "")) if isinstance(data, dict) else ""
