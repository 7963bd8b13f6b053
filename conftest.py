"""The one fixture set of tests/ and benchmarks/: the shipped reference tables
(artifacts/reference/), their compilation at the default settings, the compiled reference
bundle, fleets of jittered camera services, an isolated model registry, and a quiet host for
the profiles tests make."""

from __future__ import annotations

import dataclasses
import functools
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from curves.build import write_bundle
from curves.bundle import Bundle
from curves.compile import (
    Compilation,
    Resolution,
    ServiceConfig,
    ServiceSpec,
    Settings,
    compile_rows,
)
from curves.utility import AffineWeight
from formats.tables import AccuracyRow, ConfigRow, read_accuracy_table, read_config_table

REFERENCE = Path(__file__).resolve().parent / "artifacts" / "reference"

ReferenceTables = tuple[tuple[ConfigRow, ...], tuple[AccuracyRow, ...]]
"""As tests/helpers.py names it for the tests."""


def read_reference_tables() -> ReferenceTables:
    """The authors' 49 detection configurations plus motion, and the reference accuracies
    (for subprocesses too, which get no fixtures)."""
    rows = (
        read_config_table(REFERENCE / "turbo-authors-configs.parquet").rows
        + read_config_table(REFERENCE / "motion-configs.parquet").rows
    )
    return rows, tuple(read_accuracy_table(REFERENCE / "reference-accuracy.csv"))


@pytest.fixture(scope="session")
def reference_tables() -> ReferenceTables:
    """See read_reference_tables."""
    return read_reference_tables()


@pytest.fixture(scope="session")
def reference_compilation(reference_tables: ReferenceTables) -> Compilation:
    """The six reference services at the default settings (SLOs 150/250 ms, RTT 0-200 ms at
    1 ms)."""
    return compile_rows(*reference_tables, Settings())


@pytest.fixture(scope="session")
def reference_bundle_path(
    reference_compilation: Compilation, tmp_path_factory: pytest.TempPathFactory
) -> Path:
    """reference_compilation written as a bundle."""
    path = tmp_path_factory.mktemp("reference") / "reference.curves.zip"
    write_bundle(path, reference_compilation, [])
    return path


@pytest.fixture(scope="session")
def reference_bundle(reference_bundle_path: Path) -> Bundle:
    bundle = Bundle.load(reference_bundle_path)
    assert len(bundle.services) == 6
    return bundle


def jittered(front: tuple[ServiceConfig, ...], k: int, seed: int = 13) -> Resolution:
    """K detection services, each the reference `front` service's configurations with
    payloads x U(0.9, 1.1), execution times x U(0.95, 1.05) and accuracies + U(-0.01, 0.01),
    drawn per service and configuration from one seeded generator; the accuracies are recorded
    as assumed (issue 13's scale instances)."""
    rng = np.random.default_rng(seed)
    specs, configs = [], []
    for s in range(k):
        name = f"cam{s:02d}"
        specs.append(ServiceSpec(name, "detection", 150.0, AffineWeight()))
        for c in front:
            time = float(rng.uniform(0.95, 1.05))
            row = dataclasses.replace(
                c.row,
                size_bits=c.row.size_bits * float(rng.uniform(0.9, 1.1)),
                t_exec_ms=c.row.t_exec_ms * time,
                t_vehicle_ms=None if c.row.t_vehicle_ms is None else c.row.t_vehicle_ms * time,
                t_cloud_ms=None if c.row.t_cloud_ms is None else c.row.t_cloud_ms * time,
            )
            accuracy = c.accuracy + float(rng.uniform(-0.01, 0.01))
            configs.append(
                dataclasses.replace(
                    c,
                    service=name,
                    row=row,
                    accuracy=accuracy,
                    accuracy_source="assumed",
                    accuracy_note=f"{c.accuracy_source} {c.accuracy:.4f} jittered (seed {seed})",
                )
            )
    return Resolution(tuple(specs), tuple(configs), (), ())


@pytest.fixture(scope="session")
def fleet(reference_compilation: Compilation) -> Callable[[int], Resolution]:
    """K jittered copies of the reference front camera (`jittered`), built once per K."""
    front = tuple(
        c for c in reference_compilation.resolution.configurations if c.service == "front"
    )
    return functools.cache(lambda k: jittered(front, k))


@pytest.fixture()
def isolated_registry(monkeypatch: pytest.MonkeyPatch) -> Iterator[dict[str, Any]]:
    """A copy of the model, model-family and task-family registries, so test registrations do
    not leak; yields the model registry's copy."""
    from models import registry

    copy = dict(registry._REGISTRY)
    monkeypatch.setattr(registry, "_REGISTRY", copy)
    monkeypatch.setattr(registry, "_FAMILIES", dict(registry._FAMILIES))
    monkeypatch.setattr(registry, "_TASKS", dict(registry._TASKS))
    yield copy


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """torch on one thread for the test: on a shared 2-core machine two threads spin against
    other work (an EfficientDet-D0 pass took 0.7 s instead of 0.05 s under load)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture()
def tiny_motion_models(isolated_registry: dict[str, Any]) -> None:
    """`motioncnn-tiny` and `mtr-tiny` (tests/helpers.py) registered, as
    tests/data/tiny_motion_catalog.toml names them."""
    from helpers import TINY_MOTIONCNN, TINY_MTR

    from models.motioncnn import build_motioncnn
    from models.mtr import build_mtr
    from models.registry import register_model

    register_model(TINY_MOTIONCNN, build_motioncnn)
    register_model(TINY_MTR, build_mtr)


@pytest.fixture(scope="session", autouse=True)
def quiet_host() -> Iterator[None]:
    """Profiles made in tests read a quiet host instead of watching `/proc` for 0.2 s before
    and after every stage (and re-measuring whatever else the machine runs): tests assert
    behaviour, not this machine's load. Only where the profiler is imported (test modules are
    imported before any fixture runs; `profiler.api` and `profiler.cli` import the runner only
    when a run starts), so tests that never profile import no torch for it."""
    if not any(m in sys.modules for m in ("profiler.runner", "profiler.api", "profiler.cli")):
        yield
        return
    from profiler import runner
    from profiler.interference import HostLoad

    quiet = HostLoad(0.0, 0.0, (0,), 0.0, 0.0, 0.0, ())
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(runner, "host_load", lambda: quiet)
        yield
