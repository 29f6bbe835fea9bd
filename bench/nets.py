"""CPU speed of every network: forward and forward+backward+Adam samples/s, fp32 vs channels_last vs bf16.

    python bench/nets.py [--archs nature,impala,local,nonlocal,reward-rm,reward-baseline] [--batches 1,64]
                         [--threads 2] [--seconds 0.5] [--rounds 3] [--k 4] [--colors 1] [--skip-gp]

Every configuration is measured in the same run, the four modes alternating within each of ``--rounds`` rounds
and the best round kept, so the printed ratios against fp32 hold up on a loaded machine; absolute samples/s
depend on the load. A second part checks that bf16
autocast does not distort the discriminator's gradient penalty (rm_discriminator.core.gail.gradient_penalty):
GP value, gradient norm at the interpolates and the GP's parameter gradients, fp32 vs bf16, on one batch.
"""

from __future__ import annotations

import argparse
import time

import torch
from torch import nn

from rm_discriminator.core.reward_net import build_discriminator
from rm_policy.nets import autocast_context, configure_speed
from rm_policy.variants import build_actor

MODES = {
    "fp32": (False, False),
    "channels_last": (True, False),
    "bf16": (False, True),
    "cl+bf16": (True, True),
}
"""Mode name -> (channels_last, bf16 autocast)."""


def build(name: str, in_channels: int) -> nn.Module:
    if name == "reward-rm":
        return build_discriminator("rm-l-l", in_channels)
    if name == "reward-baseline":
        return build_discriminator("baseline", in_channels)
    return build_actor(name, in_channels, action_dim=3)


def loss_of(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    out = module(x)
    if isinstance(out, tuple):  # actor: Gaussian log-likelihood of fixed actions
        mean, log_std = out
        return (((mean - 0.1) / log_std.exp()) ** 2).mean() + log_std.sum()
    return nn.functional.binary_cross_entropy_with_logits(out, torch.ones_like(out))


def rate(fn, batch: int, seconds: float) -> float:
    """Samples/s of ``fn`` (one call = one batch) over at least ``seconds`` and 2 calls."""
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if dt >= seconds and n >= 2:
            return n * batch / dt


def bench_arch(name: str, in_channels: int, batches: list[int], seconds: float, rounds: int) -> dict:
    """Best-of-``rounds`` samples/s per (mode, batch, pass); modes alternate within each round, so that a
    change of machine load hits every mode alike."""
    results: dict = {}
    for batch in batches:
        fns = {}
        for mode, (cl, bf16) in MODES.items():
            torch.manual_seed(0)
            module = configure_speed(build(name, in_channels), channels_last=cl)
            opt = torch.optim.Adam(module.parameters(), lr=1e-4)
            x = torch.randint(0, 256, (batch, in_channels, 84, 84), dtype=torch.uint8)
            if cl:
                x = x.contiguous(memory_format=torch.channels_last)

            def forward(module=module, x=x, bf16=bf16):
                with torch.no_grad(), autocast_context("cpu", bf16):
                    module(x)

            def train(module=module, x=x, bf16=bf16, opt=opt):
                with autocast_context("cpu", bf16):
                    loss = loss_of(module, x)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()

            fns[(mode, "fwd")], fns[(mode, "train")] = forward, train
            forward(), train()  # warm-up (allocations, oneDNN primitive cache)
        for _ in range(rounds):
            for (mode, kind), fn in fns.items():
                r = rate(fn, batch, seconds)
                results[(mode, batch, kind)] = max(r, results.get((mode, batch, kind), 0.0))
    return results


def gp_check(in_channels: int, batch: int = 32) -> None:
    from rm_discriminator.core.gail import gradient_penalty

    torch.manual_seed(0)
    disc = build_discriminator("rm-l-l", in_channels).eval()  # eval: freeze the power iteration for both runs
    expert = torch.randint(0, 256, (batch, in_channels, 84, 84), dtype=torch.uint8)
    agent = torch.randint(0, 256, (batch, in_channels, 84, 84), dtype=torch.uint8)
    out = {}
    for key, bf16, seed in (("fp32", False, 1), ("bf16", True, 1), ("fp32-other-eps", False, 2)):
        disc.zero_grad(set_to_none=True)
        with autocast_context("cpu", bf16):
            gp, stats = gradient_penalty(disc, expert, agent, generator=torch.Generator().manual_seed(seed))
        gp.backward()
        grads = torch.cat([p.grad.flatten() for p in disc.parameters() if p.grad is not None])
        out[key] = (float(gp.detach()), stats["disc/grad_norm"], grads.double())
    (gp32, n32, g32), (gp16, n16, g16) = out["fp32"], out["bf16"]
    cos = float(torch.nn.functional.cosine_similarity(g32, g16, dim=0))
    rel = float((g16 - g32).norm() / g32.norm())
    gpo, no, go = out["fp32-other-eps"]
    rel_noise = float((go - g32).norm() / g32.norm())
    print(f"\ngradient penalty, reward net (RM), batch {batch}, fp32 vs bf16 autocast:")
    print(f"  GP            fp32 {gp32:.6f}   bf16 {gp16:.6f}   rel diff {gp16 / gp32 - 1:+.2%}")
    print(f"  grad norm     fp32 {n32:.6f}   bf16 {n16:.6f}   rel diff {n16 / n32 - 1:+.2%}")
    print(f"  d GP / d omega: cosine(fp32, bf16) {cos:.4f}, relative error {rel:.2%}")
    print(
        f"  for scale, fp32 with other interpolation eps: GP {gpo / gp32 - 1:+.2%}, grad norm {no / n32 - 1:+.2%},"
        f" d GP / d omega relative difference {rel_noise:.2%}"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--archs", default="nature,impala,local,nonlocal,reward-rm,reward-baseline")
    p.add_argument("--batches", default="1,64")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seconds", type=float, default=0.5, help="minimum timing per measurement")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds; the best round is kept")
    p.add_argument("--k", type=int, default=4)
    p.add_argument("--colors", type=int, default=1)
    p.add_argument("--skip-gp", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    in_channels = args.k * args.colors
    batches = [int(b) for b in args.batches.split(",")]
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, input ({in_channels}, 84, 84) uint8"
    )
    print("samples/s (ratio to fp32 in brackets); train = forward + backward + Adam step")
    head = f"{'arch':16s} {'batch':>5s} {'pass':>5s} " + " ".join(f"{m:>18s}" for m in MODES)
    print(head)
    print("-" * len(head))
    for name in args.archs.split(","):
        res = bench_arch(name, in_channels, batches, args.seconds, args.rounds)
        for batch in batches:
            for kind in ("fwd", "train"):
                base = res[("fp32", batch, kind)]
                cells = " ".join(
                    f"{res[(m, batch, kind)]:9.1f} ({res[(m, batch, kind)] / base:4.2f}x)" for m in MODES
                )
                print(f"{name:16s} {batch:5d} {kind:>5s} {cells}", flush=True)
    if not args.skip_gp:
        gp_check(in_channels)


if __name__ == "__main__":
    main()
