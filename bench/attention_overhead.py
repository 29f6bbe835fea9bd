"""What publishing attention maps costs: per-map time, and the policy's steps/s with maps on vs off, in one run.

    python bench/attention_overhead.py [--variant rm-nl-nl] [--k 4] [--hz 1] [--rounds 9] [--block-s 2]

Part 1, per-map CPU cost (median of 30, thread CPU time): capture + ``RelationalBlock.attention`` + overlay + publish, for the policy
(one batch the policy computes anyway: the cost is the map, not a forward) and the learner's value and reward
networks (an extra 1-sample forward each, on copies). Bound on the slowdown at ``--hz`` maps/s: ``hz x cost``
of a core's second.

Part 2, side by side: the policy node's inference path (``Agent.act`` on a 1-env batch and an
``AttentionPublisher.due()`` check, as ``PolicyNode._answer`` runs it) with maps off, at ``--hz`` and at 10x
``--hz``, in alternating blocks of ``--block-s`` seconds, ``--rounds`` rounds; steps are counted per CPU second of the inference thread
(the machine is shared: wall time would measure the other processes), the best block of each mode is kept, and
the ratio on/off is printed; "off again" is a second off mode: its ratio is the noise floor. A subscriber in this process is the viewer (without one nothing is drawn).
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="rm-nl-nl")
    ap.add_argument("--k", type=int, default=4)
    ap.add_argument("--hz", type=float, default=1.0)
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--block-s", type=float, default=2.0)
    args = ap.parse_args()
    torch.set_num_threads(1)

    import rclpy
    from sensor_msgs.msg import Image

    from rm_discriminator.core.reward_net import build_discriminator
    from rm_msgs_py import qos
    from rm_policy.agent import Agent
    from rm_policy.attention import AttentionPublisher
    from rm_policy.overlay import Query
    from rm_policy.variants import build_critic

    rclpy.init()
    node = rclpy.create_node("attention_bench")
    viewers = []
    agent = Agent(args.variant, args.k, 3, torch.device("cpu"), 0)
    critic = build_critic(args.variant, args.k).eval()
    disc = build_discriminator(args.variant, args.k).eval()
    rng = np.random.default_rng(0)
    stacks = rng.integers(0, 256, (1, args.k, 84, 84), dtype=np.uint8)
    x = torch.from_numpy(stacks)

    def publisher(net, module, hz):
        pub = AttentionPublisher(node, 0, net, module, hz, Query("centre"), 1, 3)
        for topic in pub.topics.values():  # a viewer: maps are drawn only for someone
            viewers.append(node.create_subscription(Image, topic, lambda _msg: None, qos.VIEW))
        return pub

    # ---- part 1: per-map cost
    print(f"part 1: per-map cost ({args.variant}, k={args.k}, 1 thread), median of 30")
    total_ms = 0.0
    for net, module in (("policy", agent.actor), ("value", critic), ("reward", disc)):
        pub = publisher(net, module, 1.0)
        if not pub.blocks:
            continue
        times = []
        for _ in range(30):
            t0 = time.thread_time()
            with torch.no_grad(), pub.capture() as inputs:
                module(x)
            if net == "policy":  # the policy's forward runs anyway (it acts): only the map is extra
                t0 = time.thread_time()
            pub.publish(inputs, stacks[0], 0, 0, "env=0 ep=0 t=0")
            times.append((time.thread_time() - t0) * 1e3)
        ms = statistics.median(times)
        total_ms += ms
        print(f"  {net:6s} {len(pub.blocks)} block(s): {ms:6.2f} ms per map")
    print(f"  all networks: {total_ms:.2f} ms per map set -> at {args.hz:g} Hz at most "
          f"{100 * total_ms * args.hz / 1000:.2f}% of one core")  # fmt: skip

    # ---- part 2: side by side
    modes = {"off": None, "off again": None, f"{args.hz:g} Hz": args.hz, f"{10 * args.hz:g} Hz": 10 * args.hz}
    pubs = {name: publisher("policy", agent.actor, hz) if hz else None for name, hz in modes.items()}
    best = {name: 0.0 for name in modes}
    order = list(pubs)
    for r in range(args.rounds):
        for name in (
            order[r % len(order) :] + order[: r % len(order)]
        ):  # rotate the order: no mode always runs first
            pub = pubs[name]
            steps, t_end = 0, time.perf_counter() + args.block_s
            start = time.thread_time()
            while time.perf_counter() < t_end:
                tap = pub if pub is not None and pub.due() else None
                with tap.capture() if tap is not None else contextlib.nullcontext() as inputs:
                    agent.act(stacks, deterministic=True)
                if tap is not None:
                    tap.publish(inputs, stacks[0], 0, 0, "env=0 ep=0 t=0")
                steps += 1
            best[name] = max(best[name], steps / (time.thread_time() - start))
    print(f"part 2: policy inference steps per CPU second, best of {args.rounds} blocks of {args.block_s:g} s "
          "(CPU time of this thread: the machine is shared)")  # fmt: skip
    for name, sps in best.items():
        print(f"  maps {name:8s}: {sps:7.1f} steps/s   ratio to off {sps / best['off']:.4f}")
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
