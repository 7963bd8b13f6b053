"""The shared progress display: lines in a log (count, rate, ETA; periodic, not per update),
totals that grow with the work, and the commands that use it when stderr is not a terminal."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

from formats.progress import LogLines, grow, progress


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_log_lines_are_periodic_and_end_with_the_count() -> None:
    out, clock = io.StringIO(), Clock()
    bar = LogLines(100, "infer/ed4", "run", out, every_s=10.0, clock=clock)
    assert out.getvalue() == ""  # nothing before any work is done
    for _ in range(40):  # 40 runs in 4 s: a line at the first, then none until 10 s have passed
        clock.now += 0.1
        bar.update(1)
    clock.now = 10.1
    bar.update(10)
    grow(bar, 100)  # measured again: the total grows, and the ETA with it
    clock.now = 20.2
    bar.update(50)
    bar.close()
    lines = out.getvalue().splitlines()
    assert lines == [
        "infer/ed4:   1% 1/100 [00:00<00:09, 10.00run/s]",
        "infer/ed4:  50% 50/100 [00:10<00:10,  4.95run/s]",
        "infer/ed4:  50% 100/200 [00:20<00:20,  4.95run/s]",
    ]
    bar.close()  # nothing new: no line
    assert len(out.getvalue().splitlines()) == 3


def test_a_log_gets_lines_a_disabled_display_nothing() -> None:
    out = io.StringIO()  # not a terminal
    with progress(3, desc="frames", unit="frame", file=out) as bar:
        bar.update(3)
    assert out.getvalue().splitlines()[-1].startswith("frames: 100% 3/3 [")
    quiet = io.StringIO()
    with progress(3, enabled=False, file=quiet) as bar:
        bar.update(3)
        grow(bar, 2)
    assert quiet.getvalue() == ""
    failed = io.StringIO()
    with contextlib.suppress(ValueError), progress(3, file=failed) as bar:
        raise ValueError("bad input")  # refused before any work: the error stays one line
    assert failed.getvalue() == ""


def test_turbo_eval_shows_progress_when_stderr_is_not_a_terminal(tmp_path: Path, capsys) -> None:
    from eval_fakes import simple_boxes, write_coco

    from evaluator.cli import main

    ann = write_coco(tmp_path / "coco", simple_boxes())
    args = ["--dataset", str(ann), "--factory", "eval_fakes:factory", "--configs", "ed1-*"]
    assert main([*args, "-o", str(tmp_path / "acc.parquet")]) == 0
    err = capsys.readouterr().err.splitlines()
    frames = [line for line in err if line.startswith("frames:")]
    assert frames and frames[-1].startswith("frames: 100% 4/4 [")


def test_a_stage_measured_again_keeps_the_bar_true(tmp_path: Path, capsys, monkeypatch) -> None:
    """Every stage judged interfered is measured a second time, in rounds of its own with a bar
    of its own: each bar's last line says all of its runs were done (before, one bar's count ran
    past its total and the ETA was lost)."""
    import profiler.runner as runner
    from profiler.cli import main

    monkeypatch.setattr(runner, "interfered", lambda evidence: "other processes took 50%")
    tiny = str(Path(__file__).parent / "data" / "tiny_catalog.toml")
    argv = ["--catalog", tiny, "--services", "side", "--role", "vehicle", "--builtin-frames", "1"]
    argv += ["--configs", "c0-input-raw", "--samples", "5", "--warmup", "0"]
    assert main([*argv, "--out", str(tmp_path / "p.parquet")]) == 0
    err = capsys.readouterr().err.splitlines()
    assert any("measuring again (other processes took 50%)" in line for line in err)
    bars = [line for line in err if "run/s]" in line]
    first = [line for line in bars if line.startswith("measuring: ")]
    again = [line for line in bars if line.startswith("measuring again: ")]
    assert first and again
    assert first[-1].startswith("measuring: 100% ")
    assert again[-1].startswith("measuring again: 100% ")
    total = first[-1].split()[2]  # "done/total": every stage's samples, once per attempt
    assert total == again[-1].split()[3] and total.split("/")[0] == total.split("/")[1]


def test_quiet_profiles_show_no_progress(tmp_path: Path, capsys) -> None:
    from profiler.cli import main

    tiny = str(Path(__file__).parent / "data" / "tiny_catalog.toml")
    argv = ["--catalog", tiny, "--services", "side", "--role", "vehicle", "--builtin-frames", "1"]
    argv += ["--configs", "c0-input-raw", "--samples", "2", "--warmup", "0", "--quiet"]
    assert main([*argv, "--out", str(tmp_path / "p.parquet")]) == 0
    assert "run/s]" not in capsys.readouterr().err
