"""What to evaluate: (service, configuration) pairs, and which of them share pixels.

Lossless configurations (on-vehicle, raw, PNG) of one model and placement feed the model the
same pixels, so one of them (raw before PNG, then by id) is run and the others inherit its
detections. JPEG configurations, and configurations scored from saved detections, stand alone.
"""

from __future__ import annotations

import hashlib
import importlib
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy.typing as npt

from evaluator.datasets import Frame
from evaluator.errors import EvalInputError
from evaluator.storage import codec_is_lossless, file_sha256
from models.catalog import (
    Catalog,
    CatalogError,
    Configuration,
    Service,
    config_matches,
    config_patterns,
    load_catalog,
)


class Detector(Protocol):
    """What a factory returns for one (service, configuration): the configuration's whole
    data path (preprocess, encode, decode, inference) on one frame.

    `num_classes` must equal the dataset's category count; class k is the dataset's k-th
    category (by id). The call takes an RGB uint8 (H, W, 3) frame and returns (K, 6)
    `[x1, y1, x2, y2, score, class_id]` in the frame's own (original) pixels.
    """

    num_classes: int

    def __call__(self, frame: Frame, /) -> npt.ArrayLike: ...


DetectorFactory = Callable[[Service, Configuration], Detector]


@dataclass(frozen=True)
class EvalConfig:
    """A (service, configuration) to score; `evaluated_as` is the configuration whose
    detections it takes (itself, or the lossless sibling it inherits from)."""

    service: str
    config: str
    evaluated_as: str
    lossless: bool
    saved: str | None = None
    """A COCO results JSON that replaces running the model."""

    @property
    def evaluated(self) -> bool:
        return self.evaluated_as == self.config


@dataclass(frozen=True)
class Request:
    """Everything that decides a run's results: what `--shard` outputs are checked against
    before they are reused or merged (`fingerprint`)."""

    dataset: str
    configs: tuple[EvalConfig, ...]
    images: str | None = None
    factory: str | None = None
    """`module:function` returning a `DetectorFactory`'s detectors (importable by workers);
    None: the pipelines fold (evaluator.fold) with `checkpoints` on `device`."""
    catalog: str | None = None
    checkpoints: Mapping[str, str] = field(default_factory=dict)
    """Model key -> weights file for the pipelines fold (the others get random weights)."""
    device: str = "cpu"
    max_frames: int | None = None
    inputs: Mapping[str, str] = field(default_factory=dict)
    """Digests of the saved detection files and of the catalog."""

    def fingerprint(self) -> str:
        doc = asdict(self)
        doc["inputs"] = dict(sorted(self.inputs.items()))
        doc["checkpoints"] = dict(sorted(self.checkpoints.items()))
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()

    def inherits(self) -> dict[str, str]:
        return {
            f"{c.service}/{c.config}": f"{c.service}/{c.evaluated_as}"
            for c in self.configs
            if not c.evaluated
        }


def load_factory(spec: str) -> DetectorFactory:
    """Import `module:function`: the caller's detector factory (e.g. the pipelines fold)."""
    module, _, name = spec.partition(":")
    if not module or not name:
        raise EvalInputError(f"--factory {spec!r}: expected module:function")
    try:
        factory = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise EvalInputError(f"--factory {spec!r}: cannot import ({exc})") from None
    if not callable(factory):
        raise EvalInputError(f"--factory {spec!r} is not callable")
    return factory


def _codec_format(catalog: Catalog, config: Configuration) -> str | None:
    return None if config.codec is None else catalog.codecs[config.codec].format


def _share(catalog: Catalog, service: str, configs: Sequence[Configuration]) -> list[EvalConfig]:
    """The lossless configurations of a model and placement take one representative's."""
    groups: dict[tuple[str, str], list[Configuration]] = {}
    out = []
    for c in configs:
        fmt = _codec_format(catalog, c)
        lossless = codec_is_lossless(fmt)
        if lossless:
            groups.setdefault((c.model, c.placement or c.side), []).append(c)
        else:
            out.append(EvalConfig(service, c.id, c.id, False))
    for members in groups.values():
        rank = {"raw": 0, "png": 1}
        lead = min(members, key=lambda c: (rank.get(_codec_format(catalog, c) or "", -1), c.id))
        out.extend(EvalConfig(service, c.id, lead.id, True) for c in members)
    return sorted(out, key=lambda c: c.config)


def plan_request(
    dataset: str,
    services: Sequence[str],
    *,
    images: str | None = None,
    factory: str | None = None,
    catalog_path: str | None = None,
    configs_glob: str = "*",
    detections: Mapping[str, str] | None = None,
    max_frames: int | None = None,
    checkpoints: Mapping[str, str] | None = None,
    device: str = "cpu",
) -> Request:
    """The configurations to score on `services`: the catalog's and those with saved
    detections (`detections`: config -> results JSON). The catalog's run through `factory`,
    or by default through the pipelines fold with `checkpoints` (model key -> file); given
    only saved detections (no factory, no checkpoint), no model runs."""
    saved = dict(detections or {})
    weights = dict(checkpoints or {})
    inputs = {f"detections:{c}": file_sha256(p) for c, p in saved.items() if _exists(p)}
    if missing := [p for p in saved.values() if not _exists(p)]:
        raise EvalInputError(f"{missing[0]}: no such detections file")
    if factory is not None and weights:
        raise EvalInputError("--checkpoint is for the default pipelines fold, not --factory")
    if bad := [f"{k}={p}" for k, p in weights.items() if not _exists(p)]:
        raise EvalInputError(f"--checkpoint {bad[0]}: no such file")
    inputs |= {f"checkpoint:{k}": file_sha256(p) for k, p in weights.items()}
    try:
        patterns = config_patterns(configs_glob)
    except CatalogError as exc:
        raise EvalInputError(str(exc)) from None
    configs: list[EvalConfig] = []
    if factory is not None or weights or not saved:
        try:
            catalog = load_catalog(catalog_path)
            pairs = catalog.select(services, configs_glob)
        except CatalogError as exc:
            raise EvalInputError(str(exc)) from None
        inputs["catalog"] = catalog.sha256
        if unknown := sorted(set(weights) - set(catalog.models)):
            raise EvalInputError(
                f"--checkpoint {unknown[0]}: no model {unknown[0]!r} in the catalog"
            )
        for service in services:
            run = [c for s, c in pairs if s.name == service and c.id not in saved]
            configs += _share(catalog, service, run)
    for config, path in sorted(saved.items()):
        if not config_matches(config, patterns):
            raise EvalInputError(
                f"--detections {config}: not matched by --configs {configs_glob!r}"
            )
        configs += [EvalConfig(s, config, config, False, path) for s in services]
    return Request(
        dataset=dataset,
        configs=tuple(configs),
        images=images,
        factory=factory,
        catalog=catalog_path,
        checkpoints=weights,
        device=device,
        max_frames=max_frames,
        inputs=inputs,
    )


def _exists(path: str) -> bool:
    return Path(path).is_file()


def random_weight_models(request: Request) -> list[str]:
    """Model keys the default pipelines fold runs with random weights (no `--checkpoint`):
    their mAP is meaningless."""
    if request.factory is not None:
        return []
    catalog = load_catalog(request.catalog)
    run = {(c.service, c.config) for c in request.configs if c.evaluated and c.saved is None}
    models = {
        config.model
        for name in {s for s, _ in run}
        for config in catalog.services[name].configurations
        if (name, config.id) in run
    }
    return sorted(models - set(request.checkpoints))


def describe(request: Request) -> dict[str, Any]:
    """The request as output metadata records it."""
    return {
        "random_weights": random_weight_models(request),
        "dataset": request.dataset,
        "factory": request.factory or "pipelines fold (evaluator.fold)",
        "catalog": request.catalog,
        "checkpoints": dict(request.checkpoints),
        "device": request.device,
        "max_frames": request.max_frames,
        "inputs": dict(request.inputs),
        "fingerprint": request.fingerprint(),
    }
