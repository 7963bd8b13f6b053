"""effdet's evaluation transform (`transforms_coco_eval`): aspect-preserving resize to fit
S x S, pasted at the top left of an S x S uint8 canvas filled with the mean colour.

Two implementations: PIL is effdet's own (the reference); cv2 with INTER_AREA reproduces PIL's
antialiased bilinear downscaling closely and is several times faster, so it is the default.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from PIL import Image

IMPLEMENTATIONS = ("cv2", "pil")
# effdet's interpolation names -> (cv2 flag used for downscaling, PIL filter)
_CV2 = {"bilinear": cv2.INTER_AREA, "bicubic": cv2.INTER_AREA, "nearest": cv2.INTER_NEAREST}
_CV2_UP = {"bilinear": cv2.INTER_LINEAR, "bicubic": cv2.INTER_CUBIC, "nearest": cv2.INTER_NEAREST}
_PIL = {
    "bilinear": Image.Resampling.BILINEAR,
    "bicubic": Image.Resampling.BICUBIC,
    "nearest": Image.Resampling.NEAREST,
}
_CV2_NAMES = {
    cv2.INTER_AREA: "INTER_AREA",
    cv2.INTER_LINEAR: "INTER_LINEAR",
    cv2.INTER_CUBIC: "INTER_CUBIC",
    cv2.INTER_NEAREST: "INTER_NEAREST",
}


@dataclass(frozen=True)
class ResizePad:
    """The transform's parameters: what a preprocess stage is keyed by."""

    size: int
    fill: tuple[int, int, int]
    interpolation: str = "bilinear"
    implementation: str = "cv2"

    def scaled_shape(self, height: int, width: int) -> tuple[int, int]:
        scale = min(self.size / height, self.size / width)
        return int(height * scale), int(width * scale)

    def library_interpolation(self, height: int, width: int) -> str:
        """The library's own name for the filter used on a frame of this shape."""
        if self.implementation == "pil":
            return f"PIL.Image.{_PIL[self.interpolation].name}"
        return f"cv2.{_CV2_NAMES[self._cv2_flag(height, width)]}"

    def _cv2_flag(self, height: int, width: int) -> int:
        downscale = self.scaled_shape(height, width)[0] < height
        return (_CV2 if downscale else _CV2_UP)[self.interpolation]

    def function(self) -> Callable[[np.ndarray], np.ndarray]:
        """The transform as a function of an RGB uint8 HWC frame."""
        if self.interpolation not in _PIL:
            raise ValueError(f"unknown interpolation {self.interpolation!r}")
        if self.implementation == "pil":
            return self._pil
        if self.implementation == "cv2":
            return self._cv2
        raise ValueError(f"unknown preprocessing implementation {self.implementation!r}")

    def _cv2(self, frame: np.ndarray) -> np.ndarray:
        """Resize, then pad right and bottom with the fill: `copyMakeBorder` writes each pixel
        once (filling a whole canvas first, then pasting, wrote the content area twice)."""
        h, w = frame.shape[:2]
        sh, sw = self.scaled_shape(h, w)
        content = cv2.resize(frame, (sw, sh), interpolation=self._cv2_flag(h, w))
        return cv2.copyMakeBorder(
            content, 0, self.size - sh, 0, self.size - sw, cv2.BORDER_CONSTANT, value=self.fill
        )

    def _pil(self, frame: np.ndarray) -> np.ndarray:
        h, w = frame.shape[:2]
        sh, sw = self.scaled_shape(h, w)
        canvas = Image.new("RGB", (self.size, self.size), color=self.fill)
        canvas.paste(Image.fromarray(frame).resize((sw, sh), _PIL[self.interpolation]))
        return np.asarray(canvas)
