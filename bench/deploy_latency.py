"""Deploy mode: latency from a camera frame to its action (median, p95) at 30 Hz and 125 Hz, and frames dropped.

    python bench/deploy_latency.py [--variant rm-nl-nl] [--k 4] [--seconds 8] [--rates 30,125]

A fresh checkpoint of ``--variant`` (untrained weights: the cost does not depend on them) is served by
``python -m rm_policy --ros-args -p mode:=deploy`` in its own process; this process is the camera (640x480 bgr8
``sensor_msgs/Image``, stamped with the wall clock when published, reliable) and the action subscriber. Latency =
arrival time of the action - the frame's stamp (one clock: same machine). Both rates are measured in the same run;
the machine is shared, so absolute numbers depend on its load.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def make_checkpoint(folder: Path, variant: str, k: int) -> Path:
    from rm_discriminator.core.checkpoint import save_learner
    from rm_discriminator.core.config import LearnerConfig
    from rm_discriminator.core.learner import Learner

    learner = Learner(LearnerConfig(variant=variant, k=k, device="cpu", c_max=64, total_steps=64), 3)
    return save_learner(
        folder / "checkpoints" / "iter_0000001.safetensors", learner, extra={"env_id": "Hopper-v5"}
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="rm-nl-nl")
    ap.add_argument("--k", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--rates", default="30,125")
    args = ap.parse_args()

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image, JointState

    from rm_msgs_py import qos
    from rm_msgs_py.convert import ns_to_time, time_to_ns
    from rm_msgs_py.runtime import free_domain_id, ros_environment

    with tempfile.TemporaryDirectory() as tmp, free_domain_id() as domain:
        env = ros_environment(domain)
        os.environ.update(env)
        ckpt = make_checkpoint(Path(tmp), args.variant, args.k)
        proc = subprocess.Popen(
            [sys.executable, "-m", "rm_policy", "--ros-args", "-p", "mode:=deploy", "-p", f"checkpoint:={ckpt}",
             "-p", "camera_reliable:=true", "-p", "device:=cpu"],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        rclpy.init()
        node = rclpy.create_node("camera_bench")
        pub = node.create_publisher(
            Image, "/camera/image_raw", QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        )
        latencies: list[float] = []
        lock = threading.Lock()

        def on_action(msg) -> None:
            now = time.time_ns()
            with lock:
                latencies.append((now - time_to_ns(msg.header.stamp)) / 1e6)

        node.create_subscription(JointState, "/rm/deploy/action", on_action, qos.MONITOR)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        threading.Thread(target=executor.spin, daemon=True).start()
        while pub.get_subscription_count() == 0:
            time.sleep(0.1)
        frame = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
        msg = Image(height=480, width=640, encoding="bgr8", step=640 * 3, data=frame.tobytes())
        print(
            f"deploy latency, {args.variant} k={args.k}, 640x480 bgr8, {args.seconds:g} s per rate (machine shared)"
        )
        for rate in (float(r) for r in args.rates.split(",")):
            with lock:
                latencies.clear()
            n, start = 0, time.monotonic()
            while time.monotonic() - start < args.seconds:
                msg.header.stamp = ns_to_time(time.time_ns())
                pub.publish(msg)
                n += 1
                time.sleep(max(0.0, start + n / rate - time.monotonic()))
            time.sleep(0.5)  # the last actions
            with lock:
                lat = np.asarray(latencies)
            print(f"  {rate:5.0f} Hz: {n} frames, {lat.size} actions ({100 * lat.size / n:.1f}% answered, the rest "
                  f"dropped): latency median {np.median(lat):.1f} ms, p95 {np.percentile(lat, 95):.1f} ms")  # fmt: skip
            time.sleep(1.0)  # a gap between the rates (the node resets its stack)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
        print("  node:", next((ln.split("] ", 1)[-1] for ln in out.splitlines() if "counters" in ln), "?"))
        executor.shutdown(timeout_sec=2)
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
