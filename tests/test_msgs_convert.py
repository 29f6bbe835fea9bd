"""rm_msgs_py.convert: round trips of every conversion and every validation error."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import Image, JointState

from rm_msgs_py import convert
from rm_msgs_py.errors import MessageValidationError

frames = st.builds(
    lambda c, h, w, seed: np.random.default_rng(seed).integers(0, 256, (c, h, w), dtype=np.uint8),
    st.sampled_from([1, 3]),
    st.integers(1, 96),
    st.integers(1, 96),
    st.integers(0, 2**31),
)


@settings(max_examples=40, deadline=None)
@given(frame=frames, stamp=st.integers(0, 2**62))
def test_frame_round_trip(frame, stamp):
    msg = convert.frame_to_image(frame, stamp, "env=0 ep=0 t=0 status=running")
    assert msg.encoding == ("mono8" if frame.shape[0] == 1 else "rgb8")
    assert msg.step == frame.shape[2] * frame.shape[0]
    assert convert.time_to_ns(msg.header.stamp) == stamp
    back = convert.image_to_frame(msg, colors=frame.shape[0])
    assert back.dtype == np.uint8 and back.flags.c_contiguous
    np.testing.assert_array_equal(back, frame)


@settings(max_examples=40, deadline=None)
@given(
    env=st.integers(0, 64),
    ep=st.integers(0, 10**6),
    t=st.integers(0, 10**4),
    status=st.sampled_from(convert.FRAME_STATUSES),
    reward=st.none() | st.floats(allow_nan=False, allow_infinity=False),
)
def test_frame_tag_round_trip(env, ep, t, status, reward):
    tag = convert.FrameTag(env, ep, t, status, reward)
    assert convert.parse_frame_tag(tag.encode()) == tag
    assert tag.done == (status != "running")


@settings(max_examples=40, deadline=None)
@given(
    action=st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=8),
    version=st.integers(0, 10**6),
    logp=st.floats(-1e6, 1e6),
)
def test_action_round_trip(action, version, logp):
    names = [f"a{i}" for i in range(len(action))]
    tag = convert.ActionTag(1, 2, 3, version, logp)
    msg = convert.action_to_msg(np.array(action), tag, 8_000_000, names)
    back_tag, back = convert.msg_to_action(msg, len(action))
    assert back_tag == tag
    np.testing.assert_array_equal(back, np.array(action))


def test_state_round_trip():
    tag = convert.FrameTag(0, 4, 9, "terminated", reward=0.125)
    msg = convert.state_to_msg(
        np.arange(6.0), -np.arange(6.0), np.ones(3), tag, 72_000_000, [f"j{i}" for i in range(6)]
    )
    back_tag, qpos, qvel, applied = convert.msg_to_state(msg)
    assert back_tag == tag
    np.testing.assert_array_equal(qpos, np.arange(6.0))
    np.testing.assert_array_equal(qvel, -np.arange(6.0))
    np.testing.assert_array_equal(applied, np.ones(3))


def test_weights_round_trip_is_exact_and_carries_the_version():
    sd = {"w": torch.randn(4, 5), "b": torch.zeros(5), "step": torch.tensor(3)}
    msg = convert.weights_to_msg(sd, 42, {"variant": "rm-nl-nl"})
    assert msg.layout.dim[0].label == "safetensors v=42"
    version, back, meta = convert.msg_to_weights(msg)
    assert version == 42 and meta["variant"] == "rm-nl-nl"
    for k, v in sd.items():
        assert torch.equal(back[k], v)


def test_stats_round_trip():
    values = {"return": 1234.5678901234567, "length": 1000, "terminated": False, "env_id": "Hopper-v5"}
    name, back = convert.diagnostic_to_stats(convert.stats_to_diagnostic("episode", values, 5))
    assert name == "episode" and back == values


@pytest.mark.parametrize(
    "encoding,channels,dtype",
    [
        ("mono8", 1, np.uint8),
        ("rgb8", 3, np.uint8),
        ("bgr8", 3, np.uint8),
        ("rgba8", 4, np.uint8),
        ("bgra8", 4, np.uint8),
        ("mono16", 1, np.uint16),
    ],
)
def test_image_to_array_all_encodings_with_row_padding(encoding, channels, dtype):
    rng = np.random.default_rng(0)
    pixels = rng.integers(0, np.iinfo(dtype).max, (5, 7, channels), dtype=dtype)
    row = pixels.reshape(5, -1).view(np.uint8)
    padded = np.zeros((5, row.shape[1] + 3), np.uint8)
    padded[:, : row.shape[1]] = row
    msg = Image(height=5, width=7, encoding=encoding, step=padded.shape[1], is_bigendian=0)
    msg.data = padded.tobytes()
    np.testing.assert_array_equal(convert.image_to_array(msg), pixels)


def test_to_agent_pixels_colour_conversions():
    rgb = np.zeros((2, 2, 3), np.uint8)
    rgb[..., 0] = 255  # pure red
    bgr = rgb[..., ::-1].copy()
    np.testing.assert_array_equal(convert.to_agent_pixels(bgr, "bgr8", 3), rgb)
    gray = convert.to_agent_pixels(rgb, "rgb8", 1)
    assert gray.shape == (2, 2, 1) and int(gray[0, 0, 0]) == 76  # BT.601: 0.299 * 255
    mono16 = np.full((2, 2, 1), 0xABCD, np.uint16)
    assert int(convert.to_agent_pixels(mono16, "mono16", 1)[0, 0, 0]) == 0xAB


def _image(**kw):
    msg = Image(height=84, width=84, encoding="mono8", step=84, is_bigendian=0)
    msg.data = bytes(84 * 84)
    for k, v in kw.items():
        setattr(msg, k, v)
    return msg


@pytest.mark.parametrize(
    "msg,kwargs,text",
    [
        (_image(encoding="yuv422"), {}, "expected 'mono8' (grayscale) or 'rgb8'"),
        (_image(encoding="rgb8", step=252, data=bytes(84 * 252)), {"colors": 1}, "expected mono8 (colors=1)"),
        (_image(step=80), {}, "step 80 < width*channels*bytes = 84"),
        (_image(data=bytes(100)), {}, "has 100 bytes: expected step*height = 84*84"),
        (_image(height=0, data=b""), {}, "image is empty"),
        (_image(height=42, data=bytes(84 * 42)), {"size": 84}, "is 42x84: expected 84x84"),
    ],
)
def test_bad_frames_raise_one_clear_error(msg, kwargs, text):
    with pytest.raises(
        MessageValidationError, match=text.replace("(", r"\(").replace(")", r"\)").replace("*", r"\*")
    ):
        convert.image_to_frame(msg, **kwargs)


def test_frame_to_image_rejects_wrong_arrays():
    with pytest.raises(MessageValidationError, match=r"expected a uint8 array of shape \(C, H, W\)"):
        convert.frame_to_image(np.zeros((84, 84), np.float32), 0, "")
    with pytest.raises(MessageValidationError, match="expected 1 \\(mono8\\) or 3 \\(rgb8\\)"):
        convert.frame_to_image(np.zeros((4, 84, 84), np.uint8), 0, "")


def _action(effort, frame_id="env=0 ep=0 t=0 v=0 logp=0.0", names=None):
    msg = JointState()
    msg.header.frame_id = frame_id
    msg.effort = effort
    msg.name = names or []
    return msg


@pytest.mark.parametrize(
    "msg,text",
    [
        (_action([1.0, 2.0]), "action effort has 2 values: expected 3"),
        (_action([1.0, math.nan, 0.0]), "contains NaN or inf"),
        (_action([1.0, math.inf, 0.0]), "contains NaN or inf"),
        (_action([]), "empty effort array: expected 3 values"),
        (_action([0.0] * 3, "env=0 ep=0 t=0"), "missing v, logp"),
        (_action([0.0] * 3, "garbage"), "is not key=value"),
        (_action([0.0] * 3, "env=x ep=0 t=0 v=0 logp=0"), "env='x' is not an integer"),
        (_action([0.0] * 3, "env=0 ep=-1 t=0 v=0 logp=0"), "ep=-1 is negative"),
        (_action([0.0] * 3, names=["a", "b"]), "names 2 joints: expected 3"),
    ],
)
def test_bad_actions_raise_one_clear_error(msg, text):
    with pytest.raises(MessageValidationError, match=text):
        convert.msg_to_action(msg, 3)


def test_bad_frame_tags():
    with pytest.raises(MessageValidationError, match="status 'flying'"):
        convert.parse_frame_tag("env=0 ep=0 t=0 status=flying")
    with pytest.raises(MessageValidationError, match="reward is NaN"):
        convert.parse_frame_tag("env=0 ep=0 t=0 status=running reward=nan")


def test_bad_weights():
    msg = convert.weights_to_msg({"w": torch.ones(2)}, 1)
    msg.data = bytes(msg.data)[:20]
    with pytest.raises(MessageValidationError, match="not valid safetensors data"):
        convert.msg_to_weights(msg)
    msg.layout.dim[0].label = "pickle"
    with pytest.raises(MessageValidationError, match="no 'safetensors v=<version>' label"):
        convert.msg_to_weights(msg)
    for label, text in (
        ("safetensors v=two", r"version is not an integer; expected 'safetensors v=<version>'"),
        ("safetensors v=-1", r"version -1 is negative; expected >= 0"),
        ("safetensors v=2", r"says v=2 but the safetensors metadata says version='1'"),
    ):
        good = convert.weights_to_msg({"w": torch.ones(2)}, 1)
        good.layout.dim[0].label = label
        with pytest.raises(MessageValidationError, match=text):
            convert.msg_to_weights(good)
    empty = convert.weights_to_msg({"w": torch.ones(2)}, 4)
    empty.data = b""
    with pytest.raises(
        MessageValidationError, match=r"weights message v=4 is empty: expected safetensors bytes"
    ):
        convert.msg_to_weights(empty)


def test_negative_stamp_rejected():
    with pytest.raises(MessageValidationError, match="negative"):
        convert.ns_to_time(-1)


def test_grant_round_trip_and_malformed_grants_name_the_fix():
    from std_msgs.msg import UInt32MultiArray

    from rm_msgs_py.convert import grant_to_msg, msg_to_grant

    msg = grant_to_msg(7, [0, 3])
    assert msg.layout.dim[0].label == "grant v=7"
    assert msg_to_grant(msg, num_envs=2) == (7, [0, 3])
    with pytest.raises(
        MessageValidationError, match=r"grant v=7 has 2 counts: expected one per environment \(3\)"
    ):
        msg_to_grant(msg, num_envs=3)
    with pytest.raises(
        MessageValidationError,
        match=r"no 'grant v=<version>' label in layout.dim.*rm_msgs_py.convert.grant_to_msg",
    ):
        msg_to_grant(UInt32MultiArray(data=[1]), num_envs=1)
    bad = grant_to_msg(1, [1])
    bad.layout.dim[0].label = "grant v=x"
    with pytest.raises(MessageValidationError, match=r"grant label 'grant v=x': version is not an integer"):
        msg_to_grant(bad, num_envs=1)
