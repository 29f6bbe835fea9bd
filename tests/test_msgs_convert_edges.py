"""rm_msgs_py.convert edge cases: compressed images, camera frames, tag and label texts, statistics parsing."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from sensor_msgs.msg import CompressedImage, Image

from rm_msgs_py import convert
from rm_msgs_py.errors import MessageValidationError

# ------------------------------------------------------------------------------------------ compressed images


def _png(pixels: np.ndarray) -> CompressedImage:
    ok, buf = cv2.imencode(".png", pixels)
    assert ok
    return CompressedImage(format="png", data=buf.tobytes())


def test_compressed_png_in_every_channel_layout():
    bgr = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    pixels, enc = convert.compressed_image_to_array(_png(bgr))
    assert enc == "bgr8" and np.array_equal(pixels, bgr)  # OpenCV's channel order, unchanged
    gray = np.array([[0, 7], [200, 255]], dtype=np.uint8)
    pixels, enc = convert.compressed_image_to_array(_png(gray))
    assert enc == "mono8" and pixels.shape == (2, 2, 1) and np.array_equal(pixels[:, :, 0], gray)
    bgra = np.arange(2 * 2 * 4, dtype=np.uint8).reshape(2, 2, 4)
    pixels, enc = convert.compressed_image_to_array(_png(bgra))
    assert enc == "bgra8" and np.array_equal(pixels, bgra)
    deep = np.array([[0, 256], [65535, 4660]], dtype=np.uint16)
    pixels, enc = convert.compressed_image_to_array(_png(deep))
    assert enc == "mono16" and pixels.dtype == np.uint16 and np.array_equal(pixels[:, :, 0], deep)
    deep_bgr = np.full((1, 2, 3), 0x1234, dtype=np.uint16)  # 16-bit colour: scaled to 8 bits (>> 8)
    pixels, enc = convert.compressed_image_to_array(_png(deep_bgr))
    assert enc == "bgr8" and pixels.dtype == np.uint8 and np.all(pixels == 0x12)


def test_bad_compressed_images_name_the_format_and_the_fix():
    with pytest.raises(
        MessageValidationError,
        match=r"^compressed image \(format 'jpeg'\) is empty: expected JPEG or PNG bytes$",
    ):
        convert.compressed_image_to_array(CompressedImage(format="jpeg", data=b""))
    with pytest.raises(
        MessageValidationError,
        match=r"^compressed image \(format 'png', 5 bytes\) cannot be decoded: expected JPEG or PNG data$",
    ):
        convert.compressed_image_to_array(CompressedImage(format="png", data=b"hello"))


def test_camera_pixels_takes_images_and_compressed_images():
    img = convert.frame_to_image(np.full((3, 2, 2), 9, np.uint8), 0, "cam")
    pixels, enc = convert.camera_pixels(img)
    assert enc == "rgb8" and pixels.shape == (2, 2, 3) and np.all(pixels == 9)
    pixels, enc = convert.camera_pixels(_png(np.full((2, 2), 5, np.uint8)))
    assert enc == "mono8" and np.all(pixels == 5)


# ------------------------------------------------------------------------------------------ agent frames


def test_to_agent_frame_crops_then_resizes_by_area():
    # a 4x6 mono frame; crop x=2 y=0 w=4 h=4 -> the right 4x4 block; resize to 2x2 by area = 2x2 block means
    pixels = np.zeros((4, 6, 1), np.uint8)
    pixels[:, 2:, 0] = np.array([[0, 4, 8, 12], [4, 8, 12, 16], [40, 40, 80, 80], [40, 40, 80, 80]], np.uint8)
    pixels[:, :2] = 255  # cropped away
    out = convert.to_agent_frame(pixels, "mono8", 1, crop=(2, 0, 4, 4), size=2)
    assert out.shape == (1, 2, 2) and out.flags.c_contiguous
    np.testing.assert_array_equal(out[0], [[4, 12], [40, 80]])
    rgb = convert.to_agent_frame(pixels, "mono8", 3, crop=(2, 0, 4, 4), size=2)
    assert rgb.shape == (3, 2, 2) and np.array_equal(rgb[1], out[0])  # grey repeated in every channel
    same = convert.to_agent_frame(np.full((2, 2, 3), 7, np.uint8), "bgr8", 3, size=2)  # no resize needed
    assert same.shape == (3, 2, 2) and np.all(same == 7)
    with pytest.raises(ValueError, match=r"^crop x=3 y=0 w=4 h=4 does not fit in a 6x4 frame$"):
        convert.to_agent_frame(pixels, "mono8", 1, crop=(3, 0, 4, 4), size=2)
    with pytest.raises(ValueError, match=r"^crop x=0 y=1 w=4 h=4 does not fit in a 6x4 frame$"):
        convert.to_agent_frame(pixels, "mono8", 1, crop=(0, 1, 4, 4), size=2)
    fits = convert.to_agent_frame(pixels, "mono8", 1, crop=(2, 0, 4, 4), size=4)  # exactly to the edges
    np.testing.assert_array_equal(fits[0], pixels[:, 2:, 0])


def test_to_agent_pixels_mono16_and_bad_choices():
    deep = np.array([[[0x1234], [0xFF00]]], dtype=np.uint16)  # (1, 2, 1)
    out = convert.to_agent_pixels(deep, "mono16", 1)
    assert out.dtype == np.uint8 and out[:, :, 0].tolist() == [[0x12, 0xFF]]
    with pytest.raises(MessageValidationError, match=r"^colors=2: expected 1 \(grayscale\) or 3 \(RGB\)$"):
        convert.to_agent_pixels(np.zeros((1, 1, 3), np.uint8), "rgb8", 2)
    with pytest.raises(MessageValidationError, match=r"^encoding 'yuv422': expected one of mono8, rgb8"):
        convert.to_agent_pixels(np.zeros((1, 1, 3), np.uint8), "yuv422", 3)


# ------------------------------------------------------------------------------------------ images


def test_image_to_array_error_texts():
    depth = Image(height=1, width=1, encoding="16UC1", step=2, data=bytes(2))
    with pytest.raises(
        MessageValidationError,
        match=r"^image encoding '16UC1' is not supported: expected one of mono8, rgb8, bgr8, rgba8, bgra8, mono16: "
        r"a depth or generic matrix image is not a camera frame; use the camera's colour or mono topic$",
    ):
        convert.image_to_array(depth)
    with pytest.raises(
        MessageValidationError,
        match=r"^image encoding 'yuv422' is not supported: expected one of mono8, .*, mono16$",
    ):
        convert.image_to_array(Image(height=1, width=1, encoding="yuv422", step=2, data=bytes(2)))
    with pytest.raises(
        MessageValidationError, match=r"^image is empty \(2x0\): expected a positive height and width$"
    ):
        convert.image_to_array(Image(height=2, width=0, encoding="mono8", step=0, data=b""))
    with pytest.raises(
        MessageValidationError, match=r"^image step 3 < width\*channels\*bytes = 4 \(mono16, width 2\)$"
    ):
        convert.image_to_array(Image(height=1, width=2, encoding="mono16", step=3, data=bytes(3)))
    with pytest.raises(
        MessageValidationError,
        match=r"^image data has 5 bytes: expected step\*height = 2\*2 = 4 \(mono8, 2x2\)$",
    ):
        convert.image_to_array(Image(height=2, width=2, encoding="mono8", step=2, data=bytes(5)))


def test_image_to_array_mono16_in_both_byte_orders_with_padding():
    data = bytes([0x12, 0x34, 0xAB, 0xCD, 0xEE])  # one row: two pixels and a pad byte (step 5 > 4)
    little = convert.image_to_array(
        Image(height=1, width=2, encoding="mono16", step=5, is_bigendian=0, data=data)
    )
    big = convert.image_to_array(
        Image(height=1, width=2, encoding="mono16", step=5, is_bigendian=1, data=data)
    )
    assert little.dtype == np.uint16 and little.shape == (1, 2, 1)
    assert little[0, :, 0].tolist() == [0x3412, 0xCDAB] and big[0, :, 0].tolist() == [0x1234, 0xABCD]


def test_image_to_frame_error_texts_name_the_colours():
    with pytest.raises(
        MessageValidationError,
        match=r"^frame encoding 'bgr8': expected 'mono8' \(grayscale\) or 'rgb8' \(RGB\) for colors=3$",
    ):
        convert.image_to_frame(Image(encoding="bgr8"), colors=3)
    with pytest.raises(
        MessageValidationError,
        match=r"^frame encoding 'bgr8': expected 'mono8' \(grayscale\) or 'rgb8' \(RGB\)$",
    ):
        convert.image_to_frame(Image(encoding="bgr8"))
    mono = convert.frame_to_image(np.zeros((1, 2, 2), np.uint8), 0, "")
    with pytest.raises(
        MessageValidationError,
        match=r"^frame encoding 'mono8' has 1 channel\(s\): expected rgb8 \(colors=3\)$",
    ):
        convert.image_to_frame(mono, colors=3)
    with pytest.raises(MessageValidationError, match=r"^frame is 2x2: expected 3x3$"):
        convert.image_to_frame(mono, size=3)
    assert convert.image_to_frame(mono, colors=1, size=2).shape == (1, 2, 2)


def test_frame_to_image_fields_and_error_texts():
    frame = np.arange(12, dtype=np.uint8).reshape(3, 2, 2)
    msg = convert.frame_to_image(frame, 1_500_000_000, "env=0")
    assert (msg.height, msg.width, msg.step, msg.encoding, msg.is_bigendian) == (2, 2, 6, "rgb8", 0)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (1, 500_000_000, "env=0")
    assert list(msg.data[:3]) == [0, 4, 8]  # HWC: pixel (0, 0) of each channel
    with pytest.raises(
        MessageValidationError,
        match=r"^frame of type ndarray float32 \(2, 2\): expected a uint8 array of shape \(C, H, W\) with C in \(1, 3\)$",
    ):
        convert.frame_to_image(np.zeros((2, 2), np.float32), 0, "")
    with pytest.raises(MessageValidationError, match=r"^frame of type list  : expected a uint8 array"):
        convert.frame_to_image([1, 2], 0, "")
    with pytest.raises(
        MessageValidationError, match=r"^frame with 2 channels: expected 1 \(mono8\) or 3 \(rgb8\)$"
    ):
        convert.frame_to_image(np.zeros((2, 2, 2), np.uint8), 0, "")


# ------------------------------------------------------------------------------------------ tags and labels


def test_clock_message_carries_the_time():
    msg = convert.clock_msg(2_000_000_007)
    assert (msg.clock.sec, msg.clock.nanosec) == (2, 7)


@pytest.mark.parametrize(
    "text, error",
    [
        (
            "env=0 ep=1 t=2 status=running junk",
            r"^frame tag 'env=0 ep=1 t=2 status=running junk': token 'junk' is not key=value",
        ),
        (
            "env=0 ep=1 t=2 status=running reward=x",
            r"^frame tag '[^']*reward=x': reward='x' is not a number$",
        ),
        ("env=a ep=1 t=2 status=running", r"^frame tag 'env=a [^']*': env='a' is not an integer$"),
        ("env=0 ep=-1 t=2 status=running", r"^frame tag '[^']*': ep=-1 is negative; expected >= 0$"),
        ("env=0 ep=1 t=2.5 status=running", r"^frame tag '[^']*': t='2.5' is not an integer$"),
        ("env=0 ep=1 status=running", r"^frame tag 'env=0 ep=1 status=running': missing t; expected keys"),
    ],
)
def test_frame_tag_errors_name_the_stream_the_tag_and_the_field(text, error):
    with pytest.raises(MessageValidationError, match=error):
        convert.parse_frame_tag(text)


def test_action_tag_errors_name_the_action_stream():
    with pytest.raises(MessageValidationError, match=r"^action tag '[^']*': logp='x' is not a number$"):
        convert.parse_action_tag("env=0 ep=0 t=0 v=0 logp=x")
    with pytest.raises(
        MessageValidationError, match=r"^action tag '[^']*': v=-2 is negative; expected >= 0$"
    ):
        convert.parse_action_tag("env=0 ep=0 t=0 v=-2 logp=0")


def test_a_label_with_two_versions_is_rejected():
    from std_msgs.msg import UInt32MultiArray

    msg = convert.grant_to_msg(1, [0])
    msg.layout.dim[0].label = "grant v=1 v=2"
    with pytest.raises(
        MessageValidationError, match=r"^grant label 'grant v=1 v=2': version is not an integer"
    ):
        convert.msg_to_grant(msg, num_envs=1)
    with pytest.raises(
        MessageValidationError,
        match=r"^grant message has no 'grant v=<version>' label in layout\.dim\[0\]: expected a message made by "
        r"rm_msgs_py\.convert\.grant_to_msg$",
    ):
        convert.msg_to_grant(UInt32MultiArray(), num_envs=1)


def test_weights_label_errors_and_version_zero():
    import torch
    from safetensors.torch import save
    from std_msgs.msg import UInt8MultiArray

    with pytest.raises(
        MessageValidationError,
        match=r"^weights message has no 'safetensors v=<version>' label in layout\.dim\[0\]: expected a message "
        r"made by rm_msgs_py\.convert\.weights_to_msg$",
    ):
        convert.msg_to_weights(UInt8MultiArray())
    version, tensors, meta = convert.msg_to_weights(convert.weights_to_msg({"w": torch.ones(2)}, 0))
    assert version == 0 and meta == {"version": "0"} and tensors["w"].tolist() == [1.0, 1.0]
    # safetensors bytes without a version in their metadata: the label's version is the version
    msg = convert.weights_to_msg({"w": torch.ones(1)}, 3)
    msg.data = save({"w": torch.zeros(1)}, metadata={"origin": "elsewhere"})
    version, tensors, meta = convert.msg_to_weights(msg)
    assert version == 3 and meta == {"origin": "elsewhere"} and tensors["w"].tolist() == [0.0]


def test_weights_message_layout_and_payload():
    import torch

    msg = convert.weights_to_msg({"w": torch.ones(2), "note": "not a tensor"}, 5, metadata={"k": "3"})
    (dim,) = msg.layout.dim
    assert dim.label == "safetensors v=5" and dim.size == len(msg.data) and dim.stride == 1
    version, tensors, meta = convert.msg_to_weights(msg)
    assert version == 5 and list(tensors) == ["w"] and meta == {"version": "5", "k": "3"}


def test_grant_message_layout_and_errors():
    msg = convert.grant_to_msg(2, [4, 0, 1])
    (dim,) = msg.layout.dim
    assert (dim.label, dim.size, dim.stride) == ("grant v=2", 3, 1) and list(msg.data) == [4, 0, 1]
    with pytest.raises(ValueError, match=r"^grant v=2: missing counts must be >= 0, got \[1, -1\]$"):
        convert.grant_to_msg(2, [1, -1])
    with pytest.raises(
        MessageValidationError,
        match=r"^grant v=2 has 3 counts: expected one per environment \(2\); the learner and the policy must be "
        r"configured with the same number of environments$",
    ):
        convert.msg_to_grant(msg, num_envs=2)


# ------------------------------------------------------------------------------------------ statistics


def test_statistics_message_fields_and_booleans():
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    msg = convert.stats_to_diagnostic(
        "episode", {"ok": True, "bad": False, "n": 3, "x": 0.5, "s": "TRUE"}, 3_000_000_001
    )
    (status,) = msg.status
    assert (status.level, status.name, status.message, status.hardware_id) == (
        DiagnosticStatus.OK,
        "episode",
        "",
        "",
    )
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (3, 1)
    assert [(kv.key, kv.value) for kv in status.values] == [
        ("ok", "true"),
        ("bad", "false"),
        ("n", "3"),
        ("x", "0.5"),
        ("s", "TRUE"),
    ]
    assert convert.diagnostic_to_stats(msg) == (
        "episode",
        {"ok": True, "bad": False, "n": 3, "x": 0.5, "s": "TRUE"},
    )
    tagged = convert.stats_to_diagnostic("learner", {}, 0, hardware_id="host-1")
    assert tagged.status[0].hardware_id == "host-1"
    two = DiagnosticArray(status=[DiagnosticStatus(), DiagnosticStatus()])
    with pytest.raises(
        MessageValidationError, match=r"^statistics message has 2 statuses: expected exactly 1$"
    ):
        convert.diagnostic_to_stats(two)


# ------------------------------------------------------------------------------------------ more tag texts


@pytest.mark.parametrize(
    "text, error",
    [
        ("env=x ep=0 t=0 v=0 logp=0", "env='x' is not an integer"),
        ("env=0 ep=-3 t=0 v=0 logp=0", "ep=-3 is negative; expected >= 0"),
        ("env=0 ep=0 t=y v=0 logp=0", "t='y' is not an integer"),
        ("env=0 ep=0 t=0 v=z logp=0", "v='z' is not an integer"),
        ("env=0 ep=0 t=0 v=0", "missing logp; expected keys ('env', 'ep', 't', 'v', 'logp')"),
        (
            "env=0 ep=0 t=0 v=0 logp=0 =5",
            "token '=5' is not key=value; expected e.g. 'env=0 ep=3 t=17 status=running'",
        ),
    ],
)
def test_action_tag_errors_quote_the_whole_tag(text, error):
    import re

    with pytest.raises(MessageValidationError, match="^" + re.escape(f"action tag {text!r}: {error}") + "$"):
        convert.parse_action_tag(text)


def test_a_value_with_an_equals_sign_stays_whole():
    # the key ends at the first '=': reward='1=2' is not a number (not key 'reward=1' with value 2)
    with pytest.raises(MessageValidationError, match=r": reward='1=2' is not a number$"):
        convert.parse_frame_tag("env=0 ep=1 t=2 status=running reward=1=2")


# ------------------------------------------------------------------------------------------ more pixels


def test_four_channel_encodings_drop_alpha_into_rgb():
    rgba = np.array([[[10, 20, 30, 255]]], np.uint8)
    bgra = np.array([[[30, 20, 10, 0]]], np.uint8)
    assert convert.to_agent_pixels(rgba, "rgba8", 3).tolist() == [[[10, 20, 30]]]
    assert convert.to_agent_pixels(bgra, "bgra8", 3).tolist() == [[[10, 20, 30]]]


def test_colour_frames_are_resized_by_area_in_colour():
    # 6x6 BGR -> 2x2 RGB: each output pixel is the mean of a 3x3 block (INTER_AREA), not its centre sample
    bgr = np.zeros((6, 6, 3), np.uint8)
    bgr[:3, :3] = (0, 0, 90)  # red block (BGR order)
    bgr[1, 1] = (0, 0, 180)  # the block's centre differs from its mean: mean red = (8 * 90 + 180) / 9 = 100
    bgr[3:, 3:, 0] = 60  # blue block
    out = convert.to_agent_frame(bgr, "bgr8", 3, size=2)
    assert out.shape == (3, 2, 2)
    assert out[:, 0, 0].tolist() == [100, 0, 0] and out[:, 1, 1].tolist() == [0, 0, 60]
    assert out[:, 0, 1].tolist() == [0, 0, 0]
    gray = convert.to_agent_frame(bgr, "bgr8", 1, size=2)
    assert gray.shape == (1, 2, 2) and gray[0, 0, 1] == 0 and 0 < gray[0, 0, 0] < 100


def test_frame_to_image_rejects_a_float_frame_of_the_right_shape():
    with pytest.raises(
        MessageValidationError, match=r"^frame of type ndarray float32 \(1, 2, 2\): expected a uint8"
    ):
        convert.frame_to_image(np.zeros((1, 2, 2), np.float32), 0, "")


# ------------------------------------------------------------------------------------------ joint states


def test_action_message_fields_and_errors():
    tag = convert.ActionTag(env=1, ep=2, t=3, version=4, log_prob=-0.5)
    msg = convert.action_to_msg(np.array([[1, 2]]), tag, 1_000_000_002, ["a", "b"])  # ints, any shape
    assert list(msg.effort) == [1.0, 2.0] and all(isinstance(x, float) for x in msg.effort)
    assert list(msg.name) == ["a", "b"] and (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1, 2)
    assert msg.header.frame_id == "env=1 ep=2 t=3 v=4 logp=-0.5"
    with pytest.raises(MessageValidationError, match=r"^action has 2 values: expected 3$"):
        convert.action_to_msg(np.array([1.0, 2.0]), tag, 0, ["a", "b", "c"])
    with pytest.raises(
        MessageValidationError,
        match=r"^action contains NaN or inf \(\[1\.0, nan\]\): expected finite values$",
    ):
        convert.action_to_msg(np.array([1.0, math.nan]), tag, 0, ["a", "b"])


def test_state_message_fields():
    tag = convert.FrameTag(env=0, ep=1, t=0, status="running", reward=None)
    msg = convert.state_to_msg(np.array([1, 2]), np.array([3]), None, tag, 4_000_000_005, ["j0", "j1"])
    assert list(msg.position) == [1.0, 2.0] and list(msg.velocity) == [3.0] and list(msg.effort) == []
    assert list(msg.name) == ["j0", "j1"] and (msg.header.stamp.sec, msg.header.stamp.nanosec) == (4, 5)
    applied = convert.state_to_msg(np.zeros(1), np.zeros(1), np.array([2]), tag, 0, ["j0"])
    assert list(applied.effort) == [2.0]
    parsed_tag, qpos, qvel, effort = convert.msg_to_state(msg)
    assert (
        parsed_tag == tag and qpos.tolist() == [1.0, 2.0] and qvel.tolist() == [3.0] and effort.tolist() == []
    )
