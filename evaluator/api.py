"""Run an evaluation: shards (each one atomic, reused when an interrupted run resumes),
local or on Ray, then their merge into the two output files."""

from __future__ import annotations

import contextlib
import shutil
import signal
import threading
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from evaluator.datasets import Dataset, Shard, iter_pixels, load_dataset
from evaluator.errors import EvalInputError
from evaluator.plan import Detector, EvalConfig, Request, describe, load_factory
from evaluator.results import (
    ShardData,
    boxes_table,
    detections_table,
    merge_shards,
    perframe_rows,
    read_shard,
    write_outputs,
    write_shard,
)
from evaluator.scoring import Detections, Scorer, empty_detections, from_boxes, read_results_json
from evaluator.storage import atomic_dir
from formats.documents import load_json
from formats.errors import FormatError
from formats.progress import Progress, grow
from formats.progress import progress as show_progress
from models.catalog import load_catalog

BACKENDS = ("local", "ray")


def _detectors(request: Request, dataset: Dataset) -> dict[tuple[str, str], Detector]:
    """One detector per evaluated (service, configuration) that runs a model, class count
    checked before any frame is run: the `--factory`'s, or by default the pipelines fold."""
    run = [c for c in request.configs if c.evaluated and c.saved is None]
    if not run:
        return {}
    catalog = load_catalog(request.catalog)
    if request.factory is None:
        from evaluator.fold import fold_factory, read_checkpoints

        weights = read_checkpoints(catalog, request.checkpoints)
        factory = fold_factory(catalog, weights, len(dataset.categories), request.device)
    else:
        factory = load_factory(request.factory)
    out = {}
    names = [x.name for x in dataset.categories]
    for c in run:
        service = catalog.services[c.service]
        config = next(x for x in service.configurations if x.id == c.config)
        detector = factory(service, config)
        if detector.num_classes != len(dataset.categories):
            raise EvalInputError(
                f"{c.service}/{c.config}: the model has {detector.num_classes} classes, the "
                f"dataset {len(dataset.categories)} ({', '.join(names)})"
            )
        out[c.service, c.config] = detector
    return out


def _saved(request: Request, dataset: Dataset) -> dict[tuple[str, str], Detections]:
    """Saved detections of the shard's frames, per (service, configuration)."""
    out = {}
    service_of = {f.image_id: f.service for f in dataset.frames}
    for path in sorted({c.saved for c in request.configs if c.saved}):
        try:
            data = load_json(Path(path).read_bytes(), path)
        except OSError as exc:
            raise EvalInputError(f"{path}: not a readable COCO results JSON ({exc})") from None
        except FormatError as exc:
            raise EvalInputError(f"{exc} (not a COCO results JSON)") from None
        dets = read_results_json(path, data)
        ids = set(dets[:, 0].astype(np.int64).tolist())
        if unknown := ids - dataset.all_image_ids:
            raise EvalInputError(
                f"{path}: detections name image ids not in the dataset, e.g. {min(unknown)}"
            )
        cats = set(dets[:, 6].astype(np.int64).tolist()) - {c.id for c in dataset.categories}
        if cats:
            raise EvalInputError(f"{path}: detections name unknown categories {sorted(cats)}")
        for c in request.configs:
            if c.saved == path:
                mine = [i for i, s in service_of.items() if s == c.service]
                out[c.service, c.config] = dets[np.isin(dets[:, 0].astype(np.int64), mine)]
    return out


def evaluate_shard(request: Request, shard: Shard, progress: Progress | None = None) -> ShardData:
    """Detect and score the shard's frames: each frame is decoded once, and each evaluated
    configuration of its service runs on it."""
    services = sorted({c.service for c in request.configs})
    full = load_dataset(request.dataset, request.images, max_frames=request.max_frames, shard=shard)
    frames = tuple(f for f in full.frames if f.service in services)
    boxes = full.boxes.take(np.isin(full.boxes.image_id, [f.image_id for f in frames]))
    dataset = replace(full, frames=frames, boxes=boxes)
    detectors = _detectors(request, dataset)
    evaluated = _saved(request, dataset)
    found: dict[tuple[str, str], list[Detections]] = {k: [] for k in detectors}
    category_ids = [c.id for c in dataset.categories]
    wanted = [f for f in dataset.frames if any(k[0] == f.service for k in detectors)]
    if progress is not None:  # a shard's frames are known once it is read
        grow(progress, len(dataset.frames))
    for frame, pixels in iter_pixels(wanted):
        for (service, config), detector in detectors.items():
            if service == frame.service:
                origin = f"{service}/{config} on {frame.label}"
                found[service, config].append(
                    from_boxes(frame.image_id, detector(pixels), category_ids, origin)
                )
        if progress is not None:
            progress.update(1)
    for key, parts in found.items():
        evaluated[key] = np.concatenate(parts) if parts else empty_detections()
    if progress is not None:
        progress.update(len(dataset.frames) - len(wanted))
    configs = [(c.service, c.config, c.evaluated_as) for c in request.configs]
    meta = {
        "fingerprint": request.fingerprint(),
        "dataset": describe(request),
        "dataset_kind": dataset.kind,
        "dataset_digest": dataset.digest,
        "categories": [{"id": c.id, "name": c.name} for c in dataset.categories],
        "shard_index": shard.index,
        "shard_count": shard.count,
        "skipped": dataset.skipped.to_dict(),
        "inherits": request.inherits(),
    }
    table = perframe_rows(dataset, evaluated, configs, Scorer(dataset.coco_truth()))
    return ShardData(meta, table, detections_table(evaluated), boxes_table(dataset.boxes))


def run_shard(
    request: Request,
    shard: Shard,
    folder: str | Path,
    progress: Progress | None = None,
    threads: int | None = None,
) -> Path:
    """Evaluate one shard into `folder/<shard name>/`, atomically, with torch on `threads`
    CPU threads (None: torch's default); reuse it when it is there from the same request (an
    interrupted run resumes). Threads change how fast, not what: they are not in the request."""
    target = Path(folder) / shard.name
    if target.exists():
        done = read_shard(target)
        if done.meta.get("fingerprint") != request.fingerprint():
            raise EvalInputError(
                f"{target}: a shard of another run (other dataset, configurations or inputs); "
                "remove the work folder"
            )
        if progress is not None:
            n = len(set(done.frames.column("image_id").to_pylist()))
            grow(progress, n)
            progress.update(n)
        return target
    from pipelines.threads import torch_threads  # torch: `run` needs the profile extra

    with torch_threads(threads):
        data = evaluate_shard(request, shard, progress)
    with atomic_dir(target) as tmp:
        write_shard(tmp, data)
    return target


def _shard_task(request: Request, shard: Shard, folder: str, threads: int | None) -> Path:
    """`run_shard` in a Ray worker (no progress bar there)."""
    return run_shard(request, shard, folder, threads=threads)


def _run_ray(
    request: Request, shards: Sequence[Shard], work: Path, threads: int | None
) -> list[Path]:
    """Shards as Ray tasks on a local instance (2 CPUs, no dashboard)."""
    import ray

    handler = signal.getsignal(signal.SIGTERM)
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    if handler is not None and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, handler)  # ray.init sets its own: keep the toolkit's
    try:
        task = ray.remote(_shard_task)
        pending = [task.remote(request, s, str(work), threads) for s in shards]
        paths = []
        with show_progress(len(pending), desc="shards", unit="shard") as bar:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                paths += ray.get(done)
                bar.update(len(done))
        return paths
    finally:
        ray.shutdown()


def evaluate(
    request: Request,
    accuracy_path: str | Path,
    perframe_path: str | Path,
    *,
    shards: int = 1,
    backend: str = "local",
    work: str | Path | None = None,
    keep_work: bool = False,
    progress: bool = True,
    threads: int | None = None,
) -> dict[str, Any]:
    """All shards, then the merge: the accuracy table and the per-frame table. `threads`:
    torch's CPU threads in each shard (`run_shard`)."""
    if backend not in BACKENDS:
        raise EvalInputError(f"unknown backend {backend!r}: use {', '.join(BACKENDS)}")
    if shards < 1:
        raise EvalInputError(f"--shards must be at least 1, got {shards}")
    folder = Path(work) if work is not None else Path(f"{accuracy_path}.work")
    parts = [Shard(i, shards) for i in range(shards)]
    made = [f for f in (folder, *folder.parents) if not f.exists()]
    if made:  # marked as this command's, so that a run resuming in it removes it too
        folder.mkdir(parents=True)
        (folder / WORK_MARK).touch()
    before = {p.name for p in folder.iterdir()}
    try:
        if backend == "ray":
            paths = _run_ray(request, parts, folder, threads)
        else:
            with show_progress(desc="frames", unit="frame", enabled=progress) as bar:
                paths = [run_shard(request, s, folder, bar, threads) for s in parts]
        merged = merge_shards([read_shard(p) for p in sorted(paths)])
        write_outputs(merged, accuracy_path, perframe_path)
    except EvalInputError:  # bad input writes nothing; an interruption keeps its shards
        _remove(folder, [p for p in parts if p.name not in before], made)
        raise
    if not keep_work:
        _remove(folder, parts, made)
    return summary(merged)


WORK_MARK = ".turbo-eval-work"
"""The file `run` leaves in a work folder it made: only such a folder is ever removed."""


def _remove(folder: Path, shards: Sequence[Shard], made: Sequence[Path]) -> None:
    """Remove the shard folders of `shards` from the work folder, then the folder if this
    command made it (its mark) and nothing else is in it, and the parents this run made that
    are empty then: never anything else, as a work folder may be one the user made, or hold
    inputs and outputs."""
    for shard in shards:
        target = folder / shard.name
        if target.is_dir() and not target.is_symlink():
            shutil.rmtree(target)
    mark = folder / WORK_MARK
    if not (mark.is_file() and [p.name for p in folder.iterdir()] == [WORK_MARK]):
        return  # the user's folder, or something else is in it
    mark.unlink()
    for path in dict.fromkeys((folder, *made)):  # innermost first
        with contextlib.suppress(OSError):  # not empty: something else was written there
            path.rmdir()


def merge(
    shard_folders: Sequence[str | Path], accuracy_path: str | Path, perframe_path: str | Path
) -> dict[str, Any]:
    merged = merge_shards([read_shard(p) for p in shard_folders])
    write_outputs(merged, accuracy_path, perframe_path)
    return summary(merged)


def summary(data: ShardData) -> dict[str, Any]:
    skipped: Mapping[str, Any] = data.meta["skipped"]
    return {
        "frames": len(set(data.frames.column("image_id").to_pylist())),
        "boxes": data.boxes.num_rows,
        "rows": data.frames.num_rows,
        "skipped_boxes": skipped,
    }


__all__ = ["EvalConfig", "evaluate", "merge", "run_shard"]
