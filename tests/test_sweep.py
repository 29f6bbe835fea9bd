"""Sweep planning and resume (rm_discriminator.experiments.sweep) on a synthetic folder tree of run folders."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from rm_discriminator.experiments.sweep import (
    SweepConfig,
    parse_occlusion,
    parse_seeds,
    plan_sweep,
    run_command,
    run_state,
)
from rm_msgs_py.errors import ConfigError


def make_run(folder: Path, *, status=None, started=True, ckpt=False, metrics_steps=()) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    if started:
        (folder / "run_config.yaml").write_text(
            "env: InvertedPendulum-v5\nvariant: baseline\nk: 4\nseed: 0\n"
        )
    if status is not None:
        (folder / "status.json").write_text(json.dumps(status))
    if ckpt:
        (folder / "checkpoints").mkdir(exist_ok=True)
        (folder / "checkpoints" / "iter_0000003.safetensors").write_bytes(b"x")
    if metrics_steps:
        rows = [{"charts/global_step": s, "charts/episode_return": 1.0} for s in metrics_steps]
        (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"charts/glo')
    return folder


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    out = tmp_path / "sweep"
    env = out / "InvertedPendulum-v5"
    make_run(env / "baseline/k4/seed0", status={"done": True, "global_step": 1024})  # complete
    make_run(env / "rm-nl-nl/k4/seed0", status={"done": False, "global_step": 512}, ckpt=True)  # interrupted
    make_run(env / "rm-nl-nl/k4/seed1", ckpt=True, metrics_steps=(512, 1024))  # no status file: fallback
    make_run(env / "baseline/k4/seed1", started=False)  # folder made, never started
    return out


def cfg(out: Path, **kw) -> SweepConfig:
    values = dict(
        variants=("baseline", "rm-nl-nl"),
        envs=("InvertedPendulum-v5",),
        seeds=("0..1",),
        k=(4,),
        steps=1024,
        out=str(out),
    )
    values.update(kw)
    return SweepConfig(**values)


def test_plan_skips_complete_resumes_partial_starts_new(tree: Path):
    plan = plan_sweep(cfg(tree))
    states = {(r.method, r.seed): r.state for r in plan}
    assert states == {
        ("baseline", 0): "complete",
        ("rm-nl-nl", 0): "partial",
        ("baseline", 1): "new",
        ("rm-nl-nl", 1): "complete",
    }
    assert [(r.seed, r.variant) for r in plan] == [
        (0, "baseline"),
        (0, "rm-nl-nl"),
        (1, "baseline"),
        (1, "rm-nl-nl"),
    ]
    partial = next(r for r in plan if r.state == "partial")
    cmd = run_command(cfg(tree), partial)
    assert cmd[1].endswith("run_system.py") and cmd[2:] == [
        "--resume",
        str(partial.folder),
        "--steps",
        "1024",
        "--no-progress",
    ]
    new = next(r for r in plan if r.state == "new")
    cmd = run_command(cfg(tree), new, extra=["--envs", "2"])
    assert cmd[2:] == [
        "--env",
        "InvertedPendulum-v5",
        "--variant",
        "baseline",
        "--k",
        "4",
        "--seed",
        "1",
        "--num-demos",
        "8",
        "--steps",
        "1024",
        "--out",
        str(new.folder),
        "--no-progress",
        "--envs",
        "2",
    ]


def test_larger_budget_turns_complete_runs_into_partial_ones(tree: Path):
    plan = plan_sweep(cfg(tree, steps=2048))
    assert {(r.method, r.seed): r.state for r in plan if r.seed == 0} == {
        ("baseline", 0): "partial",
        ("rm-nl-nl", 0): "partial",
    }
    assert run_state(tree / "InvertedPendulum-v5/rm-nl-nl/k4/seed1", 2048) == ("partial", 1024)


def test_fallback_needs_a_checkpoint(tmp_path: Path):
    folder = make_run(tmp_path / "r", metrics_steps=(1024,))  # metrics reached the budget, no checkpoint
    assert run_state(folder, 1024) == ("partial", 1024)
    (folder / "status.json").write_text("{torn")
    assert run_state(folder, 1024) == ("partial", 1024)


def test_misaligned_demos_get_their_own_tagged_folders(tree: Path):
    c = cfg(tree, demo_frame_offset=3)
    plan = plan_sweep(c)
    assert {r.method for r in plan} == {"baseline+offset3", "rm-nl-nl+offset3"}
    assert all(r.state == "new" and "+offset3/k4/" in r.folder.as_posix() for r in plan)
    cmd = run_command(c, plan[0])
    config = Path(cmd[cmd.index("--config") + 1])
    assert yaml.safe_load(config.read_text()) == {"learner": {"demo_frame_offset": 3}}
    assert plan[0].identity() == {
        "env": "InvertedPendulum-v5",
        "variant": "baseline",
        "k": 4,
        "seed": 0,
        "tag": "offset3",
    }
    assert cfg(tree, demo_rate_mismatch=1.5).method_tag == "rate1.5"


def test_seed_and_occlusion_parsing():
    assert parse_seeds(["0..9"]) == list(range(10))
    assert parse_seeds(["3", "1,2", "1"]) == [3, 1, 2]
    assert parse_occlusion("20:5:30") == (20, 5, 30)
    with pytest.raises(ConfigError, match="invalid seeds '9..0': expected integers >= 0 or inclusive ranges"):
        parse_seeds(["9..0"])
    with pytest.raises(ConfigError, match="invalid occlusion '5:9:30': expected PERIOD:DURATION:SIZE"):
        parse_occlusion("5:9:30")
    with pytest.raises(ConfigError, match="invalid variants 'rm-x'"):
        SweepConfig(variants=("rm-x",))


def test_dry_run_cli_prints_the_plan(tree: Path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "rm_discriminator.experiments.sweep",
            "--variants",
            "baseline",
            "rm-nl-nl",
            "--envs",
            "InvertedPendulum-v5",
            "--seeds",
            "0..1",
            "--k",
            "4",
            "--steps",
            "1024",
            "--out",
            str(tree),
            "--dry-run",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "4 runs in" in proc.stdout and "2 complete, 1 to resume, 1 to start" in proc.stdout
    assert f"[partial ] {tree}/InvertedPendulum-v5/rm-nl-nl/k4/seed0 (step 512)" in proc.stdout
    bad = subprocess.run(
        [sys.executable, "-m", "rm_discriminator.experiments.sweep", "--seeds", "x", "--dry-run"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "invalid seeds 'x'" in bad.stderr


def test_execute_starts_nothing_when_every_run_is_complete(tmp_path: Path, capsys):
    from rm_discriminator.experiments.sweep import execute

    out = tmp_path / "sweep"
    for seed in (0, 1):
        make_run(
            out / f"InvertedPendulum-v5/baseline/k4/seed{seed}", status={"done": True, "global_step": 1024}
        )
    rc = execute(cfg(out, variants=("baseline",)))
    assert rc == 0
    text = capsys.readouterr().out
    assert "2 complete, 0 to resume, 0 to start" in text and "2/2 runs complete" in text
    assert f"python -m rm_discriminator.experiments.report {out} --out {out}/report" in text
    assert not list(out.rglob("sweep.log"))


def test_pool_runs_real_processes_with_logs(tmp_path: Path):
    from rm_discriminator.experiments.sweep import Pool

    pool = Pool(2)
    code = "import sys; print('hello', sys.argv[1]); raise SystemExit(int(sys.argv[1]))"
    statuses: dict[int, int] = {}
    for i in range(3):
        pool.start([sys.executable, "-c", code, str(i)], tmp_path / f"r{i}" / "sweep.log", i)
        assert len(pool.running) <= 2
        if len(pool.running) == 2:
            statuses.update(pool.wait_slot())
            assert len(pool.running) < 2
    statuses.update(pool.drain())
    assert not pool.running
    assert statuses == {0: 0, 1: 1, 2: 2}  # every run's exit status comes back with its tag
    assert "hello 2" in (tmp_path / "r2" / "sweep.log").read_text()
    assert (tmp_path / "r0" / "sweep.log").read_text().startswith("\n$ ")
