"""The run's configuration tree (rm_discriminator.system.config.RunConfig): every option reachable the same way
from a flag, the --config YAML file and (in the node that uses it) a ROS parameter; errors that name the option,
the value and the choices; --show-config that --config reads back; --help without torch or rclpy.

The options are generated from the dataclasses, so a field added to any config is checked without a new test."""

from __future__ import annotations

import os
import subprocess
import sys
import typing
from pathlib import Path

import pytest
import yaml

from rm_discriminator.system.config import RunConfig, compose, ros_params_yaml
from rm_discriminator.system.orchestrator import make_plan
from rm_msgs_py.config import deep_update, from_dict, linked_options, options
from rm_msgs_py.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]

CONTEXT = {
    "nnodes": {"master_addr": "10.0.0.1"},
    "node_rank": {"nnodes": 2, "master_addr": "10.0.0.1"},
    "algo.arch": {"algo": {"reward_mode": "constant"}},
}
"""Options whose other values are only valid together with another option (the rule is in the dataclass)."""


def _tree(path: tuple[str, ...], value) -> dict:
    out: dict = {}
    node = out
    for key in path[:-1]:
        node = node.setdefault(key, {})
    node[path[-1]] = value
    return out


def _get(obj, path: tuple[str, ...]):
    for key in path:
        obj = getattr(obj, key)
    return obj


def _choices(opt, context: dict) -> list:
    """The valid choices of a string option, read from its own error message."""
    try:
        from_dict(RunConfig, deep_update(context, _tree(opt.path, "no-such-value")))
    except ConfigError as exc:
        text = str(exc)
        if "expected one of " in text:
            return [c.strip() for c in text.split("expected one of ", 1)[1].split(",")]
    return []


def other_value(opt, tmp_path: Path):
    """A valid value of ``opt`` other than its default (with CONTEXT's companions), or fail naming the option."""
    context = CONTEXT.get(opt.name, {})
    default = _get(RunConfig(), opt.path)
    tp = typing.get_type_hints(opt.owner)[opt.field.name]
    tp = next((a for a in typing.get_args(tp) if a is not type(None)), tp)
    if tp is bool:
        candidates = [not default]
    elif tp is int:
        candidates = [default + 1, 2 * default, default - 1, 2, 3]
    elif tp is float:
        candidates = (
            [0.02, 0.25] if default is None else [0.5 * default if default else 0.5, default + 0.5, 0.25]
        )
    elif tp is str:
        candidates = [*_choices(opt, context), "max", str(tmp_path), "10.0.0.2"]
    else:
        raise AssertionError(f"{opt.name}: no candidate values for type {tp!r}")
    for value in candidates:
        if value == default:
            continue
        try:
            run = from_dict(RunConfig, deep_update(context, _tree(opt.path, value)))
            compose(run, tmp_path / "run")
        except ConfigError:
            continue
        return value, context
    raise AssertionError(f"no valid value other than the default {default!r} found for {opt.name}")


def _flags(tree: dict, prefix: str = "") -> list[str]:
    out = []
    for key, value in tree.items():
        name = prefix + key
        if isinstance(value, dict):
            out += _flags(value, name + ".")
        elif isinstance(value, bool):
            out.append(("--" if value else "--no-") + name.replace("_", "-"))
        else:
            out += ["--" + name.replace("_", "-"), str(value)]
    return out


OPTIONS = options(RunConfig)


def test_the_tree_holds_every_section_and_no_linked_field():
    sections = {opt.path[0] for opt in OPTIONS if len(opt.path) > 1}
    assert sections == {"sim", "policy", "learner", "algo", "ppo"}
    names = {opt.name for opt in OPTIONS}
    assert {"ppo.learning_rate", "algo.nu", "sim.action_timeout_s", "k", "variant"} <= names
    for linked, _note in linked_options(RunConfig):
        assert linked not in names
    assert "learner.algo.nu" not in names and "sim.num_envs" not in names  # set from algo.nu / --envs


def test_every_option_from_a_flag_and_from_the_config_file(tmp_path):
    """(--resume and --out choose the run folder: tests/test_system.py runs them.)"""
    for i, opt in enumerate(o for o in OPTIONS if o.name not in ("resume", "out")):
        value, context = other_value(opt, tmp_path)
        tree = deep_update(context, _tree(opt.path, value))
        plan, _ = make_plan([*_flags(tree), "--out", str(tmp_path / f"f{i}")])
        assert _get(plan.run, opt.path) == value, f"{opt.flag} {value!r}"
        path = tmp_path / f"c{i}.yaml"
        path.write_text(yaml.safe_dump(tree))
        plan, _ = make_plan(["--config", str(path), "--out", str(tmp_path / f"y{i}")])
        assert _get(plan.run, opt.path) == value, f"{opt.name}: {value!r} in --config"


def test_every_section_option_reaches_its_node_as_a_ros_parameter(tmp_path, ros_env):
    """The composed parameter file of each node (params/<node>_w0.yaml), read back by the node's own
    from_ros_parameters: sim.*, policy.*, learner.* and the learner's algo.* / ppo.*."""
    import rclpy
    from rclpy.node import Node

    from rm_msgs_py.config import from_ros_parameters

    context = rclpy.Context()
    rclpy.init(args=[], context=context)
    try:
        for i, opt in enumerate(o for o in OPTIONS if len(o.path) > 1):
            value, extra = other_value(opt, tmp_path)
            run = from_dict(RunConfig, deep_update(extra, _tree(opt.path, value)))
            (group,) = compose(run, tmp_path / "run")
            role = "learner" if opt.path[0] in ("algo", "ppo") else opt.path[0]
            params = tmp_path / f"p{i}.yaml"
            params.write_text(ros_params_yaml(group[role]))
            node = Node(f"n{i}", context=context, cli_args=["--ros-args", "--params-file", str(params)])
            try:
                got = from_ros_parameters(node, type(group[role]))
            finally:
                node.destroy_node()
            path = opt.path if role != opt.path[0] else opt.path[1:]
            assert _get(got, path) == value, f"ROS parameter {'.'.join(path)} of the {role} node"
            assert got == group[role], f"{opt.name}: the {role} node read another config than was composed"
    finally:
        rclpy.try_shutdown(context=context)


def test_compose_fills_in_every_linked_field(tmp_path):
    """With every run-level value away from its default, each linked field of each composed node config is away
    from the section's default too: compose forgets none. The learner's algo: gets the node's own values."""
    run = from_dict(RunConfig, {
        "env": "InvertedPendulum-v5", "variant": "baseline", "k": 2, "colors": 3, "demos": str(tmp_path),
        "num_demos": 3, "steps": 999, "seed": 5, "envs": 2, "learners": 2, "device": "cpu", "checkpoint_every": 2,
        "attention_hz": 1.0, "collective_timeout_s": 60.0, "learner": {"c_max": 64},
        "algo": {"reward_mode": "constant", "nu": 1.0}, "ppo": {"gamma": 0.9},
    })  # fmt: skip
    group = compose(run, tmp_path / "run")[1]
    defaults = RunConfig()
    for role in ("sim", "policy", "learner"):
        for name in RunConfig.__dataclass_fields__[role].metadata["linked"]:
            got, default = getattr(group[role], name), getattr(getattr(defaults, role), name)
            assert got != default, f"{role}.{name} is still the default {default!r}: compose does not set it"
    learner = group["learner"]
    assert learner.algo.nu == 1.0 and learner.ppo.gamma == 0.9 and learner.reward_mode == "constant"
    for name in ("variant", "k", "colors", "c_max", "reward_mode", "device", "seed"):
        assert getattr(learner.algo, name) == getattr(learner, name), name
    assert learner.algo.total_steps == 999 // 2 and group["policy"].steps_per_version == 64


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["--algo.augment", "bogus"],
            "invalid algo.augment 'bogus': expected one of none, reward, policy, all",
        ),
        (["--ppo.update-epochs", "two"], "invalid ppo.update_epochs 'two': expected a value of type int"),
        (["--ppo.learning-rate", "-1"], "invalid ppo.learning_rate -1.0: expected a value > 0"),
        (["--sim.executor", "fast"], "invalid sim.executor 'fast': expected one of single, multi, events"),
        (
            ["--policy.executor", "fast"],
            "invalid policy.executor 'fast': expected one of single, multi, events",
        ),
        (
            ["--learner.executor", "fast"],
            "invalid learner.executor 'fast': expected one of single, multi, events",
        ),
        (
            ["--variant", "rm-xx"],
            "invalid variant 'rm-xx': expected one of baseline, rm-l-l, rm-l-nl, rm-nl-nl",
        ),
        (["--k", "0"], "invalid k 0: expected a value in [1, 64]"),
        (
            ["--sim.num-envs", "4"],
            "--sim.num-envs is no option: sim.num_envs is set from the run's own options",
        ),
        (["--algo.k", "8"], "--algo.k is no option: algo.k is set from the option k (--k)"),
        (
            ["--policy.device", "cpu"],
            "--policy.device is no option: policy.device is set from the option device",
        ),
    ],
)
def test_errors_name_the_option_the_value_and_the_choices(tmp_path, args, message):
    with pytest.raises(ConfigError) as exc:
        make_plan([*args, "--out", str(tmp_path / "run")])
    assert message in str(exc.value)
    assert not (tmp_path / "run").exists()


def test_config_file_errors_name_the_key(tmp_path):
    path = tmp_path / "c.yaml"
    for data, message in (
        (
            {"ppo": {"learning_rat": 1e-3}},
            f"unknown key(s) ppo.learning_rat in {path}: expected keys of PPOConfig",
        ),
        (
            {"learner": {"k": 8}},
            f"learner.k in {path}: no option of section learner: it is set from the option k;",
        ),
        ({"learner": {"reward_mode": "constant"}}, "reward_mode is algo.reward_mode"),
        (
            {"algo": 5},
            f"invalid algo 5 in {path}: expected a section (a mapping of key: value pairs of LearnerConfig)",
        ),
        ({"algo": {"nu": -1}}, "invalid algo.nu -1.0: expected a value >= 0"),
    ):
        path.write_text(yaml.safe_dump(data))
        with pytest.raises(ConfigError) as exc:
            make_plan(["--config", str(path), "--out", str(tmp_path / "run")])
        assert message in str(exc.value), data


def _run_system(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(REPO / "run_system.py"), *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_show_config_reads_back_as_the_same_tree(tmp_path):
    first = _run_system("--show-config", "--ppo.learning-rate", "3e-4", "--algo.nu", "5", "--envs", "4",
                        "--sim.action-timeout-s", "0.5", "--no-policy.wait-for-weights")  # fmt: skip
    assert first.returncode == 0, first.stderr
    tree = yaml.safe_load(first.stdout)
    assert tree["ppo"]["learning_rate"] == 3e-4 and tree["algo"]["nu"] == 5.0 and tree["envs"] == 4
    saved = tmp_path / "shown.yaml"
    saved.write_text(first.stdout)
    second = _run_system("--config", str(saved), "--show-config")
    assert second.returncode == 0, second.stderr
    assert second.stdout == first.stdout
    assert from_dict(RunConfig, tree) == from_dict(RunConfig, yaml.safe_load(second.stdout))


def test_old_run_config_files_still_load(tmp_path):
    """A run_config.yaml as earlier versions wrote it (RunConfig keys and only the sections it set)."""
    old = tmp_path / "old.yaml"
    old.write_text(
        "env: InvertedPendulum-v5\nvariant: baseline\nsteps: 256\nenvs: 2\nlearner: {c_max: 32}\n"
        "algo: {t_max: 1, d_max: 1, disc_batch_size: 16}\nppo: {minibatch_size: 16}\n"
    )
    plan, _ = make_plan(["--config", str(old), "--out", str(tmp_path / "run")])
    learner = plan.workers[0]["learner"]
    assert (learner.c_max, learner.algo.c_max, learner.algo.d_max, learner.ppo.minibatch_size) == (
        32,
        32,
        1,
        16,
    )
    assert plan.workers[0]["policy"].steps_per_version == 32 and plan.workers[0]["sim"].num_envs == 2


def test_help_imports_neither_torch_nor_rclpy():
    code = (
        "import runpy, sys\n"
        "sys.argv = ['run_system.py', '--help']\n"
        "try:\n"
        f"    runpy.run_path({str(REPO / 'run_system.py')!r}, run_name='__main__')\n"
        "except SystemExit as exc:\n"
        "    assert exc.code == 0, exc.code\n"
        "print('heavy:', sorted(m for m in ('torch', 'rclpy') if m in sys.modules))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert (
        "--ppo.learning-rate" in res.stdout
        and "--algo.nu" in res.stdout
        and "--sim.action-timeout-s" in res.stdout
    )
    assert res.stdout.strip().splitlines()[-1] == "heavy: []"


def test_checks_before_the_nodes_start_import_no_torch(demos, tmp_path):
    """run_system.py's checks before it starts the nodes (the cached default demonstrations, the devices, the
    renderer) leave torch out: its import would delay every node's start by seconds."""
    code = (
        "import shutil, sys\n"
        "from rm_discriminator.system.orchestrator import make_plan, preflight\n"
        "from rm_sim.demos.defaults import default_demos_path\n"
        f"shutil.copytree({str(demos)!r}, default_demos_path('InvertedPendulum-v5', 1))\n"
        f"plan, _ = make_plan(['--env', 'InvertedPendulum-v5', '--num-demos', '4', '--out', {str(tmp_path / 'run')!r}])\n"
        "preflight(plan)\n"
        "print('demos:', plan.workers[0]['learner'].demos)\n"
        "print('torch:', 'torch' in sys.modules)\n"
    )
    env = {**os.environ, "RM_CACHE_DIR": str(tmp_path / "cache")}
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr
    assert f"demos: {tmp_path / 'cache'}" in res.stdout
    assert res.stdout.strip().splitlines()[-1] == "torch: False"
