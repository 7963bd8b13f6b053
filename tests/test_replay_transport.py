"""The fluid transmission model (curves.replay.transport): sharing by hand calculation, the
drop and stall rules, and conservation over random links (hypothesis)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from curves.replay.link import cut
from curves.replay.transport import DELIVERY_RTOL, Sends, fluid


def _run(
    periods: list[tuple[float, list[tuple[float, float]]]],
    rates: list[list[float]],
    frames: list[tuple[int, int, float, float, float]],
    event_by_event: bool = False,
):
    """Periods as (length, [(local start, Mbps), ...]); frames (service, period, offset,
    window, megabits). `event_by_event` hides the periods' lowest capacities, so no period
    takes the fast path."""
    lengths = [length for length, _ in periods]
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    edges = np.concatenate(
        [[start + t for t, _ in pieces] for start, (_, pieces) in zip(starts, periods, strict=True)]
        + [[starts[-1] + lengths[-1]]]
    )
    values = np.array([mbps * 1e6 for _, pieces in periods for _, mbps in pieces])
    link = cut(edges, values, np.append(starts, starts[-1] + lengths[-1]))
    if event_by_event:
        link = replace(link, low=np.full(len(lengths), -1.0))
    service, period, offset, window, mb = (np.array(c) for c in zip(*frames, strict=True))
    sends = Sends(service.astype(np.int64), period.astype(np.int64), offset, window, mb * 1e6)
    return fluid(starts.tolist(), lengths, link, np.array(rates) * 1e6, sends)


def test_services_share_the_link_in_proportion_to_their_rates() -> None:
    # A: 1 Mb at 12.5 Mbps from 0; B: 2 Mb at 25 Mbps from 50 ms; deadlines 80 ms later.
    frames = [(0, 0, 0.0, 0.08, 1.0), (1, 0, 0.05, 0.08, 2.0)]
    ample = _run([(1.0, [(0.0, 37.5)])], [[12.5, 25.0]], frames)
    assert ample.on_time.all() and ample.done_s.tolist() == pytest.approx([0.08, 0.13])
    # At 18.75 Mbps: A alone 50 ms (0.625 Mb); both at half their rates until A's deadline
    # (A +0.1875, B 0.375); then B alone at 18.75 of its 25 Mbps to its deadline (+0.9375).
    half = _run([(1.0, [(0.0, 18.75)])], [[12.5, 25.0]], frames)
    assert not half.on_time.any() and not half.dropped.any()
    np.testing.assert_allclose(half.delivered_bits, [0.8125e6, 1.3125e6])
    np.testing.assert_allclose(half.sent_bits[0], [0.8125e6, 1.3125e6])
    # The capacity halves 60 ms in: both at full rate 50-60 ms, then as above.
    dropping = _run([(1.0, [(0.0, 37.5), (0.06, 18.75)])], [[12.5, 25.0]], frames)
    np.testing.assert_allclose(dropping.delivered_bits, [0.875e6, 1.4375e6])


def test_a_frame_still_sending_when_the_next_starts_is_dropped() -> None:
    # 146,200 bits at 0.794 Mbps need 184 ms; the next frame starts 100 ms later.
    frames = [(0, 0, 0.0, 0.184, 0.1462), (0, 0, 0.1, 0.184, 0.1462)]
    log = _run([(0.5, [(0.0, 100.0)])], [[0.794]], frames)
    assert log.dropped.tolist() == [True, False] and not log.on_time.any()
    assert log.delivered_bits[0] == pytest.approx(0.794e6 * 0.1)
    assert log.delivered_bits[1] == pytest.approx(0.794e6 * 0.184)  # late at its deadline


def test_a_frame_carries_across_periods_at_the_new_rate_and_stalls_at_zero() -> None:
    # 1 Mb from 0.45 s in a 0.5 s period at 10 Mbps: 0.5 Mb by the boundary.
    frame = [(0, 0, 0.45, 0.2, 1.0)]
    on = _run([(0.5, [(0.0, 50.0)]), (0.5, [(0.0, 50.0)])], [[10.0], [10.0]], frame)
    assert on.on_time[0] and on.done_s[0] == pytest.approx(0.55)
    np.testing.assert_allclose(on.sent_bits[:, 0], [0.5e6, 0.5e6 * (1 - 2 * DELIVERY_RTOL)])
    faster = _run([(0.5, [(0.0, 50.0)]), (0.5, [(0.0, 50.0)])], [[10.0], [20.0]], frame)
    assert faster.done_s[0] == pytest.approx(0.525)
    stalled = _run([(0.5, [(0.0, 50.0)]), (0.5, [(0.0, 50.0)])], [[10.0], [0.0]], frame)
    assert not stalled.on_time[0] and stalled.delivered_bits[0] == pytest.approx(0.5e6)


def test_a_transfer_at_exactly_its_critical_bandwidth_is_on_time() -> None:
    # b_c = S / slack; 3600 s into a replay the window is kept local to its period
    slack = 0.150 - 0.0705 - 0.020
    bits = 1.63e6
    frames = [(0, 1, 0.123456789, slack, bits / 1e6)]
    log = _run(
        [(3600.0, [(0.0, 100.0)]), (0.5, [(0.0, 100.0)])], [[1.0], [bits / slack / 1e6]], frames
    )
    assert log.on_time[0] and log.done_s[0] <= 3600.0 + 0.123456789 + slack


@st.composite
def links(draw: st.DrawFn):
    """Random periods, piecewise capacity (zeros included), rates and overlapping frames."""
    n_periods = draw(st.integers(1, 4))
    services = draw(st.integers(1, 4))
    periods = []
    for _ in range(n_periods):
        length = draw(st.floats(0.05, 1.0))
        cuts = sorted(draw(st.lists(st.floats(0.0, length, exclude_max=True), max_size=4)))
        pieces = [(0.0, draw(st.floats(0.0, 50.0)))]
        pieces += [(t, draw(st.floats(0.0, 50.0))) for t in dict.fromkeys(cuts) if t > 0.0]
        periods.append((length, pieces))
    rates = [[draw(st.floats(0.0, 40.0)) for _ in range(services)] for _ in range(n_periods)]
    frames = []
    for _ in range(draw(st.integers(1, 12))):
        j = draw(st.integers(0, n_periods - 1))
        frames.append(
            (
                draw(st.integers(0, services - 1)),
                j,
                draw(st.floats(0.0, periods[j][0], exclude_max=True)),
                draw(st.floats(1e-3, 0.5)),
                draw(st.floats(1e-3, 5.0)),
            )
        )
    return periods, rates, frames


@settings(max_examples=200, deadline=None)
@given(links())
def test_conservation(case) -> None:
    """Per period the services together never send more than the link's capacity over it,
    and none more than its rate; no frame gets more than its size; bits sent are bits
    delivered."""
    periods, rates, frames = case
    log = _run(periods, rates, frames)
    for j, (length, pieces) in enumerate(periods):
        times = [t for t, _ in pieces] + [length]
        capacity = sum((b - a) * mbps * 1e6 for (a, mbps), b in zip(pieces, times[1:], strict=True))
        assert log.sent_bits[j].sum() <= capacity * (1 + 1e-9) + 1e-6
        for s, rate in enumerate(rates[j]):
            assert log.sent_bits[j, s] <= rate * 1e6 * length * (1 + 1e-9) + 1e-6
    bits = np.array([f[4] for f in frames]) * 1e6
    assert (log.delivered_bits <= bits).all()
    np.testing.assert_array_equal(log.delivered_bits[log.on_time], bits[log.on_time])
    delivered = np.where(log.on_time, bits * (1 - DELIVERY_RTOL), log.delivered_bits)
    assert log.sent_bits.sum() == pytest.approx(delivered.sum(), rel=1e-9, abs=1e-6)
    assert (log.on_time <= ~log.dropped).all()


@settings(max_examples=200, deadline=None)
@given(links())
def test_periods_that_cannot_saturate_take_the_fast_path_to_the_same_result(case) -> None:
    """`_Flight.alone` (theta = 1: each service alone) and the event-by-event path agree
    wherever the first applies; forcing every period through the second changes nothing."""
    periods, rates, frames = case
    fast = _run(periods, rates, frames)
    slow = _run(periods, rates, frames, event_by_event=True)
    np.testing.assert_allclose(fast.delivered_bits, slow.delivered_bits, rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(fast.sent_bits, slow.sent_bits, rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(fast.done_s, slow.done_s, rtol=1e-9, atol=1e-12)
    assert (fast.on_time == slow.on_time).all() and (fast.dropped == slow.dropped).all()
