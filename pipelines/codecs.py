"""Image codecs as steps use them: PNG/JPEG through cv2, of the RGB array as given (channel
order untouched, as the TURBO authors did); raw sends the array's bytes and has no step."""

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
    """The encoded payload in the buffer cv2 returns (no copy into `bytes`)."""
    ok, buf = cv2.imencode(f".{codec.format}", array, _encode_params(codec))
    if not ok:
        raise RuntimeError(f"cv2 failed to encode {codec.key}")
    return np.asarray(buf, dtype=np.uint8)


def decode(data: npt.NDArray[np.uint8] | bytes) -> npt.NDArray[np.uint8]:
    out = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if out is None:
        raise RuntimeError("cv2 failed to decode a payload")
    return np.asarray(out, dtype=np.uint8)
