"""The preprocessing stage reproduces effdet's evaluation transform."""

from __future__ import annotations

import numpy as np
import pytest
from effdet.data.transforms import ResizePad as EffdetResizePad

from pipelines.preprocess import ResizePad
from profiler.frames import builtin_frames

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
