"""Does the default statistic's P99 claim hold when interference comes in bursts?

On the simulated machine of tests/simulated.py (six stages, 0.5 to 16 ms, lognormal sigma 0.05;
bursts that slow runs starting in them), 1,000 runs of 500 interleaved rounds each:

- bursts shorter than a round (half a round, 4.5% of the time, 3x slower): interleaving turns
  a burst into one slow sample of a few stages, and the bound covers the true P99 in at least
  979 of 1,000 runs of every stage among its runs not marked weak (979: the 1% binomial lower
  limit for a true 99%);
- bursts five rounds long, 20% of the time, 2x slower: samples cluster, n_effective sees it
  and marks nearly every row weak, and what it lets through still covers at that rate;
- no bursts: at most 1% of rows weak;
- the same short bursts measured back to back (each stage alone): the fast stages' bounds miss
  the true P99 in most runs, which is why the harness interleaves.

The vectorised simulator is checked against the real harness driven by the clock double.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from simulated import (
    Bursts,
    BurstyMachine,
    base_times,
    harness_orders,
    quiet,
    shuffled_orders,
    simulate,
)

from profiler.harness import Track, run_rounds
from profiler.stats import p99_claims

MEDIANS_NS = np.array([0.5, 1, 2, 4, 8, 16]) * 1e6
ROUND_NS = int(MEDIANS_NS.sum())
SIGMA = 0.05
ROUNDS = 500
RUNS = 1000
COVERED_OF_1000 = 979
SHORT = Bursts(slot_ns=ROUND_NS // 8, length=4, start_p=1 - (1 - 0.045) ** (1 / 4), factor=3)
LONG = Bursts(slot_ns=5 * ROUND_NS // 4, length=4, start_p=1 - 0.8 ** (1 / 4), factor=2)
QUIET = quiet(2 * ROUNDS * ROUND_NS)


def _slots(bursts: Bursts) -> int:
    """Enough slots for a run, however many of its samples the bursts slow (1.5x the quiet
    run's time; the simulator holds the last slot's state past it)."""
    return int(1.5 * ROUNDS * ROUND_NS / bursts.slot_ns) + 2


def _runs(bursts: Bursts, rng: np.random.Generator, interleaved: bool = True) -> npt.NDArray:
    base = base_times(rng, RUNS, MEDIANS_NS, ROUNDS, SIGMA)
    orders = shuffled_orders(rng, RUNS, ROUNDS, MEDIANS_NS.size) if interleaved else None
    return simulate(base, orders, bursts, bursts.mask(rng, RUNS, _slots(bursts)))


def _truth(bursts: Bursts, seed: int, interleaved: bool = True) -> npt.NDArray:
    """Each stage's true P99: its samples pooled over an independent batch of runs."""
    x = _runs(bursts, np.random.default_rng(seed), interleaved)
    return np.quantile(x.transpose(1, 0, 2).reshape(MEDIANS_NS.size, -1), 0.99, axis=1)


def _coverage(
    bursts: Bursts, seed: int, interleaved: bool = True
) -> tuple[npt.NDArray, npt.NDArray]:
    """Per stage: runs not weak, and of those, runs whose bound covers the true P99."""
    truth = _truth(bursts, seed + 1, interleaved)
    x = _runs(bursts, np.random.default_rng(seed), interleaved)
    kept, covered = [], []
    for s in range(MEDIANS_NS.size):
        claims = p99_claims(x[:, s, :])
        ok = claims.enough_for_p99 & ~claims.noisy
        kept.append(int(ok.sum()))
        covered.append(int((claims.p99_upper[ok] >= truth[s]).sum()))
    return np.array(kept), np.array(covered)


def test_the_simulator_is_the_harness_under_the_clock_double() -> None:
    rng = np.random.default_rng(7)
    rounds = 60
    base = base_times(rng, 1, MEDIANS_NS, rounds, SIGMA)
    mask = SHORT.mask(rng, 1, int(1.5 * rounds * ROUND_NS / SHORT.slot_ns) + 2)
    machine = BurstyMachine(base[0], SHORT, mask[0])
    tracks = {s: Track(machine.stage(s), 1, rounds) for s in range(MEDIANS_NS.size)}
    seed = 3
    assert run_rounds(
        {str(s): t for s, t in tracks.items()},
        rng=np.random.default_rng(seed),
        clock=machine.clock,
        cpu_clock=machine.clock,
    )
    simulated = simulate(base, harness_orders(seed, rounds, MEDIANS_NS.size), SHORT, mask)
    for s, track in tracks.items():
        assert track.times == simulated[0, s].tolist()
    assert (simulated > base).any()  # some runs fell in a burst


def test_short_bursts_spread_by_the_rounds_keep_the_claim() -> None:
    kept, covered = _coverage(SHORT, seed=20)
    assert (kept >= 0.95 * RUNS).all()  # interleaved, they look independent
    assert (covered * 1000 >= COVERED_OF_1000 * kept).all(), (kept, covered)


def test_long_bursts_are_seen_as_dependent_and_what_passes_covers() -> None:
    kept, covered = _coverage(LONG, seed=30)
    assert kept.sum() <= 0.1 * RUNS * MEDIANS_NS.size  # clustered: weak, refused by build
    assert (covered * 1000 >= COVERED_OF_1000 * kept).all(), (kept, covered)


def test_independent_samples_are_rarely_weak() -> None:
    kept, covered = _coverage(QUIET, seed=40)
    assert (RUNS * MEDIANS_NS.size - kept.sum()) <= 0.01 * RUNS * MEDIANS_NS.size
    assert (covered * 1000 >= COVERED_OF_1000 * kept).all()


def test_back_to_back_sampling_misses_the_p99_under_the_same_bursts() -> None:
    """The issue's failure, reproduced: measured alone, the fastest stage's samples span a few
    bursts at most, and its bound misses the true P99 in most runs the rule lets through."""
    kept, covered = _coverage(SHORT, seed=60, interleaved=False)
    assert covered[0] * 1000 < COVERED_OF_1000 * kept[0]
    assert covered[0] < 0.5 * kept[0]


# --- a whole profile on the simulated machine -----------------------------------------------


def _profile_on(bursts: Bursts, monkeypatch, tmp_path, frames_dir):
    """The tiny catalog's on-vehicle input stages profiled (500 samples) with their runs on the
    simulated machine: the real runner, plan, rows and profile file; each stage's run returns
    the real output of its frame (computed once) and takes the machine's time."""
    import profiler.runner as runner
    from profiler.api import ProfileRequest

    request = ProfileRequest.from_args(
        catalog=str(TINY),
        role="vehicle",
        services=["front"],
        configs="c0-input-*",
        frames=[str(frames_dir)],
        samples=ROUNDS,
        warmup=0,
        out=str(tmp_path / "sim.parquet"),
    )
    device, sources, plan = request.resolve()
    medians = np.array([0.3, 2.0, 1.0])[: len(plan.measured)] * 1e6
    rng = np.random.default_rng(1)
    base = base_times(rng, 1, medians, 2 * ROUNDS, SIGMA)[0]
    mask = bursts.mask(rng, 1, 4 * ROUNDS)[0]
    machine = BurstyMachine(base, bursts, mask)
    build = runner._build

    def simulated_build(sid, plan_, ws, device_):
        stage, labels, op = build(sid, plan_, ws, device_)
        s = plan_.measured.index(sid)
        outputs = {f: stage.run(stage.prepare(f)) for f in range(len(labels))}

        class OnMachine:
            def prepare(self, frame: int) -> int:
                return frame

            def run(self, frame: int):
                machine.run(s)
                return outputs[frame]

        return OnMachine(), labels, op

    monkeypatch.setattr(runner, "_build", simulated_build)
    monkeypatch.setattr(runner, "interfered", lambda _e: None)  # judged on this machine's load
    run = runner.run_plan(
        plan,
        request.catalog,
        sources,
        device,
        request.settings,
        progress=False,
        clocks=(machine.clock, machine.clock),
    )
    return {r["stage_id"]: r for r in run.stages.to_pylist() if r["op"] not in ("payload",)}


TINY = Path(__file__).parent / "data" / "tiny_catalog.toml"
HOG = Bursts(slot_ns=int(3.3e6), length=20, start_p=0.005, factor=4)


@pytest.fixture
def frames_dir(tmp_path):
    import cv2

    rng = np.random.default_rng(0)
    base = cv2.resize(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8), (320, 240))
    for i in range(2):
        cv2.imwrite(str(tmp_path / f"f{i}.png"), np.roll(base, 7 * i, axis=1))
    return tmp_path


def test_a_profile_under_bursts_has_fewer_effective_samples_and_a_quiet_one_all(
    monkeypatch, tmp_path, frames_dir
):
    """Bursts 20 rounds long, 4x slower (a hog taking the CPU for seconds at a time, as the
    issue saw): the simulation finds n_effective below n in about 9 of 10 such runs of each
    stage; this seeded run is one. Quiet, every stage keeps all its samples."""
    hit = _profile_on(HOG, monkeypatch, tmp_path, frames_dir)
    assert hit and all(r["n"] == ROUNDS for r in hit.values())
    assert all(r["n_effective"] < r["n"] for r in hit.values()), {
        s: r["n_effective"] for s, r in hit.items()
    }
    assert all(not r["enough_for_p99"] and r["p99_upper_ms"] is None for r in hit.values())
    calm = _profile_on(quiet(10**12), monkeypatch, tmp_path, frames_dir)
    assert all(r["n_effective"] == r["n"] == ROUNDS for r in calm.values())
    assert all(r["enough_for_p99"] for r in calm.values())
