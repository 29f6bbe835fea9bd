"""rm_msgs_py.config: one dataclass -> flags, YAML and ROS parameters, with clear errors."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import pytest

from rm_msgs_py.config import (
    check_choice,
    dump_yaml,
    field_docs,
    from_dict,
    options,
    parse_args,
    read_yaml,
    section,
    to_dict,
)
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
    assert from_dict(DemoConfig, read_yaml(path), source=str(path)) == DemoConfig(
        k=8, env="Walker2d-v5", hidden=(8,)
    )
    cfg = parse_args(DemoConfig, ["--config", str(path), "--k", "2"])
    assert cfg.k == 2 and cfg.env == "Walker2d-v5"


def test_yaml_unknown_key_and_missing_file(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("kk: 8\n")
    with pytest.raises(ConfigError, match="unknown key\\(s\\) kk .* expected keys of DemoConfig: env, k"):
        from_dict(DemoConfig, read_yaml(path), source=str(path))
    with pytest.raises(ConfigError, match="does not exist"):
        read_yaml(tmp_path / "missing.yaml")
    path.write_text("k: [unclosed\n")
    with pytest.raises(ConfigError, match="is not valid YAML"):
        from_dict(DemoConfig, read_yaml(path), source=str(path))


def test_to_dict_round_trip():
    cfg = DemoConfig(k=3, hidden=(1, 2))
    assert from_dict(DemoConfig, to_dict(cfg)) == cfg


def test_ros_parameters_declared_with_descriptions_and_overrides(ros_env):
    import rclpy
    from rclpy.node import Node

    from rm_msgs_py.config import from_ros_parameters

    context = rclpy.Context()
    rclpy.init(
        args=["--ros-args", "-p", "k:=8", "-p", "out:=runs/a", "-p", "hidden:=[3, 4]"], context=context
    )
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


# ----------------------------------------------------------------------------------------------------------
# nested configs: sections and linked fields
# ----------------------------------------------------------------------------------------------------------
@dataclass
class OptimConfig:
    """An optimiser section."""

    lr: float = 1e-3
    """learning rate"""
    schedule: str = "linear"
    """learning-rate schedule"""
    k: int = 4
    """frames (the tree sets it)"""

    def __post_init__(self):
        check_choice("schedule", self.schedule, ("linear", "constant"))
        if not self.lr > 0:
            raise ConfigError(f"invalid lr {self.lr!r}: expected a value > 0")


@dataclass
class TreeConfig:
    """A config with sections."""

    k: int = 4
    """frames per state"""
    optim: OptimConfig = section(OptimConfig, linked=("k",), note="the top-level k")
    """the optimiser"""
    demo: DemoConfig = section(DemoConfig)
    """a section of its own"""

    def __post_init__(self):
        if self.k < 1:
            raise ConfigError(f"invalid k {self.k}: expected an integer >= 1")
        self.optim = dataclasses.replace(self.optim, k=self.k)


def test_options_are_the_dotted_fields_without_the_linked_ones():
    names = [opt.name for opt in options(TreeConfig)]
    assert names == ["k", "optim.lr", "optim.schedule", *(f"demo.{n}" for n in field_docs(DemoConfig))]
    assert {o.name: o.flag for o in options(TreeConfig)}["optim.lr"] == "--optim.lr"
    assert options(TreeConfig)[1].help == "learning rate"


def test_nested_flags_yaml_and_precedence(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("optim: {lr: 0.5, schedule: constant}\ndemo: {k: 2}\n")
    cfg = parse_args(
        TreeConfig, ["--config", str(path), "--optim.lr", "0.25", "--k", "8", "--demo.eval-mode"]
    )
    assert (cfg.k, cfg.optim.lr, cfg.optim.schedule, cfg.optim.k) == (8, 0.25, "constant", 8)
    assert (cfg.demo.k, cfg.demo.eval_mode) == (2, True)


def test_nested_errors_name_the_path_the_value_and_the_choices(capsys):
    for argv, message in (
        (["--optim.schedule", "cosine"], "invalid optim.schedule 'cosine': expected one of linear, constant"),
        (["--optim.lr", "x"], "invalid optim.lr 'x': expected a value of type float"),
        (["--optim.k", "2"], "--optim.k is no option: optim.k is set from the option k (--k)"),
        (["--k", "0"], "invalid k 0: expected an integer >= 1"),
    ):
        with pytest.raises(SystemExit) as exc:
            parse_args(TreeConfig, argv)
        assert exc.value.code == 2
        assert message in capsys.readouterr().err, argv
    with pytest.raises(
        ConfigError, match=r"unknown key\(s\) optim.lrr in configuration: expected keys of OptimConfig"
    ):
        from_dict(TreeConfig, {"optim": {"lrr": 1}})
    with pytest.raises(
        ConfigError,
        match=r"optim.k in configuration: no option of section optim: it is set from the option k;",
    ):
        from_dict(TreeConfig, {"optim": {"k": 1}})
    with pytest.raises(ConfigError, match=r"invalid optim 3 in configuration: expected a section"):
        from_dict(TreeConfig, {"optim": 3})


def test_show_config_is_what_config_reads_back(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        parse_args(TreeConfig, ["--show-config", "--optim.lr", "0.125", "--demo.hidden", "3", "4"])
    assert exc.value.code == 0
    shown = capsys.readouterr().out
    assert (
        "optim:\n  lr: 0.125\n  schedule: linear\n" in shown
        and "  k:" not in shown.split("optim:")[1].split("demo:")[0]
    )
    path = tmp_path / "shown.yaml"
    path.write_text(shown)
    assert parse_args(TreeConfig, ["--config", str(path)]) == parse_args(
        TreeConfig, ["--optim.lr", "0.125", "--demo.hidden", "3", "4"]
    )
    assert dump_yaml(parse_args(TreeConfig, ["--config", str(path)])) == shown


def test_nested_ros_parameters_are_dotted(ros_env, tmp_path):
    import rclpy
    import yaml
    from rclpy.node import Node

    from rm_msgs_py.config import from_ros_parameters, to_ros_parameters

    params = tmp_path / "p.yaml"
    params.write_text(
        yaml.safe_dump({"/**": {"ros__parameters": to_ros_parameters(TreeConfig(k=3), linked=False)}})
    )
    context = rclpy.Context()
    rclpy.init(args=["--ros-args", "--params-file", str(params), "-p", "optim.lr:=0.5", "-p", "demo.out:=runs/b"],
               context=context)  # fmt: skip
    try:
        node = Node("tree_test", context=context)
        cfg = from_ros_parameters(node, TreeConfig)
        assert cfg == TreeConfig(k=3, optim=OptimConfig(lr=0.5), demo=DemoConfig(out="runs/b"))
        assert node.describe_parameter("optim.lr").description == "learning rate"
        assert not node.has_parameter("optim.k")  # linked: the node's k sets it
        node.destroy_node()
        rclpy.shutdown(context=context)
        context = rclpy.Context()
        rclpy.init(args=["--ros-args", "-p", "optim.schedule:=cosine"], context=context)
        node = Node("tree_test_bad", context=context)
        with pytest.raises(
            ConfigError, match="invalid optim.schedule 'cosine': expected one of linear, constant"
        ):
            from_ros_parameters(node, TreeConfig)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
