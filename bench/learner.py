"""Learner throughput: env-steps/s of learner work for one full Algorithm-1 iteration, per variant, on CPU.

    python bench/learner.py [--variants baseline,rm-l-l,rm-l-nl,rm-nl-nl] [--modes fp32,cl,cl+bf16]
                            [--threads 2] [--c-max 1024] [--repeats 1] [--json]

One iteration = everything :meth:`rm_discriminator.learner.Learner.update` does on a rollout of ``c_max``
transitions with the defaults of LearnerConfig and PPOConfig (paper / ppo-gail-pytorch): V(s_t) over the rollout,
t_max = 1 round of (d_max = 4 discriminator updates on 128 agent + 128 expert stacks with the gradient penalty,
the surrogate reward over the rollout, GAE, g_max = 32 PPO minibatch updates of 128 = 4 epochs). env-steps/s =
c_max / the iteration's wall-clock time. The data are random uint8 stacks (the cost does not depend on the pixels).

The FLOPs of an iteration are counted by ``torch.utils.flop_counter.FlopCounterMode`` (2 x multiply-adds, convs
and matmuls incl. backward and the gradient penalty's double backward; elementwise ops not counted) on one of
each kind of step, multiplied by how many the iteration does; the achieved FLOP/s is compared with the
machine's matmul peak measured in the same run (2048^2 fp32 and bf16 matmuls). Modes: ``fp32`` = float32 in
NCHW layout; ``cl`` = float32 in channels_last layout (the learner's default, LearnerConfig.channels_last);
``bf16`` = NCHW with bf16 autocast for the policy/value passes (the discriminator and its gradient penalty stay
fp32); ``cl+bf16`` = channels_last with that autocast. Every mode of a variant is timed in the same process, interleaved
across repeats, so the ratios between modes are comparable even on a loaded machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from rm_discriminator.learner import Learner, LearnerConfig, Rollout, StackSampler
from rm_discriminator.ppo import PPOConfig

MODES = {"fp32": (False, False), "bf16": (False, True), "cl+bf16": (True, True), "cl": (True, False)}
"""Mode name -> (channels_last, bf16 autocast of the policy/value passes)."""
TARGETS = {"baseline": 150.0, "rm-nl-nl": 60.0}
"""Issue 5's targets on 2 cores (env-steps/s)."""
ACTION_DIM = 3  # Hopper-v5


def matmul_peak(dtype: torch.dtype, n: int = 2048, seconds: float = 1.0) -> float:
    """FLOP/s of an n x n matmul in ``dtype``."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(2):
        a @ b
    k, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or k < 3:
        a @ b
        k += 1
    return k * 2 * n**3 / (time.perf_counter() - t0)


def make_rollout(c_max: int, in_channels: int, seed: int = 0) -> Rollout:
    rng = np.random.default_rng(seed)
    shape = (c_max, 1, in_channels, 84, 84)
    term = np.zeros((c_max, 1), bool)
    term[c_max // 3, 0] = True
    trunc = np.zeros((c_max, 1), bool)
    trunc[2 * c_max // 3, 0] = True
    return Rollout(
        obs=rng.integers(0, 256, shape, dtype=np.uint8),
        next_obs=rng.integers(0, 256, shape, dtype=np.uint8),
        actions=rng.standard_normal((c_max, 1, ACTION_DIM)).astype(np.float32),
        log_probs=np.full((c_max, 1), -3.0, np.float32),
        terminated=term,
        truncated=trunc,
        env_rewards=np.ones((c_max, 1), np.float32),
    )


def iteration_flops(learner: Learner, rollout: Rollout, sampler: StackSampler) -> float:
    """FLOPs of one Learner.update, from one counted step of each kind times the iteration's step counts."""
    cfg, ppo = learner.config, learner.ppo_config
    m = rollout.num_transitions
    mb = min(ppo.minibatch_size, m)
    b = min(cfg.disc_batch_size, m)
    obs = torch.from_numpy(rollout.obs.reshape(m, *rollout.obs.shape[2:]))
    actions = torch.from_numpy(rollout.actions.reshape(m, -1))

    def count(fn) -> float:
        with FlopCounterMode(display=False) as fc:
            fn()
        return float(fc.get_total_flops())

    def ppo_step():
        dist = learner.actor.dist(obs[:mb])
        loss = -dist.log_prob(actions[:mb]).sum(-1).mean() + learner.critic(obs[:mb]).pow(2).mean()
        loss.backward()

    def disc_step():
        a = torch.from_numpy(sampler.sample(b, np.random.default_rng(0)))
        e = torch.from_numpy(sampler.sample(b, np.random.default_rng(1)))
        state = {k: v.clone() for k, v in learner.disc.state_dict().items()}
        learner.discriminator_update(a, e)
        learner.disc.load_state_dict(state)

    per_ppo = count(ppo_step)
    per_value = count(lambda: learner.values(obs[:mb])) / mb
    total = cfg.t_max * learner.g_max_for(m) * per_ppo + per_value * m * 1.0
    if learner.disc is not None:
        per_disc = count(disc_step)
        per_reward = count(lambda: learner.rewards(obs[:mb])) / mb
        total += cfg.t_max * cfg.d_max * per_disc + cfg.t_max * m * per_reward
    for mod in learner.modules:
        mod.zero_grad(set_to_none=True)
    return total


def bf16_gradient_agreement(variant: str, k: int, batch: int = 64) -> dict[str, float]:
    """Cosine similarity and relative norm difference of the PPO loss gradients, bf16 autocast vs fp32, on one
    minibatch (same weights, same data): how much bf16 changes what PPO would learn from it."""
    from rm_discriminator.ppo import policy_loss, value_loss
    from rm_policy.nets import autocast_context

    learner = Learner(LearnerConfig(variant=variant, k=k, device="cpu"), ACTION_DIM, PPOConfig())
    rollout = make_rollout(batch, k, seed=3)
    obs = torch.from_numpy(rollout.obs[:, 0])
    actions = torch.from_numpy(rollout.actions[:, 0])
    adv = torch.randn(batch, generator=torch.Generator().manual_seed(0))
    ret = torch.randn(batch, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        old = learner.actor.dist(obs).log_prob(actions).sum(-1) + 0.05
    grads = {}
    for bf16 in (False, True):
        learner.actor.zero_grad(set_to_none=True)
        learner.critic.zero_grad(set_to_none=True)
        with autocast_context("cpu", bf16):
            logp = learner.actor.dist(obs).log_prob(actions).sum(-1)
            v = learner.critic(obs)
        loss = policy_loss(logp.float(), old, adv, 0.2)[0] + value_loss(v.float(), ret)
        loss.backward()
        grads[bf16] = {
            name: torch.cat([p.grad.flatten() for p in mod.parameters() if p.grad is not None])
            for name, mod in (("actor", learner.actor), ("critic", learner.critic))
        }
    out = {}
    for name in ("actor", "critic"):
        g32, g16 = grads[False][name], grads[True][name]
        out[f"{name}_cosine"] = float(torch.nn.functional.cosine_similarity(g32, g16, dim=0))
        out[f"{name}_rel_norm_diff"] = float((g16 - g32).norm() / g32.norm())
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--variants", default="baseline,rm-l-l,rm-l-nl,rm-nl-nl")
    parser.add_argument("--modes", default="fp32,cl,cl+bf16")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--c-max", type=int, default=1024, help="rollout length (paper default 1024)")
    parser.add_argument(
        "--d-max",
        type=int,
        default=LearnerConfig.d_max,
        help="discriminator updates per round; --c-max 256 --d-max 1 does the same work per env step as the defaults",
    )
    parser.add_argument("--k", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=1, help="timed iterations per variant and mode")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")
    parser.add_argument("--no-bf16-check", action="store_true", help="skip the bf16 vs fp32 gradient check")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    modes = [m for m in args.modes.split(",") if m]
    for m in modes:
        if m not in MODES:
            parser.error(f"unknown mode {m!r}: expected one of {', '.join(MODES)}")

    peak_fp32 = matmul_peak(torch.float32)
    peak_bf16 = matmul_peak(torch.bfloat16)
    rows = []
    for variant in [v for v in args.variants.split(",") if v]:
        learners, times = {}, {}
        rollout = make_rollout(args.c_max, args.k)
        sampler = StackSampler(make_rollout(256, args.k, seed=1).obs[:, 0])
        for mode in modes:
            cl, bf16 = MODES[mode]
            cfg = LearnerConfig(
                variant=variant,
                k=args.k,
                c_max=args.c_max,
                d_max=args.d_max,
                device="cpu",
                channels_last=cl,
                autocast_bf16=bf16,
            )
            learners[mode] = Learner(cfg, ACTION_DIM, PPOConfig())
            times[mode] = []
        flops = iteration_flops(learners[modes[0]], rollout, sampler)
        for _ in range(args.repeats):
            for mode in modes:
                t0 = time.perf_counter()
                learners[mode].update(rollout, sampler)
                times[mode].append(time.perf_counter() - t0)
                print(f"  {variant} {mode}: {times[mode][-1]:.1f} s/iteration", file=sys.stderr, flush=True)
        for mode in modes:
            best = min(times[mode])
            rows.append(
                {
                    "variant": variant,
                    "mode": mode,
                    "seconds_per_iteration": best,
                    "env_steps_per_s": args.c_max / best,
                    "gflop_per_iteration": flops / 1e9,
                    "gflop_per_s": flops / best / 1e9,
                    "fraction_of_fp32_peak": flops / best / peak_fp32,
                    "fraction_of_bf16_peak": flops / best / peak_bf16,
                    "speedup_vs_first_mode": min(times[modes[0]]) / best,
                    "target_env_steps_per_s": TARGETS.get(variant),
                }
            )
    agreement = {}
    if not args.no_bf16_check:
        agreement = {
            v: bf16_gradient_agreement(v, args.k) for v in [v for v in args.variants.split(",") if v]
        }
    if args.json:
        print(
            json.dumps(
                {
                    "peak_fp32_gflop_s": peak_fp32 / 1e9,
                    "peak_bf16_gflop_s": peak_bf16 / 1e9,
                    "rows": rows,
                    "bf16_gradient_agreement": agreement,
                }
            )
        )
        return
    print(
        f"threads={args.threads} c_max={args.c_max} d_max={args.d_max} k={args.k}  matmul peak: fp32 {peak_fp32 / 1e9:.1f} GFLOP/s, "
        f"bf16 {peak_bf16 / 1e9:.1f} GFLOP/s"
    )
    head = f"{'variant':10} {'mode':8} {'s/iter':>8} {'steps/s':>8} {'GFLOP/it':>9} {'GFLOP/s':>8} {'%fp32pk':>8} {'x':>5} target"
    print(head)
    for r in rows:
        target = r["target_env_steps_per_s"]
        verdict = (
            ""
            if target is None
            else f">= {target:.0f} {'met' if r['env_steps_per_s'] >= target else 'MISSED'}"
        )
        print(
            f"{r['variant']:10} {r['mode']:8} {r['seconds_per_iteration']:8.2f} {r['env_steps_per_s']:8.1f} "
            f"{r['gflop_per_iteration']:9.1f} {r['gflop_per_s']:8.1f} {100 * r['fraction_of_fp32_peak']:7.1f}% "
            f"{r['speedup_vs_first_mode']:5.2f} {verdict}"
        )
    for variant, a in agreement.items():
        print(
            f"bf16 vs fp32 PPO gradients ({variant}, one minibatch of 64): actor cosine {a['actor_cosine']:.4f} "
            f"(rel. diff {a['actor_rel_norm_diff']:.3f}), critic cosine {a['critic_cosine']:.4f} "
            f"(rel. diff {a['critic_rel_norm_diff']:.3f})"
        )


if __name__ == "__main__":
    main()
