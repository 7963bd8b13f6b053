"""The replay summary (what `--json` prints and the output's metadata keeps), computed from the
per-frame and per-period log afterwards, never inside the loop (docs/replay-format.md).

Per policy, pooled over the traces, and per trace: `mean_accuracy` is the mean over services
of each service's mean delivered accuracy over its frames (raw accuracy, as `simulate`'s
`mean_accuracy`: with equal frame rates the mean over all frames), `late_fraction` and
`offloaded_fraction` the shares of all frames that were offloaded and late, or offloaded,
`frames` their number and `gain_over_b0` 100 x the difference to `b0`'s mean accuracy
(accuracy points; null without `b0`); the same per service; `fallback_periods` counts the
periods the policy's answer fell back to the vehicle. Every per-policy value is a number or
null (a report tabulates them: `curves.report`). `sustained_over_rate`, beside `policies`,
names each configuration a policy offloaded at a rate below its sustained need S x fps (the
paper's b_c counts one frame at a time), with how often those frames were late.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

GROUPS = ["trace", "policy", "service"]


def _pylist(table: pa.Table, name: str) -> list[Any]:
    return table.column(name).cast(pa.string()).to_pylist()


def _codes(table: pa.Table, name: str) -> tuple[list[str], np.ndarray]:
    """A dictionary column's distinct values and each row's index into them."""
    column = table.column(name).combine_chunks()
    if not pa.types.is_dictionary(column.type):
        column = column.dictionary_encode()
    return column.dictionary.to_pylist(), column.indices.to_numpy(zero_copy_only=False)


def _service_totals(frames: pa.Table, by: Sequence[str]) -> dict[tuple[Any, ...], np.ndarray]:
    """(group) -> [frames, sum of accuracy, late, offloaded] per group of `by`, summed in row
    order (numpy's bincount), so the same log gives the same figures bit for bit however its
    replays ran."""
    group = np.zeros(frames.num_rows, dtype=np.int64)
    names = []
    for column in by:
        values, index = _codes(frames, column)
        group = group * len(values) + index
        names.append(values)
    found, row_group = np.unique(group, return_inverse=True)
    weights = [
        np.ones(frames.num_rows),
        frames.column("accuracy").to_numpy(),
        frames.column("late").to_numpy(zero_copy_only=False).astype(np.float64),
        frames.column("offloaded").to_numpy(zero_copy_only=False).astype(np.float64),
    ]
    totals = np.column_stack([np.bincount(row_group, w, len(found)) for w in weights])
    keys = []
    for code in found.tolist():
        key = []
        for values in reversed(names):
            code, k = divmod(code, len(values))
            key.append(values[k])
        keys.append(tuple(reversed(key)))
    return dict(zip(keys, totals, strict=True))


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


def _policies(
    totals: Mapping[tuple[str, str], np.ndarray], order: Sequence[str], services: Sequence[str]
) -> dict[str, dict[str, Any]]:
    """Per policy (in `order`) its metrics, services in `services` order, with the gain over
    b0 where b0 ran."""
    policies = {
        p: _metrics({s: totals[p, s] for s in services if (p, s) in totals})
        for p in order
        if any((p, s) in totals for s in services)
    }
    base = policies.get("b0")
    if base is not None:
        for m in policies.values():
            m["gain_over_b0"] = 100.0 * (m["mean_accuracy"] - base["mean_accuracy"])
            for s, sm in m["services"].items():
                sm["gain_over_b0"] = 100.0 * (
                    sm["mean_accuracy"] - base["services"][s]["mean_accuracy"]
                )
    return policies


def sustained_over_rate(frames: pa.Table, fps: Mapping[str, float]) -> list[dict[str, Any]]:
    """The offloaded (policy, service, configuration)s whose sustained rate S x fps exceeds
    the rate they were allocated: each frame starts before the one before it finished,
    whatever b_c promises for one frame alone."""
    names, index = _codes(frames, "service")
    rate_hz = np.array([fps[s] for s in names] or [0.0])[index]
    need = frames.column("size_bits").to_numpy() * rate_hz
    over = frames.column("offloaded").to_numpy(zero_copy_only=False) & (
        need > frames.column("rate_bps").to_numpy()
    )
    if not over.any():
        return []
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
    return [
        {
            "policy": str(row["policy"]),
            "service": str(row["service"]),
            "config": str(row["config"]),
            "sustained_mbps": row["need_bps_max"] / 1e6,
            "rate_mbps_min": row["rate_bps_min"] / 1e6,
            "rate_mbps_max": row["rate_bps_max"] / 1e6,
            "frames": row["late_count"],
            "late_fraction": row["late_sum"] / row["late_count"],
        }
        for row in grouped.to_pylist()
    ]


def summary(
    frames: pa.Table,
    periods: pa.Table,
    traces: Sequence[Mapping[str, Any]],
    policies_order: Sequence[str],
    fps: Mapping[str, float],
) -> dict[str, Any]:
    """The summary of a replay's log. `traces` lists {"name", "duration_s", "mean_mbps"} per
    trace (properties of the traces, in order), `policies_order` the policies in the order
    they are reported, `fps` each service's frame rate (in the bundle's service order)."""
    services = list(fps)
    per_trace = _service_totals(frames, GROUPS)
    pooled = _service_totals(frames, GROUPS[1:])
    policies = _policies(pooled, policies_order, services)
    findings = sustained_over_rate(frames, fps)
    fell_back = pc.is_valid(periods.column("fallback"))
    first = pc.equal(periods.column("service").cast(pa.string()), periods.column("service")[0])
    counted = periods.filter(pc.and_(fell_back, first)) if periods.num_rows else periods
    fallback_periods: dict[str, int] = {}
    for policy in _pylist(counted, "policy"):
        fallback_periods[policy] = fallback_periods.get(policy, 0) + 1
    for policy, m in policies.items():
        m["fallback_periods"] = fallback_periods.get(policy, 0)
    entries = []
    for trace in traces:
        mine = {(p, s): t for (n, p, s), t in per_trace.items() if n == trace["name"]}
        entries.append({**trace, "policies": _policies(mine, policies_order, services)})
    order = {p: k for k, p in enumerate(policies_order)}
    findings.sort(key=lambda f: (order.get(f["policy"], len(order)), f["service"], f["config"]))
    return {"traces": entries, "policies": policies, "sustained_over_rate": findings}
