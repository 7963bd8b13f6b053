"""Stages: the distinct operations a configuration chains, as frozen specs plus the untimed /
timed halves the harness drives.

A spec is keyed by what determines its cost (operation, parameters, frame source), never by the
configuration that uses it, so one measurement serves every configuration sharing it.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from models.catalog import Codec
from profiler.frames import FrameSet
from profiler.preprocess import ResizePad


@dataclass(frozen=True)
class StageSpec:
    """What is measured: an operation with canonical parameters on one frame source."""

    id: str
    op: str
    source: str | None
    params: tuple[tuple[str, Any], ...] = field(default=())

    @property
    def params_json(self) -> str:
        return json.dumps(dict(self.params), sort_keys=True)


def _target(size: int | None) -> str:
    return "image" if size is None else f"input{size}"


def preprocess_spec(source: str, resize: ResizePad) -> StageSpec:
    return StageSpec(
        id=f"preprocess/s{resize.size}@{source}",
        op="preprocess",
        source=source,
        params=(
            ("fill", list(resize.fill)),
            ("implementation", resize.implementation),
            ("interpolation", resize.interpolation),
            ("size", resize.size),
        ),
    )


def _codec_params(codec: Codec) -> tuple[tuple[str, Any], ...]:
    return (("format", codec.format), ("level", codec.level), ("quality", codec.quality))


def codec_spec(op: str, source: str, codec: Codec, resize: ResizePad | None) -> StageSpec:
    """An encode, decode or payload spec of the image (resize None) or of a model input."""
    size = resize.size if resize is not None else None
    target = _target(size)
    params = (*_codec_params(codec), ("codec", codec.key), ("target", target))
    if resize is not None:
        params += (("preprocess", preprocess_spec(source, resize).id),)
    return StageSpec(id=f"{op}/{codec.key}/{target}@{source}", op=op, source=source, params=params)


def infer_spec(
    model_key: str, architecture: str, input_size: int, num_classes: int, weights: str
) -> StageSpec:
    """`weights` is the SHA-256 of the loaded weights file, or "random"."""
    return StageSpec(
        id=f"infer/{model_key}",
        op="infer",
        source=None,
        params=(
            ("architecture", architecture),
            ("input_size", input_size),
            ("num_classes", num_classes),
            ("weights", weights),
        ),
    )


def _encode_params(codec: Codec) -> list[int]:
    if codec.format == "jpeg":
        return [cv2.IMWRITE_JPEG_QUALITY, int(codec.quality or 0)]
    if codec.format == "png" and codec.level is not None:
        return [cv2.IMWRITE_PNG_COMPRESSION, codec.level]
    return []  # PNG without a level: cv2's defaults, as the TURBO authors used


def encode_buffer(array: npt.NDArray[np.uint8], codec: Codec) -> npt.NDArray[np.uint8]:
    """PNG/JPEG of the RGB array as given (channel order untouched, as the authors did), in
    the buffer cv2 returns: what the encode stage times (no copy into `bytes`)."""
    ok, buf = cv2.imencode(f".{codec.format}", array, _encode_params(codec))
    if not ok:
        raise RuntimeError(f"cv2 failed to encode {codec.key}")
    return np.asarray(buf, dtype=np.uint8)


def encode(array: npt.NDArray[np.uint8], codec: Codec) -> bytes:
    """The encoded payload as bytes (untimed: what the workspace caches for decoding)."""
    return encode_buffer(array, codec).tobytes()


def decode(data: bytes) -> npt.NDArray[np.uint8]:
    out = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if out is None:
        raise RuntimeError("cv2 failed to decode a payload")
    return np.asarray(out, dtype=np.uint8)


class Workspace:
    """Untimed products shared by stages (preprocessed inputs, encoded payloads), computed once
    per frame and cached: preparing a stage never counts against its time."""

    def __init__(self, sources: Mapping[str, FrameSet]) -> None:
        self.sources = dict(sources)
        self._cache: dict[tuple[Any, ...], Any] = {}

    def _memo(self, key: tuple[Any, ...], make: Callable[[], Any]) -> Any:
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    def frame(self, source: str, i: int) -> npt.NDArray[np.uint8]:
        return self.sources[source].frames[i]

    def target(self, source: str, resize: ResizePad | None, i: int) -> npt.NDArray[np.uint8]:
        """The original frame, or its preprocessed model input."""
        if resize is None:
            return self.frame(source, i)
        fn = resize.function()
        return self._memo(("pre", source, resize, i), lambda: fn(self.frame(source, i)))

    def encoded(self, source: str, codec: Codec, resize: ResizePad | None, i: int) -> bytes:
        return self._memo(
            ("enc", source, codec, resize, i),
            lambda: encode(self.target(source, resize, i), codec),
        )

    def payload_bits(self, source: str, codec: Codec, resize: ResizePad | None, i: int) -> int:
        """Bits that cross the network for frame i: raw arrays are sent as their bytes."""
        if codec.format == "raw":
            return int(self.target(source, resize, i).nbytes) * 8
        return len(self.encoded(source, codec, resize, i)) * 8


@dataclass
class PreprocessStage:
    ws: Workspace
    source: str
    resize: ResizePad
    run: Callable[[npt.NDArray[np.uint8]], npt.NDArray[np.uint8]] = field(init=False)

    def __post_init__(self) -> None:
        self.run = self.resize.function()

    def prepare(self, frame: int) -> npt.NDArray[np.uint8]:
        return self.ws.frame(self.source, frame)


@dataclass
class EncodeStage:
    ws: Workspace
    source: str
    codec: Codec
    resize: ResizePad | None

    def prepare(self, frame: int) -> npt.NDArray[np.uint8]:
        return self.ws.target(self.source, self.resize, frame)

    def run(self, x: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
        return encode_buffer(x, self.codec)


@dataclass
class DecodeStage:
    ws: Workspace
    source: str
    codec: Codec
    resize: ResizePad | None

    def prepare(self, frame: int) -> bytes:
        return self.ws.encoded(self.source, self.codec, self.resize, frame)

    def run(self, x: bytes) -> npt.NDArray[np.uint8]:
        return decode(x)
