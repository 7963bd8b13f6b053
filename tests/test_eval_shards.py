"""Scale: shards merged equal a single run, an interrupted run resumes, Ray runs shards."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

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


def test_threads_apply_inside_each_shard_and_are_restored(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import torch

    from evaluator import api

    seen: list[int] = []
    real = api.evaluate_shard

    def spy(*args: Any, **kwargs: Any) -> Any:
        seen.append(torch.get_num_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(api, "evaluate_shard", spy)
    _, args = _dataset(tmp_path)
    before = torch.get_num_threads()
    want = 1 if before > 1 else 2
    out = tmp_path / "acc.parquet"
    assert main([*args, "--shards", "2", "--threads", str(want), "-o", str(out)]) == 0
    assert seen == [want, want] and torch.get_num_threads() == before
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        main([*args, "--threads", "0", "-o", str(tmp_path / "never.parquet")])
    assert info.value.code == 2
    assert "argument --threads: must be at least 1, got 0" in capsys.readouterr().err
    assert not (tmp_path / "never.parquet").exists()


@pytest.mark.ray
def test_ray_backend_runs_shards_as_tasks(tmp_path: Path) -> None:
    _, args = _dataset(tmp_path)
    local, ray = tmp_path / "local.parquet", tmp_path / "ray.parquet"
    assert main([*args, "--shards", "2", "-o", str(local)]) == 0
    ray_run = [*args, "--shards", "2", "--backend", "ray", "--threads", "1", "-o", str(ray)]
    assert main(ray_run) == 0
    assert _tables(ray) == _tables(local)
