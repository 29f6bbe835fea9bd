"""Experiments across variants x environments x k x seeds: ``python -m rm_discriminator.experiments.sweep ...``.

The paper's protocol: 10 seeds (the same for every variant), k in {4, 8}, 8 demonstrations::

    python -m rm_discriminator.experiments.sweep --variants baseline rm-l-l rm-l-nl rm-nl-nl --envs Hopper-v5 Walker2d-v5 \\
        --seeds 0..9 --k 4 8 --demos 8 --steps 1000000 --out sweeps/paper [--parallel 2]
    python -m rm_discriminator.experiments.report sweeps/paper --out sweeps/paper/report

Every run is a normal ``run_system.py`` run (a subprocess) in its own folder ``OUT/<env>/<method>/k<k>/seed<s>``
(``<method>`` = the variant, ``+<tag>`` for a study such as time-misaligned demos), with its output in
``sweep.log`` there. The sweep can be stopped (Ctrl-C: every run writes its final checkpoint) and started again
with the same command: it resumes where it stopped.

- **complete** run (skipped): ``status.json`` says ``done: true`` with ``global_step >= --steps`` (written by the
  learner node when the budget is spent); without a status file, the latest checkpoint plus a last metrics row at
  ``charts/global_step >= --steps`` count as complete.
- **partial** run (resumed with ``run_system.py --resume FOLDER --steps N``): the folder holds ``run_config.yaml``
  (the run started) but is not complete. A larger ``--steps`` than before turns complete runs into partial ones.
- **new** run (started): anything else.

``--occlusions P:D:S ...`` adds the robustness study: after training, each complete run is evaluated
(``rm_discriminator.experiments.evaluate --record auto``) clean and under each periodic occlusion (period P, duration D,
patch size S), unless its record exists; the report shows them. ``--demo-frame-offset`` / ``--demo-rate-mismatch``
train from time-misaligned demonstrations (passed to the learner's demo loader, ``rm_sim.demos.DemoDataset``)
and tag the runs (``+offset<o>`` / ``+rate<r>``) so that they sit beside the aligned ones in the report.
Extra ``run_system.py`` flags go after ``--``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from rm_discriminator.experiments.sweep_ray import RayPool
from rm_discriminator.system.orchestrator import build_parser
from rm_msgs_py import run_folder
from rm_msgs_py.config import check_choice, check_range, parse_args
from rm_msgs_py.errors import ConfigError
from rm_msgs_py.runtime import take_back_ctrl_c
from rm_policy.config import VARIANTS

REPO = Path(__file__).resolve().parents[4]
"""The checkout (run_system.py lives there)."""

STATES = ("complete", "partial", "new")
LAUNCHERS = ("local", "ray")


# ------------------------------------------------------------------------------------------------ config
def parse_seeds(items: Sequence[str]) -> list[int]:
    """``["0..9"]`` -> 0, 1, ..., 9 (inclusive); ``["0", "3", "5"]`` or ``["0,3,5"]`` -> 0, 3, 5 (order kept, unique)."""
    seeds: list[int] = []
    for item in items:
        for part in str(item).split(","):
            part = part.strip()
            if not part:
                continue
            try:
                if ".." in part:
                    lo, hi = (int(x) for x in part.split("..", 1))
                    if hi < lo:
                        raise ValueError
                    seeds.extend(range(lo, hi + 1))
                else:
                    seeds.append(int(part))
            except ValueError:
                raise ConfigError(
                    f"invalid seeds {part!r}: expected integers >= 0 or inclusive ranges such as 0..9"
                ) from None
    if not seeds or min(seeds) < 0:
        raise ConfigError(f"invalid seeds {list(items)!r}: expected integers >= 0 or ranges such as 0..9")
    return list(dict.fromkeys(seeds))


@dataclass
class SweepConfig:
    """Run variants x environments x k x seeds, each a run_system.py run in its own folder; resumable."""

    variants: tuple[str, ...] = ("baseline", "rm-l-l", "rm-l-nl", "rm-nl-nl")
    """Variants to run (the paper's four by default)."""
    envs: tuple[str, ...] = ("Hopper-v5",)
    """Environment ids."""
    seeds: tuple[str, ...] = ("0..9",)
    """Seeds, the same for every variant: integers and inclusive ranges (0..9 = the paper's 10 seeds)."""
    k: tuple[int, ...] = (4,)
    """Stacked frames (the paper: 4 and 8)."""
    demos: int = 8
    """Demonstration episodes per run (the paper: 8)."""
    steps: int = 20_480
    """Training budget of every run in environment steps."""
    out: str = "sweeps/sweep"
    """Sweep folder: runs go to OUT/<env>/<method>/k<k>/seed<s>."""
    parallel: int = 1
    """Runs at the same time (each run uses about 2 cores: one per process plus the learner's updates)."""
    tag: str = ""
    """Label of a study appended to the variant in folder names and in the report (<variant>+<tag>); empty =
    derived from the demo-misalignment options (offset<o>, rate<r>) or none."""
    run_config: str = ""
    """YAML file passed to every run (run_system.py --config: RunConfig keys and sim:/policy:/learner: sections)."""
    demo_frame_offset: int = 0
    """Time-misalignment study: the demonstrations start this many control steps late (negative: early)."""
    demo_rate_mismatch: float = 0.0
    """Time-misalignment study: demos played this many times faster than the agent's control rate (0 = matched)."""
    occlusions: tuple[str, ...] = ()
    """Robustness study: evaluate every complete run under each periodic occlusion PERIOD:DURATION:SIZE
    (e.g. 20:5:30), and clean; records in <run>/evaluations/."""
    eval_episodes: int = 10
    """Episodes of each robustness evaluation."""
    dry_run: bool = False
    """Print the plan (state and command of every run) and exit."""
    retries: int = 1
    """Times a failed run is resumed again before the sweep gives up on it."""
    launcher: str = "local"
    """Where the runs execute: local (subprocesses here, --parallel at a time) or ray (each run one Ray task on
    the cluster of --ray-address, which schedules them by the resources they ask for; needs
    requirements-cluster.txt, the checkout at the same path on every node and a shared sweep folder)."""
    ray_address: str = "auto"
    """Ray cluster to submit to (ray.init address): auto (the cluster this machine belongs to, `ray start`),
    host:port of its head, or ray://host:10001."""
    cores_per_learner: int = 2
    """CPU cores a run asks the scheduler for per learner (its simulator, policy and learner processes)."""

    def __post_init__(self) -> None:

        for v in self.variants:
            check_choice("variants", v, VARIANTS)
        if not self.variants or not self.envs or not self.k:
            raise ConfigError("invalid sweep: expected at least one variant, one env and one k")
        for env in self.envs:
            if not env:
                raise ConfigError("invalid envs '': expected environment ids such as Hopper-v5")
        for k in self.k:
            check_range("k", k, 1, 64)
        parse_seeds(self.seeds)
        check_range("demos", self.demos, 1)
        check_range("steps", self.steps, 1)
        check_range("parallel", self.parallel, 1, 64)
        check_range("demo_rate_mismatch", self.demo_rate_mismatch, 0.0)
        check_range("eval_episodes", self.eval_episodes, 1)
        check_range("retries", self.retries, 0)
        check_choice("launcher", self.launcher, LAUNCHERS)
        check_range("cores_per_learner", self.cores_per_learner, 1, 256)
        if "/" in self.tag or "+" in self.tag:
            raise ConfigError(f"invalid tag {self.tag!r}: expected a label without '/' or '+'")
        if self.run_config and not Path(self.run_config).is_file():
            raise ConfigError(
                f"invalid run_config {self.run_config!r}: no such file; expected a run_system.py YAML file"
            )
        for occ in self.occlusions:
            parse_occlusion(occ)

    @property
    def seed_list(self) -> list[int]:
        """The seeds as integers."""
        return parse_seeds(self.seeds)

    @property
    def method_tag(self) -> str:
        """The study tag of every run of this sweep ('' for the plain protocol)."""
        if self.tag:
            return self.tag
        parts = []
        if self.demo_frame_offset:
            parts.append(f"offset{self.demo_frame_offset}")
        if self.demo_rate_mismatch and self.demo_rate_mismatch != 1.0:
            parts.append(f"rate{self.demo_rate_mismatch:g}")
        return "-".join(parts)

    @property
    def learner_section(self) -> dict[str, Any]:
        """Settings of the learner node's demo loader for the misalignment study (empty when aligned)."""
        sec: dict[str, Any] = {}
        if self.demo_frame_offset:
            sec["demo_frame_offset"] = self.demo_frame_offset
        if self.demo_rate_mismatch and self.demo_rate_mismatch != 1.0:
            sec["demo_rate_mismatch"] = self.demo_rate_mismatch
        return sec


def parse_occlusion(text: str) -> tuple[int, int, int]:
    """``"P:D:S"`` -> (period, duration, size)."""
    try:
        p, d, s = (int(x) for x in text.split(":"))
        if p < 1 or not (1 <= d <= p) or s < 1:
            raise ValueError
    except ValueError:
        raise ConfigError(
            f"invalid occlusion {text!r}: expected PERIOD:DURATION:SIZE with 1 <= DURATION <= PERIOD and "
            "SIZE >= 1 pixels, e.g. 20:5:30"
        ) from None
    return p, d, s


# ------------------------------------------------------------------------------------------------ planning
@dataclass
class PlannedRun:
    """One run of the sweep and what to do with it."""

    env: str
    """Environment id."""
    variant: str
    """Variant."""
    method: str
    """Variant, with +tag for a study."""
    k: int
    """Stacked frames."""
    seed: int
    """Seed."""
    folder: Path
    """The run folder."""
    state: str
    """complete, partial or new."""
    step: int
    """Environment steps done so far (0 if unknown)."""

    def identity(self) -> dict[str, Any]:
        """What ``sweep_run.json`` holds (the report reads the tag from it)."""
        tag = self.method.partition("+")[2]
        return {"env": self.env, "variant": self.variant, "k": self.k, "seed": self.seed, "tag": tag}


def run_state(folder: Path, steps: int) -> tuple[str, int]:
    """``(state, steps done)`` of a run folder for a budget of ``steps`` (see the module docstring)."""
    status = run_folder.read_status(folder / run_folder.STATUS)
    step = 0
    done = None
    if status is not None:
        try:
            step = int(status.get("global_step", 0))
            done = bool(status.get("done", False))
        except (ValueError, TypeError):
            done = None  # a foreign file: fall back to checkpoint + metrics
    if done is None:
        step = _last_metrics_step(folder / run_folder.METRICS_JSONL)
        checkpoints = folder / run_folder.CHECKPOINTS
        has_ckpt = any(checkpoints.glob("*.safetensors")) if checkpoints.is_dir() else False
        done = has_ckpt and step >= steps
    if done and step >= steps:
        return "complete", step
    if (folder / run_folder.RUN_CONFIG).is_file():
        return "partial", step
    return "new", step


def _last_metrics_step(path: Path) -> int:
    last = 0
    for row in run_folder.read_jsonl(path):
        if isinstance(row, dict) and isinstance(row.get("charts/global_step"), int | float):
            last = max(last, int(row["charts/global_step"]))
    return last


def plan_sweep(cfg: SweepConfig) -> list[PlannedRun]:
    """Every run of the sweep with its state, in the order they are started (seed-major: all variants of seed 0
    first, so that an interrupted sweep has comparable seeds for every variant)."""
    out = Path(cfg.out)
    tag = cfg.method_tag
    runs = []
    for seed in cfg.seed_list:
        for env in cfg.envs:
            for k in cfg.k:
                for variant in cfg.variants:
                    method = f"{variant}+{tag}" if tag else variant
                    folder = out / env / method / f"k{k}" / f"seed{seed}"
                    state, step = run_state(folder, cfg.steps)
                    runs.append(PlannedRun(env, variant, method, k, seed, folder, state, step))
    return runs


def run_command(cfg: SweepConfig, run: PlannedRun, extra: Sequence[str] = ()) -> list[str]:
    """The ``run_system.py`` command of a run: a resume for a partial run, a fresh start otherwise."""
    base = [sys.executable, str(REPO / "run_system.py")]
    if run.state == "partial":
        return [*base, "--resume", str(run.folder), "--steps", str(cfg.steps), "--no-progress"]
    cmd = [
        *base,
        "--env",
        run.env,
        "--variant",
        run.variant,
        "--k",
        str(run.k),
        "--seed",
        str(run.seed),
        "--num-demos",
        str(cfg.demos),
        "--steps",
        str(cfg.steps),
        "--out",
        str(run.folder),
        "--no-progress",
    ]
    config = run_config_file(cfg, run)
    if config is not None:
        cmd += ["--config", str(config)]
    return cmd + list(extra)


def run_config_file(cfg: SweepConfig, run: PlannedRun) -> Path | None:
    """The YAML passed with --config: the user's file, with the misalignment settings merged in its learner:
    section (written beside the run folder); None when neither is given."""
    if not cfg.run_config and not cfg.learner_section:
        return None
    if not cfg.learner_section:
        return Path(cfg.run_config).resolve()
    data = yaml.safe_load(Path(cfg.run_config).read_text()) if cfg.run_config else {}
    data = dict(data or {})
    data["learner"] = {**(data.get("learner") or {}), **cfg.learner_section}
    path = run.folder.parent / f"{run.folder.name}.sweep_config.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path.resolve()


def eval_commands(cfg: SweepConfig, run: PlannedRun) -> list[list[str]]:
    """The robustness evaluations of a complete run whose record does not exist yet (clean first)."""
    if not cfg.occlusions:
        return []
    conditions: list[tuple[str, list[str]]] = [("clean", [])]
    for occ in cfg.occlusions:
        p, d, s = parse_occlusion(occ)
        flags = ["--occlusion-period", str(p), "--occlusion-duration", str(d), "--occlusion-size", str(s)]
        conditions.append((f"occ-p{p}-d{d}-s{s}", flags))
    ckpt = run_folder.latest_checkpoint(run.folder / run_folder.CHECKPOINTS)
    if ckpt is None:
        return []
    cmds = []
    for name, flags in conditions:
        if (run.folder / run_folder.EVALUATIONS / f"{ckpt.stem}_{name}.json").is_file():
            continue
        cmds.append(
            [
                sys.executable,
                "-m",
                "rm_discriminator.experiments.evaluate",
                str(ckpt),
                "--episodes",
                str(cfg.eval_episodes),
                "--record",
                "auto",
                "--device",
                "cpu",
                *flags,
            ]
        )
    return cmds


# ------------------------------------------------------------------------------------------------ running
class Pool:
    """At most N subprocesses at a time, each with its output appended to a log file."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.running: list[tuple[subprocess.Popen, Any, Any]] = []

    def start(self, cmd: list[str], log: Path, tag: Any) -> None:
        log.parent.mkdir(parents=True, exist_ok=True)
        fh = log.open("a")
        fh.write(f"\n$ {' '.join(cmd)}\n")
        fh.flush()
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)
        self.running.append((proc, fh, tag))

    def wait_slot(self) -> list[tuple[Any, int]]:
        """Block until fewer than ``size`` run; return ``(tag, exit status)`` of the ones that ended."""
        ended = []
        while True:
            still = []
            for proc, fh, tag in self.running:
                rc = proc.poll()
                if rc is None:
                    still.append((proc, fh, tag))
                else:
                    fh.close()
                    ended.append((tag, rc))
            self.running = still
            if len(self.running) < self.size:
                return ended
            time.sleep(0.5)

    def drain(self) -> list[tuple[Any, int]]:
        ended = []
        while self.running:
            ended += self.wait_slot()
            if self.running:
                time.sleep(0.5)
        return ended

    def interrupt(self, timeout: float = 120.0) -> None:
        """SIGINT every running run (each writes its final checkpoint), then wait for them."""
        for proc, _, _ in self.running:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
        deadline = time.monotonic() + timeout
        for proc, fh, _ in self.running:
            try:
                proc.wait(timeout=max(1.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            fh.close()
        self.running = []


def run_resources(cfg: SweepConfig, extra: Sequence[str] = ()) -> dict[str, float]:
    """What one run asks the scheduler for: ``{"num_cpus": cores_per_learner * learners, "num_gpus": 1 or 0}``
    (a GPU when the run's device is cuda), read from the run flags after ``--`` and the --run-config file."""

    ns, _ = build_parser().parse_known_args(list(extra))
    keys: dict[str, Any] = {}
    if cfg.run_config:
        keys = dict(yaml.safe_load(Path(cfg.run_config).read_text()) or {})
    learners = int(ns.learners if ns.learners is not None else keys.get("learners", 1))
    device = str(ns.device if ns.device is not None else keys.get("device", "auto"))
    return {"num_cpus": float(cfg.cores_per_learner * learners), "num_gpus": 1.0 if device == "cuda" else 0.0}


def execute(cfg: SweepConfig, extra: Sequence[str] = ()) -> int:
    """Run the sweep; returns 0 when every run is complete (and evaluated), 1 otherwise."""
    plan = plan_sweep(cfg)
    counts = {s: sum(r.state == s for r in plan) for s in STATES}
    at_once = f"{cfg.parallel} at a time" if cfg.launcher == "local" else f"as Ray tasks on {cfg.ray_address}"
    print(
        f"sweep: {len(plan)} runs in {cfg.out}: {counts['complete']} complete, {counts['partial']} to resume, "
        f"{counts['new']} to start ({at_once})",
        flush=True,
    )
    if cfg.dry_run:
        for r in plan:
            cmd = "skip" if r.state == "complete" else " ".join(run_command(cfg, r, extra))
            print(f"  [{r.state:8s}] {r.folder} (step {r.step}): {cmd}")
        return 0
    if cfg.launcher == "ray":
        pool = RayPool(cfg.ray_address, run_resources(cfg, extra), size=len(plan))
    else:
        pool = Pool(cfg.parallel)
    failures: dict[Path, int] = {}
    todo = [r for r in plan if r.state != "complete"]
    try:
        while todo or pool.running:
            for tag, rc in pool.wait_slot() if todo else pool.drain():
                _report_end(cfg, tag, rc, failures, todo)
            if todo and len(pool.running) < pool.size:
                r = todo.pop(0)
                r.state, r.step = run_state(r.folder, cfg.steps)
                if r.state == "complete":
                    continue
                r.folder.mkdir(parents=True, exist_ok=True)
                (r.folder / "sweep_run.json").write_text(json.dumps(r.identity()) + "\n")
                print(f"sweep: {r.state:8s} {r.folder}", flush=True)
                pool.start(run_command(cfg, r, extra), r.folder / "sweep.log", r)
        evals = [(r, c) for r in plan_sweep(cfg) if r.state == "complete" for c in eval_commands(cfg, r)]
        for r, cmd in evals:
            pool.wait_slot()
            pool.start(cmd, r.folder / "sweep.log", None)
        pool.drain()
    except KeyboardInterrupt:
        print("\nsweep: interrupted; stopping the running runs (final checkpoints) ...", flush=True)
        pool.interrupt()
        print("sweep: run the same command again to resume.", flush=True)
        return 130
    final = plan_sweep(cfg)
    left = [r for r in final if r.state != "complete"]
    print(f"sweep: {len(final) - len(left)}/{len(final)} runs complete in {cfg.out}", flush=True)
    for r in left:
        print(f"  not complete: {r.folder} (step {r.step}; see {r.folder / 'sweep.log'})", flush=True)
    if not left:
        print(
            f"sweep: report with: python -m rm_discriminator.experiments.report {cfg.out} --out {cfg.out}/report",
            flush=True,
        )
    return 0 if not left else 1


def _report_end(
    cfg: SweepConfig, run: PlannedRun | None, rc: int, failures: dict[Path, int], todo: list
) -> None:
    if run is None:
        return
    state, step = run_state(run.folder, cfg.steps)
    if state == "complete":
        print(f"sweep: complete {run.folder} (step {step})", flush=True)
        return
    failures[run.folder] = failures.get(run.folder, 0) + 1
    if failures[run.folder] <= cfg.retries:
        print(f"sweep: run {run.folder} ended with status {rc} at step {step}; resuming it again", flush=True)
        todo.append(run)
    else:
        print(
            f"sweep: run {run.folder} failed (status {rc}, step {step}); see {run.folder / 'sweep.log'}",
            flush=True,
        )


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m rm_discriminator.experiments.sweep [options] [-- run_system.py flags]``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1 :]
    cfg = parse_args(SweepConfig, argv, prog="python -m rm_discriminator.experiments.sweep")
    take_back_ctrl_c()
    return execute(cfg, extra)


if __name__ == "__main__":
    raise SystemExit(main())
