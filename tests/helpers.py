"""Helpers the tests share: running the curves CLI in-process, the brute-force oracle of
allocation, any reading a network may give, and the reference fixtures' type."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from decimal import Decimal
from typing import Any

import numpy as np
import pytest
from hypothesis import strategies as st

from curves.allocate import Allocation, choices
from curves.cli import main
from curves.frontier import check_curves
from curves.utility import ServiceCurve, utility_threshold
from formats.extras import missing
from formats.tables import AccuracyRow, ConfigRow
from models.motion import MotionCNNConfig, MTRConfig

#: A small MTR of the same structure, for tests that run many forwards.
TINY_MTR = MTRConfig(
    name="mtr-tiny",
    map_polylines=48,
    d_model=32,
    heads=2,
    neighbours=4,
    agent_mlp_channels=16,
    map_mlp_channels=8,
    decoder_d_model=32,
    decoder_map_d_model=16,
    encoder_layers=2,
    decoder_layers=2,
    queries=16,
    base_map_polylines=12,
    waypoint_map_polylines=6,
)
#: A small MotionCNN: a ResNet-10 on 64 x 64 rasters (same channels and outputs).
TINY_MOTIONCNN = MotionCNNConfig(
    name="motioncnn-tiny", backbone="resnet10t", raster_size=64, agent_px=(32, 32)
)

ReferenceTables = tuple[tuple[ConfigRow, ...], tuple[AccuracyRow, ...]]
"""The `reference_tables` fixture (conftest.py at the repository root)."""


ANY_READING = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.floats(),
    st.decimals(),
    st.fractions(),
    st.complex_numbers(),
    st.text(max_size=4),
    st.binary(max_size=4),
    st.lists(st.floats(), max_size=3).map(np.array),
    st.floats(0, 1000).map(np.array),
    st.floats(width=32).map(np.float32),
    st.integers(-(2**63), 2**63 - 1).map(np.int64),
    st.booleans().map(np.bool_),
    st.just(object()),
    st.just(Decimal("sNaN")),
    st.just([150.0]),
    st.just({"bandwidth": 150.0}),
    st.just(float),
)
"""Whatever a network reading might be: numbers of every kind, and things that are not."""


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """`turbo-curves ARGV...` in this process: (exit code, stdout, stderr)."""
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def allocate_bruteforce(curves: Sequence[ServiceCurve], budget_bps: float) -> Allocation:
    """Enumerate every combination of steps (exponential in services).

    The frontier's definition applied to all combinations: sorted by bandwidth (ties: higher
    utility first, then enumeration order), a combination counts only if it beats every
    cheaper one by more than the tolerance; the answer is the last that fits the budget.
    Sums run in service order, as every solver's do.
    """
    check_curves(curves)
    limit = budget_bps
    combos = []
    for indices in itertools.product(*(range(len(curve.steps)) for curve in curves)):
        steps = [curve.steps[i] for curve, i in zip(curves, indices, strict=True)]
        bandwidth = sum(s.bandwidth_bps for s in steps)
        utility = sum(s.utility for s in steps)
        if bandwidth <= limit:
            combos.append((bandwidth, -utility, indices))
    combos.sort(key=lambda c: (c[0], c[1]))
    best_seen, answer = -math.inf, combos[0]
    for combo in combos:
        if -combo[1] > utility_threshold(best_seen):
            answer = combo
        best_seen = max(best_seen, -combo[1])
    services = choices(curves, answer[2])
    return Allocation(budget_bps, curves[0].rtt_s, "bruteforce", -answer[1], services)


needs_compile = pytest.mark.skipif(
    bool(missing("compile")), reason="needs the compile extra (the ILP solvers)"
)
"""For `vehicle` tests that also compare against the ILPs: the vehicle-only CI job (base
install) skips them; the full suite has every extra and runs them."""


def canvas_then_paste(resize: Any, frame: np.ndarray) -> np.ndarray:
    """The cv2 preprocessing as it was before `copyMakeBorder`: fill an S x S canvas with
    `np.full`, then paste the resized frame at the top left (the oracle of the faster path)."""
    import cv2

    h, w = frame.shape[:2]
    sh, sw = resize.scaled_shape(h, w)
    out = np.full((resize.size, resize.size, 3), resize.fill, dtype=np.uint8)
    out[:sh, :sw] = cv2.resize(frame, (sw, sh), interpolation=resize._cv2_flag(h, w))
    return out
