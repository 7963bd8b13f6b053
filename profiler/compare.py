"""Comparing two stored profiles, as pytest-benchmark's `compare` does for its runs: per stage
and per configuration, each statistic on both sides and its change, and thresholds
(`--fail-on COLUMN:+5%`) that a change may cross, so a model or preprocessing change can gate
CI. Reads profiles through `formats.profile`; measures nothing, imports no torch.

A configuration's row per side is its stages' statistic summed, as t_exec adds up
(`formats.profile.side_totals`). A value present on one side only (a stage or configuration
one profile lacks, a null bound) crosses every threshold on its column: something the gate
watched is no longer measured, or newly is.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from formats.profile import BITS_COLUMNS, SIDES, SIZE_OPS, STAGE_SCHEMA, Profile, side_totals

TIME_COLUMNS = tuple(name for name in STAGE_SCHEMA.names if name.endswith("_ms"))
"""The stage table's statistics in ms (docs/profile-format.md)."""
STAGE_COLUMNS = ("n", *TIME_COLUMNS, *BITS_COLUMNS)
"""The profile columns compared per stage row (timed rows: n and times; size rows: n, bits)."""
CONFIG_COLUMNS = tuple(c for c in TIME_COLUMNS if c != "std_ms")
"""Per configuration and side, the stage statistics that add up (spreads do not)."""
SHOWN = {"time": ("p50_ms", "p99_ms", "p99_upper_ms"), "size": ("bits_p99",)}
"""What the text table shows besides the thresholds' columns."""

_SPEC = re.compile(
    r"^(?P<column>[a-z0-9_]+):(?P<sign>[+-]?)(?P<limit>[0-9.]+(?:e-?[0-9]+)?)(?P<pct>%?)$"
)


class CompareError(ValueError):
    """A threshold that cannot be read; the CLI prints it on one line and exits 2."""


@dataclass(frozen=True)
class Threshold:
    """`COLUMN:+N%` (an increase of more than N% of A's value crosses it), `-N%` (a decrease),
    `N%` (either); without `%`, N in the column's unit (ms, bits, samples)."""

    column: str
    limit: float
    relative: bool
    direction: int  # +1 increases, -1 decreases, 0 either
    text: str

    @classmethod
    def parse(cls, text: str) -> Threshold:
        match = _SPEC.match(text.strip())
        if match is None:
            raise CompareError(
                f"--fail-on {text!r}: expected COLUMN:+N% (or -N%, N%, or N in the column's "
                "unit), e.g. p99_upper_ms:+5%"
            )
        column = match["column"]
        if column not in STAGE_COLUMNS:
            raise CompareError(
                f"--fail-on {text!r}: {column} is not a compared profile column "
                f"({', '.join(STAGE_COLUMNS)})"
            )
        try:
            limit = float(match["limit"])
        except ValueError:
            raise CompareError(f"--fail-on {text!r}: {match['limit']!r} is not a number") from None
        if not math.isfinite(limit):
            raise CompareError(f"--fail-on {text!r}: the limit must be finite")
        direction = {"+": 1, "-": -1, "": 0}[match["sign"]]
        return cls(column, limit, bool(match["pct"]), direction, text.strip())

    def crossed(self, change: Change) -> bool:
        """Whether `change` goes past the limit in the watched direction; a value on one side
        only always does, a value on neither never."""
        if change.a is None and change.b is None:
            return False
        if change.a is None or change.b is None:
            return True
        delta = change.b - change.a
        if self.relative:
            if change.a == 0:
                excess = math.inf if delta != 0 else 0.0
            else:
                excess = 100.0 * delta / abs(change.a)
        else:
            excess = delta
        if self.direction == 0:
            return abs(excess) > self.limit
        return self.direction * excess > self.limit


@dataclass(frozen=True)
class Change:
    """One statistic on both sides (None: not in that profile)."""

    a: float | None
    b: float | None

    @property
    def delta(self) -> float | None:
        return None if self.a is None or self.b is None else self.b - self.a

    @property
    def relative(self) -> float | None:
        """(B - A) / |A|; 0 when both are 0, None when undefined (A is 0 or a side is null)."""
        if self.a is None or self.b is None:
            return None
        if self.a == 0:
            return 0.0 if self.b == 0 else None
        return (self.b - self.a) / abs(self.a)

    def to_dict(self) -> dict[str, float | None]:
        return {"a": self.a, "b": self.b, "change": self.delta, "relative": self.relative}


@dataclass(frozen=True)
class Row:
    """A stage (`side` None) or a configuration's side, with its compared columns."""

    kind: str  # "time" or "size" for stages, "configuration"
    key: str  # stage id, or SERVICE/CONFIG
    side: str | None
    columns: Mapping[str, Change]

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.key,
            **({} if self.side is None else {"side": self.side}),
            "columns": {name: c.to_dict() for name, c in self.columns.items()},
        }


@dataclass(frozen=True)
class Crossing:
    row: Row
    threshold: Threshold

    def to_dict(self) -> dict[str, Any]:
        change = self.row.columns[self.threshold.column]
        return {
            "threshold": self.threshold.text,
            "id": self.row.key,
            "side": self.row.side,
            **change.to_dict(),
        }


@dataclass(frozen=True)
class Comparison:
    a: Profile
    b: Profile
    stages: tuple[Row, ...]
    configurations: tuple[Row, ...]
    thresholds: tuple[Threshold, ...]

    @property
    def crossings(self) -> list[Crossing]:
        return [
            Crossing(row, t)
            for row in (*self.stages, *self.configurations)
            for t in self.thresholds
            if t.column in row.columns and t.crossed(row.columns[t.column])
        ]

    def to_dict(self) -> dict[str, Any]:
        """The `--json` answer (docs/profile-format.md, Comparing profiles)."""
        return {
            "a": _describe(self.a),
            "b": _describe(self.b),
            "thresholds": [t.text for t in self.thresholds],
            "crossed": [c.to_dict() for c in self.crossings],
            "stages": [r.to_dict() for r in self.stages],
            "configurations": [r.to_dict() for r in self.configurations],
        }


def _describe(profile: Profile) -> dict[str, Any]:
    device = profile.meta.get("device")
    return {
        "path": profile.path,
        "device": device.get("class") if isinstance(device, dict) else None,
        "role": profile.meta.get("role"),
        "created": profile.meta.get("created"),
    }


def _value(row: Mapping[str, Any] | None, column: str) -> float | None:
    value = None if row is None else row.get(column)
    return None if value is None else float(value)


def _union(first: Iterable[str], second: Iterable[str]) -> list[str]:
    return list(dict.fromkeys([*first, *second]))


def _stage_rows(a: Profile, b: Profile) -> list[Row]:
    rows = []
    for sid in _union(a.stages, b.stages):
        ra, rb = a.stages.get(sid), b.stages.get(sid)
        op = (ra or rb or {}).get("op")
        kind = "size" if op in SIZE_OPS else "time"
        names = ("n", *(BITS_COLUMNS if kind == "size" else TIME_COLUMNS))
        rows.append(Row(kind, sid, None, {c: Change(_value(ra, c), _value(rb, c)) for c in names}))
    return rows


def _by_key(profile: Profile) -> dict[str, Mapping[str, Any]]:
    return {f"{c['service']}/{c['config']}": c for c in profile.configurations}


def _config_rows(a: Profile, b: Profile) -> list[Row]:
    ca, cb = _by_key(a), _by_key(b)
    rows = []
    for key in _union(ca, cb):
        sides = [
            side
            for side in SIDES
            if any(
                ref["side"] == side for c in (ca.get(key), cb.get(key)) if c for ref in c["stages"]
            )
        ]
        for side in sides:
            columns = {
                col: Change(
                    *(_total(p, confs.get(key), col, side) for p, confs in ((a, ca), (b, cb)))
                )
                for col in CONFIG_COLUMNS
            }
            rows.append(Row("configuration", key, side, columns))
    return rows


def _total(
    profile: Profile, configuration: Mapping[str, Any] | None, column: str, side: str
) -> float | None:
    if configuration is None:
        return None
    return side_totals(profile.stages, configuration, column)[side]


def compare(a: Profile, b: Profile, thresholds: Sequence[Threshold] = ()) -> Comparison:
    """Every stage and configuration of either profile, B against A."""
    return Comparison(a, b, tuple(_stage_rows(a, b)), tuple(_config_rows(a, b)), tuple(thresholds))


# --- the text table --------------------------------------------------------------------


def _number(value: float | None, column: str) -> str:
    if value is None:
        return "-"
    if column == "n":
        return f"{value:.0f}"
    if column.startswith("bits"):
        return f"{value / 1e6:.3f}M"
    return f"{value:.3f}"


def _percent(change: Change) -> str:
    if change.a is None and change.b is None:
        return "-"
    if change.a is None or change.b is None:
        return "one side"
    relative = change.relative
    if relative is None:
        return "from 0"
    return f"{100 * relative:+.1f}%"


def _table(
    title: str, rows: Sequence[Row], columns: Sequence[str], marks: Mapping[int, str]
) -> list[str]:
    shown = [c for c in columns if any(c in r.columns for r in rows)]
    if not rows or not shown:
        return []
    width = max(len("id"), *(len(_label(r)) for r in rows))
    head = f"{'id':<{width}}" + "".join(f"  {c + ' A':>13} {'B':>11} {'change':>9}" for c in shown)
    lines = ["", title, head]
    for r in rows:
        cells = ""
        for c in shown:
            ch = r.columns.get(c, Change(None, None))
            cells += f"  {_number(ch.a, c):>13} {_number(ch.b, c):>11} {_percent(ch):>9}"
        lines.append((f"{_label(r):<{width}}" + cells + marks.get(id(r), "")).rstrip())
    return lines


def _label(row: Row) -> str:
    return row.key if row.side is None else f"{row.key} ({row.side})"


def format_comparison(comparison: Comparison) -> str:
    """The comparison as a person reads it: stages, sizes, configurations, then the verdict."""
    crossings = comparison.crossings
    marks: dict[int, str] = {}
    for c in crossings:
        marks[id(c.row)] = marks.get(id(c.row), "  <-") + f" {c.threshold.text}"
    watched = [t.column for t in comparison.thresholds]
    times = [r for r in comparison.stages if r.kind == "time"]
    sizes = [r for r in comparison.stages if r.kind == "size"]
    a, b = comparison.a, comparison.b
    lines = [f"A: {a.path} ({_origin(a)})", f"B: {b.path} ({_origin(b)})"]
    lines += _table("stages [ms]", times, _union(SHOWN["time"], watched), marks)
    lines += _table(
        "payloads and results [Mbit per frame]", sizes, _union(SHOWN["size"], watched), marks
    )
    lines += _table(
        "configurations: stages summed per side [ms]",
        comparison.configurations,
        _union(SHOWN["time"], watched),
        marks,
    )
    lines.append("")
    if not comparison.thresholds:
        lines.append("no --fail-on thresholds: nothing to cross")
    elif crossings:
        lines.append(
            f"{len(crossings)} changes cross "
            + ", ".join(dict.fromkeys(c.threshold.text for c in crossings))
        )
    else:
        lines.append("no change crosses " + ", ".join(t.text for t in comparison.thresholds))
    return "\n".join(lines)


def _origin(profile: Profile) -> str:
    d = _describe(profile)
    return f"device {d['device']}, role {d['role']}, created {d['created']}"
