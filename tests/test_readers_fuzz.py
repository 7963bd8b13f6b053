"""The readers of profiles, configuration and accuracy tables, bundles, catalogs, and the
evaluator's COCO datasets, detections, shards and per-frame tables, fed random truncations,
bit flips, type substitutions and deep nesting of valid files: every outcome is a valid
object or the project's error (FormatError, BundleError, EvalInputError, CatalogError),
never another exception."""

from __future__ import annotations

import contextlib
import json
import shutil
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from bundle_files import rewrite
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_compile import CLOUD_ROWS, CONFIGURATIONS, VEHICLE_ROWS, write_synthetic

from curves.bundle import Bundle
from curves.errors import BundleError
from evaluator.datasets import load_coco
from evaluator.errors import EvalInputError
from evaluator.results import read_perframe, read_shard
from evaluator.scoring import read_results_json
from formats.documents import load_json
from formats.errors import FormatError
from formats.metadata import METADATA_KEY
from formats.profile import read_profile
from formats.tables import read_accuracy_table, read_config_table
from models.catalog import CatalogError, load_catalog

REFERENCE = Path(__file__).resolve().parents[1] / "artifacts" / "reference"
TINY_CATALOG = Path(__file__).parent / "data" / "tiny_catalog.toml"
PROJECT_ERRORS = (FormatError, BundleError, EvalInputError, CatalogError)
FUZZ = settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=6),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3)
    ),
    max_leaves=6,
)
"""What a substituted value may be: any JSON, of any type."""


def _read_profile_fully(path: Path) -> object:
    profile = read_profile(path)
    return profile.samples()


def _read_bundle(path: Path) -> object:
    """Load and verify, then read what every command reads of the manifest (`show`'s
    provenance and late floors too): what loads must not raise later."""
    bundle = Bundle.load(path)
    bundle.verify()
    bundle.show(20.0)
    bundle.accuracy_provenance()
    return bundle.allocate(100.0, 20.0)


def _read_detections(path: Path) -> object:
    return read_results_json(str(path), load_json(path.read_bytes(), str(path)))


READERS: dict[str, tuple[str, Callable[[Path], object]]] = {
    "profile": ("vehicle.parquet", _read_profile_fully),
    "config-table": ("motion-configs.parquet", read_config_table),
    "accuracy-csv": ("reference-accuracy.csv", read_accuracy_table),
    "accuracy-parquet": ("accuracy.parquet", read_accuracy_table),
    "bundle": ("b.zip", _read_bundle),
    "catalog": ("tiny_catalog.toml", load_catalog),
    "coco": ("annotations.json", load_coco),
    "detections": ("dets.json", _read_detections),
    "shard": ("shard/frames.parquet", lambda p: read_shard(p.parent)),
    "per-frame": ("acc.frames.parquet", read_perframe),
}
JSON_FILES = ("coco", "detections")


@pytest.fixture(scope="module")
def originals(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One valid file of each kind."""
    from curves.cli import main

    folder = tmp_path_factory.mktemp("valid")
    write_synthetic(folder / "vehicle.parquet", "vehicle", VEHICLE_ROWS, CONFIGURATIONS)
    write_synthetic(folder / "cloud.parquet", "cloud", CLOUD_ROWS, CONFIGURATIONS)
    shutil.copy(REFERENCE / "motion-configs.parquet", folder)
    shutil.copy(REFERENCE / "reference-accuracy.csv", folder)
    accuracy = pa.csv.read_csv(folder / "reference-accuracy.csv")
    pq.write_table(accuracy, folder / "accuracy.parquet")
    argv = ["build", "--config-table", str(REFERENCE / "turbo-authors-configs.parquet")]
    argv += ["--config-table", str(folder / "motion-configs.parquet"), "--accuracy"]
    argv += [
        str(folder / "reference-accuracy.csv"),
        "--rtt",
        "0:100:50",
        "-o",
        str(folder / "b.zip"),
    ]
    assert main(argv) == 0
    shutil.copy(TINY_CATALOG, folder)
    _evaluated(folder)
    for _, (name, read) in READERS.items():
        read(folder / name)  # valid as made
    return folder


def _evaluated(folder: Path) -> None:
    """A COCO dataset, its ground truth as detections, a shard and a per-frame table."""
    from eval_fakes import results_json, simple_boxes, truth_results, write_coco

    from evaluator.cli import main

    ann = write_coco(folder, simple_boxes(2))
    results_json(folder / "dets.json", truth_results(ann))
    run = ["--dataset", str(ann), "--detections", f"ed4-input-jpeg90={folder / 'dets.json'}"]
    assert main([*run, "-o", str(folder / "acc.parquet")]) == 0
    assert main([*run, "--shard", "0/1", "-o", str(folder / "shards")]) == 0
    (folder / "shards" / "shard-00000-of-00001").rename(folder / "shard")
    (folder / "shards").rmdir()


def _outcome(read: Callable[[Path], object], path: Path) -> None:
    with contextlib.suppress(PROJECT_ERRORS):
        read(path)


def _copy(originals: Path, folder: Path) -> None:
    shutil.copytree(originals, folder, dirs_exist_ok=True)


@pytest.mark.parametrize("kind", list(READERS))
@FUZZ
@given(cut=st.floats(0.0, 1.0))
def test_truncations(
    kind: str, originals: Path, tmp_path_factory: pytest.TempPathFactory, cut: float
) -> None:
    folder = tmp_path_factory.mktemp("cut")
    _copy(originals, folder)
    name, read = READERS[kind]
    data = (folder / name).read_bytes()
    (folder / name).write_bytes(data[: int(len(data) * cut)])
    _outcome(read, folder / name)


@pytest.mark.parametrize("kind", list(READERS))
@FUZZ
@given(
    flips=st.lists(
        st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(0, 7)), min_size=1, max_size=6
    ),
    near_end=st.booleans(),
)
def test_bit_flips(
    kind: str,
    originals: Path,
    tmp_path_factory: pytest.TempPathFactory,
    flips: list[tuple[float, int]],
    near_end: bool,
) -> None:
    """Flips anywhere, or in the last 4 KiB (a Parquet footer and its `turbo` JSON, a zip's
    directory), where they reach the metadata instead of breaking the file at once."""
    folder = tmp_path_factory.mktemp("flip")
    _copy(originals, folder)
    name, read = READERS[kind]
    data = bytearray((folder / name).read_bytes())
    start = max(0, len(data) - 4096) if near_end else 0
    for where, bit in flips:
        data[start + int((len(data) - start) * where)] ^= 1 << bit
    (folder / name).write_bytes(bytes(data))
    _outcome(read, folder / name)


def _paths(value: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every key path into a JSON value."""
    found = [prefix] if prefix else []
    if isinstance(value, dict):
        for k, v in value.items():
            found += _paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value[:3]):
            found += _paths(v, (*prefix, i))
    return found


def _substitute(doc: Any, path: tuple[Any, ...], value: Any) -> None:
    for key in path[:-1]:
        doc = doc[key]
    doc[path[-1]] = value


def _substituted_metadata(path: Path, pick: int, value: Any) -> None:
    table = pq.read_table(path)
    meta = json.loads(table.schema.metadata[METADATA_KEY])
    paths = _paths(meta)
    _substitute(meta, paths[pick % len(paths)], value)
    pq.write_table(table.replace_schema_metadata({METADATA_KEY: json.dumps(meta)}), path)


COLUMN_TYPES = [pa.string(), pa.bool_(), pa.int8(), pa.float32(), pa.null()]


def _substituted_column(path: Path, pick: int, to: pa.DataType) -> None:
    table = pq.read_table(path)
    i = pick % table.num_columns
    name = table.column_names[i]
    try:
        column = table[name].cast(to)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        column = pa.nulls(table.num_rows, to)
    pq.write_table(table.set_column(i, name, column), path)


def _substituted_manifest(path: Path, pick: int, value: Any) -> None:
    def change(members: dict[str, bytes]) -> None:
        manifest = json.loads(members["manifest.json"])
        paths = _paths(manifest)
        _substitute(manifest, paths[pick % len(paths)], value)
        members["manifest.json"] = json.dumps(manifest).encode()

    rewrite(path, path.with_name("edited.zip"), change)
    path.with_name("edited.zip").replace(path)


def _substituted_toml(path: Path, pick: int, value: Any) -> None:
    """A catalog line's value replaced by `value` in TOML (null, which TOML lacks, drops the
    line's value altogether)."""
    lines = path.read_text().splitlines()
    settings = [i for i, line in enumerate(lines) if " = " in line]
    i = settings[pick % len(settings)]
    text = "" if value is None else json.dumps(value)
    lines[i] = f"{lines[i].split(' = ')[0]} = {text}"
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("kind", list(READERS))
@FUZZ
@given(
    pick=st.integers(0, 10_000),
    value=JSON_VALUES,
    to=st.sampled_from(COLUMN_TYPES),
    column=st.booleans(),
)
def test_type_substitutions(
    kind: str,
    originals: Path,
    tmp_path_factory: pytest.TempPathFactory,
    pick: int,
    value: Any,
    to: pa.DataType,
    column: bool,
) -> None:
    """A metadata value (or manifest value) replaced by JSON of any type, or a column by one
    of another type."""
    folder = tmp_path_factory.mktemp("sub")
    _copy(originals, folder)
    name, read = READERS[kind]
    path = folder / name
    if kind == "bundle":
        with zipfile.ZipFile(path) as archive:
            assert "manifest.json" in archive.namelist()
        _substituted_manifest(path, pick, value)
    elif kind in JSON_FILES:
        doc = json.loads(path.read_text())
        paths = _paths(doc)
        _substitute(doc, paths[pick % len(paths)], value)
        path.write_text(json.dumps(doc))
    elif kind == "catalog":
        _substituted_toml(path, pick, value)
    elif kind == "accuracy-csv":
        table = pa.csv.read_csv(path)
        i = pick % table.num_columns
        text = json.dumps(value)
        table = table.set_column(i, table.column_names[i], pa.array([text] * table.num_rows))
        pa.csv.write_csv(table, path)
    elif column or kind == "accuracy-parquet":
        _substituted_column(path, pick, to)
    else:
        _substituted_metadata(path, pick, value)
    _outcome(read, path)


DEEP = "[" * 100_000 + "]" * 100_000


def _nested(kind: str, path: Path) -> None:
    """The file's JSON or TOML (for Parquet its `turbo` metadata, for a bundle its manifest)
    nested 100,000 deep."""
    if kind == "bundle":

        def change(members: dict[str, bytes]) -> None:
            members["manifest.json"] = DEEP.encode()

        rewrite(path, path.with_name("edited.zip"), change)
        path.with_name("edited.zip").replace(path)
    elif kind == "catalog":
        path.write_text(path.read_text() + f"\n[extra]\nx = {DEEP}\n")
    elif kind in JSON_FILES:
        path.write_text(DEEP)
    elif kind == "accuracy-csv":
        path.write_text(f"service,config,accuracy,source\nfront,ed1,{DEEP},published\n")
    else:
        table = pq.read_table(path)
        pq.write_table(table.replace_schema_metadata({METADATA_KEY: DEEP}), path)


@pytest.mark.parametrize("kind", list(READERS))
def test_deep_nesting_is_refused_in_one_line(kind: str, originals: Path, tmp_path: Path) -> None:
    """JSON or TOML nested 100,000 deep is one error naming the file (formats.documents), not
    a RecursionError in the parser or later in whatever walks what it parsed."""
    _copy(originals, tmp_path)
    name, read = READERS[kind]
    _nested(kind, tmp_path / name)
    with pytest.raises(PROJECT_ERRORS) as error:
        read(tmp_path / name)
    message = str(error.value)
    assert "\n" not in message and str(tmp_path) in message
    if kind != "accuracy-csv":  # a CSV cell is text, not nested
        assert "nested deeper than 64 arrays or objects" in message
