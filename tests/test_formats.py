"""The formats layer: the artifact header and the one `turbo` metadata reader."""

from __future__ import annotations

import socket
import subprocess
import sys
import types
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from formats.errors import FormatError
from formats.header import header
from formats.metadata import read_metadata, with_metadata


def test_header_records_the_machine_without_its_name(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delitem(sys.modules, "torch", raising=False)
    fields = header("profile", "1.2.0")
    assert fields["kind"] == "profile" and fields["schema_version"] == "1.2.0"
    machine = fields["machine"]
    assert {"platform", "machine", "processor", "python"} <= set(machine)
    assert set(machine["libraries"]) == {"numpy", "pyarrow"}
    assert socket.gethostname() not in repr(fields)
    monkeypatch.setitem(sys.modules, "torch", types.SimpleNamespace(__version__="9.9"))
    assert header("profile", "1.2.0")["machine"]["libraries"]["torch"] == "9.9"


def test_formats_import_no_torch() -> None:
    code = (
        "import formats.bundle, formats.profile, formats.tables, sys; print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_metadata_round_trip_and_checks(tmp_path: Path) -> None:
    path = tmp_path / "t.parquet"
    pq.write_table(with_metadata(pa.table({"x": [1]}), header("thing", "1.4.0")), path)
    assert read_metadata(path, "thing", "1.0.0")["schema_version"] == "1.4.0"
    with pytest.raises(FormatError, match="expected 'other'"):
        read_metadata(path, "other")
    with pytest.raises(FormatError, match="unknown major"):
        read_metadata(path, "thing", "2.0.0")
    pq.write_table(pa.table({"x": [1]}), path)
    assert read_metadata(path, required=False) == {}
    with pytest.raises(FormatError, match=f"{path}: no 'turbo' metadata"):
        read_metadata(path, "thing")


# --- outputs: never an input, one writer, atomic with the real name -----------------------


def test_an_output_is_refused_when_it_is_an_input(tmp_path: Path) -> None:
    import os

    from formats.outputs import refuse_overwriting_inputs, same_file

    source = tmp_path / "in.csv"
    source.write_text("x\n")
    os.symlink(source, tmp_path / "sym.csv")
    os.link(source, tmp_path / "hard.csv")
    for alias in ("in.csv", "sym.csv", "hard.csv", "sub/../in.csv"):
        assert same_file(tmp_path / alias, source)
        with pytest.raises(FormatError, match="this output is the input"):
            refuse_overwriting_inputs([tmp_path / alias], [None, source])
    assert not same_file(tmp_path / "new.csv", source)
    refuse_overwriting_inputs([tmp_path / "new.csv"], [source, None])


def test_a_second_writer_is_refused_and_the_lock_goes(tmp_path: Path) -> None:
    from formats.outputs import lock_path, output_lock

    out = tmp_path / "b.zip"
    with output_lock(out):
        assert lock_path(out).exists()
        code = (
            "import sys; from formats.outputs import output_lock\n"
            "try:\n    output_lock(sys.argv[1]).__enter__()\n"
            "except ValueError as e:\n    print(e)"
        )
        other = subprocess.run(
            [sys.executable, "-c", code, str(out)], capture_output=True, text=True, check=True
        )
        assert "another process is writing it" in other.stdout
    assert not lock_path(out).exists()
    with output_lock(out):  # free again
        pass


def test_atomic_output_names_the_output_in_a_full_disk_error(tmp_path: Path) -> None:
    import errno

    from formats.atomic import atomic_output

    out = tmp_path / "p.parquet"
    with pytest.raises(OSError) as raised, atomic_output(out) as tmp:
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp))
    assert raised.value.filename == str(out) and raised.value.errno == errno.ENOSPC
    assert list(tmp_path.iterdir()) == []


def test_stale_temporaries_of_dead_writers_go_live_ones_stay(tmp_path: Path) -> None:
    import fcntl
    import os

    from formats.atomic import atomic_output

    out = tmp_path / "t.parquet"
    dead = tmp_path / ".t.parquet.abcd1234.tmp"  # a killed run's
    dead.write_bytes(b"half")
    live = tmp_path / ".t.parquet.live5678.tmp"  # a writer still at work holds its lock
    live.write_bytes(b"busy")
    other = tmp_path / ".other.parquet.abcd1234.tmp"  # not ours to remove
    other.write_bytes(b"x")
    fd = os.open(live, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        with atomic_output(out) as tmp:
            tmp.write_bytes(b"new")
    finally:
        os.close(fd)
    assert out.read_bytes() == b"new"
    assert not dead.exists() and live.exists() and other.exists()


def test_a_full_disk_at_the_profile_leaves_the_old_pair(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import errno

    from formats import atomic
    from formats.profile import (
        SAMPLE_SCHEMA,
        STAGE_SCHEMA,
        read_profile,
        sidecar_files,
        write_profile,
    )

    out = tmp_path / "p.parquet"
    samples = SAMPLE_SCHEMA.empty_table()
    write_profile(out, STAGE_SCHEMA.empty_table(), samples, {"role": "all", "run": 1})
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}

    def disk_full(tmp: Path, target: Path) -> None:
        if target == out:
            raise OSError(errno.ENOSPC, "No space left on device", str(tmp))

    monkeypatch.setattr(atomic, "BEFORE_RENAME", [disk_full])
    with pytest.raises(OSError) as raised:
        write_profile(out, STAGE_SCHEMA.empty_table(), samples, {"role": "all", "run": 2})
    assert raised.value.filename == str(out)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    assert read_profile(out).meta["run"] == 1 and len(sidecar_files(out)) == 1
