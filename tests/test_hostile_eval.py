"""turbo-eval against a hostile user: outputs that are inputs (by path, symlink or hard link),
argument errors, Ctrl-C. Each case: exit code, one line, no file of the folder changed."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest
from eval_fakes import results_json, simple_boxes, truth_results, write_coco
from hostile import assert_refused, digests, interrupt, run_main

import evaluator.api
from evaluator.cli import main

PROG = "turbo-eval"


@pytest.fixture
def work(tmp_path: Path) -> Path:
    """The output folder: a COCO dataset and its ground truth as detections."""
    ann = write_coco(tmp_path / "coco", simple_boxes())
    results_json(tmp_path / "dets.json", truth_results(ann))
    return tmp_path


def _run(w: Path, *extra: str) -> list[str]:
    return [
        "run", "--dataset", str(w / "coco" / "annotations.json"),
        "--detections", f"ed4-input-jpeg90={w / 'dets.json'}", *extra,
    ]  # fmt: skip


def _link(w: Path, kind: str, target: Path) -> Path:
    link = w / f"{kind}-link.parquet"
    (os.symlink if kind == "sym" else os.link)(target, link)
    return link


CASES: dict[str, tuple[Callable[[Path], list[str]], str]] = {
    "-o is the dataset": (
        lambda w: _run(w, "-o", str(w / "coco" / "annotations.json")),
        "this output is the input",
    ),
    "-o is a --detections file": (
        lambda w: _run(w, "-o", str(w / "dets.json")),
        "this output is the input",
    ),
    "--per-frame is the dataset": (
        lambda w: _run(
            w, "-o", str(w / "acc.parquet"), "--per-frame", str(w / "coco" / "annotations.json")
        ),
        "this output is the input",
    ),
    "-o is a symlink to a --detections file": (
        lambda w: _run(w, "-o", str(_link(w, "sym", w / "dets.json"))),
        "this output is the input",
    ),
    "-o is a hard link to the dataset": (
        lambda w: _run(w, "-o", str(_link(w, "hard", w / "coco" / "annotations.json"))),
        "this output is the input",
    ),
    "merge -o is a shard": (
        lambda w: ["merge", str(w / "coco"), "-o", str(w / "coco")],
        "this output is the input",
    ),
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


def test_ctrl_c_exits_130_and_writes_nothing(
    work: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(evaluator.api, "evaluate", interrupt)
    before = digests(work)
    code, err = run_main(main, _run(work, "-o", str(work / "acc.parquet")), capsys)
    assert_refused(
        code, err, prog=f"{PROG}: interrupted", needle="nothing was written", folder=work,
        before=before, expected_code=130,
    )  # fmt: skip
