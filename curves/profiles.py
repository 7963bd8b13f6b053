"""Configuration rows from stage profiles (docs/profile-format.md).

t_exec of a configuration is the sum, over its stages, of each stage's statistic (P99 by
default): vehicle-side stages from the vehicle profile, cloud-side from the cloud profile.
A sum of per-stage P99s equals the P99 of the end-to-end time when stage latencies move
together and is above it when they are independent with ordinary tails: conservative, though
not a bound for every distribution (docs/bundle-format.md). S is the payload's P99 in bits.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from curves.errors import CurvesInputError
from curves.tables import ConfigRow, ConfigTable, codec_is_lossless
from profiler.storage import Profile, file_sha256

STATISTICS = {"p99": "p99_ms", "p99_upper": "p99_upper_ms", "p50": "p50_ms"}
"""--statistic name -> profile column."""

ROLES = {"vehicle": ("vehicle", "all"), "cloud": ("cloud", "all")}
"""A side's stages may come from a profile of that role or of role `all`."""


@dataclass(frozen=True)
class ProfileRows:
    """What the profiles give: usable rows, and configurations left out with the reason."""

    table: ConfigTable
    missing: tuple[str, ...]


def _check_role(profile: Profile, side: str) -> None:
    """Refuse a cloud profile passed as the vehicle's (or the reverse): wrong device times."""
    role = profile.meta.get("role")
    if role not in ROLES[side]:
        raise CurvesInputError(
            f"{profile.path}: role {role!r} cannot serve the {side} side "
            f"(needs {' or '.join(ROLES[side])})"
        )


def _catalog_tasks(profile: Profile) -> dict[str, str]:
    """Service -> task from the catalog file the profile recorded, if it is still the same."""
    recorded = profile.meta.get("catalog") or {}
    path = Path(str(recorded.get("path", "")))
    if not path.is_file() or file_sha256(path) != recorded.get("sha256"):
        return {}
    services = tomllib.loads(path.read_text(encoding="utf-8")).get("services", {})
    return {
        name: str(entry["task"])
        for name, entry in services.items()
        if isinstance(entry, dict) and "task" in entry
    }


def _task(entry: Mapping[str, Any], catalog_tasks: Mapping[str, str], where: str) -> str:
    task = entry.get("task") or catalog_tasks.get(str(entry.get("service")))
    if not task:
        raise CurvesInputError(
            f"{where}: configuration {entry.get('service')}/{entry.get('config')} names no "
            "task and the recorded catalog file is not available to look it up"
        )
    return str(task)


def _codec_format(payload: Mapping[str, Any] | None, codec: str | None) -> str | None:
    """The payload stage's codec format (its params), else the codec key itself."""
    if codec is None:
        return None
    params = json.loads(payload.get("params") or "{}") if payload else {}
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


def _find(stage_id: str, profiles: list[Profile]) -> Mapping[str, Any] | None:
    return next((p.stages[stage_id] for p in profiles if stage_id in p.stages), None)


def config_rows_from_profiles(
    vehicle: Profile | None, cloud: Profile | None, statistic: str = "p99"
) -> ProfileRows:
    """One row per (service, configuration) the profiles list whose stages they all have.

    A profile of role `all` serves both sides when the other is not given; configurations
    with a stage, statistic or payload the profiles lack are returned in `missing` by name.
    """
    if statistic not in STATISTICS:
        raise CurvesInputError(f"unknown statistic {statistic!r} (known: {', '.join(STATISTICS)})")
    column = STATISTICS[statistic]
    profiles = [p for p in (vehicle, cloud) if p is not None]
    if not profiles:
        raise CurvesInputError("no profile given")
    sides = _side_profiles(vehicle, cloud)
    entries: dict[tuple[str, str], tuple[Profile, Mapping[str, Any]]] = {}
    for profile in profiles:
        for listed in profile.configurations:
            entries.setdefault((listed["service"], listed["config"]), (profile, listed))
    catalog_tasks = {p.path: _catalog_tasks(p) for p in profiles}

    rows, missing = [], []
    for (service, config), (profile, entry) in entries.items():
        times = {"vehicle": 0.0, "cloud": 0.0}
        absent = []
        for stage in entry.get("stages", []):
            side_profile = sides.get(stage["side"])
            row = side_profile.stages.get(stage["stage_id"]) if side_profile else None
            if row is None or row[column] is None:
                absent.append(f"{stage['stage_id']} ({stage['side']} {column})")
            else:
                times[stage["side"]] += row[column]
        payload_id = entry.get("payload")
        payload = _find(payload_id, profiles) if payload_id is not None else None
        if payload_id is not None and payload is None:
            absent.append(f"{payload_id} (payload)")
        if absent:
            missing.append(f"{service}/{config}: missing {', '.join(absent)}")
            continue
        try:
            rows.append(
                ConfigRow(
                    service=service,
                    task=_task(entry, catalog_tasks[profile.path], profile.path),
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
                    statistic=statistic,
                    source=f"profiles: sum of per-stage {column}; payload bits_p99",
                )
            )
        except (CurvesInputError, KeyError) as exc:
            raise CurvesInputError(f"{profile.path}: {service}/{config}: {exc}") from None
    origin = [
        {"path": p.path, "sha256": file_sha256(p.path), "role": p.meta.get("role")}
        for p in profiles
    ]
    return ProfileRows(ConfigTable(tuple(rows), {"origin": origin}), tuple(missing))
