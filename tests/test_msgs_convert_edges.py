"""rm_msgs_py.convert edge cases: compressed images, camera frames, tag and label texts, statistics parsing."""

from __future__ import annotations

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
    with pytest.raises(MessageValidationError, match=r"^compressed image \(format 'jpeg'\) is empty: expected JPEG or PNG bytes$"):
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
    with pytest.raises(MessageValidationError, match=r"^image encoding 'yuv422' is not supported: expected one of mono8, .*, mono16$"):
        convert.image_to_array(Image(height=1, width=1, encoding="yuv422", step=2, data=bytes(2)))
    with pytest.raises(MessageValidationError, match=r"^image is empty \(2x0\): expected a positive height and width$"):
        convert.image_to_array(Image(height=2, width=0, encoding="mono8", step=0, data=b""))
    with pytest.raises(MessageValidationError, match=r"^image step 3 < width\*channels\*bytes = 4 \(mono16, width 2\)$"):
        convert.image_to_array(Image(height=1, width=2, encoding="mono16", step=3, data=bytes(3)))
    with pytest.raises(
        MessageValidationError, match=r"^image data has 5 bytes: expected step\*height = 2\*2 = 4 \(mono8, 2x2\)$"
    ):
        convert.image_to_array(Image(height=2, width=2, encoding="mono8", step=2, data=bytes(5)))


def test_image_to_array_mono16_in_both_byte_orders_with_padding():
    data = bytes([0x12, 0x34, 0xAB, 0xCD, 0xEE])  # one row: two pixels and a pad byte (step 5 > 4)
    little = convert.image_to_array(Image(height=1, width=2, encoding="mono16", step=5, is_bigendian=0, data=data))
    big = convert.image_to_array(Image(height=1, width=2, encoding="mono16", step=5, is_bigendian=1, data=data))
    assert little.dtype == np.uint16 and little.shape == (1, 2, 1)
    assert little[0, :, 0].tolist() == [0x3412, 0xCDAB] and big[0, :, 0].tolist() == [0x1234, 0xABCD]


def test_image_to_frame_error_texts_name_the_colours():
    with pytest.raises(MessageValidationError, match=r"^frame encoding 'bgr8': expected 'mono8' \(grayscale\) or 'rgb8' \(RGB\) for colors=3$"):
        convert.image_to_frame(Image(encoding="bgr8"), colors=3)
    with pytest.raises(MessageValidationError, match=r"^frame encoding 'bgr8': expected 'mono8' \(grayscale\) or 'rgb8' \(RGB\)$"):
        convert.image_to_frame(Image(encoding="bgr8"))
    mono = convert.frame_to_image(np.zeros((1, 2, 2), np.uint8), 0, "")
    with pytest.raises(MessageValidationError, match=r"^frame encoding 'mono8' has 1 channel\(s\): expected rgb8 \(colors=3\)$"):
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
    with pytest.raises(MessageValidationError, match=r"^frame with 2 channels: expected 1 \(mono8\) or 3 \(rgb8\)$"):
        convert.frame_to_image(np.zeros((2, 2, 2), np.uint8), 0, "")
