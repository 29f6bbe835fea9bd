"""Gradient averaging across learners (the paper's "4 parallel learners only differing by their random seeds,
using an average of their gradients for every learner update"), with ``torch.distributed``.

Each learner is one process with its own simulator(s), policy and data; before every optimiser step of the
policy, the value and the reward network, the gradients are summed over the learners by one ``all_reduce``
of a flat buffer and divided by the number of learners. Starting from the same parameters (broadcast from rank
0 at start) and applying the same averaged gradients with identical optimisers, the learners' parameters stay
identical while their data differ.

Rendezvous is ``env://`` (``MASTER_ADDR`` / ``MASTER_PORT``, as ``torchrun`` sets them), so learners can run on
several hosts. Backend: ``gloo`` on CPU, ``nccl`` when the learners' device is CUDA. A world of one learner creates
no process group and every function here returns at once (no overhead).
"""

from __future__ import annotations

import datetime
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

from rm_msgs_py.errors import ConfigError

__all__ = [
    "LearnerGroup",
    "average_gradients",
    "broadcast_parameters",
    "common_iteration",
    "init_learners",
    "is_distributed",
    "mean_metrics",
    "shutdown_learners",
    "world_size",
]

BACKENDS = ("auto", "gloo", "nccl")


@dataclass(frozen=True)
class LearnerGroup:
    """Where this learner stands in the group."""

    rank: int
    """This learner's index, 0 .. world_size - 1 (rank 0 publishes, logs and checkpoints)."""
    world_size: int
    """Number of learners averaging their gradients."""
    backend: str | None
    """The torch.distributed backend in use, None for a single learner."""

    @property
    def is_main(self) -> bool:
        """True on rank 0."""
        return self.rank == 0


def is_distributed() -> bool:
    """True when a process group with more than one learner is initialised."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def world_size() -> int:
    """Number of learners (1 without a process group)."""
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def init_learners(
    rank: int,
    world_size: int,
    *,
    backend: str = "auto",
    device: torch.device | str = "cpu",
    master_addr: str | None = None,
    master_port: int | None = None,
    timeout_s: float = 300.0,
) -> LearnerGroup:
    """Join the group of ``world_size`` learners as ``rank`` (``env://`` rendezvous).

    ``master_addr`` / ``master_port`` override the ``MASTER_ADDR`` / ``MASTER_PORT`` environment variables
    (defaults ``127.0.0.1`` and none: the port must be given one way or the other). ``backend="auto"`` takes
    ``nccl`` for a CUDA device, else ``gloo``. With ``world_size == 1`` nothing is initialised.
    """
    if world_size < 1:
        raise ConfigError(f"invalid learners {world_size!r}: expected a number of learners >= 1")
    if not 0 <= rank < world_size:
        raise ConfigError(
            f"invalid learner rank {rank!r}: expected 0 <= rank < {world_size} (the number of learners)"
        )
    if backend not in BACKENDS:
        raise ConfigError(f"invalid backend {backend!r}: expected one of {', '.join(BACKENDS)}")
    if world_size == 1:
        return LearnerGroup(rank=0, world_size=1, backend=None)
    device = torch.device(device)
    if backend == "auto":
        backend = "nccl" if device.type == "cuda" else "gloo"
    if master_addr is not None:
        os.environ["MASTER_ADDR"] = str(master_addr)
    os.environ.setdefault("MASTER_ADDR", "127.0.0.1")
    if master_port is not None:
        os.environ["MASTER_PORT"] = str(int(master_port))
    if "MASTER_PORT" not in os.environ:
        raise ConfigError(
            f"learner {rank} of {world_size}: no rendezvous port; set MASTER_PORT (and MASTER_ADDR for several "
            "hosts) in the environment or pass master_port"
        )
    if backend == "nccl" and device.type == "cuda" and device.index is not None:
        torch.cuda.set_device(device)
    dist.init_process_group(
        backend=backend,
        init_method="env://",
        rank=rank,
        world_size=world_size,
        timeout=datetime.timedelta(seconds=timeout_s),
    )
    return LearnerGroup(rank=rank, world_size=world_size, backend=backend)


def shutdown_learners() -> None:
    """Leave the group (no-op without one)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def _parameters(modules: Iterable[nn.Module]) -> list[nn.Parameter]:
    seen: set[int] = set()
    params = []
    for m in modules:
        for p in m.parameters():
            if p.requires_grad and id(p) not in seen:
                seen.add(id(p))
                params.append(p)
    return params


def average_gradients(modules: Sequence[nn.Module]) -> None:
    """Replace every parameter gradient of ``modules`` by its mean over the learners (one all_reduce).

    Gradients are flattened into one buffer (a parameter without a gradient counts as zeros, so that the buffer
    layout is the same on every learner), summed with ``all_reduce`` and divided by the world size. Use it as
    PPO's ``grad_hook`` and before the discriminator's optimiser step. Returns at once for a single learner.
    """
    if not is_distributed():
        return
    params = _parameters(modules)
    if not params:
        return
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat /= dist.get_world_size()
    offset = 0
    for p in params:
        n = p.numel()
        chunk = flat[offset : offset + n].view_as(p)
        if p.grad is None:
            p.grad = chunk.clone()
        else:
            p.grad.copy_(chunk)
        offset += n


def broadcast_parameters(modules: Sequence[nn.Module], src: int = 0) -> None:
    """Copy rank ``src``'s parameters and buffers to every learner (call once after building the networks)."""
    if not is_distributed():
        return
    for m in modules:
        for t in list(m.parameters()) + list(m.buffers()):
            dist.broadcast(t.data, src=src)


def mean_metrics(metrics: dict[str, float]) -> dict[str, float]:
    """The mean of each metric over the learners (same keys on every learner); identity for one learner."""
    if not is_distributed() or not metrics:
        return metrics
    keys = sorted(metrics)
    device = "cuda" if dist.get_backend() == "nccl" else "cpu"
    t = torch.tensor([float(metrics[k]) for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    t /= dist.get_world_size()
    return dict(zip(keys, t.tolist()))


def common_iteration(iterations: Sequence[int]) -> int | None:
    """The highest of ``iterations`` (this learner's checkpoints) that every learner holds, None if there is none.

    One ``all_gather`` of the last ``MAX_CHECKPOINTS_COMPARED`` iterations of each learner; a learner's folder may
    be on another host. Without a process group: the highest of ``iterations``.
    """
    mine = sorted({int(i) for i in iterations})[-MAX_CHECKPOINTS_COMPARED:]
    if not is_distributed():
        return mine[-1] if mine else None
    device = "cuda" if dist.get_backend() == "nccl" else "cpu"
    t = torch.full((MAX_CHECKPOINTS_COMPARED,), -1, dtype=torch.int64, device=device)  # (N,) -1 = none
    if mine:
        t[: len(mine)] = torch.tensor(mine, dtype=torch.int64)
    gathered = [torch.empty_like(t) for _ in range(dist.get_world_size())]
    dist.all_gather(gathered, t)
    common = set.intersection(*({int(x) for x in g.tolist() if x >= 0} for g in gathered))
    return max(common) if common else None


MAX_CHECKPOINTS_COMPARED = 16
"""How many of its latest checkpoint iterations each learner offers when they agree on where to resume."""
