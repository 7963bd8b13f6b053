"""The replay summary (what `--json` prints and the output's metadata keeps), computed from the
per-frame and per-period log afterwards, never inside the loop (docs/replay-format.md).

Per policy, pooled over the traces, and per trace: `mean_accuracy` is the mean over services
of each service's mean delivered accuracy over its frames (raw accuracy, as `simulate`'s
`mean_accuracy`: with equal frame rates the mean over all frames), `late_fraction` and
`offloaded_fraction` the shares of all frames that were offloaded and late, or offloaded,
`frames` their number and `gain_over_b0` 100 x the difference to `b0`'s mean accuracy
(accuracy points; null without `b0`); the same per service. `sustained_over_rate` names each
configuration a policy offloaded at a rate below its sustained need S x fps (the paper's b_c
counts one frame at a time), with how often those frames were late; `fallback_periods` counts
the periods the policy's answer fell back to the vehicle.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from curves.utility import budget_limit

GROUPS = ["trace", "policy", "service"]


def _pylist(table: pa.Table, name: str) -> list[Any]:
    return table.column(name).cast(pa.string()).to_pylist()


def _service_totals(frames: pa.Table, by: Sequence[str]) -> dict[tuple[Any, ...], np.ndarray]:
    """(group) -> [frames, sum of accuracy, late, offloaded] per group of `by`."""
    grouped = (
        frames.select([*by, "accuracy", "late", "offloaded"])
        .group_by(list(by))
        .aggregate(
            [("accuracy", "count"), ("accuracy", "sum"), ("late", "sum"), ("offloaded", "sum")]
        )
    )
    keys = list(zip(*(_pylist(grouped, b) for b in by), strict=True))
    values = np.column_stack(
        [
            grouped.column(c).to_numpy().astype(np.float64)
            for c in ("accuracy_count", "accuracy_sum", "late_sum", "offloaded_sum")
        ]
    )
    return dict(zip(keys, values, strict=True))


def _metrics(per_service: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """A policy's figures from its services' totals (gain_over_b0 filled in afterwards)."""
    totals = np.sum(list(per_service.values()), axis=0)
    services = {
        s: {
            "mean_accuracy": t[1] / t[0],
            "late_fraction": t[2] / t[0],
            "frames": int(t[0]),
            "offloaded_fraction": t[3] / t[0],
            "gain_over_b0": None,
        }
        for s, t in per_service.items()
    }
    return {
        "mean_accuracy": float(np.mean([m["mean_accuracy"] for m in services.values()])),
        "late_fraction": totals[2] / totals[0],
        "frames": int(totals[0]),
        "offloaded_fraction": totals[3] / totals[0],
        "gain_over_b0": None,
        "services": services,
    }


def _policies(totals: Mapping[tuple[str, str], np.ndarray]) -> dict[str, dict[str, Any]]:
    """Per policy (in first-seen order) its metrics, with the gain over b0 where b0 ran."""
    grouped: dict[str, dict[str, np.ndarray]] = {}
    for (policy, service), t in totals.items():
        grouped.setdefault(policy, {})[service] = t
    policies = {p: _metrics(s) for p, s in grouped.items()}
    base = policies.get("b0")
    if base is not None:
        for m in policies.values():
            m["gain_over_b0"] = 100.0 * (m["mean_accuracy"] - base["mean_accuracy"])
            for s, sm in m["services"].items():
                sm["gain_over_b0"] = 100.0 * (
                    sm["mean_accuracy"] - base["services"][s]["mean_accuracy"]
                )
    return policies


def sustained_over_rate(frames: pa.Table, fps: Mapping[str, float]) -> dict[str, list[Any]]:
    """Per policy, the offloaded configurations whose sustained rate S x fps exceeds the rate
    they were allocated (beyond the allocator's tolerance): the frames that follow queue
    behind one another, whatever b_c promises for one frame alone."""
    service = frames.column("service").combine_chunks()
    per_name = np.array([fps[s] for s in service.dictionary.to_pylist()] or [0.0])
    rate_hz = per_name[service.indices.to_numpy(zero_copy_only=False)]
    need = frames.column("size_bits").to_numpy() * rate_hz
    over = frames.column("offloaded").to_numpy(zero_copy_only=False) & (
        need > budget_limit(frames.column("rate_bps").to_numpy())
    )
    if not over.any():
        return {}
    rows = frames.filter(pa.array(over)).append_column("need_bps", pa.array(need[over]))
    grouped = rows.group_by(["policy", "service", "config"]).aggregate(
        [
            ("need_bps", "max"),
            ("rate_bps", "min"),
            ("rate_bps", "max"),
            ("late", "sum"),
            ("late", "count"),
        ]
    )
    found: dict[str, list[Any]] = {}
    for row in grouped.to_pylist():
        found.setdefault(str(row["policy"]), []).append(
            {
                "service": str(row["service"]),
                "config": str(row["config"]),
                "sustained_mbps": row["need_bps_max"] / 1e6,
                "rate_mbps": [row["rate_bps_min"] / 1e6, row["rate_bps_max"] / 1e6],
                "frames": row["late_count"],
                "late_fraction": row["late_sum"] / row["late_count"],
            }
        )
    return found


def summary(
    frames: pa.Table,
    periods: pa.Table,
    traces: Sequence[Mapping[str, Any]],
    fps: Mapping[str, float],
) -> dict[str, Any]:
    """The summary of a replay's log. `traces` lists {"name", "duration_s", "mean_mbps"} per
    trace (properties of the traces, in order); `fps` each service's frame rate."""
    per_trace = _service_totals(frames, GROUPS)
    pooled = _service_totals(frames, GROUPS[1:])
    policies = _policies(pooled)
    findings = sustained_over_rate(frames, fps)
    fell_back = pc.is_valid(periods.column("fallback"))
    first = pc.equal(periods.column("service").cast(pa.string()), periods.column("service")[0])
    counted = periods.filter(pc.and_(fell_back, first)) if periods.num_rows else periods
    fallback_periods: dict[str, int] = {}
    for policy in _pylist(counted, "policy"):
        fallback_periods[policy] = fallback_periods.get(policy, 0) + 1
    for policy, m in policies.items():
        m["fallback_periods"] = fallback_periods.get(policy, 0)
        m["sustained_over_rate"] = findings.get(policy, [])
    entries = []
    for trace in traces:
        mine = {(p, s): t for (n, p, s), t in per_trace.items() if n == trace["name"]}
        entries.append({**trace, "policies": _policies(mine)})
    return {"traces": entries, "policies": policies}
