"""`turbo-profile` end to end on a tiny catalog: the file it writes, resume, bad input."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from formats.atomic import atomic_output
from formats.digest import file_sha256
from formats.errors import FormatError
from formats.profile import (
    SCHEMA_VERSION,
    SIZE_OPS,
    checkpoint_path,
    read_profile,
    samples_path,
    sidecar_files,
)
from profiler.cli import main
from profiler.stats import summarize

TINY = str(Path(__file__).parent / "data" / "tiny_catalog.toml")
FAST = ["--catalog", TINY, "--samples", "4", "--warmup", "1", "--quiet", "--threads", "1"]


def _write_frames(d: Path, width: int, height: int) -> Path:
    rng = np.random.default_rng(0)
    base = cv2.resize(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8), (width, height))
    for i in range(2):
        cv2.imwrite(str(d / f"f{i}.png"), np.roll(base, 7 * i, axis=1))
    return d


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory) -> Path:
    """Frames of the tiny catalog's `front` service (320x240)."""
    return _write_frames(tmp_path_factory.mktemp("frames"), 320, 240)


@pytest.fixture(scope="module")
def side_dir(tmp_path_factory) -> Path:
    """Frames of the tiny catalog's `side` service (320x160)."""
    return _write_frames(tmp_path_factory.mktemp("side"), 320, 160)


@pytest.fixture(scope="module")
def both(frames_dir, side_dir) -> list[str]:
    """--frames for both services of the tiny catalog, each at its own size."""
    return ["--frames", f"front={frames_dir}", "--frames", f"side={side_dir}"]


@pytest.fixture(scope="module")
def profile_all(tmp_path_factory, both) -> Path:
    out = tmp_path_factory.mktemp("p") / "cpu.parquet"
    assert main([*FAST, *both, "--out", str(out)]) == 0
    return out


def test_profile_file_is_complete_and_versioned(profile_all):
    prof = read_profile(profile_all)
    meta = prof.meta
    assert meta["kind"] == "profile" and meta["schema_version"].startswith("1.")
    assert meta["device"]["class"] == "cpu" and meta["role"] == "all"
    status = meta["status"]
    assert (status["complete"], status["stopped"]) == (True, None)
    assert {"build_and_warm_up", "rounds", "payloads"} <= set(status["phases_s"])
    assert sum(status["phases_s"].values()) <= status["elapsed_s"]
    assert {"torch", "effdet", "timm", "opencv-python-headless"} <= set(
        meta["environment"]["packages"]
    )
    assert len(meta["catalog"]["sha256"]) == 64 and len(meta["frames"]["sha256"]) == 64
    # 2 services x (1 vehicle + 1 cloud model x 2 placements x 3 codecs)
    assert len(prof.configurations) == 2 * 7
    ex = meta["executions"]
    assert ex["naive"] > ex["executed"] > 0
    timed = [r for r in prof.stages.values() if r["op"] not in SIZE_OPS]
    assert all(r["n"] == 4 and r["warmup"] == 1 for r in timed)
    # executed: the runs the stage rows stand for; naive: the same per configuration
    assert ex["executed"] == sum(r["n"] + r["warmup"] for r in timed)
    assert ex["naive"] == sum(
        prof.stages[ref["stage_id"]]["n"] + prof.stages[ref["stage_id"]]["warmup"]
        for c in prof.configurations
        for ref in c["stages"]
    )
    assert ex["ratio"] == pytest.approx(ex["naive"] / ex["executed"])
    # what changes inference time on CUDA is recorded
    numerics = meta["harness"]["numerics"]
    assert numerics["input_dtype"] == "float32"
    assert numerics["input_memory_format"] == "contiguous (NCHW)"
    for key in (
        "cudnn_allow_tf32",
        "cuda_matmul_allow_tf32",
        "cudnn_benchmark",
        "cudnn_deterministic",
    ):
        assert isinstance(numerics[key], bool), key
    assert meta["schema_version"] == SCHEMA_VERSION == "1.4.0"
    assert meta["harness"]["rounds"]["interleaved"] is True
    assert meta["harness"]["rounds"]["count"] >= 4 and meta["harness"]["adaptive"] is None
    assert meta["preprocess"]["implementation"] == "cv2"
    assert set(meta["preprocess"]["filters"]) == {
        r["stage_id"] for r in timed if r["op"] == "preprocess"
    }
    assert {"cudnn", "opencv_threads", "torch_threads"} <= set(meta["environment"])
    # random weights with the tiny catalog's default head (no num_classes there)
    params = json.loads(prof.stages["infer/c0"]["params"])
    assert (params["weights"], params["num_classes"]) == ("random", 90)
    # 2 frames per source: far from the 459 a payload P99 claim needs
    payloads = [r for r in prof.stages.values() if r["op"] == "payload"]
    assert payloads and all(r["enough_for_p99"] is False for r in payloads)
    # every stage a configuration names has a row (role all)
    for c in prof.configurations:
        for ref in c["stages"]:
            assert ref["stage_id"] in prof.stages
        assert c["payload"] is None or c["payload"] in prof.stages


def test_rows_record_dependence_frames_interference_and_resources(profile_all):
    prof = read_profile(profile_all)
    samples = prof.samples().to_pandas()
    for sid, row in prof.stages.items():
        assert 1 <= row["n_effective"] <= row["n"]
        g = samples[samples["stage_id"] == sid]
        assert row["distinct_frames"] == len(set(zip(g["source"], g["frame"], strict=True)))
        if row["op"] in SIZE_OPS:
            assert row["bits_p99_upper"] is None  # 2 frames: no bound
            continue
        assert row["content_dependent"] is (row["op"] in ("encode", "decode"))
        assert 0.0 <= row["others_cpu_share"] <= 1.0
        # every stage ran once per round, in rounds 0, 1, ...
        assert sorted(g["round"]) == sorted(set(g["round"]))
    rounds = samples.dropna(subset=["round"]).groupby("round")["stage_id"].nunique()
    timed = [r for r in prof.stages.values() if r["op"] not in SIZE_OPS]
    # A round holds every stage of its attempt: the stages kept from the first attempt share
    # rounds 0..3, those kept from a second one (on a busy machine) later rounds.
    records = prof.meta["interference"]["stages"].values()
    first = sum(1 for record in records if record["kept"] == 0)
    assert rounds.max() <= len(timed) and (first == 0 or rounds.loc[0] == first)
    resources = prof.meta["resources"]["stages"]
    assert set(resources) == {r["stage_id"] for r in timed if r["op"] == "infer"}
    for sid, res in resources.items():
        memory, energy = res["peak_memory"], res["energy"]
        # growth of the peak resident set: 0 where the allocator reused freed memory
        assert memory["value"] >= 0 and "VmHWM" in memory["source"]
        assert prof.stages[sid]["peak_memory_bytes"] == int(memory["value"])
        # this machine has no readable energy counter: unavailable, with the reason
        assert (energy["joules_per_run"] is None) == (energy["unavailable"] is not None)
        assert prof.stages[sid]["energy_j"] == energy["joules_per_run"]


def test_payload_sizes(profile_all):
    prof = read_profile(profile_all)
    raw_image = prof.stages["payload/raw/image@front"]
    assert raw_image["bits_p99"] == 320 * 240 * 3 * 8
    assert prof.stages["payload/raw/image@side"]["bits_p99"] == 320 * 160 * 3 * 8
    assert prof.stages["payload/raw/input192@front"]["bits_p99"] == 192 * 192 * 3 * 8
    jpeg = prof.stages["payload/jpeg90/image@front"]
    assert 0 < jpeg["bits_p99"] < raw_image["bits_p99"]


def test_samples_name_each_frame_by_source(profile_all):
    prof = read_profile(profile_all)
    samples = prof.samples().to_pandas()
    n_frames = {s["name"]: s["n_frames"] for s in prof.meta["frames"]["sources"]}
    assert n_frames == {"front": 2, "side": 2}
    for sid, row in prof.stages.items():
        g = samples[samples["stage_id"] == sid]
        if row["op"] == "infer":  # inference cycles over the frames of every source
            assert set(g["source"]) == {"front", "side"}
        else:
            assert set(g["source"]) == {row["source"]}
        for source, frames in g.groupby("source")["frame"]:
            assert set(frames) <= set(range(n_frames[source]))
    infer = samples[samples["stage_id"] == "infer/c0"]
    assert list(zip(infer["source"], infer["frame"], strict=True)) == [
        ("front", 0),
        ("front", 1),
        ("side", 0),
        ("side", 1),
    ]


def test_cloud_detection_records_what_travels_back(profile_all):
    """A cloud configuration's result is the detector's output per frame, 100 x 6 float32
    (what `turbo-curves build --charge-download` adds to the upload); on the vehicle, none."""
    prof = read_profile(profile_all)
    for c in prof.configurations:
        if c["side"] == "vehicle":
            assert c["result"] is None
            continue
        row = prof.stages[c["result"]]
        assert c["result"] == f"result/{c['model']}@{c['service']}"
        assert row["op"] == "result" and row["bits_p99"] == row["bits_max"] == 100 * 6 * 32


def test_a_1_0_0_profile_is_still_read(profile_all, tmp_path):
    copy = tmp_path / "old.parquet"
    table = pq.read_table(profile_all)
    meta = json.loads(table.schema.metadata[b"turbo"]) | {"schema_version": "1.0.0"}
    pq.write_table(table.replace_schema_metadata({b"turbo": json.dumps(meta)}), copy)
    assert read_profile(copy).stages.keys() == read_profile(profile_all).stages.keys()


def test_raw_samples_recompute_the_statistics(profile_all):
    prof = read_profile(profile_all)
    samples = prof.samples().to_pandas()
    for sid, row in prof.stages.items():
        g = samples[samples["stage_id"] == sid]
        if row["op"] in SIZE_OPS:
            assert np.percentile(g["bits"], 99) == pytest.approx(row["bits_p99"])
        else:
            assert len(g) == row["n"]
            assert np.percentile(g["time_ns"] / 1e6, 99) == pytest.approx(row["p99_ms"])
            g = g.sort_values("index")
            again = summarize(g["time_ns"].to_numpy(), unit="ns").to("ms")
            assert again.n_effective == row["n_effective"]


def test_tampered_samples_are_detected(profile_all, tmp_path):
    import shutil

    for p in (profile_all, samples_path(profile_all)):
        shutil.copy(p, tmp_path / p.name)
    copy = tmp_path / profile_all.name
    table = pq.read_table(samples_path(copy))
    pq.write_table(table.slice(1), samples_path(copy))
    with pytest.raises(FormatError, match="digest"):
        read_profile(copy).samples()


def test_roles_and_filters(tmp_path, frames_dir):
    out = tmp_path / "v.parquet"
    args = [*FAST, "--frames", str(frames_dir), "--role", "vehicle", "--services", "front"]
    assert main([*args, "--configs", "c0-input-*", "--out", str(out)]) == 0
    prof = read_profile(out)
    ops = {r["op"] for r in prof.stages.values()}
    assert ops == {"preprocess", "encode", "payload"}
    assert {c["config"] for c in prof.configurations} == {
        "c0-input-raw",
        "c0-input-png",
        "c0-input-jpeg90",
    }


def test_list_configs_json(capsys):
    assert main(["--list-configs", "--json", "--configs", "ed4-input-*"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == 5 * 6
    assert {r["config"] for r in rows} == {
        f"ed4-input-{c}" for c in ("raw", "png", "jpeg95", "jpeg90", "jpeg75", "jpeg50")
    }


def test_summary_json(tmp_path, side_dir, capsys):
    out = tmp_path / "s.parquet"
    args = [*FAST, "--frames", str(side_dir), "--services", "side", "--json", "--out", str(out)]
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["profile"] == str(out)
    assert report["statistic"] == "p99_upper"
    assert {c["config"] for c in report["configurations"]} >= {"v0-vehicle", "c0-image-png"}
    assert all(s["p99_ms"] is not None for s in report["stages"] if s["bits_p99"] is None)
    # 4 samples on 2 frames: every row is weak and says why
    assert all(s["weak"] for s in report["stages"])
    assert all(c["weak"] for c in report["configurations"])


def test_budget_stops_cleanly_and_resume_completes(tmp_path, both, monkeypatch):
    import profiler.runner as runner

    # No re-measurement (whatever this machine's load): the kept samples are the first ones.
    monkeypatch.setattr(runner, "interfered", lambda _evidence: None)
    out = tmp_path / "b.parquet"
    args = [*FAST, *both, "--out", str(out), "--samples", "60"]
    assert main([*args, "--budget", "2.0"]) == 0
    partial = read_profile(out)
    assert partial.meta["status"]["complete"] is False
    assert partial.meta["status"]["stopped"] == "budget"
    timed = [r for r in partial.stages.values() if r["op"] not in SIZE_OPS]
    assert all(1 <= r["n"] < 60 for r in timed)  # rows are what each stage measured
    assert all(r["others_cpu_share"] is not None for r in timed)  # and what ran beside them
    counts = [r["n"] for r in timed]
    assert not counts or max(counts) - min(counts) <= 1  # rounds: every stage once in each
    # executions count what the rows stand for, not what the plan would have run
    assert partial.meta["executions"]["executed"] == sum(r["n"] + r["warmup"] for r in timed)
    ckpt = checkpoint_path(out)
    assert ckpt.is_file()
    kept = pq.read_table(ckpt).to_pandas()
    assert main([*args, "--resume"]) == 0
    full = read_profile(out)
    assert full.meta["status"]["complete"] is True
    assert not ckpt.exists()
    assert all(r["n"] == 60 for r in full.stages.values() if r["op"] not in SIZE_OPS)
    samples = full.samples().to_pandas()
    for sid, g in kept.groupby("stage_id"):  # resumed where they stopped, frames continued
        final = samples[samples.stage_id == sid].sort_values("index")
        np.testing.assert_array_equal(final["time_ns"].to_numpy()[: len(g)], g["time_ns"])
        np.testing.assert_array_equal(final["frame"].to_numpy()[: len(g)], g["frame"])
        assert (np.diff(final["round"].to_numpy()) > 0).all()


def test_checkpoint_weights_are_loaded_and_recorded(tmp_path, both):
    import torch

    from models import create_model

    weights = tmp_path / "c0.pth"
    torch.save(create_model("tf_efficientdet_d0", input_size=192).bench.model.state_dict(), weights)
    out = tmp_path / "w.parquet"
    args = [*FAST, *both, "--out", str(out), "--role", "cloud"]
    assert main([*args, "--configs", "c0-input-raw", "--checkpoint", f"c0={weights}"]) == 0
    prof = read_profile(out)
    meta = prof.meta
    assert meta["checkpoints"]["c0"]["format"] == "effdet-state-dict"
    assert meta["checkpoints"]["c0"]["sha256"] == file_sha256(weights)
    # The weights are identified by content, not by path (and so is the resume fingerprint).
    params = json.loads(prof.stages["infer/c0"]["params"])
    assert params["weights"] == file_sha256(weights)
    assert params["num_classes"] == 90


def test_interrupted_write_leaves_no_profile(tmp_path, monkeypatch):
    target = tmp_path / "p.parquet"
    target.write_bytes(b"previous")

    def fail(*_a, **_k):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt), atomic_output(target) as tmp:
        tmp.write_bytes(b"half")
        fail()
    assert target.read_bytes() == b"previous"
    assert [p.name for p in tmp_path.iterdir()] == ["p.parquet"]


def test_resume_refuses_a_checkpoint_of_other_settings(tmp_path, both, capsys):
    out = tmp_path / "r.parquet"
    args = [*FAST, *both, "--out", str(out)]
    assert main([*args, "--samples", "60", "--budget", "0.2"]) == 0
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main([*args, "--samples", "5", "--resume"])
    assert exc.value.code == 2
    assert "other settings" in capsys.readouterr().err


def _expect_usage_error(argv: list[str], capsys, needle: str, out: Path) -> None:
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("turbo-profile: error:"), err
    assert needle in err[0]
    assert not out.exists() and not sidecar_files(out)
    assert not checkpoint_path(out).exists()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--device", "tpu"], "unknown device"),
        (["--device", "h100"], "needs CUDA"),
        (["--device", "orin"], "needs CUDA"),
        (["--device", "cuda:0"], "needs CUDA"),
        (["--configs", "nothing-*"], "matches no configuration"),
        (["--services", "rear"], "unknown service"),
        (["--samples", "0"], "--samples"),
        (["--warmup", "-1"], "--warmup"),
        (["--budget", "0"], "--budget"),
        (["--budget", "inf"], "--budget must be a finite number"),
        (["--budget", "nan"], "--budget must be a finite number"),
        (["--budget=-inf"], "--budget must be a finite number"),
        (["--builtin-frames", "0"], "--builtin-frames"),
        (["--services", "front,front"], "service front named twice"),
        (["--frames", "/nonexistent/frames"], "/nonexistent/frames"),
        (["--checkpoint", "c0=/nonexistent.pth"], "does not exist"),
        (["--checkpoint", "zz=/nonexistent.pth"], "no model 'zz'"),
        (["--catalog", "/nonexistent.toml"], "cannot read"),
        (["--precision", "some"], "expected a fraction like 5% or 0.05"),
        (["--precision", "150%"], "must lie between 0 and 100%"),
        (["--precision", "0"], "must lie between 0 and 100%"),
        (["--max-samples", "918"], "give --precision too"),
        (["--precision", "5%", "--max-samples", "0"], "--max-samples must be at least 1"),
    ],
)
def test_bad_input_exits_2_and_writes_nothing(argv, needle, tmp_path, capsys):
    _expect_usage_error(
        ["--catalog", TINY, "--samples", "2", *argv], capsys, needle, tmp_path / "x.parquet"
    )


def test_empty_and_unreadable_frames(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    _expect_usage_error(
        ["--catalog", TINY, "--frames", str(empty)], capsys, str(empty), tmp_path / "x.parquet"
    )
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "broken.png").write_bytes(b"not a png")
    _expect_usage_error(
        ["--catalog", TINY, "--frames", str(bad)], capsys, "broken.png", tmp_path / "y.parquet"
    )


@pytest.mark.parametrize(
    ("snippet", "needle"),
    [
        ('[models.c0]\narchitecture = "tf_efficientdet_d9"', "unknown architecture"),
        ('[codecs.jpeg90]\nformat = "jpeg"\nquality = 101', "outside 1-100"),
        ('[codecs.png]\nformat = "webp"', "unknown format"),
    ],
)
def test_bad_catalog(tmp_path, capsys, snippet, needle):
    text = Path(TINY).read_text()
    header = snippet.splitlines()[0]
    start = text.index(header)
    end = text.index("\n\n", start)
    catalog = tmp_path / "cat.toml"
    catalog.write_text(text[:start] + snippet + text[end:])
    _expect_usage_error(["--catalog", str(catalog)], capsys, needle, tmp_path / "x.parquet")


def test_frames_of_another_size_are_refused(tmp_path, frames_dir, capsys):
    # One 320x240 folder for both services: `side` (320x160) needs its own.
    _expect_usage_error(
        ["--catalog", TINY, "--frames", str(frames_dir)],
        capsys,
        f"frames in {frames_dir} are 320x240, service side is 320x160 "
        "(give it its own folder with SERVICE=DIR)",
        tmp_path / "x.parquet",
    )


def _d0_weights(path: Path, **overrides) -> Path:
    import torch

    from models import create_model

    net = create_model("tf_efficientdet_d0", input_size=192, **overrides).bench.model
    torch.save(net.state_dict(), path)
    return path


def test_a_bad_checkpoint_is_refused_before_anything_is_measured(tmp_path, both, capsys):
    import torch

    from models import create_model

    d1 = tmp_path / "d1.pth"
    torch.save(create_model("tf_efficientdet_d1", input_size=192).bench.model.state_dict(), d1)
    _expect_usage_error(
        [*FAST, *both, "--checkpoint", f"c0={d1}"],
        capsys,
        "does not fit tf_efficientdet_d0",
        tmp_path / "x.parquet",
    )
    pickled = tmp_path / "pickled.pth"
    torch.save({"state_dict": {}, "args": argparse.Namespace(lr=0.1)}, pickled)
    _expect_usage_error(
        [*FAST, *both, "--checkpoint", f"c0={pickled}"],
        capsys,
        "cannot be read: Unsupported global: GLOBAL argparse.Namespace",
        tmp_path / "y.parquet",
    )


def _catalog_with(tmp_path: Path, model: str, line: str) -> Path:
    text = Path(TINY).read_text()
    header = f"[models.{model}]\n"
    catalog = tmp_path / "catalog.toml"
    catalog.write_text(text.replace(header, header + line + "\n", 1))
    return catalog


def test_catalog_num_classes_builds_the_head_and_checks_weights(tmp_path, frames_dir, capsys):
    catalog = _catalog_with(tmp_path, "c0", "num_classes = 5")
    args = [*FAST, "--catalog", str(catalog), "--frames", str(frames_dir), "--services", "front"]
    args += ["--role", "cloud", "--configs", "c0-input-raw"]
    out = tmp_path / "n.parquet"
    assert main([*args, "--out", str(out)]) == 0
    params = json.loads(read_profile(out).stages["infer/c0"]["params"])
    assert (params["num_classes"], params["weights"]) == (5, "random")
    coco = _d0_weights(tmp_path / "coco.pth")  # effdet's 90-class head
    capsys.readouterr()
    _expect_usage_error(
        [*args, "--checkpoint", f"c0={coco}"], capsys, "has 90 classes", tmp_path / "x.parquet"
    )
    five = _d0_weights(tmp_path / "five.pth", num_classes=5)
    out5 = tmp_path / "five.parquet"
    assert main([*args, "--checkpoint", f"c0={five}", "--out", str(out5)]) == 0
    assert read_profile(out5).meta["checkpoints"]["c0"]["num_classes"] == 5


def test_out_must_be_a_writable_file(tmp_path, capsys):
    folder = tmp_path / "taken.parquet"
    folder.mkdir()
    with pytest.raises(SystemExit) as exc:
        main(["--catalog", TINY, "--samples", "2", "--out", str(folder)])
    assert exc.value.code == 2
    assert "is a directory" in capsys.readouterr().err
    blocker = tmp_path / "file"
    blocker.write_text("")
    _expect_usage_error(
        ["--catalog", TINY, "--samples", "2"],
        capsys,
        f"{blocker} is not a directory",
        blocker / "sub" / "x.parquet",
    )


def test_a_failed_write_is_one_line(tmp_path, frames_dir, capsys, monkeypatch):
    import errno

    from profiler import api

    out = tmp_path / "full.parquet"

    def disk_full(path, *_args, **_kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(api, "write_profile", disk_full)
    argv = [*FAST, "--frames", str(frames_dir), "--services", "front", "--role", "vehicle"]
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--configs", "c0-input-raw", "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"turbo-profile: error: {out}: No space left on device"
    assert not out.exists()


def test_a_stale_checkpoint_needs_resume(tmp_path, frames_dir, capsys):
    out = tmp_path / "stale.parquet"
    args = [*FAST, "--frames", str(frames_dir), "--services", "front", "--out", str(out)]
    args += ["--role", "vehicle", "--configs", "v0-vehicle", "--samples", "3000"]
    assert main([*args, "--budget", "0.2"]) == 0
    ckpt = checkpoint_path(out)
    before = {p: p.read_bytes() for p in (out, samples_path(out), ckpt)}
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"turbo-profile: error: an unfinished run's checkpoint exists at {ckpt}: pass --resume "
        "to continue it, or delete it"
    ]
    assert {p: p.read_bytes() for p in before} == before  # nothing written


def test_resume_without_a_checkpoint_starts_fresh(tmp_path, frames_dir, capsys):
    out = tmp_path / "fresh.parquet"
    args = [*FAST, "--frames", str(frames_dir), "--services", "front", "--out", str(out)]
    assert main([*args, "--role", "vehicle", "--configs", "c0-input-raw", "--resume"]) == 0
    assert f"no checkpoint at {checkpoint_path(out)}: starting fresh" in capsys.readouterr().err
    assert read_profile(out).meta["status"]["complete"] is True


def test_a_budget_spent_in_the_warmup_reports_and_keeps_nothing(tmp_path, frames_dir):
    out = tmp_path / "w.parquet"
    args = [*FAST, "--frames", str(frames_dir), "--services", "front", "--role", "vehicle"]
    args += ["--configs", "v0-vehicle", "--warmup", "20000", "--budget", "0.3"]
    assert main([*args, "--out", str(out)]) == 0
    prof = read_profile(out)
    assert prof.meta["status"]["stopped"] == "budget"
    assert [r["op"] for r in prof.stages.values()] == []  # v0-vehicle has no payload
    assert prof.meta["executions"]["executed"] == 0
    assert pq.read_table(checkpoint_path(out)).num_rows == 0  # measured again on resume
    assert prof.meta["resources"]["stages"] == {}  # no peak memory of a warm-up cut short


def test_resume_fingerprint_follows_weight_content_and_thread_pools(tmp_path, frames_dir, capsys):
    weights = _d0_weights(tmp_path / "c0.pth")
    out = tmp_path / "f.parquet"
    args = [*FAST, "--frames", str(frames_dir), "--services", "front", "--out", str(out)]
    args += ["--role", "cloud", "--configs", "c0-image-raw", "--samples", "3000"]
    args += ["--checkpoint", f"c0={weights}"]
    assert main([*args, "--budget", "0.2"]) == 0
    _d0_weights(weights)  # new random weights at the same path
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main([*args, "--resume"])
    assert exc.value.code == 2
    assert "other settings" in capsys.readouterr().err
    checkpoint_path(out).unlink()
    assert main([*args, "--budget", "0.2"]) == 0
    threads = cv2.getNumThreads()
    with pytest.raises(SystemExit) as exc:  # --threads sizes OpenCV's pool too
        main([*args, "--resume", "--threads", "2"])
    assert cv2.getNumThreads() == threads  # restored after the run
    assert exc.value.code == 2
    assert "other settings" in capsys.readouterr().err


def test_a_forced_device_class_warns_and_is_recorded(tmp_path, frames_dir, capsys, monkeypatch):
    from profiler import api
    from profiler import device as devices
    from profiler.device import resolve_device

    class A100:
        version = "12.8"

        def count(self) -> int:
            return 1

        def name(self, _index: int) -> str:
            return "NVIDIA A100-SXM4-80GB"

        def uuid(self, _index: int) -> None:
            return None

    def on_an_a100(spec: str, force: bool = False):
        # profile the forced class on the CPU: the class check is what is under test
        info = resolve_device(spec, force=force, cuda=A100(), nvml=None, root=tmp_path)
        return replace(info, torch_device="cpu")

    monkeypatch.setattr(api, "resolve_device", on_an_a100)
    # this machine has no GPU; the early check (before torch) looks for NVIDIA device files
    monkeypatch.setattr(devices, "nvidia_trace", lambda root="/": "/dev/nvidia0")
    out = tmp_path / "d.parquet"
    argv = [*FAST, "--frames", str(frames_dir), "--services", "front", "--role", "vehicle"]
    argv += ["--configs", "c0-input-raw", "--device", "h100-sxm", "--out", str(out)]
    _expect_usage_error(argv[:-2], capsys, "class 'cuda', not 'h100-sxm'", out)
    assert main([*argv, "--force"]) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if "A100" in line]
    assert warnings == [
        "turbo-profile: warning: --device h100-sxm forced on cpu 'NVIDIA A100-SXM4-80GB' "
        "(detected class 'cuda'); the profile says class 'h100-sxm', forced"
    ]
    device = read_profile(out).meta["device"]
    assert (device["class"], device["detected_class"], device["forced"]) == (
        "h100-sxm",
        "cuda",
        True,
    )


def test_builtin_frames_sets_the_sample_set_size(tmp_path):
    out = tmp_path / "b.parquet"
    argv = [*FAST, "--services", "front", "--role", "vehicle", "--configs", "c0-input-raw"]
    assert main([*argv, "--builtin-frames", "3", "--out", str(out)]) == 0
    prof = read_profile(out)
    assert prof.meta["frames"]["sources"][0]["n_frames"] == 3
    assert prof.stages["payload/raw/input192@builtin-320x240"]["n"] == 3


def test_profile_api_logs_through_its_callback_and_restores_threads(tmp_path, frames_dir, capsys):
    import torch

    from profiler.api import ProfileRequest, profile

    request = ProfileRequest.from_args(
        catalog=TINY,
        role="vehicle",
        services=["front"],
        configs="c0-input-raw",
        frames=[str(frames_dir)],
        samples=2,
        warmup=0,
        threads=1 if torch.get_num_threads() > 1 else 2,
        out=str(tmp_path / "api.parquet"),
    )
    threads = torch.get_num_threads()
    notes: list[str] = []
    result = profile(request, progress=False, log=notes.append)
    assert torch.get_num_threads() == threads
    assert result.run.meta["environment"]["torch_threads"] == request.threads
    assert any("fewer than the 459" in n for n in notes)
    assert capsys.readouterr().err == ""


# --- trust: interference, device state, CPU time, frames provenance --------------------


def test_profile_records_cpu_time_device_state_and_interference(profile_all):
    prof = read_profile(profile_all)
    meta = prof.meta
    samples = prof.samples().to_pylist()
    timed = [s for s in samples if s["time_ns"] is not None]
    assert timed and all(s["cpu_ns"] is not None and s["cpu_ns"] >= 0 for s in timed)
    assert all(s["cpu_ns"] is None for s in samples if s["bits"] is not None)
    state = meta["device"]["state"]
    assert set(state) == {"start", "end"}
    for when in state.values():
        assert all(v is not None or k in when["unavailable"] for k, v in when["values"].items())
    assert "state" not in json.dumps(meta["device"]["requested"])
    interference = meta["interference"]
    threads = interference["threads"]
    assert {"torch_intra_op", "torch_inter_op", "opencv", "affinity", "pinned"} == set(threads)
    assert threads["torch_intra_op"] == threads["opencv"] == 1  # --threads 1: both pools
    assert {"before", "after", "thresholds"} <= set(interference)
    stages = interference["stages"]
    rows = {sid: r for sid, r in prof.stages.items() if r["op"] not in SIZE_OPS}
    assert set(stages) == set(rows)
    for sid, record in stages.items():
        assert rows[sid]["interfered"] is (record["interfered"] is not None)
        assert rows[sid]["others_cpu_share"] == record["others_share"]
        kept = record["attempts"][record["kept"]]
        assert kept["n"] == rows[sid]["n"] and kept["others_share"] == record["others_share"]
        # measured again exactly when the first attempt was judged interfered
        assert (record["remeasured"] is None) == (len(record["attempts"]) == 1)
        assert (record["slowdown_p99"] is None) == (len(record["attempts"]) == 1)
    assert meta["harness"]["p99_upper_confidence"] == 0.99
    assert all(r["interfered"] is None for r in prof.stages.values() if r["op"] in SIZE_OPS)


def test_frames_record_provenance(profile_all, frames_dir):
    sources = {s["name"]: s for s in read_profile(profile_all).meta["frames"]["sources"]}
    front = sources["front"]
    assert front["stand_in"] is False
    prov = front["provenance"]
    assert prov["kind"] == "folder" and prov["files"] == 2 and len(prov["sha256"]) == 64
    assert prov["path"] == str(frames_dir.resolve())


def test_builtin_frames_are_stand_ins_and_payload_n_is_shown(tmp_path, capsys):
    out = tmp_path / "b.parquet"
    args = [*FAST, "--services", "side", "--builtin-frames", "2", "--role", "vehicle"]
    assert main([*args, "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "fewer than the 459 a P99 over frames needs" in captured.err
    assert "not driving frames" in captured.err
    assert "(stand-in frames)" in captured.out
    (source,) = read_profile(out).meta["frames"]["sources"]
    assert source["stand_in"] is True and source["provenance"]["kind"] == "builtin"
    assert main([*args, "--json", "--out", str(tmp_path / "j.parquet")]) == 0
    report = json.loads(capsys.readouterr().out)
    sent = [c for c in report["configurations"] if c["payload_n"] is not None]
    assert sent and all(c["payload_n"] == 2 and c["payload_stand_in"] for c in sent)


class _Meter:
    """OthersMeter on a machine where others take `share` of the CPUs (first attempt, then the
    second): the real one attributes, this one only answers."""

    shares: ClassVar[list[float]] = []

    def __init__(self, cpus=None) -> None:
        self.cpus = (0,)
        self.share_now = self.shares.pop(0)

    def add(self, stage: str, wall_ns: int) -> None:
        return None

    def tick(self, *, force: bool = False) -> None:
        return None

    def carry(self, stage: str, others_ns: float, wall_ns: int) -> None:
        return None

    def totals(self, stage: str) -> tuple[float, int]:
        return 0.0, 0

    def share(self, stage: str) -> float:
        return self.share_now


@pytest.mark.parametrize(("second", "kept"), [(0.02, 1), (0.9, 0)])
def test_an_interfered_stage_is_measured_again_and_the_quieter_kept(
    tmp_path, frames_dir, monkeypatch, second, kept
):
    import profiler.runner as runner

    monkeypatch.setattr(_Meter, "shares", [0.6, second])
    monkeypatch.setattr(runner, "OthersMeter", _Meter)
    out = tmp_path / "i.parquet"
    args = [*FAST, "--frames", str(frames_dir), "--services", "front", "--role", "vehicle"]
    assert main([*args, "--configs", "v0-vehicle", "--out", str(out)]) == 0
    prof = read_profile(out)
    stages = prof.meta["interference"]["stages"]
    assert stages
    for sid, record in stages.items():
        assert "60%" in record["remeasured"] and len(record["attempts"]) == 2
        assert record["kept"] == kept and record["others_share"] == [0.6, second][kept]
        # the kept attempt's judgement (this machine's load may still starve a host stage)
        by_others = (record["interfered"] or "").startswith("other processes")
        assert by_others is (kept == 0)
        assert prof.stages[sid]["interfered"] is (record["interfered"] is not None)
        assert prof.stages[sid]["slowdown"] == record["slowdown_p99"] > 0


def test_cpus_pins_the_run_and_bad_lists_are_refused(tmp_path, frames_dir, capsys):
    import os

    before = os.sched_getaffinity(0)
    out = tmp_path / "c.parquet"
    args = [*FAST, "--frames", str(frames_dir), "--services", "front", "--role", "vehicle"]
    first = min(before)
    assert main([*args, "--cpus", str(first), "--out", str(out)]) == 0
    threads = read_profile(out).meta["interference"]["threads"]
    assert threads["pinned"] == str(first) and threads["affinity"] == [first]
    assert os.sched_getaffinity(0) == before  # restored after the run
    capsys.readouterr()
    for bad in ("x", "3-1", "100000"):
        with pytest.raises(SystemExit) as exc:
            main([*args, "--cpus", bad, "--out", str(tmp_path / "bad.parquet")])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("turbo-profile: error: --cpus") and err.count("\n") == 1
    assert not (tmp_path / "bad.parquet").exists()


def test_summary_totals_are_what_the_build_uses(profile_all, tmp_path):
    """Per configuration, the summary's vehicle and cloud times and payload are the sums a
    build at the default statistic takes from the same profile."""
    from curves import Bundle
    from curves.cli import main as curves_main
    from profiler.api import ProfileResult, summary
    from profiler.runner import ProfileRun

    accuracy = tmp_path / "acc.csv"
    lines = ["service,config,accuracy,source"]
    for service in ("front", "side"):
        lines += [f"{service},v0,0.3,assumed", f"{service},c0,0.4,assumed"]
        lines += [f"{service},c0-{p}-jpeg90,0.35,assumed" for p in ("image", "input")]
    accuracy.write_text("\n".join(lines) + "\n")
    out = tmp_path / "b.zip"
    argv = ["build", "--vehicle-profile", str(profile_all), "--accuracy", str(accuracy)]
    assert curves_main([*argv, "--allow-weak", "--rtt", "0:100:50", "-o", str(out)]) == 0
    built = {(r["service"], r["config"]): r for r in Bundle.load(out).configurations.to_pylist()}
    prof = read_profile(profile_all)
    run = ProfileRun(pq.read_table(profile_all), prof.samples(), prof.meta)
    report = summary(ProfileResult(profile_all, run))
    assert report["statistic"] == "p99_upper" == Bundle.load(out).manifest["statistic"]
    assert len(built) == len(report["configurations"]) == 14
    for c in report["configurations"]:
        row = built[c["service"], c["config"]]
        assert c["vehicle_ms"] == pytest.approx(row["t_vehicle_ms"], rel=1e-12)
        assert c["cloud_ms"] == pytest.approx(row["t_cloud_ms"], rel=1e-12)
        assert c["payload_mbit"] * 1e6 == pytest.approx(row["size_bits"], rel=1e-12)


def test_cpus_size_the_thread_pools_unless_threads_say_otherwise(tmp_path):
    import os

    from profiler.api import ProfileRequest

    first = min(os.sched_getaffinity(0))
    out = str(tmp_path / "p.parquet")
    assert ProfileRequest.from_args(cpus=str(first), out=out).threads == 1
    assert ProfileRequest.from_args(cpus=str(first), threads=3, out=out).threads == 3
    assert ProfileRequest.from_args(out=out).threads is None  # torch's and OpenCV's own


def test_adaptive_sampling_stops_a_stage_at_a_check(tmp_path, frames_dir):
    """With --precision, stages stop at the first check where the claim and the precision
    hold, or (content-dependent over 2 frames: hopeless) at the first check; the bound is at the
    check's share of the error and the metadata says so."""
    from profiler.stats import adaptive_checks, check_confidence

    out = tmp_path / "a.parquet"
    args = [*FAST, "--frames", str(frames_dir), "--services", "front", "--role", "vehicle"]
    args += ["--configs", "c0-input-jpeg90", "--warmup", "0", "--precision", "50%"]
    assert main([*args, "--max-samples", "1836", "--out", str(out)]) == 0
    prof = read_profile(out)
    adaptive = prof.meta["harness"]["adaptive"]
    assert adaptive["checks"] == list(adaptive_checks(1836)) == [918, 1836]
    assert adaptive["check_confidence"] == pytest.approx(check_confidence(2))
    timed = {sid: r for sid, r in prof.stages.items() if r["op"] not in SIZE_OPS}
    (encode,) = (r for r in timed.values() if r["op"] == "encode")
    assert encode["n"] == 918 and encode["requested"] == 1836  # 2 frames: stopped, weak
    assert encode["distinct_frames"] == 2 and encode["content_dependent"]
    assert all(r["n"] in (918, 1836) for r in timed.values())
