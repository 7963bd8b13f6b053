"""turbo-eval against a hostile user, every subcommand: outputs that are inputs (by path,
symlink or hard link, a dataset image, a Waymo file, a shard's own table), crafted datasets,
detections, shards and per-frame tables, bad values, argument errors, Ctrl-C and SIGTERM.
Each case: exit code, one line, and no file of the folder changed (the dataset included)."""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from bundle_files import rewrite
from eval_fakes import results_json, simple_boxes, truth_results, write_coco
from hostile import STOPS, assert_refused, assert_stopped, digests, run_main
from test_eval_dynamic import _bundle, _table
from test_eval_waymo import write_waymo

import evaluator.api
from evaluator.api import WORK_MARK
from evaluator.cli import main
from evaluator.results import PERFRAME_KIND
from evaluator.storage import write_parquet
from formats.metadata import METADATA_KEY

PROG = "turbo-eval"
SHARD = "shards/shard-00000-of-00001"
DEEP = "[" * 100_000 + "]" * 100_000


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A COCO dataset and its ground truth as detections, a finished run's outputs and its
    shard, a Waymo folder, and a per-frame table with a bundle that fits it."""
    folder = tmp_path_factory.mktemp("hostile-eval")
    ann = write_coco(folder / "coco", simple_boxes())
    results_json(folder / "dets.json", truth_results(ann))
    write_waymo(folder / "waymo")
    assert main([*_run(folder), "-o", str(folder / "acc.parquet")]) == 0
    assert main([*_run(folder), "--shard", "0/1", "-o", str(folder / "shards")]) == 0
    write_parquet(folder / "dyn.frames.parquet", _table(), PERFRAME_KIND, {})
    _bundle(folder / "b.curves.zip")
    return folder


@pytest.fixture
def work(tmp_path: Path, base: Path) -> Path:
    """A fresh copy of `base`: the folder whose every file the test digests."""
    shutil.copytree(base, tmp_path / "w")
    return tmp_path / "w"


def _run(w: Path, *extra: str, dataset: str = "coco/annotations.json") -> list[str]:
    return [
        "run", "--dataset", str(w / dataset),
        "--detections", f"ed4-input-jpeg90={w / 'dets.json'}", *extra,
    ]  # fmt: skip


def _dynamic(w: Path, *extra: str, per_frame: str = "dyn.frames.parquet") -> list[str]:
    return ["dynamic", str(w / per_frame), "--bundle", str(w / "b.curves.zip"), *extra]


def _windows(w: Path, out: Path) -> list[str]:
    return ["windows", str(w / "acc.frames.parquet"), "--window", "2", "-o", str(out)]


def _link(w: Path, kind: str, target: Path) -> Path:
    link = w / f"{kind}-link.parquet"
    (os.symlink if kind == "sym" else os.link)(target, link)
    return link


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _coco(w: Path, edit: Callable[[dict[str, Any]], object], name: str = "edited.json") -> str:
    """The dataset's JSON, edited, beside it (its images are the same)."""
    doc = json.loads((w / "coco" / "annotations.json").read_text())
    edit(doc)
    _write(w / "coco" / name, json.dumps(doc))
    return f"coco/{name}"


def _dets(w: Path, edit: Callable[[list[dict[str, Any]]], object]) -> list[str]:
    dets = json.loads((w / "dets.json").read_text())
    edit(dets)
    _write(w / "dets.json", json.dumps(dets))
    return _run(w, "-o", str(w / "new.parquet"))


def _parquet(
    path: Path,
    table: Callable[[pa.Table], pa.Table] = lambda t: t,
    meta: Callable[[dict[str, Any]], object] = lambda m: None,
    raw: bytes | None = None,
) -> None:
    """Rewrite a TURBO Parquet file with its table or its `turbo` metadata edited."""
    data = pq.read_table(path)
    doc = json.loads(data.schema.metadata[METADATA_KEY])
    meta(doc)
    text = raw if raw is not None else json.dumps(doc).encode()
    pq.write_table(table(data).replace_schema_metadata({METADATA_KEY: text}), path)


def _set(table: pa.Table, name: str, values: list[Any], kind: pa.DataType) -> pa.Table:
    return table.set_column(table.schema.get_field_index(name), name, pa.array(values, kind))


def _shard(w: Path, **edits: Any) -> list[str]:
    """`merge` of the shard, its files edited first."""
    _parquet(w / SHARD / edits.pop("file", "frames.parquet"), **edits)
    return ["merge", str(w / SHARD), "-o", str(w / "merged.parquet")]


def _perframe(w: Path, command: str, **edits: Any) -> list[str]:
    """`windows` or `dynamic` of the per-frame table, edited first."""
    _parquet(w / "dyn.frames.parquet", **edits)
    if command == "windows":
        return ["windows", str(w / "dyn.frames.parquet"), "--window", "2", "-o", str(w / "x.pq")]
    return _dynamic(w, "--bandwidth", "100", "--rtt", "20")


def _waymo_without_images(w: Path) -> list[str]:
    path = w / "waymo" / "camera_image" / "part0.parquet"
    pq.write_table(pq.read_table(path).drop_columns(["[CameraImageComponent].image"]), path)
    return _run(w, "-o", str(w / "new.parquet"), dataset="waymo")


def _late_on_vehicle(w: Path, value: object) -> list[str]:
    def change(members: dict[str, bytes]) -> None:
        manifest = json.loads(members["manifest.json"])
        manifest["late_on_vehicle"] = value
        members["manifest.json"] = json.dumps(manifest).encode()

    bundle = w / "b.curves.zip"
    rewrite(bundle, w / "edited.zip", change)
    (w / "edited.zip").replace(bundle)
    return _dynamic(w, "--bandwidth", "100", "--rtt", "20")


IS_INPUT = "this output is the input"
CASES: dict[str, tuple[Callable[[Path], list[str]], str]] = {
    # outputs that are inputs, for every command that writes one
    "run -o is the dataset": (
        lambda w: _run(w, "-o", str(w / "coco" / "annotations.json")),
        IS_INPUT,
    ),
    "run -o is a --detections file": (lambda w: _run(w, "-o", str(w / "dets.json")), IS_INPUT),
    "run --per-frame is the dataset": (
        lambda w: _run(
            w, "-o", str(w / "new.parquet"), "--per-frame", str(w / "coco" / "annotations.json")
        ),
        IS_INPUT,
    ),
    "run --per-frame is a dataset image": (
        lambda w: _run(w, "-o", str(w / "new.parquet"), "--per-frame", str(w / "coco" / "1.png")),
        IS_INPUT,
    ),
    "run -o is a symlink to a --detections file": (
        lambda w: _run(w, "-o", str(_link(w, "sym", w / "dets.json"))),
        IS_INPUT,
    ),
    "run -o is a hard link to the dataset": (
        lambda w: _run(w, "-o", str(_link(w, "hard", w / "coco" / "annotations.json"))),
        IS_INPUT,
    ),
    "run -o is a Waymo file": (
        lambda w: _run(w, "-o", str(w / "waymo" / "camera_box" / "part0.parquet"), dataset="waymo"),
        IS_INPUT,
    ),
    "run -o is its --per-frame": (
        lambda w: _run(w, "-o", str(w / "x.parquet"), "--per-frame", str(w / "x.parquet")),
        "is also the output",
    ),
    "run --work is its -o": (
        lambda w: _run(w, "-o", str(w / "acc.parquet"), "--work", str(w / "acc.parquet")),
        "is also the output",
    ),
    "run --shard -o holds a shard of another run": (
        lambda w: _run(w, "--max-frames", "2", "--shard", "0/1", "-o", str(w / "shards")),
        "a shard of another run",
    ),
    "merge -o is a shard's own file": (
        lambda w: ["merge", str(w / SHARD), "-o", str(w / SHARD / "frames.parquet")],
        IS_INPUT,
    ),
    "merge -o is a shard": (lambda w: ["merge", str(w / SHARD), "-o", str(w / SHARD)], IS_INPUT),
    "merge -o is its --per-frame": (
        lambda w: ["merge", str(w / SHARD), "-o", str(w / "m.pq"), "--per-frame", str(w / "m.pq")],
        "is also the output",
    ),
    "windows -o is its per-frame table": (
        lambda w: _windows(w, w / "acc.frames.parquet"),
        IS_INPUT,
    ),
    "windows -o is a symlink to its per-frame table": (
        lambda w: _windows(w, _link(w, "sym", w / "acc.frames.parquet")),
        IS_INPUT,
    ),
    "windows -o is a hard link to its per-frame table": (
        lambda w: _windows(w, _link(w, "hard", w / "acc.frames.parquet")),
        IS_INPUT,
    ),
    "dynamic -o is its per-frame table": (
        lambda w: _dynamic(
            w, "--bandwidth", "100", "--rtt", "20", "-o", str(w / "dyn.frames.parquet")
        ),
        IS_INPUT,
    ),
    "dynamic -o is its bundle": (
        lambda w: _dynamic(w, "--bandwidth", "100", "--rtt", "20", "-o", str(w / "b.curves.zip")),
        IS_INPUT,
    ),
    # crafted datasets and detections
    "run a --catalog that is not TOML": (
        lambda w: _run(w, "-o", str(w / "n.pq"), "--catalog", str(_write(w / "c.toml", "x = ["))),
        "not valid TOML",
    ),
    "run a --catalog nested 100,000 deep": (
        lambda w: _run(
            w, "-o", str(w / "n.pq"), "--catalog", str(_write(w / "c.toml", f"x = {DEEP}"))
        ),
        "nested deeper than 64",
    ),
    "run a COCO file nested 100,000 deep": (
        lambda w: _run(w, "-o", str(w / "n.pq"), dataset=str(_write(w / "deep.json", DEEP))),
        "nested deeper than 64",
    ),
    "run detections nested 100,000 deep": (
        lambda w: _run(_write(w / "dets.json", DEEP).parent, "-o", str(w / "n.pq")),
        "nested deeper than 64",
    ),
    "run duplicate COCO category ids": (
        lambda w: _run(
            w,
            "-o",
            str(w / "n.pq"),
            dataset=_coco(w, lambda d: d["categories"].append({"id": 1, "name": "twice"})),
        ),
        "category id 1 given twice",
    ),
    "run a COCO image id of 1.5": (
        lambda w: _run(
            w, "-o", str(w / "n.pq"), dataset=_coco(w, lambda d: d["images"][0].update(id=1.5))
        ),
        "image id 1.5 is not a whole number",
    ),
    "run a COCO service holding a newline": (
        lambda w: _run(
            w,
            "-o",
            str(w / "n.pq"),
            dataset=_coco(w, lambda d: d["images"][0].update(service="front\nx")),
        ),
        "is not a name",
    ),
    "run a COCO bbox of 8 numbers": (
        lambda w: _run(
            w,
            "-o",
            str(w / "n.pq"),
            dataset=_coco(w, lambda d: d["annotations"][0].update(bbox=[1, 2, 3, 4] * 2)),
        ),
        "is not [x, y, width, height]",
    ),
    "run a COCO bbox holding text": (
        lambda w: _run(
            w,
            "-o",
            str(w / "n.pq"),
            dataset=_coco(w, lambda d: d["annotations"][0].update(bbox=["1", 2, 3, 4])),
        ),
        "is not [x, y, width, height]",
    ),
    "run detection image ids 1.5 and 1.7": (
        lambda w: _dets(w, lambda d: (d[0].update(image_id=1.5), d[1].update(image_id=1.7))),
        "image_id 1.5 is not a whole number",
    ),
    "run a detection score of NaN": (
        lambda w: _dets(w, lambda d: d[0].update(score=math.nan)),
        "NaN or infinite",
    ),
    "run a detection score as text": (
        lambda w: _dets(w, lambda d: d[0].update(score="0.5")),
        "numbers",
    ),
    "run a Waymo file without its image column": (
        _waymo_without_images,
        "missing columns [CameraImageComponent].image",
    ),
    # crafted shards
    "merge a shard with NaN detections": (
        lambda w: _shard(
            w,
            file="detections.parquet",
            table=lambda t: _set(t, "score", [math.nan] * t.num_rows, pa.float64()),
        ),
        "column score holds NaN or infinite values",
    ),
    "merge a shard without its accuracy column": (
        lambda w: _shard(w, table=lambda t: t.drop_columns(["accuracy"])),
        "missing columns accuracy",
    ),
    "merge a shard whose accuracies are 5": (
        lambda w: _shard(w, table=lambda t: _set(t, "accuracy", [5.0] * t.num_rows, pa.float64())),
        "accuracy 5 is not a fraction",
    ),
    "merge a shard without shard_count": (
        lambda w: _shard(w, meta=lambda m: m.pop("shard_count")),
        "has no shard_count",
    ),
    "merge a shard whose shard_index is text": (
        lambda w: _shard(w, meta=lambda m: m.update(shard_index="0")),
        "shard_index is not a whole number",
    ),
    "merge a shard whose skipped reasons are not counts": (
        lambda w: _shard(w, meta=lambda m: m["skipped"].update(reasons={"x": "many"})),
        "skipped.reasons.x is not a whole number",
    ),
    "merge a shard whose metadata nests 100,000 deep": (
        lambda w: _shard(w, raw=DEEP.encode()),
        "nested deeper than 64",
    ),
    # crafted per-frame tables and bundles
    "windows per-frame accuracies of 5": (
        lambda w: _perframe(
            w, "windows", table=lambda t: _set(t, "accuracy", [5.0] * t.num_rows, pa.float64())
        ),
        "accuracy 5 is not a fraction",
    ),
    "windows per-frame accuracies of -1": (
        lambda w: _perframe(
            w, "windows", table=lambda t: _set(t, "accuracy", [-1.0] * t.num_rows, pa.float64())
        ),
        "accuracy -1 is not a fraction",
    ),
    "windows per-frame metadata dataset a list": (
        lambda w: _perframe(w, "windows", meta=lambda m: m.update(dataset=[1])),
        "dataset is not an object",
    ),
    "dynamic a null service": (
        lambda w: _perframe(
            w, "dynamic", table=lambda t: _set(t, "service", [None] * t.num_rows, pa.string())
        ),
        "missing values in service",
    ),
    "dynamic an infinite accuracy": (
        lambda w: _perframe(
            w,
            "dynamic",
            table=lambda t: _set(t, "accuracy", [math.inf] * t.num_rows, pa.float64()),
        ),
        "column accuracy holds NaN or infinite values",
    ),
    "dynamic a bundle whose late_on_vehicle holds numbers": (
        lambda w: _late_on_vehicle(w, [1, 2]),
        "manifest late_on_vehicle[0] is not an object",
    ),
    # bad values
    "dynamic --bandwidth nan": (
        lambda w: _dynamic(w, "--bandwidth", "nan", "--rtt", "20"),
        "'nan' is not a bandwidth",
    ),
    "dynamic --bandwidth inf": (
        lambda w: _dynamic(w, "--bandwidth", "inf", "--rtt", "20"),
        "'inf' is not a bandwidth",
    ),
    "dynamic --bandwidth 1e400": (
        lambda w: _dynamic(w, "--bandwidth", "1e400", "--rtt", "20"),
        "is not a finite number",
    ),
    "dynamic --bandwidth -5": (
        lambda w: _dynamic(w, "--bandwidth", "-5", "--rtt", "20"),
        "is negative",
    ),
    "dynamic --rtt nan": (
        lambda w: _dynamic(w, "--bandwidth", "5", "--rtt", "nan"),
        "'nan' is not a duration",
    ),
    # argument errors
    "an argument error": (lambda w: _run(w, "--max-frames", "x"), "invalid int value"),
    "an unknown option": (
        lambda w: _run(w, "--no-such-option", "-o", str(w / "acc.parquet")),
        "unrecognized arguments",
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_refused(case: str, work: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv, needle = CASES[case]
    args = argv(work)
    before = digests(work)
    code, err = run_main(main, args, capsys)
    assert_refused(code, err, prog=f"{PROG}: error", needle=needle, folder=work, before=before)


def _changed(before: dict[str, str], after: dict[str, str]) -> set[str]:
    return {p for p in before.keys() | after.keys() if before.get(p) != after.get(p)}


@pytest.mark.parametrize(
    ("where", "user_file"),
    [("coco", None), ("mine", "notes.txt"), ("holder", "acc.parquet")],
)
def test_a_work_folder_the_run_did_not_make_is_kept(
    work: Path, capsys: pytest.CaptureFixture[str], where: str, user_file: str | None
) -> None:
    """--work at the dataset's folder, at a folder of the user's, at the folder holding -o:
    only the shards the run wrote go; the folder and all it held stay."""
    folder = work / where
    folder.mkdir(exist_ok=True)
    if user_file == "notes.txt":
        (folder / user_file).write_text("mine")
    out = folder / "acc.parquet" if user_file == "acc.parquet" else work / "new.parquet"
    before = digests(work)
    code, err = run_main(main, _run(work, "--work", str(folder), "-o", str(out)), capsys)
    assert code == 0, err
    after = digests(work)
    assert _changed(before, after) == {str(out), str(out.with_suffix(".frames.parquet"))}
    assert folder.is_dir() and not list(folder.glob("shard-*"))


def test_a_work_folder_the_run_made_goes_when_the_run_succeeds(
    work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Made by a run that was interrupted, it goes when the resumed run succeeds (its mark);
    an empty folder of the user's does not."""
    made, mine = work / "a" / "b", work / "empty"
    mine.mkdir()
    out = work / "new.parquet"
    assert (
        run_main(main, _run(work, "--work", str(made), "--keep-work", "-o", str(out)), capsys)[0]
        == 0
    )
    assert (made / WORK_MARK).is_file()
    assert run_main(main, _run(work, "--work", str(made), "-o", str(out)), capsys)[0] == 0
    assert not made.exists() and (work / "a").is_dir()  # `a` was not this run's to remove
    assert run_main(main, _run(work, "--work", str(mine), "-o", str(out)), capsys)[0] == 0
    assert mine.is_dir()


@STOPS
def test_ctrl_c_and_sigterm_write_nothing(
    work: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    stop: Callable[..., None],
    code: int,
) -> None:
    monkeypatch.setattr(evaluator.api, "evaluate", stop)
    argv = _run(work, "-o", str(work / "new.parquet"))
    assert_stopped(
        main, argv, capsys, prog=PROG, needle="nothing was written", folder=work, code=code
    )


def test_an_interrupt_after_the_outputs_are_written_says_so(
    work: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C in the last moments (the outputs renamed into place, the summary not yet
    printed): exit 130 and a line naming what is there in full, not "nothing was written"."""
    real = evaluator.api.evaluate

    def late(*args: Any, **kwargs: Any) -> None:
        real(*args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluator.api, "evaluate", late)
    out = work / "new.parquet"
    code, err = run_main(main, _run(work, "-o", str(out)), capsys)
    assert code == 130
    said = [line for line in err.splitlines() if line.startswith(f"{PROG}:")]  # not progress
    assert said == [
        f"{PROG}: interrupted: {out} and {out.with_suffix('.frames.parquet')} were written in full"
    ]
