"""The reward network's update with its gradient penalty: TwiceDifferentiableConv2d against nn.Conv2d's double backward.

    python bench/gradient_penalty.py [--variants baseline,rm-nl-nl] [--batch 128] [--repeats 8] [--threads 2]

One discriminator update as ``Learner.discriminator_update`` makes it (binary cross-entropy on ``batch`` agent and
``batch`` expert stacks, the gradient penalty on ``batch`` interpolates, one backward; float32, channels_last,
random uint8 stacks), timed two ways in one process, alternating: the reward network as built
(``TwiceDifferentiableConv2d``: the gradient of the input gradient by the ordinary convolution kernels), and the
same network computing its five convolutions with ``nn.Conv2d``'s own method (PyTorch's built-in double
backward). Prints the best and median milliseconds of each, the ratio, and the largest relative difference
between the two parameter gradients.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch
from torch import nn
from torch.nn.utils import parametrize

from rm_discriminator.core.gail import discriminator_loss, gradient_penalty
from rm_discriminator.core.reward_net import build_discriminator
from rm_discriminator.core.twice_differentiable import with_builtin_double_backward

NU = 10.0
"""Weight of the gradient penalty (LearnerConfig.nu's default)."""


def update(disc: nn.Module, agent: torch.Tensor, expert: torch.Tensor, seed: int = 0) -> list[torch.Tensor]:
    """One BCE + gradient-penalty backward of ``disc``; its parameter gradients."""
    b = agent.shape[0]
    disc.zero_grad(set_to_none=True)
    with parametrize.cached():
        logits = disc(torch.cat([agent, expert]))
        loss, _ = discriminator_loss(logits[:b], logits[b:])
        gp, _ = gradient_penalty(disc, expert, agent, generator=torch.Generator().manual_seed(seed))
        (loss + NU * gp).backward()
    return [p.grad for p in disc.parameters() if p.grad is not None]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--variants", default="baseline,rm-nl-nl")
    parser.add_argument("--batch", type=int, default=128, help="agent (and expert) stacks per update")
    parser.add_argument("--repeats", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    stacks = [
        torch.randint(0, 256, (args.batch, 4, 84, 84), generator=g, dtype=torch.uint8).contiguous(
            memory_format=torch.channels_last
        )
        for _ in range(2)
    ]
    print(f"discriminator update, batch {args.batch}+{args.batch}, threads {args.threads} (ms)")
    print(f"{'variant':10} {'double backward':22} {'best':>8} {'median':>8} {'x builtin':>10}")
    for variant in [v for v in args.variants.split(",") if v]:
        torch.manual_seed(0)
        fast = build_discriminator(variant, 4).to(memory_format=torch.channels_last)
        nets = {"TwiceDifferentiable": fast, "builtin (nn.Conv2d)": with_builtin_double_backward(fast)}
        grads = {name: [t.clone() for t in update(copy.deepcopy(net), *stacks)] for name, net in nets.items()}
        a, b = (torch.cat([t.flatten() for t in v]) for v in grads.values())
        rel = float((a - b).norm() / b.norm())
        times: dict[str, list[float]] = {name: [] for name in nets}
        for net in nets.values():
            update(net, *stacks)  # warm-up
        for _ in range(args.repeats):
            for name, net in nets.items():
                t0 = time.perf_counter()
                update(net, *stacks)
                times[name].append(time.perf_counter() - t0)
        builtin = min(times["builtin (nn.Conv2d)"])
        for name, ts in times.items():
            print(
                f"{variant:10} {name:22} {min(ts) * 1e3:8.1f} {statistics.median(ts) * 1e3:8.1f} "
                f"{builtin / min(ts):9.2f}x"
            )
        print(f"{variant:10} gradients: relative difference {rel:.1e}")


if __name__ == "__main__":
    main()
