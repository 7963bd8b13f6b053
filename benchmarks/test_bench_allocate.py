"""Allocation speed on the paper's six-service instance: frontier lookup vs the ILP.

Five cameras with the authors' 49 detection configurations and a motion service, RTT 20 ms.
Targets (issue 4): frontier median <= 5 us and >= 1000x faster than PuLP/CBC in the same run.
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import pytest

from curves.allocate import allocate
from curves.frontier import application_frontier
from curves.simulate import Service
from curves.utility import Candidate, ServiceCurve, service_curve

pytestmark = pytest.mark.filterwarnings("ignore:PULP_CBC_CMD is deprecated:DeprecationWarning")

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference"
CAMERAS = ("front", "front_left", "front_right", "side_left", "side_right")
RTT_S = 0.020
BUDGET_BPS = 150e6

# STAND-IN ACCURACIES, not the paper's: COCO val2017 mAP of each EfficientDet
# (efficientdet-coco-val2017-map.csv) minus a made-up penalty for lossy JPEG. The paper's
# Waymo fine-tuned accuracies are not published; these only give the optimiser a plausible
# ordering to work with.
JPEG_PENALTY = {"50": 0.030, "75": 0.015, "90": 0.005, "95": 0.002}

_AUTHORS_NAME = re.compile(r"edd(\w+?)-imgcomp(\w+)-inpcomp(\w+)")


def _read(name: str) -> list[dict[str, str]]:
    path = REFERENCE / name
    if not path.exists():
        pytest.skip(f"reference table {path} is not available")
    with path.open(newline="") as stream:
        return list(csv.DictReader(stream))


def detection_candidates() -> tuple[Candidate, ...]:
    """The authors' table under our ids; their two `...-imgcompNone-inpcompNone` rows of a
    model are, in order of appearance, the original image and the preprocessed input."""
    coco = {
        row["effdet_name"]: float(row["coco_val2017_map"])
        for row in _read("efficientdet-coco-val2017-map.csv")
    }
    seen_raw: set[str] = set()
    candidates = []
    for row in _read("turbo-authors-experiment-model-info.csv"):
        match = _AUTHORS_NAME.fullmatch(row["Model"])
        assert match, row["Model"]
        model, image_codec, input_codec = match.groups()
        accuracy = coco[f"tf_efficientdet_d{model}"]
        if model == "1":
            config = "ed1-vehicle"
        elif image_codec == input_codec == "None":
            placement = "input" if model in seen_raw else "image"
            seen_raw.add(model)
            config = f"ed{model}-{placement}-raw"
        else:
            placement, codec = (
                ("image", image_codec) if input_codec == "None" else ("input", input_codec)
            )
            accuracy -= JPEG_PENALTY.get(codec, 0.0)
            config = f"ed{model}-{placement}-{'png' if codec == 'PNG' else 'jpeg' + codec}"
        size_bits = float(row["Network Transport Size [Mb]"]) * 1e6
        t_exec_s = float(row["Runtime [ms]"]) / 1e3
        candidates.append(Candidate(config, size_bits, t_exec_s, accuracy, accuracy, model == "1"))
    return tuple(candidates)


def motion_candidates() -> tuple[Candidate, ...]:
    ids = {"MotionCNN": "motioncnn-vehicle", "MotionTransformer": "mtr-cloud"}
    return tuple(
        Candidate(
            ids[row["model"]],
            float(row["transport_size_p99_mb"]) * 1e6,
            float(row["runtime_ms"]) / 1e3,
            float(row["map_womd_val"]),
            float(row["map_womd_val"]),
            row["side"] == "vehicle",
        )
        for row in _read("motion-models.csv")
    )


def six_services() -> tuple[Service, ...]:
    detection = detection_candidates()
    assert len(detection) == 49 and len({c.config for c in detection}) == 49
    return (
        *(Service(camera, 0.150, detection) for camera in CAMERAS),
        Service("motion", 0.250, motion_candidates()),
    )


def curves_at(services: tuple[Service, ...], rtt_s: float) -> list[ServiceCurve]:
    return [service_curve(s.name, s.candidates, rtt_s, s.t_slo_s) for s in services]


_MEDIANS: dict[str, float] = {}


@pytest.mark.parametrize("solver", ["frontier", "pulp", "highs"])
def test_allocate(benchmark, solver: str) -> None:  # type: ignore[no-untyped-def]
    curves = curves_at(six_services(), RTT_S)
    frontier = application_frontier(curves)
    result = benchmark(allocate, curves, BUDGET_BPS, RTT_S, solver, frontier)
    assert result.fallback is None
    _MEDIANS[solver] = benchmark.stats.stats.median
    benchmark.extra_info["frontier_points"] = len(frontier)
    benchmark.extra_info["utility"] = result.utility
    if solver != "frontier" and "frontier" in _MEDIANS:
        ratio = _MEDIANS[solver] / _MEDIANS["frontier"]
        benchmark.extra_info["times_slower_than_frontier"] = ratio
        print(f"\n{solver}: {ratio:,.0f}x the frontier lookup's median")
