"""Model- and service-level utility (paper sections 3.1-3.3).

Bandwidths are bits/s and sizes bits; times are milliseconds, the units of the inputs, and a
slack t_SLO - t_exec - t_RTT of at most SLACK_RESOLUTION_MS is none, so inputs that add up in
decimal (147.6 + 2.4 = 150 ms) are infeasible. Critical bandwidths are whole bits/s, rounded
up, below MAX_BANDWIDTH_BPS: sums of them are exact (see MAX_SERVICES). Curves keep their RTT
in seconds (`ServiceCurve.rtt_s` = rtt_ms / 1e3). A remote configuration's utility is a unit
step at its critical bandwidth b_c; a service's utility curve U_s(b) is the upper staircase of
its configurations' steps, floored by the on-vehicle model at b = 0, which earns nothing when
it misses the SLO (paper eq. model-utility).
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import cached_property
from itertools import pairwise
from typing import overload

import numpy as np
import numpy.typing as npt

MAX_BANDWIDTH_BPS = 1e12
"""The physical ceiling of a critical bandwidth: 1 Tbit/s, an assumption 100x above the peak
uplink rate IMT-2020 asks of 5G (10 Gbit/s, ITU-R M.2410). A configuration that needs more is
infeasible at that RTT (a slack of nanoseconds otherwise gives steps at 1e23 bit/s)."""

MAX_SERVICES = int(2**53 // MAX_BANDWIDTH_BPS)
"""Most services an allocation sums: a step's bandwidth is a whole number of bits/s at most
MAX_BANDWIDTH_BPS (`ServiceCurve`), so any sum of one step per service is an integer below
2**53, exact in a double. That makes "fits within the budget" exact: a choice fits B when its
total is <= B, with no tolerance, in every solver and lookup (the paper's sum x b_c <= B)."""

SLACK_RESOLUTION_MS = 1e-6
"""Slack of at most 1 ns counts as none (infeasible). Times are typed and measured in decimal
milliseconds, which binary floats do not hold exactly: 150 - 147.6 - 2.4 leaves 5.8e-15 ms.
No measurement resolves a nanosecond, so a residue below it is rounding, not slack."""

UTILITY_TOL = 1e-12
"""Relative tolerance for "more useful": utility u beats `best` when
u > best + UTILITY_TOL * max(1, |best|) (`utility_threshold`).

Sums of the same step utilities added in another order differ in the last bits (4.4e-16 at a
utility of 3), so without it the frontier keeps points whose gain is rounding noise and grants
bandwidth that buys nothing. It is far below any accuracy difference a model can show (1e-12
of a mAP point).

THE TOLERANCE RULE, shared by the frontier, the ILPs and `Bundle.verify`: an answer u for a
budget is optimal when no choice within the budget beats it, i.e. none has utility
> `utility_threshold(u, epsilon)`; of the answers that are optimal, the cheapest is returned.
The frontier applies it against the last point it kept (so a chain of gains each below the
tolerance still adds up to a point once the sum exceeds it), the ILPs prove it with one more
solve; `epsilon` is an approximate frontier's absolute allowance (0 for exact).
"""

RTT_RTOL = 1e-9
RTT_ATOL_S = 1e-12
"""A measured RTT r fits curves computed for RTT g when r <= g * (1 + RTT_RTOL) + RTT_ATOL_S
(`rtt_fits`): unit changes (ms to s) round, and the relative part alone gives no slack at 0."""

INFEASIBLE = "infeasible at this RTT"
MISSES_SLO_ON_VEHICLE = "misses the SLO on the vehicle"
"""The reason an on-vehicle candidate slower than the SLO is not a step (another on-vehicle
candidate meets the SLO; when none does, the fastest stays the floor)."""


@overload
def utility_threshold(best: float, epsilon: float = 0.0) -> float: ...
@overload
def utility_threshold(
    best: npt.NDArray[np.float64], epsilon: float = 0.0
) -> npt.NDArray[np.float64]: ...
def utility_threshold(
    best: float | npt.NDArray[np.float64], epsilon: float = 0.0
) -> float | npt.NDArray[np.float64]:
    """The utility a choice must exceed to beat `best`: by more than the rounding tolerance
    (UTILITY_TOL) and by more than `epsilon` (an approximate frontier's absolute allowance,
    >= 0). Non-decreasing in `best`: the one tolerance rule (see UTILITY_TOL)."""
    if isinstance(best, np.ndarray):
        return best + np.maximum(epsilon, UTILITY_TOL * np.maximum(1.0, np.abs(best)))
    return best + max(epsilon, UTILITY_TOL * max(1.0, abs(best)))


def allowance(optimum: float, epsilon: float = 0.0, services: int = 1) -> float:
    """How far below `optimum` an allocation may lie by the tolerance rule: an approximate
    frontier's epsilon plus one rounding tolerance per service merged (a frontier of K
    services; 1 for the ILPs, which prove optimality in one comparison)."""
    return epsilon + services * UTILITY_TOL * max(1.0, abs(optimum))


def rtt_fits(rtt_s: float, curves_rtt_s: float) -> bool:
    """Whether curves computed for `curves_rtt_s` may serve a measured RTT (see RTT_RTOL)."""
    return rtt_s <= curves_rtt_s * (1.0 + RTT_RTOL) + RTT_ATOL_S


def same_rtt(a_s: float, b_s: float) -> bool:
    """Whether two RTTs are equal within the RTT tolerance (each fits the other)."""
    return rtt_fits(a_s, b_s) and rtt_fits(b_s, a_s)


def grid_point(grid_s: Sequence[float], rtt_s: float) -> tuple[int, bool]:
    """Where a measured RTT (>= 0, seconds) lies on an increasing RTT grid (seconds).

    Returns (index of the first grid RTT it fits, whether it equals that grid RTT within the
    tolerance); the index is len(grid_s) when the RTT is above the grid. Every RTT lookup in
    this package (bundle, allocation, simulation) uses it (or `RttGrid`, the same rule with
    the thresholds computed once), so they agree on the grid point.
    """
    i = bisect_left(grid_s, rtt_s)
    while i > 0 and rtt_fits(rtt_s, grid_s[i - 1]):
        i -= 1
    if i == len(grid_s):
        return i, False
    return i, same_rtt(rtt_s, grid_s[i])


def between_grid_points(rtt_ms: float, grid_ms: float, used: str = "used the curves for") -> str:
    """The note for an RTT between grid points that uses the next grid point's curves: every
    API and command that maps an RTT onto a bundle's grid says it in these words."""
    return f"RTT {rtt_ms:g} ms is between grid points: {used} {grid_ms:g} ms"


class RttGrid:
    """`grid_point` for one grid, with each grid RTT's `rtt_fits` threshold precomputed (the
    vehicle's lookup: one bisect)."""

    __slots__ = ("_limits", "grid_s")

    def __init__(self, grid_s: Sequence[float]) -> None:
        self.grid_s = tuple(float(g) for g in grid_s)
        if any(b <= a for a, b in pairwise(self.grid_s)):
            raise ValueError("an RTT grid must be strictly increasing")
        # r fits g when r <= g * (1 + RTT_RTOL) + RTT_ATOL_S: the same expression as rtt_fits
        self._limits = [g * (1.0 + RTT_RTOL) + RTT_ATOL_S for g in self.grid_s]

    def __len__(self) -> int:
        return len(self.grid_s)

    def locate(self, rtt_s: float) -> tuple[int, bool]:
        """As grid_point(self.grid_s, rtt_s)."""
        i = bisect_left(self._limits, rtt_s)
        if i == len(self._limits):
            return i, False
        return i, rtt_fits(self.grid_s[i], rtt_s)


def _two_sum(
    a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(s, e) with s = fl(a + b) and s + e = a + b exactly (Knuth's TwoSum)."""
    s = a + b
    virtual = s - a
    return s, (a - (s - virtual)) + (b - virtual)


def slack(
    t_slo_ms: npt.ArrayLike, t_exec_ms: npt.ArrayLike, t_rtt_ms: npt.ArrayLike
) -> npt.NDArray[np.float64]:
    """t_SLO - t_exec - t_RTT in ms, with the rounding of both subtractions carried along
    (TwoSum), so its sign is the exact sign of the inputs' slack: 0 exactly when they add up
    (150 - 64 - 86 ms), negative when t_exec is a hair above that (150 - 64.00000000000001
    - 86 rounds to 0 in plain floats)."""
    first, e1 = _two_sum(
        np.asarray(t_slo_ms, dtype=np.float64), -np.asarray(t_exec_ms, dtype=np.float64)
    )
    second, e2 = _two_sum(first, -np.asarray(t_rtt_ms, dtype=np.float64))
    with np.errstate(invalid="ignore"):  # inf - inf: NaN, not positive: infeasible
        return np.asarray(second + (e1 + e2))


@overload
def critical_bandwidth(
    size_bits: float, t_slo_ms: float, t_exec_ms: float, t_rtt_ms: float
) -> float: ...
@overload
def critical_bandwidth(
    size_bits: npt.ArrayLike,
    t_slo_ms: npt.ArrayLike,
    t_exec_ms: npt.ArrayLike,
    t_rtt_ms: npt.ArrayLike,
) -> float | npt.NDArray[np.float64]: ...
def critical_bandwidth(
    size_bits: npt.ArrayLike,
    t_slo_ms: npt.ArrayLike,
    t_exec_ms: npt.ArrayLike,
    t_rtt_ms: npt.ArrayLike,
) -> float | npt.NDArray[np.float64]:
    """b_c = S / (t_SLO - t_exec - t_RTT), eq. (bandwidth-step), in bits/s from times in ms,
    rounded up to a whole bit/s (never less than the SLO needs).

    The slack is computed in milliseconds, the inputs' units, with the rounding of both
    subtractions carried (`slack`), and a slack of at most SLACK_RESOLUTION_MS counts as none:
    times that add up to the SLO in the decimal values given are infeasible, not a rounding
    residue with a finite b_c of 1e23. Where there is no slack (or it is NaN), or b_c would
    exceed MAX_BANDWIDTH_BPS, no bandwidth meets the SLO and the result is +inf; a zero-size
    payload with slack needs 0. Broadcasts over numpy arrays (e.g. one configuration over an
    RTT grid); plain numbers give a float.
    """
    size = np.asarray(size_bits, dtype=np.float64)
    slack_ms = slack(t_slo_ms, t_exec_ms, t_rtt_ms)
    some = slack_ms > SLACK_RESOLUTION_MS
    with np.errstate(over="ignore", invalid="ignore"):  # a tiny slack overflows: past the ceiling
        needed = np.ceil(size * 1e3 / np.where(some, slack_ms, 1.0))
    bandwidth = np.where(some & (needed <= MAX_BANDWIDTH_BPS), needed, np.inf)
    return float(bandwidth) if bandwidth.ndim == 0 else bandwidth


@dataclass(frozen=True)
class AffineWeight:
    """f_s(u) = a*u + b of section 3.3: re-weights a service's utility in the application sum.

    `a` must be non-negative: U_s = max over models only commutes with a non-decreasing f_s.
    """

    a: float = 1.0
    b: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.a) and math.isfinite(self.b) and self.a >= 0.0):
            raise ValueError(f"affine weight needs finite a >= 0 and finite b, got {self!r}")

    @overload
    def __call__(self, u: float) -> float: ...
    @overload
    def __call__(self, u: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]: ...
    def __call__(self, u: float | npt.NDArray[np.float64]) -> float | npt.NDArray[np.float64]:
        return self.a * u + self.b


@dataclass(frozen=True)
class Candidate:
    """One configuration a service can run: its P99 payload, execution time (ms) and accuracy.

    `utility` is f_s(accuracy). On-vehicle candidates need no bandwidth at any RTT: the car
    runs them locally (section 3.1). They are steps only if they meet the SLO, except that a
    service none of whose on-vehicle candidates does keeps the fastest as its floor
    (`vehicle_floor`), which earns what a late result earns (`service_curves`).
    """

    config: str
    size_bits: float
    t_exec_ms: float
    accuracy: float
    utility: float
    on_vehicle: bool

    def __post_init__(self) -> None:
        if not (math.isfinite(self.size_bits) and self.size_bits >= 0.0):
            raise ValueError(f"{self.config}: size must be finite and >= 0 bits")
        if not (math.isfinite(self.t_exec_ms) and self.t_exec_ms >= 0.0):
            raise ValueError(f"{self.config}: execution time must be finite and >= 0 ms")
        if not (math.isfinite(self.accuracy) and math.isfinite(self.utility)):
            raise ValueError(f"{self.config}: accuracy and utility must be finite")
        if not self.on_vehicle and self.size_bits == 0.0:
            # A free cloud step at b = 0 would make the floor of U_s depend on the network.
            raise ValueError(f"{self.config}: a cloud configuration must send a payload")


@dataclass(frozen=True)
class UtilityStep:
    """A step of U_s: granting `bandwidth_bps` lets the service run `config`."""

    config: str
    bandwidth_bps: float
    utility: float
    accuracy: float

    @property
    def bandwidth_mbps(self) -> float:
        return self.bandwidth_bps / 1e6


@dataclass(frozen=True)
class ServiceCurve:
    """U_s(b) at one RTT: steps by increasing bandwidth and strictly increasing utility, each
    bandwidth a whole number of bits/s at most MAX_BANDWIDTH_BPS (so sums are exact).

    The first step is the best on-vehicle candidate at b = 0. `dropped` lists every other
    candidate with why it is not a step ("infeasible at this RTT" or "dominated by <config>").
    """

    service: str
    rtt_s: float
    steps: tuple[UtilityStep, ...]
    dropped: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        if not self.steps or self.steps[0].bandwidth_bps != 0.0:
            raise ValueError(f"{self.service}: the first step must be at bandwidth 0")
        for step in self.steps:
            b = step.bandwidth_bps
            if not (b <= MAX_BANDWIDTH_BPS and b == math.floor(b)):
                raise ValueError(
                    f"{self.service}: step {step.config} needs {b!r} bits/s: not a whole number "
                    f"of bits/s up to {MAX_BANDWIDTH_BPS:g}"
                )
        for lower, upper in pairwise(self.steps):
            if not (lower.bandwidth_bps < upper.bandwidth_bps and lower.utility < upper.utility):
                raise ValueError(
                    f"{self.service}: steps {lower.config} -> {upper.config} must increase "
                    "in finite bandwidth and in utility"
                )

    @cached_property
    def _bandwidths(self) -> list[float]:
        return [step.bandwidth_bps for step in self.steps]

    def step_at(self, bandwidth_bps: float) -> UtilityStep:
        """The best step a service granted `bandwidth_bps` can run (b_c <= the grant)."""
        if not bandwidth_bps >= 0.0:
            raise ValueError(f"bandwidth must be >= 0 bits/s, got {bandwidth_bps}")
        return self.steps[bisect_right(self._bandwidths, bandwidth_bps) - 1]

    def utility_at(self, bandwidth_bps: float) -> float:
        """U_s(b), the step function of section 3.2."""
        return self.step_at(bandwidth_bps).utility


@dataclass(frozen=True)
class VehicleFloor:
    """Which on-vehicle candidates of a service may be steps (see `vehicle_floor`)."""

    usable: tuple[Candidate, ...]
    missing_slo: tuple[Candidate, ...]
    slow_floor: bool
    """True when no on-vehicle candidate meets the SLO and `usable` is the fastest."""


def vehicle_floor(candidates: Sequence[Candidate], t_slo_ms: float) -> VehicleFloor:
    """The rule for on-vehicle candidates: those with t_exec <= t_SLO are usable at b = 0 and
    the others miss the SLO (dropped, `MISSES_SLO_ON_VEHICLE`); if none meets the SLO the
    fastest (every one tied for fastest) is kept as the floor, since the car always runs its
    on-vehicle model. The compiler's slow-floor warning uses the same rule."""
    on_vehicle = [c for c in candidates if c.on_vehicle]
    meets = [c for c in on_vehicle if c.t_exec_ms <= t_slo_ms]
    if meets or not on_vehicle:
        usable = meets
    else:
        fastest = min(c.t_exec_ms for c in on_vehicle)
        usable = [c for c in on_vehicle if c.t_exec_ms == fastest]
    missing = [c for c in on_vehicle if c not in usable]
    return VehicleFloor(tuple(usable), tuple(missing), bool(on_vehicle) and not meets)


LATE_FALLBACKS = ("zero", "keep")
"""What an on-vehicle floor that misses its SLO earns: "zero" (the paper's eq. model-utility,
the default: a late result is worth f_s(0)) or "keep" (its accuracy, as if on time: the
toolkit's behaviour before issue 13, only on request and recorded in the bundle)."""


def service_curves(
    service: str,
    candidates: Sequence[Candidate],
    rtts_ms: npt.ArrayLike,
    t_slo_ms: float,
    late_utility: float | None = 0.0,
) -> tuple[ServiceCurve, ...]:
    """U_s at every RTT of a grid (ms), vectorised over RTTs and configurations.

    Per RTT: candidates sorted by b_c (ties: higher utility first, then config id), keeping
    those that raise the running best utility. On-vehicle candidates follow `vehicle_floor`:
    b = 0 when usable, dropped as missing the SLO otherwise. A floor slower than the SLO earns
    `late_utility` (f_s(0)) with accuracy 0, as a late result does; None keeps its accuracy
    (`LATE_FALLBACKS` "keep"). Raises ValueError without an on-vehicle candidate, with
    duplicate config ids, or with a non-positive SLO.
    """
    if not t_slo_ms > 0.0:
        raise ValueError(f"{service}: SLO must be positive, got {t_slo_ms} ms")
    configs = [c.config for c in candidates]
    if len(set(configs)) != len(configs):
        raise ValueError(f"{service}: duplicate configuration ids")
    on_vehicle = np.array([c.on_vehicle for c in candidates], dtype=bool)
    if not on_vehicle.any():
        raise ValueError(f"{service}: no on-vehicle configuration to fall back on")
    floor = vehicle_floor(candidates, t_slo_ms)
    usable_ids = {id(c) for c in floor.usable}
    usable = np.array([id(c) in usable_ids for c in candidates], dtype=bool)
    if floor.slow_floor and late_utility is not None:  # the late floor earns f_s(0)
        candidates = [
            replace(c, accuracy=0.0, utility=late_utility) if u else c
            for c, u in zip(candidates, usable.tolist(), strict=True)
        ]
    size = np.array([c.size_bits for c in candidates])
    t_exec = np.array([c.t_exec_ms for c in candidates])
    utility = np.array([c.utility for c in candidates])
    rtts_ms = np.asarray(rtts_ms, dtype=np.float64).reshape(-1)

    bandwidth = np.asarray(critical_bandwidth(size, t_slo_ms, t_exec, rtts_ms[:, None]))
    bandwidth[:, usable] = 0.0
    bandwidth[:, on_vehicle & ~usable] = np.inf
    shape = bandwidth.shape
    config_rank = np.argsort(np.argsort(np.array(configs, dtype=object), kind="stable"))
    order = np.lexsort(
        (np.broadcast_to(config_rank, shape), np.broadcast_to(-utility, shape), bandwidth)
    )
    sorted_bandwidth = np.take_along_axis(bandwidth, order, axis=1)
    feasible = np.isfinite(sorted_bandwidth)
    sorted_utility = np.where(feasible, utility[order], -np.inf)
    best_before = np.maximum.accumulate(
        np.concatenate([np.full((len(rtts_ms), 1), -np.inf), sorted_utility[:, :-1]], axis=1),
        axis=1,
    )
    keep = sorted_utility > best_before
    # Position of the last kept step at or before each position: who dominates a dropped one.
    dominator = np.maximum.accumulate(np.where(keep, np.arange(len(configs)), 0), axis=1)

    # Each dropped candidate as a code: its index times (n + 2) plus its reason (j < n:
    # dominated by candidate j; n: infeasible; n + 1: misses the SLO on the vehicle). Only the
    # codes that occur become (config, reason) pairs, shared by every RTT that drops them.
    n = len(configs)
    gone = ~keep
    unusable = np.where(on_vehicle & ~usable, n + 1, n)
    reason = np.where(feasible, np.take_along_axis(order, dominator, axis=1), unusable[order])
    codes, at = np.unique((order * (n + 2) + reason)[gone], return_inverse=True)
    texts = [f"dominated by {config}" for config in configs] + [INFEASIBLE, MISSES_SLO_ON_VEHICLE]
    pairs = np.empty(len(codes), dtype=object)
    pairs[:] = [(configs[c], texts[r]) for c, r in zip(*np.divmod(codes, n + 2), strict=True)]
    dropped = pairs[at].tolist()
    # Row-major flat lists, sliced per RTT: one conversion per service, not one per RTT.
    floor_steps = {  # the b = 0 steps recur at every RTT
        i: UtilityStep(c.config, 0.0, c.utility, c.accuracy)
        for i, c in enumerate(candidates)
        if usable[i]
    }
    steps = [
        floor_steps[i]
        if i in floor_steps
        else UtilityStep(candidates[i].config, b, candidates[i].utility, candidates[i].accuracy)
        for i, b in zip(order[keep].tolist(), sorted_bandwidth[keep].tolist(), strict=True)
    ]
    step_end = np.cumsum(keep.sum(axis=1)).tolist()
    dropped_end = np.cumsum(gone.sum(axis=1)).tolist()
    curves = []
    step_start = dropped_start = 0
    for rtt_ms, s_end, d_end in zip(rtts_ms.tolist(), step_end, dropped_end, strict=True):
        curves.append(
            ServiceCurve(
                service,
                rtt_ms / 1e3,
                tuple(steps[step_start:s_end]),
                tuple(dropped[dropped_start:d_end]),
            )
        )
        step_start, dropped_start = s_end, d_end
    return tuple(curves)


def service_curve(
    service: str,
    candidates: Sequence[Candidate],
    rtt_ms: float,
    t_slo_ms: float,
    late_utility: float | None = 0.0,
) -> ServiceCurve:
    """U_s at one RTT in ms (see service_curves)."""
    return service_curves(service, candidates, [rtt_ms], t_slo_ms, late_utility)[0]
