"""rm_sim.demos: record -> load round trip, the bag format seen by independent readers, import, bad input,
stacking within episodes, default demos. Real MuJoCo rendering, real MCAP files, real OpenCV videos."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

from rm_discriminator.experts.record import default_demos
from rm_msgs_py.errors import ConfigError
from rm_sim.demos import DemoDataset, DemoError, DemoWriter, read_demo, read_info
from rm_sim.demos.bag_layout import message_definition
from rm_sim.demos.defaults import render_fingerprint
from rm_sim.demos.importer import ImportConfig, import_demos
from rm_sim.demos.record import RecordConfig, record
from rm_sim.pixel_env import PixelEnv
from rm_sim.specs import get_spec

REPO = Path(__file__).resolve().parents[1]
ENV = "InvertedPendulum-v5"  # dt = 0.04 s: 25 Hz control rate; random-policy episodes are short
DT = get_spec(ENV).dt
RATE = 1.0 / DT


def direct_render(env_id: str, seed: int, episodes: int, colors: int) -> list[np.ndarray]:
    """The frames of ``episodes`` random-policy episodes rendered directly, with record's seeding convention."""
    rng = np.random.default_rng(seed)
    out = []
    with PixelEnv(env_id, seed=seed, colors=colors) as env:
        low, high = env.spec.action_low, env.spec.action_high
        for i in range(episodes):
            frame, _ = env.reset(seed=seed + i)
            frames = [frame]
            while not env.done:
                frame, *_ = env.step(rng.uniform(low, high))
                frames.append(frame)
            out.append(np.stack(frames))
    return out


def no_leftovers(out: Path) -> bool:
    """Neither the output nor a partial folder of it exists."""
    return not out.exists() and not list(out.parent.glob(f".{out.name}.partial-*"))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> tuple[Path, list[np.ndarray]]:
    out = tmp_path_factory.mktemp("rec") / "ip"
    record(RecordConfig(env=ENV, out=str(out), episodes=3, expert="random", seed=7, progress=False))
    return out, direct_render(ENV, 7, 3, colors=1)


# ----------------------------------------------------------------------------------------------------------
# record -> load
# ----------------------------------------------------------------------------------------------------------
def test_round_trip_is_bit_identical_to_a_direct_render(recorded):
    out, expected = recorded
    demo = read_demo(out)
    assert [e.length for e in demo.info.episodes] == [len(f) for f in expected]
    for i, frames in enumerate(expected):
        np.testing.assert_array_equal(demo.episode_frames(i), frames)
    assert demo.frames.dtype == np.uint8 and demo.frames.shape[1:] == (1, 84, 84)
    info = demo.info
    assert info.env_id == ENV and info.frame_rate_hz == pytest.approx(RATE) and info.colors == 1
    assert [e.seed for e in info.episodes] == [7, 8, 9]
    assert all(e.status in ("terminated", "truncated") for e in info.episodes)
    # InvertedPendulum-v5: reward 1 per step while upright, 0 on the terminating step
    assert all(e.true_return == e.steps - (e.status == "terminated") for e in info.episodes)
    assert info.render["settings"]["shadows"] is False and info.render["camera"]["mode"] == "free"
    assert info.source == {"kind": "record", "seed": 7, "expert": "random"}


def test_rgb_round_trip_is_bit_identical(tmp_path):
    out = tmp_path / "rgb"
    record(RecordConfig(env=ENV, out=str(out), episodes=2, expert="random", seed=3, colors=3, progress=False))
    demo = read_demo(out)
    np.testing.assert_array_equal(demo.frames, np.concatenate(direct_render(ENV, 3, 2, colors=3)))
    assert demo.info.encoding == "rgb8"


def test_frames_and_metadata_are_readable_by_an_independent_mcap_reader(recorded):
    out, expected = recorded
    flat = np.concatenate(expected)
    meta = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap" and meta["ros_distro"] == "jazzy"
    assert meta["relative_file_paths"] == ["ip_0.mcap"]
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    assert topics["/rm/w0/frame"]["topic_metadata"]["type"] == "sensor_msgs/msg/Image"
    assert topics["/rm/w0/frame"]["message_count"] == len(flat)
    assert topics["/rm/w0/episode"]["message_count"] == 3
    assert topics["/rm/w0/frame"]["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
    assert meta["message_count"] == len(flat) + 3
    assert meta["duration"]["nanoseconds"] == round(
        (len(flat) - 3) * DT * 1e9
    )  # steps taken: frames - episodes

    with open(out / "ip_0.mcap", "rb") as fh:
        reader = make_reader(fh, validate_crcs=True, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        counts = summary.statistics.channel_message_counts
        assert sum(counts.values()) == meta["message_count"]
        images, stamps = [], []
        for schema, channel, message, msg in reader.iter_decoded_messages(topics=["/rm/w0/frame"]):
            assert schema.name == "sensor_msgs/msg/Image" and schema.encoding == "ros2msg"
            assert channel.message_encoding == "cdr"
            qos = yaml.safe_load(channel.metadata["offered_qos_profiles"])
            assert qos[0]["reliability"] == "reliable"
            assert msg.encoding == "mono8" and (msg.height, msg.width, msg.step) == (84, 84, 84)
            images.append(np.frombuffer(bytes(msg.data), np.uint8).reshape(1, 84, 84))
            stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
            assert message.log_time == stamps[-1]
        np.testing.assert_array_equal(np.stack(images), flat)
        episode_of = np.repeat(np.arange(3), [len(f) for f in expected])
        # simulation time as the simulator node stamps it: steps taken so far (a reset takes no time) * dt
        assert stamps == [round((n - episode_of[n]) * DT * 1e9) for n in range(len(flat))]
        episodes = [m for _s, _c, _m, m in reader.iter_decoded_messages(topics=["/rm/w0/episode"])]
        values = [{kv.key: kv.value for kv in m.status[0].values} for m in episodes]
        assert [int(v["frames"]) for v in values] == [len(f) for f in expected]
        records = {m.name: m.metadata for m in reader.iter_metadata()}
        description = json.loads(records["relational_mimic/demo"]["demo"])
        assert description["env_id"] == ENV and len(description["episodes"]) == 3


def test_bag_is_readable_by_an_independent_rosbag2_reader(recorded):
    """rosbags (a pure-Python rosbag2 implementation) reads metadata.yaml v9 and the MCAP as ros2 bag would."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    out, expected = recorded
    flat = np.concatenate(expected)
    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(out) as bag:
        conns = {c.topic: c for c in bag.connections}
        assert conns["/rm/w0/frame"].msgtype == "sensor_msgs/msg/Image"
        assert conns["/rm/w0/frame"].msgcount == len(flat) and conns["/rm/w0/episode"].msgcount == 3
        assert conns["/rm/w0/frame"].ext.offered_qos_profiles[0].depth == 1000
        assert bag.start_time == 0
        frames = []
        for conn, stamp, raw in bag.messages(connections=[conns["/rm/w0/frame"]]):
            msg = store.deserialize_cdr(raw, conn.msgtype)
            assert stamp == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            frames.append(np.asarray(msg.data, np.uint8).reshape(1, msg.height, msg.width))
    np.testing.assert_array_equal(np.stack(frames), flat)
    with open(
        out / "ip_0.mcap", "rb"
    ) as fh:  # rosbag2's own record inside the file, for `ros2 bag info FILE`
        records = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    inner = yaml.safe_load(records["rosbag2"]["serialized_metadata"])
    assert inner == yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]


def test_step_tags_mark_episode_boundaries(recorded):
    out, expected = recorded
    with open(out / "ip_0.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        tags = [m.header.frame_id for *_x, m in reader.iter_decoded_messages(topics=["/rm/w0/frame"])]
    starts = np.cumsum([0] + [len(f) for f in expected[:-1]])
    for ep, s in enumerate(starts):
        assert tags[s] == f"env=0 ep={ep} t=0 status=running"
        last = tags[s + len(expected[ep]) - 1]
        assert last.startswith(f"env=0 ep={ep} t={len(expected[ep]) - 1} status=") and "running" not in last


def test_cli_record_and_info_json(tmp_path):
    out = tmp_path / "cli"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    rec = subprocess.run(
        [sys.executable, "-m", "rm_sim.demos", "record", "--env", ENV, "--episodes", "2", "--expert", "random",
         "--out", str(out), "--no-progress"],
        capture_output=True, text=True, env=env, cwd=REPO, timeout=300,
    )  # fmt: skip
    assert rec.returncode == 0, rec.stderr
    got = subprocess.run(
        [sys.executable, "-m", "rm_sim.demos", "info", str(out), "--json"],
        capture_output=True, text=True, env=env, cwd=REPO, timeout=120,
    )  # fmt: skip
    assert got.returncode == 0, got.stderr
    data = json.loads(got.stdout)
    assert (
        data["env_id"] == ENV and len(data["episodes"]) == 2 and data["frame_rate_hz"] == pytest.approx(RATE)
    )
    assert data["encoding"] == "mono8" and data["size"] == 84
    again = subprocess.run(
        [sys.executable, "-m", "rm_sim.demos", "record", "--env", ENV, "--expert", "random", "--out", str(out)],
        capture_output=True, text=True, env=env, cwd=REPO, timeout=300,
    )  # fmt: skip
    assert again.returncode == 2 and "already exists" in again.stderr and "--overwrite" in again.stderr
    missing = subprocess.run(
        [sys.executable, "-m", "rm_sim.demos", "info", str(tmp_path / "nope")],
        capture_output=True, text=True, env=env, cwd=REPO, timeout=120,
    )  # fmt: skip
    assert missing.returncode == 2 and "does not exist" in missing.stderr and "nope" in missing.stderr


# ----------------------------------------------------------------------------------------------------------
# atomic writing
# ----------------------------------------------------------------------------------------------------------
def _writer(out: Path, **kw) -> DemoWriter:
    return DemoWriter(out, env_id=ENV, colors=1, size=84, dt=DT, render={}, source={"kind": "test"}, **kw)


def test_an_error_while_writing_leaves_nothing(tmp_path):
    out = tmp_path / "demo"
    with pytest.raises(KeyboardInterrupt):
        with _writer(out) as w:
            w.begin_episode()
            w.add_frame(np.zeros((1, 84, 84), np.uint8))
            raise KeyboardInterrupt
    assert no_leftovers(out)
    with pytest.raises(DemoError, match="expected uint8 \\(1, 84, 84\\)"):
        with _writer(out) as w:
            w.begin_episode()
            w.add_frame(np.zeros((1, 64, 64), np.uint8))
    assert no_leftovers(out)


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["sigint", "sigkill"])
def test_an_interrupted_recording_leaves_no_folder_that_looks_complete(tmp_path, ros_env, sig):
    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "rm_discriminator.experts.record", "--env", ENV, "--episodes", "8", "--out", str(out),
         "--no-progress"],
        env=ros_env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        preexec_fn=_ignore_sigint,  # as a background job of a script (`cmd &`) starts: Ctrl-C must still work
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        partial = []
        while time.monotonic() < deadline and proc.poll() is None:
            partial = list(tmp_path.glob(".killed.partial-*/*.mcap"))
            if partial and partial[0].stat().st_size > 0:
                break
            time.sleep(0.05)
        assert partial, "the recording never started writing"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not out.exists()
    if sig == signal.SIGINT:  # Ctrl-C: the writer removes its partial folder and says so
        assert proc.returncode == 130 and "interrupted; nothing was written" in err
        assert not list(tmp_path.glob(".killed.partial-*"))
        return
    with pytest.raises(DemoError, match="no metadata.yaml"):
        read_demo(partial[0].parent)
    record(RecordConfig(env=ENV, out=str(out), episodes=1, expert="random", progress=False))
    assert read_info(out).num_frames > 0
    assert not list(tmp_path.glob(".killed.partial-*")), (
        "the next writer removes the dead writer's partial folder"
    )


def test_overwrite_replaces_atomically(tmp_path, recorded):
    out = tmp_path / "over"
    record(RecordConfig(env=ENV, out=str(out), episodes=1, expert="random", seed=1, progress=False))
    with pytest.raises(DemoError, match="already exists"):
        _writer(out)
    record(
        RecordConfig(
            env=ENV, out=str(out), episodes=2, expert="random", seed=2, progress=False, overwrite=True
        )
    )
    assert len(read_info(out).episodes) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["over"]


# ----------------------------------------------------------------------------------------------------------
# import
# ----------------------------------------------------------------------------------------------------------
def _image_dict(pixels: np.ndarray, encoding: str, stamp_ns: int, frame_id: str = "camera") -> dict:
    h, w = pixels.shape[:2]
    data = pixels.astype(pixels.dtype.newbyteorder("<")).tobytes()
    return {
        "header": {"stamp": {"sec": stamp_ns // 10**9, "nanosec": stamp_ns % 10**9}, "frame_id": frame_id},
        "height": h, "width": w, "encoding": encoding, "is_bigendian": 0, "step": len(data) // h, "data": data,
    }  # fmt: skip


def write_foreign_bag(path: Path, frames: list[tuple[np.ndarray, str]], fps: float, extra_topics=("/chatter",),
                      image_topics=("/camera/image_raw",), compressed: bool = False) -> None:  # fmt: skip
    """An .mcap as another ROS 2 tool would write it (mcap_ros2's writer), camera-like stamps at ``fps``."""
    with open(path, "wb") as fh:
        writer = Ros2Writer(fh)
        string_schema = writer.register_msgdef("std_msgs/msg/String", "string data\n")
        kind = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
        image_schema = writer.register_msgdef(kind, message_definition(kind))
        t0 = 1_700_000_000 * 10**9  # wall-clock stamps, as a real camera's
        for i, (pixels, encoding) in enumerate(frames):
            stamp = t0 + round(i * 1e9 / fps)
            for topic in image_topics:
                if compressed:
                    ok, buf = cv2.imencode(".png", pixels)
                    assert ok
                    header = {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9}, "frame_id": "cam"}
                    msg = {"header": header, "format": "png", "data": buf.tobytes()}
                else:
                    msg = _image_dict(pixels, encoding, stamp)
                writer.write_message(topic, image_schema, msg, log_time=stamp + 1000, publish_time=stamp)
            for topic in extra_topics:
                writer.write_message(topic, string_schema, {"data": f"hello {i}"}, log_time=stamp + 2000)
        writer.finish()


def expected_agent_frame(rgb_or_gray: np.ndarray, colors: int = 1) -> np.ndarray:
    """The documented conversion, spelled out with OpenCV: INTER_AREA to 84x84 then BT.601 gray."""
    small = cv2.resize(rgb_or_gray, (84, 84), interpolation=cv2.INTER_AREA)
    if small.ndim == 2:
        return small[None] if colors == 1 else np.repeat(small[None], 3, 0)
    if colors == 3:
        return small.transpose(2, 0, 1)
    return cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)[None]


def _rgb_frames(n: int, h: int = 120, w: int = 160, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]


@pytest.mark.parametrize("encoding", ["bgr8", "rgba8", "mono16", "mono8", "rgb8"])
def test_import_bag_with_another_encoding_and_size(tmp_path, encoding):
    rgbs = _rgb_frames(6)
    if encoding == "bgr8":
        frames = [cv2.cvtColor(x, cv2.COLOR_RGB2BGR) for x in rgbs]
        expected = [expected_agent_frame(x) for x in rgbs]
    elif encoding == "rgba8":
        frames = [np.dstack([x, np.full(x.shape[:2], 255, np.uint8)]) for x in rgbs]
        expected = [expected_agent_frame(x) for x in rgbs]
    elif encoding == "mono16":
        grays = [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in rgbs]
        frames = [g.astype(np.uint16) * 257 for g in grays]  # full 16-bit range; >> 8 gives g back
        expected = [expected_agent_frame(g) for g in grays]
    elif encoding == "mono8":
        frames = [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in rgbs]
        expected = [expected_agent_frame(g) for g in frames]
    else:
        frames, expected = rgbs, [expected_agent_frame(x) for x in rgbs]
    bag = tmp_path / "foreign.mcap"
    write_foreign_bag(bag, [(f, encoding) for f in frames], fps=RATE)
    out = tmp_path / "imported"
    info = import_demos(ImportConfig(sources=(str(bag),), out=str(out), env=ENV, progress=False))
    demo = read_demo(out)
    np.testing.assert_array_equal(demo.frames, np.stack(expected))
    assert len(info.episodes) == 1 and info.episodes[0].length == 6 and info.episodes[0].true_return is None
    assert demo.info.source["sources"][0]["topic"] == "/camera/image_raw"


def test_import_bag_resamples_an_integer_multiple_and_crops(tmp_path):
    rgbs = _rgb_frames(9)
    bag = tmp_path / "fast.mcap"
    write_foreign_bag(bag, [(x, "rgb8") for x in rgbs], fps=3 * RATE)  # 75 Hz camera, 25 Hz control
    out = tmp_path / "imported"
    import_demos(ImportConfig(sources=(str(bag),), out=str(out), env=ENV, crop=(10, 20, 100, 90), colors=3,
                              progress=False))  # fmt: skip
    demo = read_demo(out)
    expected = [expected_agent_frame(x[20:110, 10:110], colors=3) for x in rgbs[::3]]
    np.testing.assert_array_equal(demo.frames, np.stack(expected))
    assert demo.info.source["sources"][0]["keep_every"] == 3


def test_import_compressed_image_bag_and_topic_choice(tmp_path):
    rgbs = _rgb_frames(4)
    bag = tmp_path / "two_cams.mcap"
    bgrs = [cv2.cvtColor(x, cv2.COLOR_RGB2BGR) for x in rgbs]
    write_foreign_bag(bag, [(x, "bgr8") for x in bgrs], fps=RATE, image_topics=("/left/compressed",
                      "/right/compressed"), compressed=True)  # fmt: skip
    out = tmp_path / "imported"
    with pytest.raises(
        DemoError, match="several image topics .*/left/compressed, /right/compressed.*--topic"
    ):
        import_demos(ImportConfig(sources=(str(bag),), out=str(out), env=ENV, progress=False))
    assert no_leftovers(out)
    import_demos(
        ImportConfig(sources=(str(bag),), out=str(out), env=ENV, topic="/right/compressed", progress=False)
    )
    np.testing.assert_array_equal(read_demo(out).frames, np.stack([expected_agent_frame(x) for x in rgbs]))


def test_import_rosbag2_folder_written_by_another_tool(tmp_path):
    """A rosbag2 folder (metadata.yaml v9 + MCAP) written by rosbags, as `ros2 bag record -s mcap` would."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    Image, Header, Time = (store.types[n] for n in ("sensor_msgs/msg/Image", "std_msgs/msg/Header",
                                                    "builtin_interfaces/msg/Time"))  # fmt: skip
    grays = [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in _rgb_frames(8, 100, 100)]
    bag = tmp_path / "recorded_by_ros2"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection("/cam/image_mono", "sensor_msgs/msg/Image", typestore=store)
        for i, g in enumerate(grays):
            stamp = 5 * 10**9 + i * 20_000_000  # 50 Hz: twice InvertedPendulum's control rate
            header = Header(stamp=Time(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id="cam")
            msg = Image(
                header=header,
                height=100,
                width=100,
                encoding="mono8",
                is_bigendian=0,
                step=100,
                data=g.ravel(),
            )
            writer.write(conn, stamp, store.serialize_cdr(msg, conn.msgtype))
    out = tmp_path / "imported"
    info = import_demos(ImportConfig(sources=(str(bag),), out=str(out), env=ENV, progress=False))
    np.testing.assert_array_equal(
        read_demo(out).frames, np.stack([expected_agent_frame(g) for g in grays[::2]])
    )
    assert info.source["sources"][0]["keep_every"] == 2 and info.source["sources"][0]["fps"] == pytest.approx(
        50
    )


def _write_sim_bag(path: Path, entries: list[tuple[int, int, int, str, int]]) -> list[np.ndarray]:
    """A bag like `ros2 bag record /rm/w0/frame` of a running 2-env simulator: (env, ep, t, status, step)
    per message, 84x84 mono8 frames whose pixel [0, 0] is env, [0, 1] ep and [0, 2] t."""
    frames = []
    with open(path, "wb") as fh:
        writer = Ros2Writer(fh)
        schema = writer.register_msgdef("sensor_msgs/msg/Image", message_definition("sensor_msgs/msg/Image"))
        for env, ep, t, status, step in entries:
            f = np.full((84, 84), 50, np.uint8)
            f[0, :3] = env, ep, t
            frames.append(f)
            stamp = round(step * DT * 1e9)
            msg = _image_dict(f, "mono8", stamp, frame_id=f"env={env} ep={ep} t={t} status={status}")
            writer.write_message("/rm/w0/frame", schema, msg, log_time=stamp)
        writer.finish()
    return frames


def test_import_bag_of_a_running_simulator_splits_its_episodes(tmp_path):
    entries = [  # two envs interleaved; env 1's t=1 frame published twice (action timeout); env 0 resets
        (0, 1, 0, "running", 0), (1, 1, 0, "running", 0), (0, 1, 1, "running", 1), (1, 1, 1, "running", 1),
        (1, 1, 1, "running", 1), (0, 1, 2, "terminated", 2), (1, 1, 2, "running", 2), (0, 2, 0, "running", 2),
        (1, 1, 3, "truncated", 3), (0, 2, 1, "running", 3),
    ]  # fmt: skip
    bag = tmp_path / "live.mcap"
    _write_sim_bag(bag, entries)
    out = tmp_path / "imported"
    info = import_demos(ImportConfig(sources=(str(bag),), out=str(out), env=ENV, progress=False))
    demo = read_demo(out)
    got = [[tuple(f[0, 0, :3]) for f in demo.episode_frames(i)] for i in range(len(info.episodes))]
    assert got == [
        [(0, 1, 0), (0, 1, 1), (0, 1, 2)],
        [(1, 1, 0), (1, 1, 1), (1, 1, 2), (1, 1, 3)],
        [(0, 2, 0), (0, 2, 1)],
    ]
    assert [e.status for e in info.episodes] == ["terminated", "truncated", "truncated"]
    gap = tmp_path / "gap.mcap"
    _write_sim_bag(gap, [(0, 0, 0, "running", 0), (0, 0, 1, "running", 1), (0, 0, 3, "running", 3)])
    err = _import(tmp_path, gap)
    assert "misses frames (t jumps from 1 to 3)" in str(err.value)


def test_import_our_own_bag_keeps_its_episodes(tmp_path, recorded):
    src, expected = recorded
    out = tmp_path / "again"
    info = import_demos(ImportConfig(sources=(str(src),), out=str(out), env=ENV, progress=False))
    assert [e.length for e in info.episodes] == [len(f) for f in expected]
    np.testing.assert_array_equal(read_demo(out).frames, np.concatenate(expected))


def write_video(path: Path, frames: list[np.ndarray], fps: float, fourcc: str = "FFV1") -> None:
    h, w = frames[0].shape[:2] if frames else (120, 160)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()


def decode_video(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            return out
        out.append(bgr)


@pytest.mark.parametrize(
    ("fourcc", "suffix", "fps", "keep"), [("FFV1", ".avi", 25.0, 1), ("mp4v", ".mp4", 50.0, 2)]
)
def test_import_video_written_by_opencv(tmp_path, fourcc, suffix, fps, keep):
    bgrs = [cv2.cvtColor(x, cv2.COLOR_RGB2BGR) for x in _rgb_frames(8, 96, 128)]
    video = tmp_path / f"clip{suffix}"
    write_video(video, bgrs, fps, fourcc)
    decoded = decode_video(video)  # what any OpenCV reader sees (mp4v is lossy)
    assert len(decoded) == 8
    out = tmp_path / "from_video"
    info = import_demos(ImportConfig(sources=(str(video),), out=str(out), env=ENV, progress=False))
    expected = [expected_agent_frame(cv2.cvtColor(b, cv2.COLOR_BGR2RGB)) for b in decoded[::keep]]
    np.testing.assert_array_equal(read_demo(out).frames, np.stack(expected))
    assert info.episodes[0].length == 8 // keep and info.source["sources"][0]["fps"] == pytest.approx(fps)


def test_cli_import_positional_sources(tmp_path):
    v1, v2 = tmp_path / "a.avi", tmp_path / "b.avi"
    write_video(v1, [cv2.cvtColor(x, cv2.COLOR_RGB2BGR) for x in _rgb_frames(3)], RATE)
    write_video(v2, [cv2.cvtColor(x, cv2.COLOR_RGB2BGR) for x in _rgb_frames(5)], RATE)
    out = tmp_path / "two"
    from rm_sim.demos.__main__ import main

    assert main(["import", str(v1), str(v2), str(out), "--env", ENV, "--no-progress"]) == 0
    assert [e.length for e in read_info(out).episodes] == [3, 5]
    out2 = tmp_path / "flags_first"
    assert main(["import", "--env", ENV, "--no-progress", str(v2), "--colors", "3", str(out2)]) == 0
    assert read_info(out2).num_frames == 5 and read_info(out2).colors == 3


# ----------------------------------------------------------------------------------------------------------
# bad input: one clear error naming the file; nothing partial left
# ----------------------------------------------------------------------------------------------------------
def _import(tmp_path: Path, src: Path, **kw) -> Path:
    out = tmp_path / "out"
    with pytest.raises(DemoError) as err:
        import_demos(ImportConfig(sources=(str(src),), out=str(out), env=ENV, progress=False, **kw))
    assert str(src) in str(err.value)
    assert no_leftovers(out)
    return err


def test_bad_missing_file(tmp_path):
    err = _import(tmp_path, tmp_path / "missing.mp4")
    assert "does not exist" in str(err.value)
    with pytest.raises(DemoError, match="missing_demo does not exist: expected a demo folder"):
        read_demo(tmp_path / "missing_demo")


def test_bad_empty_files(tmp_path):
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "empty.mp4").write_bytes(b"")
    assert "is empty (0 bytes)" in str(_import(tmp_path, tmp_path / "empty.mcap").value)
    assert "is empty (0 bytes)" in str(_import(tmp_path, tmp_path / "empty.mp4").value)
    with pytest.raises(DemoError, match="empty.mcap is empty"):
        read_demo(tmp_path / "empty.mcap")


def test_bad_truncated_and_corrupted_demo(tmp_path, recorded):
    src, _ = recorded
    data = (src / "ip_0.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(DemoError, match="cut.mcap is truncated"):
        read_demo(cut)
    assert "truncated" in str(_import(tmp_path, cut).value)
    # flip bytes inside the first chunk's compressed data (after the header and the schema/channel records)
    bad = bytearray(data)
    for i in range(len(data) // 4, len(data) // 4 + 64):
        bad[i] ^= 0xFF
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(bytes(bad))
    with pytest.raises(DemoError, match="broken.mcap is corrupted"):
        read_demo(broken)
    not_mcap = tmp_path / "junk.mcap"
    not_mcap.write_bytes(b"this is not an mcap file at all")
    assert "not an MCAP file" in str(_import(tmp_path, not_mcap).value)


def test_bad_bag_without_image_topic(tmp_path):
    bag = tmp_path / "chatter.mcap"
    write_foreign_bag(bag, [(np.zeros((4, 4, 3), np.uint8), "rgb8")] * 3, fps=RATE, image_topics=())
    err = _import(tmp_path, bag)
    assert "no image topic" in str(err.value) and "/chatter (std_msgs/msg/String)" in str(err.value)
    err = _import(tmp_path, bag, topic="/chatter")
    assert "is a std_msgs/msg/String" in str(err.value)
    with pytest.raises(DemoError, match="not a demo of rm_sim.demos.*python -m rm_sim.demos import"):
        DemoDataset(bag, k=4)


def test_bad_frames_of_inconsistent_size(tmp_path):
    frames = [(np.zeros((120, 160, 3), np.uint8), "rgb8")] * 3 + [(np.zeros((60, 80, 3), np.uint8), "rgb8")]
    bag = tmp_path / "mixed.mcap"
    write_foreign_bag(bag, frames, fps=RATE)
    err = _import(tmp_path, bag)
    assert "inconsistent size" in str(err.value) and "frame 3 is 80x60" in str(err.value)


def test_bad_video_with_zero_frames(tmp_path):
    video = tmp_path / "zero.avi"
    write_video(video, [], RATE, "MJPG")
    assert video.stat().st_size > 0
    err = _import(tmp_path, video)
    assert "0 decodable frames" in str(err.value) or "cannot be opened" in str(err.value)
    text = tmp_path / "notes.mp4"
    text.write_text("not a video")
    assert "cannot be opened as a video" in str(_import(tmp_path, text).value)


@pytest.mark.parametrize(("fps", "why"), [(30.0, "not an integer"), (10.0, "slower than the control rate")])
def test_bad_frame_rate_that_cannot_be_matched(tmp_path, fps, why):
    video = tmp_path / "clip.avi"
    write_video(video, [cv2.cvtColor(x, cv2.COLOR_RGB2BGR) for x in _rgb_frames(3)], fps)
    err = _import(tmp_path, video)
    assert f"frame rate {fps:g} Hz cannot be matched to the control rate 25 Hz of {ENV}" in str(err.value)
    assert why in str(err.value) and "--source-fps" in str(err.value)
    # the override is the documented fix when the file's rate is wrong
    out = tmp_path / "fixed"
    import_demos(ImportConfig(sources=(str(video),), out=str(out), env=ENV, source_fps=25.0, progress=False))
    assert read_info(out).num_frames == 3


def test_bad_crop_and_config(tmp_path):
    video = tmp_path / "clip.avi"
    write_video(video, [cv2.cvtColor(x, cv2.COLOR_RGB2BGR) for x in _rgb_frames(2)], RATE)
    assert "does not fit in a 160x120 frame" in str(_import(tmp_path, video, crop=(100, 0, 100, 50)).value)
    with pytest.raises(ConfigError, match="invalid env ''"):
        ImportConfig(sources=(str(video),), out="x")
    with pytest.raises(ConfigError, match="invalid expert 'nobody'"):
        RecordConfig(out="x", expert="nobody")


# ----------------------------------------------------------------------------------------------------------
# the dataset
# ----------------------------------------------------------------------------------------------------------
def write_marked_demo(path: Path, lengths: list[int], colors: int = 1) -> None:
    """Frames whose pixels say (episode, t): pixel [0, 0] = episode, [0, 1] = t."""
    with DemoWriter(path, env_id=ENV, colors=colors, size=84, dt=DT, render={}, source={"kind": "test"}) as w:
        for ep, n in enumerate(lengths):
            w.begin_episode(seed=ep)
            for t in range(n):
                f = np.full((colors, 84, 84), 100, np.uint8)
                f[:, 0, 0], f[:, 0, 1] = ep, t
                w.add_frame(f, "terminated" if t == n - 1 else "running")
            w.end_episode(float(n))


@pytest.mark.parametrize("k", [1, 4, 8])
def test_stacks_never_cross_an_episode_boundary(tmp_path, k):
    lengths = [5, 1, 12, 3]
    write_marked_demo(tmp_path / "d", lengths)
    ds = DemoDataset(tmp_path / "d", k=k)
    assert len(ds) == sum(lengths) and ds.state_shape == (k, 84, 84)
    row = 0
    for ep, n in enumerate(lengths):
        for t in range(n):
            s = ds[row]
            assert (s[:, 0, 0] == ep).all(), "every frame of a stack comes from the same episode"
            assert s[:, 0, 1].tolist() == [max(t - k + 1 + i, 0) for i in range(k)], (
                "oldest first, first-frame pad"
            )
            row += 1
    batch = ds.sample(64, np.random.default_rng(0))
    assert batch.shape == (64, k, 84, 84) and batch.dtype == np.uint8
    assert (batch[:, :, 0, 0] == batch[:, :1, 0, 0]).all()
    assert ds.frames.shape == (sum(lengths), 1, 84, 84), "frames are stored once"
    assert ds.nbytes < ds.frames.nbytes * 1.01


def test_dataset_num_demos_and_colors(tmp_path):
    write_marked_demo(tmp_path / "rgb", [4, 6, 3], colors=3)
    ds = DemoDataset(tmp_path / "rgb", k=2, num_demos=2, colors=3)
    assert (
        len(ds) == 10
        and ds.frames.shape[0] == 10
        and ds.sample(3, np.random.default_rng(1)).shape == (3, 6, 84, 84)
    )
    gray = DemoDataset(tmp_path / "rgb", k=2, colors=1)
    rgb_frames = read_demo(tmp_path / "rgb").frames
    expected = np.stack([cv2.cvtColor(f.transpose(1, 2, 0), cv2.COLOR_RGB2GRAY) for f in rgb_frames])[:, None]
    np.testing.assert_array_equal(gray.frames, expected)
    with pytest.raises(DemoError, match="4 demonstrations requested but the demo has 3 episode"):
        DemoDataset(tmp_path / "rgb", k=2, num_demos=4)
    write_marked_demo(tmp_path / "gray", [3])
    with pytest.raises(DemoError, match="grayscale \\(mono8\\) but colors=3"):
        DemoDataset(tmp_path / "gray", k=2, colors=3)
    with pytest.raises(ConfigError, match="invalid k 0"):
        DemoDataset(tmp_path / "gray", k=0)


def test_time_misalignment_options(tmp_path):
    write_marked_demo(tmp_path / "d", [10, 7])
    t_of = lambda ds: [ds[i][-1, 0, 1] for i in range(len(ds))]  # noqa: E731  (newest frame's t per state)
    late = DemoDataset(tmp_path / "d", k=3, frame_offset=2)
    assert t_of(late) == list(range(2, 10)) + list(range(2, 7))
    assert late[0][:, 0, 1].tolist() == [2, 2, 2]
    early = DemoDataset(tmp_path / "d", k=3, frame_offset=-2)
    assert t_of(early)[:4] == [0, 0, 0, 1] and len(early) == 17 + 4
    fast = DemoDataset(tmp_path / "d", k=3, rate_mismatch=2.0)
    assert t_of(fast) == [0, 2, 4, 6, 8, 0, 2, 4, 6]
    assert fast[3][:, 0, 1].tolist() == [2, 4, 6]
    slow = DemoDataset(tmp_path / "d", k=2, rate_mismatch=0.5)
    assert t_of(slow)[:6] == [0, 0, 1, 1, 2, 2] and len(slow) == 2 * 17
    for ds in (late, early, fast, slow):
        assert all((ds[i][:, 0, 0] == ds[i][0, 0, 0]).all() for i in range(len(ds)))
    with pytest.raises(DemoError, match="none left after frame_offset=7"):
        DemoDataset(tmp_path / "d", k=3, frame_offset=7)
    with pytest.raises(ConfigError, match="invalid rate_mismatch 0"):
        DemoDataset(tmp_path / "d", k=3, rate_mismatch=0)


def test_dataset_on_a_recorded_demo(recorded):
    out, expected = recorded
    ds = DemoDataset(out, k=4)
    flat = np.concatenate(expected)
    assert len(ds) == len(flat)
    n0 = len(expected[0])
    np.testing.assert_array_equal(ds[0], np.repeat(flat[:1], 4, axis=0)[:, 0])
    last = [max(n0 - 4 + i, 0) for i in range(4)]  # the last stacked state of episode 0
    np.testing.assert_array_equal(ds[n0 - 1], flat[last, 0])
    np.testing.assert_array_equal(
        ds[n0], np.repeat(flat[n0 : n0 + 1], 4, axis=0)[:, 0]
    )  # episode 1 starts afresh


# ----------------------------------------------------------------------------------------------------------
# defaults
# ----------------------------------------------------------------------------------------------------------
def test_default_demos_are_made_once_from_the_shipped_expert(tmp_path, monkeypatch):
    monkeypatch.setenv("RM_CACHE_DIR", str(tmp_path / "cache"))
    path = default_demos(ENV)
    assert path.parent == tmp_path / "cache" / "demos" and path.name.startswith(f"{ENV}-c1-e8-s0-r")
    assert path.name.endswith(render_fingerprint(ENV)) and render_fingerprint(ENV) != render_fingerprint(
        "Reacher-v5"
    )  # another camera, another cache folder: demos made before a rendering change are not reused
    info = read_info(path)
    assert len(info.episodes) == 8 and info.source["expert"] == "shipped"
    assert min(e.true_return for e in info.episodes) > 900, "the shipped expert balances the pendulum"
    stamp = (path / "metadata.yaml").stat().st_mtime_ns
    assert default_demos(ENV) == path and (path / "metadata.yaml").stat().st_mtime_ns == stamp
    with pytest.raises(ConfigError, match="unknown environment 'Pong-v5'"):
        default_demos("Pong-v5")
