"""Reading Parquet and CSV tables fully checked, and column kinds: a reader refuses a column of
another kind than its schema's (numbers stored as strings), whatever the type's width."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from formats.errors import FormatError


def kind_of(data_type: pa.DataType) -> str:
    """string, number, bool or other: what a column may hold, whatever its width."""
    if pa.types.is_dictionary(data_type):
        data_type = data_type.value_type
    if pa.types.is_string(data_type) or pa.types.is_large_string(data_type):
        return "string"
    if pa.types.is_boolean(data_type):
        return "bool"
    if pa.types.is_integer(data_type) or pa.types.is_floating(data_type):
        return "number"
    return "other"


def check_types(path: str | Path, arrow: pa.Table, schema: pa.Schema) -> None:
    """Refuse a column whose values are of another kind than the schema's (e.g. accuracies
    stored as strings); a column of nulls only is fine."""
    for field_ in schema:
        if field_.name not in arrow.column_names:
            continue
        found = arrow.schema.field(field_.name).type
        want = kind_of(field_.type)
        if not pa.types.is_null(found) and kind_of(found) != want:
            raise FormatError(f"{path}: column {field_.name} holds {found}, not {want}s")


def read_table(path: str | Path) -> pa.Table:
    """A Parquet file's table, fully validated (strings that are not UTF-8, offsets out of
    range: a flipped bit Parquet's checks let through); FormatError naming the file if not."""
    try:
        table = pq.read_table(path)
        table.validate(full=True)
    except (OSError, pa.ArrowException, UnicodeDecodeError) as exc:  # names not UTF-8 too
        raise FormatError(f"{path}: not a readable Parquet file ({exc})") from None
    return table


def read_csv(path: str | Path, types: Mapping[str, pa.DataType]) -> pa.Table:
    """A CSV file's table with `types` for the named columns, its text checked to be UTF-8
    (the CSV reader does not); FormatError naming the file if it cannot be read."""
    try:
        table = pacsv.read_csv(path, convert_options=pacsv.ConvertOptions(column_types=types))
        table.validate(full=True)
    except (OSError, pa.ArrowException, UnicodeDecodeError) as exc:  # a header not UTF-8
        raise FormatError(f"{path}: not a readable CSV table ({exc})") from None
    return table
