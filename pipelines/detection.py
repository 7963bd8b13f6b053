"""The detection task family's steps: preprocess -> [encode -> decode] -> infer.

On the vehicle: preprocess and infer. In the cloud, sending the original image (placement
`image`) or the preprocessed model input (`input`), raw or PNG/JPEG-coded: the vehicle runs
what comes before the network (preprocessing for `input`, encoding), the cloud the rest. The
payload is what the vehicle steps output. Boxes come back in model-input pixels; `restore`
maps them to the original image (effdet's scale: min(S/h, S/w), pasted at the top left). A
cloud configuration's `result` is what travels back: the detector's output as it leaves the
model, a fixed max_det x 6 float32 per frame (100 x 6: 19.2 kbit; boxes, score, class), before
any score threshold a deployment might apply.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from models.catalog import Catalog, Codec, Configuration, ModelRef, Service
from models.efficientdet.checkpoints import CheckpointError, CheckpointInfo
from models.registry import create_model, get_model_config
from pipelines.codecs import decode, encode
from pipelines.core import Op, Options, Payload, Pipeline, StageSpec, Step, register_task
from pipelines.preprocess import ResizePad

FAMILY = "detection"


def model_config(model: ModelRef) -> Any:
    """The registered config of a catalog model, with the catalog's overrides."""
    return get_model_config(model.architecture, **model.overrides)


def resize_for(model: ModelRef, implementation: str) -> ResizePad:
    cfg = model_config(model)
    return ResizePad(cfg.input_size, cfg.fill_color, cfg.interpolation, implementation)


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


def codec_spec(op: str, source: str, codec: Codec, resize: ResizePad | None) -> StageSpec:
    """An encode, decode or payload spec of the image (resize None) or of a model input."""
    target = _target(resize.size if resize is not None else None)
    params: tuple[tuple[str, Any], ...] = (
        ("format", codec.format),
        ("level", codec.level),
        ("quality", codec.quality),
        ("codec", codec.key),
        ("target", target),
    )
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


def _pure(fn: Callable[[Any], Any]) -> Callable[[str], Op]:
    """A step that needs no device: the same function whatever the device."""
    return lambda _device: Op(fn)


def _inference(model: ModelRef, info: CheckpointInfo | None) -> Callable[[str], Op]:
    """Build the detector on the device; the op copies a uint8 HWC host array there, runs
    `predict` and copies the detections back (which also waits for the device), as the
    paper's Table 1 measures it."""

    def make(device: str) -> Op:
        from models.efficientdet.detector import predict

        detector = create_model(
            model.architecture,
            checkpoint=info.path if info is not None else None,
            **model.overrides,
        )
        loaded = detector.checkpoint
        if info is not None and (loaded is None or loaded.sha256 != info.sha256):
            raise CheckpointError(f"checkpoint {info.path} changed while the run went on")
        target = torch.device(device)
        detector.to(target)

        def run(x: npt.NDArray[np.uint8]) -> torch.Tensor:
            return predict(detector, torch.from_numpy(x).to(target)).cpu()

        weights = None
        if loaded is not None:
            record = {
                "path": loaded.path,
                "sha256": loaded.sha256,
                "format": loaded.format,
                "num_classes": loaded.num_classes,
                "normalization": detector.config.normalization,
            }
            weights = (model.key, record)
        return Op(run, weights)

    return make


def _restorer(size: int) -> Callable[[Any, tuple[int, ...]], Any]:
    def restore(detections: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
        """Boxes from model-input pixels to the original image's (scores, classes kept)."""
        scale = min(size / shape[0], size / shape[1])
        out = detections.clone()
        out[..., :4] /= scale
        return out

    return restore


def detection_pipeline(
    catalog: Catalog, service: Service, config: Configuration, source: str, options: Options
) -> Pipeline:
    """The detection data path of `config` (see the module docstring)."""
    model = catalog.models[config.model]
    resize = resize_for(model, options.implementation)
    info: CheckpointInfo | None = options.weights.get(model.key)
    # The class count the model is built with: the catalog's, else the weights' own.
    classes = info.num_classes if info is not None else model_config(model).num_classes
    weights = info.sha256 if info is not None else "random"
    pre_spec = preprocess_spec(source, resize)
    preprocess = resize.function()

    def pre(side: str) -> Step:
        return Step(pre_spec, side, _pure(preprocess), describe=resize.library_interpolation)

    spec = infer_spec(model.key, model.architecture, resize.size, classes, weights)
    restore = _restorer(resize.size)
    if config.side == "vehicle":
        infer = Step(spec, "vehicle", _inference(model, info), accelerated=True)
        return Pipeline((pre("vehicle"), infer), None, restore)
    codec = catalog.codecs[str(config.codec)]
    target = resize if config.placement == "input" else None
    head = (pre("vehicle"),) if target is not None else ()
    coded: tuple[Step, ...] = ()
    if codec.format != "raw":
        coded = (
            Step(
                codec_spec("encode", source, codec, target),
                "vehicle",
                _pure(lambda x: encode(x, codec)),
            ),
            Step(codec_spec("decode", source, codec, target), "cloud", _pure(decode)),
        )
    tail = (pre("cloud"),) if target is None else ()
    infer = Step(spec, "cloud", _inference(model, info), accelerated=True)
    steps = (*head, *coded, *tail, infer)
    sent = sum(1 for step in steps if step.side == "vehicle")  # what the vehicle steps output
    payload = Payload(codec_spec("payload", source, codec, target), sent)
    result = StageSpec(
        id=f"result/{model.key}@{source}", op="result", source=source, params=spec.params
    )
    return Pipeline(steps, payload, restore, Payload(result, len(steps)))


register_task(FAMILY, detection_pipeline)
