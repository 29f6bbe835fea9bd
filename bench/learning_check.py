#!/usr/bin/env python3
"""Learning check on a CPU: train through the full ROS system from pixels, then evaluate what was learned.

Each run is a normal ``run_system.py`` run (simulator, policy and learner processes over ROS, the shipped
expert's 8 demonstrations, k=4) with a wall-clock budget: when it is spent the run is stopped with SIGINT (its
final checkpoint is written), unless its step budget ends it first. The final checkpoint is then evaluated from
pixels with ``rm_discriminator.experiments.evaluate`` (mean action, fresh environments, their own seeds). Printed per run:
the true evaluation return reached, the environment steps, the wall-clock, and the verdict against the target.

Parts (``--parts``, default all, in this order):

- ``pendulum``: InvertedPendulum-v5, ``rm-nl-nl`` and ``baseline`` (target: rm-nl-nl mean evaluation return
  >= 800, expert 1000, within 60 minutes on a 2-core CPU), and the survival-bias control: ``rm-nl-nl`` with the
  surrogate reward replaced by a constant (``algo: {reward_mode: constant}``; -log(1 - D) > 0 rewards survival
  on a task that ends when the pole falls, Kostrikov et al. 2019), reported beside them.
- ``reacher``: Reacher-v5 (no early termination, so survival earns nothing): ``rm-nl-nl`` must close at least
  half of the gap between the random policy and the expert, the constant-reward control must not. The lower
  end of the gap is the better of two policies that know nothing: uniform random actions (-41.2 on the
  evaluation seeds: the control cost of random torques dominates) and zero actions (-10.4: the arm stays where
  it starts).
  Measured from uniform random, half the gap is reached by merely not moving, which the untrained agent (mean
  action about 0) and the constant-reward control already do; from zero actions it takes reaching the target.
- ``offset``: the offset probe (``rm_discriminator.experts.offset``): InvertedPendulum-v5 with the offset expert's 8
  demonstrations, which hold the cart at x* = ``--target-x`` (default +0.5 m) while balancing; the task's reward
  and termination are unchanged, so surviving is not enough. Target: ``rm-nl-nl`` brings the mean |x - x*| of
  its evaluation episodes below 0.1 m with a return >= 800 within 60 minutes; the constant-reward control, same
  budget, must stay above 0.3 m; ``baseline`` is reported beside them, and so are the offset expert and zero
  actions (true return and mean |x - x*| on the evaluation seeds). Its runs use ``--augment all`` unless told
  otherwise (``PART_AUGMENT``).
- ``hopper``: a longer Hopper-v5 run of the default configuration (``python run_system.py`` defaults), its
  curve in ``OUT/hopper/plots`` and in the report.

At the end: ``OUT/learning_check.json`` (every number) and ``python -m rm_discriminator.experiments.report OUT`` is run
into ``OUT/report`` (learning curves of the true return, CCDF table).

    nice -n 10 python bench/learning_check.py --parts pendulum --minutes 60 --out runs/learning_check \\
        > runs/learning_check.log 2>&1 &
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PARTS = ("pendulum", "reacher", "offset", "hopper")

REACHER_LOG_STD_INIT = round(math.log(0.15), 4)
"""Reacher's initial policy std 0.15 instead of 0.6 (``algo: {log_std_init}``): the shipped expert's mean
|action| is 0.04, and with std 0.6 the agent's jitter alone told its frames from the expert's (measured: the
discriminator's accuracy rose to 0.95 while the mean-action return fell from -21 at 46k steps to -29.6 at 87k,
the control cost growing from 12 to 20 per episode)."""

REACHER_DEMO_EPISODES = 640
"""Reacher's demonstrations: 640 episodes of 50 steps (32,000 frames; the target is placed at random in every
episode, so the discriminator must see many targets). With 8 episodes it told the agent from the expert by where
the target was (accuracy 0.95 after 35k steps, the policy no better than zero actions). Measured offline
(a reward network trained 150 steps on zero-action stacks against the demos, an early version of
bench/reward_probe.py): the mean reward of demo stacks exceeded that of fresh expert episodes by 0.32 with 160
demos and by 0.16 with 640, i.e. it memorised fewer of the demos' targets."""

REACHER_ALGO = {"log_std_init": REACHER_LOG_STD_INIT, "standardize_rewards": True}
"""Reacher's learner settings (``algo:``): the small initial std above, and the rewards of each rollout
standardised (``LearnerConfig.standardize_rewards``; Reacher has no early termination, so this changes no
policy). Without it the critic's explained variance stayed at 0 for the first 35k steps of the 160-demo run: the
mean surrogate reward jumped between 0.5 and 1.0 from one iteration to the next, the value targets were about
60, and the advantages were noise while the policy moved by about the expert's action size every iteration
(approx. KL 0.02-0.05)."""

REACHER = {
    "env": "Reacher-v5",
    "variant": "rm-nl-nl",
    "algo": REACHER_ALGO,
    "demo_episodes": REACHER_DEMO_EPISODES,
}
"""What both Reacher runs share."""

RUNS = {
    "pendulum": [
        {"name": "pendulum-rm-nl-nl", "env": "InvertedPendulum-v5", "variant": "rm-nl-nl", "reward": "gail"},
        {"name": "pendulum-baseline", "env": "InvertedPendulum-v5", "variant": "baseline", "reward": "gail"},
        {
            "name": "pendulum-constant",
            "env": "InvertedPendulum-v5",
            "variant": "rm-nl-nl",
            "reward": "constant",
        },
    ],
    "reacher": [
        {"name": "reacher-rm-nl-nl", "reward": "gail", **REACHER},
        {"name": "reacher-constant", "reward": "constant", **REACHER},
    ],
    "offset": [
        {"name": "offset-rm-nl-nl", "env": "InvertedPendulum-v5", "variant": "rm-nl-nl", "reward": "gail"},
        {"name": "offset-baseline", "env": "InvertedPendulum-v5", "variant": "baseline", "reward": "gail"},
        {
            "name": "offset-constant",
            "env": "InvertedPendulum-v5",
            "variant": "rm-nl-nl",
            "reward": "constant",
        },
    ],
    "hopper": [{"name": "hopper-default", "env": "Hopper-v5", "variant": "rm-nl-nl", "reward": "gail"}],
}
"""The runs of each part (name = folder under --out)."""

PART_AUGMENT = {"offset": "all"}
"""The augmentation a part's runs get unless ``--augment`` says otherwise: the offset probe needs the random
shift of PPO's minibatches, without which the pixel policy balances only near where every episode starts
(docs/learning-check.md)."""

TARGETS = {"InvertedPendulum-v5": 800.0}
"""Absolute evaluation-return targets of the imitation runs (rm-nl-nl)."""

OFFSET_MAX = 0.1
"""Offset probe: rm-nl-nl's mean |x - x*| must end below this (m), with a return >= TARGETS' 800."""

OFFSET_CONTROL_MIN = 0.3
"""Offset probe: the constant-reward control's mean |x - x*| must stay above this (m)."""


def parse() -> argparse.Namespace:
    from rm_discriminator.core.config import AUGMENT_CHOICES

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS, help="which parts to run")
    p.add_argument("--only", nargs="*", default=[], help="run only these run names (e.g. pendulum-rm-nl-nl)")
    p.add_argument("--minutes", type=float, default=60.0, help="wall-clock budget of each run (minutes)")
    p.add_argument("--hopper-minutes", type=float, default=120.0, help="wall-clock budget of the Hopper run")
    p.add_argument(
        "--steps", type=int, default=200_000, help="step budget of each run (the clock usually ends it)"
    )
    p.add_argument(
        "--hopper-steps", type=int, default=0, help="step budget of the Hopper run (0 = run_system default)"
    )
    p.add_argument("--envs", type=int, default=4, help="environments per simulator")
    p.add_argument("--seed", type=int, default=0, help="seed of every run")
    p.add_argument("--target-x", type=float, default=0.5, help="offset part: the cart position x* (m)")
    p.add_argument(
        "--augment",
        default=None,
        choices=AUGMENT_CHOICES,
        help="LearnerConfig.augment of every run (reward and all's reward part apply to the imitation runs only); "
        "default: each part's own ("
        + ", ".join(f"{mode} for {part}" for part, mode in PART_AUGMENT.items())
        + ", none for the others); run names get a suffix -aug-<mode>",
    )
    p.add_argument(
        "--eval-episodes", type=int, default=10, help="evaluation episodes of each final checkpoint"
    )
    p.add_argument("--out", type=Path, default=REPO / "runs" / "learning_check", help="folder of the runs")
    p.add_argument(
        "--run-config", type=Path, default=None, help="extra YAML for every run (run_system --config)"
    )
    p.add_argument(
        "--stop-timeout-s",
        type=float,
        default=120.0,
        help="seconds a run may take to write its final checkpoint after the clock stops it (SIGINT)",
    )
    return p.parse_args()


def ensure_demos(out: Path, env_id: str, episodes: int) -> Path:
    """``OUT/demos/<env>-e<episodes>``: the shipped expert's demonstrations (seed 0), recorded if missing."""
    path = (out / "demos" / f"{env_id}-e{episodes}").resolve()
    if not (path / "metadata.yaml").is_file():
        cmd = [
            sys.executable,
            "-m",
            "rm_discriminator.experts.record",
            "--env",
            env_id,
            "--episodes",
            str(episodes),
        ]
        cmd += ["--seed", "0", "--expert", "shipped", "--no-progress", "--out", str(path)]
        print(f"$ {' '.join(cmd)}", flush=True)
        subprocess.run(cmd, cwd=REPO, check=True)
    return path


def run_config_file(out: Path, spec: dict, extra: Path | None) -> Path | None:
    """The --config YAML of a run: the user's file plus ``algo: {reward_mode: constant}`` for the control and
    the run's own ``algo:`` settings (LearnerConfig keys)."""
    import yaml

    data = yaml.safe_load(extra.read_text()) if extra else {}
    data = dict(data or {})
    if spec["reward"] != "gail":
        data["algo"] = {**(data.get("algo") or {}), "reward_mode": spec["reward"]}
    if spec.get("algo"):
        data["algo"] = {**spec["algo"], **(data.get("algo") or {})}  # the user's file wins
    augment = spec.get("augment", "none")
    no_reward_network = spec["reward"] != "gail"
    if augment != "none" and not (augment == "reward" and no_reward_network):
        data["algo"] = {"augment": augment, **(data.get("algo") or {})}
    if spec.get("target_x") is not None and "demos" not in data:
        from rm_discriminator.experts.offset import offset_demos

        data["demos"] = str(offset_demos(spec["target_x"], progress=True))  # recorded on first use, cached
    if spec.get("demo_episodes") and "demos" not in data:
        data["demos"] = str(ensure_demos(out, spec["env"], spec["demo_episodes"]))
        data["num_demos"] = spec["demo_episodes"]
    if not data:
        return None
    path = out / f"{spec['name']}.config.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def train(args: argparse.Namespace, spec: dict, minutes: float, steps: int) -> dict:
    """One run_system.py run under a wall-clock budget; returns steps and wall-clock."""
    folder = args.out / spec["name"]
    log = args.out / f"{spec['name']}.log"
    if (folder / "run_config.yaml").is_file():
        cmd = [
            sys.executable,
            str(REPO / "run_system.py"),
            "--resume",
            str(folder),
            "--no-progress",
            "--stop-timeout-s",
            str(args.stop_timeout_s),
        ]
        if steps:
            cmd += ["--steps", str(steps)]
    else:
        cmd = [
            sys.executable,
            str(REPO / "run_system.py"),
            "--env",
            spec["env"],
            "--variant",
            spec["variant"],
            "--seed",
            str(args.seed),
            "--envs",
            str(args.envs),
            "--out",
            str(folder),
            "--no-progress",
            "--stop-timeout-s",
            str(args.stop_timeout_s),
        ]
        if steps:
            cmd += ["--steps", str(steps)]
        cfg = run_config_file(args.out, spec, args.run_config)
        if cfg is not None:
            cmd += ["--config", str(cfg)]
    print(f"[{spec['name']}] $ {' '.join(cmd)}", flush=True)
    start = time.monotonic()
    with log.open("a") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)
        stopped = by_hand = False
        try:
            proc.wait(timeout=minutes * 60.0)
        except (subprocess.TimeoutExpired, KeyboardInterrupt) as exc:
            # the clock, or Ctrl-C / SIGINT to this script: stop the run the same way, then evaluate it
            stopped, by_hand = True, isinstance(exc, KeyboardInterrupt)
            if by_hand:
                print(f"[{spec['name']}] interrupted: stopping the run, then evaluating it", flush=True)
            os.killpg(proc.pid, signal.SIGINT)  # final checkpoint
            try:
                proc.wait(timeout=args.stop_timeout_s + 120)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    wall = time.monotonic() - start
    status = {}
    if (folder / "status.json").is_file():
        status = json.loads((folder / "status.json").read_text())
    return {
        "folder": str(folder),
        "exit": proc.returncode,
        "stopped_by_clock": stopped and not by_hand,
        "stopped_by_hand": by_hand,
        "wall_s": wall,
        "steps": int(status.get("global_step", 0)),
        "log": str(log),
    }


def evaluate(folder: Path, episodes: int, target_x: float | None = None) -> dict:
    """Evaluate the run's latest checkpoint from pixels (mean action); with ``target_x`` also the probe metric."""
    cmd = [
        sys.executable,
        "-m",
        "rm_discriminator.experiments.evaluate",
        str(folder),
        "--episodes",
        str(episodes),
        "--json",
        "--record",
        "auto",
        "--device",
        "cpu",
        "--torch-threads",
        "2",
    ]
    if target_x is not None:
        cmd += ["--target-x", str(target_x)]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    if proc.returncode != 0:
        return {
            "error": proc.stderr.strip().splitlines()[-1]
            if proc.stderr.strip()
            else f"exit {proc.returncode}"
        }
    return json.loads(proc.stdout.strip().splitlines()[-1])


def reference_returns(env_id: str, episodes: int) -> dict:
    """Returns of the uninformed policies (uniform random and zero actions) and of the shipped expert.

    ``random`` is the better of the two uninformed ones: the lower end of the gap a Reacher run must close.
    """
    import numpy as np

    from rm_discriminator.experiments.evaluate import DEFAULT_EVAL_SEED
    from rm_discriminator.experiments.evaluation import evaluate_policy
    from rm_discriminator.experts.trainer import evaluate_policy as evaluate_expert
    from rm_discriminator.experts.trainer import load_expert
    from rm_sim.specs import get_spec

    spec = get_spec(env_id)
    rng = np.random.default_rng(0)
    rand = evaluate_policy(
        lambda s: rng.uniform(spec.action_low, spec.action_high, size=(len(s), spec.action_dim)),
        env_id,
        episodes,
        DEFAULT_EVAL_SEED,
        k=1,
    )
    zero = evaluate_policy(
        lambda s: np.zeros((len(s), spec.action_dim)), env_id, episodes, DEFAULT_EVAL_SEED, k=1
    )
    out = {
        "uniform_random": rand["mean_return"],
        "zero_action": zero["mean_return"],
        "random": max(rand["mean_return"], zero["mean_return"]),
    }
    try:
        out["expert"] = evaluate_expert(load_expert(env_id), env_id, episodes, DEFAULT_EVAL_SEED)[
            "mean_return"
        ]
    except FileNotFoundError as exc:
        out["expert_error"] = str(exc)
    return out


def offset_references(target_x: float, episodes: int) -> dict:
    """The offset expert's and zero actions' true return and mean |x - x*| on the evaluation seeds."""
    from rm_discriminator.experiments.evaluate import DEFAULT_EVAL_SEED
    from rm_discriminator.experts.offset import conditioned, evaluate_expert, load_offset_expert, zero_policy

    out = {}
    for name, policy in (
        ("expert", conditioned(load_offset_expert(), target_x)),
        ("zero_action", zero_policy),
    ):
        ev = evaluate_expert(policy, target_x, episodes, DEFAULT_EVAL_SEED)
        out[name] = ev["mean_return"]
        out[f"{name}_abs_offset"] = ev["mean_abs_offset"]
    return out


def verdict(spec: dict, ev: dict, refs: dict) -> str:
    """Pass/fail text of one run against the issue's targets."""
    if "error" in ev:
        return f"no evaluation ({ev['error']})"
    r = ev["mean_return"]
    env = spec["env"]
    if spec.get("target_x") is not None:
        off = ev["mean_abs_offset"]
        if spec["reward"] == "gail" and spec["variant"] == "rm-nl-nl":
            ok = off < OFFSET_MAX and r >= TARGETS[env]
            return f"{'PASS' if ok else 'FAIL'} (target |x - x*| < {OFFSET_MAX} m and return >= {TARGETS[env]:.0f})"
        if spec["reward"] == "constant":
            return f"{'PASS' if off > OFFSET_CONTROL_MIN else 'FAIL'} (control: |x - x*| > {OFFSET_CONTROL_MIN} m)"
        return "reported"
    if env in TARGETS and spec["reward"] == "gail" and spec["variant"] == "rm-nl-nl":
        return f"{'PASS' if r >= TARGETS[env] else 'FAIL'} (target >= {TARGETS[env]:.0f})"
    if env == "Reacher-v5" and "expert" in refs:
        closed = (r - refs["random"]) / (refs["expert"] - refs["random"])
        want = spec["reward"] == "gail"
        ok = closed >= 0.5 if want else closed < 0.5
        return f"{'PASS' if ok else 'FAIL'} (gap closed {closed:.0%}; target {'>=' if want else '<'} 50%)"
    return "reported"


def with_options(part: str, spec: dict, args: argparse.Namespace) -> dict:
    """The run ``spec`` with the command line's options: x* for the offset part, the augmentation (and the
    run-name suffix that keeps augmented runs apart)."""
    spec = dict(spec)
    if part == "offset":
        spec["target_x"] = args.target_x
    augment = args.augment if args.augment is not None else PART_AUGMENT.get(part, "none")
    if augment != "none":
        spec["augment"] = augment
        spec["name"] = f"{spec['name']}-aug-{augment}"
    return spec


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def main() -> int:
    args = parse()
    # a script started with `&` from a non-interactive shell inherits SIGINT ignored: take it back (and SIGTERM),
    # so that Ctrl-C, `kill -INT` or `kill` stops the current run cleanly and evaluates what it learned
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    summary_path = args.out / "learning_check.json"
    if summary_path.is_file():
        results = json.loads(summary_path.read_text()).get("runs", [])
    refs_cache: dict[str, dict] = {}
    todo = [
        (part, with_options(part, spec, args))
        for part in args.parts
        for spec in RUNS[part]
        if not args.only or with_options(part, spec, args)["name"] in args.only
    ]
    for part, spec in todo:
        hopper = part == "hopper"
        minutes = args.hopper_minutes if hopper else args.minutes
        steps = args.hopper_steps if hopper else args.steps
        tr = train(args, spec, minutes, steps)
        ev = evaluate(Path(tr["folder"]), args.eval_episodes, spec.get("target_x"))
        if spec["env"] not in refs_cache and spec["env"] == "Reacher-v5":
            refs_cache[spec["env"]] = reference_returns(spec["env"], args.eval_episodes)
        if part == "offset" and "offset" not in refs_cache:
            refs_cache["offset"] = offset_references(spec["target_x"], args.eval_episodes)
        refs = refs_cache.get("offset" if part == "offset" else spec["env"], {})
        row = {
            **spec,
            **tr,
            "eval": {k: v for k, v in ev.items() if k not in ("returns", "lengths")},
            "refs": refs,
            "verdict": verdict(spec, ev, refs),
        }
        if summary_path.is_file():  # re-read: another learning_check may have written meanwhile
            results = json.loads(summary_path.read_text()).get("runs", [])
        results = [r for r in results if r["name"] != spec["name"]] + [row]
        summary_path.write_text(json.dumps({"runs": results}, indent=1) + "\n")
        ret = ev.get("mean_return", float("nan"))
        probe = f", mean |x - x*| {ev['mean_abs_offset']:.3f} m" if "mean_abs_offset" in ev else ""
        print(
            f"[{spec['name']}] eval return {ret:.1f} +/- {ev.get('std_return', float('nan')):.1f}{probe} "
            f"({args.eval_episodes} episodes) after {tr['steps']} steps, {tr['wall_s'] / 60:.1f} min wall-clock"
            f"{' (stopped by the clock)' if tr['stopped_by_clock'] else ''}"
            f"{' (stopped by hand)' if tr.get('stopped_by_hand') else ''}: {row['verdict']}",
            flush=True,
        )
        if tr.get("stopped_by_hand"):
            print("stopped by hand: no further runs", flush=True)
            break
    print(
        "\nrun                     env                   steps   wall (min)  eval return      |x - x*| (m)  verdict"
    )
    for r in results:
        ev = r["eval"]
        ret = (
            f"{ev['mean_return']:8.1f} +/- {ev['std_return']:6.1f}"
            if "mean_return" in ev
            else "     n/a         "
        )
        probe = f"{ev['mean_abs_offset']:12.3f}" if "mean_abs_offset" in ev else " " * 12
        print(
            f"{r['name']:23s} {r['env']:20s} {r['steps']:7d}   {r['wall_s'] / 60:8.1f}  {ret}  {probe}  "
            f"{r['verdict']}"
        )
    offset_refs = refs_cache.get("offset")
    if offset_refs:
        print(
            f"offset references (x* = {args.target_x:+.2f}): expert return {offset_refs['expert']:.1f}, "
            f"|x - x*| {offset_refs['expert_abs_offset']:.3f} m; zero actions return "
            f"{offset_refs['zero_action']:.1f}, |x - x*| {offset_refs['zero_action_abs_offset']:.3f} m"
        )
    subprocess.run(
        [
            sys.executable,
            "-m",
            "rm_discriminator.experiments.report",
            str(args.out),
            "--out",
            str(args.out / "report"),
        ],
        cwd=REPO,
        check=False,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
