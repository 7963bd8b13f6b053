"""Model- and service-level utility: b_c, staircases, the affine transform."""

from __future__ import annotations

import math
from itertools import pairwise

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from curves.utility import (
    RTOL,
    AffineWeight,
    Candidate,
    ServiceCurve,
    UtilityStep,
    critical_bandwidth,
    service_curve,
    service_curves,
)

SLO = 0.150
RTT = 0.020


def cand(config: str, size_mb: float, t_exec_ms: float, accuracy: float) -> Candidate:
    """A candidate in the authors' units (megabits, ms) with the identity f_s."""
    return Candidate(config, size_mb * 1e6, t_exec_ms / 1e3, accuracy, accuracy, size_mb == 0)


# Rows of the authors' table (shared/reference/turbo-authors-experiment-model-info.csv) with
# COCO stand-in accuracies.
ED1 = cand("ed1-vehicle", 0.0, 135.6, 0.401)
ED2_INPUT_JPEG90 = cand("ed2-input-jpeg90", 0.95, 51.3, 0.430)
ED4_INPUT_JPEG90 = cand("ed4-input-jpeg90", 1.63, 70.5, 0.487)
ED4_INPUT_RAW = cand("ed4-input-raw", 25.17, 55.0, 0.492)
ED4_IMAGE_RAW = cand("ed4-image-raw", 58.98, 45.1, 0.492)
ED7X_INPUT_JPEG90 = cand("ed7x-input-jpeg90", 3.22, 163.9, 0.538)
DETECTION = (
    ED1,
    ED2_INPUT_JPEG90,
    ED4_INPUT_JPEG90,
    ED4_INPUT_RAW,
    ED4_IMAGE_RAW,
    ED7X_INPUT_JPEG90,
)


def test_critical_bandwidth_matches_hand_computation() -> None:
    # 58.98 Mb / (150 - 20 - 45.1) ms = 694.7 Mbps
    assert critical_bandwidth(58.98e6, SLO, 0.0451, RTT) == pytest.approx(694.6996e6, rel=1e-6)
    assert isinstance(critical_bandwidth(58.98e6, SLO, 0.0451, RTT), float)


def test_critical_bandwidth_broadcasts_over_an_rtt_grid() -> None:
    rtts = np.array([0.0, 0.020, 0.1049, SLO - 0.0451, 0.2, math.nan])
    b = critical_bandwidth(58.98e6, SLO, 0.0451, rtts)
    assert isinstance(b, np.ndarray)
    assert b.shape == rtts.shape
    assert b[0] == pytest.approx(58.98e6 / 0.1049)
    assert b[1] == pytest.approx(694.6996e6, rel=1e-6)
    assert b[2] > b[1]
    assert np.isinf(b[3:]).all()  # zero, negative and NaN slack are infeasible


def test_zero_payload_needs_no_bandwidth_only_with_slack() -> None:
    assert critical_bandwidth(0.0, SLO, 0.1356, RTT) == math.inf  # 135.6 + 20 > 150 ms
    assert critical_bandwidth(0.0, SLO, 0.1, RTT) == 0.0


def test_service_curve_is_the_upper_staircase() -> None:
    curve = service_curve("front", DETECTION, RTT, SLO)
    assert [s.config for s in curve.steps] == [
        "ed1-vehicle",
        "ed2-input-jpeg90",
        "ed4-input-jpeg90",
        "ed4-input-raw",
    ]
    assert curve.steps[0].bandwidth_bps == 0.0
    assert curve.steps[2].bandwidth_mbps == pytest.approx(1.63 / (0.150 - 0.020 - 0.0705))
    assert dict(curve.dropped) == {
        # same accuracy as ed4-input-raw, which needs less bandwidth
        "ed4-image-raw": "dominated by ed4-input-raw",
        "ed7x-input-jpeg90": "infeasible at this RTT",  # 163.9 ms > 150 ms on its own
    }


def test_on_vehicle_is_available_past_the_slo() -> None:
    curve = service_curve("front", DETECTION, 0.200, SLO)
    assert [s.config for s in curve.steps] == ["ed1-vehicle"]
    assert {reason for _, reason in curve.dropped} == {"infeasible at this RTT"}
    assert curve.utility_at(1e12) == ED1.utility


def test_ties_in_bandwidth_keep_higher_utility_then_config_id() -> None:
    a = Candidate("b-cloud", 1e6, 0.01, 0.5, 0.5, False)
    better = Candidate("c-cloud", 1e6, 0.01, 0.6, 0.6, False)
    twin = Candidate("a-cloud", 1e6, 0.01, 0.6, 0.6, False)
    local = Candidate("z-vehicle", 0.0, 0.1, 0.4, 0.4, True)
    worse_local = Candidate("y-vehicle", 0.0, 0.1, 0.3, 0.3, True)
    for order in ([a, better, twin, local, worse_local], [worse_local, twin, local, better, a]):
        curve = service_curve("s", order, RTT, SLO)
        assert [s.config for s in curve.steps] == ["z-vehicle", "a-cloud"]
        assert dict(curve.dropped) == {
            "y-vehicle": "dominated by z-vehicle",
            "c-cloud": "dominated by a-cloud",
            "b-cloud": "dominated by a-cloud",
        }


def test_utility_at_is_the_step_function_with_tolerance() -> None:
    curve = service_curve("front", DETECTION, RTT, SLO)
    b = curve.steps[1].bandwidth_bps
    assert curve.utility_at(0.0) == ED1.utility
    assert curve.utility_at(b * (1 - 1e-6)) == ED1.utility
    assert curve.utility_at(b * (1 - RTOL / 2)) == ED2_INPUT_JPEG90.utility
    assert curve.step_at(1e12).config == "ed4-input-raw"
    with pytest.raises(ValueError):
        curve.utility_at(math.nan)
    with pytest.raises(ValueError):
        curve.utility_at(-1.0)


def test_vectorised_curves_equal_one_at_a_time() -> None:
    rtts = np.arange(0.0, 0.2, 0.007)
    assert service_curves("front", DETECTION, rtts, SLO) == tuple(
        service_curve("front", DETECTION, float(rtt), SLO) for rtt in rtts
    )


@pytest.mark.parametrize(
    ("candidates", "t_slo_s", "message"),
    [
        ((ED2_INPUT_JPEG90,), SLO, "on-vehicle"),
        ((ED1, ED1), SLO, "duplicate"),
        ((ED1,), 0.0, "SLO"),
        ((ED1,), math.nan, "SLO"),
    ],
)
def test_service_curve_rejects_bad_input(
    candidates: tuple[Candidate, ...], t_slo_s: float, message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        service_curve("front", candidates, RTT, t_slo_s)


@pytest.mark.parametrize(
    "fields",
    [
        ("x", -1.0, 0.01, 0.5, 0.5, False),
        ("x", math.nan, 0.01, 0.5, 0.5, False),
        ("x", 1.0, math.inf, 0.5, 0.5, False),
        ("x", 1.0, 0.01, math.nan, 0.5, False),
        ("x", 0.0, 0.01, 0.5, 0.5, False),  # a cloud config must send something
    ],
)
def test_candidate_rejects_bad_numbers(fields: tuple) -> None:
    with pytest.raises(ValueError):
        Candidate(*fields)


def test_service_curve_rejects_a_non_staircase() -> None:
    floor = UtilityStep("v", 0.0, 0.4, 0.4)
    with pytest.raises(ValueError):
        ServiceCurve("s", RTT, ())
    with pytest.raises(ValueError):
        ServiceCurve("s", RTT, (UtilityStep("c", 1.0, 0.4, 0.4),))
    with pytest.raises(ValueError):
        ServiceCurve("s", RTT, (floor, UtilityStep("c", 1.0, 0.4, 0.4)))
    with pytest.raises(ValueError):
        ServiceCurve("s", RTT, (floor, UtilityStep("c", math.inf, 0.5, 0.5)))


def test_affine_weight() -> None:
    assert AffineWeight()(0.3) == 0.3
    assert AffineWeight(2.0, 0.1)(0.3) == pytest.approx(0.7)
    np.testing.assert_allclose(AffineWeight(2.0)(np.array([0.1, 0.2])), [0.2, 0.4])
    with pytest.raises(ValueError):
        AffineWeight(-1.0)
    with pytest.raises(ValueError):
        AffineWeight(1.0, math.inf)


candidate_lists = st.lists(
    st.builds(
        Candidate,
        config=st.text("abcdefgh", min_size=1, max_size=3),
        size_bits=st.floats(1.0, 1e8),
        t_exec_s=st.floats(0.0, 0.3),
        accuracy=st.just(0.0),
        utility=st.integers(0, 20).map(lambda k: k / 20),
        on_vehicle=st.booleans(),
    ),
    min_size=1,
    max_size=12,
    unique_by=lambda c: c.config,
).filter(lambda cs: any(c.on_vehicle for c in cs))


@settings(max_examples=200, deadline=None)
@given(candidates=candidate_lists, rtt=st.floats(0.0, 0.3), t_slo=st.floats(0.01, 0.3))
def test_staircase_is_the_max_over_models(
    candidates: list[Candidate], rtt: float, t_slo: float
) -> None:
    """U_s(b) = max over models of U_m(b), floored by the on-vehicle model (section 3.2)."""
    curve = service_curve("s", candidates, rtt, t_slo)
    steps = curve.steps
    assert all(a.bandwidth_bps < b.bandwidth_bps for a, b in pairwise(steps))
    assert all(a.utility < b.utility for a, b in pairwise(steps))
    assert steps[0].utility == max(c.utility for c in candidates if c.on_vehicle)
    assert sorted([s.config for s in steps] + [c for c, _ in curve.dropped]) == sorted(
        c.config for c in candidates
    )

    def brute(b: float) -> float:
        return max(
            c.utility
            for c in candidates
            if c.on_vehicle
            or critical_bandwidth(c.size_bits, t_slo, c.t_exec_s, rtt) <= b * (1 + RTOL)
        )

    for b in [s.bandwidth_bps for s in steps] + [0.0, 1e6, 1e9, 1e15]:
        assert curve.utility_at(b) == brute(b)
        assert curve.utility_at(b) >= steps[0].utility
