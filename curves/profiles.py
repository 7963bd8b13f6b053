"""Configuration rows from stage profiles (docs/profile-format.md).

t_exec of a configuration is the sum, over its stages, of each stage's statistic (`turbo-curves
build` defaults to DEFAULT_STATISTIC, the upper confidence bounds): vehicle-side stages from the
vehicle profile, cloud-side from the cloud profile. S is the payload's bits at the same
statistic, and `output_bits` that of what travels back where the profile records a result
(cloud configurations: detections, trajectories). The per-row rules (which column a statistic
reads, what stands in for a null bound, why a row is weak) are formats.profile's, shared with
the profile summary. Rows that cannot support the P99 are reported as weak (WeakRow).
A sum of per-stage P99s equals the P99 of the end-to-end time when stage latencies move
together and is above it when they are independent with ordinary tails: conservative, though
not a bound for every distribution (docs/bundle-format.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from curves.errors import CurvesInputError
from formats.documents import load_json
from formats.profile import (
    DEFAULT_STATISTIC,
    P99_STATISTICS,
    SIDES,
    STATISTICS,
    Profile,
    row_value,
    side_total,
    weakness,
)
from formats.tables import ConfigRow, ConfigTable, codec_is_lossless

__all__ = ["DEFAULT_STATISTIC", "P99_STATISTICS", "STATISTICS"]

ROLES = {"vehicle": ("vehicle", "all"), "cloud": ("cloud", "all")}
"""A side's stages may come from a profile of that role or of role `all`."""
PROFILE_SOURCE = "profiles:"
"""How the `source` of a configuration row measured from profiles begins."""


@dataclass(frozen=True)
class Incomplete:
    """A (service, configuration) the profiles cannot complete, and what they lack."""

    service: str
    config: str
    absent: tuple[str, ...]

    def __str__(self) -> str:
        return f"{self.service}/{self.config}: missing {', '.join(self.absent)}"


@dataclass(frozen=True)
class WeakRow:
    """A stage or payload row that cannot support the P99 a configuration uses, and why."""

    service: str
    config: str
    stage: str
    why: str

    def to_dict(self) -> dict[str, str]:
        """The manifest's `weak_rows` entry."""
        return asdict(self)


@dataclass(frozen=True)
class ProfileRows:
    """What the profiles give: usable rows, configurations left out with the reason, the rows'
    weak stages (which `build` refuses unless --allow-weak), and per (service, configuration)
    of the rows given the (profile path, stage id) of every profile row it used."""

    table: ConfigTable
    missing: tuple[Incomplete, ...]
    weak: tuple[WeakRow, ...] = ()
    used: Mapping[tuple[str, str], tuple[tuple[str, str], ...]] = field(default_factory=dict)


def _check_role(profile: Profile, side: str) -> None:
    """Refuse a cloud profile passed as the vehicle's (or the reverse): wrong device times."""
    role = profile.meta.get("role")
    if role not in ROLES[side]:
        raise CurvesInputError(
            f"{profile.path}: role {role!r} cannot serve the {side} side "
            f"(needs {' or '.join(ROLES[side])})"
        )


def _codec_format(payload: Mapping[str, Any] | None, codec: str | None) -> str | None:
    """The payload stage's codec format (its params), else the codec key itself."""
    if codec is None:
        return None
    params = load_json(payload.get("params") or "{}", "params") if payload else {}
    return str(params.get("format") or params.get("codec") or codec)


def _side_profiles(vehicle: Profile | None, cloud: Profile | None) -> dict[str, Profile | None]:
    """Which profile serves each side: its own, else the other one if that has role `all`."""
    for profile, side in ((vehicle, "vehicle"), (cloud, "cloud")):
        if profile is not None:
            _check_role(profile, side)
    both = {"vehicle": vehicle, "cloud": cloud}
    other = {"vehicle": cloud, "cloud": vehicle}
    return {
        side: both[side] or (o if o is not None and o.meta.get("role") == "all" else None)
        for side, o in other.items()
    }


def _payload(
    profile: Profile, entry: Mapping[str, Any], key: str = "payload"
) -> Mapping[str, Any] | None:
    """The size row an entry names under `key` (its payload, or its result)."""
    payload_id = entry.get(key)
    return profile.stages.get(payload_id) if payload_id is not None else None


def config_rows_from_profiles(
    vehicle: Profile | None, cloud: Profile | None, statistic: str = DEFAULT_STATISTIC
) -> ProfileRows:
    """One row per (service, configuration) whose stages the profiles all have.

    Each side's stages come from that side's profile's own entry for the same (service,
    configuration), so the two profiles may have run on different frames; the payload comes
    from the side that produces it (the vehicle) when its profile has it. A profile of role
    `all` serves both sides when the other is not given; configurations with a stage,
    statistic or payload the profiles lack are returned in `missing` by name. Rows whose
    stages or payload cannot support the P99 (formats.profile.weakness: too few effective
    samples or frames, stand-in frames, noisy, interfered; a null bound, for which the
    largest sample stands in) are returned with them in `weak`.
    """
    if statistic not in STATISTICS:
        raise CurvesInputError(f"unknown statistic {statistic!r} (known: {', '.join(STATISTICS)})")
    times_column, bits_column = STATISTICS[statistic]
    profiles = [p for p in (vehicle, cloud) if p is not None]
    if not profiles:
        raise CurvesInputError("no profile given")
    sides = _side_profiles(vehicle, cloud)
    listed = {
        id(p): {(e["service"], e["config"]): e for e in p.configurations}
        for p in {id(p): p for p in sides.values() if p is not None}.values()
    }
    keys = list(dict.fromkeys(k for p in profiles for k in listed.get(id(p), {})))
    for p in profiles:
        for e in p.configurations:
            if "task" not in e:
                raise CurvesInputError(f"{p.path}: {e['service']}/{e['config']} names no task")

    rows, missing, weak = [], [], []
    used: dict[tuple[str, str], tuple[tuple[str, str], ...]] = {}
    for service, config in keys:
        weak_here: list[WeakRow] = []
        used_here: list[tuple[str, str]] = []
        entries = {
            side: listed[id(p)].get((service, config)) if p is not None else None
            for side, p in sides.items()
        }
        entry = next(e for e in (entries["vehicle"], entries["cloud"]) if e is not None)
        times = {"vehicle": 0.0, "cloud": 0.0}
        absent: list[str] = []
        for side in SIDES:
            side_profile, side_entry = sides[side], entries[side]
            if side_profile is None or side_entry is None:
                absent += [
                    f"{st['stage_id']} ({side} {times_column})"
                    for st in entry["stages"]
                    if st["side"] == side
                ]
                continue
            t = side_total(
                side_profile.stages,
                side_entry,
                side,
                statistic,
                min_samples=side_profile.min_samples,
                stand_ins=side_profile.stand_ins,
            )
            times[side] = t.total_ms
            absent += t.absent
            used_here += [(side_profile.path, sid) for sid in t.used]
            weak_here += [WeakRow(service, config, sid, why) for sid, why in t.weak]
        payload: Mapping[str, Any] | None = None
        payload_from: Profile | None = None
        if entry.get("payload") is not None:
            for side in SIDES:  # the vehicle, which produces it, first
                side_profile, side_entry = sides[side], entries[side]
                if side_profile is not None and side_entry is not None:
                    payload = _payload(side_profile, side_entry)
                    if payload is not None:
                        payload_from = side_profile
                        break
            bits = row_value(payload, statistic)[0] if payload is not None else None
            if payload is None or payload_from is None or bits is None:
                absent.append(f"{entry['payload']} (payload {bits_column})")
            else:
                used_here.append((payload_from.path, str(entry["payload"])))
                weak_here += [
                    WeakRow(service, config, str(entry["payload"]), w)
                    for w in weakness(
                        payload,
                        statistic,
                        min_samples=payload_from.min_samples,
                        stand_ins=payload_from.stand_ins,
                    )
                ]
        if absent:
            missing.append(Incomplete(service, config, tuple(absent)))
            continue
        # what travels back is sized where the cloud side is measured
        cloud, cloud_entry = sides["cloud"], entries["cloud"]
        result = (
            _payload(cloud, cloud_entry, "result")
            if cloud is not None and cloud_entry is not None
            else None
        )
        output_bits = row_value(result, statistic)[0] if result is not None else None
        if result is not None and cloud is not None and cloud_entry is not None:
            used_here.append((cloud.path, str(cloud_entry["result"])))
        weak += weak_here
        used[service, config] = tuple(used_here)
        stand_in = (
            payload is not None
            and payload_from is not None
            and (payload["source"] in payload_from.stand_ins)
        )
        size = row_value(payload, statistic)[0] if payload is not None else 0.0
        rows.append(
            ConfigRow(
                service=service,
                task=str(entry["task"]),
                config=config,
                model=entry["model"],
                side=entry["side"],
                placement=entry.get("placement"),
                codec=entry.get("codec"),
                lossless=codec_is_lossless(_codec_format(payload, entry.get("codec"))),
                size_bits=float(size or 0.0),
                t_exec_ms=times["vehicle"] + times["cloud"],
                t_vehicle_ms=times["vehicle"],
                t_cloud_ms=times["cloud"],
                output_bits=None if output_bits is None else float(output_bits),
                statistic=statistic,
                source=f"{PROFILE_SOURCE} sum of per-stage {times_column}; payload {bits_column}"
                + (" of built-in stand-in frames (not driving frames)" if stand_in else ""),
            )
        )
    return ProfileRows(ConfigTable(tuple(rows)), tuple(missing), tuple(weak), used)
