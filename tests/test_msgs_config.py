"""rm_msgs_py.config: one dataclass -> flags, YAML and ROS parameters, with clear errors."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from rm_msgs_py.config import check_choice, field_docs, from_dict, load_yaml, parse_args, to_dict
from rm_msgs_py.errors import ConfigError


@dataclass
class DemoConfig:
    """A config used by these tests."""

    env: str = "Hopper-v5"
    """environment id"""
    k: int = 4
    """number of stacked frames"""
    lr: float = 2.5e-4
    """learning rate"""
    eval_mode: bool = False
    """take the mean action"""
    out: str | None = None
    """run folder"""
    hidden: tuple[int, ...] = (64, 64)
    """hidden layer widths"""

    def __post_init__(self):
        check_choice("env", self.env, ("Hopper-v5", "Walker2d-v5"))
        if self.k < 1:
            raise ConfigError(f"invalid k {self.k}: expected an integer >= 1")


def test_field_docs_are_the_help_texts():
    assert field_docs(DemoConfig)["k"] == "number of stacked frames"
    assert set(field_docs(DemoConfig)) == {"env", "k", "lr", "eval_mode", "out", "hidden"}


def test_parse_args_types_and_defaults():
    cfg = parse_args(DemoConfig, ["--k", "8", "--eval-mode", "--hidden", "32", "16", "--out", "runs/x"])
    assert cfg == DemoConfig(k=8, eval_mode=True, hidden=(32, 16), out="runs/x")
    assert parse_args(DemoConfig, []) == DemoConfig()


def test_help_shows_docstrings(capsys):
    with pytest.raises(SystemExit) as exc:
        parse_args(DemoConfig, ["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "number of stacked frames (default: 4)" in out


def test_bad_choice_fails_with_the_valid_ones(capsys):
    with pytest.raises(SystemExit) as exc:
        parse_args(DemoConfig, ["--env", "Ant-v5"])
    assert exc.value.code == 2
    assert "invalid env 'Ant-v5': expected one of Hopper-v5, Walker2d-v5" in capsys.readouterr().err


def test_bad_type_fails_clearly():
    with pytest.raises(ConfigError, match="invalid k 'four': expected a value of type int"):
        from_dict(DemoConfig, {"k": "four"})
    with pytest.raises(ConfigError, match="invalid k 2.5"):
        from_dict(DemoConfig, {"k": 2.5})


def test_yaml_then_flags_override(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("k: 8\nenv: Walker2d-v5\nhidden: [8]\n")
    assert load_yaml(DemoConfig, path) == DemoConfig(k=8, env="Walker2d-v5", hidden=(8,))
    cfg = parse_args(DemoConfig, ["--config", str(path), "--k", "2"])
    assert cfg.k == 2 and cfg.env == "Walker2d-v5"


def test_yaml_unknown_key_and_missing_file(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("kk: 8\n")
    with pytest.raises(ConfigError, match="unknown key\\(s\\) kk .* expected keys of DemoConfig: env, k"):
        load_yaml(DemoConfig, path)
    with pytest.raises(ConfigError, match="does not exist"):
        load_yaml(DemoConfig, tmp_path / "missing.yaml")
    path.write_text("k: [unclosed\n")
    with pytest.raises(ConfigError, match="is not valid YAML"):
        load_yaml(DemoConfig, path)


def test_to_dict_round_trip():
    cfg = DemoConfig(k=3, hidden=(1, 2))
    assert from_dict(DemoConfig, to_dict(cfg)) == cfg


def test_ros_parameters_declared_with_descriptions_and_overrides(ros_env):
    import rclpy
    from rclpy.node import Node

    from rm_msgs_py.config import from_ros_parameters

    context = rclpy.Context()
    rclpy.init(args=["--ros-args", "-p", "k:=8", "-p", "out:=runs/a", "-p", "hidden:=[3, 4]"], context=context)
    try:
        node = Node("config_test", context=context)
        cfg = from_ros_parameters(node, DemoConfig)
        assert cfg == DemoConfig(k=8, out="runs/a", hidden=(3, 4))
        desc = node.describe_parameter("k")
        assert desc.description == "number of stacked frames"
        node.destroy_node()

        rclpy.shutdown(context=context)
        context = rclpy.Context()
        rclpy.init(args=["--ros-args", "-p", "env:=Ant-v5"], context=context)
        node = Node("config_test_bad", context=context)
        with pytest.raises(ConfigError, match="invalid env 'Ant-v5'"):
            from_ros_parameters(node, DemoConfig)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
