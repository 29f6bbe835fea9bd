"""``python -m rm_sim.demos import SRC [SRC ...] OUT``: bring your own demonstrations (bags or videos).

Sources:

- a rosbag2 folder (MCAP storage) or an ``.mcap`` file with a ``sensor_msgs/msg/Image`` or
  ``sensor_msgs/msg/CompressedImage`` topic (``--topic``, or the only image topic of the bag). Image encodings
  mono8, mono16 (scaled to 8 bits: ``>> 8``), rgb8, bgr8, rgba8, bgra8; CompressedImage JPEG or PNG. The frame
  rate is measured from the header stamps (the median interval; the log times when the stamps are all zero).
  A bag whose frames carry this project's step tags (``env=0 ep=E t=T ...``, e.g. ``ros2 bag record`` of a
  running simulator's frame topic) is split into its episodes (one per env and episode, republished frames
  once), any other bag is one episode;
- a video file OpenCV reads (mp4, avi, mkv, ...): one episode; its frame rate is the container's.

Every frame is converted to the agent's format: optional crop ``x y w h`` (source pixels), resize of the RGB (or
mono) image to 84x84 with ``cv2.INTER_AREA`` (pixel-area averaging: the alias-free choice for shrinking; when
enlarging OpenCV's INTER_AREA acts like nearest-neighbour), then grayscale with the renderer's BT.601 formula
(colors=1) or RGB (colors=3).

Frame rate: the demo must run at the environment's control rate 1/dt (the agent must match the expert's
velocity). A source at the control rate (within ``--rate-tolerance``) is kept as is; at an integer multiple n of
it, every n-th frame is kept; anything else is refused with the numbers and the fix (``--source-fps`` overrides
a wrong or missing rate in the file).

Everything is read and converted before anything is written, so bad input leaves no output at all.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CompressedImage, Image
from tqdm import tqdm

from rm_msgs_py import convert
from rm_msgs_py.config import check_choice, check_range
from rm_msgs_py.errors import ConfigError, MessageValidationError
from rm_sim.demos import bag_layout
from rm_sim.demos.errors import DemoError
from rm_sim.demos.storage import DemoInfo, DemoWriter, open_mcap, resolve_mcap
from rm_sim.specs import check_env_id, get_spec

to_agent_frame = convert.to_agent_frame
"""The pixel conversion (crop, INTER_AREA to 84x84, BT.601 luma / RGB): one function, shared with the policy's
deploy mode (rm_policy.deploy), which converts camera frames exactly as demonstrations are imported."""

FRAME_SIZE = convert.AGENT_FRAME_SIZE
INTERPOLATION = "cv2.INTER_AREA"
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v", ".mpg", ".mpeg", ".ogv", ".gif")


@dataclass
class ImportConfig:
    """Import demonstrations from ROS 2 bags (Image/CompressedImage topic) or video files into the demo format."""

    sources: tuple[str, ...] = ()
    """Input bags (rosbag2 folder or .mcap) and/or video files; each gives one episode (a bag with this
    project's step tags gives its episodes). Positional on the command line: import SRC [SRC ...] OUT."""
    out: str = ""
    """Output demo folder (positional: the last argument); must not exist unless --overwrite."""
    env: str = ""
    """Environment the demonstrations are for (its control rate 1/dt is the target frame rate), e.g. Hopper-v5."""
    topic: str = ""
    """Image topic of a bag (sensor_msgs/Image or CompressedImage); empty = the bag's only image topic."""
    colors: int = 1
    """Channels per frame of the demo: 1 = grayscale (BT.601 luma, as the renderer), 3 = RGB."""
    crop: tuple[int, ...] = ()
    """Crop 'x y w h' in source pixels, applied before resizing to 84x84; empty = the whole frame."""
    source_fps: float = 0.0
    """Frame rate of the sources in Hz, overriding what the files say; 0 = from the files."""
    rate_tolerance: float = 0.01
    """Relative tolerance when matching the source rate to the control rate (or an integer multiple of it)."""
    overwrite: bool = False
    """Replace the output folder if it exists (atomically)."""
    progress: bool = True
    """Show a progress bar on stderr."""

    def __post_init__(self) -> None:

        if not self.sources:
            raise ConfigError(
                "invalid sources (): expected at least one bag or video: import SRC [SRC ...] OUT"
            )
        if not self.out:
            raise ConfigError("invalid out '': expected the output demo folder: import SRC [SRC ...] OUT")
        if not self.env:
            raise ConfigError(
                "invalid env '': expected the environment the demonstrations are for (its control rate is the "
                "target frame rate), e.g. --env Hopper-v5"
            )
        check_env_id(self.env)
        check_choice("colors", self.colors, (1, 3))
        if self.crop and (len(self.crop) != 4 or min(self.crop[:2]) < 0 or min(self.crop[2:]) < 1):
            raise ConfigError(
                f"invalid crop {self.crop!r}: expected 4 integers 'x y w h' with x, y >= 0 and w, h >= 1"
            )
        check_range("source_fps", self.source_fps, 0.0)
        check_range("rate_tolerance", self.rate_tolerance, 0.0, 0.5)


@dataclass
class SourceEpisodes:
    """What one source gave: raw episodes of converted frames, their status, and the measured frame rate."""

    path: Path
    kind: str
    fps: float
    episodes: list[tuple[np.ndarray, str]]
    """(frames (n, C, 84, 84) uint8 at the source rate, end status) per episode."""
    details: dict[str, Any]


# ----------------------------------------------------------------------------------------------------------
# bags
# ----------------------------------------------------------------------------------------------------------
def _bag_image_channel(path: Path, summary: Any, topic: str) -> Any:
    channels = summary.channels.values()
    schemas = summary.schemas
    typed = {
        c.topic: bag_layout.normalize_type(schemas[c.schema_id].name) if c.schema_id in schemas else "?"
        for c in channels
    }
    images = [c for c in channels if typed[c.topic] in IMAGE_TYPES]
    listing = ", ".join(f"{t} ({ty})" for t, ty in sorted(typed.items())) or "none"
    if topic:
        chosen = [c for c in channels if c.topic == topic]
        if not chosen:
            raise DemoError(f"{path}: the bag has no topic {topic!r}: its topics are {listing}")
        if typed[topic] not in IMAGE_TYPES:
            raise DemoError(
                f"{path}: topic {topic} is a {typed[topic]}: expected sensor_msgs/msg/Image or CompressedImage"
            )
        return chosen[0]
    if not images:
        raise DemoError(
            f"{path}: the bag has no image topic (sensor_msgs/msg/Image or CompressedImage): its topics are "
            f"{listing}; record the camera's image topic"
        )
    if len(images) > 1:
        names = ", ".join(sorted(c.topic for c in images))
        raise DemoError(f"{path}: the bag has several image topics ({names}): choose one with --topic")
    return images[0]


def split_by_tags(path: Path, tags: list[str]) -> list[tuple[np.ndarray, str]] | None:
    """Episodes (frame indices in order, end status) from this project's step tags; None if not tagged.

    Frames are grouped by (env, ep) in order of first appearance, so a bag recorded from a simulator with
    several environments gives one episode per environment episode; a frame published again (same env, ep, t:
    the simulator's action timeout) is kept once. A gap in ``t`` means frames were dropped: DemoError.
    """
    try:
        parsed = [convert.parse_frame_tag(t) for t in tags]
    except MessageValidationError:
        return None
    groups: dict[tuple[int, int], list[int]] = {}
    seen: set[tuple[int, int, int]] = set()
    for i, tag in enumerate(parsed):
        if tag.key in seen:
            continue
        seen.add(tag.key)
        groups.setdefault((tag.env, tag.ep), []).append(i)
    out = []
    for (env, ep), idx in groups.items():
        ts = [parsed[i].t for i in idx]
        if ts != list(range(ts[0], ts[0] + len(ts))):
            gap = next(j for j in range(1, len(ts)) if ts[j] != ts[j - 1] + 1)
            raise DemoError(
                f"{path}: episode env={env} ep={ep} misses frames (t jumps from {ts[gap - 1]} to {ts[gap]}): "
                "expected every step's frame; the recording dropped messages (record with reliable QoS)"
            )
        last = parsed[idx[-1]].status
        out.append((np.asarray(idx, dtype=np.int64), last if last != "running" else "truncated"))
    return out


def read_bag(path: Path, cfg: ImportConfig) -> SourceEpisodes:
    """Read, check and convert the image topic of a bag (see the module docstring)."""
    mcap_path = resolve_mcap(path)
    with open_mcap(mcap_path) as reader:
        summary = reader.get_summary()
        channel = _bag_image_channel(mcap_path, summary, cfg.topic)
        kind = bag_layout.normalize_type(summary.schemas[channel.schema_id].name)
        if channel.message_encoding != "cdr":
            raise DemoError(
                f"{mcap_path}: topic {channel.topic} is {channel.message_encoding!r}: expected 'cdr' (ROS 2)"
            )
        count = summary.statistics.channel_message_counts.get(channel.id, 0) if summary.statistics else None
        if count == 0:
            raise DemoError(
                f"{mcap_path}: image topic {channel.topic} has no messages: expected at least one frame"
            )
        msg_type = Image if kind.endswith("/Image") else CompressedImage
        frames, stamps, log_times, tags, first_shape = [], [], [], [], None
        bar = tqdm(
            total=count,
            unit="frame",
            desc=f"import {mcap_path.name}",
            disable=not cfg.progress,
            file=sys.stderr,
        )
        n = 0
        try:
            with bar:
                for _schema, _chan, message in reader.iter_messages(topics=[channel.topic]):
                    msg = deserialize_message(message.data, msg_type)
                    pixels, encoding = convert.camera_pixels(msg)
                    if first_shape is None:
                        first_shape = pixels.shape
                    elif pixels.shape != first_shape:
                        raise DemoError(
                            f"{mcap_path}: frames of inconsistent size on {channel.topic}: frame {n} is "
                            f"{pixels.shape[1]}x{pixels.shape[0]}x{pixels.shape[2]} ({encoding}) but frame 0 is "
                            f"{first_shape[1]}x{first_shape[0]}x{first_shape[2]}: expected one camera at one "
                            "resolution; record the frames of one camera"
                        )
                    frames.append(to_agent_frame(pixels, encoding, cfg.colors, cfg.crop))
                    stamps.append(convert.time_to_ns(msg.header.stamp))
                    log_times.append(message.log_time)
                    tags.append(msg.header.frame_id)
                    n += 1
                    bar.update(1)
        except DemoError:
            raise
        except MessageValidationError as exc:
            raise DemoError(f"{mcap_path}: frame {n} on {channel.topic} cannot be used: {exc}") from None
        except ValueError as exc:
            if "crop" in str(exc):
                raise DemoError(f"{mcap_path}: {exc}: choose a crop inside the frame") from None
            raise DemoError(f"{mcap_path} is corrupted at frame {n} ({exc}); re-record it") from None
        except Exception as exc:  # noqa: BLE001  (zstd, CRC, CDR errors: damaged bytes)
            raise DemoError(
                f"{mcap_path} is corrupted at frame {n} ({type(exc).__name__}: {exc}); re-record it"
            ) from None
    if not frames:
        raise DemoError(
            f"{mcap_path}: image topic {channel.topic} has no messages: expected at least one frame"
        )
    times = np.asarray(stamps if any(stamps) else log_times, dtype=np.int64)
    split = split_by_tags(mcap_path, tags) or [(np.arange(len(frames)), "truncated")]
    fps = cfg.source_fps or _measured_fps(mcap_path, times, split)
    stack = np.stack(frames)
    return SourceEpisodes(
        path=mcap_path,
        kind="bag",
        fps=fps,
        episodes=[(stack[idx], status) for idx, status in split],
        details={
            "topic": channel.topic,
            "type": kind,
            "source_shape": list(first_shape),
            "frames": len(frames),
        },
    )


def _measured_fps(path: Path, times: np.ndarray, split: list[tuple[np.ndarray, str]]) -> float:
    diffs = np.concatenate([np.diff(times[idx]) for idx, _ in split])
    diffs = diffs[diffs > 0]
    if diffs.size == 0:
        raise DemoError(
            f"{path}: the frame rate cannot be measured (fewer than 2 frames with increasing timestamps): pass "
            "--source-fps HZ"
        )
    return 1e9 / float(np.median(diffs))


# ----------------------------------------------------------------------------------------------------------
# videos
# ----------------------------------------------------------------------------------------------------------
def read_video(path: Path, cfg: ImportConfig) -> SourceEpisodes:
    """Decode, check and convert every frame of a video file (OpenCV)."""
    import cv2

    if not path.exists():
        raise DemoError(f"{path} does not exist: expected a bag folder, an .mcap file or a video file")
    if path.stat().st_size == 0:
        raise DemoError(f"{path} is empty (0 bytes): expected a video file OpenCV can read (mp4, avi, ...)")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise DemoError(
                f"{path} cannot be opened as a video by OpenCV (not a video, truncated/corrupted, or an unsupported "
                "codec): expected mp4, avi, mkv, ...; re-encode it, e.g. `ffmpeg -i IN -c:v libx264 OUT.mp4`"
            )
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        listed = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        frames, first_shape = [], None
        bar = tqdm(
            total=listed or None,
            unit="frame",
            desc=f"import {path.name}",
            disable=not cfg.progress,
            file=sys.stderr,
        )
        with bar:
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                if first_shape is None:
                    first_shape = bgr.shape
                elif bgr.shape != first_shape:
                    raise DemoError(
                        f"{path}: frames of inconsistent size: frame {len(frames)} is {bgr.shape[1]}x{bgr.shape[0]} "
                        f"but frame 0 is {first_shape[1]}x{first_shape[0]}: expected a constant resolution"
                    )
                pixels = bgr if bgr.ndim == 3 else bgr[:, :, None]
                encoding = "bgr8" if pixels.shape[2] == 3 else "mono8"
                try:
                    frames.append(to_agent_frame(pixels, encoding, cfg.colors, cfg.crop))
                except ValueError as exc:
                    raise DemoError(f"{path}: {exc}: choose a crop inside the frame") from None
                bar.update(1)
    finally:
        cap.release()
    if not frames:
        raise DemoError(
            f"{path}: the video has 0 decodable frames: expected at least one; the file is empty, truncated or "
            "corrupted: re-encode or re-record it"
        )
    missing = listed - len(frames)
    if listed and missing > max(2, 0.01 * listed):
        raise DemoError(
            f"{path} is truncated or corrupted: only {len(frames)} of the {listed} frames its container lists could be "
            "decoded: re-encode or re-record it"
        )
    if cfg.source_fps:
        fps = cfg.source_fps
    elif not (fps > 0 and math.isfinite(fps)):
        raise DemoError(f"{path}: the video does not state its frame rate: pass --source-fps HZ")
    h, w = first_shape[:2]
    return SourceEpisodes(
        path=path,
        kind="video",
        fps=fps,
        episodes=[(np.stack(frames), "truncated")],
        details={
            "source_shape": [h, w, first_shape[2] if len(first_shape) == 3 else 1],
            "frames": len(frames),
        },
    )


# ----------------------------------------------------------------------------------------------------------
# frame rate
# ----------------------------------------------------------------------------------------------------------
def rate_step(path: Path, source_fps: float, control_hz: float, env_id: str, tolerance: float) -> int:
    """Keep every n-th source frame: 1 at the control rate, n at n times it; DemoError otherwise."""
    ratio = source_fps / control_hz
    n = max(1, round(ratio))
    if abs(ratio - n) <= tolerance * n:
        return n
    if ratio < 1:
        why = (
            f"the source is slower than the control rate (ratio {ratio:.3f}): frames would have to be invented; "
            f"record at >= {control_hz:g} Hz"
        )
    else:
        why = f"the ratio {ratio:.3f} is not an integer: record at {control_hz:g} Hz or an integer multiple of it"
    raise DemoError(
        f"{path}: frame rate {source_fps:g} Hz cannot be matched to the control rate {control_hz:g} Hz of {env_id} "
        f"(dt = {1 / control_hz:g} s): {why}, or pass --source-fps if the file's rate is wrong"
    )


# ----------------------------------------------------------------------------------------------------------
# the command
# ----------------------------------------------------------------------------------------------------------
def is_bag(path: Path) -> bool:
    """A rosbag2 folder or an MCAP file (anything else is tried as a video)."""
    return path.is_dir() or path.suffix.lower() == ".mcap"


def read_source(path: Path, cfg: ImportConfig) -> SourceEpisodes:
    if not path.exists():
        raise DemoError(
            f"{path} does not exist: expected a rosbag2 folder, an .mcap file or a video file (mp4, avi, ...)"
        )
    return read_bag(path, cfg) if is_bag(path) else read_video(path, cfg)


def import_demos(cfg: ImportConfig) -> DemoInfo:
    """Read and convert every source, match the frame rate, then write the demo folder ``cfg.out``."""

    spec = get_spec(cfg.env)
    control_hz = 1.0 / spec.dt
    out = Path(cfg.out)
    if out.exists() and not cfg.overwrite:  # fail before the (possibly long) conversion
        raise DemoError(
            f"{out.absolute()} already exists: choose another output or pass --overwrite to replace it"
        )
    episodes, described = [], []
    for src in cfg.sources:
        got = read_source(Path(src), cfg)
        step = rate_step(got.path, got.fps, control_hz, cfg.env, cfg.rate_tolerance)
        for frames, status in got.episodes:
            episodes.append((frames[::step], status))
        described.append(
            {"path": str(got.path), "kind": got.kind, "fps": got.fps, "keep_every": step, **got.details}
        )
    render = {
        "imported": True,
        "interpolation": INTERPOLATION,
        "crop_xywh": list(cfg.crop) or None,
        "size": FRAME_SIZE,
        "colors": cfg.colors,
        "grayscale": "ITU-R BT.601 luma, cv2.COLOR_RGB2GRAY" if cfg.colors == 1 else None,
    }
    with DemoWriter(
        out,
        env_id=cfg.env,
        colors=cfg.colors,
        size=FRAME_SIZE,
        dt=spec.dt,
        render=render,
        source={"kind": "import", "sources": described},
        overwrite=cfg.overwrite,
    ) as writer:
        for frames, status in episodes:
            writer.begin_episode()
            for t, frame in enumerate(frames):
                writer.add_frame(frame, status if t == len(frames) - 1 else "running")
            writer.end_episode(None)
    return writer.info
