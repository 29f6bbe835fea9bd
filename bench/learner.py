"""Learner throughput: env-steps/s of learner work for one full Algorithm-1 iteration, per variant, on CPU.

    python bench/learner.py [--variants baseline,rm-l-l,rm-l-nl,rm-nl-nl] [--modes fp32,cl,cl+bf16]
                            [--threads 2] [--c-max 1024] [--repeats 1] [--json] [--baseline-rev REV]

One iteration = everything :meth:`rm_discriminator.core.learner.Learner.update` does on a rollout of ``c_max``
transitions with the defaults of LearnerConfig and PPOConfig (paper / ppo-gail-pytorch): V(s_t) over the rollout,
t_max = 1 round of (d_max = 4 discriminator updates on 128 agent + 128 expert stacks with the gradient penalty,
the surrogate reward over the rollout, GAE, g_max = 32 PPO minibatch updates of 128 = 4 epochs). env-steps/s =
c_max / the iteration's wall-clock time. The data are random uint8 stacks (the cost does not depend on the pixels).
Each row also gives the iteration's phases (``time/*`` of Learner.update: values, discriminator updates with the
gradient penalty, rewards, GAE, the policy's PPO minibatches, then the value network's, ``ppo_critic``, as the
learner node runs them: the weights are published between the two) and what the learner node adds after it:
serialising the policy's weights for publishing, and writing a checkpoint.

The FLOPs of an iteration are counted by ``torch.utils.flop_counter.FlopCounterMode`` (2 x multiply-adds, convs
and matmuls incl. backward and the gradient penalty's double backward; elementwise ops not counted) on one of
each kind of step, multiplied by how many the iteration does; the achieved FLOP/s is compared with the
machine's matmul peak measured in the same run (2048^2 fp32 and bf16 matmuls; bf16 only on a CPU with bf16
instructions: elsewhere it is emulated, and its peak is given as nan). Modes: ``fp32`` = float32 in
NCHW layout; ``cl`` = float32 in channels_last layout; ``bf16`` = NCHW with bf16 autocast of every network pass;
``cl+bf16`` = channels_last with that autocast (``precision: auto`` picks it where the CPU computes bf16
natively). Every mode of a variant is timed in the same process, interleaved across repeats, so the ratios
between modes hold up on a loaded machine. The bf16 check compares the PPO gradients and the discriminator's
gradients (loss + gradient penalty) under bf16 autocast with fp32 ones on the same weights and data.

``--baseline-rev REV`` also times the code of git revision REV (a temporary git worktree) with ITS
bench/learner.py, alternating old and current processes ``--repeats`` times, and prints old / current per
variant and mode (with the phases of each best iteration, where REV's bench reports them): the speed-up of the code
since REV, measured side by side on this machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode
from worktree import REPO, pythonpath, worktree

from rm_discriminator.core.config import LearnerConfig, PPOConfig
from rm_discriminator.core.learner import Learner, Rollout, StackSampler
from rm_policy.nets import native_bf16

MODES = {"fp32": (False, "fp32"), "bf16": (False, "bf16"), "cl+bf16": (True, "bf16"), "cl": (True, "fp32")}
"""Mode name -> (channels_last, LearnerConfig.precision)."""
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


def _cosine_and_rel(g32: torch.Tensor, g16: torch.Tensor) -> tuple[float, float]:
    return (
        float(torch.nn.functional.cosine_similarity(g32, g16, dim=0)),
        float((g16 - g32).norm() / g32.norm()),
    )


def bf16_gradient_agreement(variant: str, k: int, batch: int = 64) -> dict[str, float]:
    """Cosine similarity and relative norm difference of the gradients, bf16 autocast vs fp32, on one minibatch
    (same weights, same data): PPO's loss for the actor and critic, and the discriminator's loss with its
    gradient penalty (same interpolation coefficients)."""
    from torch.nn.utils import parametrize

    from rm_discriminator.core.gail import discriminator_loss, gradient_penalty
    from rm_discriminator.core.ppo import policy_loss, value_loss
    from rm_policy.nets import autocast_context

    learner = Learner(LearnerConfig(variant=variant, k=k, device="cpu"), ACTION_DIM, PPOConfig())
    rollout = make_rollout(batch, k, seed=3)
    obs = torch.from_numpy(rollout.obs[:, 0])
    expert = torch.from_numpy(make_rollout(batch, k, seed=4).obs[:, 0])
    actions = torch.from_numpy(rollout.actions[:, 0])
    adv = torch.randn(batch, generator=torch.Generator().manual_seed(0))
    ret = torch.randn(batch, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        old = learner.actor.dist(obs).log_prob(actions).sum(-1) + 0.05
    nets = [("actor", learner.actor), ("critic", learner.critic)]
    if learner.disc is not None:
        nets.append(("disc", learner.disc))
        learner.disc.eval()  # the same spectral-norm estimate in both passes (no power iteration)
    grads = {}
    for bf16 in (False, True):
        for _, mod in nets:
            mod.zero_grad(set_to_none=True)
        with autocast_context("cpu", bf16):
            logp = learner.actor.dist(obs).log_prob(actions).sum(-1)
            v = learner.critic(obs)
        loss = policy_loss(logp.float(), old, adv, 0.2)[0] + value_loss(v.float(), ret)
        if learner.disc is not None:
            with parametrize.cached(), autocast_context("cpu", bf16):
                logits = learner.disc(torch.cat([obs, expert]))
                d_loss, _ = discriminator_loss(logits[:batch], logits[batch:], 0.001)
                gp, _ = gradient_penalty(
                    learner.disc, expert, obs, generator=torch.Generator().manual_seed(2)
                )
            loss = loss + d_loss + 10.0 * gp
        loss.backward()
        grads[bf16] = {
            name: torch.cat([p.grad.flatten() for p in mod.parameters() if p.grad is not None])
            for name, mod in nets
        }
    out = {}
    for name, _ in nets:
        out[f"{name}_cosine"], out[f"{name}_rel_norm_diff"] = _cosine_and_rel(
            grads[False][name], grads[True][name]
        )
    return out


def node_phases(learner: Learner, tmp: Path) -> dict[str, float]:
    """What the learner node does after an update: serialise the policy's weights for publishing, write a
    checkpoint of the whole learner (seconds of each)."""
    from rm_discriminator.core.checkpoint import save_learner
    from rm_msgs_py.convert import weights_to_msg

    t0 = time.perf_counter()
    weights_to_msg(learner.policy_state_dict(), learner.iteration, {"variant": learner.config.variant})
    t1 = time.perf_counter()
    save_learner(tmp / "checkpoint", learner)
    t2 = time.perf_counter()
    return {"time/publish_weights_s": t1 - t0, "time/checkpoint_s": t2 - t1}


def measure(args: argparse.Namespace, modes: list[str]) -> dict:
    """Time every variant x mode of this checkout; the rows and the machine's peaks."""
    torch.set_num_threads(args.threads)
    peak_fp32 = matmul_peak(torch.float32)
    # a CPU without bf16 instructions emulates it at a small fraction of fp32 (minutes for the 2048^2 product):
    # no bf16 peak there, and its fraction is not given
    peak_bf16 = matmul_peak(torch.bfloat16) if native_bf16("cpu") else float("nan")
    rows = []
    variants = [v for v in args.variants.split(",") if v]
    for variant in variants:
        learners, times, phases = {}, {}, {}
        rollout = make_rollout(args.c_max, args.k)
        sampler = StackSampler(make_rollout(256, args.k, seed=1).obs[:, 0])
        for mode in modes:
            cl, precision = MODES[mode]
            cfg = LearnerConfig(
                variant=variant,
                k=args.k,
                c_max=args.c_max,
                d_max=args.d_max,
                device="cpu",
                channels_last=cl,
                precision=precision,
            )
            learners[mode] = Learner(cfg, ACTION_DIM, PPOConfig())
            times[mode] = []
        flops = iteration_flops(learners[modes[0]], rollout, sampler)
        for _ in range(args.warmup):
            for mode in modes:
                learners[mode].update(rollout, sampler)
        for _ in range(args.repeats):
            for mode in modes:
                t0 = time.perf_counter()
                # as the learner node does it: the policy's steps (until its weights can be published), then
                # the value network's (time/ppo_critic_s), the same work as one update without deferring
                metrics = learners[mode].update(rollout, sampler, defer_critic=True)
                metrics.update(learners[mode].finish_update())
                times[mode].append(time.perf_counter() - t0)
                if times[mode][-1] == min(times[mode]):
                    phases[mode] = {k: v for k, v in metrics.items() if k.startswith("time/")}
                print(f"  {variant} {mode}: {times[mode][-1]:.2f} s/iteration", file=sys.stderr, flush=True)
        with tempfile.TemporaryDirectory() as tmp:
            for mode in modes:
                phases[mode].update(node_phases(learners[mode], Path(tmp)))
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
                    "phases": phases[mode],
                }
            )
    agreement = {}
    if not args.no_bf16_check:
        agreement = {v: bf16_gradient_agreement(v, args.k) for v in variants}
    return {
        "peak_fp32_gflop_s": peak_fp32 / 1e9,
        "peak_bf16_gflop_s": peak_bf16 / 1e9,
        "rows": rows,
        "bf16_gradient_agreement": agreement,
    }


def _run_json(tree: Path, script: Path, argv: list[str]) -> dict:
    env = dict(os.environ, PYTHONPATH=pythonpath(tree))
    out = subprocess.run(
        [sys.executable, str(script), *argv, "--json"], env=env, check=True, capture_output=True, text=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def compare_with_rev(args: argparse.Namespace, modes: list[str]) -> None:
    """Alternate processes of REV's bench and this one's; print old / current per variant and mode."""
    common = ["--variants", args.variants, "--modes", ",".join(modes), "--threads", str(args.threads)]
    common += ["--c-max", str(args.c_max), "--d-max", str(args.d_max), "--k", str(args.k), "--no-bf16-check"]
    with worktree(args.baseline_rev) as tree:
        best: dict[tuple[str, str, str], float] = {}
        phases: dict[tuple[str, str, str], dict[str, float]] = {}
        for r in range(args.repeats):
            for label, src in (("old", tree), ("new", REPO)):
                res = _run_json(src, src / "bench" / "learner.py", common + ["--repeats", "1"])
                for row in res["rows"]:
                    key = (label, row["variant"], row["mode"])
                    if row["seconds_per_iteration"] < best.get(key, float("inf")):
                        best[key] = row["seconds_per_iteration"]
                        phases[key] = row.get("phases", {})  # older revisions print none
                print(f"  round {r + 1}: {label} done", file=sys.stderr, flush=True)
    print(
        f"side by side with {args.baseline_rev} (best of {args.repeats} alternating processes, s/iteration):"
    )
    print(f"{'variant':10} {'mode':8} {'old':>8} {'new':>8} {'speed-up':>9}")
    for variant in [v for v in args.variants.split(",") if v]:
        for mode in modes:
            old, new = best.get(("old", variant, mode)), best.get(("new", variant, mode))
            if old is None or new is None:
                continue
            print(f"{variant:10} {mode:8} {old:8.2f} {new:8.2f} {old / new:8.2f}x")
            p_old, p_new = phases.get(("old", variant, mode), {}), phases.get(("new", variant, mode), {})
            shared = [k for k in p_new if k in p_old]
            if shared:  # the phases of each best iteration, old -> new seconds
                print("    " + "  ".join(f"{k[5:-2]} {p_old[k]:.2f} -> {p_new[k]:.2f}" for k in shared))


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
    parser.add_argument("--warmup", type=int, default=0, help="untimed iterations per variant and mode first")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")
    parser.add_argument("--no-bf16-check", action="store_true", help="skip the bf16 vs fp32 gradient check")
    parser.add_argument("--baseline-rev", default="", help="also time git revision REV, side by side")
    args = parser.parse_args()
    modes = [m for m in args.modes.split(",") if m]
    for m in modes:
        if m not in MODES:
            parser.error(f"unknown mode {m!r}: expected one of {', '.join(MODES)}")
    if args.baseline_rev:
        compare_with_rev(args, modes)
        return
    res = measure(args, modes)
    if args.json:
        print(json.dumps(res))
        return
    print(
        f"threads={args.threads} c_max={args.c_max} d_max={args.d_max} k={args.k}  matmul peak: "
        f"fp32 {res['peak_fp32_gflop_s']:.1f} GFLOP/s, bf16 {res['peak_bf16_gflop_s']:.1f} GFLOP/s"
        + ("" if native_bf16("cpu") else " (this CPU has no bf16 instructions: bf16 is emulated)")
    )
    print(
        f"{'variant':10} {'mode':8} {'s/iter':>8} {'steps/s':>8} {'GFLOP/it':>9} {'GFLOP/s':>8} {'%fp32pk':>8} "
        f"{'%bf16pk':>8} {'x':>5}"
    )
    for r in res["rows"]:
        print(
            f"{r['variant']:10} {r['mode']:8} {r['seconds_per_iteration']:8.2f} {r['env_steps_per_s']:8.1f} "
            f"{r['gflop_per_iteration']:9.1f} {r['gflop_per_s']:8.1f} {100 * r['fraction_of_fp32_peak']:7.1f}% "
            f"{100 * r['fraction_of_bf16_peak']:7.1f}% {r['speedup_vs_first_mode']:5.2f}"
        )
    print("phases of the best iteration (seconds):")
    for r in res["rows"]:
        text = "  ".join(f"{k[5:-2]} {v:.3f}" for k, v in r["phases"].items())
        print(f"  {r['variant']:10} {r['mode']:8} {text}")
    for variant, a in res["bf16_gradient_agreement"].items():
        text = ", ".join(
            f"{name} cosine {a[name + '_cosine']:.5f} (rel. diff {a[name + '_rel_norm_diff']:.4f})"
            for name in ("actor", "critic", "disc")
            if name + "_cosine" in a
        )
        print(f"bf16 vs fp32 gradients ({variant}, one minibatch of 64): {text}")


if __name__ == "__main__":
    main()
