"""The transmission model (docs/replay-format.md): a fluid link shared by paced services.

At each instant the link carries at most the trace's capacity C, and each service with a frame
in flight gets min(r_s, C r_s / R), r_s its allocated rate and R the sum of the rates of the
services sending at that instant: every sender is scaled by the same theta = min(1, C / R), so
the senders together never carry more than C and none more than its rate. A frame sends from
its start until the first of: all its bits delivered (on time), its deadline (late: nothing
after it could make the frame on time), or the next frame of its service starting to send
(dropped, late). A frame counts as delivered at S (1 - DELIVERY_RTOL) bits, which absorbs the
rounding of S / b_c (a transfer at exactly its critical bandwidth ends at its deadline).

`fluid` is a pure function of the link cut into periods (`curves.replay.link.cut`), the rates
and the frames. Times are local to each period's start, so a window keeps its precision over
hours (3600 s in float64 is 4.5e-13 s coarse, more than a 60 ms window's tolerance).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from curves.replay.link import PeriodCut

DELIVERY_RTOL = 1e-12
"""A frame is on time when S (1 - DELIVERY_RTOL) of its S bits arrive by its deadline."""


@dataclass(frozen=True)
class Sends:
    """The frames that are sent, one row each: the service, the period in which sending
    starts and the start within it (seconds from the period's start, below its length), the
    window from start to deadline (> 0) and the size S in bits (> 0)."""

    service: npt.NDArray[np.int64]
    period: npt.NDArray[np.int64]
    offset_s: npt.NDArray[np.float64]
    window_s: npt.NDArray[np.float64]
    bits: npt.NDArray[np.float64]


@dataclass(frozen=True)
class Delivery:
    """Per frame (in `Sends` order): the bits delivered within its window (S when on time),
    whether all arrived by the deadline, when (seconds from the start of the replay; NaN if
    not) and whether the next frame dropped it; per period and service, the bits sent."""

    delivered_bits: npt.NDArray[np.float64]
    on_time: npt.NDArray[np.bool_]
    done_s: npt.NDArray[np.float64]
    dropped: npt.NDArray[np.bool_]
    sent_bits: npt.NDArray[np.float64]


def fluid(
    starts_s: Sequence[float],
    lengths_s: Sequence[float],
    link: PeriodCut,
    rates_bps: npt.NDArray[np.float64],
    sends: Sends,
) -> Delivery:
    """Replay the frames over the link. Period j starts at `starts_s[j]` and lasts
    `lengths_s[j]`; within it the capacity is `link`'s pieces of period j (bits/s, from local
    times) and each service s is paced at `rates_bps[j, s]`.

    A period in which the services that may send (those with a frame in flight or starting)
    have rates summing to at most its lowest capacity has theta = 1 throughout: each service
    advances alone (`_Flight.alone`). Otherwise, between events (a start, a deadline, a
    capacity change, a completion) the senders are fixed, so each advances by r_s times the same
    virtual time V = integral of theta, and the next completion is the smallest remaining
    bits / r_s, found without stepping through time (`_Flight.shared`).
    """
    order = np.lexsort((sends.offset_s, sends.period))
    flight = _Flight(sends, order, rates_bps.shape[1])
    first = np.searchsorted(sends.period[order], np.arange(len(lengths_s) + 1)).tolist()
    low = link.low.tolist()
    starting = [set(flight.service[a:b]) for a, b in itertools.pairwise(first)]
    sent = np.zeros(rates_bps.shape)
    pieces_from = link.first.tolist()
    capacity = (link.starts.tolist(), link.values.tolist())
    for j, (start, length) in enumerate(zip(starts_s, lengths_s, strict=True)):
        rate = rates_bps[j].tolist()
        frames = range(first[j], first[j + 1])
        if sum(rate[s] for s in starting[j].union(flight.live)) <= low[j]:
            sent[j] = flight.alone(start, length, rate, frames)
        else:
            pieces = range(pieces_from[j], pieces_from[j + 1])
            sent[j] = flight.shared(start, length, rate, frames, capacity, pieces)
        for s in flight.live:  # carried into the next period
            flight.due[s] -= length
    for s in flight.live:  # past the last period's end only by rounding: late
        f = flight.active[s]
        flight.delivered[f] = flight.target[f] - flight.remaining[s]
    back = np.empty(len(order), dtype=np.int64)
    back[order] = np.arange(len(order))
    done_s = np.array(flight.done)[back]
    return Delivery(
        np.array(flight.delivered)[back],
        ~np.isnan(done_s),
        done_s,
        np.array(flight.dropped, dtype=bool)[back],
        sent,
    )


class _Flight:
    """The transport's state: per frame (in period and start order) its outcome so far, per
    service the frame it has in flight, its bits still to deliver (to the frame's target) and
    its deadline (local to the current period)."""

    def __init__(self, sends: Sends, order: npt.NDArray[np.intp], services: int) -> None:
        self.service: list[int] = sends.service[order].tolist()
        self.offset: list[float] = sends.offset_s[order].tolist()
        self.deadline: list[float] = (sends.offset_s[order] + sends.window_s[order]).tolist()
        self.bits: list[float] = sends.bits[order].tolist()
        self.target: list[float] = (sends.bits[order] * (1.0 - DELIVERY_RTOL)).tolist()
        n = len(order)
        self.delivered = [0.0] * n
        self.done = [math.nan] * n
        self.dropped = [False] * n
        self.active = [-1] * services
        self.remaining = [0.0] * services
        self.due = [0.0] * services
        self.live: list[int] = []  # services with a frame in flight

    def _end(self, s: int, dropped: bool = False) -> None:
        """Service s's frame stops, late: what it delivered so far is final."""
        f = self.active[s]
        self.delivered[f] = self.target[f] - self.remaining[s]
        self.dropped[f] = dropped
        self.live.remove(s)
        self.active[s] = -1

    def _start(self, i: int) -> None:
        """Frame i starts sending; its service's frame still in flight is dropped."""
        s = self.service[i]
        if self.active[s] >= 0:
            self._end(s, dropped=True)
        self.active[s], self.remaining[s], self.due[s] = i, self.target[i], self.deadline[i]
        self.live.append(s)

    def alone(self, start: float, length: float, rate: list[float], frames: range) -> list[float]:
        """A period with theta = 1: each frame advances at its service's rate from when it
        started (or the period did) to its completion, its deadline or the next start."""
        sent = [0.0] * len(rate)
        since = [0.0] * len(rate)  # when each frame in flight last advanced
        remaining, due = self.remaining, self.due

        def advance(s: int, until: float) -> None:
            r, t0 = rate[s], since[s]
            end = due[s] if due[s] < until else until
            if r > 0.0 and remaining[s] <= r * (end - t0):  # completes
                f = self.active[s]
                sent[s] += remaining[s]
                self.delivered[f], self.done[f] = self.bits[f], start + t0 + remaining[s] / r
                self.live.remove(s)
                self.active[s] = -1
                return
            progress = r * (end - t0)
            remaining[s] -= progress
            sent[s] += progress
            since[s] = end
            if end == due[s]:  # its deadline: late
                self._end(s)

        for i in frames:
            s = self.service[i]
            if self.active[s] >= 0:
                advance(s, self.offset[i])
            self._start(i)
            since[s] = self.offset[i]
        for s in self.live[:]:
            advance(s, length)
        return sent

    def shared(
        self,
        start: float,
        length: float,
        rate: list[float],
        frames: range,
        capacity: tuple[list[float], list[float]],
        pieces: range,
    ) -> list[float]:
        """A period whose senders may exceed the capacity, event by event; `capacity` holds
        every piece's local start and capacity, `pieces` this period's."""
        sent = [0.0] * len(rate)
        remaining, due, live, offset = self.remaining, self.due, self.live, self.offset
        times, caps = capacity
        inf = math.inf
        k, last = pieces.start, pieces.stop
        c = caps[k]
        edge = times[k + 1] if k + 1 < last else inf
        tau, i, stop = 0.0, frames.start, frames.stop
        while True:  # one event per pass: a completion, a deadline, a start or the end
            next_due, total, smallest, who = inf, 0.0, inf, -1
            for s in live:
                if due[s] < next_due:
                    next_due = due[s]
                r = rate[s]
                if r > 0.0:
                    total += r
                    x = remaining[s] / r
                    if x < smallest:
                        smallest, who = x, s
            until = offset[i] if i < stop else length
            if next_due < until:
                until = next_due
            if length < until:
                until = length
            if tau < until:
                if who < 0:  # nothing in flight progresses: skip to the next event
                    v, t, completes = 0.0, until, False
                elif c >= total and edge >= until:  # one piece, theta = 1: no walk
                    completes = smallest <= until - tau
                    v = smallest if completes else until - tau
                    t = tau + v if tau + v < until else until
                else:
                    v, t, completes = 0.0, tau, False
                    while True:  # through the capacity pieces up to `until` or a completion
                        end = edge if edge < until else until
                        theta = 1.0 if c >= total else c / total
                        dv = theta * (end - t)
                        if theta > 0.0 and v + dv >= smallest:
                            t = min(t + (smallest - v) / theta, end)
                            v, completes = smallest, True
                            break
                        v, t = v + dv, end
                        if end >= until:
                            break
                        k += 1
                        c = caps[k]
                        edge = times[k + 1] if k + 1 < last else inf
                if v > 0.0:
                    for s in live:
                        progress = rate[s] * v
                        remaining[s] -= progress
                        sent[s] += progress
                tau = t
                while edge <= tau:  # the piece that holds tau
                    k += 1
                    c = caps[k]
                    edge = times[k + 1] if k + 1 < last else inf
                if completes:
                    remaining[who] = 0.0
                    for s in live[:]:
                        if remaining[s] <= 0.0:
                            f = self.active[s]
                            self.delivered[f], self.done[f] = self.bits[f], start + tau
                            live.remove(s)
                            self.active[s] = -1
            if next_due <= tau:  # deadlines: late
                for s in live[:]:
                    if due[s] <= tau:
                        self._end(s)
            while i < stop and offset[i] <= tau:  # starts: an older frame is dropped
                self._start(i)
                i += 1
            if tau >= length:
                return sent
