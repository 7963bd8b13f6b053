"""Scale: shards merged equal a single run, an interrupted run resumes, Ray runs shards."""

from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from eval_fakes import results_json, simple_boxes, truth_results, write_coco

from evaluator.cli import main
from formats.tables import read_accuracy_table


def _dataset(tmp_path: Path) -> tuple[Path, list[str]]:
    ann = write_coco(
        tmp_path / "coco", simple_boxes(6), segments={i: f"s{i % 2}" for i in range(1, 7)}
    )
    a = results_json(tmp_path / "a.json", truth_results(ann, 2.0))
    b = results_json(tmp_path / "b.json", truth_results(ann, 5.0))
    return ann, ["--dataset", str(ann), "--detections", f"cfg-a={a}", "--detections", f"cfg-b={b}"]


def _tables(out: Path) -> tuple[list, list]:
    frames = pq.read_table(out.with_name(out.stem + ".frames.parquet")).to_pylist()
    return [(r.service, r.config, r.accuracy, r.note) for r in read_accuracy_table(out)], frames


def test_merge_of_shards_equals_a_single_run(tmp_path: Path) -> None:
    _, args = _dataset(tmp_path)
    single = tmp_path / "single.parquet"
    assert main([*args, "-o", str(single)]) == 0
    for i in range(3):
        assert main([*args, "--shard", f"{i}/3", "-o", str(tmp_path / "shards")]) == 0
    shards = sorted(str(p) for p in (tmp_path / "shards").iterdir())
    assert len(shards) == 3
    merged = tmp_path / "merged.parquet"
    assert main(["merge", *shards, "-o", str(merged)]) == 0
    assert _tables(merged) == _tables(single)
    assert main(["merge", *shards[:2], "-o", str(tmp_path / "part.parquet")]) == 2
    assert not (tmp_path / "part.parquet").exists()


def test_interrupted_run_resumes_from_finished_shards(tmp_path: Path) -> None:
    _, args = _dataset(tmp_path)
    out, work = tmp_path / "acc.parquet", tmp_path / "work"
    run = [*args, "--shards", "2", "--work", str(work), "-o", str(out)]
    assert main([*run, "--keep-work"]) == 0
    first = _tables(out)
    kept, lost = work / "shard-00000-of-00002", work / "shard-00001-of-00002"
    stamp = (kept / "frames.parquet").stat().st_mtime_ns
    shutil.rmtree(lost)  # as if killed before shard 1 finished
    out.unlink()
    assert main([*run, "--keep-work"]) == 0
    assert (kept / "frames.parquet").stat().st_mtime_ns == stamp  # reused, not recomputed
    assert lost.is_dir() and _tables(out) == first
    assert main(run) == 0 and not work.exists()  # removed once merged


@pytest.mark.ray
def test_ray_backend_runs_shards_as_tasks(tmp_path: Path) -> None:
    _, args = _dataset(tmp_path)
    local, ray = tmp_path / "local.parquet", tmp_path / "ray.parquet"
    assert main([*args, "--shards", "2", "-o", str(local)]) == 0
    assert main([*args, "--shards", "2", "--backend", "ray", "-o", str(ray)]) == 0
    assert _tables(ray) == _tables(local)
