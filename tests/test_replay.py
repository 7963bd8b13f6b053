"""`turbo-curves replay` (docs/replay-format.md): what the issue says must hold (a constant trace
equals `simulate`, the S x fps finding, the step trace by hand, turbo >= b0, the reference bundle
over generated traces in every format), the estimators, allocators, the output file, bad input
and the parallel backends."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import replay_allocators
import trace_files as tf
from helpers import run
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from curves.build import write_bundle
from curves.bundle import Bundle
from curves.compile import Settings, compile_rows, rtt_grid
from curves.errors import CurvesInputError
from curves.replay.api import ReplayResult, read_traces
from curves.replay.api import run as replay
from curves.replay.estimators import Estimator, estimates, parse_estimator
from curves.replay.harness import ReplaySettings
from curves.simulate import baseline_policies, bundle_services, simulate
from curves.utility import critical_bandwidth
from formats.digest import file_sha256
from formats.errors import FormatError
from formats.replay import FRAME_SCHEMA, PERIOD_SCHEMA, read_replay
from formats.tables import AccuracyRow, ConfigRow
from formats.traces import read_trace
from formats.windows import WINDOWS_SCHEMA

RTT_MS = 20.0
TESTS = Path(__file__).resolve().parent
SLOW_MOTION = {"motion": 5.0}
"""MTR at 5 Hz needs 0.73 Mbps sustained, within its 0.79 Mbps b_c at 20 ms (10 Hz: 1.46)."""


def _replay(bundle: Bundle, paths: Sequence[Path], **given: Any) -> ReplayResult:
    return replay(
        bundle, read_traces(paths), ReplaySettings(**{"rtt_ms": RTT_MS, **given}), progress=False
    )


def _cli(
    capsys: pytest.CaptureFixture[str], bundle: Path, trace: Path, *more: str
) -> tuple[int, str, str]:
    """`turbo-curves replay BUNDLE --trace TRACE MORE...` in this process."""
    return run(capsys, "replay", str(bundle), "--trace", str(trace), *more)


def _frames(result: ReplayResult, policy: str, service: str | None = None) -> pa.Table:
    mask = pc.equal(result.frames.column("policy").cast(pa.string()), policy)
    if service is not None:
        mask = pc.and_(mask, pc.equal(result.frames.column("service").cast(pa.string()), service))
    return result.frames.filter(mask)


# --- a one-service bundle for hand calculations ------------------------------------------


def _small_bundle(path: Path, windows: tuple[pa.Table, dict[str, Any]] | None = None) -> Path:
    """`front`: ed1 on the vehicle (0.3) or ED4 JPEG in the cloud (0.5), S = 1.92 Mb and
    t_exec 50 ms: at RTT 20 ms the slack is 80 ms and b_c exactly 24 Mbps."""
    rows = [
        ConfigRow("detection", "ed1-vehicle", "ed1", "vehicle", 0.0, 100.0, "p99", source="test"),
        ConfigRow(
            "detection", "ed4-input-jpeg90", "ed4", "cloud", 1.92e6, 50.0, "p99", source="test"
        ),
    ]
    accuracy = [
        AccuracyRow("front", "ed1-vehicle", 0.3, "assumed"),
        AccuracyRow("front", "ed4-input-jpeg90", 0.5, "assumed"),
    ]
    compilation = compile_rows(rows, accuracy, Settings(rtt_ms=rtt_grid(0, 100, 10)))
    write_bundle(path, compilation, [], windows=windows)
    return path


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Bundle:
    bundle = Bundle.load(_small_bundle(tmp_path_factory.mktemp("small") / "s.curves.zip"))
    assert bundle.curves(RTT_MS)[0].steps[1].bandwidth_bps == 24e6
    return bundle


@pytest.mark.parametrize("write", [tf.write_mahimahi, tf.write_table])
def test_step_trace_gives_the_late_frames_of_the_hand_calculation(
    small: Bundle, tmp_path: Path, write: Any
) -> None:
    """24 Mbps, halving to 12 at 0.52 s, just after the allocation at 0.5 s. Period 0 (told
    24 Mbps at time 0) and period 1 (told period 0's mean, 24) offload at b_c = 24 Mbps. From
    0.52 s the link carries half: frame 5 (captured at 0.5) gets 0.02 x 24 + 0.06 x 12 = 1.2 Mb
    of 1.92 by its deadline, frames 6-9 0.08 x 12 = 0.96 Mb: late. Period 2 is told period 1's
    mean, (0.02 x 24 + 0.48 x 12) / 0.5 = 12.48 Mbps < 24: on the vehicle from then on."""
    path = write(
        tmp_path / ("t.up" if write is tf.write_mahimahi else "t.csv"),
        tf.step(24.0, 12.0, 0.52, 2.0),
    )
    result = _replay(small, [path], policies=("turbo", "b0", "b2"))
    for policy in ("turbo", "b2"):  # one service: b2's equal share is the whole estimate
        frames = _frames(result, policy)
        late = np.flatnonzero(frames.column("late").to_numpy(zero_copy_only=False))
        assert late.tolist() == [5, 6, 7, 8, 9]
        np.testing.assert_allclose(
            frames.column("delivered_bits").to_numpy()[late], [1.2e6] + [0.96e6] * 4
        )
        assert frames.column("offloaded").to_numpy(zero_copy_only=False).tolist() == (
            [True] * 10 + [False] * 10
        )
        m = result.summary["policies"][policy]
        assert m["late_fraction"] == 0.25 and m["offloaded_fraction"] == 0.5
        assert m["mean_accuracy"] == pytest.approx((5 * 0.5 + 15 * 0.3) / 20)
    periods = result.periods.filter(
        pc.equal(result.periods.column("policy").cast(pa.string()), "turbo")
    )
    np.testing.assert_allclose(
        periods.column("estimate_bps").to_numpy(), [24e6, 24e6, 12.48e6, 12e6]
    )
    assert result.summary["policies"]["b0"]["late_fraction"] == 0.0


# --- the reference bundle -----------------------------------------------------------------


def _turbo_edge(bundle: Bundle, mbps: float) -> float:
    """The total of TURBO's allocation within `mbps` at 20 ms: exactly a step edge (Mbps)."""
    return bundle.allocate(mbps, RTT_MS).allocated_bps / 1e6


def _edges(bundle: Bundle) -> list[float]:
    """Total bandwidths at and just below steps of every policy at 20 ms (Mbps): TURBO's
    (its allocation's total within a few budgets), B2's and B1's equal-split steps (six
    services), none, and plenty."""
    points = [_turbo_edge(bundle, b) for b in (2.0, 60.0, 200.0, 900.0)]
    jpeg = float(critical_bandwidth(1.63e6, 150.0, 70.5, RTT_MS)) / 1e6
    raw = float(critical_bandwidth(58.98e6, 150.0, 45.1, RTT_MS)) / 1e6
    edges = [*points, 6 * jpeg, 6 * raw]
    return [0.0, *edges, *(e * (1 - 1e-6) for e in edges), 10_000.0]


def test_constant_trace_equals_simulate_at_every_step_edge(
    reference_bundle: Bundle, tmp_path: Path
) -> None:
    services = bundle_services(reference_bundle)
    bandwidths = _edges(reference_bundle)
    want = {
        (r.policy.lower(), r.bandwidth_bps): r.mean_accuracy
        for r in simulate(
            services,
            baseline_policies(),
            [b * 1e6 for b in bandwidths],
            [RTT_MS / 1e3],
            reference_bundle.rtt_grid_ms,
        )
    }
    paths = [
        tf.write_table(tmp_path / f"c{i}.csv", tf.constant(b, 2.0))
        for i, b in enumerate(bandwidths)
    ]
    result = _replay(reference_bundle, paths, fps=SLOW_MOTION)
    for trace, b in zip(result.summary["traces"], bandwidths, strict=True):
        for policy, m in trace["policies"].items():
            assert m["late_fraction"] == 0.0, (policy, b)
            assert m["mean_accuracy"] == pytest.approx(want[policy, b * 1e6], abs=1e-12), (
                policy,
                b,
            )
    offloaded = result.summary["policies"]["turbo"]["offloaded_fraction"]
    assert 0.0 < offloaded < 1.0  # the edges cover on-vehicle, some and all offloaded


def test_a_long_replay_keeps_a_step_edge(reference_bundle: Bundle, tmp_path: Path) -> None:
    """An hour in, windows still end at their deadlines to within the 1e-12 tolerance."""
    edge = _turbo_edge(reference_bundle, 200.0)
    path = tf.write_table(tmp_path / "c.csv", tf.constant(edge, 3600.0))
    result = _replay(reference_bundle, [path], fps=SLOW_MOTION, policies=("turbo",))
    assert result.summary["policies"]["turbo"]["late_fraction"] == 0.0


def test_sustained_rate_above_the_allocation_is_named(
    reference_bundle: Bundle, tmp_path: Path
) -> None:
    """MTR at 10 Hz: 146,200 bits per frame is 1.46 Mbps sustained against a b_c of 0.79
    Mbps at 20 ms: each frame is still sending when the next starts (all but the last
    dropped). The cameras' configurations fit (S x fps <= b_c) and are never late."""
    path = tf.write_table(tmp_path / "c.csv", tf.constant(150.0, 4.0))
    result = _replay(reference_bundle, [path], policies=("turbo", "b0"))
    turbo = result.summary["policies"]["turbo"]
    [finding] = result.summary["sustained_over_rate"]  # b0 offloads nothing
    assert (finding["policy"], finding["service"]) == ("turbo", "motion")
    assert finding["config"] == "mtr-tracks-raw"
    assert finding["sustained_mbps"] == pytest.approx(1.462)
    b_c = 0.1462 / (0.250 - 0.04586 - 0.020)  # Mbps; the bundle's is rounded up to a bit/s
    assert finding["rate_mbps_min"] == finding["rate_mbps_max"] == pytest.approx(b_c, abs=1e-6)
    motion = _frames(result, "turbo", "motion")
    dropped = motion.column("dropped").to_numpy(zero_copy_only=False)
    assert dropped[:-1].all() and finding["late_fraction"] == pytest.approx(39 / 40)
    assert turbo["services"]["front"]["late_fraction"] == 0.0


@pytest.mark.parametrize(
    "made",
    [
        tf.constant(144.0, 3.0),
        tf.step(144.0, 36.0, 1.1, 3.0),
        tf.on_off(96.0, 0.7, 0.3, 3.0),
        tf.random_walk(11, 120.0, 0.1, 3.0),
    ],
    ids=["constant", "step", "on-off", "random-walk"],
)
def test_reference_bundle_over_generated_traces_in_every_format(
    reference_bundle_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], made: Any
) -> None:
    """Mahimahi, CSV and Parquet of one trace: whole packets per ms for multiples of 12 Mbps,
    so all three give the same replay (the random walk only nearly: whole packets)."""
    summaries = []
    for path in (
        tf.write_mahimahi(tmp_path / "t.up", made),
        tf.write_table(tmp_path / "t.csv", made),
        tf.write_table(tmp_path / "t.parquet", made),
    ):
        code, out, err = _cli(
            capsys,
            reference_bundle_path,
            path,
            "--rtt",
            "20",
            "--fps",
            "motion=5",
            "--json",
        )
        assert code == 0, err
        summary = json.loads(out)
        policies = summary["policies"]
        assert list(policies) == ["turbo", "b0", "b1", "b2"]
        assert policies["b0"]["frames"] == 5 * 30 + 15 and policies["b0"]["late_fraction"] == 0
        assert policies["turbo"]["mean_accuracy"] >= policies["b0"]["mean_accuracy"]
        summaries.append(summary["policies"])
    if made[1].size <= 6:  # every rate a multiple of 12 Mbps: the same link in every format
        assert summaries[0] == summaries[1] == summaries[2]
    if len(made[1]) == 1:
        assert all(m["late_fraction"] == 0.0 for m in summaries[0].values())


@settings(
    max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    seed=st.integers(0, 10_000),
    mean=st.floats(1.0, 400.0),
    step_s=st.sampled_from([0.05, 0.1, 0.3, 1.0]),
    rtt=st.floats(0.0, 120.0),
    estimator=st.sampled_from(["last", "ewma:0.3", "harmonic:4", "percentile:20:6"]),
    headroom=st.floats(0.5, 1.5),
)
def test_turbo_is_never_below_b0(
    reference_bundle: Bundle,
    tmp_path_factory: pytest.TempPathFactory,
    seed: int,
    mean: float,
    step_s: float,
    rtt: float,
    estimator: str,
    headroom: float,
) -> None:
    """Static accuracies and the fallback rule: a late frame delivers the floor, which is
    what b0 delivers, and every step is at least the floor."""
    path = tf.write_table(
        tmp_path_factory.mktemp("walk") / "w.csv", tf.random_walk(seed, mean, step_s, 3.0)
    )
    result = _replay(
        reference_bundle,
        [path],
        rtt_ms=rtt,
        policies=("turbo", "b0"),
        estimator=parse_estimator(estimator),
        headroom=headroom,
    )
    turbo, b0 = (result.summary["policies"][p] for p in ("turbo", "b0"))
    assert turbo["mean_accuracy"] >= b0["mean_accuracy"] - 1e-12
    for service, m in turbo["services"].items():
        assert m["mean_accuracy"] >= b0["services"][service]["mean_accuracy"] - 1e-12
    frames = {p: _frames(result, p).column("accuracy").to_numpy() for p in ("turbo", "b0")}
    assert (frames["turbo"] >= frames["b0"] - 1e-12).all()


# --- estimators, RTT, headroom, scale ---------------------------------------------------------


def test_estimators_use_the_past_only_and_keep_constants_exact() -> None:
    means = np.array([10.0, 10.0, 20.0, 0.0, 5.0, 5.0])
    np.testing.assert_allclose(estimates(Estimator(), means, 7.0), [7, 10, 10, 20, 0, 5])
    ewma = estimates(parse_estimator("ewma:0.5"), means, 7.0)
    np.testing.assert_allclose(ewma, [7, 8.5, 9.25, 14.625, 7.3125, 6.15625])
    harmonic = estimates(parse_estimator("harmonic:2"), means, 7.0)
    np.testing.assert_allclose(harmonic, [7, 10, 10, 2 / (1 / 10 + 1 / 20), 0, 0])
    median = estimates(parse_estimator("percentile:50:3"), means, 7.0)
    np.testing.assert_allclose(median, [7, 10, 10, 10, 10, 5])
    third = np.full(8, 1 / 3)
    for spec in ("last", "ewma:0.3", "harmonic:3", "percentile:90:4"):
        assert (estimates(parse_estimator(spec), third, 1 / 3) == 1 / 3).all(), spec
    assert parse_estimator("percentile:95:10").spec == "percentile:95:10"
    for bad in ("ewma", "ewma:0", "ewma:1.5", "harmonic:0", "harmonic:x", "percentile:101:3", "p"):
        with pytest.raises(CurvesInputError, match="--estimator"):
            parse_estimator(bad)


def test_rtt_trace_headroom_and_scale(reference_bundle: Bundle, tmp_path: Path) -> None:
    """RTT 20 ms for a second, then 400 ms (above the 250 ms grid: every policy on the
    vehicle, turbo's answer a fallback); the policy is told 0.8 x (2 x 50) Mbps."""
    trace = tf.write_table(tmp_path / "c.csv", tf.constant(50.0, 2.0))
    ping = tmp_path / "ping.csv"
    ping.write_text("time_s,rtt_ms\n0,20\n1,400\n")
    result = replay(
        reference_bundle,
        read_traces([trace]),
        ReplaySettings(headroom=0.8, scale=2.0),
        rtt=read_trace(ping, uplink=False),
        progress=False,
    )
    periods = result.periods
    np.testing.assert_allclose(periods.column("estimate_bps").to_numpy(), 80e6)
    np.testing.assert_allclose(periods.column("capacity_bps").to_numpy(), 100e6)
    late_rtt = pc.greater_equal(result.frames.column("capture_s"), 1.0)
    assert not pc.any(result.frames.filter(late_rtt).column("offloaded")).as_py()
    assert result.summary["policies"]["turbo"]["fallback_periods"] == 2
    assert result.meta["rtt"]["source"] == "rtt-trace"
    assert result.summary["traces"][0]["mean_mbps"] == pytest.approx(100.0)


# --- allocators -----------------------------------------------------------------------------


def test_an_allocator_gets_the_documented_request(small: Bundle, tmp_path: Path) -> None:
    replay_allocators.REQUESTS.clear()
    path = tf.write_table(tmp_path / "c.csv", tf.constant(30.0, 1.0))
    result = _replay(small, [path], policies=("replay_allocators:recorder",))
    first = replay_allocators.REQUESTS[0]
    assert set(first) == {
        "bundle_id",
        "period",
        "time_s",
        "bandwidth_mbps",
        "rtt_ms",
        "grid_rtt_ms",
        "window",
        "services",
    }
    assert (first["period"], first["time_s"], first["bandwidth_mbps"]) == (0, 0.0, 30.0)
    assert (first["rtt_ms"], first["grid_rtt_ms"], first["window"]) == (20.0, 20.0, None)
    assert first["services"] == [
        {
            "service": "front",
            "steps": [
                {"config": "ed1-vehicle", "bandwidth_mbps": 0.0, "utility": 0.3, "accuracy": 0.3},
                {
                    "config": "ed4-input-jpeg90",
                    "bandwidth_mbps": 24.0,
                    "utility": 0.5,
                    "accuracy": 0.5,
                },
            ],
        }
    ]
    assert first["bundle_id"] == small.bundle_id and len(replay_allocators.REQUESTS) == 2
    assert result.summary["policies"]["replay_allocators:recorder"]["fallback_periods"] == 0


@pytest.mark.parametrize(
    ("name", "why"),
    [
        ("greedy_top", "asked for 24 Mbps, over the 12 Mbps budget"),
        ("unknown_config", "named 'no-such-config' for front, not one of its steps at this RTT"),
        ("missing_service", "gave no configuration for front"),
        ("not_a_mapping", "answered a list, not service -> configuration"),
        ("raises", "raised RuntimeError: the allocator broke"),
    ],
)
def test_a_wrong_answer_is_recorded_and_falls_back(
    small: Bundle, tmp_path: Path, name: str, why: str
) -> None:
    path = tf.write_table(tmp_path / "c.csv", tf.constant(12.0, 1.0))
    policy = f"replay_allocators:{name}"
    result = _replay(small, [path], policies=(policy, "b0"))
    m = result.summary["policies"][policy]
    assert m["fallback_periods"] == 2 and m["offloaded_fraction"] == 0.0
    fallback = result.periods.column("fallback").cast(pa.string()).to_pylist()
    assert fallback[0] == f"{policy} {why}"
    assert m["mean_accuracy"] == result.summary["policies"]["b0"]["mean_accuracy"]


def test_allocators_load_from_a_file_and_bad_ones_are_refused(
    small: Bundle, reference_bundle_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tf.write_table(tmp_path / "c.csv", tf.constant(30.0, 1.0))
    spec = f"{TESTS / 'replay_allocators.py'}:equal_share"
    result = _replay(small, [path], policies=(spec,))
    assert result.summary["policies"][spec]["offloaded_fraction"] == 1.0
    for bad, why in (
        ("replay_allocators:absent", "cannot be loaded (AttributeError"),
        ("no_such_module:f", "cannot be loaded (ModuleNotFoundError"),
        ("replay_allocators:NOT_CALLABLE", "is not callable"),
        (f"{tmp_path / 'none.py'}:f", "cannot be loaded"),
    ):
        out = tmp_path / "r.parquet"
        code, _, err = _cli(
            capsys,
            reference_bundle_path,
            path,
            "--rtt",
            "20",
            "--allocator",
            bad,
            "-o",
            str(out),
        )
        assert code == 2 and why in err and len(err.splitlines()) == 1 and not out.exists()


# --- output, summary and the command line --------------------------------------------------


def test_output_file_holds_both_logs_and_the_summary(
    reference_bundle_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    trace = tf.write_table(tmp_path / "w.csv", tf.random_walk(5, 80.0, 0.2, 2.0), [30.0] * 10)
    out, figure = tmp_path / "r.parquet", tmp_path / "r.png"
    code, stdout, err = _cli(
        capsys,
        reference_bundle_path,
        trace,
        "--estimator",
        "ewma:0.5",
        "--policy",
        "turbo,b0",
        "-o",
        str(out),
        "--plot",
        str(figure),
        "--json",
    )
    assert code == 0 and f"wrote {out}" in err and f"wrote {figure}" in err
    summary = json.loads(stdout)
    frames, periods, meta = read_replay(out)
    assert meta["summary"] == summary and meta["kind"] == "replay"
    assert frames.schema.names == FRAME_SCHEMA.names
    assert periods.schema.names == PERIOD_SCHEMA.names
    assert frames.num_rows == sum(m["frames"] for m in summary["policies"].values())
    assert periods.num_rows == 2 * 4 * 6  # policies x periods x services
    [described] = meta["traces"]
    assert described["sha256"] == file_sha256(trace) and described["format"] == "csv"
    assert meta["bundle"]["id"] == Bundle.load(reference_bundle_path).bundle_id
    assert meta["rtt"] == {"source": "trace"}
    assert meta["settings"]["estimator"] == "ewma:0.5"
    assert meta["settings"]["fps"]["motion"] == 10.0
    assert summary["traces"][0]["name"] == str(trace)
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert frames.column("rtt_ms").to_pylist()[0] == 30.0


def test_text_summary(
    reference_bundle_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    traces = [
        tf.write_table(tmp_path / f"{i}.csv", tf.constant(b, 1.0)) for i, b in enumerate([50, 300])
    ]
    code, out, _ = _cli(
        capsys,
        reference_bundle_path,
        traces[0],
        "--trace",
        str(traces[1]),
        "--rtt",
        "20ms",
    )
    assert code == 0
    assert f"{traces[0]}: 1 s, mean 50.000 Mbps" in out and "all traces:" in out
    assert "note: turbo offloaded motion/mtr-tracks-raw" in out
    assert len([line for line in out.splitlines() if line.startswith("  turbo")]) == 3


@pytest.mark.parametrize(
    ("extra", "why"),
    [
        ([], "no RTT (the trace has no rtt_ms column): give --rtt MS or --rtt-trace FILE"),
        (["--rtt", "20", "--period", "5s"], "shorter than one 5 s period"),
        (["--rtt", "20", "--estimator", "mean"], "--estimator 'mean' is not one of"),
        (["--rtt", "20", "--policy", "turbo,b9"], "unknown policy 'b9'"),
        (["--rtt", "20", "--policy", "turbo,turbo"], "name each policy once"),
        (["--rtt", "20", "--fps", "rear=10"], "--fps names services the bundle lacks: rear"),
        (["--rtt", "20", "--fps", "front=0"], "--fps front=0: a rate in (0, 1000] Hz"),
        (["--rtt", "20", "--scale", "-1"], "--scale must be a positive number"),
        (["--rtt", "20", "--headroom", "0"], "headroom must be a positive number"),
        (["--rtt", "20", "--jobs", "0"], "--jobs must be at least 1"),
        (["--rtt", "20", "--duration", "400000s"], "more than 5,000,000"),
        (["--rtt", "20", "--b1-config", "front=nope"], "offers no cloud configuration 'nope'"),
        (["--rtt", "20", "--windows"], "the bundle has no window accuracies"),
        (["--rtt", "20", "--plot", "x.figure"], "unknown image format 'figure'"),
        (["--rtt", "-3"], "--rtt '-3' is negative"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(
    reference_bundle_path: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    extra: list[str],
    why: str,
) -> None:
    trace = tf.write_table(tmp_path / "c.csv", tf.constant(100.0, 2.0))
    out = tmp_path / "r.parquet"
    code, stdout, err = _cli(capsys, reference_bundle_path, trace, *extra, "-o", str(out))
    assert code == 2 and why in err and len(err.splitlines()) == 1, err
    assert not out.exists() and stdout == ""


def test_outputs_never_overwrite_inputs(
    reference_bundle_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    trace = tf.write_table(tmp_path / "c.parquet", tf.constant(100.0, 2.0))
    module = tmp_path / "mine.py"
    module.write_text((TESTS / "replay_allocators.py").read_text())
    before = trace.read_bytes(), module.read_bytes()
    base = ["replay", str(reference_bundle_path), "--trace", str(trace), "--rtt", "20"]
    for more, why in (
        (["-o", str(trace)], "refusing to overwrite it"),
        (["--allocator", f"{module}:recorder", "--plot", str(module)], "unknown image format"),
        (["--allocator", f"{module}:recorder", "-o", str(module)], "refusing to overwrite it"),
        (["-o", str(tmp_path / "x.png"), "--plot", str(tmp_path / "x.png")], "the same file"),
    ):
        code, _, err = run(capsys, *base, *more)
        assert code == 2 and why in err, err
    assert (trace.read_bytes(), module.read_bytes()) == before
    assert not (tmp_path / "x.png").exists()


def test_a_bad_trace_is_one_line_and_exit_2(
    reference_bundle_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    trace = tmp_path / "bad.csv"
    trace.write_text("time_s,uplink_mbps\n0,10\n2,10\n1,10\n")
    out = tmp_path / "r.parquet"
    code, _, err = _cli(
        capsys,
        reference_bundle_path,
        trace,
        "--rtt",
        "20",
        "-o",
        str(out),
    )
    assert code == 2 and not out.exists()
    assert err == f"turbo-curves: error: {trace}: time_s must increase from row to row\n"


def _log(result: ReplayResult) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    return result.frames.to_pylist(), result.periods.to_pylist()


def test_worker_processes_give_the_same_log(reference_bundle: Bundle, tmp_path: Path) -> None:
    paths = [
        tf.write_table(tmp_path / f"{i}.csv", tf.random_walk(i, 60.0, 0.1, 1.0)) for i in (1, 2)
    ]
    given = ReplaySettings(rtt_ms=RTT_MS, policies=("turbo", "b2"))
    serial = replay(reference_bundle, read_traces(paths), given, progress=False)
    parallel = replay(reference_bundle, read_traces(paths), given, workers=2, progress=False)
    assert _log(parallel) == _log(serial) and parallel.summary == serial.summary


@pytest.mark.ray
def test_ray_backend_gives_the_same_log(reference_bundle: Bundle, tmp_path: Path) -> None:
    paths = [
        tf.write_table(tmp_path / f"{i}.csv", tf.random_walk(i, 60.0, 0.1, 1.0)) for i in (1, 2)
    ]
    given = ReplaySettings(
        rtt_ms=RTT_MS, policies=("turbo", f"{TESTS / 'replay_allocators.py'}:equal_share")
    )
    local = replay(reference_bundle, read_traces(paths), given, progress=False)
    ray = replay(
        reference_bundle, read_traces(paths), given, workers=2, backend="ray", progress=False
    )
    assert _log(ray) == _log(local)


# --- dynamic utility -------------------------------------------------------------------------


def test_windows_change_what_frames_deliver_and_what_turbo_chooses(tmp_path: Path) -> None:
    """Two 0.5 s windows: in window 0 the cloud configuration is worth 0.1 (below the
    floor's 0.3: turbo stays on the vehicle), in window 1 0.9; the windows repeat."""
    rows = [
        {
            "window": w,
            "segment": f"s{w}",
            "start": 0,
            "service": "front",
            "config": c,
            "accuracy": a,
        }
        for w, c, a in [
            (0, "ed4-input-jpeg90", 0.1),
            (1, "ed4-input-jpeg90", 0.9),
            (0, "ed1-vehicle", 0.3),
            (1, "ed1-vehicle", 0.3),
        ]
    ]
    windows = pa.Table.from_pylist(rows, schema=WINDOWS_SCHEMA)
    meta = {"size": 5, "count": 2, "policy": "window5"}
    bundle = Bundle.load(_small_bundle(tmp_path / "w.curves.zip", (windows, meta)))
    trace = tf.write_table(tmp_path / "c.csv", tf.constant(48.0, 2.0))
    result = _replay(bundle, [trace], windows=True, policies=("turbo", "b2", "b0"))
    turbo = _frames(result, "turbo")
    window = turbo.column("window").to_numpy()
    assert window.tolist() == ([0] * 5 + [1] * 5) * 2  # 5 moments x 100 ms a window
    offloaded = turbo.column("offloaded").to_numpy(zero_copy_only=False)
    assert (offloaded == (window == 1)).all()
    np.testing.assert_allclose(turbo.column("accuracy").to_numpy(), np.where(window, 0.9, 0.3))
    b2 = _frames(result, "b2")  # offloads always, delivering the window's accuracy
    np.testing.assert_allclose(b2.column("accuracy").to_numpy(), np.where(window, 0.9, 0.1))
    shorter = _replay(bundle, [trace], windows=True, window_s=0.25, policies=("turbo",))
    assert _frames(shorter, "turbo").column("window").to_pylist()[:6] == [0, 0, 0, 1, 1, 0]


# --- the output file's reader, fed what an attacker would ------------------------------------

REPLAY_FUZZ = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


@pytest.fixture(scope="module")
def replay_file(small: Bundle, tmp_path_factory: pytest.TempPathFactory) -> bytes:
    folder = tmp_path_factory.mktemp("out")
    trace = tf.write_table(folder / "c.csv", tf.step(24.0, 12.0, 0.52, 2.0))
    _replay(small, [trace], policies=("turbo", "b0")).write(folder / "r.parquet")
    read_replay(folder / "r.parquet")
    return (folder / "r.parquet").read_bytes()


def _read_or_refuse(path: Path) -> None:
    try:
        frames, periods, meta = read_replay(path)
    except FormatError:
        return
    assert frames.schema.names == FRAME_SCHEMA.names and isinstance(meta, dict)
    assert periods.schema.names == PERIOD_SCHEMA.names


@REPLAY_FUZZ
@given(cut_at=st.floats(0.0, 1.0), flips=st.lists(st.integers(0, 10**9), max_size=4))
def test_the_replay_reader_refuses_damaged_files(
    replay_file: bytes, tmp_path_factory: pytest.TempPathFactory, cut_at: float, flips: list[int]
) -> None:
    data = bytearray(replay_file[: max(1, int(len(replay_file) * cut_at))])
    for flip in flips:
        data[flip % len(data)] ^= 1 << (flip % 8)
    path = tmp_path_factory.mktemp("damaged") / "r.parquet"
    path.write_bytes(bytes(data))
    _read_or_refuse(path)


@REPLAY_FUZZ
@given(
    column=st.sampled_from(["record", "policy", "period", "accuracy", "late", "fallback"]),
    to=st.sampled_from([pa.string(), pa.bool_(), pa.int8(), pa.float32(), pa.null()]),
    metadata=st.one_of(st.none(), st.text(max_size=8), st.integers()),
)
def test_the_replay_reader_refuses_substituted_columns_and_metadata(
    replay_file: bytes,
    tmp_path_factory: pytest.TempPathFactory,
    column: str,
    to: pa.DataType,
    metadata: object,
) -> None:
    path = tmp_path_factory.mktemp("sub") / "r.parquet"
    path.write_bytes(replay_file)
    table = pq.read_table(path)
    try:
        changed = table[column].cast(to)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        changed = pa.nulls(table.num_rows, to)
    table = table.set_column(table.column_names.index(column), column, changed)
    if metadata is not None:
        table = table.replace_schema_metadata({b"turbo": json.dumps(metadata)})
    pq.write_table(table, path)
    _read_or_refuse(path)


def test_the_report_renders_a_replay_output(small: Bundle, tmp_path: Path) -> None:
    """`turbo-curves report --replay` reads the summary back from the file, unchanged."""
    from curves.report import read_replay_summary, replay_section

    trace = tf.write_table(tmp_path / "c.csv", tf.step(24.0, 12.0, 0.52, 2.0))
    result = _replay(small, [trace], policies=("turbo", "b0", "replay_allocators:greedy_top"))
    result.write(tmp_path / "r.parquet")
    summary = read_replay_summary(tmp_path / "r.parquet")
    assert summary == json.loads(json.dumps(result.summary))
    page = replay_section(summary)
    for name in ("turbo", "b0", "replay_allocators:greedy_top", "fallback_periods"):
        assert name in page
