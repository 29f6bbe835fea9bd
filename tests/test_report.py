"""Report generation from a synthetic runs folder: plots exist and are PNGs, the table has the right rows,
columns and hand-computed areas (rm_discriminator.experiments.report)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rm_discriminator.experiments.report import (
    ReportError,
    find_run_dirs,
    learning_curve,
    load_run,
    mean_std_curve,
    read_run_identity,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def write_run(folder: Path, steps, returns, key="charts/eval_return", extra_rows=()) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rows = [{"charts/global_step": s, key: r, "losses/disc": 0.5} for s, r in zip(steps, returns)]
    rows = list(extra_rows) + rows
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return folder


@pytest.fixture
def sweep(tmp_path: Path) -> Path:
    """Two envs x two variants x two seeds at k=4, one variant at k=8; seed 1 of Hopper rm-nl-nl stopped early."""
    root = tmp_path / "sweep"
    steps = [1000, 2000, 3000]
    for seed in (0, 1):
        write_run(root / "Hopper-v5/baseline/k4" / f"seed{seed}", steps, [10.0 + seed, 20.0, 30.0])
        s = steps if seed == 0 else steps[:2]
        write_run(root / "Hopper-v5/rm-nl-nl/k4" / f"seed{seed}", s, [100.0, 200.0, 300.0][: len(s)])
        write_run(root / "Walker2d-v5/baseline/k4" / f"seed{seed}", steps, [5.0, 5.0, 5.0])
        write_run(root / "Walker2d-v5/rm-nl-nl/k4" / f"seed{seed}", steps, [50.0, 60.0, 70.0 + seed])
        write_run(root / "Hopper-v5/rm-l-l/k8" / f"seed{seed}", steps, [1.0, 2.0, 3.0])
    ev = root / "Hopper-v5/rm-nl-nl/k4/seed0/evaluations"
    ev.mkdir()
    (ev / "clean.json").write_text(json.dumps({"mean_return": 310.0, "occlusion": None, "global_step": 3000}))
    # a copy of an earlier checkpoint evaluated along the run: in its curve, not in the robustness table
    (ev / "early.json").write_text(json.dumps({"mean_return": 90.0, "occlusion": None, "global_step": 1000}))
    (ev / "occ.json").write_text(
        json.dumps({"mean_return": 150.0, "occlusion": {"period": 20, "duration": 5, "size": 30}})
    )
    # a file that is not an evaluation record is ignored; a truncated last metrics line too
    (root / "Hopper-v5/baseline/k4/seed0/metrics.jsonl").open("a").write('{"charts/env_steps": 40')
    return root


def test_report_cli_writes_plots_and_paper_table(sweep: Path, tmp_path: Path):
    out = tmp_path / "report"
    proc = subprocess.run(
        [sys.executable, "-m", "rm_discriminator.experiments.report", str(sweep), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    for name in (
        "curves_Hopper-v5_k4.png",
        "ccdf_Hopper-v5_k4.png",
        "curves_Walker2d-v5_k4.png",
        "ccdf_Walker2d-v5_k4.png",
        "curves_Hopper-v5_k8.png",
        "ccdf_Hopper-v5_k8.png",
    ):
        data = (out / name).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 5000, name
    md = (out / "summary.md").read_text()
    assert "docs/evaluation.md" in md and "README" not in md  # the definitions' page, not a README section
    lines = md.split("## Area under CCDF, k=4")[1].split("##")[0].strip().splitlines()
    assert lines[0] == "| Method | area under CCDF, Hopper-v5 | area under CCDF, Walker2d-v5 |"
    # Hopper k=4 budget = 2000 (rm-nl-nl seed 1 stopped there):
    # baseline: (10 + 20) + (11 + 20) = 61; rm-nl-nl: (100 + 200) * 2 = 600
    # Walker2d k=4 budget = 3000: baseline 5 * 6 = 30; rm-nl-nl (50+60+70) + (50+60+71) = 361
    assert lines[2] == "| Baseline | 61 | 30 |"
    assert lines[3] == "| RM-NL-NL (ours) | **600** | **361** |"
    assert len(lines) == 4
    k8 = md.split("## Area under CCDF, k=8")[1].split("##")[0].strip().splitlines()
    assert k8[0] == "| Method | area under CCDF, Hopper-v5 |" and k8[2] == "| RM-L-L (ours) | 12 |"
    assert (
        "| Hopper-v5 | 4 | RM-NL-NL (ours) | occlusion period=20 duration=5 size=30 | 1 | 150.0 +/- 0.0 |"
        in md
    )
    assert "| Hopper-v5 | 4 | RM-NL-NL (ours) | clean | 1 | 310.0 +/- 0.0 |" in md
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["runs"]) == 10
    row = next(r for r in summary["table"] if r["env"] == "Hopper-v5" and r["method"] == "baseline")
    assert row["step_budget"] == 2000 and row["evaluation_points"] == 4 and row["area_normalized"] == 61 / 4


def test_step_budget_option_truncates_the_table(sweep: Path, tmp_path: Path):
    from rm_discriminator.experiments.report import write_summary

    runs = [load_run(d) for d in find_run_dirs([sweep])]
    summary = write_summary(runs, tmp_path / "r", step_budget=1000)
    row = next(r for r in summary["table"] if r["env"] == "Walker2d-v5" and r["method"] == "rm-nl-nl")
    assert row["step_budget"] == 1000 and row["area_under_ccdf"] == 100.0  # 50 + 50 at step 1000


def test_mean_std_envelope(sweep: Path):
    runs = [load_run(d) for d in find_run_dirs([sweep / "Walker2d-v5/rm-nl-nl"])]
    x, mean, std = mean_std_curve(runs, budget=3000)
    np.testing.assert_allclose(x, [1000, 2000, 3000])
    np.testing.assert_allclose(mean, [50.0, 60.0, 70.5])
    np.testing.assert_allclose(std, [0.0, 0.0, 0.5])


def test_identity_from_config_file_and_run_name(tmp_path: Path):
    run = write_run(tmp_path / "InvertedPendulum-v5-rm-l-nl-k8-s3-20261214-010203", [1], [1.0])
    assert read_run_identity(run) == {"env": "InvertedPendulum-v5", "method": "rm-l-nl", "k": 8, "seed": 3}
    cfg = write_run(tmp_path / "custom", [1], [1.0])
    (cfg / "run_config.yaml").write_text("env: Reacher-v5\nvariant: baseline\nk: 4\nseed: 7\ntag: offset2\n")
    assert read_run_identity(cfg) == {"env": "Reacher-v5", "method": "baseline+offset2", "k": 4, "seed": 7}
    control = write_run(tmp_path / "Reacher-v5-rm-nl-nl-k4-s0-x", [1], [1.0])
    (control / "run_config.yaml").write_text(
        "env: Reacher-v5\nvariant: rm-nl-nl\nk: 4\nseed: 0\nlearner:\n  reward_mode: constant\n"
    )
    assert read_run_identity(control)["method"] == "rm-nl-nl+constant-reward"
    (control / "run_config.yaml").write_text(  # the tree of this version: reward_mode lives in algo:
        "env: Reacher-v5\nvariant: rm-nl-nl\nk: 4\nseed: 0\nlearner:\n  c_max: 1024\nalgo:\n  reward_mode: constant\n"
    )
    assert read_run_identity(control)["method"] == "rm-nl-nl+constant-reward"


def test_learning_curve_falls_back_to_training_returns(tmp_path: Path):
    run = write_run(tmp_path / "r", [5, 10], [1.0, 2.0], key="charts/episode_return")
    steps, rets, key = learning_curve(
        [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    )
    assert key == "charts/episode_return" and steps.tolist() == [5, 10] and rets.tolist() == [1.0, 2.0]


def test_bad_input_errors(tmp_path: Path):
    with pytest.raises(ReportError, match="no such run folder"):
        find_run_dirs([tmp_path / "nope"])
    run = write_run(tmp_path / "Hopper-v5/baseline/k4/seed0", [1], [1.0], key="losses/other")
    with pytest.raises(ReportError, match=r"no return metric .* pass --metric KEY"):
        load_run(run)
    odd = write_run(tmp_path / "odd", [1], [1.0])
    with pytest.raises(ReportError, match="cannot tell the run's env, variant, k, seed"):
        load_run(odd)
    bad = tmp_path / "Hopper-v5/baseline/k4/seed1"
    write_run(bad, [1], [1.0])
    (bad / "metrics.jsonl").write_text('garbage\n{"charts/env_steps": 1, "charts/eval_return": 1}\n')
    with pytest.raises(ReportError, match="metrics.jsonl:1: not a JSON object"):
        load_run(bad)


def test_cli_no_runs_is_a_clear_error(tmp_path: Path):
    (tmp_path / "empty").mkdir()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "rm_discriminator.experiments.report",
            str(tmp_path / "empty"),
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "no run folder under" in proc.stderr and "metrics.jsonl or metrics.csv" in proc.stderr


def test_metrics_csv_is_read_like_jsonl(tmp_path: Path):
    run = tmp_path / "Hopper-v5/rm-l-nl/k8/seed2"
    run.mkdir(parents=True)
    (run / "metrics.csv").write_text(
        "charts/global_step,charts/episode_return,disc/accuracy\n1024,12.5,0.6\n2048,30.0,0.7\n"
    )
    rec = load_run(run)
    assert (rec.env, rec.method, rec.k, rec.seed) == ("Hopper-v5", "rm-l-nl", 8, 2)
    assert rec.metric == "charts/episode_return"
    assert rec.steps.tolist() == [1024.0, 2048.0] and rec.returns.tolist() == [12.5, 30.0]
    assert load_run(run, metric="disc/accuracy").returns.tolist() == [0.6, 0.7]


def test_report_draws_attention_maps_at_the_runs_checkpoints(tmp_path: Path):
    from rm_discriminator.core.checkpoint import save_learner
    from rm_discriminator.core.config import LearnerConfig
    from rm_discriminator.core.learner import Learner

    run = write_run(tmp_path / "runs" / "InvertedPendulum-v5-rm-nl-nl-k2-s0-x", [64, 128], [5.0, 6.0])
    (run / "run_config.yaml").write_text("env: InvertedPendulum-v5\nvariant: rm-nl-nl\nk: 2\nseed: 0\n")
    learner = Learner(LearnerConfig(variant="rm-nl-nl", k=2, device="cpu", c_max=64, total_steps=128), 1)
    for it in (1, 2):
        extra = {"env_id": "InvertedPendulum-v5", "global_step": 64 * it}
        save_learner(run / "checkpoints" / f"iter_{it:07d}.safetensors", learner, extra=extra)
    baseline = write_run(
        tmp_path / "runs" / "InvertedPendulum-v5-baseline-k2-s0-x", [64], [1.0]
    )  # no checkpoint
    assert baseline.is_dir()
    out = tmp_path / "report"
    proc = subprocess.run(
        [sys.executable, "-m", "rm_discriminator.experiments.report", str(tmp_path / "runs"), "--out", str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    figures = sorted(p.name for p in out.glob("attention_*.png"))
    assert figures == ["attention_001_InvertedPendulum-v5-rm-nl-nl-k2-s0-x.png"]
    assert (out / figures[0]).read_bytes()[:8] == PNG_MAGIC
    assert f"![{figures[0]}]({figures[0]})" in (out / "summary.md").read_text()
    proc = subprocess.run(
        [sys.executable, "-m", "rm_discriminator.experiments.report", str(tmp_path / "runs"), "--out", str(tmp_path / "r2"),
         "--no-attention"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0 and not list((tmp_path / "r2").glob("attention_*.png")), proc.stderr


def probe_record(step: int, offset: float, episodes: int = 10, **extra) -> str:
    rec = {"mean_return": 1000.0, "occlusion": None, "sample": False, "target_x": 0.5}
    return json.dumps({**rec, "global_step": step, "mean_abs_offset": offset, "episodes": episodes, **extra})


def test_evaluation_curve_takes_the_clean_records_in_step_order(tmp_path: Path):
    run = write_run(tmp_path / "InvertedPendulum-v5/rm-nl-nl/k4/seed0", [1000, 2000], [10.0, 20.0])
    ev = run / "evaluations"
    ev.mkdir()
    (ev / "a.json").write_text(probe_record(2000, 0.2))
    (ev / "b.json").write_text(probe_record(1000, 0.5))
    (ev / "c.json").write_text(
        probe_record(2000, 0.9, episodes=3)
    )  # fewer episodes at the same step: dropped
    (ev / "d.json").write_text(probe_record(3000, 0.7, occlusion={"period": 20, "duration": 5, "size": 30}))
    (ev / "e.json").write_text(probe_record(3000, 0.6, sample=True))  # not the clean condition
    (ev / "f.json").write_text(json.dumps({"mean_return": 5.0, "occlusion": None, "global_step": 3000}))
    from rm_discriminator.experiments.report import evaluation_curve

    steps, offsets = evaluation_curve(load_run(run), "mean_abs_offset")
    assert steps.tolist() == [1000.0, 2000.0] and offsets.tolist() == [0.5, 0.2]
    steps, returns = evaluation_curve(load_run(run))  # the return: f has no probe metric but counts here
    assert steps.tolist() == [1000.0, 2000.0, 3000.0] and returns.tolist() == [1000.0, 1000.0, 5.0]
    plain = write_run(tmp_path / "InvertedPendulum-v5/baseline/k4/seed0", [1000], [10.0])
    assert evaluation_curve(load_run(plain), "mean_abs_offset")[0].size == 0


def test_report_plots_the_evaluation_curves_where_runs_have_two_records(tmp_path: Path):
    from rm_discriminator.experiments.report import write_summary

    run = write_run(tmp_path / "runs/InvertedPendulum-v5/rm-nl-nl/k4/seed0", [1000, 2000], [10.0, 20.0])
    (run / "evaluations").mkdir()
    for i, (step, offset) in enumerate([(1000, 0.45), (2000, 0.04)]):
        (run / "evaluations" / f"{i}.json").write_text(probe_record(step, offset))
    hopper = write_run(tmp_path / "runs/Hopper-v5/rm-nl-nl/k4/seed0", [1000, 2000], [10.0, 20.0])
    (hopper / "evaluations").mkdir()
    (hopper / "evaluations" / "final.json").write_text(
        json.dumps({"mean_return": 50.0, "occlusion": None, "global_step": 2000, "episodes": 10})
    )  # one checkpoint: no curve
    runs = [load_run(d) for d in find_run_dirs([tmp_path / "runs"])]
    summary = write_summary(runs, tmp_path / "out", attention=False)
    assert "probe_InvertedPendulum-v5_k4.png" in summary["plots"]
    assert "evaluation_InvertedPendulum-v5_k4.png" in summary["plots"]
    assert not any(p.startswith(("probe_Hopper", "evaluation_Hopper")) for p in summary["plots"])
    assert summary["evaluation"] == [
        {"run": str(run), "steps": [1000.0, 2000.0], "mean_return": [1000.0, 1000.0]}
    ]
    data = (tmp_path / "out" / "probe_InvertedPendulum-v5_k4.png").read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 5000
    assert summary["probe"] == [{"run": str(run), "steps": [1000.0, 2000.0], "mean_abs_offset": [0.45, 0.04]}]
    md = (tmp_path / "out" / "summary.md").read_text()
    assert "| InvertedPendulum-v5 | 4 | RM-NL-NL (ours) | seed0 | 2 | 0.450 at 1,000, 0.040 at 2,000 |" in md
    assert (
        "| InvertedPendulum-v5 | 4 | RM-NL-NL (ours) | seed0 | 2 | 1000.0 at 1,000, 1000.0 at 2,000 |" in md
    )
