"""The value network's steps on a thread of their own learn the same as on the training thread.

Two short fixed-seed InvertedPendulum-v5 runs through run_system.py (one environment, the Non-Local networks),
``learner.critic_thread`` on and off, with many value-network steps per iteration (16 epochs of PPO) so that a
rollout is complete before they are and the next update starts beside them: the run with the thread says so in
its rows (``time/critic_wait_s``). What is learned must not change: every loss and statistic of every row, and
every tensor of the final checkpoint, bit for bit.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from safetensors.numpy import load_file

REPO = Path(__file__).resolve().parents[1]
LEARNED = ("losses/", "disc/", "ppo/", "reward/")
"""The row fields that follow from the seed alone (the others are times, rates and monitoring)."""

pytestmark = pytest.mark.ros


def one_run(tmp_path: Path, demos: Path, env: dict[str, str], critic_thread: bool) -> Path:
    out = tmp_path / f"critic_thread_{critic_thread}"
    cfg = {
        "env": "InvertedPendulum-v5",
        "variant": "rm-nl-nl",
        "k": 2,
        "demos": str(demos),
        "num_demos": 4,
        "steps": 128,  # 4 iterations of 32 transitions
        "seed": 3,
        "envs": 1,
        "checkpoint_every": 10,  # a checkpoint due would make the next update wait for the critic
        "progress": False,
        "device": "cpu",
        "learner": {"c_max": 32, "critic_thread": critic_thread},
        "algo": {"t_max": 1, "d_max": 1, "disc_batch_size": 16},
        "ppo": {"minibatch_size": 16, "update_epochs": 16},
    }
    path = tmp_path / f"critic_thread_{critic_thread}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    res = subprocess.run(
        [sys.executable, str(REPO / "run_system.py"), "--config", str(path), "--out", str(out)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=400,
    )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    return out


def learned(run_dir: Path) -> tuple[list[dict], dict, list[dict]]:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    fields = [{k: v for k, v in r.items() if k.startswith(LEARNED)} for r in rows]
    (ckpt,) = sorted((run_dir / "checkpoints").glob("iter_*.safetensors"))
    return fields, load_file(str(ckpt)), rows


def test_critic_steps_on_their_own_thread_learn_the_same(tmp_path, ros_env, demos):
    on_fields, on_tensors, on_rows = learned(one_run(tmp_path, demos, ros_env, critic_thread=True))
    off_fields, off_tensors, off_rows = learned(one_run(tmp_path, demos, ros_env, critic_thread=False))
    assert (
        [r["charts/iteration"] for r in on_rows] == [1, 2, 3, 4] == [r["charts/iteration"] for r in off_rows]
    )
    for row in on_rows + off_rows:  # every row whole: the critic's metrics and the rollout's times with it
        assert {"ppo/value_loss", "ppo/explained_variance", "time/ppo_critic_s", "time/collect_s"} <= set(row)
    assert any("time/critic_wait_s" in r for r in on_rows), "no update started beside the critic's steps"
    assert not any("time/critic_wait_s" in r for r in off_rows)
    assert on_fields == off_fields
    assert on_tensors.keys() == off_tensors.keys()
    differing = [k for k in on_tensors if on_tensors[k].tobytes() != off_tensors[k].tobytes()]
    assert not differing, differing
