"""The paper's named configurations and the builders that read them (one string selects everything).

Variants (paper, table "Use of relational blocks in the different modules"):

=========== ====== ====== =====
variant     reward policy value
=========== ====== ====== =====
baseline    no     no     no
rm-l-l      yes    no     no
rm-l-nl     yes    no     yes
rm-nl-nl    yes    yes    yes
=========== ====== ====== =====

"yes" means a relational block: the Non-Local agent stack for the policy / value, the self-attentive reward
network for the reward. "no" means the Local agent stack / the reward network without relational blocks.

Plain-RL architectures (paper, RL comparison): ``nature``, ``impala``, ``local``, ``nonlocal``.
``build_actor`` / ``build_critic`` accept either a variant or an architecture name.
"""

from __future__ import annotations

import math

from torch import nn

from rm_msgs_py.errors import ConfigError
from rm_policy.config import ARCHS, VARIANTS, Variant, get_variant
from rm_policy.nets import Actor, AgentStack, Critic, LargeImpala, NatureCNN

__all__ = ["ARCHS", "VARIANTS", "Variant", "build_actor", "build_critic", "build_encoder", "get_variant"]


def build_encoder(arch: str, in_channels: int) -> nn.Module:
    """Perception stack ``arch`` (one of ``ARCHS``) for ``(B, in_channels, 84, 84)`` uint8 inputs."""
    if arch == "nature":
        return NatureCNN(in_channels)
    if arch == "impala":
        return LargeImpala(in_channels)
    if arch in ("local", "nonlocal"):
        return AgentStack(in_channels, relational=arch == "nonlocal")
    raise ConfigError(
        f"unknown architecture {arch!r}: expected one of {', '.join(ARCHS)} "
        f"(or a variant name, one of {', '.join(VARIANTS)}, where a policy or value network is built)"
    )


def _arch_for(name: str, module: str) -> str:
    if name in VARIANTS:
        v = VARIANTS[name]
        return v.policy_arch if module == "policy" else v.value_arch
    if name in ARCHS:
        return name
    raise ConfigError(
        f"unknown variant or architecture {name!r} for the {module} network: expected a variant "
        f"({', '.join(VARIANTS)}) or an architecture ({', '.join(ARCHS)})"
    )


def build_actor(
    name: str,
    in_channels: int,
    action_dim: int,
    log_std_init: float = math.log(0.6),
    state_dependent_std: bool = False,
) -> Actor:
    """Gaussian policy for variant or architecture ``name`` (variants pick Local / Non-Local by ``policy``)."""
    encoder = build_encoder(_arch_for(name, "policy"), in_channels)
    return Actor(encoder, action_dim, log_std_init=log_std_init, state_dependent_std=state_dependent_std)


def build_critic(name: str, in_channels: int) -> Critic:
    """Value network (its own stack) for variant or architecture ``name`` (variants read ``value``)."""
    return Critic(build_encoder(_arch_for(name, "value"), in_channels))
