"""What every command line shares, checked over all of them: each command that writes an
artifact has a hostile case refusing an output that is its input (a new command without one
fails here), and the one wrapper (formats.cli.run_command) handles SIGTERM and a signal that
comes after the work is done."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import test_hostile_curves
import test_hostile_eval
import test_hostile_profile

from curves.cli import build_parser as curves_parser
from evaluator.cli import build_parser as eval_parser
from formats.cli import EXIT_TERMINATED, run_command
from profiler.cli import _parser as profile_parser

ROOT = Path(__file__).resolve().parents[1]
OUTPUT_OPTIONS = {"-o", "--out", "--output", "--per-frame"}
OWN_RULES = {"turbo-curves repo", "turbo-curves publish", "turbo-curves fetch"}
"""Commands that update their own folders by their own rules (docs/shipping.md), not through
the output rule: no option above names an artifact they write."""


def _subcommands(prog: str, parser: argparse.ArgumentParser) -> Iterator[tuple[str, list[str]]]:
    """(command, its option strings) for every subcommand (or the command itself)."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield prog, [o for a in parser._actions for o in a.option_strings]
    for action in subs:
        for name, sub in action.choices.items():
            yield f"{prog} {name}", [o for a in sub._actions for o in a.option_strings]


def _writers() -> list[str]:
    found = []
    for prog, parser in (
        ("turbo-curves", curves_parser()),
        ("turbo-eval", eval_parser()),
        ("turbo-profile", profile_parser()),
    ):
        for command, options in _subcommands(prog, parser):
            if OUTPUT_OPTIONS & set(options) and command not in OWN_RULES:
                found.append(command)
    return found


def _refusal_cases() -> set[str]:
    """Commands with a case refusing an output that is an input, by the case's name."""
    cases = {
        "turbo-curves": test_hostile_curves.CASES,
        "turbo-eval": test_hostile_eval.CASES,
        "turbo-profile": test_hostile_profile.OUT_CASES,
    }
    covered = set()
    for prog, table in cases.items():
        for name, case in table.items():
            if case[-1] == "this output is the input":
                first = name.split()[0]
                covered.add(prog if first.startswith("--") else f"{prog} {first}")
    return covered


def test_every_command_that_writes_refuses_an_output_that_is_an_input() -> None:
    writers = _writers()
    assert {"turbo-curves build", "turbo-eval run", "turbo-profile"} <= set(writers)
    missing = sorted(set(writers) - _refusal_cases())
    assert missing == [], f"no 'output is the input' case for {missing}"


_LATE = """
import os, signal, sys, time
from formats.cli import run_command

code = run_command("x", lambda: 0, kept=lambda: "nothing", final=True)
for sig in (signal.SIGINT, signal.SIGTERM):  # in the last moments, after the work
    os.kill(os.getpid(), sig)
time.sleep(0.2)
sys.exit(code)
"""


def test_a_signal_after_the_work_is_done_does_not_kill_the_command() -> None:
    """Called as the program (`final`), a Ctrl-C or SIGTERM that comes after the body is done
    is ignored: the command exits with its own code, not killed by the signal (-2, no
    message) as it would be once Python's handlers are gone at exit."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-c", _LATE], capture_output=True, text=True, env=env, check=False
    )
    assert (done.returncode, done.stderr) == (0, "")


def test_sigterm_is_one_line_and_143_and_handlers_are_restored(
    capsys: pytest.CaptureFixture[str],
) -> None:
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def body() -> int:
        os.kill(os.getpid(), signal.SIGTERM)
        signal.pause()  # the handler raises first
        return 0

    assert run_command("x", body, kept=lambda: "nothing was written") == EXIT_TERMINATED
    assert capsys.readouterr().err == "x: interrupted: nothing was written\n"
    assert {s: signal.getsignal(s) for s in before} == before
