"""Configuration rows from stage profiles (docs/profile-format.md).

t_exec of a configuration is the sum, over its stages, of each stage's statistic (`turbo-curves
build` defaults to DEFAULT_STATISTIC): vehicle-side stages from the vehicle profile, cloud-side
from the cloud profile. Rows that cannot support the P99 are reported as weak (WeakRow).
A sum of per-stage P99s equals the P99 of the end-to-end time when stage latencies move
together and is above it when they are independent with ordinary tails: conservative, though
not a bound for every distribution (docs/bundle-format.md). S is the payload's P99 in bits;
`output_bits` the P99 of what travels back, where the profile records a result (cloud
configurations: detections, trajectories).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

from curves.errors import CurvesInputError
from formats.documents import load_json
from formats.profile import Profile
from formats.tables import ConfigRow, ConfigTable, codec_is_lossless

STATISTICS = {"p99": "p99_ms", "p99_upper": "p99_upper_ms", "p50": "p50_ms"}
"""--statistic name -> profile column."""
DEFAULT_STATISTIC = "p99_upper"
"""`turbo-curves build`'s default: the distribution-free upper confidence bound of each stage's
P99 at 99% confidence, the confidence of the 459-sample rule (docs/bundle-format.md); `p99`
names the point estimate, which lies below the true P99 about half the time."""
P99_STATISTICS = ("p99", "p99_upper")
"""Statistics that claim a P99, and so need the sample rule met."""

ROLES = {"vehicle": ("vehicle", "all"), "cloud": ("cloud", "all")}
"""A side's stages may come from a profile of that role or of role `all`."""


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
    """What the profiles give: usable rows, configurations left out with the reason, and the
    rows' weak stages (which `build` refuses unless --allow-weak)."""

    table: ConfigTable
    missing: tuple[Incomplete, ...]
    weak: tuple[WeakRow, ...] = ()


def _timing_weakness(row: Mapping[str, Any], statistic: str) -> list[str]:
    """Why a timed stage row cannot support `statistic`; empty when it can."""
    why = []
    if statistic in P99_STATISTICS and not row.get("enough_for_p99"):  # null: not recorded
        why.append(f"n={row['n']} samples, too few for a P99 at 99% confidence (459)")
    if row.get("noisy"):
        why.append("noisy (IQR above the profile's noise threshold of the median)")
    if row.get("interfered"):
        why.append("interfered (profile metadata interference.stages)")
    return why


def _payload_weakness(payload: Mapping[str, Any]) -> list[str]:
    if payload.get("enough_for_p99"):
        return []
    return [f"bits_p99 from n={payload['n']} frames, too few for a P99 at 99% confidence (459)"]


def _stand_ins(profile: Profile) -> set[str]:
    """Frame sources of the profile that are built-in stand-ins, not driving frames."""
    sources = profile.meta.get("frames", {}).get("sources", [])
    return {s["name"] for s in sources if s.get("stand_in") or s.get("origin") == "builtin"}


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
    vehicle: Profile | None, cloud: Profile | None, statistic: str = "p99"
) -> ProfileRows:
    """One row per (service, configuration) whose stages the profiles all have.

    Each side's stages come from that side's profile's own entry for the same (service,
    configuration), so the two profiles may have run on different frames; the payload comes
    from the side that produces it (the vehicle) when its profile has it. A profile of role
    `all` serves both sides when the other is not given; configurations with a stage,
    statistic or payload the profiles lack are returned in `missing` by name. Rows whose
    stages or payload cannot support the P99 (too few samples or frames, noisy, interfered;
    a null `p99_upper_ms`, for which `max_ms` stands in) are returned with them in `weak`.
    """
    if statistic not in STATISTICS:
        raise CurvesInputError(f"unknown statistic {statistic!r} (known: {', '.join(STATISTICS)})")
    column = STATISTICS[statistic]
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
    for service, config in keys:
        weak_here: list[WeakRow] = []
        entries = {
            side: listed[id(p)].get((service, config)) if p is not None else None
            for side, p in sides.items()
        }
        entry = next(e for e in (entries["vehicle"], entries["cloud"]) if e is not None)
        times = {"vehicle": 0.0, "cloud": 0.0}
        absent = []
        for side, side_entry in entries.items():
            side_profile = sides[side]
            for stage in (side_entry or entry)["stages"]:
                if stage["side"] != side:
                    continue
                row = (
                    side_profile.stages.get(stage["stage_id"])
                    if side_profile is not None and side_entry is not None
                    else None
                )
                if row is None or (row[column] is None and column != "p99_upper_ms"):
                    absent.append(f"{stage['stage_id']} ({side} {column})")
                    continue
                why = _timing_weakness(row, statistic)
                value = row[column]
                if value is None:  # too few samples for the bound: the largest one stands in
                    value = row["max_ms"]
                    why.append("p99_upper_ms is null (too few samples): max_ms used")
                weak_here += [WeakRow(service, config, stage["stage_id"], w) for w in why]
                times[side] += value
        payload = None
        if entry.get("payload") is not None:
            payload = next(
                (
                    _payload(p, e)
                    for p, e in (
                        (sides["vehicle"], entries["vehicle"]),
                        (sides["cloud"], entries["cloud"]),
                    )
                    if p is not None and e is not None and _payload(p, e) is not None
                ),
                None,
            )
            if payload is None:
                absent.append(f"{entry['payload']} (payload)")
            else:
                weak_here += [
                    WeakRow(service, config, str(entry["payload"]), w)
                    for w in _payload_weakness(payload)
                ]
        if absent:
            missing.append(Incomplete(service, config, tuple(absent)))
            continue
        # what travels back is sized where the cloud side is measured
        cloud_entry = entries["cloud"]
        result = (
            _payload(sides["cloud"], cloud_entry, "result")
            if sides["cloud"] is not None and cloud_entry is not None
            else None
        )
        weak += weak_here
        stand_in = payload is not None and any(payload["source"] in _stand_ins(p) for p in profiles)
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
                size_bits=float(payload["bits_p99"]) if payload else 0.0,
                t_exec_ms=times["vehicle"] + times["cloud"],
                t_vehicle_ms=times["vehicle"],
                t_cloud_ms=times["cloud"],
                output_bits=float(result["bits_p99"]) if result else None,
                statistic=statistic,
                source=f"profiles: sum of per-stage {column}; payload bits_p99"
                + (" of built-in stand-in frames (not driving frames)" if stand_in else ""),
            )
        )
    return ProfileRows(ConfigTable(tuple(rows)), tuple(missing), tuple(weak))
