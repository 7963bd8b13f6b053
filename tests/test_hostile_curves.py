"""turbo-curves against a hostile user: outputs that are inputs, malformed inputs, silent
acceptance, a second writer, Ctrl-C. Each case: exit code, one line, no file changed."""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from bundle_files import rewrite
from hostile import STOPS, assert_refused, assert_stopped, digests, run_main
from test_compile import CLOUD_ROWS, CONFIGURATIONS, VEHICLE_ROWS, write_synthetic

import curves.cli
from curves.bundle import Bundle
from curves.cli import main
from formats.bundle import read_archive
from formats.outputs import output_lock

REFERENCE = Path(__file__).resolve().parents[1] / "artifacts" / "reference"
PROG = "turbo-curves"


@pytest.fixture(scope="module")
def reference_bundle_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("hostile") / "ref.zip"
    argv = ["build", *_tables(REFERENCE), "--rtt", "0:100:50", "-o", str(path)]
    assert main(argv) == 0
    return path


def _flags(folder: Path, *pairs: tuple[str, str]) -> list[str]:
    """FLAG FILE pairs, each file in `folder`."""
    return [item for flag, name in pairs for item in (flag, str(folder / name))]


def _tables(folder: Path) -> list[str]:
    return _flags(
        folder,
        ("--config-table", "turbo-authors-configs.parquet"),
        ("--config-table", "motion-configs.parquet"),
        ("--accuracy", "reference-accuracy.csv"),
    )


@pytest.fixture
def work(tmp_path: Path, reference_bundle_file: Path) -> Path:
    """The output folder: copies of the reference inputs, a bundle and two profiles."""
    for name in ("turbo-authors-configs.parquet", "motion-configs.parquet"):
        shutil.copy(REFERENCE / name, tmp_path / name)
    shutil.copy(REFERENCE / "reference-accuracy.csv", tmp_path / "reference-accuracy.csv")
    shutil.copy(REFERENCE / "turbo-authors-experiment-model-info.csv", tmp_path / "authors.csv")
    shutil.copy(reference_bundle_file, tmp_path / "b.zip")
    write_synthetic(tmp_path / "vehicle.parquet", "vehicle", VEHICLE_ROWS, CONFIGURATIONS)
    write_synthetic(tmp_path / "cloud.parquet", "cloud", CLOUD_ROWS, CONFIGURATIONS)
    (tmp_path / "acc.csv").write_text(
        "service,config,accuracy,source\nfront,ed1,0.40,published\n"
        "front,ed4-input-jpeg90,0.48,assumed\n"
    )
    return tmp_path


def _profiles(w: Path) -> list[str]:
    pairs = (("--vehicle-profile", "vehicle.parquet"), ("--cloud-profile", "cloud.parquet"))
    # The synthetic profiles have a null p99_upper: build at the point estimate.
    flags = [*_flags(w, *pairs, ("--accuracy", "acc.csv")), "--rtt", "0:100:50"]
    return [*flags, "--statistic", "p99"]


def _link(w: Path, kind: str, target: str) -> Path:
    link = w / f"{kind}-link"
    (os.symlink if kind == "sym" else os.link)(w / target, link)
    return link


def _edit_profile_meta(w: Path, edit: Callable[[dict], object]) -> None:  # type: ignore[type-arg]
    path = w / "vehicle.parquet"
    table = pq.read_table(path)
    meta = json.loads(table.schema.metadata[b"turbo"])
    raw = edit(meta)
    text = raw if isinstance(raw, bytes) else json.dumps(meta if raw is None else raw).encode()
    pq.write_table(table.replace_schema_metadata({b"turbo": text}), path)


def _times_as_strings(w: Path) -> None:
    path = w / "vehicle.parquet"
    table = pq.read_table(path)
    i = table.schema.get_field_index("p99_ms")
    table = table.set_column(i, "p99_ms", table["p99_ms"].cast("string"))
    pq.write_table(table, path)


AUTHORS_HEADER = "Model,Network Transport Size [Mb],Runtime [ms]"


def _manifest(w: Path, edit: Callable[[dict], object]) -> None:  # type: ignore[type-arg]
    def change(members: dict[str, bytes]) -> None:
        manifest = json.loads(members["manifest.json"])
        edit(manifest)
        members["manifest.json"] = json.dumps(manifest).encode()

    rewrite(w / "b.zip", w / "edited.zip", change)
    (w / "edited.zip").replace(w / "b.zip")


def _p42(w: Path) -> None:
    path = w / "motion-configs.parquet"
    table = pq.read_table(path)
    i = table.schema.get_field_index("statistic")
    column = pa.array(["p42"] * table.num_rows, pa.string())
    pq.write_table(
        table.set_column(i, "statistic", column).replace_schema_metadata(table.schema.metadata),
        path,
    )


def _edit_stage(w: Path, column: str, value: object) -> None:
    path = w / "vehicle.parquet"
    table = pq.read_table(path)
    i = table.schema.get_field_index(column)
    values = pa.array([value] * table.num_rows, table.schema.field(column).type)
    pq.write_table(table.set_column(i, column, values), path)


def _accuracy(w: Path, value: str) -> None:
    (w / "acc.csv").write_text(
        f"service,config,accuracy,source\nfront,ed1,{value},published\n"
        "front,ed4-input-jpeg90,0.48,assumed\n"
    )


# Each case: (prepare the folder, argv, the message's key words)
CASES: dict[str, tuple[Callable[[Path], object], Callable[[Path], list[str]], str]] = {
    # 1. an output that is an input
    "build -o accuracy": (
        lambda w: None,
        lambda w: ["build", *_tables(w), "-o", str(w / "reference-accuracy.csv")],
        "this output is the input",
    ),
    "build -o config table": (
        lambda w: None,
        lambda w: ["build", *_tables(w), "-o", str(w / "motion-configs.parquet")],
        "this output is the input",
    ),
    "build -o profile": (
        lambda w: None,
        lambda w: ["build", *_profiles(w), "-o", str(w / "cloud.parquet")],
        "this output is the input",
    ),
    "build -o symlink to accuracy": (
        lambda w: _link(w, "sym", "reference-accuracy.csv"),
        lambda w: ["build", *_tables(w), "-o", str(w / "sym-link")],
        "this output is the input",
    ),
    "build -o hard link to accuracy": (
        lambda w: _link(w, "hard", "reference-accuracy.csv"),
        lambda w: ["build", *_tables(w), "-o", str(w / "hard-link")],
        "this output is the input",
    ),
    "export -o its bundle": (
        lambda w: None,
        lambda w: ["export", str(w / "b.zip"), "--json", "-o", str(w / "b.zip")],
        "this output is the input",
    ),
    "import-turbo-csv -o its input": (
        lambda w: None,
        lambda w: ["import-turbo-csv", str(w / "authors.csv"), "-o", str(w / "authors.csv")],
        "this output is the input",
    ),
    "plot -o its bundle": (
        lambda w: os.link(w / "b.zip", w / "b.png"),
        lambda w: ["plot", str(w / "b.zip"), "--rtt", "20", "-o", str(w / "b.png")],
        "this output is the input",
    ),
    "replay -o its bundle": (
        lambda w: None,
        lambda w: ["replay", str(w / "b.zip"), "--trace", str(w / "t.csv"), "-o", str(w / "b.zip")],
        "this output is the input",
    ),
    "report -o its bundle (symlink)": (
        lambda w: os.symlink(w / "b.zip", w / "b.html"),
        lambda w: ["report", str(w / "b.zip"), "-o", str(w / "b.html")],
        "this output is the input",
    ),
    "simulate -o its bundle (hard link)": (
        lambda w: os.link(w / "b.zip", w / "b.png"),
        lambda w: ["simulate", str(w / "b.zip"), "--bandwidth", "10", "-o", str(w / "b.png")],
        "this output is the input",
    ),
    # 2. malformed `turbo` metadata of a profile
    "profile metadata not JSON": (
        lambda w: _edit_profile_meta(w, lambda m: b"{not json"),
        lambda w: ["build", *_profiles(w), "-o", str(w / "out.zip")],
        "'turbo' metadata: not JSON",
    ),
    "profile metadata a list": (
        lambda w: _edit_profile_meta(w, lambda m: [m]),
        lambda w: ["build", *_profiles(w), "-o", str(w / "out.zip")],
        "'turbo' metadata is a JSON list",
    ),
    "profile configurations a string": (
        lambda w: _edit_profile_meta(w, lambda m: m.update(configurations="front/ed1")),
        lambda w: ["build", *_profiles(w), "-o", str(w / "out.zip")],
        "'configurations' is a str, not a list",
    ),
    "profile configuration stages a string": (
        lambda w: _edit_profile_meta(w, lambda m: m["configurations"][0].update(stages="x")),
        lambda w: ["build", *_profiles(w), "-o", str(w / "out.zip")],
        "configuration 0: stages is not a list",
    ),
    "profile samples record missing": (
        lambda w: _edit_profile_meta(w, lambda m: m.pop("samples") and None),
        lambda w: ["build", *_profiles(w), "-o", str(w / "out.zip")],
        "'samples' does not name a sidecar",
    ),
    "profile times as strings": (
        _times_as_strings,
        lambda w: ["build", *_profiles(w), "-o", str(w / "out.zip")],
        "column p99_ms holds string, not numbers",
    ),
    # 3. silent acceptance
    "accuracy above 1": (
        lambda w: _accuracy(w, "1.5"),
        lambda w: ["build", *_profiles(w), "-o", str(w / "out.zip")],
        "outside the metric's range [0, 1]",
    ),
    "accuracy 1e300": (
        lambda w: _accuracy(w, "1e300"),
        lambda w: ["build", *_profiles(w), "-o", str(w / "out.zip")],
        "accuracy 1e+300 is outside",
    ),
    "--slo of an unknown task": (
        lambda w: None,
        lambda w: ["build", *_tables(w), "--slo", "detektion=100ms", "-o", str(w / "out.zip")],
        "--slo names unknown task detektion",
    ),
    # 6. interface
    # 3. values a command would read and trip on, or write and then refuse
    "show late_on_vehicle of numbers": (
        lambda w: _manifest(w, lambda m: m.update(late_on_vehicle=[1])),
        lambda w: ["show", str(w / "b.zip"), "--rtt", "20"],
        "manifest late_on_vehicle[0] is not an object",
    ),
    "show late_on_vehicle t_exec_ms as text": (
        lambda w: _manifest(
            w,
            lambda m: m.update(
                late_on_vehicle=[
                    {"service": "front", "config": "ed1-vehicle", "t_exec_ms": "x", "slo_ms": 1}
                ]
            ),
        ),
        lambda w: ["show", str(w / "b.zip"), "--rtt", "20"],
        "late_on_vehicle[0].t_exec_ms is not a finite number",
    ),
    "show accuracy_provenance random_weights a number": (
        lambda w: _manifest(
            w, lambda m: m.update(accuracy_provenance={"dataset": {"random_weights": 5}})
        ),
        lambda w: ["show", str(w / "b.zip"), "--rtt", "20"],
        "accuracy_provenance.dataset.random_weights is not an array",
    ),
    "allocate rtt_ms as strings": (
        lambda w: _manifest(w, lambda m: m.update(rtt_ms=[str(r) for r in m["rtt_ms"]])),
        lambda w: ["allocate", str(w / "b.zip"), "--bandwidth", "100", "--rtt", "20"],
        "manifest rtt_ms[0] is not a finite number",
    ),
    "allocate rtt_ms as booleans": (
        lambda w: _manifest(w, lambda m: m.update(rtt_ms=[False, True])),
        lambda w: ["allocate", str(w / "b.zip"), "--bandwidth", "100", "--rtt", "20"],
        "manifest rtt_ms[0] is not a finite number",
    ),
    "import-turbo-csv a 1e308 Mb size": (
        lambda w: (w / "authors.csv").write_text(
            f"{AUTHORS_HEADER}\nedd2-imgcompNone-inpcompNone,1e308,35.1\n"
        ),
        lambda w: ["import-turbo-csv", str(w / "authors.csv"), "-o", str(w / "a.parquet")],
        "bad row",
    ),
    "import-turbo-csv a 5 Mb ed1 row": (
        lambda w: (w / "authors.csv").write_text(
            f"{AUTHORS_HEADER}\nedd1-imgcompNone-inpcompNone,5.00,135.6\n"
        ),
        lambda w: ["import-turbo-csv", str(w / "authors.csv"), "-o", str(w / "a.parquet")],
        "one uncompressed row that sends bits",
    ),
    "build from a table at statistic p42": (
        lambda w: _p42(w),
        lambda w: [
            "build",
            *_flags(w, ("--config-table", "motion-configs.parquet")),
            *_flags(w, ("--accuracy", "reference-accuracy.csv")),
            "-o",
            str(w / "o.zip"),
        ],
        "statistic 'p42' is not one the toolkit computes",
    ),
    "build a service name holding a newline": (
        lambda w: (w / "reference-accuracy.csv").write_text(
            'service,config,accuracy,source\n"fr\nont",ed2,0.4,published\n'
        ),
        lambda w: ["build", *_tables(w), "-o", str(w / "o.zip")],
        "is not a name",
    ),
    "build a profile whose n is -3": (
        lambda w: _edit_stage(w, "n", -3),
        lambda w: ["build", *_profiles(w), "-o", str(w / "o.zip")],
        "n is -3, not a count",
    ),
    "build --weight inf": (
        lambda w: None,
        lambda w: ["build", *_tables(w), "--weight", "front=inf", "-o", str(w / "o.zip")],
        "finite",
    ),
    "argument error": (
        lambda w: None,
        lambda w: ["build", "--rtt"],
        "expected one argument",
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_refused(case: str, work: Path, capsys: pytest.CaptureFixture[str]) -> None:
    prepare, argv, needle = CASES[case]
    prepare(work)
    before = digests(work)
    code, err = run_main(main, argv(work), capsys)
    assert_refused(code, err, prog=f"{PROG}: error", needle=needle, folder=work, before=before)


def test_a_second_writer_is_refused(work: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = work / "out.zip"
    with output_lock(out):
        before = digests(work)
        code, err = run_main(main, ["build", *_tables(work), "-o", str(out)], capsys)
        assert_refused(
            code,
            err,
            prog=f"{PROG}: error",
            needle="another process is writing it",
            folder=work,
            before=before,
        )
    assert main(["build", *_tables(work), "--rtt", "0:10:10", "-o", str(out)]) == 0
    assert sorted(p.name for p in work.iterdir() if p.name.startswith(".")) == []


@STOPS
def test_ctrl_c_and_sigterm_write_nothing(
    work: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    stop: Callable[..., None],
    code: int,
) -> None:
    monkeypatch.setattr(curves.cli, "build", stop)
    argv = ["build", *_tables(work), "-o", str(work / "o.zip")]
    assert_stopped(
        main, argv, capsys, prog=PROG, needle="nothing was written", folder=work, code=code
    )


def test_a_service_missing_from_the_accuracy_table_is_warned_and_recorded(
    work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rear = [dict(c, service="rear") for c in CONFIGURATIONS]
    write_synthetic(work / "vehicle.parquet", "vehicle", VEHICLE_ROWS, [*CONFIGURATIONS, *rear])
    write_synthetic(work / "cloud.parquet", "cloud", CLOUD_ROWS, [*CONFIGURATIONS, *rear])
    out = work / "out.zip"
    assert main(["build", *_profiles(work), "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "services measured but not in the accuracy table, left out: rear" in err
    manifest = read_archive(out).manifest
    assert any("left out: rear" in w for w in manifest["warnings"])


class _Hostile:
    def __float__(self) -> float:
        raise RuntimeError("a reading that explodes")


@pytest.mark.parametrize(
    ("reading", "reason"),
    [
        (_Hostile(), "bandwidth is not a number"),
        (np.array("150"), "bandwidth is not a number"),
        (np.array(True), "bandwidth is not a number"),
        (np.str_("150"), "bandwidth is not a number"),
        (math.inf, "bandwidth is infinite"),
    ],
)
def test_allocate_never_raises_on_a_reading(
    reference_bundle_file: Path, reading: object, reason: str
) -> None:
    bundle = Bundle.load(reference_bundle_file)
    allocation = bundle.allocate(reading, 20.0)  # type: ignore[arg-type]
    assert allocation.fallback is not None and allocation.fallback.startswith(reason)
    assert bundle.allocate(100.0, _Hostile()).fallback == "RTT is not a number"  # type: ignore[arg-type]


def test_a_finite_huge_bandwidth_is_not_taken_for_infinite(reference_bundle_file: Path) -> None:
    """1e308 Mbps overflows in bit/s: it is allocated as the huge finite budget it is (as
    `allocate` does any), not refused as "infinite"."""
    bundle = Bundle.load(reference_bundle_file)
    huge = bundle.allocate(1e308, 20.0)
    assert huge.fallback is None and math.isfinite(huge.bandwidth_bps)
    assert huge.utility == bundle.allocate(1e9, 20.0).utility


def _compile_lines(services: int) -> int:
    """Lines of curves/compile.py run to compile `services` services of two configurations
    each (one RTT): a count of the work, which no machine's load changes."""
    from curves.compile import Settings, compile_rows
    from formats.tables import AccuracyRow, ConfigRow

    rows, accuracies = [], []
    for i in range(services):
        name = f"s{i}"
        rows += [
            ConfigRow("detection", "ed1-vehicle", "ed1", "vehicle", 0.0, 100.0, "p99", service=name,
                      source="test"),
            ConfigRow("detection", "ed4-input-png", "ed4", "cloud", 1e6, 50.0, "p99", service=name,
                      placement="input", codec="png", source="test"),
        ]  # fmt: skip
        accuracies += [
            AccuracyRow(name, "ed1", 0.3, "assumed"),
            AccuracyRow(name, "ed4", 0.5, "assumed"),
        ]
    compile_file = sys.modules["curves.compile"].__file__
    count = 0

    def tracer(frame: Any, event: str, arg: Any) -> Any:
        nonlocal count
        if frame.f_code.co_filename != compile_file:
            return None
        if event == "line":
            count += 1
        return tracer

    sys.settrace(tracer)
    try:
        compile_rows(rows, accuracies, Settings(rtt_ms=(0.0,)))
    finally:
        sys.settrace(None)
    return count


def test_build_work_grows_linearly_with_the_configurations() -> None:
    """A profile listing 28,000 configurations took 103 s to build: the compiler matched every
    service against every row. Twice the services (and rows) now cost twice the work, counted
    in lines run, not timed."""
    small, large = _compile_lines(150), _compile_lines(300)
    assert large < 2.2 * small, (small, large)
