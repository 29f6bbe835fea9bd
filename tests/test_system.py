"""run_system.py end to end: real node processes on an isolated ROS domain, supervision, resume, bad configuration.

One short InvertedPendulum-v5 run (tiny rollouts) is killed into: the simulator gets ``kill -9`` mid-run and the
learner too; the run must recover and finish with metrics and a checkpoint. Then ``--resume`` continues it at
the same step, and a corrupted checkpoint makes the learner crash-loop, which must stop the run with a clear
message.
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
RUN_SYSTEM = REPO / "run_system.py"

pytestmark = pytest.mark.ros


def small_config(path: Path, demos: Path, steps: int) -> Path:
    cfg = {
        "env": "InvertedPendulum-v5",
        "variant": "baseline",
        "demos": str(demos),
        "num_demos": 4,
        "steps": steps,
        "envs": 2,
        "checkpoint_every": 1,
        "progress": False,
        "device": "cpu",
        "sim": {"action_timeout_s": 0.5},
        "learner": {"c_max": 32, "regrant_s": 3.0, "torch_threads": 1},
        "algo": {"t_max": 1, "d_max": 1, "disc_batch_size": 16},
        "ppo": {"minibatch_size": 16},
    }
    path.write_text(yaml.safe_dump(cfg))
    return path


def run(
    args: list[str], env: dict[str, str], timeout: float = 400, prefix: tuple[str, ...] = ()
) -> subprocess.CompletedProcess:
    """run_system.py with ``args`` (``prefix``: a command that runs it, e.g. in a namespace of its own)."""
    return subprocess.run(
        [*prefix, sys.executable, str(RUN_SYSTEM), *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def masking(*paths: str) -> tuple[str, ...]:
    """A command prefix that runs the rest in a mount namespace where the files ``paths`` are /dev/null (a library
    there cannot be loaded); needs root (unshare -m)."""
    mounts = " && ".join(f"mount --bind /dev/null {shlex.quote(os.path.realpath(p))}" for p in paths)
    return ("unshare", "-m", "sh", "-c", f'{mounts} && exec "$@"', "sh")


def holding_all_domains() -> tuple[str, ...]:
    """A command prefix that runs the rest in a network namespace of its own where every ROS domain id that
    domain_coordinator hands out (ports 32769-32868) is already held; needs root (unshare -n)."""
    hold = (
        "import socket, subprocess, sys; "
        "held = [socket.socket() for _ in range(100)]; "
        "[s.bind(('', 32769 + i)) for i, s in enumerate(held)]; "
        "sys.exit(subprocess.call(sys.argv[1:]))"
    )
    return ("unshare", "-n", sys.executable, "-c", hold)


def lib_path(name: str) -> str:
    """The file of shared library ``name`` (e.g. libEGL.so.1) as the dynamic loader finds it."""
    out = subprocess.run(["ldconfig", "-p"], capture_output=True, text=True, check=True).stdout
    for line in out.splitlines():
        if line.strip().startswith(name + " ("):
            return line.rsplit("=>", 1)[1].strip()
    raise AssertionError(f"{name} is not installed here: the test needs it to mask it")


def rows(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]


def wait_for(predicate, timeout: float, what: str, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        if proc is not None and proc.poll() is not None:
            out = proc.stdout.read() if proc.stdout else ""
            pytest.fail(f"run_system exited ({proc.returncode}) while waiting for {what}:\n{out}")
        time.sleep(0.2)
    pytest.fail(f"timed out after {timeout} s waiting for {what}")


def children_alive(pids: dict[str, int]) -> list[str]:
    alive = []
    for label, pid in pids.items():
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        # a zombie is not running; /proc tells
        try:
            state = Path(f"/proc/{pid}/stat").read_text().split()[2]
        except OSError:
            continue
        if state != "Z":
            alive.append(label)
    return alive


def test_invalid_configuration_fails_before_any_process(tmp_path, ros_env):
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text(yaml.safe_dump({"env": "InvertedPendulum-v5", "policy": {"no_such_key": 1}}))
    cases = [
        (
            ["--variant", "rm-xx"],
            "invalid variant 'rm-xx': expected one of baseline, rm-l-l, rm-l-nl, rm-nl-nl",
        ),
        (
            ["--env", "Pong-v5"],
            "invalid env 'Pong-v5': expected one of Hopper-v5, Walker2d-v5, InvertedPendulum-v5, Reacher-v5",
        ),
        (
            ["--config", str(bad_yaml)],
            f"unknown key(s) policy.no_such_key in {bad_yaml}: expected keys of PolicyNodeConfig",
        ),
        (["--resume", str(tmp_path / "nothing")], "run_config.yaml does not exist"),
    ]
    for args, message in cases:
        out = tmp_path / f"run{len(args)}"
        res = run([*args, "--out", str(out)], ros_env, timeout=120)
        assert res.returncode == 2, (args, res.stdout, res.stderr)
        assert message in res.stderr, (args, res.stderr)
        assert not out.exists(), f"{args}: a run folder was made for an invalid configuration"
    # --help always works, and lists the flags the issue asks for
    res = run(["--help"], ros_env, timeout=60)
    assert res.returncode == 0
    for flag in ("--env", "--variant", "--k", "--demos", "--steps", "--seed", "--envs", "--learners", "--device",
                 "--out", "--resume", "--config"):  # fmt: skip
        assert flag in res.stdout


def test_run_level_checks_fail_before_anything_starts(tmp_path, ros_env, demos):
    """Each check the orchestrator can make fails before any node process or run folder exists: one line, the
    fix, exit status 2. The GPU check runs on this machine, which has no GPU; the renderer check with libEGL
    really missing (masked in a mount namespace); the ROS domain check with every domain id really held."""
    import torch

    assert not torch.cuda.is_available(), "the device check needs a machine without a GPU"
    base = ["--demos", str(demos), "--num-demos", "4", "--env", "InvertedPendulum-v5", "--device", "cpu"]
    sized = tmp_path / "sized.yaml"
    sized.write_text(yaml.safe_dump({"sim": {"size": 64}, "learner": {"size": 64}}))
    cases = [
        (
            [*base, "--device", "cuda"],
            (),
            "invalid device 'cuda': no CUDA device is available here; use --device auto or cpu",
        ),
        (
            [*base, "--env", "Reacher-v5"],
            (),
            f"invalid demos '{demos}': they show InvertedPendulum-v5 but the run trains on --env Reacher-v5; "
            "expected demonstrations of Reacher-v5",
        ),
        ([*base, "--colors", "3"], (), "their frames are grayscale (colors=1) but the run uses --colors 3"),
        ([*base, "--config", str(sized)], (), "their frames are 84x84 pixels but the learner uses size=64"),
        (
            [*base, "--out", "/proc/rm_run"],
            (),
            "invalid out '/proc/rm_run': its nearest existing parent /proc is not writable here",
        ),
        (
            base,
            masking(lib_path("libEGL.so.1")),
            "the simulator cannot render here: invalid backend 'egl': no EGL OpenGL library could be loaded here",
        ),
        (base, holding_all_domains(), "no free ROS domain: ROS_DOMAIN_ID 1-100 are all held"),
    ]
    for i, (args, prefix, message) in enumerate(cases):
        out = tmp_path / f"run{i}"
        res = run(["--out", str(out), *args], ros_env, timeout=300, prefix=prefix)
        assert res.returncode == 2, (args, res.stdout, res.stderr)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("run_system.py: error: "), (args, res.stderr)
        assert message in lines[0], (args, res.stderr)
        assert "run folder" not in res.stdout and not out.exists(), f"{args}: something was made"


def test_run_recovers_from_kill9_then_resumes_at_the_same_step(tmp_path, ros_env, demos):
    run_dir = tmp_path / "run"
    cfg = small_config(tmp_path / "small.yaml", demos, steps=256)  # 8 iterations of 32 transitions
    proc = subprocess.Popen(
        [sys.executable, str(RUN_SYSTEM), "--config", str(cfg), "--out", str(run_dir)],
        cwd=REPO, env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        metrics = run_dir / "metrics.jsonl"
        wait_for(lambda: metrics.is_file() and len(rows(run_dir)) >= 2, 300, "two learner iterations", proc)
        pids = json.loads((run_dir / "pids.json").read_text())
        os.kill(pids["sim[w0]"], signal.SIGKILL)  # the simulator dies mid-run
        n_before = len(rows(run_dir))
        wait_for(
            lambda: len(rows(run_dir)) >= n_before + 2, 300, "iterations after the simulator's restart", proc
        )
        pids = json.loads((run_dir / "pids.json").read_text())
        os.kill(pids["learner[w0]"], signal.SIGKILL)  # then the learner: it resumes from its last checkpoint
        out, _ = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out
    assert "sim[w0] exited with code -9; restarting it" in out
    assert "learner[w0] exited with code -9; restarting it from its last checkpoint" in out
    status = json.loads((run_dir / "status.json").read_text())
    assert status["done"] and status["global_step"] == 256
    got = rows(run_dir)
    # nothing lost, nothing twice: one row per iteration, in order, up to the budget
    assert [r["charts/iteration"] for r in got] == list(range(1, 9))
    assert [r["charts/global_step"] for r in got] == [32 * i for i in range(1, 9)]
    for key in ("disc/accuracy", "losses/disc_bce", "ppo/policy_loss", "reward/mean", "charts/steps_per_s"):
        assert key in got[-1]
    for row in got:  # how long each rollout took to collect, and then waited for the learner
        assert row["time/collect_s"] > 0 and row["time/rollout_wait_s"] >= 0, row
    assert (run_dir / "metrics.csv").read_text().count("\n") == 9
    assert list((run_dir / "checkpoints").glob("iter_0000008.safetensors"))
    assert list((run_dir / "tensorboard").iterdir())
    assert (run_dir / "plots" / "learning_curve.png").stat().st_size > 0
    assert "start #2" in (run_dir / "logs" / "sim_w0.log").read_text()
    assert not children_alive(json.loads((run_dir / "pids.json").read_text()))

    # --resume refuses what would change the learned state, naming the flag and the run's value; nothing changes
    saved = (run_dir / "run_config.yaml").read_text()
    changed = tmp_path / "changed.yaml"
    changed.write_text(yaml.safe_dump({"algo": {"t_max": 2}, "learner": {"torch_threads": 1}}))
    for args, message in (
        (["--variant", "rm-nl-nl"], "invalid --variant 'rm-nl-nl' with --resume: the run "
         f"{run_dir} has variant='baseline', and it cannot change once the run has a checkpoint"),
        (["--k", "8"], "invalid --k 8 with --resume: the run"),
        (["--config", str(changed)], f"invalid algo.t_max 2 in {changed} with --resume: the run {run_dir} has "
         "algo.t_max=1"),
        (["--out", str(tmp_path / "elsewhere")], "a resumed run stays in its folder"),
    ):  # fmt: skip
        res = run(["--resume", str(run_dir), *args], ros_env, timeout=120)
        assert res.returncode == 2, (args, res.stdout, res.stderr)
        assert message in res.stderr and len(res.stderr.strip().splitlines()) == 1, (args, res.stderr)
        assert "only --steps, --device" in res.stderr or "--out" in args
    assert (run_dir / "run_config.yaml").read_text() == saved

    # a run made on a GPU machine (device cuda in run_config.yaml and in its checkpoints) resumed here, without a
    # GPU: refused before anything starts, with the flag that moves it; with --device cpu it continues at step 256
    cfg_data = yaml.safe_load(saved)
    (run_dir / "run_config.yaml").write_text(yaml.safe_dump({**cfg_data, "device": "cuda"}))
    for ckpt in (run_dir / "checkpoints").glob("iter_*.safetensors"):
        rewrite_checkpoint_device(ckpt, "cuda")
    res = run(["--resume", str(run_dir), "--steps", "320"], ros_env, timeout=120)
    assert res.returncode == 2, res.stdout + res.stderr
    assert "invalid device 'cuda': no CUDA device is available here" in res.stderr
    assert f"resume here with: python run_system.py --resume {run_dir} --device cpu" in res.stderr
    res = run(["--resume", str(run_dir), "--steps", "320", "--device", "cpu"], ros_env)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "resuming with steps 256 -> 320, device 'cuda' -> 'cpu'" in res.stdout
    assert "run_system: done: the budget of 320 steps is spent." in res.stdout
    assert (
        yaml.safe_load((run_dir / "run_config.yaml").read_text())["device"] == "cpu"
    )  # kept for the next resume
    got = rows(run_dir)
    assert [r["charts/iteration"] for r in got] == list(range(1, 11))
    assert got[8]["charts/global_step"] == 288 and got[-1]["charts/global_step"] == 320
    learner_log = (run_dir / "logs" / "learner_w0.log").read_text()
    assert "resumed from" in learner_log and "at iteration 8, step 256" in learner_log
    assert not children_alive(json.loads((run_dir / "pids.json").read_text()))

    # a corrupted last checkpoint fails every start the same way: no restart, the run stops at once, exit 2, the
    # learner's error line last
    (run_dir / "checkpoints" / "iter_9999999.safetensors").write_bytes(b"not a checkpoint")
    starts = learner_log.count("===== run_system: start #")
    res = run(["--resume", str(run_dir), "--steps", "400"], ros_env)
    assert res.returncode == 2, res.stdout + res.stderr
    assert "restarting" not in res.stdout + res.stderr and "run_system: done" not in res.stdout
    assert "run_system: failed at start: learner[w0] refused its configuration" in res.stdout
    last = res.stderr.strip().splitlines()[-1]
    assert (
        last.startswith("run_system: learner[w0]: error: checkpoint ") and "iter_9999999.safetensors" in last
    )
    assert "is corrupt or truncated" in last
    learner_log = (run_dir / "logs" / "learner_w0.log").read_text()
    assert learner_log.count("===== run_system: start #") == starts + 1
    assert not children_alive(json.loads((run_dir / "pids.json").read_text()))


@pytest.mark.parametrize("spin_s", [0.0, 0.5])
def test_the_progress_monitor_closes_without_aborting_the_exit(ros_env, spin_s):
    """run_system.py's progress monitor closed just before the process exits (a run that fails at start): the
    process ends with run_system's own status, not an abort from rclpy's teardown."""
    code = (
        "import sys, time\n"
        "from rm_discriminator.system.orchestrator import Monitor\n"
        "monitor = Monitor(0)\n"
        f"time.sleep({spin_s})\n"
        "monitor.close()\n"
        "sys.exit(2)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], env=ros_env, cwd=REPO, capture_output=True, text=True,
                         timeout=60)  # fmt: skip
    assert res.returncode == 2, res.stdout + res.stderr
    assert "terminate called" not in res.stderr


def rewrite_checkpoint_device(path: Path, device: str) -> None:
    """Rewrite the device field of a checkpoint's learner configuration (as if it had been made on ``device``)."""
    from safetensors.torch import load_file

    from rm_discriminator.core.checkpoint import read_meta, save_checkpoint

    meta, tensors = read_meta(path), load_file(str(path))
    meta.pop("format")
    meta["learner_config"]["device"] = device
    save_checkpoint(path, tensors, meta)


def test_endings_config_error_then_restart_in_place_crash_loop_and_ctrl_c(tmp_path, ros_env, demos):
    """How a run ends, said honestly with its exit status: a configuration error only a node can see (the learner's
    demo offset leaves no frames) stops the run at once, without a restart, with the learner's line last (2); the
    folder, which holds no checkpoint, starts again with a changed flag; a crash loop (3); Ctrl-C (130)."""
    run_dir = tmp_path / "run"
    cfg = small_config(tmp_path / "small.yaml", demos, steps=100_000)
    bad = yaml.safe_load(cfg.read_text())
    bad["learner"]["demo_frame_offset"] = 1000
    bad_cfg = tmp_path / "bad.yaml"
    bad_cfg.write_text(yaml.safe_dump(bad))
    res = run(["--config", str(bad_cfg), "--out", str(run_dir)], ros_env)
    out = res.stdout + res.stderr
    assert res.returncode == 2, out
    assert "restarting" not in out and "run_system: done" not in out
    assert "run_system: failed at start: learner[w0] refused its configuration" in res.stdout
    assert f"start again: python run_system.py --resume {run_dir} --FLAG VALUE" in res.stdout
    last = res.stderr.strip().splitlines()[-1]
    assert (
        last.startswith("run_system: learner[w0]: error: ") and "none left after frame_offset=1000" in last
    ), out
    assert (run_dir / "logs" / "learner_w0.log").read_text().count("===== run_system: start #") == 1
    assert not children_alive(json.loads((run_dir / "pids.json").read_text()))

    # no checkpoint, nothing learned: the same folder starts again with changed flags (here in a config file);
    # then the simulator is killed with --max-restarts 0: a crash loop
    fixed = tmp_path / "fixed.yaml"
    fixed.write_text(yaml.safe_dump({"learner": {"demo_frame_offset": 0}}))
    proc = subprocess.Popen(
        [sys.executable, str(RUN_SYSTEM), "--resume", str(run_dir), "--config", str(fixed), "--max-restarts", "0"],
        cwd=REPO, env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        wait_for(lambda: (run_dir / "metrics.jsonl").is_file() and rows(run_dir), 300, "an iteration", proc)
        wait_for(lambda: list((run_dir / "checkpoints").glob("iter_*.safetensors")), 60, "a checkpoint", proc)
        os.kill(json.loads((run_dir / "pids.json").read_text())["sim[w0]"], signal.SIGKILL)
        out, _ = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 3, out
    assert "resuming with max_restarts 3 -> 0, learner.demo_frame_offset 1000 -> 0 (no checkpoint yet" in out
    assert "crash loop: sim[w0] died 1 times within 120 s" in out and "sim_w0.log" in out
    assert "run_system: stopped by a crash loop at step" in out and "run_system: done" not in out
    assert f"continue   : python run_system.py --resume {run_dir}   (after fixing the cause)" in out
    assert not children_alive(json.loads((run_dir / "pids.json").read_text()))

    # Ctrl-C: the learner checkpoints, the run says so, exit 130
    n = len(rows(run_dir))
    proc = subprocess.Popen(
        [sys.executable, str(RUN_SYSTEM), "--resume", str(run_dir)],
        cwd=REPO, env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        wait_for(lambda: len(rows(run_dir)) > n, 300, "an iteration after the resume", proc)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, out
    assert "run_system: stopped by Ctrl-C (or SIGTERM) at step" in out and "run_system: done" not in out
    assert f"continue   : python run_system.py --resume {run_dir}\n" in out
    assert not json.loads((run_dir / "status.json").read_text())["done"]
    assert not children_alive(json.loads((run_dir / "pids.json").read_text()))
