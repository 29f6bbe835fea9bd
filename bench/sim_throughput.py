"""Simulator throughput, all measured in one run on this machine (Hopper-v5, 84x84 grayscale by default):

  (a) raw floor: ``mj_step`` x frame_skip + render (the same renderer and settings) in a bare loop;
  (b) ``PixelEnv`` in-process (reward, termination, resets, frame per step);
  (c) the ``rm_sim`` node over ROS topics, the minimal responder (``rm_sim.responder``) in another process,
      for N = 1 and N = 4 environments (frames of all environments together).

Each of (a), (b), (c) is run ``--repeats`` times, interleaved, and the best is reported (the load of a shared
machine changes during a run; all trials are in the JSON). ``--breakdown`` also times the renderer alone under each setting of ``rm_sim.render`` (one child process per
setting, since LP_NUM_THREADS and the GL backend are fixed per process), from gymnasium's ``env.render()`` to
the settings in use, so docs/simulator.md (Rendering, Throughput) can say what each choice costs or saves per frame.

    python bench/sim_throughput.py [--env Hopper-v5] [--frames 3000] [--breakdown] [--json]

Targets (2-core CPU): raw >= 1,200 frames/s, env/raw >= 0.95, node/env >= 0.8.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from rm_msgs_py.runtime import EXECUTORS

REPO = Path(__file__).resolve().parents[1]


def episode_schedule(env_id: str, frames: int) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """The episodes (b) runs: ``(length, qpos, qvel at reset)`` of zero-action PixelEnv episodes (seed 0) covering
    ``frames`` steps plus (a)'s warm-up, so that (a) simulates and renders exactly the states (b) does."""
    from rm_sim.pixel_env import PixelEnv

    env = PixelEnv(env_id, seed=0, render=False)
    action = np.zeros(env.spec.action_dim)
    schedule, total = [], 0
    while total < frames + WARMUP:
        env.reset()
        qpos, qvel = env.data.qpos.copy(), env.data.qvel.copy()
        length = 0
        while True:
            length += 1
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
        schedule.append((length, qpos, qvel))
        total += length
    env.close()
    return schedule


WARMUP = 50
"""Untimed steps before (a) and (b) start their clocks."""


def bench_raw(env_id: str, frames: int, colors: int) -> float:
    """(a) frames/s of mj_step x frame_skip + render + grayscale, nothing else, over the same states as (b): at
    each of (b)'s episode starts the state is set to (b)'s reset state and its first frame is rendered."""
    import mujoco

    from rm_sim.render import FrameRenderer
    from rm_sim.specs import get_spec, load_model

    spec = get_spec(env_id)
    model = load_model(env_id)
    data = mujoco.MjData(model)
    renderer = FrameRenderer(model, spec.camera, colors=colors, floor_grid_spacing=spec.floor_grid_spacing)
    starts = {}
    step = 0
    for length, qpos, qvel in episode_schedule(env_id, frames):
        starts[step] = (qpos, qvel)
        step += length
    t0 = 0.0
    for i in range(frames + WARMUP):
        if i == WARMUP:
            t0 = time.perf_counter()
        if i in starts:
            mujoco.mj_resetData(model, data)
            data.qpos[:], data.qvel[:] = starts[i]
            mujoco.mj_forward(model, data)
            renderer.reset_camera()
            renderer.render(data)
        mujoco.mj_step(model, data, nstep=spec.frame_skip)
        renderer.render(data)
    fps = frames / (time.perf_counter() - t0)
    renderer.close()
    return fps


def bench_env(env_id: str, frames: int, colors: int) -> float:
    """(b) frames/s of PixelEnv.step (zero actions, automatic reset at episode end)."""
    from rm_sim.pixel_env import PixelEnv

    env = PixelEnv(env_id, seed=0, colors=colors)
    action = np.zeros(env.spec.action_dim)
    env.reset()
    t0 = 0.0
    for i in range(frames + WARMUP):
        if i == WARMUP:
            t0 = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    fps = frames / (time.perf_counter() - t0)
    env.close()
    return fps


def bench_node(
    env_id: str,
    frames: int,
    colors: int,
    num_envs: int,
    domain_id: int,
    executor: str = "events",
    step_thread: bool = False,
    null_sim: bool = False,
) -> dict:
    """(c) frames/s through the node: the responder answers every frame; timed after a warm-up. ``executor``:
    the rclpy executor of both processes (rm_msgs_py.runtime.EXECUTORS); ``step_thread``: the node's
    ``step_thread`` setting (False: stepped inline in the action callback); ``null_sim``: the simulator is
    replaced by :func:`null_sim_main` (messaging only, no step: the transport floor)."""
    from rm_msgs_py.runtime import ros_environment

    env = ros_environment(domain_id)
    null_cmd = [sys.executable, str(Path(__file__).resolve()), "--null-sim", str(num_envs)]
    null_cmd += ["--env", env_id, "--executor", executor]
    sim = subprocess.Popen(
        null_cmd
        if null_sim
        else [
            sys.executable,
            "-m",
            "rm_sim",
            "--env",
            env_id,
            "--num-envs",
            str(num_envs),
            "--colors",
            str(colors),
            "--executor",
            executor,
            "--step-thread" if step_thread else "--no-step-thread",
        ],
        env=env,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    warmup = max(200, frames // 10)
    try:
        out = subprocess.run(
            [
                sys.executable, "-m", "rm_sim.responder", "--env", env_id, "--action", "zeros",
                "--max-frames", str(frames + warmup), "--warmup-frames", str(warmup), "--executor", executor,
            ],
            env=env, cwd=REPO, capture_output=True, text=True, timeout=600, check=True,
        ).stdout  # fmt: skip
    finally:
        sim.terminate()
        sim_out, _ = sim.communicate(timeout=60)
    report = json.loads(out.strip().splitlines()[-1])
    report["fps"] = (report["timed_frames"] - 1) / report["seconds"]
    report["sim_summary"] = sim_out.strip().splitlines()[-1] if sim_out.strip() else ""
    return report


def null_sim_main(num_envs: int, executor: str, action_dim: int) -> int:
    """Child process (``--null-sim``): the node's messaging without its simulation.

    Publishes a fixed 84x84 mono8 frame per environment and answers every matching action with the next frame
    (tag ``t+1``), through the same conversions as the node (``msg_to_action``, ``frame_to_image``), with the
    same QoS and executor: what (c) costs when a step costs nothing, i.e. the transport floor.
    """
    from rclpy.node import Node
    from sensor_msgs.msg import Image, JointState

    from rm_msgs_py import qos
    from rm_msgs_py.convert import FrameTag, frame_to_image, msg_to_action
    from rm_msgs_py.runtime import run_node
    from rm_msgs_py.topics import Topics

    frame = np.zeros((1, 84, 84), dtype=np.uint8)

    class NullSim(Node):
        def __init__(self) -> None:
            super().__init__("rm_null_sim")
            t = Topics(0)
            self.t = [0] * num_envs
            self.started = False
            self.pub = self.create_publisher(Image, t.frame, qos.LOCKSTEP)
            self.create_subscription(JointState, t.action, self.on_action, qos.LOCKSTEP)
            self.create_timer(0.05, self.start)

        def publish(self, env: int) -> None:
            tag = FrameTag(env=env, ep=0, t=self.t[env], status="running")
            self.pub.publish(frame_to_image(frame, self.t[env], tag.encode()))

        def start(self) -> None:
            if not self.started and self.pub.get_subscription_count() > 0:
                self.started = True
                for env in range(num_envs):
                    self.publish(env)

        def on_action(self, msg) -> None:
            tag, _ = msg_to_action(msg, action_dim)
            if tag.t == self.t[tag.env]:
                self.t[tag.env] += 1
                self.publish(tag.env)

    return run_node(NullSim, ["rm_null_sim"], executor=executor)


# ----------------------------------------------------------------------------------------------------------
# renderer breakdown: one child process per setting
# ----------------------------------------------------------------------------------------------------------
BREAKDOWN = [
    # name, description, LP_NUM_THREADS, backend, settings kwargs (None = gymnasium's env.render())
    ("gymnasium", "gymnasium env.render() (480x480 rgb_array, then resized by the caller)", None, "egl", None),
    ("gym_84", "gymnasium's scene at 84x84: shadows, reflection, skybox, 4x multisampling", "ncpu", "egl",
     dict(shadows=True, reflection=True, skybox=True, offsamples=4, numslices=None, numstacks=None, floor_grid=False)),
    ("flags_off", "+ shadows/reflection/skybox off, offsamples 0", "ncpu", "egl",
     dict(numslices=None, numstacks=None, floor_grid=False)),
    ("floor_grid", "+ floor render-grid spacing 0.125 -> 1", "ncpu", "egl", dict(numslices=None, numstacks=None)),
    ("lp_threads_0", "+ LP_NUM_THREADS=0 (render in the calling thread)", "0", "egl",
     dict(numslices=None, numstacks=None)),
    ("slices", "+ numslices 8 / numstacks 4 (the settings in use)", "0", "egl", dict()),
    ("osmesa", "the settings in use on OSMesa instead of EGL", "0", "osmesa", dict()),
]  # fmt: skip


def probe_render(name: str, env_id: str, frames: int) -> float:
    """Child process: ms per rendered frame (update scene + render + read + grayscale) for setting ``name``."""
    import mujoco

    _, _, _, backend, kwargs = next(b for b in BREAKDOWN if b[0] == name)
    if kwargs is None:
        import gymnasium as gym

        env = gym.make(env_id, render_mode="rgb_array")
        env.reset(seed=0)
        env.render()
        frames = max(20, frames // 20)
        t0 = time.perf_counter()
        for _ in range(frames):
            env.unwrapped.do_simulation(np.zeros(env.action_space.shape), 4)
            env.render()
        return (time.perf_counter() - t0) / frames * 1e3
    from rm_sim.render import FrameRenderer, RenderSettings
    from rm_sim.specs import get_spec, load_model

    spec = get_spec(env_id)
    model = load_model(env_id)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    r = FrameRenderer(
        model,
        spec.camera,
        backend=backend,
        settings=RenderSettings(**kwargs),
        floor_grid_spacing=spec.floor_grid_spacing,
    )
    for _ in range(30):
        r.render(data)
    total = 0.0
    for _ in range(frames):
        mujoco.mj_step(model, data, nstep=spec.frame_skip)
        t0 = time.perf_counter()
        r.render(data)
        total += time.perf_counter() - t0
    return total / frames * 1e3


def bench_breakdown(env_id: str, frames: int) -> list[dict]:
    rows = []
    for name, desc, lp, backend, _ in BREAKDOWN:
        env = dict(os.environ)
        env.pop("PYOPENGL_PLATFORM", None)
        env["MUJOCO_GL"] = backend
        if lp is None:
            env.pop("LP_NUM_THREADS", None)
        else:
            env["LP_NUM_THREADS"] = str(os.cpu_count()) if lp == "ncpu" else lp
        out = subprocess.run(
            [sys.executable, __file__, "--probe", name, "--env", env_id, "--frames", str(frames)],
            env=env, cwd=REPO, capture_output=True, text=True, timeout=600,
        )  # fmt: skip
        if out.returncode != 0:
            rows.append(
                {"setting": name, "description": desc, "ms_per_frame": None, "error": out.stderr[-500:]}
            )
            continue
        rows.append(
            {"setting": name, "description": desc, "ms_per_frame": float(out.stdout.strip().splitlines()[-1])}
        )
    return rows


def save_frames(folder: Path, steps: int = 20, scale: int = 4) -> list[Path]:
    """One grayscale frame per environment (after ``steps`` zero-action steps), upscaled, for docs/simulator.md (Rendering; docs/img/frame_*.png)."""
    import cv2

    from rm_sim.pixel_env import PixelEnv
    from rm_sim.specs import ENV_IDS

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for env_id in ENV_IDS:
        env = PixelEnv(env_id, seed=0)
        frame, _ = env.reset()
        for _ in range(steps):
            frame, _, terminated, truncated, _ = env.step(np.zeros(env.spec.action_dim))
            if terminated or truncated:
                break
        big = cv2.resize(frame[0], None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        path = folder / f"frame_{env_id.split('-')[0].lower()}.png"
        cv2.imwrite(str(path), big)
        paths.append(path)
        env.close()
    return paths


def markdown(result: dict) -> str:
    """The measured tables as Markdown (for docs/simulator.md (Throughput))."""
    env = result["env_fps"]
    lines = [
        f"{result['env']}, {result['colors']}x84x84, best of {result['repeats']} interleaved trials of {result['frames']} "
        f"timed frames, {result['cpus']} CPUs, "
        f"1-minute load average {result['load_avg_1m']:.1f} at the end of the run.",
        "",
        "| measurement | frames/s | ratio | target |",
        "| --- | ---: | ---: | --- |",
        f"| (a) raw: `mj_step` x frame_skip + render + grayscale | {result['raw_fps']:.0f} | | >= 1,200 |",
        f"| (b) `PixelEnv.step` in-process | {env:.0f} | (b)/(a) = {result['env_over_raw']:.3f} | >= 0.95 |",
        f"| (c) node + responder process, N=1 | {result['node_fps']:.0f} | (c)/(b) = {result['node_over_env']:.3f} "
        "| >= 0.8 |",
        f"| (c) node + responder process, N=4 (all envs) | {result['node_fps_n4']:.0f} "
        f"| (c4)/(b) = {result['node_n4_over_env']:.3f} | |",
    ]
    if "node_fps_compare" in result:
        c1 = result["node_fps_compare"]
        lines.insert(
            -1,
            f"| (c) N=1, {result['compare_executor']} executor instead of {result['executor']} | {c1:.0f} "
            f"| {c1 / env:.3f} | |",
        )
    for key, name in (
        ("node_fps_thread", "(c) N=1, stepping thread (`step_thread: true`)"),
        ("node_fps_n4_thread", "(c) N=4 (all envs), stepping thread (`step_thread: true`)"),
        ("transport_fps", "transport floor, N=1: the node's messages without a simulation"),
        ("transport_fps_n4", "transport floor, N=4"),
        ("node_fps_bound", "N=1 lockstep bound 1 / (1/(b) + 1/floor)"),
    ):
        if key in result:
            v = result[key]
            lines.append(f"| {name} | {v:.0f} | {v / env:.3f} | |")
    rows = result.get("render_breakdown")
    if rows:
        lines += [
            "",
            "| renderer setting (Hopper, render only) | ms/frame | saves vs previous row |",
            "| --- | ---: | ---: |",
        ]
        prev = None
        for row in rows:
            ms = row["ms_per_frame"]
            if ms is None:
                lines.append(f"| {row['description']} | unavailable here | |")
                continue
            saved = "" if prev is None or row["setting"] == "osmesa" else f"{prev - ms:.3f} ms"
            lines.append(f"| {row['description']} | {ms:.3f} | {saved} |")
            if row["setting"] != "osmesa":
                prev = ms
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="Hopper-v5", help="environment id (default Hopper-v5)")
    p.add_argument("--frames", type=int, default=3000, help="timed frames per measurement (default 3000)")
    p.add_argument("--repeats", type=int, default=3, help="interleaved repeats; the best of each is reported")
    p.add_argument("--colors", type=int, default=1, choices=(1, 3), help="1 grayscale (default), 3 RGB")
    p.add_argument("--breakdown", action="store_true", help="also time the renderer under each setting")
    p.add_argument("--executor", default="events", choices=EXECUTORS, help="rclpy executor of (c)")
    p.add_argument(
        "--compare-executor",
        default="single",
        choices=("", *EXECUTORS),
        help="also measure (c) N=1 with this executor in the same run ('' = no comparison)",
    )
    p.add_argument(
        "--compare-thread",
        action="store_true",
        help="also measure (c) N=1 and N=4 with the node's stepping thread (--step-thread)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument(
        "--markdown", action="store_true", help="print the tables as Markdown (docs/simulator.md, Throughput)"
    )
    p.add_argument("--save-frames", type=Path, help="write one upscaled frame per environment here and exit")
    p.add_argument("--probe", help=argparse.SUPPRESS)
    p.add_argument("--null-sim", type=int, default=0, help=argparse.SUPPRESS)  # child: N environments
    p.add_argument(
        "--transport",
        action="store_true",
        help="also measure the transport floor: (c) with a simulator that does not simulate (N=1 and N=4)",
    )
    args = p.parse_args(argv)
    if args.save_frames:
        for path in save_frames(args.save_frames):
            print(path)
        return 0
    if args.probe:
        print(probe_render(args.probe, args.env, args.frames))
        return 0
    if args.null_sim:
        from rm_sim.specs import get_spec

        return null_sim_main(args.null_sim, args.executor, get_spec(args.env).action_dim)

    from rm_msgs_py.runtime import free_domain_id

    # interleaved repeats, best of each: on a shared machine the load changes during a run, and the best of
    # several short interleaved trials compares the layers under the most similar conditions
    raws, envs, n1s, n4s, cmp1s, th1s, th4s, tr1s, tr4s = [], [], [], [], [], [], [], [], []
    for _ in range(args.repeats):
        raws.append(bench_raw(args.env, args.frames, args.colors))
        envs.append(bench_env(args.env, args.frames, args.colors))
        with free_domain_id() as dom:
            n1s.append(bench_node(args.env, args.frames, args.colors, 1, dom, args.executor))
        with free_domain_id() as dom:
            n4s.append(bench_node(args.env, args.frames, args.colors, 4, dom, args.executor))
        if args.compare_executor:
            with free_domain_id() as dom:
                cmp1s.append(bench_node(args.env, args.frames, args.colors, 1, dom, args.compare_executor))
        if args.transport:
            for n, into in ((1, tr1s), (4, tr4s)):
                with free_domain_id() as dom:
                    into.append(
                        bench_node(args.env, args.frames, args.colors, n, dom, args.executor, null_sim=True)
                    )
        if args.compare_thread:
            for n, into in ((1, th1s), (4, th4s)):
                with free_domain_id() as dom:
                    into.append(bench_node(args.env, args.frames, args.colors, n, dom, args.executor, True))
    raw, env = max(raws), max(envs)
    node1 = max(n1s, key=lambda r: r["fps"])
    node4 = max(n4s, key=lambda r: r["fps"])
    result = {
        "env": args.env,
        "colors": args.colors,
        "frames": args.frames,
        "cpus": os.cpu_count(),
        "load_avg_1m": os.getloadavg()[0],
        "raw_fps": raw,
        "env_fps": env,
        "node_fps": node1["fps"],
        "node_fps_n4": node4["fps"],
        "env_over_raw": env / raw,
        "node_over_env": node1["fps"] / env,
        "node_n4_over_env": node4["fps"] / env,
        "node_n1": node1,
        "node_n4": node4,
        "repeats": args.repeats,
        "executor": args.executor,
        "all_fps": {
            "raw": raws,
            "env": envs,
            "node_n1": [r["fps"] for r in n1s],
            "node_n4": [r["fps"] for r in n4s],
        },
    }
    if cmp1s:
        result["compare_executor"] = args.compare_executor
        result["node_fps_compare"] = max(r["fps"] for r in cmp1s)
        result["all_fps"]["node_n1_compare"] = [r["fps"] for r in cmp1s]
    if tr1s:
        result["transport_fps"] = max(r["fps"] for r in tr1s)
        result["transport_fps_n4"] = max(r["fps"] for r in tr4s)
        # lockstep at N=1 cannot beat one step plus one round trip: 1 / (1/env + 1/transport)
        result["node_fps_bound"] = 1.0 / (1.0 / env + 1.0 / result["transport_fps"])
        result["all_fps"]["transport_n1"] = [r["fps"] for r in tr1s]
        result["all_fps"]["transport_n4"] = [r["fps"] for r in tr4s]
    if th1s:
        result["node_fps_thread"] = max(r["fps"] for r in th1s)
        result["node_fps_n4_thread"] = max(r["fps"] for r in th4s)
        result["all_fps"]["node_n1_thread"] = [r["fps"] for r in th1s]
        result["all_fps"]["node_n4_thread"] = [r["fps"] for r in th4s]
    if args.breakdown:
        result["render_breakdown"] = bench_breakdown(args.env, max(300, args.frames // 3))
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    if args.markdown:
        print(markdown(result))
        return 0
    print(f"{args.env}, {args.colors}x84x84, {args.frames} frames each, {os.cpu_count()} CPUs, "
          f"load average {result['load_avg_1m']:.1f}")  # fmt: skip
    print(f"{'measurement':<48} {'frames/s':>10} {'ratio':>22}")
    print(f"{'(a) raw: mj_step + render':<48} {raw:>10.0f} {'target >= 1200':>22}")
    print(f"{'(b) PixelEnv':<48} {env:>10.0f} {f'(b)/(a) = {env / raw:.3f}':>22}")
    n1, n4 = node1["fps"], node4["fps"]
    print(f"{'(c) node + responder, N=1':<48} {n1:>10.0f} {f'(c)/(b) = {n1 / env:.3f}':>22}")
    print(f"{'(c) node + responder, N=4 (all envs)':<48} {n4:>10.0f} {f'/(b) = {n4 / env:.3f}':>22}")
    if "node_fps_compare" in result:
        c1 = result["node_fps_compare"]
        name = f"(c) N=1 with the {args.compare_executor} executor"
        print(f"{name:<48} {c1:>10.0f} {f'/(b) = {c1 / env:.3f}':>22}")
    for key, name in (
        ("transport_fps", "transport floor N=1 (no simulation)"),
        ("transport_fps_n4", "transport floor N=4 (no simulation)"),
        ("node_fps_bound", "N=1 bound: 1/(1/(b) + 1/floor)"),
        ("node_fps_thread", "(c) N=1, stepping thread"),
        ("node_fps_n4_thread", "(c) N=4, stepping thread"),
    ):
        if key in result:
            print(f"{name:<48} {result[key]:>10.0f} {f'/(b) = {result[key] / env:.3f}':>22}")
    for row in result.get("render_breakdown", []):
        ms = "error" if row["ms_per_frame"] is None else f"{row['ms_per_frame']:.3f} ms"
        print(f"  render {row['setting']:<13} {ms:>10}  {row['description']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
