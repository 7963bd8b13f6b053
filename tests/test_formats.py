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
