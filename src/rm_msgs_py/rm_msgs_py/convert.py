"""Every conversion between numpy/torch values and ROS 2 messages, with its validation.

Only standard types from common_interfaces are used, so ``ros2 topic echo`` on any ROS 2 Jazzy machine shows
every stream. Pixel and weight bytes are never touched element by element in Python: they are assigned as
``bytes`` (rclpy turns them into an ``array.array('B')`` in C) and read back with ``np.frombuffer``.

Malformed input raises :class:`~rm_msgs_py.errors.MessageValidationError` whose text says what was wrong and
what was expected; the receiving node logs it and keeps running.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import MultiArrayDimension, UInt8MultiArray, UInt32MultiArray

from rm_msgs_py.errors import MessageValidationError


def _cv2() -> Any:
    """OpenCV, imported on first use (most users of this module convert no camera image)."""
    import cv2

    return cv2


def _torch_weights() -> tuple[Any, Any, type[Exception]]:
    """``(torch, safetensors.torch, SafetensorError)``, imported on first use: the simulator has no torch."""
    import torch
    from safetensors import SafetensorError
    from safetensors import torch as st

    return torch, st, SafetensorError


# ----------------------------------------------------------------------------------------------------------
# time
# ----------------------------------------------------------------------------------------------------------
NS_PER_S = 1_000_000_000


def ns_to_time(ns: int) -> Time:
    """Nanoseconds -> builtin_interfaces/Time."""
    ns = int(ns)
    if ns < 0:
        raise MessageValidationError(f"stamp {ns} ns is negative: expected simulation time >= 0")
    return Time(sec=ns // NS_PER_S, nanosec=ns % NS_PER_S)


def time_to_ns(t: Time) -> int:
    """builtin_interfaces/Time -> nanoseconds."""
    return int(t.sec) * NS_PER_S + int(t.nanosec)


def clock_msg(ns: int) -> Clock:
    """rosgraph_msgs/Clock at ``ns`` nanoseconds of simulation time."""
    return Clock(clock=ns_to_time(ns))


# ----------------------------------------------------------------------------------------------------------
# step tags: header.frame_id of frames and actions, ``key=value`` pairs readable in ``ros2 topic echo``
# ----------------------------------------------------------------------------------------------------------
FRAME_STATUSES = ("running", "terminated", "truncated")


@dataclass(frozen=True, slots=True)
class FrameTag:
    """Identity of one frame: env index, episode index, step within the episode, and episode status.

    ``t == 0`` is the first frame of an episode; ``status`` is ``terminated`` (absorbing: no bootstrap) or
    ``truncated`` (time limit: bootstrap) on the last frame, which takes no action; else ``running``.
    ``reward`` is the true reward of the transition into this frame: set only on the monitoring ``state``
    stream, never on frames (the imitation learner must not see it).
    """

    env: int
    ep: int
    t: int
    status: str = "running"
    reward: float | None = None

    @property
    def done(self) -> bool:
        """True on the last frame of an episode (no action is expected for it)."""
        return self.status != "running"

    @property
    def key(self) -> tuple[int, int, int]:
        """(env, ep, t): what an action must echo to be accepted for this frame."""
        return (self.env, self.ep, self.t)

    def encode(self) -> str:
        text = f"env={self.env} ep={self.ep} t={self.t} status={self.status}"
        if self.reward is not None:
            text += f" reward={self.reward!r}"
        return text


@dataclass(frozen=True, slots=True)
class ActionTag:
    """Identity of one action: the frame it answers (env, ep, t), the policy version, and log pi(a|s)."""

    env: int
    ep: int
    t: int
    version: int
    log_prob: float

    @property
    def key(self) -> tuple[int, int, int]:
        return (self.env, self.ep, self.t)

    def encode(self) -> str:
        return f"env={self.env} ep={self.ep} t={self.t} v={self.version} logp={self.log_prob!r}"


def _parse_pairs(text: str, what: str, required: Sequence[str]) -> dict[str, str]:
    pairs: dict[str, str] = {}
    for token in text.split():
        key, sep, value = token.partition("=")
        if not sep or not key or not value:
            raise MessageValidationError(
                f"{what} tag {text!r}: token {token!r} is not key=value; expected e.g. "
                f"'env=0 ep=3 t=17 status=running'"
            )
        pairs[key] = value
    missing = [k for k in required if k not in pairs]
    if missing:
        raise MessageValidationError(
            f"{what} tag {text!r}: missing {', '.join(missing)}; expected keys {required}"
        )
    return pairs


def _int_field(pairs: Mapping[str, str], key: str, text: str, what: str) -> int:
    try:
        value = int(pairs[key])
    except ValueError:
        raise MessageValidationError(f"{what} tag {text!r}: {key}={pairs[key]!r} is not an integer") from None
    if value < 0:
        raise MessageValidationError(f"{what} tag {text!r}: {key}={value} is negative; expected >= 0")
    return value


def _float_field(pairs: Mapping[str, str], key: str, text: str, what: str) -> float:
    try:
        value = float(pairs[key])
    except ValueError:
        raise MessageValidationError(f"{what} tag {text!r}: {key}={pairs[key]!r} is not a number") from None
    if math.isnan(value):
        raise MessageValidationError(f"{what} tag {text!r}: {key} is NaN; expected a finite number")
    return value


def parse_frame_tag(text: str) -> FrameTag:
    """Parse ``env=0 ep=12 t=57 status=running [reward=...]``."""
    pairs = _parse_pairs(text, "frame", ("env", "ep", "t", "status"))
    status = pairs["status"]
    if status not in FRAME_STATUSES:
        raise MessageValidationError(
            f"frame tag {text!r}: status {status!r}; expected one of {FRAME_STATUSES}"
        )
    reward = _float_field(pairs, "reward", text, "frame") if "reward" in pairs else None
    return FrameTag(
        env=_int_field(pairs, "env", text, "frame"),
        ep=_int_field(pairs, "ep", text, "frame"),
        t=_int_field(pairs, "t", text, "frame"),
        status=status,
        reward=reward,
    )


def parse_action_tag(text: str) -> ActionTag:
    """Parse ``env=0 ep=12 t=57 v=3 logp=-2.34``."""
    pairs = _parse_pairs(text, "action", ("env", "ep", "t", "v", "logp"))
    return ActionTag(
        env=_int_field(pairs, "env", text, "action"),
        ep=_int_field(pairs, "ep", text, "action"),
        t=_int_field(pairs, "t", text, "action"),
        version=_int_field(pairs, "v", text, "action"),
        log_prob=_float_field(pairs, "logp", text, "action"),
    )


# ----------------------------------------------------------------------------------------------------------
# frames <-> sensor_msgs/Image
# ----------------------------------------------------------------------------------------------------------
ENCODING_BY_COLORS = {1: "mono8", 3: "rgb8"}
CHANNELS_BY_ENCODING = {"mono8": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono16": 1}
BYTES_PER_CHANNEL = {"mono8": 1, "rgb8": 1, "bgr8": 1, "rgba8": 1, "bgra8": 1, "mono16": 2}


def frame_to_image(frame: np.ndarray, stamp_ns: int, frame_id: str) -> Image:
    """A frame ``(C, H, W)`` uint8 (C = 1 grayscale, 3 RGB) -> sensor_msgs/Image (mono8 or rgb8, HWC layout)."""
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3:
        raise MessageValidationError(
            f"frame of type {type(frame).__name__} {getattr(frame, 'dtype', '')} {getattr(frame, 'shape', '')}: "
            "expected a uint8 array of shape (C, H, W) with C in (1, 3)"
        )
    c, h, w = frame.shape
    if c not in ENCODING_BY_COLORS:
        raise MessageValidationError(f"frame with {c} channels: expected 1 (mono8) or 3 (rgb8)")
    hwc = frame[0] if c == 1 else np.transpose(frame, (1, 2, 0))
    msg = Image()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = frame_id
    msg.height, msg.width = h, w
    msg.encoding = ENCODING_BY_COLORS[c]
    msg.is_bigendian = 0
    msg.step = w * c
    msg.data = np.ascontiguousarray(hwc).tobytes()
    return msg


def image_to_array(msg: Image) -> np.ndarray:
    """Any supported sensor_msgs/Image -> its pixels as ``(H, W, channels)`` (uint8, or uint16 for mono16).

    Supported encodings: mono8, mono16, rgb8, bgr8, rgba8, bgra8. Row padding (``step > width*bpp``) is
    honoured. Raises MessageValidationError on an unknown encoding or inconsistent sizes.
    """
    enc = msg.encoding
    if enc not in CHANNELS_BY_ENCODING:
        generic = re.fullmatch(r"\d+[USF]C\d", enc) is not None  # 16UC1 (depth), 32FC1, ...
        raise MessageValidationError(
            f"image encoding {enc!r} is not supported: expected one of {', '.join(CHANNELS_BY_ENCODING)}"
            + (
                ": a depth or generic matrix image is not a camera frame; use the camera's colour or mono topic"
                if generic
                else ""
            )
        )
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    ch, bpc = CHANNELS_BY_ENCODING[enc], BYTES_PER_CHANNEL[enc]
    row = w * ch * bpc
    if h == 0 or w == 0:
        raise MessageValidationError(f"image is empty ({h}x{w}): expected a positive height and width")
    if step < row:
        raise MessageValidationError(f"image step {step} < width*channels*bytes = {row} ({enc}, width {w})")
    n = len(msg.data)
    if n != step * h:
        raise MessageValidationError(
            f"image data has {n} bytes: expected step*height = {step}*{h} = {step * h} ({enc}, {h}x{w})"
        )
    buf = np.frombuffer(msg.data, dtype=np.uint8).reshape(h, step)[:, :row]
    if bpc == 2:
        dtype = np.dtype(">u2" if msg.is_bigendian else "<u2")
        return np.ascontiguousarray(buf).view(dtype).astype(np.uint16).reshape(h, w, 1)
    return buf.reshape(h, w, ch)


def to_agent_pixels(pixels: np.ndarray, encoding: str, colors: int) -> np.ndarray:
    """Pixels of ``encoding`` as ``(H, W, ch)`` -> ``(H, W, colors)`` uint8 in the agent's colour space.

    mono16 is scaled to 8 bits by its maximum value range (>> 8). Grayscale uses OpenCV's ITU-R BT.601 luma
    (the same formula as the simulator's renderer). RGB is kept in RGB channel order.
    """
    cv2 = _cv2()
    if colors not in ENCODING_BY_COLORS:
        raise MessageValidationError(f"colors={colors}: expected 1 (grayscale) or 3 (RGB)")
    if encoding == "mono16":
        pixels = (pixels >> 8).astype(np.uint8)
        encoding = "mono8"
    if encoding == "mono8":
        gray = pixels.reshape(pixels.shape[0], pixels.shape[1])
        return gray[:, :, None] if colors == 1 else np.repeat(gray[:, :, None], 3, axis=2)
    code_rgb = {
        "rgb8": None,
        "bgr8": cv2.COLOR_BGR2RGB,
        "rgba8": cv2.COLOR_RGBA2RGB,
        "bgra8": cv2.COLOR_BGRA2RGB,
    }
    if encoding not in code_rgb:
        raise MessageValidationError(
            f"encoding {encoding!r}: expected one of {', '.join(CHANNELS_BY_ENCODING)}"
        )
    rgb = (
        pixels
        if code_rgb[encoding] is None
        else cv2.cvtColor(np.ascontiguousarray(pixels), code_rgb[encoding])
    )
    if colors == 3:
        return np.ascontiguousarray(rgb)
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)[:, :, None]


def image_to_frame(msg: Image, *, colors: int | None = None, size: int | None = None) -> np.ndarray:
    """sensor_msgs/Image (mono8/rgb8, as the simulator publishes) -> frame ``(C, H, W)`` uint8 (a copy).

    ``colors`` and ``size`` (H = W), when given, are checked: a frame of the wrong format is rejected rather than
    silently converted, because the policy's network was built for one input shape.
    """
    if msg.encoding not in ("mono8", "rgb8"):
        raise MessageValidationError(
            f"frame encoding {msg.encoding!r}: expected 'mono8' (grayscale) or 'rgb8' (RGB)"
            + (f" for colors={colors}" if colors else "")
        )
    hwc = image_to_array(msg)
    c = hwc.shape[2]
    if colors is not None and c != colors:
        raise MessageValidationError(
            f"frame encoding {msg.encoding!r} has {c} channel(s): expected {ENCODING_BY_COLORS.get(colors)} "
            f"(colors={colors})"
        )
    if size is not None and hwc.shape[:2] != (size, size):
        raise MessageValidationError(f"frame is {hwc.shape[0]}x{hwc.shape[1]}: expected {size}x{size}")
    return np.ascontiguousarray(np.transpose(hwc, (2, 0, 1)))


AGENT_FRAME_SIZE = 84
"""Height and width of an agent frame."""


def to_agent_frame(
    pixels: np.ndarray, encoding: str, colors: int, crop: tuple[int, ...] = (), size: int = AGENT_FRAME_SIZE
) -> np.ndarray:
    """Source pixels ``(H, W, ch)`` of ``encoding`` -> an agent frame ``(colors, size, size)`` uint8.

    Crop (x, y, w, h), then resize to size x size with cv2.INTER_AREA in RGB (or mono), then grayscale/RGB.
    The one conversion of foreign camera frames: demonstrations imported from bags and videos
    (rm_sim.demos.importer) and the frames a deployed policy acts on (rm_policy.deploy). Raises ValueError when
    the crop does not fit in the frame.
    """
    cv2 = _cv2()
    h, w = pixels.shape[:2]
    if crop:
        x, y, cw, ch = crop
        if x + cw > w or y + ch > h:
            raise ValueError(f"crop x={x} y={y} w={cw} h={ch} does not fit in a {w}x{h} frame")
        pixels = pixels[y : y + ch, x : x + cw]
    mono = encoding in ("mono8", "mono16")
    base = to_agent_pixels(np.ascontiguousarray(pixels), encoding, 1 if mono else 3)
    if base.shape[:2] != (size, size):
        base = cv2.resize(base, (size, size), interpolation=cv2.INTER_AREA)
        base = base.reshape(size, size, 1 if mono else 3)
    out = to_agent_pixels(base, "mono8" if mono else "rgb8", colors)
    return np.ascontiguousarray(np.transpose(out, (2, 0, 1)))


def camera_pixels(msg: Any) -> tuple[np.ndarray, str]:
    """A camera message, sensor_msgs/Image or sensor_msgs/CompressedImage -> (pixels ``(H, W, ch)``, their
    encoding), ready for :func:`to_agent_frame`. Raises MessageValidationError on a malformed or unsupported one."""
    if hasattr(msg, "encoding"):
        return image_to_array(msg), msg.encoding
    return compressed_image_to_array(msg)


# ----------------------------------------------------------------------------------------------------------
# actions and proprioceptive state <-> sensor_msgs/JointState
# ----------------------------------------------------------------------------------------------------------
def _finite_vector(values: Any, what: str, expected_len: int | None = None) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if expected_len is not None and arr.size != expected_len:
        raise MessageValidationError(f"{what} has {arr.size} values: expected {expected_len}")
    if not np.all(np.isfinite(arr)):
        raise MessageValidationError(f"{what} contains NaN or inf ({arr.tolist()}): expected finite values")
    return arr


def action_to_msg(action: np.ndarray, tag: ActionTag, stamp_ns: int, names: Sequence[str]) -> JointState:
    """An action (A,) -> sensor_msgs/JointState: ``name`` = actuator names, ``effort`` = commanded action."""
    arr = _finite_vector(action, "action", len(names))
    msg = JointState()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = tag.encode()
    msg.name = list(names)
    msg.effort = arr.tolist()
    return msg


def msg_to_action(msg: JointState, action_dim: int) -> tuple[ActionTag, np.ndarray]:
    """sensor_msgs/JointState from the policy -> (tag, action float64 (A,)); validates size and finiteness."""
    if len(msg.effort) == 0:
        raise MessageValidationError(
            f"action message has an empty effort array: expected {action_dim} values"
        )
    tag = parse_action_tag(msg.header.frame_id)
    action = _finite_vector(msg.effort, "action effort", action_dim)
    if msg.name and len(msg.name) != action_dim:
        raise MessageValidationError(f"action message names {len(msg.name)} joints: expected {action_dim}")
    return tag, action


def state_to_msg(
    qpos: np.ndarray,
    qvel: np.ndarray,
    applied: np.ndarray | None,
    tag: FrameTag,
    stamp_ns: int,
    names: Sequence[str],
) -> JointState:
    """Proprioceptive state -> sensor_msgs/JointState (position = qpos, velocity = qvel, effort = applied action).

    ``names`` names the qpos entries (MuJoCo joint names; free/ball joints expand to name:0, name:1, ...). The
    effort array holds the clipped action applied to reach this state (empty at t = 0).
    """
    msg = JointState()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = tag.encode()
    msg.name = list(names)
    msg.position = np.asarray(qpos, dtype=np.float64).tolist()
    msg.velocity = np.asarray(qvel, dtype=np.float64).tolist()
    msg.effort = [] if applied is None else np.asarray(applied, dtype=np.float64).tolist()
    return msg


def msg_to_state(msg: JointState) -> tuple[FrameTag, np.ndarray, np.ndarray, np.ndarray]:
    """sensor_msgs/JointState from the simulator -> (tag, qpos, qvel, applied action)."""
    tag = parse_frame_tag(msg.header.frame_id)
    return (
        tag,
        np.asarray(msg.position, dtype=np.float64),
        np.asarray(msg.velocity, dtype=np.float64),
        np.asarray(msg.effort, dtype=np.float64),
    )


# ----------------------------------------------------------------------------------------------------------
# policy weights <-> std_msgs/UInt8MultiArray (safetensors bytes; never pickle)
# ----------------------------------------------------------------------------------------------------------
WEIGHTS_LABEL_PREFIX = "safetensors"


def weights_to_msg(
    state_dict: Mapping[str, Any], version: int, metadata: Mapping[str, str] | None = None
) -> UInt8MultiArray:
    """A torch state dict -> std_msgs/UInt8MultiArray of safetensors bytes; ``layout.dim[0].label`` holds
    ``safetensors v=<version>`` so ``ros2 topic echo --no-arr`` shows the version without the bytes."""
    torch, st, _ = _torch_weights()
    tensors = {
        k: v.detach().to("cpu").contiguous() for k, v in state_dict.items() if isinstance(v, torch.Tensor)
    }
    meta = {"version": str(int(version)), **(metadata or {})}
    blob = st.save(tensors, metadata=meta)
    msg = UInt8MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label=f"{WEIGHTS_LABEL_PREFIX} v={int(version)}", size=len(blob), stride=1)
    ]
    msg.data = blob
    return msg


def _versioned_label(msg: Any, what: str, prefix: str, maker: str) -> tuple[str, int]:
    """``layout.dim[0].label`` of a ``<prefix> v=<version>`` multi-array message and its integer version."""
    if not msg.layout.dim or not msg.layout.dim[0].label.startswith(prefix + " v="):
        raise MessageValidationError(
            f"{what} message has no '{prefix} v=<version>' label in layout.dim[0]: expected a message made by "
            f"rm_msgs_py.convert.{maker}"
        )
    label = msg.layout.dim[0].label
    try:
        return label, int(label.split("v=", 1)[1])
    except ValueError:
        raise MessageValidationError(
            f"{what} label {label!r}: version is not an integer; expected '{prefix} v=<version>'"
        ) from None


def msg_to_weights(msg: UInt8MultiArray) -> tuple[int, dict[str, Any], dict[str, str]]:
    """std_msgs/UInt8MultiArray -> (version, state dict of CPU tensors, metadata). Safe: safetensors only."""
    _, st, SafetensorError = _torch_weights()  # noqa: N806 - an exception class
    label, version = _versioned_label(msg, "weights", WEIGHTS_LABEL_PREFIX, "weights_to_msg")
    if version < 0:
        raise MessageValidationError(f"weights label {label!r}: version {version} is negative; expected >= 0")
    data = bytes(msg.data)
    if len(data) == 0:
        raise MessageValidationError(f"weights message v={version} is empty: expected safetensors bytes")
    try:
        tensors = st.load(data)
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise MessageValidationError(
            f"weights message v={version} is not valid safetensors data: {exc}"
        ) from None
    header_len = int.from_bytes(data[:8], "little")  # safetensors: u64 header length, then a JSON header
    metadata = dict(json.loads(data[8 : 8 + header_len]).get("__metadata__") or {})
    if metadata.get("version", str(version)) != str(version):
        raise MessageValidationError(
            f"weights label {label!r} says v={version} but the safetensors metadata says "
            f"version={metadata['version']!r}: expected one version, as weights_to_msg writes it"
        )
    return version, tensors, metadata


GRANT_LABEL_PREFIX = "grant"


def grant_to_msg(version: int, missing: Sequence[int]) -> UInt32MultiArray:
    """A top-up of the policy's step quota -> std_msgs/UInt32MultiArray: ``layout.dim[0].label`` =
    ``grant v=<version>``, ``data[e]`` = transitions of that version environment ``e`` still lacks."""
    values = [int(m) for m in missing]
    if any(m < 0 for m in values):
        raise ValueError(f"grant v={version}: missing counts must be >= 0, got {values}")
    msg = UInt32MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label=f"{GRANT_LABEL_PREFIX} v={int(version)}", size=len(values), stride=1)
    ]
    msg.data = values
    return msg


def msg_to_grant(msg: UInt32MultiArray, num_envs: int) -> tuple[int, list[int]]:
    """std_msgs/UInt32MultiArray -> (version, transitions still missing per environment), validated."""
    label, version = _versioned_label(msg, "grant", GRANT_LABEL_PREFIX, "grant_to_msg")
    missing = [int(m) for m in msg.data]
    if len(missing) != num_envs:
        raise MessageValidationError(
            f"grant v={version} has {len(missing)} counts: expected one per environment ({num_envs}); the learner "
            "and the policy must be configured with the same number of environments"
        )
    return version, missing


# ----------------------------------------------------------------------------------------------------------
# key/value statistics <-> diagnostic_msgs/DiagnosticArray (episode statistics, learner metrics)
# ----------------------------------------------------------------------------------------------------------
def stats_to_diagnostic(
    name: str, values: Mapping[str, Any], stamp_ns: int, hardware_id: str = ""
) -> DiagnosticArray:
    """A dict of numbers/strings -> DiagnosticArray with one DiagnosticStatus ``name`` holding them as KeyValues.

    Floats are written with ``repr`` (round-trip exact).
    """
    status = DiagnosticStatus(level=DiagnosticStatus.OK, name=name, message="", hardware_id=hardware_id)
    status.values = [KeyValue(key=str(k), value=_kv_text(v)) for k, v in values.items()]
    msg = DiagnosticArray()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.status = [status]
    return msg


def _kv_text(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float | np.floating):
        return repr(float(v))
    if isinstance(v, int | np.integer):
        return str(int(v))
    return str(v)


def diagnostic_to_stats(msg: DiagnosticArray) -> tuple[str, dict[str, float | int | bool | str]]:
    """DiagnosticArray made by :func:`stats_to_diagnostic` -> (name, dict); numbers parsed back."""
    if len(msg.status) != 1:
        raise MessageValidationError(f"statistics message has {len(msg.status)} statuses: expected exactly 1")
    status = msg.status[0]
    out: dict[str, float | int | bool | str] = {}
    for kv in status.values:
        out[kv.key] = _parse_kv(kv.value)
    return status.name, out


def _parse_kv(text: str) -> float | int | bool | str:
    if text in ("true", "false"):
        return text == "true"
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


# ----------------------------------------------------------------------------------------------------------
# sensor_msgs/CompressedImage -> pixels (demo import: bags recorded from image_transport's compressed topics)
# ----------------------------------------------------------------------------------------------------------
def compressed_image_to_array(msg: Any) -> tuple[np.ndarray, str]:
    """sensor_msgs/CompressedImage (JPEG or PNG bytes) -> (pixels ``(H, W, ch)``, encoding of those pixels).

    The encoding is one of :data:`CHANNELS_BY_ENCODING`: ``mono8``/``bgr8``/``bgra8`` (OpenCV's channel order)
    or ``mono16`` for a 16-bit grayscale PNG, so :func:`to_agent_pixels` converts the result like any Image.
    Raises MessageValidationError for empty or undecodable data.
    """
    cv2 = _cv2()
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if data.size == 0:
        raise MessageValidationError(
            f"compressed image (format {msg.format!r}) is empty: expected JPEG or PNG bytes"
        )
    pixels = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if pixels is None:
        raise MessageValidationError(
            f"compressed image (format {msg.format!r}, {data.size} bytes) cannot be decoded: "
            "expected JPEG or PNG data"
        )
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    ch = pixels.shape[2]
    if ch not in (1, 3, 4):
        raise MessageValidationError(f"compressed image has {ch} channels: expected 1, 3 or 4")
    if pixels.dtype == np.uint16:
        if ch == 1:
            return pixels, "mono16"
        pixels = (pixels >> 8).astype(np.uint8)
    return pixels, {1: "mono8", 3: "bgr8", 4: "bgra8"}[ch]
