#!/usr/bin/env python3
"""Throughput of the whole ROS system during training vs the same learner driven in-process, in one run.

Measured on the same machine, one after the other, with the same configuration:

- ``ros``: ``run_system.py`` (simulator, policy and learner processes over ROS topics); environment steps per
  second of training from the learner's metrics rows (wall time between the end of the first iteration and
  the end of the last, so start-up and the first iteration's warm-up are excluded);
- ``inproc``: the same :class:`~rm_discriminator.core.learner.Learner` (same LearnerConfig/PPOConfig) with the
  in-process :class:`~rm_discriminator.core.learner.Collector` over the same PixelEnvs (no ROS), timed the same way
  (torch's default threads for acting and training; switching torch.set_num_threads between collection and
  update was tried and made the updates about 2x slower here);
- ``round trip``: sim -> policy -> sim latency: the interval between frame t and frame t+1 of one environment
  seen by a listener on the frame topic while a policy node answers every frame (no learner, no quota), minus
  nothing: it includes the simulator's step + render and the policy's inference, which the in-process
  collector pays too; the in-process cost of one step (render + act) is printed beside it.

The demonstrations are recorded on the fly with a random policy (throughput does not depend on their content).
Target: ros / inproc >= 0.9. Prints a table, and JSON with ``--json``.

``--default-run`` measures instead the default ``python run_system.py`` (Hopper-v5, rm-nl-nl, k=4, 20,480 steps
unless ``--steps``): its wall-clock, the average CPU use of all its processes (user + system time of the run's
process tree over its wall-clock, 100% = one core), ``charts/learner_steps_per_s`` inside the system against
``bench/learner.py`` on the same configuration (the learner alone), and ``charts/stale_transitions``. As the value
network's steps run beside the next rollout (on one core, where the code defers them), the learner's whole work
per iteration takes longer in the system than alone on two free cores by design; the table therefore also gives
the update itself, the phases until the new policy's weights are published (what the next rollout waits for), in
the system against the same phases alone, and the seconds per iteration.
``--baseline-rev REV`` runs the same for the code of git revision REV (a temporary git worktree) right before,
so both sides are measured on this machine in one run; ``--rounds N`` alternates the two N times and compares
their medians (a shared machine's speed drifts over minutes). The wall-clock includes each run's start-up, the
seconds per iteration do not; ``outside`` is the rest: the wall-clock less the iterations at their median length
(the start-up, the first rollout, which has no update beside it, the last update and the stop).

    python bench/system_throughput.py                       # InvertedPendulum-v5, baseline, small rollouts
    python bench/system_throughput.py --env Hopper-v5 --variant rm-nl-nl --c-max 1024 --iterations 4
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from worktree import pythonpath, worktree

REPO = Path(__file__).resolve().parents[1]


def parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument("--env", default="InvertedPendulum-v5", help="environment id")
    p.add_argument("--variant", default="baseline", help="network variant")
    p.add_argument("--k", type=int, default=4, help="stacked frames")
    p.add_argument("--envs", type=int, default=1, help="environments per simulator")
    p.add_argument("--c-max", type=int, default=256, help="transitions per rollout")
    p.add_argument(
        "--iterations", type=int, default=5, help="learner iterations per measurement (first is warm-up)"
    )
    p.add_argument("--t-max", type=int, default=1, help="Algorithm 1 rounds per iteration")
    p.add_argument("--round-trip-steps", type=int, default=300, help="steps timed for the round-trip latency")
    p.add_argument("--device", default="cpu", help="auto, cpu or cuda")
    p.add_argument(
        "--repeats",
        type=int,
        choices=(1, 2),
        default=2,
        help="2: measure in the order ROS, in-process, in-process, ROS",
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--default-run", action="store_true", help="measure the default python run_system.py")
    p.add_argument("--steps", type=int, default=20_480, help="--default-run: training budget")
    p.add_argument("--baseline-rev", default="", help="--default-run: also measure git revision REV first")
    p.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="--default-run with --baseline-rev: alternate REV and the checkout N times",
    )
    args = p.parse_args()
    if args.rounds < 1:
        p.error(f"--rounds {args.rounds}: expected a number of alternations >= 1")
    if args.default_run and args.steps < 4 * DEFAULT_ROLLOUT:
        p.error(
            f"--steps {args.steps}: a default run of fewer than 4 iterations ({4 * DEFAULT_ROLLOUT} steps) leaves no "
            "iteration to time after the first; expected --steps >= 4096"
        )
    return args


DEFAULT_ROLLOUT = 1024
"""Steps per iteration of the default run (its c_max)."""


def tree_env(tree: Path) -> dict:
    """The environment that makes the project's interpreter import the packages of checkout ``tree``."""
    return dict(os.environ, PYTHONPATH=pythonpath(tree))


def default_run(tree: Path, steps: int, out: Path) -> dict:
    """Wall-clock, CPU use and learner speed of ``python run_system.py --steps S`` from checkout ``tree``."""
    import resource

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    res = subprocess.run(
        [sys.executable, str(tree / "run_system.py"), "--steps", str(steps), "--out", str(out)],
        cwd=tree, env=tree_env(tree), capture_output=True, text=True,
    )  # fmt: skip
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode != 0:
        raise SystemExit(
            f"run_system in {tree} failed ({res.returncode}):\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
        )
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    inside = [r["charts/learner_steps_per_s"] for r in rows[1:]]  # the first update pays warm-up costs
    walls = [r["charts/wall_time_s"] for r in rows]
    per_iteration = statistics.median(b - a for a, b in zip(walls[1:], walls[2:]))
    return {
        "wall_s": wall,
        # start-up, the first rollout (nothing to overlap with yet), the last update's critic, the stop and plot
        "outside_iterations_s": wall - len(rows) * per_iteration,
        "cpu_percent": 100.0 * cpu / wall,
        "learner_steps_per_s_in_system": statistics.median(inside),
        "seconds_per_iteration": per_iteration,
        "update_s_in_system": statistics.median(update_seconds(r) for r in rows[1:]),
        "critic_s_in_system": statistics.median(r.get("time/ppo_critic_s", 0.0) for r in rows[1:]),
        # the simulator and policy's own time per rollout, where the learner records it (nan before)
        "collect_s_in_system": statistics.median(r.get("time/collect_s", math.nan) for r in rows[1:]),
        "stale_transitions": max(r.get("charts/stale_transitions", 0) for r in rows),
        "iterations": len(rows),
    }


UPDATE_PHASES = ("time/values_s", "time/disc_s", "time/rewards_s", "time/gae_s", "time/ppo_s")
"""The phases of an iteration from the rollout's end until the new policy's weights are published: what the next
rollout waits for. The value network's deferred steps (``time/ppo_critic_s``) run beside that rollout."""


def update_seconds(phases: dict) -> float:
    """Seconds of an iteration's :data:`UPDATE_PHASES` in a metrics row or a bench/learner.py row's phases."""
    return sum(phases.get(k, 0.0) for k in UPDATE_PHASES)


def learner_alone(tree: Path) -> dict:
    """bench/learner.py of checkout ``tree`` on the default configuration and its default mode: its row (env-steps/s
    and the phases of its best iteration)."""
    probe = (  # LearnerConfig moved into rm_discriminator.core with the package layout
        "try:\n    from rm_discriminator.core.config import LearnerConfig as C\n"
        "except ImportError:\n    from rm_discriminator.learner import LearnerConfig as C\n"
        "print(getattr(C, 'precision', 'fp32'))"
    )
    precision = subprocess.run(
        [sys.executable, "-c", probe], env=tree_env(tree), capture_output=True, text=True, check=True
    ).stdout.strip()
    native = (
        subprocess.run(
            [sys.executable, "-c", "from rm_policy.nets import native_bf16; print(native_bf16('cpu'))"],
            env=tree_env(REPO),
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        == "True"
    )
    mode = "cl+bf16" if precision == "bf16" or (precision == "auto" and native) else "cl"
    res = subprocess.run(
        [sys.executable, str(tree / "bench" / "learner.py"), "--variants", "rm-nl-nl", "--modes", mode,
         "--repeats", "2", "--no-bf16-check", "--json"],
        env=tree_env(tree), capture_output=True, text=True, check=True,
    )  # fmt: skip
    return json.loads(res.stdout.strip().splitlines()[-1])["rows"][0]


def main_default_run(args) -> int:
    sides = []
    with tempfile.TemporaryDirectory(prefix="rm_bench_") as tmp_name, contextlib.ExitStack() as stack:
        tmp = Path(tmp_name)
        trees = [("current", REPO)]
        if args.baseline_rev:
            trees.insert(0, (args.baseline_rev, stack.enter_context(worktree(args.baseline_rev))))
        for label, tree in [side for _ in range(args.rounds) for side in trees]:
            row = {"code": label, **default_run(tree, args.steps, tmp / f"run_{len(sides)}")}
            alone = learner_alone(tree)
            row["learner_alone_steps_per_s"] = alone["env_steps_per_s"]
            row["in_system_over_alone"] = (
                row["learner_steps_per_s_in_system"] / row["learner_alone_steps_per_s"]
            )
            # an older checkout's bench may report no phases: no update comparison for it
            row["update_s_alone"] = update_seconds(alone["phases"]) if "phases" in alone else None
            row["update_alone_over_in_system"] = (
                row["update_s_alone"] / row["update_s_in_system"]
                if row["update_s_alone"] and row["update_s_in_system"]  # an old run's metrics: no phases
                else None
            )
            sides.append(row)
            print(f"{label}: {row}", file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps(sides, indent=1))
        return 0
    print(f"default run (python run_system.py --steps {args.steps}), {os.cpu_count()} CPUs:")
    print(
        f"{'code':10} {'wall':>8} {'CPU':>6} {'learner in system':>18} {'alone':>7} {'ratio':>6} {'stale':>6} "
        f"{'s/iter':>7} {'update in system':>17} {'alone':>6} {'ratio':>6} {'critic':>7} {'collect':>8} "
        f"{'outside':>8}"
    )
    for r in sides:
        print(
            f"{r['code']:10} {r['wall_s']:7.0f}s {r['cpu_percent']:5.0f}% {r['learner_steps_per_s_in_system']:14.1f}/s "
            f"{r['learner_alone_steps_per_s']:6.1f} {r['in_system_over_alone']:6.2f} {r['stale_transitions']:6d} "
            f"{r['seconds_per_iteration']:6.2f}s {r['update_s_in_system']:16.2f}s "
            + (
                f"{r['update_s_alone']:5.2f}s {r['update_alone_over_in_system']:6.2f}"
                if r["update_alone_over_in_system"]
                else f"{'-':>6} {'-':>6}"
            )
            + f" {r['critic_s_in_system']:6.2f}s {r['collect_s_in_system']:7.2f}s {r['outside_iterations_s']:7.1f}s"
        )
    print(
        "update = the phases until the new weights are published (values, disc, rewards, gae, ppo); critic = the "
        "value network's steps, beside the next rollout where the code defers them; collect = from the weights' "
        "publishing to the rollout's last transition (the simulator and policy); outside = wall - iterations x "
        "s/iter: start-up, the first rollout, the last update and the stop"
    )
    if args.baseline_rev:  # the median over the rounds of each side: the machine's speed drifts between runs
        old, new = ([r for r in sides if r["code"] == code] for code in (args.baseline_rev, "current"))
        wall, per_iter = (
            statistics.median(r[key] for r in old) / statistics.median(r[key] for r in new)
            for key in ("wall_s", "seconds_per_iteration")
        )
        print(
            f"against {args.baseline_rev} (medians of {len(new)} round(s)): wall-clock {wall:.2f}x shorter, "
            f"{per_iter:.2f}x per iteration"
        )
    return 0


def record_demos(env: str, out: Path) -> Path:
    subprocess.run(
        [sys.executable, "-m", "rm_sim.demos", "record", "--env", env, "--episodes", "4", "--expert", "random",
         "--out", str(out), "--no-progress"],
        check=True, cwd=REPO, capture_output=True,
    )  # fmt: skip
    return out


def run_config(args, demos: Path, steps: int) -> dict:
    return {
        "env": args.env,
        "variant": args.variant,
        "k": args.k,
        "demos": str(demos),
        "num_demos": 4,
        "steps": steps,
        "envs": args.envs,
        "device": args.device,
        "checkpoint_every": 10_000,
        "progress": False,
        "learner": {"c_max": args.c_max},
        "algo": {"t_max": args.t_max},
    }


def steps_per_s(rows: list[dict]) -> float:
    """Env steps/s between the end of the first iteration and the end of the last."""
    first, last = rows[0], rows[-1]
    return (last["charts/global_step"] - first["charts/global_step"]) / (
        last["charts/wall_time_s"] - first["charts/wall_time_s"]
    )


def bench_ros(args, demos: Path, tmp: Path) -> dict:
    import yaml

    tmp.mkdir(parents=True, exist_ok=True)
    cfg_path = tmp / "ros.yaml"
    steps = args.c_max * args.iterations
    cfg_path.write_text(yaml.safe_dump(run_config(args, demos, steps)))
    run_dir = tmp / "ros_run"
    start = time.perf_counter()
    res = subprocess.run(
        [sys.executable, str(REPO / "run_system.py"), "--config", str(cfg_path), "--out", str(run_dir)],
        cwd=REPO, capture_output=True, text=True,
    )  # fmt: skip
    wall = time.perf_counter() - start
    if res.returncode != 0:
        raise SystemExit(f"run_system failed ({res.returncode}):\n{res.stdout}\n{res.stderr}")
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return {
        "steps_per_s": steps_per_s(rows),
        "learner_s_per_iter": statistics.mean(r["charts/learner_seconds"] for r in rows[1:]),
        "wall_s_including_startup": wall,
    }


def bench_inproc(args, demos: Path) -> dict:

    from rm_discriminator.core.config import LearnerConfig
    from rm_discriminator.core.learner import Collector, Learner, collect_rollout
    from rm_discriminator.node.config import LearnerNodeConfig
    from rm_msgs_py.runtime import set_random_seed
    from rm_sim.demos import DemoDataset
    from rm_sim.pixel_env import PixelEnv
    from rm_sim.specs import get_spec

    set_random_seed(0)
    node_cfg = LearnerNodeConfig(
        env_id=args.env, variant=args.variant, k=args.k, num_envs=args.envs, c_max=args.c_max,
        steps=args.c_max * args.iterations, device=args.device, algo=LearnerConfig(t_max=args.t_max),
    )  # fmt: skip
    learner = Learner(node_cfg.algo, get_spec(args.env).action_dim, ppo=node_cfg.ppo)
    dataset = DemoDataset(demos, args.k, 4)
    envs = [PixelEnv(args.env, seed=e) for e in range(args.envs)]
    collector = Collector(envs, k=args.k, seed=0)
    ends, steps = [], []
    collect_s, step_costs = 0.0, []
    for _ in range(args.iterations):
        t0 = time.perf_counter()
        rollout = collect_rollout(collector, learner)
        t1 = time.perf_counter()
        learner.update(rollout, dataset)
        ends.append(time.perf_counter())
        steps.append(learner.env_steps)
        collect_s += t1 - t0
        step_costs.append((t1 - t0) / rollout.num_transitions)
    for env in envs:
        env.close()
    return {
        "steps_per_s": (steps[-1] - steps[0]) / (ends[-1] - ends[0]),
        "collect_ms_per_step": 1000 * statistics.mean(step_costs[1:]),
    }


def bench_round_trip(args, tmp: Path) -> dict:
    """Frame-to-frame interval of env 0 with a policy node answering every frame (no learner)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image

    from rm_msgs_py import qos
    from rm_msgs_py.convert import parse_frame_tag
    from rm_msgs_py.runtime import free_domain_id, ros_environment
    from rm_msgs_py.topics import Topics

    with free_domain_id() as domain:
        env = ros_environment(domain)
        os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
        procs = [
            subprocess.Popen(
                [sys.executable, "-m", "rm_sim", "--ros-args", "-p", f"env:={args.env}", "-p", "publish_state:=false"],
                env=env, cwd=REPO, stdout=open(tmp / "rt_sim.log", "w"), stderr=subprocess.STDOUT,
            ),
            subprocess.Popen(
                [sys.executable, "-m", "rm_policy", "--ros-args", "-p", f"env_id:={args.env}", "-p",
                 f"variant:={args.variant}", "-p", f"k:={args.k}", "-p", "wait_for_weights:=false", "-p",
                 f"device:={args.device}"],
                env=env, cwd=REPO, stdout=open(tmp / "rt_policy.log", "w"), stderr=subprocess.STDOUT,
            ),
        ]  # fmt: skip
        rclpy.init()
        node = rclpy.create_node("round_trip_probe")
        stamps: list[tuple[int, float]] = []  # (running index, arrival time) of env 0's frames
        done = threading.Event()

        def on_frame(msg):
            tag = parse_frame_tag(msg.header.frame_id)
            if tag.env == 0:
                stamps.append((tag.t, time.perf_counter()))
                if len(stamps) >= args.round_trip_steps + 50:
                    done.set()

        node.create_subscription(Image, Topics(0).frame, on_frame, qos.LOCKSTEP)
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        thread = threading.Thread(target=ex.spin, daemon=True)
        thread.start()
        ok = done.wait(timeout=300)
        ex.shutdown(timeout_sec=1)
        node.destroy_node()
        rclpy.try_shutdown()
        for p in procs:
            p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    if not ok:
        logs = "\n".join((tmp / n).read_text()[-3000:] for n in ("rt_sim.log", "rt_policy.log"))
        raise SystemExit(f"round trip: only {len(stamps)} frames within 300 s; node logs:\n{logs}")
    stamps = stamps[50:]  # warm-up
    gaps = [b[1] - a[1] for a, b in zip(stamps, stamps[1:]) if b[0] == a[0] + 1]
    gaps.sort()
    return {
        "round_trip_ms_median": 1000 * statistics.median(gaps),
        "round_trip_ms_p95": 1000 * gaps[int(0.95 * (len(gaps) - 1))],
        "round_trip_samples": len(gaps),
    }


def main() -> int:
    args = parse()
    if args.default_run:
        return main_default_run(args)
    with tempfile.TemporaryDirectory(prefix="rm_bench_") as tmp_name:
        tmp = Path(tmp_name)
        demos = record_demos(args.env, tmp / "demos")
        rt = bench_round_trip(args, tmp)
        print(f"round trip: {rt}", file=sys.stderr, flush=True)
        # A B B A order, so that a change of the machine's load during the run affects both sides alike
        ros_runs, inproc_runs = [], []
        for i, side in enumerate(["ros", "inproc", "inproc", "ros"][: 4 if args.repeats == 2 else 2]):
            if side == "ros":
                ros_runs.append(bench_ros(args, demos, tmp / f"ros{i}"))
                print(f"ros: {ros_runs[-1]}", file=sys.stderr, flush=True)
            else:
                inproc_runs.append(bench_inproc(args, demos))
                print(f"in-process: {inproc_runs[-1]}", file=sys.stderr, flush=True)
        ros = {k: statistics.mean(r[k] for r in ros_runs) for k in ros_runs[0]}
        inproc = {k: statistics.mean(r[k] for r in inproc_runs) for k in inproc_runs[0]}
    result = {
        "env": args.env,
        "variant": args.variant,
        "k": args.k,
        "envs": args.envs,
        "c_max": args.c_max,
        "iterations": args.iterations,
        "ros_steps_per_s": ros["steps_per_s"],
        "inproc_steps_per_s": inproc["steps_per_s"],
        "ratio_ros_over_inproc": ros["steps_per_s"] / inproc["steps_per_s"],
        "ros_learner_s_per_iteration": ros["learner_s_per_iter"],
        "inproc_collect_ms_per_step": inproc["collect_ms_per_step"],
        **rt,
        "cpu_count": os.cpu_count(),
    }
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(f"system throughput: {args.env} {args.variant} k={args.k} envs={args.envs} c_max={args.c_max}")
        print(f"  ROS system (run_system.py) : {result['ros_steps_per_s']:8.1f} env-steps/s of training")
        print(f"  in-process (no ROS)        : {result['inproc_steps_per_s']:8.1f} env-steps/s of training")
        print(f"  ratio ROS / in-process     : {result['ratio_ros_over_inproc']:8.3f}   (target >= 0.9)")
        print(
            f"  sim->policy->sim round trip: median {result['round_trip_ms_median']:.2f} ms, "
            f"p95 {result['round_trip_ms_p95']:.2f} ms ({result['round_trip_samples']} steps); "
            f"in-process step (render + act): {result['inproc_collect_ms_per_step']:.2f} ms"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
