"""Trace readers (formats.traces, docs/trace-format.md): Mahimahi and table semantics,
detection from content, the repetition rule, and every bad trace refused with one line, also
when fuzzed as an attacker would."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import trace_files as tf
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from curves.replay.link import cut, repeated, value_at
from formats import traces
from formats.errors import FormatError
from formats.traces import Trace, detect_format, read_trace

FUZZ = settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


def test_mahimahi_opportunities_per_millisecond(tmp_path: Path) -> None:
    # 0 and the last timestamp (10) share millisecond 0; 1 twice; 5 once.
    path = tmp_path / "link.up"
    path.write_text("0\n1\n1\n5\n10\n")
    trace = read_trace(path)
    assert trace.format == "mahimahi" and trace.rtt_ms is None
    assert trace.duration_s == pytest.approx(0.010)
    np.testing.assert_allclose(trace.edges_s, [0.0, 0.002, 0.005, 0.006, 0.010])
    np.testing.assert_allclose(trace.uplink_bps, [24e6, 0.0, 12e6, 0.0])  # 12 Mbps a packet
    assert trace.sha256 and trace.path == str(path)


def test_mahimahi_repeats_with_its_last_timestamp_as_period() -> None:
    edges, values = np.array([0.0, 0.002, 0.01]), np.array([24e6, 0.0])
    longer, again = repeated(edges, values, 0.025)
    np.testing.assert_allclose(longer, [0, 0.002, 0.01, 0.012, 0.02, 0.022, 0.03])
    np.testing.assert_allclose(value_at(edges, values, [0.0005, 0.0105, 0.0125]), [24e6, 24e6, 0])
    assert again.tolist() == [24e6, 0.0] * 3


def test_table_rows_hold_to_the_next_and_the_last_for_the_interval_before(
    tmp_path: Path,
) -> None:
    path = tmp_path / "drive.csv"
    path.write_text("time_s,uplink_mbps,rtt_ms,other\n5,10,20,x\n6,20,30,y\n8,5,25,z\n")
    trace = read_trace(path)
    assert trace.format == "csv"
    np.testing.assert_allclose(trace.edges_s, [0, 1, 3, 5])  # starts at its first row
    np.testing.assert_allclose(trace.uplink_bps, [10e6, 20e6, 5e6])
    np.testing.assert_allclose(trace.rtt_ms, [20, 30, 25])
    rtt_only = tmp_path / "ping.csv"
    rtt_only.write_text("time_s,rtt_ms\n0,20\n1,40\n")
    ping = read_trace(rtt_only, uplink=False)
    assert ping.uplink_bps is None and ping.rtt_ms.tolist() == [20.0, 40.0]


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_every_generated_trace_reads_back_in_every_format(tmp_path: Path, suffix: str) -> None:
    for made in (
        tf.constant(120.0, 2.0),
        tf.step(120.0, 60.0, 1.0, 2.0),
        tf.on_off(48.0, 0.3, 0.2, 2.0),
        tf.random_walk(3, 50.0, 0.1, 2.0),
    ):
        table = read_trace(tf.write_table(tmp_path / f"t{suffix}", made))
        mahimahi = read_trace(tf.write_mahimahi(tmp_path / "t.up", made))
        for trace in (table, mahimahi):
            assert trace.duration_s == pytest.approx(made[0][-1])
        bounds = np.array([0.0, made[0][-1]])
        want = cut(*made, bounds).mean[0]
        assert cut(table.edges_s, table.uplink_bps / 1e6, bounds).mean[0] == pytest.approx(want)
        # the helper rounds the running total to whole 1,500-byte packets (within two)
        got = cut(mahimahi.edges_s, mahimahi.uplink_bps / 1e6, bounds).mean[0]
        assert got == pytest.approx(want, abs=2 * 0.012 / made[0][-1])


def test_format_is_detected_from_content_and_can_be_forced(tmp_path: Path) -> None:
    mahimahi = tmp_path / "a.csv"  # the name says nothing
    mahimahi.write_text("3\n7\n")
    table = tmp_path / "b.up"
    table.write_text("time_s,uplink_mbps\n0,1\n1,2\n")
    parquet = tmp_path / "c.txt"
    pq.write_table(pa.table({"time_s": [0.0, 1.0], "uplink_mbps": [1.0, 2.0]}), parquet)
    assert [detect_format(p) for p in (mahimahi, table, parquet)] == ["mahimahi", "csv", "parquet"]
    with pytest.raises(FormatError, match="a trace table needs columns time_s, uplink_mbps"):
        read_trace(mahimahi, "csv")
    with pytest.raises(FormatError, match="not a Mahimahi trace"):
        read_trace(table, "mahimahi")
    with pytest.raises(FormatError, match="unknown trace format"):
        read_trace(table, "pcap")


def test_constant_periods_have_their_exact_rate_as_mean() -> None:
    # 0.1 s segments of 1/3 Mbps: integrating would round; a constant period is exact
    edges = np.arange(31) * 0.1
    values = np.full(30, 1 / 3)
    link = cut(edges, values, np.arange(7) * 0.5)
    assert (link.mean == 1 / 3).all()
    stepped = cut(np.array([0.0, 0.7, 2.0]), np.array([3.0, 1.0]), np.array([0.0, 0.5, 1.0, 2.0]))
    np.testing.assert_allclose(stepped.mean, [3.0, (0.2 * 3 + 0.3 * 1) / 0.5, 1.0])
    assert stepped.low.tolist() == [3.0, 1.0, 1.0]
    assert stepped.first.tolist() == [0, 1, 3, 4]
    np.testing.assert_allclose(stepped.starts, [0.0, 0.0, 0.2, 0.0])


BAD = {
    "empty": ("", "empty trace"),
    "mahimahi unsorted": ("5\n3\n9\n", "not sorted"),
    "mahimahi negative": ("-1\n3\n", "negative timestamp"),
    "mahimahi empty line": ("1\n\n3\n", "empty line"),
    "mahimahi zero length": ("0\n0\n", "more than 0 ms"),
    "mahimahi text": ("1\n2\nthree\n", "not a Mahimahi trace"),
    "table unsorted": ("time_s,uplink_mbps\n0,1\n2,1\n1,1\n", "must increase"),
    "table repeated time": ("time_s,uplink_mbps\n0,1\n0,1\n", "must increase"),
    "table negative time": ("time_s,uplink_mbps\n-1,1\n1,1\n", "time_s holds negative"),
    "table NaN": ("time_s,uplink_mbps\n0,nan\n1,1\n", "missing or NaN values in uplink_mbps"),
    "table infinite": ("time_s,uplink_mbps\n0,inf\n1,1\n", "NaN or infinite"),
    "table negative": ("time_s,uplink_mbps\n0,-3\n1,1\n", "uplink_mbps holds negative"),
    "table missing": ("time_s,uplink_mbps\n0,\n1,1\n", "missing or NaN values"),
    "table one row": ("time_s,uplink_mbps\n0,1\n", "at least two rows"),
    "table no rows": ("time_s,uplink_mbps\n", "at least two rows"),
    "table no capacity": ("time_s,rtt_ms\n0,1\n1,1\n", "needs columns uplink_mbps"),
    "table text": ("time_s,uplink_mbps\n0,fast\n1,1\n", "not a readable CSV"),
    "table bad rtt": ("time_s,uplink_mbps,rtt_ms\n0,1,-2\n1,1,3\n", "rtt_ms holds negative"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_traces_are_refused_in_one_line(tmp_path: Path, case: str) -> None:
    text, why = BAD[case]
    path = tmp_path / "bad"
    path.write_text(text)
    with pytest.raises(FormatError, match=why) as info:
        read_trace(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_parquet_traces_are_checked_like_every_table(tmp_path: Path) -> None:
    path = tmp_path / "t.parquet"
    pq.write_table(pa.table({"time_s": ["0", "1"], "uplink_mbps": [1.0, 2.0]}), path)
    with pytest.raises(FormatError, match="column time_s holds string"):
        read_trace(path)
    pq.write_table(pa.table({"time_s": [0, 1], "uplink_mbps": [1, 2]}), path)  # integers
    assert read_trace(path).uplink_bps.tolist() == [1e6, 2e6]


def test_limits_keep_memory_bounded(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "big.up"
    path.write_text("1\n" * 100)
    monkeypatch.setattr(traces, "MAX_TRACE_BYTES", 100)
    with pytest.raises(FormatError, match="more than the 100 a trace may have"):
        read_trace(path)
    monkeypatch.undo()
    csv = tmp_path / "rows.csv"
    csv.write_text("time_s,uplink_mbps\n" + "".join(f"{i},1\n" for i in range(40)))
    monkeypatch.setattr(traces, "MAX_TABLE_BYTES", 100)  # tables cost more memory a byte
    with pytest.raises(FormatError, match="more than the 100 a trace table may have"):
        read_trace(csv)
    monkeypatch.undo()
    monkeypatch.setattr(traces, "MAX_TRACE_ROWS", 10)
    with pytest.raises(FormatError, match="40 rows, more than 10"):
        read_trace(csv)
    monkeypatch.undo()
    table = tmp_path / "rows.parquet"
    pq.write_table(pa.table({"time_s": np.arange(50.0), "uplink_mbps": np.ones(50)}), table)
    monkeypatch.setattr(traces, "MAX_TRACE_ROWS", 10)
    with pytest.raises(FormatError, match="50 rows, more than 10"):
        read_trace(table)
    long = tmp_path / "long.up"
    long.write_text("0\n700000000\n")  # 8 days in two lines: refused, not allocated
    with pytest.raises(FormatError, match="lasts 700,000 s, more than 604,800 s"):
        read_trace(long)
    long.write_text("0\n999999999999\n")  # past 2**31 ms: not even read as a number
    with pytest.raises(FormatError, match=r"not a Mahimahi trace .* invalid value"):
        read_trace(long)


def test_rtt_traces_need_a_table_with_rtt(tmp_path: Path) -> None:
    mahimahi = tmp_path / "a.up"
    mahimahi.write_text("1\n2\n")
    with pytest.raises(FormatError, match="a Mahimahi trace has no RTT"):
        read_trace(mahimahi, uplink=False)
    table = tmp_path / "b.csv"
    table.write_text("time_s,uplink_mbps\n0,1\n1,1\n")
    with pytest.raises(FormatError, match="needs columns rtt_ms"):
        read_trace(table, uplink=False)


# --- fuzzing: whatever a file holds, the reader answers a Trace or a FormatError ------------


def _valid(trace: Trace) -> None:
    """What every trace a reader returns holds."""
    assert trace.edges_s[0] == 0.0 and (np.diff(trace.edges_s) > 0).all()
    for values in (trace.uplink_bps, trace.rtt_ms):
        if values is not None:
            assert len(values) == trace.segments and np.isfinite(values).all()
            assert (values >= 0).all()


def _outcome(path: Path, fmt: str | None = None) -> None:
    with contextlib.suppress(FormatError):
        _valid(read_trace(path, fmt))


@pytest.fixture(scope="module")
def originals(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    folder = tmp_path_factory.mktemp("traces")
    made = tf.random_walk(7, 30.0, 0.05, 1.0)
    rtt = np.linspace(20, 40, len(made[1]))
    files = {
        "mahimahi": tf.write_mahimahi(folder / "t.up", made),
        "csv": tf.write_table(folder / "t.csv", made, rtt),
        "parquet": tf.write_table(folder / "t.parquet", made, rtt),
    }
    for path in files.values():
        _valid(read_trace(path))
    return {k: p.read_bytes() for k, p in files.items()}


@pytest.mark.parametrize("kind", ["mahimahi", "csv", "parquet"])
@FUZZ
@given(cut_at=st.floats(0.0, 1.0), forced=st.booleans())
def test_truncations(
    kind: str,
    originals: dict[str, bytes],
    tmp_path_factory: pytest.TempPathFactory,
    cut_at: float,
    forced: bool,
) -> None:
    path = tmp_path_factory.mktemp("cut") / "t"
    data = originals[kind]
    path.write_bytes(data[: int(len(data) * cut_at)])
    _outcome(path, kind if forced else None)


@pytest.mark.parametrize("kind", ["mahimahi", "csv", "parquet"])
@FUZZ
@given(
    flips=st.lists(
        st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(0, 7)), min_size=1, max_size=6
    ),
    near_end=st.booleans(),
)
def test_bit_flips(
    kind: str,
    originals: dict[str, bytes],
    tmp_path_factory: pytest.TempPathFactory,
    flips: list[tuple[float, int]],
    near_end: bool,
) -> None:
    """Anywhere, or in the last 4 KiB (a Parquet footer)."""
    path = tmp_path_factory.mktemp("flip") / "t"
    data = bytearray(originals[kind])
    start = max(0, len(data) - 4096) if near_end else 0
    for where, bit in flips:
        data[start + int((len(data) - start) * where)] ^= 1 << bit
    path.write_bytes(bytes(data))
    _outcome(path)


@FUZZ
@given(
    column=st.sampled_from(["time_s", "uplink_mbps", "rtt_ms"]),
    to=st.sampled_from([pa.string(), pa.bool_(), pa.int8(), pa.float32(), pa.null()]),
    value=st.one_of(st.floats(), st.integers(-(2**70), 2**70), st.text(max_size=5)),
    row=st.integers(0, 100),
)
def test_type_and_value_substitutions(
    originals: dict[str, bytes],
    tmp_path_factory: pytest.TempPathFactory,
    column: str,
    to: pa.DataType,
    value: object,
    row: int,
) -> None:
    """A column of another type (Parquet), or one cell of any value (CSV)."""
    folder = tmp_path_factory.mktemp("sub")
    parquet = folder / "t.parquet"
    parquet.write_bytes(originals["parquet"])
    table = pq.read_table(parquet)
    try:
        changed = table[column].cast(to)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        changed = pa.nulls(table.num_rows, to)
    i = table.column_names.index(column)
    pq.write_table(table.set_column(i, column, changed), parquet)
    _outcome(parquet)
    csv = folder / "t.csv"
    lines = originals["csv"].decode().splitlines()
    header = lines[0].replace('"', "").split(",")
    k = 1 + row % (len(lines) - 1)
    cells = lines[k].split(",")
    cells[header.index(column)] = json.dumps(value)
    lines[k] = ",".join(cells)
    csv.write_text("\n".join(lines) + "\n")
    _outcome(csv)


@FUZZ
@given(data=st.binary(max_size=300), fmt=st.sampled_from([None, *traces.TRACE_FORMATS]))
def test_arbitrary_bytes(
    tmp_path_factory: pytest.TempPathFactory, data: bytes, fmt: str | None
) -> None:
    path = tmp_path_factory.mktemp("bytes") / "t"
    path.write_bytes(data)
    _outcome(path, fmt)
