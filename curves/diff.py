"""What changed between two bundles (`turbo-curves diff`), as pytest-benchmark's `compare`
does for two benchmark runs: the settings and provenance in the manifests, the services and
configurations, each service's steps at each compared RTT (gained, lost, b_c moved) and the
allocations on a bandwidth grid.

Pure functions over two loaded bundles, through the `Bundle` API only (manifest,
configurations, `curves`, `allocate`, `window_table`); docs/diff-format.md specifies the
JSON and the exit codes.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from curves.allocate import Allocation
from curves.bundle import Bundle
from curves.utility import UTILITY_TOL, ServiceCurve, UtilityStep

SETTINGS = (
    "format",
    "schema_version",
    "statistic",
    "charge_download",
    "slo_ms",
    "rtt_ms",
    "late_fallback",
    "frontier",
    "services",
    "windows",
)
"""Manifest keys that decide the curves or the allocations: any change is a difference."""
PROVENANCE = (
    "toolkit",
    "machine",
    "inputs",
    "accuracy_provenance",
    "weak_rows",
    "excluded",
    "late_on_vehicle",
    "warnings",
    "units",
)
"""Manifest keys that say where the curves came from: reported, but alone not a difference
(`created` differs between any two builds and `members` whenever anything does: left out)."""
CONFIG_FIELDS = (
    "task",
    "model",
    "side",
    "placement",
    "codec",
    "lossless",
    "size_bits",
    "t_exec_ms",
    "t_vehicle_ms",
    "t_cloud_ms",
    "output_bits",
    "statistic",
    "accuracy",
    "accuracy_source",
)
"""The `configurations.parquet` columns compared per (service, config): what the curves are
computed from (`source` and `accuracy_note` are prose provenance, not compared)."""
WINDOWS_MEMBER = "windows.parquet"
DEFAULT_BANDWIDTH = "0:1000:5"
"""Mbps: the allocation grid of `diff` when none is given (simulate's default)."""


@dataclass(frozen=True)
class Change:
    """A manifest key (or the windows member) whose value differs: A's and B's."""

    key: str
    a: Any
    b: Any


@dataclass(frozen=True)
class FieldChange:
    """One compared column of one configuration that differs."""

    service: str
    config: str
    field: str
    a: Any
    b: Any


@dataclass(frozen=True)
class Step:
    config: str
    bandwidth_bps: float
    accuracy: float
    utility: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "config": self.config,
            "bandwidth_mbps": self.bandwidth_bps / 1e6,
            "accuracy": self.accuracy,
            "utility": self.utility,
        }


@dataclass(frozen=True)
class StepMove:
    """A configuration that is a step in both bundles, at another b_c, accuracy or utility."""

    config: str
    a: Step
    b: Step

    @property
    def bandwidth_change(self) -> float | None:
        """B's b_c relative to A's, minus 1 (None when A's is 0)."""
        a, b = self.a.bandwidth_bps, self.b.bandwidth_bps
        return None if a == 0.0 else b / a - 1.0

    def to_dict(self) -> dict[str, Any]:
        return {"config": self.config, "a": self.a.to_dict(), "b": self.b.to_dict()}


@dataclass(frozen=True)
class StepChanges:
    """One service's staircase at one compared RTT: the steps only B has (gained), only A
    has (lost), and those in both that moved."""

    rtt_ms: float
    service: str
    gained: tuple[Step, ...]
    lost: tuple[Step, ...]
    moved: tuple[StepMove, ...]

    def to_dict(self) -> dict[str, Any]:
        return {
            "rtt_ms": self.rtt_ms,
            "service": self.service,
            "gained": [s.to_dict() for s in self.gained],
            "lost": [s.to_dict() for s in self.lost],
            "moved": [m.to_dict() for m in self.moved],
        }


@dataclass(frozen=True)
class AllocationChange:
    """A (RTT, bandwidth) point where the two bundles allocate differently: the services
    whose configuration differs (A's, B's), and each allocation's utility and mean accuracy
    (over its own services)."""

    rtt_ms: float
    bandwidth_mbps: float
    services: tuple[tuple[str, str, str], ...]
    a_utility: float
    b_utility: float
    a_mean_accuracy: float
    b_mean_accuracy: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "rtt_ms": self.rtt_ms,
            "bandwidth_mbps": self.bandwidth_mbps,
            "services": [{"service": s, "a": a, "b": b} for s, a, b in self.services],
            "a": {"utility": self.a_utility, "mean_accuracy": self.a_mean_accuracy},
            "b": {"utility": self.b_utility, "mean_accuracy": self.b_mean_accuracy},
        }


@dataclass(frozen=True)
class BundleDiff:
    """Everything `turbo-curves diff` reports; `differs` decides its exit code."""

    a: tuple[str, str]
    """A's (path, bundle ID); `b` likewise."""
    b: tuple[str, str]
    settings: tuple[Change, ...]
    provenance: tuple[Change, ...]
    services_only_a: tuple[str, ...]
    services_only_b: tuple[str, ...]
    configs_only_a: tuple[tuple[str, str], ...]
    configs_only_b: tuple[tuple[str, str], ...]
    configs_changed: tuple[FieldChange, ...]
    rtts_ms: tuple[float, ...]
    """The RTTs compared (steps and allocations)."""
    steps: tuple[StepChanges, ...]
    bandwidths_mbps: tuple[float, ...]
    allocations: tuple[AllocationChange, ...]

    @property
    def identical(self) -> bool:
        """The same manifest bytes (bundle ID), hence the same bundle."""
        return self.a[1] == self.b[1]

    @property
    def differs(self) -> bool:
        """Whether the curves differ: settings, services, configurations, steps or
        allocations (provenance alone does not count)."""
        return bool(
            self.settings
            or self.services_only_a
            or self.services_only_b
            or self.configs_only_a
            or self.configs_only_b
            or self.configs_changed
            or self.steps
            or self.allocations
        )

    def to_dict(self) -> dict[str, Any]:
        """The JSON shape of `turbo-curves diff --json` (docs/diff-format.md)."""

        def side(path_id: tuple[str, str]) -> dict[str, str]:
            return {"path": path_id[0], "bundle_id": path_id[1]}

        def pairs(items: Iterable[tuple[str, str]]) -> list[dict[str, str]]:
            return [{"service": s, "config": c} for s, c in items]

        return {
            "a": side(self.a),
            "b": side(self.b),
            "identical": self.identical,
            "differs": self.differs,
            "settings": [vars(c) for c in self.settings],
            "provenance": [vars(c) for c in self.provenance],
            "services": {
                "only_a": list(self.services_only_a),
                "only_b": list(self.services_only_b),
            },
            "configurations": {
                "only_a": pairs(self.configs_only_a),
                "only_b": pairs(self.configs_only_b),
                "changed": [vars(c) for c in self.configs_changed],
            },
            "rtt_ms": list(self.rtts_ms),
            "steps": [s.to_dict() for s in self.steps],
            "bandwidth_mbps": list(self.bandwidths_mbps),
            "allocations": [c.to_dict() for c in self.allocations],
        }


def manifest_changes(
    a: Mapping[str, Any], b: Mapping[str, Any], keys: Sequence[str]
) -> tuple[Change, ...]:
    """The keys whose values differ (a key one manifest lacks is None there)."""
    return tuple(Change(k, a.get(k), b.get(k)) for k in keys if a.get(k) != b.get(k))


def _windows_change(a: Bundle, b: Bundle) -> tuple[Change, ...]:
    """The windows member, when its rows differ (the manifest's `windows` entry only
    describes it)."""
    ta, tb = a.window_table, b.window_table
    if (ta is None and tb is None) or (ta is not None and tb is not None and ta.equals(tb)):
        return ()
    return (Change(WINDOWS_MEMBER, _rows(ta), _rows(tb)),)


def _rows(table: Any) -> int | None:
    return None if table is None else int(table.num_rows)


def configuration_changes(
    a: Bundle, b: Bundle
) -> tuple[tuple[tuple[str, str], ...], tuple[tuple[str, str], ...], tuple[FieldChange, ...]]:
    """(service, config) pairs only A has, only B has, and the CONFIG_FIELDS that differ in
    the pairs both have (in A's order)."""
    rows_a, rows_b = _configurations(a), _configurations(b)
    changed = tuple(
        FieldChange(service, config, name, row[name], rows_b[service, config].get(name))
        for (service, config), row in rows_a.items()
        if (service, config) in rows_b
        for name in CONFIG_FIELDS
        if row.get(name) != rows_b[service, config].get(name)
    )
    return (
        tuple(k for k in rows_a if k not in rows_b),
        tuple(k for k in rows_b if k not in rows_a),
        changed,
    )


def _configurations(bundle: Bundle) -> dict[tuple[str, str], dict[str, Any]]:
    return {(r["service"], r["config"]): r for r in bundle.configurations.to_pylist()}


def _step(step: UtilityStep) -> Step:
    return Step(step.config, step.bandwidth_bps, step.accuracy, step.utility)


def _moved(a: UtilityStep, b: UtilityStep) -> bool:
    """b_c changed (whole bits/s, compared exactly, as the budget is), accuracy or utility
    beyond the utility tolerance (UTILITY_TOL): what the allocator could tell apart."""
    return (
        a.bandwidth_bps != b.bandwidth_bps
        or abs(a.accuracy - b.accuracy) > UTILITY_TOL * max(1.0, abs(a.accuracy))
        or abs(a.utility - b.utility) > UTILITY_TOL * max(1.0, abs(a.utility))
    )


def step_changes(
    a: Sequence[ServiceCurve], b: Sequence[ServiceCurve], rtt_ms: float
) -> tuple[StepChanges, ...]:
    """Per service both curve sets have (A's order), its gained, lost and moved steps; only
    services with a change."""
    by_name = {curve.service: curve for curve in b}
    found = []
    for curve in a:
        other = by_name.get(curve.service)
        if other is None:
            continue
        steps_a = {s.config: s for s in curve.steps}
        steps_b = {s.config: s for s in other.steps}
        change = StepChanges(
            rtt_ms,
            curve.service,
            tuple(_step(s) for c, s in steps_b.items() if c not in steps_a),
            tuple(_step(s) for c, s in steps_a.items() if c not in steps_b),
            tuple(
                StepMove(c, _step(s), _step(steps_b[c]))
                for c, s in steps_a.items()
                if c in steps_b and _moved(s, steps_b[c])
            ),
        )
        if change.gained or change.lost or change.moved:
            found.append(change)
    return tuple(found)


def _mean_accuracy(allocation: Allocation) -> float:
    return sum(c.accuracy for c in allocation.services) / len(allocation.services)


def allocation_change(
    a: Allocation, b: Allocation, rtt_ms: float, bandwidth_mbps: float
) -> AllocationChange | None:
    """The change between two allocations for the same readings, or None when every service
    both have runs the same configuration and the mean accuracies agree."""
    chosen_b = {c.service: c.config for c in b.services}
    services = tuple(
        (c.service, c.config, chosen_b[c.service])
        for c in a.services
        if c.service in chosen_b and c.config != chosen_b[c.service]
    )
    mean_a, mean_b = _mean_accuracy(a), _mean_accuracy(b)
    if not services and abs(mean_a - mean_b) <= UTILITY_TOL:
        return None
    return AllocationChange(rtt_ms, bandwidth_mbps, services, a.utility, b.utility, mean_a, mean_b)


def common_grid(a: Bundle, b: Bundle) -> tuple[float, ...]:
    """The grid RTTs both bundles have (ms, ascending)."""
    return tuple(sorted(set(a.rtt_grid_ms) & set(b.rtt_grid_ms)))


def diff(
    a: Bundle,
    b: Bundle,
    rtts_ms: Sequence[float] | None = None,
    bandwidths_mbps: Sequence[float] = (),
) -> BundleDiff:
    """Compare bundle A (the old) with B (the new).

    Steps are compared at each of `rtts_ms` (default: the grid RTTs both have) on the curves
    each bundle's vehicle would use there (`Bundle.curves`: the grid point at or above; an
    RTT outside either grid raises CurvesInputError), allocations with `Bundle.allocate` at
    each (RTT, bandwidth) of `rtts_ms` x `bandwidths_mbps`.
    """
    rtts = tuple(common_grid(a, b) if rtts_ms is None else rtts_ms)
    steps = tuple(
        change for rtt in rtts for change in step_changes(a.curves(rtt), b.curves(rtt), rtt)
    )
    allocations = tuple(
        change
        for rtt, bandwidth in itertools.product(rtts, bandwidths_mbps)
        if (
            change := allocation_change(
                a.allocate(bandwidth, rtt), b.allocate(bandwidth, rtt), rtt, bandwidth
            )
        )
        is not None
    )
    only_a, only_b, changed = configuration_changes(a, b)
    return BundleDiff(
        (a.path, a.bundle_id),
        (b.path, b.bundle_id),
        manifest_changes(a.manifest, b.manifest, SETTINGS) + _windows_change(a, b),
        manifest_changes(a.manifest, b.manifest, PROVENANCE),
        tuple(s for s in a.services if s not in b.services),
        tuple(s for s in b.services if s not in a.services),
        only_a,
        only_b,
        changed,
        rtts,
        steps,
        tuple(bandwidths_mbps),
        allocations,
    )


# --- the text form ---------------------------------------------------------------------------

TEXT_LIMIT = 20
"""Lines per section of the text form before "... N more (--json for all)"."""


def spans(values: Sequence[float], picked: Iterable[int], unit: str) -> str:
    """The values at `picked` indices as runs of neighbours in `values`: '0-40, 60 ms'."""
    indices = sorted(set(picked))
    runs: list[list[int]] = []
    for i in indices:
        if runs and i == runs[-1][-1] + 1:
            runs[-1].append(i)
        else:
            runs.append([i])
    text = ", ".join(
        f"{values[r[0]]:g}" if len(r) == 1 else f"{values[r[0]]:g}-{values[r[-1]]:g}" for r in runs
    )
    return f"{text} {unit}"


def _value(value: Any) -> str:
    """A manifest value on one line: long lists of numbers as their ends and length."""
    if isinstance(value, list) and len(value) > 6 and all(isinstance(v, float) for v in value):
        return f"{value[0]:g}..{value[-1]:g} ({len(value)} values)"
    return str(value)


def _named(items: list[Any]) -> dict[str, Any] | None:
    """A list of objects each with a distinct `name` (as the manifest's services), by name."""
    names = [i.get("name") if isinstance(i, dict) else None for i in items]
    if not all(isinstance(n, str) for n in names) or len(set(names)) != len(names):
        return None
    return {str(n): i for n, i in zip(names, items, strict=True)}


def leaf_changes(key: str, a: Any, b: Any) -> list[str]:
    """The differing leaves of two manifest values as `path: A -> B` (objects by key, lists
    of named objects by name), for the text form."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [
            line
            for k in dict.fromkeys([*a, *b])
            if a.get(k) != b.get(k)
            for line in leaf_changes(f"{key}.{k}", a.get(k), b.get(k))
        ]
    if isinstance(a, list) and isinstance(b, list):
        named_a, named_b = _named(a), _named(b)
        if named_a is not None and named_b is not None:
            return leaf_changes(key, named_a, named_b)
    return [f"{key}: {_value(a)} -> {_value(b)}"]


def _limited(lines: list[str]) -> list[str]:
    if len(lines) <= TEXT_LIMIT:
        return lines
    return [*lines[:TEXT_LIMIT], f"  ... {len(lines) - TEXT_LIMIT} more (--json for all)"]


def _step_lines(d: BundleDiff) -> list[str]:
    """Per (config, kind) the RTTs where it happened, with b_c moves' range; services with
    the same line share it."""
    index = {rtt: i for i, rtt in enumerate(d.rtts_ms)}
    where: dict[tuple[str, str, str], list[int]] = {}
    moves: dict[tuple[str, str], list[float]] = {}
    for change in d.steps:
        at = index[change.rtt_ms]
        for kind, configs in (
            ("gained", [s.config for s in change.gained]),
            ("lost", [s.config for s in change.lost]),
            ("moved", [m.config for m in change.moved]),
        ):
            for config in configs:
                where.setdefault((change.service, config, kind), []).append(at)
        for move in change.moved:
            if move.bandwidth_change is not None:
                moves.setdefault((change.service, move.config), []).append(move.bandwidth_change)
    services: dict[str, list[str]] = {}
    for (service, config, kind), picked in where.items():
        text = f"{config}: {kind} at {spans(d.rtts_ms, picked, 'ms')}"
        relative = moves.get((service, config)) if kind == "moved" else None
        if relative:
            low, high = f"{100 * min(relative):+.1f}%", f"{100 * max(relative):+.1f}%"
            text += f" (b_c {low})" if low == high else f" (b_c {low} to {high})"
        services.setdefault(text, []).append(service)
    return [f"  {', '.join(names)} {text}" for text, names in services.items()]


def _allocation_lines(d: BundleDiff) -> list[str]:
    """Per RTT the bandwidths where the allocations differ, with the mean accuracy change."""
    index = {bandwidth: i for i, bandwidth in enumerate(d.bandwidths_mbps)}
    by_rtt: dict[float, list[AllocationChange]] = {}
    for change in d.allocations:
        by_rtt.setdefault(change.rtt_ms, []).append(change)
    lines = []
    for rtt, changes in by_rtt.items():
        points = spans(d.bandwidths_mbps, (index[c.bandwidth_mbps] for c in changes), "Mbps")
        delta = [100 * (c.b_mean_accuracy - c.a_mean_accuracy) for c in changes]
        lines.append(
            f"  RTT {rtt:g} ms: at {points} (mean accuracy {min(delta):+.2f} to "
            f"{max(delta):+.2f} pt)"
        )
    return lines


def format_diff(d: BundleDiff) -> list[str]:
    """The text form of `turbo-curves diff`, one string per line."""
    lines = [f"A: {d.a[0]} (bundle {d.a[1][:12]})", f"B: {d.b[0]} (bundle {d.b[1][:12]})"]
    if d.identical:
        return [*lines, "identical (the same bundle ID)"]
    for title, changes in (("settings", d.settings), ("provenance", d.provenance)):
        if changes:
            lines.append(f"{title}:")
            lines += _limited(
                [f"  {line}" for c in changes for line in leaf_changes(c.key, c.a, c.b)]
            )
    for title, names in (
        ("services only in A", d.services_only_a),
        ("services only in B", d.services_only_b),
    ):
        if names:
            lines.append(f"{title}: {', '.join(names)}")
    if d.configs_only_a or d.configs_only_b or d.configs_changed:
        lines.append(
            f"configurations: {len(d.configs_only_a)} only in A, {len(d.configs_only_b)} only "
            f"in B, {len(d.configs_changed)} values changed"
        )
        listed = [f"  only in A: {s}/{c}" for s, c in d.configs_only_a]
        listed += [f"  only in B: {s}/{c}" for s, c in d.configs_only_b]
        listed += [f"  {c.service}/{c.config} {c.field}: {c.a} -> {c.b}" for c in d.configs_changed]
        lines += _limited(listed)
    compared = f"{len(d.rtts_ms)} RTTs" + (
        f" ({spans(d.rtts_ms, range(len(d.rtts_ms)), 'ms')})" if d.rtts_ms else ""
    )
    if not d.rtts_ms:
        lines.append("steps and allocations: no RTT compared (the grids share none: pass --rtt)")
    elif d.steps:
        lines.append(f"steps at {compared}: {len(d.steps)} (RTT, service) staircases changed")
        lines += _limited(_step_lines(d))
    else:
        lines.append(f"steps at {compared}: unchanged")
    points = len(d.rtts_ms) * len(d.bandwidths_mbps)
    if d.allocations:
        lines.append(
            f"allocations: {len(d.allocations)} of {points} (RTT, bandwidth) points differ"
        )
        lines += _limited(_allocation_lines(d))
    elif points:
        lines.append(f"allocations at {points} (RTT, bandwidth) points: unchanged")
    lines.append("the curves differ" if d.differs else "the curves are the same")
    return lines
