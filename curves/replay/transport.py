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

    Between events (a start, a deadline, a capacity change, a completion) the set of senders
    is fixed, so each advances by r_s times the same virtual time V = integral of theta: the
    next completion is the smallest remaining bits / r_s, found without stepping through time.
    """
    n = len(sends.bits)
    order = np.lexsort((sends.offset_s, sends.period))
    service = sends.service[order].tolist()
    offset = sends.offset_s[order].tolist()
    deadline = (sends.offset_s[order] + sends.window_s[order]).tolist()
    bits = sends.bits[order].tolist()
    target = (sends.bits[order] * (1.0 - DELIVERY_RTOL)).tolist()
    first = np.searchsorted(sends.period[order], np.arange(len(lengths_s) + 1)).tolist()
    delivered = [0.0] * n
    done = [math.nan] * n
    dropped = [False] * n
    sent = np.zeros(rates_bps.shape)
    services = rates_bps.shape[1]
    active = [-1] * services  # the frame each service has in flight
    remaining = [0.0] * services  # its bits still to deliver (to `target`)
    due = [0.0] * services  # its deadline, local to the current period
    live: list[int] = []  # services with a frame in flight
    inf = math.inf
    times, caps = link.starts.tolist(), link.values.tolist()
    pieces_from = link.first.tolist()
    for j, (start, length) in enumerate(zip(starts_s, lengths_s, strict=True)):
        rate = rates_bps[j].tolist()
        sent_j = [0.0] * services
        k, pieces = pieces_from[j], pieces_from[j + 1]
        c = caps[k]
        edge = times[k + 1] if k + 1 < pieces else inf
        tau, i, stop = 0.0, first[j], first[j + 1]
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
            next_start = offset[i] if i < stop else inf
            until = min(next_start, next_due, length)
            if tau < until:
                if who < 0:  # nothing in flight progresses: skip to the next event
                    v, t, completes = 0.0, until, False
                elif c >= total and edge >= until:  # one piece, theta = 1: no walk
                    completes = smallest <= until - tau
                    v = smallest if completes else until - tau
                    t = min(tau + v, until)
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
                        c, edge = caps[k], times[k + 1] if k + 1 < pieces else inf
                if v > 0.0:
                    for s in live:
                        progress = rate[s] * v
                        remaining[s] -= progress
                        sent_j[s] += progress
                tau = t
                while edge <= tau:  # the piece that holds tau
                    k += 1
                    c, edge = caps[k], times[k + 1] if k + 1 < pieces else inf
                if completes:
                    remaining[who] = 0.0
                    for s in [s for s in live if remaining[s] <= 0.0]:
                        f = active[s]
                        delivered[f], done[f] = bits[f], start + tau
                        live.remove(s)
                        active[s] = -1
            if next_due <= tau:  # deadlines: late
                for s in [s for s in live if due[s] <= tau]:
                    f = active[s]
                    delivered[f] = target[f] - remaining[s]
                    live.remove(s)
                    active[s] = -1
            while i < stop and offset[i] <= tau:  # starts: an older frame is dropped
                s = service[i]
                if active[s] >= 0:
                    f = active[s]
                    delivered[f], dropped[f] = target[f] - remaining[s], True
                    live.remove(s)
                active[s], remaining[s], due[s] = i, target[i], deadline[i]
                live.append(s)
                i += 1
            if tau >= length:
                break
        sent[j] = sent_j
        for s in live:  # carried into the next period
            due[s] -= length
    for s in live:  # past the last period's end only by rounding: late
        delivered[active[s]] = target[active[s]] - remaining[s]
    back = np.empty(n, dtype=np.int64)
    back[order] = np.arange(n)
    done_s = np.array(done)[back]
    return Delivery(
        np.array(delivered)[back],
        ~np.isnan(done_s),
        done_s,
        np.array(dropped, dtype=bool)[back],
        sent,
    )
