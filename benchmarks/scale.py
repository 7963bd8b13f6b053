"""The scale instances of issue 13 (benchmarks/test_bench_scale.py): the TURBO authors' 49
cloud configurations and ED1, jittered per service with a fixed seed, for K detection
services."""

from __future__ import annotations

import dataclasses

import numpy as np

from curves.compile import Resolution, ServiceConfig, ServiceSpec
from curves.utility import AffineWeight


def jittered(front: tuple[ServiceConfig, ...], k: int, seed: int = 13) -> Resolution:
    """K services, each the reference `front` service's configurations with payloads x U(0.9,
    1.1), execution times x U(0.95, 1.05) and accuracies + U(-0.01, 0.01), drawn per service
    and configuration from one seeded generator; the accuracies are recorded as assumed."""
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
