"""The timed halves of stages: what inference hands the network, what encoding returns."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from models import create_model
from models.catalog import load_catalog
from models.efficientdet.detector import Detector, predict
from pipelines import make_ops, pipeline
from profiler.frames import builtin_frames
from profiler.stages import StepStage, Workspace

SIZE = 128
TINY = Path(__file__).parent / "data" / "tiny_catalog.toml"


class RecordingBench(torch.nn.Module):
    """Wraps effdet's bench and keeps what it was handed."""

    def __init__(self, bench: torch.nn.Module) -> None:
        super().__init__()
        self.bench = bench
        self.inputs: list[torch.Tensor] = []

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.inputs.append(x)
        out: torch.Tensor = self.bench(x)
        return out


def test_predict_hands_the_network_contiguous_nchw_float32() -> None:
    detector: Detector = create_model("tf_efficientdet_d0", input_size=SIZE, num_classes=5)
    recorder = RecordingBench(detector.bench)
    detector.bench = recorder
    image = np.random.default_rng(0).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    for batch in (image, image[None]):
        assert predict(detector, torch.from_numpy(batch)).shape == (1, 100, 6)
    for x in recorder.inputs:
        assert x.shape == (1, 3, SIZE, SIZE) and x.dtype == torch.float32
        assert x.is_contiguous()  # NCHW strides, not the HWC (channels_last) of a permute
        assert x.stride() == (3 * SIZE * SIZE, SIZE * SIZE, SIZE, 1)
    # normalised on the device: the top-left pixel through ImageNet mean and std
    pixel = torch.from_numpy(image[0, 0].astype(np.float32))
    mean = torch.tensor([255 * m for m in detector.config.mean])
    std = torch.tensor([255 * s for s in detector.config.norm_std])
    torch.testing.assert_close(recorder.inputs[0][0, :, 0, 0], (pixel - mean) / std)


def test_encode_stage_returns_cv2s_buffer_and_decode_is_handed_it() -> None:
    catalog = load_catalog(TINY)
    service = catalog.services["front"]
    frames = builtin_frames({"front": (320, 240)}, 2)["front"]
    ws = Workspace({frames.name: frames})
    for config_id in ("c0-image-png", "c0-image-jpeg90"):
        config = next(c for c in service.configurations if c.id == config_id)
        encode_step, decode_step, *_ = pipeline(catalog, service, config, frames.name).steps
        ops = make_ops([encode_step, decode_step])
        stage = StepStage(ws, ops[encode_step.spec.id].run, [(frames.name, 0, ())])
        buf = stage.run(stage.prepare(0))
        assert isinstance(buf, np.ndarray) and buf.dtype == np.uint8 and buf.ndim == 1
        payload = ws.output(frames.name, 0, [encode_step])  # what decoding is given
        assert np.array_equal(payload, buf)
        decoded = ops[decode_step.spec.id].run(payload)
        assert decoded.shape == frames.frames[0].shape


def _colour_frame() -> np.ndarray:
    """Saturated colour regions and edges: where chroma subsampling on the wrong channels
    shows (red and blue swap places in YCbCr's weights)."""
    h, w = 96, 128
    y, x = np.mgrid[0:h, 0:w]
    frame = np.zeros((h, w, 3), np.uint8)
    frame[..., 0] = np.where(x < w // 2, 230, 20)  # red left
    frame[..., 1] = (y * 255 // h).astype(np.uint8)  # green ramp
    frame[..., 2] = np.where((x // 16 + y // 16) % 2 == 0, 240, 10)  # blue checkers
    return frame


@pytest.mark.parametrize("quality", [95, 75])
def test_jpeg_is_the_rgb_image_a_correct_encoder_makes(quality: int) -> None:
    """Pillow encodes RGB as RGB (libjpeg-turbo, 4:2:0, the same quantisation tables as cv2 at
    a quality): our encode-decode gives its decoded pixels, where encoding the RGB array as
    if it were BGR does not."""
    import io

    import cv2
    from PIL import Image

    from models.catalog import Codec
    from pipelines.codecs import decode, encode

    frame = _colour_frame()
    ours = decode(encode(frame, Codec(f"jpeg{quality}", "jpeg", quality=quality)))
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="JPEG", quality=quality, subsampling="4:2:0")
    pillow = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
    assert ours.shape == frame.shape
    assert np.abs(ours.astype(int) - pillow.astype(int)).max() <= 1
    ok, swapped = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    as_bgr = cv2.imdecode(swapped, cv2.IMREAD_UNCHANGED)  # channels as they went in
    assert np.abs(as_bgr.astype(int) - pillow.astype(int)).max() > 8


def test_png_round_trips_rgb_exactly() -> None:
    from models.catalog import Codec
    from pipelines.codecs import decode, encode

    frame = _colour_frame()
    data = encode(frame, Codec("png", "png"))
    assert np.array_equal(decode(data), frame)
    import io

    from PIL import Image

    assert np.array_equal(np.asarray(Image.open(io.BytesIO(data.tobytes())).convert("RGB")), frame)
