"""`turbo-profile` end to end on a tiny catalog: the file it writes, resume, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from profiler import storage
from profiler.cli import main
from profiler.runner import checkpoint_path

TINY = str(Path(__file__).parent / "data" / "tiny_catalog.toml")
FAST = ["--catalog", TINY, "--samples", "4", "--warmup", "1", "--quiet"]


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("frames")
    rng = np.random.default_rng(0)
    base = cv2.resize(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8), (320, 240))
    for i in range(2):
        cv2.imwrite(str(d / f"f{i}.png"), np.roll(base, 7 * i, axis=1))
    return d


@pytest.fixture(scope="module")
def profile_all(tmp_path_factory, frames_dir) -> Path:
    out = tmp_path_factory.mktemp("p") / "cpu.parquet"
    assert main([*FAST, "--frames", str(frames_dir), "--out", str(out)]) == 0
    return out


def test_profile_file_is_complete_and_versioned(profile_all):
    prof = storage.read_profile(profile_all)
    meta = prof.meta
    assert meta["kind"] == "profile" and meta["schema_version"].startswith("1.")
    assert meta["device"]["class"] == "cpu" and meta["role"] == "all"
    assert meta["status"] == {
        "complete": True,
        "stopped": None,
        "elapsed_s": pytest.approx(meta["status"]["elapsed_s"]),
    }
    assert {"torch", "effdet", "timm", "opencv-python-headless"} <= set(
        meta["environment"]["packages"]
    )
    assert len(meta["catalog"]["sha256"]) == 64 and len(meta["frames"]["sha256"]) == 64
    # 2 services x (1 vehicle + 1 cloud model x 2 placements x 3 codecs)
    assert len(prof.configurations) == 2 * 7
    ex = meta["executions"]
    assert ex["naive"] > ex["executed"] > 0
    timed = [r for r in prof.stages.values() if r["op"] != "payload"]
    assert all(r["n"] == 4 and r["warmup"] == 1 for r in timed)
    # every stage a configuration names has a row (role all)
    for c in prof.configurations:
        for ref in c["stages"]:
            assert ref["stage_id"] in prof.stages
        assert c["payload"] is None or c["payload"] in prof.stages


def test_payload_sizes(profile_all):
    prof = storage.read_profile(profile_all)
    raw_image = prof.stages["payload/raw/image@frames"]
    assert raw_image["bits_p99"] == 320 * 240 * 3 * 8
    assert prof.stages["payload/raw/input192@frames"]["bits_p99"] == 192 * 192 * 3 * 8
    jpeg = prof.stages["payload/jpeg90/image@frames"]
    assert 0 < jpeg["bits_p99"] < raw_image["bits_p99"]


def test_raw_samples_recompute_the_statistics(profile_all):
    prof = storage.read_profile(profile_all)
    samples = prof.samples().to_pandas()
    for sid, row in prof.stages.items():
        g = samples[samples["stage_id"] == sid]
        if row["op"] == "payload":
            assert np.percentile(g["bits"], 99) == pytest.approx(row["bits_p99"])
        else:
            assert len(g) == row["n"]
            assert np.percentile(g["time_ns"] / 1e6, 99) == pytest.approx(row["p99_ms"])


def test_tampered_samples_are_detected(profile_all, tmp_path):
    import shutil

    for p in (profile_all, storage.samples_path(profile_all)):
        shutil.copy(p, tmp_path / p.name)
    copy = tmp_path / profile_all.name
    table = pq.read_table(storage.samples_path(copy))
    pq.write_table(table.slice(1), storage.samples_path(copy))
    with pytest.raises(storage.ProfileFormatError, match="digest"):
        storage.read_profile(copy).samples()


def test_roles_and_filters(tmp_path, frames_dir):
    out = tmp_path / "v.parquet"
    args = [*FAST, "--frames", str(frames_dir), "--role", "vehicle", "--services", "front"]
    assert main([*args, "--configs", "c0-input-*", "--out", str(out)]) == 0
    prof = storage.read_profile(out)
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


def test_summary_json(tmp_path, frames_dir, capsys):
    out = tmp_path / "s.parquet"
    args = [*FAST, "--frames", str(frames_dir), "--services", "side", "--json", "--out", str(out)]
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["profile"] == str(out)
    assert {c["config"] for c in report["configurations"]} >= {"v0-vehicle", "c0-image-png"}
    assert all(s["p99_ms"] is not None for s in report["stages"] if s["bits_p99"] is None)


def test_budget_stops_cleanly_and_resume_completes(tmp_path, frames_dir):
    out = tmp_path / "b.parquet"
    args = [*FAST, "--frames", str(frames_dir), "--out", str(out), "--samples", "60"]
    assert main([*args, "--budget", "1.0"]) == 0
    partial = storage.read_profile(out)
    assert partial.meta["status"]["complete"] is False
    assert partial.meta["status"]["stopped"] == "budget"
    cut = [r for r in partial.stages.values() if r["op"] != "payload" and r["n"] < 60]
    assert len(cut) <= 1  # the stage the budget interrupted is reported with what it measured
    ckpt = checkpoint_path(out)
    assert ckpt.is_file()
    finished = pq.read_table(ckpt).to_pandas()
    assert main([*args, "--resume"]) == 0
    full = storage.read_profile(out)
    assert full.meta["status"]["complete"] is True
    assert not ckpt.exists()
    samples = full.samples().to_pandas()
    for sid, g in finished.groupby("stage_id"):  # resumed stages keep their original samples
        kept = samples[samples.stage_id == sid]["time_ns"].to_numpy()
        np.testing.assert_array_equal(kept, g["time_ns"].to_numpy())
    assert len(finished.stage_id.unique()) < sum(
        1 for r in full.stages.values() if r["op"] != "payload"
    )


def test_checkpoint_weights_are_loaded_and_recorded(tmp_path, frames_dir):
    import torch

    from models import create_model

    weights = tmp_path / "c0.pth"
    torch.save(create_model("tf_efficientdet_d0", input_size=192).bench.model.state_dict(), weights)
    out = tmp_path / "w.parquet"
    args = [*FAST, "--frames", str(frames_dir), "--out", str(out), "--role", "cloud"]
    assert main([*args, "--configs", "c0-input-raw", "--checkpoint", f"c0={weights}"]) == 0
    meta = storage.read_profile(out).meta
    assert meta["checkpoints"]["c0"]["format"] == "effdet-state-dict"
    assert meta["checkpoints"]["c0"]["sha256"] == storage.file_sha256(weights)


def test_interrupted_write_leaves_no_profile(tmp_path, monkeypatch):
    target = tmp_path / "p.parquet"
    target.write_bytes(b"previous")

    def fail(*_a, **_k):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt), storage.atomic_output(target) as tmp:
        tmp.write_bytes(b"half")
        fail()
    assert target.read_bytes() == b"previous"
    assert [p.name for p in tmp_path.iterdir()] == ["p.parquet"]


def test_resume_refuses_a_checkpoint_of_other_settings(tmp_path, frames_dir, capsys):
    out = tmp_path / "r.parquet"
    args = [*FAST, "--frames", str(frames_dir), "--out", str(out)]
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
    assert not out.exists() and not storage.samples_path(out).exists()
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
        (["--frames", "/nonexistent/frames"], "/nonexistent/frames"),
        (["--checkpoint", "c0=/nonexistent.pth"], "does not exist"),
        (["--checkpoint", "zz=/nonexistent.pth"], "no model 'zz'"),
        (["--catalog", "/nonexistent.toml"], "cannot read"),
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
