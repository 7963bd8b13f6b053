"""Image codecs as steps use them: PNG/JPEG through cv2 (libjpeg-turbo, libpng); raw sends the
array's bytes and has no step.

Frames and model inputs are RGB; cv2's encoders take BGR (they convert to YCbCr and subsample
the chroma on that assumption), so an encode converts RGB to BGR first and a decode back: the
file is a correct image, and what a model sees after JPEG is what a correct RGB encoder's
decoder gives. The conversions are part of the timed steps, as a vehicle's would be.
"""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

from models.catalog import Codec


def _encode_params(codec: Codec) -> list[int]:
    if codec.format == "jpeg":
        return [cv2.IMWRITE_JPEG_QUALITY, int(codec.quality or 0)]
    if codec.format == "png" and codec.level is not None:
        return [cv2.IMWRITE_PNG_COMPRESSION, codec.level]
    return []  # PNG without a level: cv2's defaults, as the TURBO authors used


def encode(array: npt.NDArray[np.uint8], codec: Codec) -> npt.NDArray[np.uint8]:
    """The encoded payload of an RGB array, in the buffer cv2 returns (no copy into
    `bytes`)."""
    bgr = cv2.cvtColor(array, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(f".{codec.format}", bgr, _encode_params(codec))
    if not ok:
        raise RuntimeError(f"cv2 failed to encode {codec.key}")
    return np.asarray(buf, dtype=np.uint8)


def decode(data: npt.NDArray[np.uint8] | bytes) -> npt.NDArray[np.uint8]:
    """The RGB array of an encoded payload."""
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise RuntimeError("cv2 failed to decode a payload")
    return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
