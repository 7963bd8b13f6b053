"""The inference stage: effdet's predict bench on the target device, timed from a uint8 host
array to detections back on the host, as the paper's Table 1 measures it."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import torch

from models.efficientdet import Detector
from profiler.preprocess import ResizePad
from profiler.stages import Workspace

#: What the network is handed: float32 NCHW in torch's default (contiguous) memory format.
#: A permuted HWC array keeps HWC strides, i.e. channels_last, which changes which kernels
#: cuDNN picks; the copy to NCHW is made on the device, on the uint8 tensor, before
#: normalisation.
INPUT_DTYPE = torch.float32
INPUT_MEMORY_FORMAT = "contiguous (NCHW)"


@dataclass
class InferStage:
    """Host-to-device copy, normalisation on the device, network, decoding and NMS, and the
    detections' copy back (which also waits for the device)."""

    ws: Workspace
    detector: Detector
    device: torch.device
    inputs: Sequence[tuple[str, ResizePad, int]]  # (source, transform, frame) per frame number
    _mean: torch.Tensor = field(init=False)
    _std: torch.Tensor = field(init=False)

    def __post_init__(self) -> None:
        cfg = self.detector.config
        self.detector.bench.to(self.device).eval()
        shape = (1, 3, 1, 1)
        self._mean = torch.tensor([255 * m for m in cfg.mean], device=self.device).view(shape)
        self._std = torch.tensor([255 * s for s in cfg.norm_std], device=self.device).view(shape)

    def prepare(self, frame: int) -> npt.NDArray[np.uint8]:
        source, resize, i = self.inputs[frame]
        return self.ws.target(source, resize, i)

    def run(self, x: npt.NDArray[np.uint8]) -> torch.Tensor:
        with torch.inference_mode():
            t = torch.from_numpy(x).to(self.device)
            t = t.permute(2, 0, 1).unsqueeze(0).contiguous()
            t = t.to(INPUT_DTYPE).sub_(self._mean).div_(self._std)
            return self.detector.bench(t).cpu()
