"""Attention topics from real node processes: simulator + policy + learner (rm-nl-nl), attention_hz on.

Every network with relational blocks publishes ``sensor_msgs/Image`` rgb8 overlays on
``/rm/w0/attention/<net>/<block>``: policy block0 (policy node), value block0 and reward block0/block1 (learner).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
ENV = "InvertedPendulum-v5"

pytestmark = pytest.mark.ros


def test_run_system_flag_reaches_the_policy_and_the_learner(tmp_path) -> None:
    from rm_discriminator.system.config import RunConfig, compose

    (group,) = compose(RunConfig(env=ENV, attention_hz=2.0), tmp_path)
    assert group["policy"].attention_hz == 2.0 and group["learner"].attention_hz == 2.0
    (group,) = compose(RunConfig(env=ENV), tmp_path)
    assert group["policy"].attention_hz == 0.0 and group["learner"].attention_hz == 0.0  # off by default


def test_every_relational_network_publishes_its_attention_images(ros_env, spawn, demos) -> None:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image

    from rm_msgs_py import qos
    from rm_msgs_py.convert import image_to_array, parse_action_tag
    from rm_msgs_py.topics import Topics

    common = ["-p", f"env_id:={ENV}", "-p", "variant:=rm-nl-nl", "-p", "k:=2", "-p", "device:=cpu"]
    spawn(["-m", "rm_sim", "--ros-args", "-p", f"env:={ENV}", "-p", "publish_state:=false"])
    spawn(
        [
            "-m",
            "rm_discriminator",
            "--ros-args",
            *common,
            "-p",
            f"demos:={demos}",
            "-p",
            "num_demos:=2",
            "-p",
            "c_max:=4096",
            "-p",
            "attention_hz:=4.0",
            "-p",
            "attention_query:=max",
            "-p",
            "torch_threads:=1",
        ]
    )
    spawn(["-m", "rm_policy", "--ros-args", *common, "-p", "attention_hz:=4.0", "-p", "attention_scale:=2"])  # fmt: skip

    topics = Topics(0)
    wanted = {
        topics.attention("policy", "block0"): (168, 336),
        topics.attention("value", "block0"): (252, 504),
        topics.attention("reward", "block0"): (252, 504),
        topics.attention("reward", "block1"): (252, 504),
    }
    got: dict[str, Image] = {}
    lock = threading.Lock()
    rclpy.init()
    node = rclpy.create_node("attention_viewer")
    try:
        for name in wanted:
            node.create_subscription(
                Image, name, lambda msg, name=name: _keep(got, lock, name, msg), qos.VIEW
            )
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and set(got) != set(wanted):
            executor.spin_once(timeout_sec=0.2)
        assert set(got) == set(wanted), (
            f"attention images seen on {sorted(got)} only; expected {sorted(wanted)}"
        )
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    for name, (h, w) in wanted.items():
        msg = got[name]
        assert msg.encoding == "rgb8" and (msg.height, msg.width) == (h, w), name
        pixels = image_to_array(msg)
        assert pixels.shape == (h, w, 3) and pixels.std() > 0, name
        assert msg.header.frame_id.startswith("env=0 ep="), msg.header.frame_id
    parse_action_tag(
        got[topics.attention("policy", "block0")].header.frame_id
    )  # the action's tag: v and logp
    assert np.any(
        image_to_array(got[topics.attention("policy", "block0")]) == 255
    )  # the query's white outline


def _keep(got: dict, lock: threading.Lock, name: str, msg) -> None:
    with lock:
        got.setdefault(name, msg)
