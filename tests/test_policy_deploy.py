"""Deploy mode (rm_policy.deploy): a trained policy on a camera stream of 640x480 bgr8 Images and JPEG
CompressedImages published by a real camera node; the deploy node in this process (its counters and frames are
inspected) and, once, as ``python -m rm_policy --ros-args -p mode:=deploy`` in its own process."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

pytestmark = pytest.mark.ros

ENV = "InvertedPendulum-v5"
REPO = Path(__file__).resolve().parents[1]
T0 = 1_700_000_000 * 10**9  # camera-like wall-clock stamps
PERIOD_NS = round(1e9 / 30)  # 30 Hz


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A baseline k=2 learner checkpoint whose mean action is 5.0 whatever the frames (outside [-3, 3])."""
    import torch

    from rm_discriminator.core.checkpoint import save_learner
    from rm_discriminator.core.config import LearnerConfig
    from rm_discriminator.core.learner import Learner

    learner = Learner(LearnerConfig(variant="baseline", k=2, device="cpu", c_max=64, total_steps=64), 1)
    with torch.no_grad():
        learner.actor.mean.weight.zero_()
        learner.actor.mean.bias.fill_(5.0)
    path = tmp_path_factory.mktemp("run") / "checkpoints" / "iter_0000007.safetensors"
    save_learner(path, learner, extra={"env_id": ENV, "global_step": 64})
    return path


def camera_frames(n: int, seed: int = 0) -> list[np.ndarray]:
    """640x480 BGR frames: smooth gradients plus noise (so that resizing and JPEG both matter)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:480, 0:640]
    out = []
    for i in range(n):
        base = np.stack([(xx + 7 * i) % 256, (yy + 3 * i) % 256, (xx + yy) % 256], axis=2)
        out.append(np.clip(base + rng.integers(-20, 21, base.shape), 0, 255).astype(np.uint8))
    return out


def image_msg(bgr: np.ndarray, stamp_ns: int, encoding: str = "bgr8"):
    from sensor_msgs.msg import Image

    from rm_msgs_py.convert import ns_to_time

    msg = Image(height=bgr.shape[0], width=bgr.shape[1], encoding=encoding, is_bigendian=0)
    msg.step = bgr.shape[1] * (bgr.shape[2] if bgr.ndim == 3 else 1) * bgr.dtype.itemsize
    msg.data = np.ascontiguousarray(bgr).tobytes()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = "camera"
    return msg


def jpeg_msg(bgr: np.ndarray, stamp_ns: int):
    from sensor_msgs.msg import CompressedImage

    from rm_msgs_py.convert import ns_to_time

    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 80])
    assert ok
    msg = CompressedImage(format="jpeg", data=buf.tobytes())
    msg.header.stamp = ns_to_time(stamp_ns)
    return msg


class Camera:
    """A camera node (reliable publisher) and a recorder of the actions, spun by one executor with the node."""

    def __init__(self, rclpy, topic: str, compressed: bool, action_topic: str = "/rm/deploy/action") -> None:
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CompressedImage, Image, JointState

        from rm_msgs_py import qos
        from rm_msgs_py.convert import msg_to_action

        self.node = rclpy.create_node("camera")
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pub = self.node.create_publisher(CompressedImage if compressed else Image, topic, reliable)
        self.lock = threading.Lock()
        self.actions: list[tuple] = []  # (stamp_ns, tag, action)

        def on_action(msg) -> None:
            from rm_msgs_py.convert import time_to_ns

            tag, action = msg_to_action(msg, 1)
            with self.lock:
                self.actions.append((time_to_ns(msg.header.stamp), tag, action))

        self.node.create_subscription(JointState, action_topic, on_action, qos.MONITOR)

    def wait(self, predicate, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return
            time.sleep(0.01)
        pytest.fail(f"timed out after {timeout} s waiting for {what}")

    def wait_for_subscriber(self, node) -> None:
        """Until the camera's publisher and the deploy node's subscription have matched each other: a reliable
        sample sent when only the publisher's side has matched can be lost to the reader."""
        subs = [s for s in node.subscriptions if s.topic_name == self.pub.topic_name]
        assert subs, f"the deploy node does not subscribe to {self.pub.topic_name}"
        self.wait(
            lambda: self.pub.get_subscription_count() > 0 and all(s.get_publisher_count() > 0 for s in subs),
            30,
            "the deploy node's camera subscription",
        )


@pytest.fixture
def deploy(ros_env, checkpoint):
    """``make(**config) -> (DeployNode, Camera)`` on one executor in this process."""
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    rclpy.init()
    executor = MultiThreadedExecutor(num_threads=3)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    nodes = []

    def make(topic: str = "/camera/image_raw", **overrides):
        from rm_policy.deploy import DeployConfig, DeployNode

        cfg = DeployConfig(checkpoint=str(checkpoint), image_topic=topic, camera_reliable=True, device="cpu",
                           **overrides)  # fmt: skip
        node = DeployNode(cfg)
        camera = Camera(rclpy, topic, cfg.compressed)
        nodes.append(node)
        executor.add_node(node)
        executor.add_node(camera.node)
        if not spinner.is_alive():
            spinner.start()
        camera.wait_for_subscriber(node)
        return node, camera

    yield make
    for node in nodes:
        node.stop()
    executor.shutdown(timeout_sec=2)
    rclpy.try_shutdown()


def processed(node) -> int:
    c = node.counters
    return c["frames"] + c["bad"] + c["dropped"]


def settle(node, cam, sent: int, what: str) -> None:
    """Until every frame the node received is used or dropped, and no more arrive. The camera subscription keeps
    the newest 5 frames: when the machine stalls the test process for longer than that (it did, on a 2-core AMD
    EPYC, in about one run of three, before and after the C kernels), the oldest are lost before the node sees
    them, which is the subscription's contract; at least half of what was sent must arrive."""
    c = node.counters
    cam.wait(lambda: c["received"] >= sent // 2 and processed(node) == c["received"], 30, what)
    while True:
        seen = c["received"]
        time.sleep(0.3)
        if c["received"] == seen and processed(node) == seen:
            return


def test_bgr8_stream_gets_an_action_per_frame_and_a_gap_resets_the_stack(deploy):
    node, cam = deploy(reset_gap_s=1.0)  # longer than any stall of a loaded test machine (frames lost in it)
    frames = camera_frames(24)
    stamps = []
    start = time.monotonic()
    for i, bgr in enumerate(frames[:20]):  # 30 Hz, not waiting for any action
        stamps.append(T0 + i * PERIOD_NS)
        cam.pub.publish(image_msg(bgr, stamps[-1]))
        time.sleep(max(0.0, start + (i + 1) / 30 - time.monotonic()))
    settle(node, cam, 20, "the first 20 frames")
    gap_ns = stamps[-1] + round(2.0e9)  # a 2 s gap in the camera's stamps (> reset_gap_s)
    for i, bgr in enumerate(frames[20:]):
        stamps.append(gap_ns + i * PERIOD_NS)
        cam.pub.publish(image_msg(bgr, stamps[-1]))
        time.sleep(1 / 30)
    settle(node, cam, 24, "all 24 frames")
    cam.wait(lambda: len(cam.actions) == node.counters["actions"], 10, "every action published")
    c = node.counters
    assert c["bad"] == 0 and c["frames"] + c["dropped"] == c["received"] and c["actions"] == c["frames"]
    got = [s for s, _, _ in cam.actions]
    assert got == sorted(set(got)) and set(got) <= set(stamps), "one action per used frame, in order"
    for _, tag, action in cam.actions:
        assert action.tolist() == [3.0], "the mean action 5.0 clipped to InvertedPendulum's [-3, 3]"
        assert tag.version == 7  # the checkpoint's iteration
    before = [(t.ep, t.t) for s, t, _ in cam.actions if s < gap_ns]
    after = [(t.ep, t.t) for s, t, _ in cam.actions if s >= gap_ns]
    assert before[0] == (0, 0) and all(ep == 0 for ep, _ in before)
    assert after[0] == (1, 0), "the first frame after the gap starts a new stack"
    assert [t for _, t in after] == list(range(len(after)))
    assert c["resets"] == 2
    # the stack after the gap: the used frames since the reset, padded with the first one
    np.testing.assert_array_equal(node.stacks.stack(0)[-1:], node.last_frame)


def _write_bag(path: Path, msgs: list, kind: str) -> None:
    """The very messages sent, as a ROS 2 bag (raw CDR bytes) for the demo importer."""
    from mcap.writer import Writer
    from rclpy.serialization import serialize_message

    from rm_sim.demos.bag_layout import message_definition

    with open(path, "wb") as fh:
        writer = Writer(fh)
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema(name=kind, encoding="ros2msg", data=message_definition(kind).encode())
        channel = writer.register_channel(topic="/camera/image_raw", message_encoding="cdr", schema_id=schema)
        for i, msg in enumerate(msgs):
            t = T0 + i * PERIOD_NS
            writer.add_message(channel, log_time=t, data=serialize_message(msg), publish_time=t)
        writer.finish()


@pytest.mark.parametrize("compressed", [False, True], ids=["bgr8", "jpeg"])
def test_a_frame_converted_here_equals_the_importers_bit_for_bit(deploy, tmp_path, compressed):
    from rm_sim.demos.importer import ImportConfig, read_bag

    topic = "/camera/image_raw/compressed" if compressed else "/camera/image_raw"
    crop = (40, 20, 560, 440)
    node, cam = deploy(topic, crop=crop)
    msgs, converted = [], []
    for i, bgr in enumerate(camera_frames(5, seed=1)):
        msg = jpeg_msg(bgr, T0 + i * PERIOD_NS) if compressed else image_msg(bgr, T0 + i * PERIOD_NS)
        msgs.append(msg)
        cam.pub.publish(msg)
        cam.wait(lambda i=i: node.counters["frames"] == i + 1, 30, f"frame {i} converted")
        converted.append(node.last_frame.copy())
    bag = tmp_path / "camera.mcap"
    _write_bag(bag, msgs, "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image")
    cfg = ImportConfig(sources=(str(bag),), out=str(tmp_path / "demo"), env=ENV, crop=crop, progress=False)
    imported = read_bag(bag, cfg).episodes[0][0]  # (5, 1, 84, 84)
    assert imported.shape == (5, 1, 84, 84)
    np.testing.assert_array_equal(np.stack(converted), imported)
    assert len(cam.actions) == 0 or all(a.tolist() == [3.0] for _, _, a in cam.actions)


def test_malformed_frames_are_logged_and_skipped(deploy, capfd):
    node, cam = deploy()
    good = camera_frames(1)[0]
    short = image_msg(good, T0)
    short.data = short.data[:-10]  # data shorter than step * height
    cam.pub.publish(short)
    cam.wait(lambda: node.counters["bad"] == 1, 30, "the truncated frame")
    depth = image_msg(np.zeros((480, 640), np.uint16), T0 + PERIOD_NS, encoding="16UC1")
    cam.pub.publish(depth)
    cam.wait(lambda: node.counters["bad"] == 2, 30, "the depth image")
    time.sleep(2.1)  # past the warning's throttle
    cam.pub.publish(
        image_msg(good[:, :, 0].copy(), T0 + 2 * PERIOD_NS, encoding="rgba8")
    )  # step of 1 channel
    cam.wait(lambda: node.counters["bad"] == 3, 30, "the frame whose step does not fit its encoding")
    cam.pub.publish(image_msg(good, T0 + 3 * PERIOD_NS))
    cam.wait(lambda: node.counters["actions"] == 1, 30, "the action for the good frame")
    err = capfd.readouterr().err
    assert (
        "rejected camera frame on /camera/image_raw: image data has" in err and "expected step*height" in err
    )
    assert "rgba8" in err and "skipped" in err
    assert node.counters["frames"] == 1


def test_limit_action_rate_then_clip():
    from rm_policy.deploy import limit_action

    low, high = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    np.testing.assert_allclose(limit_action([5.0, -0.2], None, low, high, 0.1), [1.0, -0.2])
    np.testing.assert_allclose(limit_action([5.0, -0.9], np.array([0.5, 0.0]), low, high, 0.1), [0.6, -0.1])
    np.testing.assert_allclose(
        limit_action([5.0, -0.9], np.array([0.95, 0.0]), None, None, 0.1), [1.05, -0.1]
    )
    np.testing.assert_allclose(limit_action([5.0, -0.9], np.array([0.95, 0.0]), low, high, 0.0), [1.0, -0.9])


def test_deploy_mode_of_python_m_rm_policy_on_jpeg_frames(ros_env, spawn, checkpoint):
    import rclpy

    topic = "/cam/image_raw/compressed"
    proc = spawn(["-m", "rm_policy", "--ros-args", "-p", "mode:=deploy", "-p", f"checkpoint:={checkpoint}",
                  "-p", f"image_topic:={topic}", "-p", "camera_reliable:=true", "-p", "max_delta:=0.5",
                  "-p", "action_topic:=/robot/command"])  # fmt: skip
    rclpy.init()
    try:
        from rclpy.executors import SingleThreadedExecutor

        cam = Camera(rclpy, topic, compressed=True, action_topic="/robot/command")
        executor = SingleThreadedExecutor()
        executor.add_node(cam.node)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        cam.wait(lambda: cam.pub.get_subscription_count() > 0, 120, "the deploy process's subscription")
        # each frame once the previous one is answered: on a loaded machine a newer frame would replace it
        for i, bgr in enumerate(camera_frames(12)):
            cam.pub.publish(jpeg_msg(bgr, T0 + i * PERIOD_NS))
            cam.wait(lambda n=i + 1: len(cam.actions) >= n, 30, f"the deploy process's action {i + 1}")
        efforts = [float(a[0]) for _, _, a in cam.actions]
        assert efforts[:3] == [3.0, 3.0, 3.0]  # clipped (and within max_delta of each other)
        executor.shutdown(timeout_sec=2)
    finally:
        rclpy.try_shutdown()
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, out
    assert "deploy baseline k=2" in out and "-> /robot/command" in out
    assert "deploy counters: received=12" in out


def test_deploy_configuration_errors_are_clear(ros_env, checkpoint):
    proc = subprocess.run(
        [sys.executable, "-m", "rm_policy", "--ros-args", "-p", "mode:=deploy"],
        env=ros_env, cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2 and "invalid checkpoint ''" in proc.stdout and "run folder" in proc.stdout
    proc = subprocess.run(
        [sys.executable, "-m", "rm_policy.deploy", "--ros-args", "-p", f"checkpoint:={checkpoint}", "-p",
         "image_transport:=h264"],
        env=ros_env, cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2 and "image_transport" in proc.stdout and "compressed" in proc.stdout
    proc = subprocess.run(
        [sys.executable, "-m", "rm_policy.deploy", "--ros-args", "-p", f"checkpoint:={checkpoint}", "-p",
         "executor:=asyncio"],
        env=ros_env, cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2 and "executor" in proc.stdout and "events" in proc.stdout, proc.stdout
