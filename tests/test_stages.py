"""The timed halves of stages: what inference hands the network, what encoding returns."""

from __future__ import annotations

import numpy as np
import torch

from models import create_model
from models.catalog import Codec, ModelRef
from profiler.frames import builtin_frames
from profiler.inference import InferStage
from profiler.plan import resize_for
from profiler.stages import DecodeStage, EncodeStage, Workspace, decode, encode

SIZE = 128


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


def _workspace() -> tuple[Workspace, str]:
    frames = builtin_frames({"front": (96, 64)}, 2)["front"]
    return Workspace({frames.name: frames}), frames.name


def test_inference_input_is_contiguous_nchw_float32() -> None:
    ws, source = _workspace()
    detector = create_model("tf_efficientdet_d0", input_size=SIZE, num_classes=5)
    recorder = RecordingBench(detector.bench)
    detector.bench = recorder
    resize = resize_for(ModelRef("d0", "tf_efficientdet_d0", input_size=SIZE), "cv2")
    stage = InferStage(
        ws, detector, torch.device("cpu"), [(source, resize, 0), (source, resize, 1)]
    )
    for frame in (0, 1):
        out = stage.run(stage.prepare(frame))
        assert out.shape == (1, 100, 6)
    for x in recorder.inputs:
        assert x.shape == (1, 3, SIZE, SIZE) and x.dtype == torch.float32
        assert x.is_contiguous()  # NCHW strides, not the HWC (channels_last) of a permute
        assert x.stride() == (3 * SIZE * SIZE, SIZE * SIZE, SIZE, 1)
    # normalised on the device: the top-left pixel of frame 0 through ImageNet mean and std
    pixel = torch.from_numpy(ws.target(source, resize, 0)[0, 0].astype(np.float32))
    mean = torch.tensor([255 * m for m in detector.config.mean])
    std = torch.tensor([255 * s for s in detector.config.norm_std])
    torch.testing.assert_close(recorder.inputs[0][0, :, 0, 0], (pixel - mean) / std)


def test_encode_stage_returns_cv2s_buffer_without_copying_it() -> None:
    ws, source = _workspace()
    for codec in (Codec("png", "png"), Codec("jpeg90", "jpeg", quality=90)):
        stage = EncodeStage(ws, source, codec, None)
        buf = stage.run(stage.prepare(0))
        assert isinstance(buf, np.ndarray) and buf.dtype == np.uint8 and buf.ndim == 1
        assert buf.tobytes() == encode(ws.frame(source, 0), codec)  # what decoding is given
        decoded = DecodeStage(ws, source, codec, None)
        payload = decoded.prepare(0)
        assert isinstance(payload, bytes) and payload == buf.tobytes()
        assert decode(payload).shape == ws.frame(source, 0).shape
