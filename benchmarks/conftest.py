"""Benchmark fixtures beside the root conftest.py's reference bundle (five cameras with the
TURBO authors' 49 detection configurations and a motion service, default settings): its
services as simulation candidates, and a summary printed at the end of the run."""

from __future__ import annotations

import pytest

from curves.bundle import Bundle
from curves.simulate import Service, bundle_services


@pytest.fixture(scope="session")
def six_services(reference_bundle: Bundle) -> tuple[Service, ...]:
    """The bundle's services with every configuration as a simulation candidate."""
    return bundle_services(reference_bundle)


_SUMMARY = pytest.StashKey[list[str]]()


@pytest.fixture(scope="session")
def summary(request: pytest.FixtureRequest) -> list[str]:
    """Lines a benchmark adds here are printed at the end of the run (even without -s)."""
    return request.config.stash.setdefault(_SUMMARY, [])


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    lines = terminalreporter.config.stash.get(_SUMMARY, [])
    if lines:
        terminalreporter.section("benchmark summary")
        for line in lines:
            terminalreporter.write_line(line)
