"""Shared builders: the six-service reference bundle, built from artifacts/reference/.

Five cameras with the TURBO authors' 49 detection configurations and a motion service, the
reference accuracy table (COCO stand-ins and stated assumptions, see its README), the default
settings (SLOs 150/250 ms, RTT grid 0-200 ms at 1 ms), compiled with the curves API into a
temporary directory.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from curves.build import write_bundle
from curves.bundle import Bundle
from curves.compile import Settings, compile_rows
from curves.simulate import Service, bundle_services
from formats.tables import AccuracyRow, ConfigRow, read_accuracy_table, read_config_table

REFERENCE = Path(__file__).resolve().parents[1] / "artifacts" / "reference"

ReferenceTables = tuple[tuple[ConfigRow, ...], tuple[AccuracyRow, ...]]


@pytest.fixture(scope="session")
def reference_tables() -> ReferenceTables:
    """The configuration rows (authors' table and motion) and the accuracy rows."""
    rows = (
        read_config_table(REFERENCE / "turbo-authors-configs.parquet").rows
        + read_config_table(REFERENCE / "motion-configs.parquet").rows
    )
    return rows, read_accuracy_table(REFERENCE / "reference-accuracy.csv")


@pytest.fixture(scope="session")
def reference_bundle_path(
    reference_tables: ReferenceTables, tmp_path_factory: pytest.TempPathFactory
) -> Path:
    path = tmp_path_factory.mktemp("reference") / "reference.curves.zip"
    write_bundle(path, compile_rows(*reference_tables, Settings()), [])
    return path


@pytest.fixture(scope="session")
def reference_bundle(reference_bundle_path: Path) -> Bundle:
    bundle = Bundle.load(reference_bundle_path)
    assert len(bundle.services) == 6
    return bundle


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
