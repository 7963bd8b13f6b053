"""A simulated machine with bursty interference, for the P99 coverage tests.

The dependence model: each stage's run takes a base time drawn independently from its own
lognormal law; interference comes in bursts in wall time, and a run that starts inside a burst
takes `factor` times its base time. Time is cut into slots of `slot_ns`; a burst starts in each
slot with probability `start_p` and lasts `length` slots (so a share of about
1 - (1 - start_p)^length of the time is in a burst). The true P99 of a stage is the 99th
percentile of its samples pooled over many independent runs of the same process.

`BurstyMachine` is the test double for the harness's clock (its stages advance it);
`simulate` computes the same samples for many runs at once with numpy, so a thousand runs
take a second. A test checks that the two agree sample for sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

Ints = npt.NDArray[np.int64]


@dataclass(frozen=True)
class Bursts:
    """Interference: bursts of `length` slots of `slot_ns`, starting in a slot with
    probability `start_p`, slowing runs that start in them `factor` times."""

    slot_ns: int
    length: int
    start_p: float
    factor: int

    def mask(self, rng: np.random.Generator, runs: int, slots: int) -> npt.NDArray[np.bool_]:
        """[run, slot]: inside a burst."""
        starts = rng.random((runs, slots), dtype=np.float32) < self.start_p
        cs = np.cumsum(starts, axis=1, dtype=np.int32)
        before = np.zeros_like(cs)
        before[:, self.length :] = cs[:, : -self.length]
        return (cs - before) > 0


def quiet(horizon_ns: int) -> Bursts:
    """No interference over `horizon_ns` (one slot)."""
    return Bursts(slot_ns=horizon_ns, length=1, start_p=0.0, factor=1)


def base_times(
    rng: np.random.Generator, runs: int, medians_ns: npt.ArrayLike, rounds: int, sigma: float
) -> Ints:
    """[run, stage, sample] base times in ns, each stage lognormal around its median."""
    med = np.asarray(medians_ns, dtype=np.float64)
    draws = rng.lognormal(0.0, sigma, (runs, med.size, rounds)) * med[None, :, None]
    return np.maximum(draws.round(), 1).astype(np.int64)


def shuffled_orders(rng: np.random.Generator, runs: int, rounds: int, stages: int) -> Ints:
    """[run, round, position] stage indices: each round a random order of all stages."""
    return np.argsort(rng.random((runs, rounds, stages)), axis=2).astype(np.int64)


def harness_orders(seed: int, rounds: int, stages: int) -> Ints:
    """[1, round, position]: the orders `run_rounds` draws from `default_rng(seed)`."""
    rng = np.random.default_rng(seed)
    return np.array([[rng.permutation(stages) for _ in range(rounds)]], dtype=np.int64)


def simulate(base: Ints, orders: Ints | None, bursts: Bursts, mask: npt.NDArray[np.bool_]) -> Ints:
    """[run, stage, sample] measured times: the runs of each round in its order ([run,
    round, position]; None: every stage alone, back to back, one after the other), each its
    base time, `factor` times longer when it starts in a burst."""
    runs, stages, rounds = base.shape
    times = np.zeros_like(base)
    now = np.zeros(runs, dtype=np.int64)
    idx = np.arange(runs)
    slots = mask.shape[1]
    if orders is None:
        sequence = [(np.full(runs, s), j) for s in range(stages) for j in range(rounds)]
    else:
        sequence = [(orders[:, r, p], r) for r in range(rounds) for p in range(stages)]
    for stage, j in sequence:
        in_burst = mask[idx, np.minimum(now // bursts.slot_ns, slots - 1)]
        took = base[idx, stage, j] * np.where(in_burst, bursts.factor, 1)
        times[idx, stage, j] = took
        now += took
    return times


class BurstyMachine:
    """The harness's clock on the simulated machine: `stage(s)` gives a stage whose run
    advances the clock by its next base time, `factor` times longer inside a burst."""

    def __init__(self, base: Ints, bursts: Bursts, mask: npt.NDArray[np.bool_]) -> None:
        self.base, self.bursts, self.mask = base, bursts, mask
        self.now = 0
        self.runs = [0] * base.shape[0]

    def clock(self) -> int:
        return self.now

    def run(self, s: int) -> None:
        slot = min(self.now // self.bursts.slot_ns, self.mask.size - 1)
        took = int(self.base[s, self.runs[s]]) * (self.bursts.factor if self.mask[slot] else 1)
        self.runs[s] += 1
        self.now += took

    def stage(self, s: int) -> _Stage:
        return _Stage(self, s)


@dataclass
class _Stage:
    machine: BurstyMachine
    s: int

    def prepare(self, frame: int) -> int:
        return frame

    def run(self, x: int) -> None:
        self.machine.run(self.s)
