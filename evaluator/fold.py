"""The default detector factory: each (service, configuration)'s pipeline
(`pipelines.pipeline`) folded over a frame (`pipelines.fold`), so a configuration is scored on
exactly the data path the profiler times: JPEG configurations see decoded JPEG pixels.

Weights come through the profiler's loader (`models.efficientdet.detector.load_checkpoint`:
effdet `.pth` state dicts and the TURBO authors' Lightning `.ckpt`, the same normalisation
rule); a model without a checkpoint gets random weights with the dataset's class count (its
mAP is meaningless). A checkpoint, or a catalog `num_classes`, whose class count is not the
dataset's is refused before any model is built.

**Class ids, the one place they are mapped**: effdet numbers its classes from 1 (0 is the
background), so model class c is the dataset's (c-1)-th category by id, which is what a
`Detector` returns as class id c-1 (`evaluator.scoring.from_boxes` then maps it to the
category id). For Waymo v2 that makes model class c the Waymo type c-1.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

import numpy as np
import numpy.typing as npt

from evaluator.datasets import Frame
from evaluator.errors import EvalInputError
from evaluator.plan import DetectorFactory
from models.catalog import Catalog, Configuration, Service
from models.efficientdet.checkpoints import CheckpointError, CheckpointInfo
from pipelines import Op, Options, Pipeline, fold, make_ops, pipeline
from pipelines.detection import model_config


def read_checkpoints(catalog: Catalog, paths: Mapping[str, str]) -> dict[str, CheckpointInfo]:
    """Read each model key's checkpoint and check it fits the catalog model, as the profiler
    does (`profiler.api.ProfileRequest.read_checkpoints`); EvalInputError if not."""
    from models.efficientdet.detector import load_checkpoint

    infos = {}
    for key, path in sorted(paths.items()):
        if key not in catalog.models:
            raise EvalInputError(f"--checkpoint {key}={path}: no model {key!r} in the catalog")
        if not Path(path).is_file():
            raise EvalInputError(f"--checkpoint {key}={path}: no such file")
        try:
            _, _, infos[key] = load_checkpoint(model_config(catalog.models[key]), path)
        except CheckpointError as exc:
            raise EvalInputError(str(exc)) from None
    return infos


def sized_catalog(
    catalog: Catalog, weights: Mapping[str, CheckpointInfo], categories: int
) -> Catalog:
    """The catalog with every model's class count checked against the dataset's: a
    checkpoint's or a catalog `num_classes` must equal it (EvalInputError); a random-weight
    model without one is built with the dataset's."""
    models = dict(catalog.models)
    for key, model in catalog.models.items():
        config = model_config(model)
        info = weights.get(key)
        if info is not None:
            found, origin = info.num_classes, f"checkpoint {info.path}"
        elif config.fixed_num_classes:
            found, origin = config.num_classes, f"catalog {catalog.path} num_classes"
        else:
            overrides = {**model.overrides, "num_classes": categories}
            models[key] = replace(model, overrides=overrides)
            continue
        if found != categories:
            raise EvalInputError(
                f"model {key}: {origin} has {found} classes, the dataset {categories}"
            )
    return replace(catalog, models=models)


def check_device(device: str) -> None:
    """EvalInputError unless `device` names a torch device this machine has."""
    import torch

    try:
        found = torch.device(device)
    except RuntimeError as exc:
        raise EvalInputError(f"--device {device!r}: {exc}") from None
    if found.type == "cuda" and not torch.cuda.is_available():
        raise EvalInputError(f"--device {device!r}: torch sees no CUDA device here")
    if found.type not in ("cpu", "cuda"):
        raise EvalInputError(f"--device {device!r}: use cpu or cuda[:N]")


class FoldDetector:
    """One (service, configuration) as a `evaluator.plan.Detector`: its pipeline folded over
    a frame. Ops are shared between detectors (one model per model key and device), and built
    on the first frame."""

    def __init__(self, pipe: Pipeline, ops: dict[str, Op], num_classes: int, device: str):
        self.pipe, self.ops, self.num_classes, self.device = pipe, ops, num_classes, device

    def __call__(self, frame: Frame, /) -> npt.NDArray[np.float64]:
        missing = [s for s in self.pipe.steps if s.spec.id not in self.ops]
        try:
            self.ops.update(make_ops(missing, self.device))
        except CheckpointError as exc:  # e.g. the file changed since it was read
            raise EvalInputError(str(exc)) from None
        out = np.asarray(fold(self.pipe, frame, self.ops), np.float64).reshape(-1, 6)
        out = out[out[:, 4] > 0]  # effdet pads to 100 rows with zeros
        out[:, 5] -= 1  # effdet class c (from 1) -> the dataset's category c-1 (module doc)
        return out


def fold_factory(
    catalog: Catalog,
    weights: Mapping[str, CheckpointInfo],
    categories: int,
    device: str = "cpu",
    implementation: str = "cv2",
) -> DetectorFactory:
    """The default factory: configuration pipelines folded over frames (module doc).
    EvalInputError for a torch device this machine does not have."""
    check_device(device)
    sized = sized_catalog(catalog, weights, categories)
    options = Options(implementation, weights)
    ops: dict[str, Op] = {}

    def factory(service: Service, config: Configuration) -> FoldDetector:
        pipe = pipeline(sized, service, config, service.name, options)
        return FoldDetector(pipe, ops, categories, device)

    return factory


__all__ = ["FoldDetector", "check_device", "fold_factory", "read_checkpoints", "sized_catalog"]
