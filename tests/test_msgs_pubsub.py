"""A real rclpy publish/subscribe round trip between two processes, on the test's own ROS domain."""

from __future__ import annotations

import time

import numpy as np

PUBLISHER = r"""
import sys, time, numpy as np, rclpy
from rclpy.node import Node
from sensor_msgs.msg import Image
from rm_msgs_py import convert, qos
from rm_msgs_py.topics import Topics
rclpy.init()
node = Node("test_frame_publisher")
pub = node.create_publisher(Image, Topics(3).frame, qos.LOCKSTEP)
deadline = time.monotonic() + 30
while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.05)
for t in range(20):
    frame = np.full((1, 84, 84), t, np.uint8)
    frame[0, 0, :t] = 255
    pub.publish(convert.frame_to_image(frame, t * 8_000_000, convert.FrameTag(0, 0, t).encode()))
time.sleep(2.0)
print(f"published 20 frames; subscribers seen: {pub.get_subscription_count()}", flush=True)
node.destroy_node(); rclpy.shutdown()
"""


def test_frames_cross_processes_intact_and_in_order(ros_env, spawn):
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import Image

    from rm_msgs_py import convert, qos
    from rm_msgs_py.topics import Topics

    context = rclpy.Context()
    rclpy.init(context=context)
    received = []
    try:
        node = Node("test_frame_subscriber", context=context)
        node.create_subscription(Image, Topics(3).frame, received.append, qos.LOCKSTEP)
        proc = spawn(["-c", PUBLISHER])
        deadline = time.monotonic() + 60
        while len(received) < 20 and time.monotonic() < deadline:
            _spin(node, context)
        assert len(received) == 20, proc.communicate(timeout=5)[0] if proc.poll() is not None else "timeout"
        for t, msg in enumerate(received):
            tag = convert.parse_frame_tag(msg.header.frame_id)
            assert tag.t == t and convert.time_to_ns(msg.header.stamp) == t * 8_000_000
            frame = convert.image_to_frame(msg, colors=1, size=84)
            expected = np.full((1, 84, 84), t, np.uint8)
            expected[0, 0, :t] = 255
            np.testing.assert_array_equal(frame, expected)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def _spin(node, context):
    from rclpy.executors import SingleThreadedExecutor

    executor = getattr(node, "_test_executor", None)
    if executor is None:
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        node._test_executor = executor
    executor.spin_once(timeout_sec=0.1)


def test_a_process_on_another_domain_sees_nothing(ros_env, spawn):
    """Isolation: a publisher on a different domain id must not reach this test's subscriber."""
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import Image

    from rm_msgs_py import qos
    from rm_msgs_py.runtime import free_domain_id, ros_environment
    from rm_msgs_py.topics import Topics

    with free_domain_id() as other:
        proc = spawn(
            ["-c", PUBLISHER.replace("deadline = time.monotonic() + 30", "deadline = time.monotonic() + 3")],
            env=ros_environment(other),
        )
        context = rclpy.Context()
        rclpy.init(context=context)
        received = []
        try:
            node = Node("test_isolated_subscriber", context=context)
            node.create_subscription(Image, Topics(3).frame, received.append, qos.LOCKSTEP)
            deadline = time.monotonic() + 60  # a guard only: the publisher exits after ~5 s
            while time.monotonic() < deadline and proc.poll() is None:
                _spin(node, context)
            out = proc.communicate(timeout=30)[0]
            # the publisher did run and publish (a crashed one would make the test pass without doing anything)
            assert proc.returncode == 0 and "published 20 frames; subscribers seen: 0" in out, out
            assert received == []
            node.destroy_node()
        finally:
            rclpy.try_shutdown(context=context)
