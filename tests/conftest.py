"""Fixtures shared by the curve tests: the shipped reference tables (artifacts/reference/)."""

from __future__ import annotations

from pathlib import Path

import pytest

from formats.tables import AccuracyRow, ConfigRow, read_accuracy_table, read_config_table

REFERENCE = Path(__file__).resolve().parents[1] / "artifacts" / "reference"


@pytest.fixture(scope="session")
def reference_tables() -> tuple[tuple[ConfigRow, ...], tuple[AccuracyRow, ...]]:
    """The authors' 49 detection configurations plus motion, and the reference accuracies."""
    rows = (
        read_config_table(REFERENCE / "turbo-authors-configs.parquet").rows
        + read_config_table(REFERENCE / "motion-configs.parquet").rows
    )
    return rows, tuple(read_accuracy_table(REFERENCE / "reference-accuracy.csv"))
