"""turbo-profile against a hostile user and a flaky machine: outputs that are inputs,
unreadable checkpoints and weights, a second writer, bad arguments, Ctrl-C, and a writer
killed at each rename. Each refusal: exit code, one line, no file of the folder changed."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hostile import STOPS, assert_refused, assert_stopped, digests, run_main

import profiler.api
from formats.metadata import read_metadata, with_metadata
from formats.outputs import output_lock
from formats.profile import checkpoint_path, read_profile, samples_path, sidecar_files
from profiler.cli import main

TINY = str(Path(__file__).parent / "data" / "tiny_catalog.toml")
PROG = "turbo-profile"
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def frames(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two frames of the tiny catalog's `front` service (320x240)."""
    folder = tmp_path_factory.mktemp("frames")
    rng = np.random.default_rng(0)
    base = cv2.resize(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8), (320, 240))
    for i in range(2):
        cv2.imwrite(str(folder / f"f{i}.png"), np.roll(base, 7 * i, axis=1))
    return folder


def _args(frames: Path, out: Path) -> list[str]:
    """The smallest run: one on-vehicle configuration of one service, 4 samples."""
    return [
        "--catalog", TINY, "--samples", "4", "--warmup", "1", "--quiet", "--role", "vehicle",
        "--services", "front", "--configs", "v0-vehicle", "--frames", str(frames),
        "--out", str(out),
    ]  # fmt: skip


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory, frames: Path) -> Path:
    """A complete profile of the smallest run."""
    out = tmp_path_factory.mktemp("finished") / "p.parquet"
    assert main(_args(frames, out)) == 0
    return out


@pytest.fixture(scope="module")
def stopped(tmp_path_factory: pytest.TempPathFactory, frames: Path) -> Path:
    """The checkpoint of the smallest run, stopped by its budget before the first stage."""
    out = tmp_path_factory.mktemp("stopped") / "p.parquet"
    assert main([*_args(frames, out), "--budget", "1e-9"]) == 0
    return checkpoint_path(out)


def _checkpoint(
    path: Path, stopped: Path, finished: Path, edit: Callable[[pa.Table], pa.Table]
) -> None:
    """A checkpoint of this run (the stopped run's fingerprint) holding the finished run's
    samples, edited."""
    samples = (
        read_profile(finished)
        .samples()
        .filter(pa.compute.is_valid(pq.read_table(samples_path(finished))["time_ns"]))
    )
    meta = read_metadata(stopped, required=False)
    table = samples.select(pq.read_table(stopped).column_names).cast(pq.read_table(stopped).schema)
    pq.write_table(with_metadata(edit(table), meta), path)


def _set_column(table: pa.Table, name: str, values: list[object]) -> pa.Table:
    i = table.schema.get_field_index(name)
    return table.set_column(i, name, pa.array(values, table.schema.field(name).type))


def _weights(path: Path, content: object) -> None:
    import torch

    torch.save(content, path)


CHECKPOINT_CASES: dict[str, tuple[Callable[[Path, Path, Path], None], str]] = {
    "empty": (lambda p, s, f: p.write_bytes(b""), "not a readable Parquet file"),
    "random bytes": (
        lambda p, s, f: p.write_bytes(os.urandom(4096)),
        "not a readable Parquet file",
    ),
    "truncated": (lambda p, s, f: p.write_bytes(s.read_bytes()[:-40]), "not a readable Parquet"),
    "more samples than planned": (
        lambda p, s, f: _checkpoint(p, s, f, lambda t: pa.concat_tables([t, t])),
        "more than the 4 planned",
    ),
    "negative times": (
        lambda p, s, f: _checkpoint(
            p, s, f, lambda t: _set_column(t, "time_ns", [-5] * t.num_rows)
        ),
        "missing or negative times",
    ),
    "unknown stage": (
        lambda p, s, f: _checkpoint(
            p, s, f, lambda t: _set_column(t, "stage_id", ["infer/nope"] * t.num_rows)
        ),
        "names stage 'infer/nope', which this run does not measure",
    ),
}


@pytest.mark.parametrize("case", list(CHECKPOINT_CASES))
def test_a_bad_checkpoint_is_refused(
    case: str,
    tmp_path: Path,
    frames: Path,
    stopped: Path,
    finished: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "p.parquet"
    make, needle = CHECKPOINT_CASES[case]
    make(checkpoint_path(out), stopped, finished)
    before = digests(tmp_path)
    code, err = run_main(main, [*_args(frames, out), "--resume"], capsys)
    assert_refused(code, err, prog=f"{PROG}: error", needle=needle, folder=tmp_path, before=before)


def test_a_consistent_checkpoint_is_resumed(
    tmp_path: Path, frames: Path, stopped: Path, finished: Path
) -> None:
    out = tmp_path / "p.parquet"
    _checkpoint(checkpoint_path(out), stopped, finished, lambda t: t)
    assert main([*_args(frames, out), "--resume"]) == 0
    assert read_profile(out).meta["status"]["complete"] and not checkpoint_path(out).exists()


def _frames_parquet(w: Path) -> Path:
    path = w / "waymo.parquet"
    pq.write_table(pa.table({"x": [1]}), path)
    return path


def _scenes(folder: Path) -> Path:
    """A folder holding one scene file."""
    from profiler.scenes import generate_scene, write_scene

    folder.mkdir(exist_ok=True)
    write_scene(folder / "s.parquet", generate_scene(0))
    return folder


OUT_CASES: dict[str, tuple[Callable[[Path], list[str]], str]] = {
    "--out is the --scenes file": (
        lambda w: [
            "--scenes",
            str(_scenes(w / "scenes") / "s.parquet"),
            "--out",
            str(w / "scenes" / "s.parquet"),
        ],
        "this output is the input",
    ),
    "--out is a file of the --scenes folder": (
        lambda w: [
            "--scenes",
            str(_scenes(w / "scenes")),
            "--out",
            str(w / "scenes" / "s.parquet"),
        ],
        "this output is the input",
    ),
    "--out is a --frames file": (
        lambda w: ["--frames", str(_frames_parquet(w)), "--out", str(w / "waymo.parquet")],
        "this output is the input",
    ),
    "--out is a symlink to a --frames file": (
        lambda w: [
            "--frames",
            str(_frames_parquet(w)),
            "--out",
            str(os.symlink(w / "waymo.parquet", w / "l.parquet") or w / "l.parquet"),
        ],
        "this output is the input",
    ),
    "--out's checkpoint is a --frames file": (
        lambda w: [
            "--frames",
            str(_frames_parquet(w).rename(w / "o.checkpoint.parquet")),
            "--out",
            str(w / "o.parquet"),
        ],
        "this output is the input",
    ),
    "--out's samples sidecar is a --frames file": (
        lambda w: [
            "--frames",
            str(_frames_parquet(w).rename(w / "o.samples.parquet")),
            "--out",
            str(w / "o.parquet"),
        ],
        "this output is the input",
    ),
    "an argument error": (lambda w: ["--samples", "many"], "invalid int value"),
    "an unknown option": (lambda w: ["--no-such-option"], "unrecognized arguments"),
}


@pytest.mark.parametrize("case", list(OUT_CASES))
def test_refused(case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv, needle = OUT_CASES[case]
    args = argv(tmp_path)
    before = digests(tmp_path)
    code, err = run_main(main, ["--catalog", TINY, *args], capsys)
    assert_refused(code, err, prog=f"{PROG}: error", needle=needle, folder=tmp_path, before=before)


WEIGHT_CASES: dict[str, tuple[object, str]] = {
    "a state dict of non-tensors": (
        {"class_net.predict.conv_pw.bias": 3},
        "is a int, not a tensor",
    ),
    "state_dict a list": ({"state_dict": [1, 2]}, "state_dict is a list, not a state dict"),
    "hyper_parameters a string": ({"hyper_parameters": "d0"}, "hyper_parameters is a str"),
}


@pytest.mark.parametrize("case", list(WEIGHT_CASES))
def test_bad_weights_are_one_line(
    case: str, tmp_path: Path, frames: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    content, needle = WEIGHT_CASES[case]
    weights = tmp_path / "w.pth"
    _weights(weights, content)
    before = digests(tmp_path)
    argv = [*_args(frames, tmp_path / "p.parquet"), "--checkpoint", f"v0={weights}"]
    code, err = run_main(main, argv, capsys)
    assert_refused(code, err, prog=f"{PROG}: error", needle=needle, folder=tmp_path, before=before)


def test_a_second_writer_is_refused(
    tmp_path: Path, frames: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "p.parquet"
    with output_lock(out):
        before = digests(tmp_path)
        code, err = run_main(main, _args(frames, out), capsys)
        assert_refused(
            code, err, prog=f"{PROG}: error", needle="another process is writing it",
            folder=tmp_path, before=before,
        )  # fmt: skip


@STOPS
@pytest.mark.parametrize("kept", [False, True])
def test_ctrl_c_and_sigterm_say_what_was_kept(
    kept: bool,
    tmp_path: Path,
    frames: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    stop: Callable[..., None],
    code: int,
) -> None:
    out = tmp_path / "p.parquet"
    if kept:
        checkpoint_path(out).write_bytes(b"a checkpoint")

    monkeypatch.setattr(profiler.api, "profile", stop)
    needle = "run the same command with --resume" if kept else "nothing was written"
    argv = [*_args(frames, out), "--resume"]
    assert_stopped(main, argv, capsys, prog=PROG, needle=needle, folder=tmp_path, code=code)


# --- a writer killed at each rename -----------------------------------------------------

_KILLED_AT = textwrap.dedent(
    """
    import os, sys
    import formats.atomic
    from profiler.cli import main
    kill_at, renames = int(sys.argv[1]), []
    def hook(tmp, target):
        renames.append(target.name)
        if len(renames) == kill_at:
            os._exit(137)
    formats.atomic.BEFORE_RENAME.append(hook)
    main(sys.argv[2:])
    print(len(renames))
    """
)


def _killed_at(k: int, argv: list[str]) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-c", _KILLED_AT, str(k), *argv],
        capture_output=True, text=True, env=env, cwd=ROOT, check=False,
    )  # fmt: skip


def test_a_writer_killed_at_each_rename_leaves_old_or_new_and_resumes(
    tmp_path: Path, frames: Path
) -> None:
    out = tmp_path / "p.parquet"
    argv = _args(frames, out)
    counted = _killed_at(0, argv)  # never killed: how many renames a run makes
    assert counted.returncode == 0, counted.stderr
    renames = int(counted.stdout.strip().splitlines()[-1])
    assert renames >= 4  # checkpoints, the samples sidecar, the profile
    old = read_profile(out).samples()
    # the first checkpoint, the samples sidecar, the profile (each run costs seconds here)
    for k in sorted({1, renames - 1, renames}):
        killed = _killed_at(k, argv)
        assert killed.returncode == 137, killed.stderr
        # readers see a complete pair: the old one (the profile is renamed last)
        assert read_profile(out).samples().equals(old)
        resume = ["--resume"] if checkpoint_path(out).exists() else []
        assert main([*argv, *resume]) == 0
        new = read_profile(out)
        assert new.meta["status"]["complete"]
        old = new.samples()
        assert sidecar_files(out) == [samples_path(out)]  # the orphaned sidecar went
        assert not list(tmp_path.glob(".*.tmp")) and not checkpoint_path(out).exists()


def test_others_cpu_a_little_below_zero_resumes(
    tmp_path: Path, frames: Path, stopped: Path, finished: Path, capsys
) -> None:
    """Found in the suite: /proc/stat's ticks lag this process's own CPU time, so others' CPU
    so far can be a little below 0 when a budget stops the run; the resume took that for a
    crafted record and refused. It is a measurement, kept as measured."""
    out = tmp_path / "p.parquet"
    _checkpoint(checkpoint_path(out), stopped, finished, lambda t: t)
    meta = read_metadata(checkpoint_path(out), required=False)
    for progress in meta["stages"].values():
        progress["others_ns"] = -4e6
    table = pq.read_table(checkpoint_path(out))
    pq.write_table(with_metadata(table, meta), checkpoint_path(out))
    assert main([*_args(frames, out), "--resume"]) == 0
    assert read_profile(out).meta["status"]["complete"]


@pytest.mark.parametrize(
    "progress",
    [
        {"final": True, "record": None},
        {"final": True, "record": "x", "stopped_early": False, "others_ns": 0, "wall_ns": 0},
        {
            "final": True,
            "record": {"interfered": None, "others_share": "lots"},
            "stopped_early": False,
            "others_ns": 0.0,
            "wall_ns": 1,
        },
        {"final": False, "record": None, "stopped_early": 1, "others_ns": 0, "wall_ns": 0},
        {"final": False, "record": None, "stopped_early": False, "others_ns": None, "wall_ns": 0},
        {"final": False, "record": None, "stopped_early": False, "others_ns": 0, "wall_ns": -1},
    ],
)
def test_a_crafted_progress_record_is_refused(
    progress: dict, tmp_path: Path, frames: Path, stopped: Path, finished: Path, capsys
) -> None:
    out = tmp_path / "p.parquet"

    _checkpoint(checkpoint_path(out), stopped, finished, lambda t: t)
    meta = read_metadata(checkpoint_path(out), required=False)
    meta["stages"] = {sid: dict(progress) for sid in meta["stages"]}
    table = pq.read_table(checkpoint_path(out))
    pq.write_table(with_metadata(table, meta), checkpoint_path(out))
    before = digests(tmp_path)
    code, err = run_main(main, [*_args(frames, out), "--resume"], capsys)
    assert_refused(
        code, err, prog=f"{PROG}: error", needle="progress", folder=tmp_path, before=before
    )
