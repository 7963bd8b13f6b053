"""The preprocessing stage reproduces effdet's evaluation transform."""

from __future__ import annotations

import numpy as np
import pytest
from effdet.data.transforms import ResizePad as EffdetResizePad

from pipelines.preprocess import ResizePad
from profiler.frames import builtin_frames
from tests.helpers import canvas_then_paste

FILL = (124, 116, 104)


@pytest.fixture(scope="module")
def frame():
    return builtin_frames({"front": (1920, 1280)}, 1)["front"].frames[0]


@pytest.mark.parametrize("size", [640, 1024])
def test_pil_implementation_is_effdets_transform(frame, size):
    from PIL import Image

    expected, _ = EffdetResizePad(size, "bilinear", FILL)(Image.fromarray(frame), {})
    out = ResizePad(size, FILL, "bilinear", "pil").function()(frame)
    np.testing.assert_array_equal(out, np.asarray(expected))


@pytest.mark.parametrize("size", [640, 768, 1024, 1280, 1536])
def test_cv2_implementation_is_faithful(frame, size):
    reference = ResizePad(size, FILL, "bilinear", "pil").function()(frame)
    out = ResizePad(size, FILL, "bilinear", "cv2").function()(frame)
    assert out.shape == (size, size, 3) and out.dtype == np.uint8
    diff = np.abs(out.astype(np.int16) - reference.astype(np.int16))
    assert diff.mean() < 1.5  # INTER_AREA follows PIL's antialiased bilinear closely


def test_content_is_top_left_and_padding_is_mean_colour(frame):
    out = ResizePad(1024, FILL, "bilinear", "cv2").function()(frame)
    # 1920x1280 -> 1024x682 content (scale = min(1024/1280, 1024/1920)).
    assert (out[682:] == FILL).all()
    assert not (out[:682] == FILL).all()


def test_library_interpolation_is_recorded():
    assert ResizePad(640, FILL).library_interpolation(1280, 1920) == "cv2.INTER_AREA"
    assert ResizePad(640, FILL, implementation="pil").library_interpolation(1280, 1920) == (
        "PIL.Image.BILINEAR"
    )
    assert ResizePad(640, FILL).library_interpolation(240, 320) == "cv2.INTER_LINEAR"


def test_unknown_implementation():
    with pytest.raises(ValueError, match="implementation"):
        ResizePad(640, FILL, implementation="numba").function()


@pytest.mark.parametrize(
    ("width", "height", "size"),
    [
        (1920, 1280, 512),  # landscape, downscale
        (1920, 886, 1536),  # Waymo side cameras' aspect
        (1280, 1920, 768),  # portrait: padding on the right
        (640, 640, 640),  # square, same size: no padding at all
        (320, 240, 1024),  # upscale
        (1001, 333, 896),  # odd sizes and rounding of the scaled shape
    ],
)
def test_copy_make_border_is_byte_identical_to_canvas_then_paste(width, height, size):
    frame = builtin_frames({"x": (width, height)}, 1)["x"].frames[0]
    resize = ResizePad(size, FILL, "bilinear", "cv2")
    out = resize.function()(frame)
    expected = canvas_then_paste(resize, frame)
    assert out.dtype == expected.dtype and out.flags.c_contiguous
    assert out.tobytes() == expected.tobytes() and out.shape == expected.shape


CV2_FROM_PIL_MAX_MEAN = {"input": 1.5, "content": 2.5}
"""Grey levels: the largest mean |cv2 - PIL| per channel accepted, over the whole S x S input
and over its resized content alone (README, Preprocessing, states the measured figures)."""


def test_cv2_distance_from_effdets_pil_transform_per_channel():
    """How far the default cv2 path is from effdet's PIL transform: mean absolute difference
    per channel over the 4 built-in frames, at every EfficientDet input size."""
    frames = builtin_frames({"front": (1920, 1280)}, 4)["front"].frames
    worst = {"input": np.zeros(3), "content": np.zeros(3)}
    for size in (512, 640, 768, 896, 1024, 1280, 1536):
        sh, sw = ResizePad(size, FILL).scaled_shape(1280, 1920)
        diffs = [
            np.abs(
                ResizePad(size, FILL, "bilinear", "cv2").function()(f).astype(np.int16)
                - ResizePad(size, FILL, "bilinear", "pil").function()(f).astype(np.int16)
            )
            for f in frames
        ]
        for area, d in (("input", diffs), ("content", [x[:sh, :sw] for x in diffs])):
            mean = np.mean([x.reshape(-1, 3).mean(axis=0) for x in d], axis=0)
            worst[area] = np.maximum(worst[area], mean)
            print(f"S={size} {area}: mean |cv2 - PIL| per channel {np.round(mean, 2)}")
    for area, limit in CV2_FROM_PIL_MAX_MEAN.items():
        assert (worst[area] > 0).all()  # they differ: the profile records which one ran
        assert (worst[area] < limit).all(), (area, worst[area])
