"""Model- and service-level utility: b_c, staircases, the affine transform."""

from __future__ import annotations

import math
import warnings
from decimal import Decimal
from fractions import Fraction
from itertools import pairwise

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from curves.utility import (
    MAX_BANDWIDTH_BPS,
    RTT_RTOL,
    SLACK_RESOLUTION_MS,
    AffineWeight,
    Candidate,
    RttGrid,
    ServiceCurve,
    UtilityStep,
    critical_bandwidth,
    grid_point,
    rtt_fits,
    service_curve,
    service_curves,
    slack,
    vehicle_floor,
)

SLO = 150.0
RTT = 20.0


def cand(config: str, size_mb: float, t_exec_ms: float, accuracy: float) -> Candidate:
    """A candidate in the authors' units (megabits, ms) with the identity f_s."""
    return Candidate(config, size_mb * 1e6, t_exec_ms, accuracy, accuracy, size_mb == 0)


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
    assert critical_bandwidth(58.98e6, SLO, 45.1, RTT) == pytest.approx(694.6996e6, rel=1e-6)
    assert isinstance(critical_bandwidth(58.98e6, SLO, 45.1, RTT), float)


def test_critical_bandwidth_broadcasts_over_an_rtt_grid() -> None:
    rtts = np.array([0.0, 20.0, 104.9, SLO - 45.1, 200.0, math.nan])
    b = critical_bandwidth(58.98e6, SLO, 45.1, rtts)
    assert isinstance(b, np.ndarray)
    assert b.shape == rtts.shape
    assert b[0] == pytest.approx(58.98e6 / 0.1049)
    assert b[1] == pytest.approx(694.6996e6, rel=1e-6)
    assert b[2] > b[1]
    assert np.isinf(b[3:]).all()  # zero, negative and NaN slack are infeasible


def test_zero_payload_needs_no_bandwidth_only_with_slack() -> None:
    assert critical_bandwidth(0.0, SLO, 135.6, RTT) == math.inf  # 135.6 + 20 > 150 ms
    assert critical_bandwidth(0.0, SLO, 100.0, RTT) == 0.0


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
    curve = service_curve("front", DETECTION, 200.0, SLO)
    assert [s.config for s in curve.steps] == ["ed1-vehicle"]
    assert {reason for _, reason in curve.dropped} == {"infeasible at this RTT"}
    assert curve.utility_at(1e12) == ED1.utility


def test_ties_in_bandwidth_keep_higher_utility_then_config_id() -> None:
    a = Candidate("b-cloud", 1e6, 10.0, 0.5, 0.5, False)
    better = Candidate("c-cloud", 1e6, 10.0, 0.6, 0.6, False)
    twin = Candidate("a-cloud", 1e6, 10.0, 0.6, 0.6, False)
    local = Candidate("z-vehicle", 0.0, 100.0, 0.4, 0.4, True)
    worse_local = Candidate("y-vehicle", 0.0, 100.0, 0.3, 0.3, True)
    for order in ([a, better, twin, local, worse_local], [worse_local, twin, local, better, a]):
        curve = service_curve("s", order, RTT, SLO)
        assert [s.config for s in curve.steps] == ["z-vehicle", "a-cloud"]
        assert dict(curve.dropped) == {
            "y-vehicle": "dominated by z-vehicle",
            "c-cloud": "dominated by a-cloud",
            "b-cloud": "dominated by a-cloud",
        }


def test_utility_at_is_the_step_function() -> None:
    """A grant buys a step when it is at least its b_c, exactly."""
    curve = service_curve("front", DETECTION, RTT, SLO)
    b = curve.steps[1].bandwidth_bps
    assert curve.utility_at(0.0) == ED1.utility
    assert curve.utility_at(b * (1 - 1e-6)) == ED1.utility
    assert curve.utility_at(math.nextafter(b, 0.0)) == ED1.utility
    assert curve.utility_at(b) == ED2_INPUT_JPEG90.utility
    assert curve.step_at(1e12).config == "ed4-input-raw"
    with pytest.raises(ValueError):
        curve.utility_at(math.nan)
    with pytest.raises(ValueError):
        curve.utility_at(-1.0)


def test_vectorised_curves_equal_one_at_a_time() -> None:
    rtts = np.arange(0.0, 200.0, 7.0)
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


@st.composite
def staircase_inputs(draw: st.DrawFn) -> tuple[list[Candidate], float, float]:
    """A service's candidates, an RTT and an SLO, with execution times often exactly on the
    boundaries: t_exec = t_SLO (an on-vehicle model just meets it), t_exec = t_SLO - t_RTT (no
    slack: infeasible), or a hair below it (slack so small b_c overflows). Accuracy and
    utility are drawn independently (f_s need not be the identity); utilities often tie."""
    t_slo = draw(st.floats(10.0, 300.0))
    rtt = draw(st.one_of(st.floats(0.0, 300.0), st.just(0.0), st.just(t_slo)))
    boundary = [t_slo, max(t_slo - rtt, 0.0), max(math.nextafter(t_slo - rtt, 0.0), 0.0)]
    t_exec = st.one_of(st.floats(0.0, 300.0), st.sampled_from(boundary))
    candidates = draw(
        st.lists(
            st.builds(
                Candidate,
                config=st.text("abcdefgh", min_size=1, max_size=3),
                size_bits=st.one_of(st.floats(1.0, 1e8), st.just(1.0)),
                t_exec_ms=t_exec,
                accuracy=st.integers(0, 1000).map(lambda k: k / 1000),
                utility=st.integers(0, 20).map(lambda k: k / 20),
                on_vehicle=st.booleans(),
            ),
            min_size=1,
            max_size=12,
            unique_by=lambda c: c.config,
        ).filter(lambda cs: any(c.on_vehicle for c in cs))
    )
    return candidates, rtt, t_slo


def formula_bandwidth(c: Candidate, rtt: float, t_slo: float) -> float:
    """b_c of eq. (bandwidth-step) written out here, not through critical_bandwidth: inf at a
    slack up to the resolution or a b_c past the physical ceiling."""
    slack = Fraction(t_slo) - Fraction(c.t_exec_ms) - Fraction(rtt)  # exact, in ms
    if not slack > Fraction(SLACK_RESOLUTION_MS):
        return math.inf
    b_c = Fraction(c.size_bits) * 1000 / slack
    return float(b_c) if b_c <= MAX_BANDWIDTH_BPS else math.inf


@settings(max_examples=200, deadline=None)
@given(inputs=staircase_inputs())
def test_staircase_is_the_max_over_models(inputs: tuple[list[Candidate], float, float]) -> None:
    """U_s(b) = max over models of U_m(b), floored by the on-vehicle model (section 3.2).

    Checked against b_c from the formula, just below and just above every step, so a step
    placed late (or early) would show; every step carries its own candidate's accuracy."""
    candidates, rtt, t_slo = inputs
    curve = service_curve("s", candidates, rtt, t_slo)
    steps = curve.steps
    by_config = {c.config: c for c in candidates}
    assert all(a.bandwidth_bps < b.bandwidth_bps for a, b in pairwise(steps))
    assert all(a.utility < b.utility for a, b in pairwise(steps))
    assert sorted([s.config for s in steps] + [c for c, _ in curve.dropped]) == sorted(
        c.config for c in candidates
    )
    on_vehicle = [c for c in candidates if c.on_vehicle]
    meets = [c for c in on_vehicle if c.t_exec_ms <= t_slo]
    fastest = min(c.t_exec_ms for c in on_vehicle)
    floor = meets or [c for c in on_vehicle if c.t_exec_ms == fastest]
    late = not meets  # the paper's rule: a late floor earns f_s(0) = 0 here, accuracy 0
    floor_utility = 0.0 if late else max(c.utility for c in floor)
    assert steps[0].utility == floor_utility
    for step in steps:
        c = by_config[step.config]
        if late and c in floor:
            assert (step.accuracy, step.utility) == (0.0, 0.0)
        else:
            assert (step.accuracy, step.utility) == (c.accuracy, c.utility)
    for config, reason in curve.dropped:
        c = by_config[config]
        if c.on_vehicle and c not in floor:
            assert reason == "misses the SLO on the vehicle"
        elif not c.on_vehicle and formula_bandwidth(c, rtt, t_slo) == math.inf:
            assert reason == "infeasible at this RTT"
        else:
            assert reason.startswith("dominated by ")

    def brute(b: float) -> float:
        cloud = (
            c.utility
            for c in candidates
            if not c.on_vehicle
            and formula_bandwidth(c, rtt, t_slo) < math.inf
            and math.ceil(formula_bandwidth(c, rtt, t_slo)) <= b
        )
        return max([floor_utility, *cloud])

    for step in steps[1:]:
        b_c = formula_bandwidth(by_config[step.config], rtt, t_slo)
        assert b_c <= step.bandwidth_bps <= math.ceil(b_c * (1 + 1e-15))  # whole bits/s, up
        below, above = math.nextafter(step.bandwidth_bps, 0.0), step.bandwidth_bps
        assert curve.utility_at(below) < step.utility <= curve.utility_at(above)
    probes = [0.0, 1e6, 1e9, 1e15, math.inf]
    for c in candidates:
        b_c = formula_bandwidth(c, rtt, t_slo)
        if not c.on_vehicle and b_c < math.inf:
            probes += [b_c * (1 - 1e-6), b_c, math.ceil(b_c), b_c * (1 + 1e-6)]
    for b in probes:
        assert curve.utility_at(b) == brute(b)
        assert curve.utility_at(b) >= steps[0].utility


def test_on_vehicle_candidates_must_meet_the_slo() -> None:
    """A more accurate on-vehicle model that misses the SLO is no step; the one that meets it
    is the floor."""
    slow = Candidate("ed3-vehicle", 0.0, 180.0, 0.45, 0.45, True)
    curve = service_curve("front", (*DETECTION, slow), RTT, SLO)
    assert curve.steps[0].config == "ed1-vehicle"
    assert dict(curve.dropped)["ed3-vehicle"] == "misses the SLO on the vehicle"
    exact = Candidate("ed3-vehicle", 0.0, SLO, 0.45, 0.45, True)  # t_exec = t_SLO meets it
    assert service_curve("front", (ED1, exact), RTT, SLO).steps[0].config == "ed3-vehicle"


def test_without_an_on_vehicle_model_within_the_slo_the_fastest_is_the_floor() -> None:
    slower = Candidate("ed3-vehicle", 0.0, 300.0, 0.45, 0.45, True)
    fast = Candidate("ed1-vehicle", 0.0, 200.0, 0.40, 0.40, True)
    twin = Candidate("ed0-vehicle", 0.0, 200.0, 0.35, 0.35, True)  # tied for fastest
    floor = vehicle_floor((slower, fast, twin, ED4_INPUT_JPEG90), SLO)
    assert floor.slow_floor and floor.usable == (fast, twin) and floor.missing_slo == (slower,)
    curve = service_curve("front", (slower, fast, twin, ED4_INPUT_JPEG90), RTT, SLO, None)
    assert [s.config for s in curve.steps] == ["ed1-vehicle", "ed4-input-jpeg90"]
    assert dict(curve.dropped) == {
        "ed3-vehicle": "misses the SLO on the vehicle",
        "ed0-vehicle": "dominated by ed1-vehicle",
    }
    assert not vehicle_floor(DETECTION, SLO).slow_floor


def test_critical_bandwidth_of_a_tiny_slack_is_infinite_without_a_warning() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert critical_bandwidth(1e8, 5e-324, 0.0, 0.0) == math.inf
        b = critical_bandwidth(1e8, np.array([5e-324, 100.0]), 0.0, 0.0)
    assert isinstance(b, np.ndarray) and b[0] == math.inf and b[1] == pytest.approx(1e9)


def test_grid_point_is_the_one_rtt_rule() -> None:
    grid = (0.0, 0.010, 0.020)
    assert grid_point(grid, 0.0) == (0, True)
    assert grid_point(grid, 1e-13) == (0, True)  # within the absolute tolerance at 0
    assert grid_point(grid, 1e-9) == (1, False)
    assert grid_point(grid, 0.015) == (2, False)
    assert grid_point(grid, 0.020 * (1 + RTT_RTOL / 2)) == (2, True)
    assert grid_point(grid, 0.020 * (1 - RTT_RTOL / 2)) == (2, True)
    assert grid_point(grid, 0.020 * (1 + 2 * RTT_RTOL)) == (3, False)
    for rtt in (0.0, 1e-13, 0.005, 0.01, 0.0200000000001, 0.021):
        i, _ = grid_point(grid, rtt)
        assert all(not rtt_fits(rtt, g) for g in grid[:i])
        assert i == len(grid) or rtt_fits(rtt, grid[i])


@settings(max_examples=200, deadline=None)
@given(
    grid=st.lists(st.floats(0.0, 0.3), min_size=1, max_size=8, unique=True).map(sorted),
    pick=st.integers(0, 7),
    nudge=st.sampled_from([0.0, -2e-9, -5e-10, 5e-10, 2e-9, 1e-13, 5e-3]),
    rtt=st.floats(0.0, 0.4),
)
def test_rtt_grid_is_grid_point(grid: list[float], pick: int, nudge: float, rtt: float) -> None:
    """The bundle's precomputed lookup gives grid_point's answer, on and near grid points."""
    lookup = RttGrid(grid)
    near = grid[pick % len(grid)]
    for r in (rtt, max(near * (1 + nudge), 0.0), max(near + nudge, 0.0)):
        assert lookup.locate(r) == grid_point(grid, r)


def test_a_late_on_vehicle_floor_earns_nothing() -> None:
    """The paper's rule (eq. model-utility): the on-vehicle model slower than the SLO (this
    CPU's ED1 at 413.8 ms) earns f_s(0) with accuracy 0, so a cloud configuration less
    accurate than it is a step, not "dominated" by a floor that is never on time. "keep"
    (late_utility None) is the old rule: the floor keeps its accuracy."""
    late_ed1 = cand("ed1-vehicle", 0.0, 413.8, 0.401)
    weak = cand("ed0-input-jpeg90", 0.5, 40.0, 0.30)
    paper = service_curve("front", (late_ed1, weak, ED4_INPUT_JPEG90), RTT, SLO)
    assert [(s.config, s.utility, s.accuracy) for s in paper.steps] == [
        ("ed1-vehicle", 0.0, 0.0),
        ("ed0-input-jpeg90", 0.30, 0.30),
        ("ed4-input-jpeg90", 0.487, 0.487),
    ]
    weighted = service_curve("front", (late_ed1, weak), RTT, SLO, late_utility=0.1)
    assert weighted.steps[0].utility == 0.1
    kept = service_curve("front", (late_ed1, weak, ED4_INPUT_JPEG90), RTT, SLO, None)
    assert [s.config for s in kept.steps] == ["ed1-vehicle", "ed4-input-jpeg90"]
    assert kept.steps[0].accuracy == 0.401
    assert dict(kept.dropped)["ed0-input-jpeg90"] == "dominated by ed1-vehicle"


def test_slack_is_exact_in_milliseconds() -> None:
    """t_exec on a 0.1 ms lattice plus an integer RTT equal to the SLO (150 or 250 ms) leaves
    no slack: infeasible. Computed in seconds, 63 of these pairs left a positive residue
    (8.7e-18 s) and a finite b_c of ~1e23 bit/s. `slack` has the exact sign of the binary
    floats' slack; below SLACK_RESOLUTION_MS it is no slack (a hair faster is still late)."""
    t_exec = np.arange(3001) / 10
    rtt = np.arange(301.0)
    pairs = [(slo, t, r) for slo in (150.0, 250.0) for r in rtt for t in t_exec if t + r == slo]
    assert len(pairs) == 151 + 251
    in_seconds = [p for p in pairs if p[0] / 1e3 - p[1] / 1e3 - p[2] / 1e3 > 0.0]
    assert len(in_seconds) == 63
    for slo, t, r in pairs:
        assert critical_bandwidth(1e6, slo, t, r) == math.inf
        assert slack(slo, math.nextafter(t, -1.0), r) > 0.0  # a hair faster: exact sign
        assert slack(slo, math.nextafter(t, math.inf), r) < 0.0
        assert critical_bandwidth(1e6, slo, math.nextafter(t, -1.0), r) == math.inf
        assert critical_bandwidth(1.0, slo, t - 2 * SLACK_RESOLUTION_MS, r) < math.inf


def _decimal(value: float) -> Decimal:
    """A float as the decimal its shortest representation spells (what a person typed)."""
    return Decimal(repr(value))


@pytest.mark.parametrize(("slo", "step"), [(150.0, 0.1), (250.0, 0.01), (150.0, 0.25)])
def test_times_that_add_up_in_decimal_are_infeasible_on_any_grid(slo: float, step: float) -> None:
    """Issue 19: t_exec 147.6 ms at RTT 2.4 ms (grid 0:250:0.1) had a binary slack of 5.8e-15
    ms and a step at 1.7e23 bit/s. Every t_exec on a 0.1 ms lattice (and the published
    mtr-tracks-raw time) plus a grid RTT that equals the SLO in decimal is infeasible."""
    from curves.compile import rtt_grid

    grid = rtt_grid(0.0, 250.0, step)
    times = {_decimal(t): t for t in [round(k * 0.1, 1) for k in range(1, 2500)] + [45.86]}
    pairs = [
        (times[_decimal(slo) - _decimal(r)], r)
        for r in grid
        if _decimal(slo) - _decimal(r) in times
    ]
    assert len(pairs) > 100
    if step != 0.25:  # multiples of 0.25 and 0.5 are exact in binary
        assert any(slack(slo, t, r) != 0.0 for t, r in pairs)  # what the resolution is for
    for t, r in pairs:
        assert critical_bandwidth(146.2e3, slo, t, r) == math.inf, (t, r)
    assert critical_bandwidth(1e6, 150.0, 147.6, 2.4) == math.inf


@settings(max_examples=300, deadline=None)
@given(
    size=st.floats(0.0, 1e12),
    t_exec=st.floats(0.0, 300.0),
    rtt=st.floats(0.0, 300.0),
)
def test_no_step_is_above_the_physical_ceiling(size: float, t_exec: float, rtt: float) -> None:
    """Whatever the slack, b_c is a whole number of bits/s up to MAX_BANDWIDTH_BPS, or inf,
    and never below what the exact slack needs."""
    b = critical_bandwidth(size, SLO, t_exec, rtt)
    exact = Fraction(SLO) - Fraction(t_exec) - Fraction(rtt)
    if b == math.inf:
        assert exact <= Fraction(SLACK_RESOLUTION_MS) or (
            exact > 0 and Fraction(size) * 1000 / exact > MAX_BANDWIDTH_BPS * (1 - 1e-15)
        )
    else:
        assert b == math.floor(b) <= MAX_BANDWIDTH_BPS
        assert exact > Fraction(SLACK_RESOLUTION_MS)
        assert Fraction(b) >= Fraction(size) * 1000 / exact * (1 - Fraction(1, 10**15))
