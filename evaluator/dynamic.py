"""Dynamic utility (paper section 5.1.1): which accuracies the allocator is told, per frame.

A *moment* is one (segment, timestamp): the frames all services see at once. Each policy
turns the per-frame accuracy table into the accuracies each moment's allocation uses:

- global static: each (service, configuration)'s mean over every frame of every scene;
- scenario static: its mean over the frames of the moment's scene (segment);
- N-windowed: scenes are cut into windows of N moments; the accuracy of a window's first
  moment (measured on it, e.g. by uploading it) is used for that moment and the next N-1;
- per-frame oracle: the moment's own accuracy (N-windowed with N = 1).

A missing estimate (a frame without ground truth, NaN) falls back to the global static one.
A policy's score at a moment is the mean over services of the true accuracy of the chosen
configuration minus that of the on-vehicle-only choice (the allocation at 0 bandwidth under
global static), in percentage points; services without a true accuracy there do not count.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from evaluator.errors import EvalInputError

WINDOWS = (10, 20, 30, 50)
Key = tuple[str, str]
Allocator = Callable[[Mapping[Key, float], float], Mapping[str, str]]
"""(accuracy per (service, configuration), budget in bits/s) -> configuration per service."""


@dataclass(frozen=True, eq=False)
class Moments:
    """Per-frame accuracy as a (moments x pairs) matrix, in (segment, timestamp) order."""

    keys: tuple[Key, ...]
    segments: tuple[str, ...]
    segment: npt.NDArray[np.int64]
    """Per moment, its index in `segments`."""
    position: npt.NDArray[np.int64]
    """Per moment, its index within its segment."""
    accuracy: npt.NDArray[np.float64]


def moments(table: pa.Table) -> Moments:
    """The matrix of a per-frame table; every pair must cover the same moments per service."""
    rows = table.select(["service", "config", "segment", "timestamp", "accuracy"]).to_pylist()
    if not rows:
        raise EvalInputError("the per-frame table has no rows")
    keys = tuple(sorted({(r["service"], r["config"]) for r in rows}))
    times = sorted({(r["segment"], r["timestamp"]) for r in rows})
    t_index = {t: i for i, t in enumerate(times)}
    k_index = {k: i for i, k in enumerate(keys)}
    acc = np.full((len(times), len(keys)), np.nan)
    seen = np.zeros_like(acc, dtype=bool)
    for r in rows:
        t, k = t_index[r["segment"], r["timestamp"]], k_index[r["service"], r["config"]]
        if seen[t, k]:
            raise EvalInputError(
                f"{r['service']}/{r['config']}: two rows at {r['segment']}/{r['timestamp']}"
            )
        seen[t, k] = True
        acc[t, k] = np.nan if r["accuracy"] is None else r["accuracy"]
    by_service: dict[str, list[int]] = {}
    for k, (service, _) in enumerate(keys):
        by_service.setdefault(service, []).append(k)
    for service, cols in by_service.items():
        if (seen[:, cols].any(axis=1) != seen[:, cols].all(axis=1)).any():
            raise EvalInputError(
                f"{service}: its configurations were not scored on the same frames"
            )
    segments = tuple(dict.fromkeys(seg for seg, _ in times))
    s_index = {s: i for i, s in enumerate(segments)}
    segment = np.array([s_index[seg] for seg, _ in times], np.int64)
    position = np.zeros(len(times), np.int64)
    for s in range(len(segments)):
        idx = np.flatnonzero(segment == s)
        position[idx] = np.arange(len(idx))
    return Moments(keys, segments, segment, position, acc)


def _global(m: Moments) -> npt.NDArray[np.float64]:
    with _no_mean_warning():
        est = np.nanmean(m.accuracy, axis=0)
    if np.isnan(est).any():
        bad = [f"{s}/{c}" for (s, c), v in zip(m.keys, est, strict=True) if np.isnan(v)]
        raise EvalInputError(f"no frame with ground truth for {', '.join(bad[:3])}")
    return est


@contextlib.contextmanager
def _no_mean_warning() -> Iterator[None]:
    """nanmean of an all-NaN column is NaN by design here (a fallback fills it)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def _fill(
    est: npt.NDArray[np.float64], fallback: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    return np.where(np.isnan(est), fallback, est)


def policy_estimates(
    m: Moments, policy: str
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """Per moment the index of its estimate, and the estimates (one row per distinct one):
    moments sharing an estimate share an allocation."""
    glob = _global(m)
    n = len(m.segment)
    if policy == "global":
        return np.zeros(n, np.int64), glob[None, :]
    if policy == "scenario":
        est = np.stack([_nanmean(m.accuracy[m.segment == s]) for s in range(len(m.segments))])
        return m.segment.copy(), _fill(est, glob)
    if policy == "oracle":
        window = 1
    elif policy.startswith("window"):
        window = int(policy.removeprefix("window"))
    else:
        raise EvalInputError(f"unknown policy {policy!r}")
    first: dict[tuple[int, int], int] = {}
    keys = np.empty(n, np.int64)
    for t in range(n):
        w = (int(m.segment[t]), int(m.position[t]) // window)
        keys[t] = first.setdefault(w, len(first))
    starts = np.zeros(len(first), np.int64)
    for t in range(n):
        if m.position[t] % window == 0:
            starts[keys[t]] = t
    return keys, _fill(m.accuracy[starts], glob)


def window_table(m: Moments, size: int) -> pa.Table:
    """The N-windowed policy's estimates as a window-accuracy table (formats.windows): per
    window (numbered in moment order) its segment, its first moment's index within the
    segment, and each (service, configuration)'s accuracy on that moment (global static
    where the moment has no ground truth), for `turbo-curves build --window-accuracy`."""
    from evaluator.storage import WINDOWS_SCHEMA

    keys, est = policy_estimates(m, f"window{size}")
    first = np.unique(keys, return_index=True)[1]
    rows = [
        {
            "window": w,
            "segment": m.segments[int(m.segment[t])],
            "start": int(m.position[t]),
            "service": service,
            "config": config,
            "accuracy": float(value),
        }
        for w, t in enumerate(first.tolist())
        for (service, config), value in zip(m.keys, est[w], strict=True)
    ]
    return pa.Table.from_pylist(rows, schema=WINDOWS_SCHEMA)


def _nanmean(a: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    with _no_mean_warning():
        return np.nanmean(a, axis=0)


def policies(windows: Sequence[int] = WINDOWS) -> tuple[str, ...]:
    """Policies from most static to most dynamic (the order of the paper's Figure 10)."""
    return ("global", "scenario", *(f"window{n}" for n in sorted(windows, reverse=True)), "oracle")


def improvements(
    m: Moments, policy: str, allocate: Allocator, budget_bps: float
) -> npt.NDArray[np.float64]:
    """Per moment, the policy's %pt accuracy gain over on-vehicle-only (NaN: no service
    with a true accuracy at that moment)."""
    k_index = {k: i for i, k in enumerate(m.keys)}
    base = allocate(dict(zip(m.keys, _global(m), strict=True)), 0.0)
    keys, est = policy_estimates(m, policy)
    choices = [allocate(dict(zip(m.keys, row, strict=True)), budget_bps) for row in est]
    services = sorted({s for s, _ in m.keys})
    gain = np.full((len(keys), len(services)), np.nan)
    for j, service in enumerate(services):
        b = k_index[service, base[service]]
        chosen = np.array([k_index[service, choices[k][service]] for k in keys])
        gain[:, j] = m.accuracy[np.arange(len(keys)), chosen] - m.accuracy[:, b]
    with _no_mean_warning():
        return 100.0 * np.nanmean(gain, axis=1)


@dataclass(frozen=True)
class PolicyResult:
    policy: str
    percentiles: Mapping[str, float]
    mean: float
    moments: int


PERCENTILES = (5, 25, 50, 75, 95)


def summarize(policy: str, gains: npt.NDArray[np.float64]) -> PolicyResult:
    ok = gains[~np.isnan(gains)]
    if not len(ok):
        raise EvalInputError(f"{policy}: no moment has a true accuracy to score")
    pct = {f"p{p}": float(np.percentile(ok, p)) for p in PERCENTILES}
    return PolicyResult(policy, pct, float(ok.mean()), len(ok))


def bundle_allocator(bundle: object, rtt_ms: float) -> Allocator:
    """Allocation with a bundle's configurations and settings, the accuracies replaced by
    the policy's: curves at the grid RTT at or above `rtt_ms`, then the frontier allocator."""
    from curves import Bundle
    from curves.allocate import allocate
    from curves.windows import curves_with_accuracies

    assert isinstance(bundle, Bundle)
    i = bundle.grid_index(rtt_ms)
    if not (rtt_ms >= 0.0 and i < len(bundle.rtt_grid_ms)):
        raise EvalInputError(f"RTT {rtt_ms:g} ms is outside the bundle's grid")
    grid_rtt_ms = bundle.rtt_grid_ms[i]
    settings, resolution = bundle.resolution()

    def run(accuracy: Mapping[Key, float], budget_bps: float) -> Mapping[str, str]:
        curves = curves_with_accuracies(settings, resolution, accuracy, grid_rtt_ms)
        alloc = allocate(curves, budget_bps, rtt_ms / 1e3)
        return {c.service: c.config for c in alloc.services}

    return run


def check_against_bundle(m: Moments, bundle: object) -> None:
    """Every configuration the bundle gives a per-frame service must have per-frame rows."""
    from curves import Bundle

    assert isinstance(bundle, Bundle)
    _, resolution = bundle.resolution()
    mine = set(m.keys)
    services = {s for s, _ in mine}
    unknown = services - set(bundle.services)
    if unknown:
        raise EvalInputError(f"services {', '.join(sorted(unknown))} are not in the bundle")
    missing = sorted(
        f"{c.service}/{c.row.config}"
        for c in resolution.configurations
        if c.service in services and (c.service, c.row.config) not in mine
    )
    if missing:
        raise EvalInputError(f"the per-frame table has no rows for {', '.join(missing[:5])}")
