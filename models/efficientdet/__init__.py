"""EfficientDet detectors (effdet), registered by their effdet names.

This module is light (no torch, no effdet): the variants are data (`variants.INPUT_SIZES`), and
what the profiler needs to reproduce the evaluation transform (input size, mean/std, fill
colour, interpolation) and what a catalog entry may set (input size, normalisation, class
count) are here. Building, checkpoint reading and `predict` live in `detector` and
`checkpoints`, imported when a model is first built.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from models.efficientdet.variants import INPUT_SIZES
from models.registry import ModelFamily, is_int, register_family, register_model

FAMILY = "efficientdet"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

#: How a checkpoint expects its uint8 input to be normalised. The TURBO authors' training code
#: divided by the mean where the standard deviation belongs; their checkpoints expect that.
NORMALIZATIONS = ("imagenet", "mean-as-std")
#: effdet's COCO head.
COCO_CLASSES = 90


@dataclass(frozen=True)
class DetectorConfig:
    """An EfficientDet variant as the profiler sees it."""

    name: str
    input_size: int
    num_classes: int = COCO_CLASSES
    #: False: loaded weights bring their own class count; True: `num_classes` was chosen (a
    #: catalog's `num_classes`) and loaded weights must have exactly that many classes.
    fixed_num_classes: bool = False
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    interpolation: str = "bilinear"
    #: None: what the checkpoint says, else "imagenet". Resolved when the model is built.
    normalization: str | None = None
    family: str = FAMILY

    @property
    def fill_color(self) -> tuple[int, int, int]:
        """effdet's `fill_color='mean'`: the mean colour in uint8."""
        r, g, b = (round(255 * m) for m in self.mean)
        return (r, g, b)

    @property
    def norm_std(self) -> tuple[float, float, float]:
        """The divisor actually applied, per `normalization`."""
        return self.mean if self.normalization == "mean-as-std" else self.std


def check_normalization(normalization: str) -> None:
    """ValueError unless `normalization` is one of NORMALIZATIONS."""
    if normalization not in NORMALIZATIONS:
        raise ValueError(
            f"normalization {normalization!r} is not one of {', '.join(NORMALIZATIONS)}"
        )


def catalog_overrides(entry: Mapping[str, Any]) -> dict[str, Any]:
    """A catalog model entry's EfficientDet keys as `create_model` overrides (None keeps the
    architecture's own). An explicit `num_classes` is fixed: loaded weights must have exactly
    that many classes."""
    size, normalization, classes = (
        entry.get("input_size"),
        entry.get("normalization"),
        entry.get("num_classes"),
    )
    if normalization is not None:
        check_normalization(normalization)
    if size is not None and (not is_int(size) or size < 32):
        raise ValueError("input_size must be an integer >= 32")
    if classes is not None and (not is_int(classes) or classes < 1):
        raise ValueError("num_classes must be a positive integer")
    return {
        "input_size": size,
        "normalization": normalization,
        "num_classes": classes,
        "fixed_num_classes": True if classes is not None else None,
    }


def _build(config: DetectorConfig, *, checkpoint: str | None = None) -> Any:
    from models.efficientdet.detector import build_detector  # torch and effdet load here

    return build_detector(config, checkpoint=checkpoint)


def _check_weights(config: DetectorConfig, path: str) -> Any:
    from models.efficientdet.detector import load_checkpoint

    return load_checkpoint(config, path)[2]


CATALOG_KEYS = ("input_size", "normalization", "num_classes")
register_family(ModelFamily(FAMILY, CATALOG_KEYS, catalog_overrides, _check_weights))
for _name, _size in INPUT_SIZES.items():
    register_model(DetectorConfig(name=_name, input_size=_size), _build)
