"""python -m rm_discriminator.experiments.rl (plain RL from pixels, in-process): a tiny run writes metrics and a checkpoint,
--resume continues at the same step, and a bad option fails with the valid choices."""

from __future__ import annotations

import json
import subprocess
import sys

from rm_discriminator.core.checkpoint import read_meta


def run_rl(*args: str, timeout: float = 400) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rm_discriminator.experiments.rl", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_tiny_rl_run_writes_metrics_and_checkpoint_and_resumes(tmp_path):
    out = tmp_path / "rl"
    common = ["--env", "InvertedPendulum-v5", "--arch", "nature", "--k", "2", "--c-max", "16", "--envs", "2"]
    common += ["--device", "cpu", "--threads", "1", "--no-progress", "--out", str(out)]
    flags = ["--log-std-init", "-1.5", "--standardize-rewards", "--gamma", "0.9", "--target-kl", "0.05"]
    flags += ["--augment", "policy"]
    proc = run_rl(*common, "--steps", "32", *flags)
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["charts/env_steps"] for m in lines] == [16.0, 32.0]
    assert all("ppo/policy_loss" in m and "disc/accuracy" not in m for m in lines)
    meta = read_meta(out / "checkpoint.safetensors")
    assert meta["counters"] == {"iteration": 2, "env_steps": 32}
    assert meta["learner_config"]["reward_mode"] == "env" and meta["learner_config"]["arch"] == "nature"
    assert meta["learner_config"]["log_std_init"] == -1.5 and meta["learner_config"]["standardize_rewards"]
    assert meta["ppo_config"]["gamma"] == 0.9 and meta["ppo_config"]["target_kl"] == 0.05
    assert meta["learner_config"]["augment"] == "policy"
    # the evaluation command reads the step count of a plain-RL checkpoint from the learner's counter
    from rm_discriminator.experiments.evaluation import load_policy

    assert load_policy(out / "checkpoint.safetensors").global_step == 32
    # the report groups the run as plain RL on the environment's reward, beside the imitation runs
    from rm_discriminator.experiments.report import read_run_identity

    ident = {"env": "InvertedPendulum-v5", "method": "rl-nature+env-reward", "k": 2, "seed": 0}
    assert read_run_identity(out) == ident
    proc = run_rl(*common, "--steps", "48", "--resume")
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["charts/env_steps"] for m in lines] == [16.0, 32.0, 48.0]
    assert read_meta(out / "checkpoint.safetensors")["counters"]["iteration"] == 3


def test_bad_arch_fails_with_the_valid_choices(tmp_path):
    proc = run_rl("--arch", "resnet", "--out", str(tmp_path / "x"), timeout=120)
    assert proc.returncode == 2
    assert "invalid arch 'resnet': expected one of nature, impala, local, nonlocal" in proc.stderr
    assert not (tmp_path / "x").exists()
    proc = run_rl("--log-std-init", "5", "--out", str(tmp_path / "y"), timeout=120)
    assert proc.returncode == 2
    assert "invalid log_std_init 5.0: expected a finite value in [-10, 2]" in proc.stderr
    assert not (tmp_path / "y").exists()
    proc = run_rl("--gamma", "1.5", "--out", str(tmp_path / "z"), timeout=120)
    assert proc.returncode == 2
    assert "invalid gamma 1.5: expected a value in [0.0, 1.0]" in proc.stderr
    assert not (tmp_path / "z").exists()
    proc = run_rl("--augment", "reward", "--out", str(tmp_path / "w"), timeout=120)
    assert proc.returncode == 2
    assert "invalid augment 'reward': expected one of none, policy" in proc.stderr
    assert not (tmp_path / "w").exists()


def test_ctrl_c_ends_the_run_with_a_line_that_says_how_to_resume(tmp_path):
    import os
    import signal
    import time

    out = tmp_path / "rl"
    args = ["--env", "InvertedPendulum-v5", "--arch", "nature", "--k", "2", "--c-max", "16", "--envs", "1"]
    args += ["--device", "cpu", "--threads", "1", "--no-progress", "--steps", "100000", "--out", str(out)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "rm_discriminator.experiments.rl", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 300
        metrics = out / "metrics.jsonl"
        while not (metrics.exists() and metrics.read_text().count("\n") >= 2):
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "no two iterations within 300 s"
            time.sleep(0.2)
        os.kill(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert f"interrupted: {out / 'checkpoint.safetensors'} holds the last finished iteration" in err
    assert f"continue with --resume --out {out}" in err
    # the metrics line of an iteration is written before its checkpoint: at least the first one is saved
    assert read_meta(out / "checkpoint.safetensors")["counters"]["env_steps"] >= 16
