"""The bundle report (`turbo-curves report`): one self-contained HTML file a person can read
offline and send on: the bundle's provenance and settings, the stage tables of the profiles
given, the service curves at chosen RTTs, the allocation over bandwidth, TURBO's gain over
the on-vehicle models and, when given, a replay's summary (docs/report.md).

Figures are `curves.plot`'s, rendered to PNG and embedded as base64 `data:` images; the
numbers are `curves.simulate`'s and `Bundle.allocate`'s. The page loads nothing: no script,
no external style or font, and a Content-Security-Policy that forbids any request but its own
`data:` images, so viewing it never touches the network.
"""

from __future__ import annotations

import base64
import html
import math
import tempfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from curves import simulate as sim
from curves.bundle import Bundle
from curves.errors import CurvesInputError
from curves.plot import plot_heatmap, plot_policies, plot_service_curves, trust_notes
from formats.atomic import atomic_output
from formats.digest import file_sha256
from formats.errors import FormatError
from formats.header import toolkit_version
from formats.metadata import read_metadata
from formats.profile import Profile, read_profile

DEFAULT_RTTS_MS = (20.0, 50.0, 100.0)
"""The RTTs the report draws when none are given (those within the bundle's grid)."""
CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"
"""What the page may load: its own data: images and inline style, nothing else."""
REPLAY_METRICS = ("mean_accuracy", "late_fraction", "frames", "offloaded_fraction", "gain_over_b0")
"""The per-policy keys of a replay summary (issue 21), shown first and in this order."""
STYLE = """
body { font-family: sans-serif; max-width: 70em; margin: 1em auto; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1em; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.15em 0.5em; text-align: left; }
td.n { text-align: right; font-variant-numeric: tabular-nums; }
figure { margin: 1em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { font-size: 0.9em; color: #444; max-width: 60em; }
.note { color: #8a4b00; }
"""


# --- HTML pieces -------------------------------------------------------------------------------


def _e(value: object) -> str:
    """Text for the page, escaped (service names and notes come from files)."""
    return html.escape(str(value), quote=True)


def _number(value: object) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        return f"{value:.4g}"
    return _e(value)


def _table(headers: Sequence[str], rows: Iterable[Sequence[object]]) -> str:
    """A table; numbers right-aligned, None as a dash, everything escaped."""
    head = "".join(f"<th>{_e(h)}</th>" for h in headers)
    body = "".join(
        "<tr>"
        + "".join(
            f'<td class="n">{_number(v)}</td>'
            if isinstance(v, (int, float)) or v is None
            else f"<td>{_e(v)}</td>"
            for v in row
        )
        + "</tr>"
        for row in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _paragraphs(texts: Iterable[str], css: str = "") -> str:
    cls = f' class="{css}"' if css else ""
    return "".join(f"<p{cls}>{_e(t)}</p>" for t in texts)


@dataclass(frozen=True)
class Figure:
    """An embedded figure: its PNG, what it shows (alt) and the caption that explains it."""

    png: bytes
    alt: str
    caption: str

    def html(self) -> str:
        data = base64.b64encode(self.png).decode("ascii")
        return (
            f'<figure><img src="data:image/png;base64,{data}" alt="{_e(self.alt)}">'
            f"<figcaption>{_e(self.caption)}</figcaption></figure>"
        )


def render(draw: Callable[[Path], object]) -> bytes:
    """The PNG a `curves.plot` function writes, read back from a temporary folder."""
    with tempfile.TemporaryDirectory(prefix="turbo-report-") as folder:
        path = Path(folder) / "figure.png"
        draw(path)
        return path.read_bytes()


# --- sections ----------------------------------------------------------------------------------


def _grid_text(grid: Sequence[float]) -> str:
    return f"{grid[0]:g}-{grid[-1]:g} ms ({len(grid)} points)"


def provenance_section(bundle: Bundle) -> str:
    """Where the bundle's numbers come from: its inputs, accuracies, settings, warnings."""
    m = bundle.manifest
    toolkit = m.get("toolkit") or {}
    parts = [
        "<h2>Provenance</h2>",
        _table(
            ("", ""),
            [
                ("bundle", bundle.path),
                ("bundle ID", bundle.bundle_id),
                ("schema", m.get("schema_version")),
                ("created", m.get("created")),
                ("toolkit", f"{toolkit.get('name', '?')} {toolkit.get('version', '?')}"),
                ("statistic of t_exec", m.get("statistic")),
                ("late on-vehicle models earn", m.get("late_fallback", "keep")),
                ("download charged", bool(m.get("charge_download", False))),
                ("RTT grid", _grid_text(bundle.rtt_grid_ms)),
                ("frontier", _frontier_text(m.get("frontier") or {})),
            ],
        ),
        _paragraphs([bundle.accuracy_provenance()]),
        _paragraphs([*bundle.late_floor_sentences(), *trust_notes(bundle)], "note"),
        "<h3>Services</h3>",
        _table(
            ("service", "task", "SLO [ms]", "f_s(u)", "configurations", "accuracy sources"),
            _service_rows(bundle),
        ),
        "<h3>Inputs</h3>",
        _table(
            ("role", "path", "SHA-256"),
            [(i.get("role"), i.get("path"), i.get("sha256")) for i in m.get("inputs", [])],
        ),
    ]
    weak = m.get("weak_rows", [])
    if weak:
        parts += [
            f"<h3>Weak rows ({len(weak)}, built with --allow-weak)</h3>",
            _table(
                ("service", "config", "stage", "why"),
                [(w.get("service"), w.get("config"), w.get("stage"), w.get("why")) for w in weak],
            ),
        ]
    warnings = m.get("warnings", [])
    if warnings:
        parts.append(f"<details><summary>Build warnings ({len(warnings)})</summary>")
        parts += [_paragraphs(warnings), "</details>"]
    return "".join(parts)


def _frontier_text(frontier: Mapping[str, Any]) -> str:
    if not frontier:
        return "exact"
    epsilon = frontier.get("epsilon", 0)
    text = (
        "exact"
        if not epsilon
        else f"epsilon {epsilon:g}"
        + (" of each RTT's best utility" if frontier.get("relative") else "")
    )
    per_rtt = frontier.get("epsilon_per_rtt") or []
    stored = sum(e is not None for e in per_rtt)
    if stored < len(per_rtt):
        text += (
            f"; stored at {stored} of {len(per_rtt)} RTTs (at most {frontier.get('max_points')} "
            "points), solved exactly by branch and bound elsewhere"
        )
    return text


def _service_rows(bundle: Bundle) -> list[tuple[object, ...]]:
    configs = bundle.configurations.select(["service", "accuracy_source"]).to_pylist()
    rows: list[tuple[object, ...]] = []
    for spec in bundle.manifest["services"]:
        sources: dict[str, int] = {}
        for c in configs:
            if c["service"] == spec["name"]:
                sources[c["accuracy_source"]] = sources.get(c["accuracy_source"], 0) + 1
        weight = spec.get("weight") or {}
        rows.append(
            (
                spec["name"],
                spec.get("task"),
                spec.get("slo_ms"),
                f"{weight.get('a', 1):g} u + {weight.get('b', 0):g}",
                sum(sources.values()),
                ", ".join(f"{n} {s}" for s, n in sorted(sources.items())),
            )
        )
    return rows


@dataclass(frozen=True)
class ProfileInput:
    """A profile given with --profile: its path, its contents and its digest."""

    path: str
    profile: Profile
    sha256: str


def read_profiles(paths: Sequence[str | Path]) -> tuple[ProfileInput, ...]:
    """Each profile read and validated (formats.profile; FormatError for a bad one)."""
    return tuple(ProfileInput(str(p), read_profile(p), file_sha256(p)) for p in paths)


def _flags(row: Mapping[str, Any]) -> str:
    flags = []
    if row.get("enough_for_p99") is False:
        flags.append("too few for a P99")
    flags += [name for name in ("noisy", "interfered") if row.get(name)]
    return ", ".join(flags)


def _record(meta: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    """A metadata object, {} where the profile has none (profiles made by hand lack them)."""
    value = meta.get(key)
    return value if isinstance(value, dict) else {}


def profile_section(bundle: Bundle, profile: ProfileInput) -> str:
    """One profile's stage table, and whether the bundle was built from it."""
    meta = profile.profile.meta
    device, status = _record(meta, "device"), _record(meta, "status")
    roles = [
        i.get("role")
        for i in bundle.manifest.get("inputs", [])
        if i.get("sha256") == profile.sha256
    ]
    used = (
        f"an input of this bundle ({', '.join(map(str, roles))})"
        if roles
        else "not an input of this bundle (its SHA-256 is not among the bundle's inputs)"
    )
    rows = [
        (
            sid,
            r.get("op"),
            r.get("device"),
            r.get("n"),
            r.get("p50_ms"),
            r.get("p99_ms"),
            r.get("p99_upper_ms"),
            None if r.get("bits_p99") is None else r["bits_p99"] / 1e6,
            _flags(r),
        )
        for sid, r in profile.profile.stages.items()
    ]
    return "".join(
        [
            f"<h3>{_e(profile.path)}</h3>",
            _table(
                ("", ""),
                [
                    ("SHA-256", profile.sha256),
                    ("used", used),
                    ("role", meta.get("role")),
                    ("device", f"{device.get('class', '?')} ({device.get('name', '?')})"),
                    ("created", meta.get("created")),
                    ("complete", status.get("complete")),
                ],
            ),
            _table(
                (
                    "stage",
                    "op",
                    "device",
                    "n",
                    "P50 [ms]",
                    "P99 [ms]",
                    "P99 bound [ms]",
                    "payload P99 [Mb]",
                    "flags",
                ),
                rows,
            ),
        ]
    )


def _identical_groups(bundle: Bundle, rtt_ms: float) -> list[list[str]]:
    """Services whose staircases are the same at this RTT (their lines overlap)."""
    groups: dict[tuple[tuple[str, float, float], ...], list[str]] = {}
    for curve in bundle.curves(rtt_ms):
        key = tuple((s.config, s.bandwidth_bps, s.utility) for s in curve.steps)
        groups.setdefault(key, []).append(curve.service)
    return [g for g in groups.values() if len(g) > 1]


def curves_section(bundle: Bundle, rtt_ms: float) -> str:
    """The service curves at one RTT (plot_service_curves) and their steps."""
    used = bundle.rtt_grid_ms[bundle.grid_index(rtt_ms)]
    overlap = _identical_groups(bundle, rtt_ms)
    caption = (
        "One staircase per service: U_s(b), the utility f_s(accuracy) of the best "
        "configuration whose critical bandwidth b_c = S / (t_SLO - t_exec - t_RTT) fits the "
        "bandwidth b given to the service; step 0 (b = 0) is its on-vehicle model."
    )
    if overlap:
        caption += (
            " Identical staircases overlap, so one line shows several services: "
            + ("; ".join(", ".join(g) for g in overlap))
            + "."
        )
    if used != rtt_ms:
        caption += f" RTT {rtt_ms:g} ms lies between grid points: the curves of {used:g} ms."
    figure = Figure(
        render(lambda path: plot_service_curves(bundle, rtt_ms, path)),
        f"service utility curves at RTT {used:g} ms",
        caption,
    )
    tables = "".join(
        f"<h4>{_e(curve.service)}</h4>"
        + _table(
            ("step", "config", "b_c [Mbps]", "accuracy", "utility"),
            [
                (i, s.config, s.bandwidth_mbps, s.accuracy, s.utility)
                for i, s in enumerate(curve.steps)
            ],
        )
        for curve in bundle.curves(rtt_ms)
    )
    return (
        f"<h3>RTT {rtt_ms:g} ms</h3>{figure.html()}"
        f"<details><summary>Steps at RTT {used:g} ms</summary>{tables}</details>"
    )


def _policy_caption(
    names: Sequence[str], left_out: str | None, b0_zero: bool, bundle: Bundle
) -> str:
    meaning = {
        "B0": "B0: every service on its on-vehicle model (no bandwidth).",
        "B1": f"B1: every service sends {sim.B1_CONFIG} (a service without it, its only cloud "
        "configuration), with an equal share B/n of the bandwidth.",
        "B2": f"B2: the same with {sim.B2_CONFIG}.",
        "TURBO": "TURBO: the best step per service within B over every configuration (the "
        "optimal allocation, as the vehicle's exact allocator gives it).",
    }
    text = " ".join(meaning[n] for n in names)
    text += " Mean accuracy is over services (raw accuracy, not f_s-weighted)."
    if left_out:
        text += f" B1 and B2 are left out: {left_out}."
    if b0_zero:
        text += " B0 is 0 because every on-vehicle model misses its SLO on the machine it was "
        text += "profiled on and earns nothing: " + " ".join(bundle.late_floor_sentences())
    return text


def allocation_section(
    bundle: Bundle, services: Sequence[sim.Service], rtt_ms: float, bandwidths_mbps: Sequence[float]
) -> str:
    """The policies over bandwidth at one RTT (simulate, plot_policies) and TURBO's allocation
    at every bandwidth where it changes (`Bundle.allocate`)."""
    bandwidths_bps = [b * 1e6 for b in bandwidths_mbps]
    policies = sim.baseline_policies()
    left_out = None
    try:
        rows = sim.simulate(services, policies, bandwidths_bps, [rtt_ms / 1e3], bundle.rtt_grid_ms)
    except ValueError as exc:  # a service that offers no B1/B2 configuration
        left_out = str(exc)
        policies = (policies[0], policies[-1])
        rows = sim.simulate(services, policies, bandwidths_bps, [rtt_ms / 1e3], bundle.rtt_grid_ms)
    b0_zero = all(r.mean_accuracy == 0.0 for r in rows if r.policy == "B0")
    caption = _policy_caption([p.name for p in policies], left_out, b0_zero, bundle)
    series: dict[str, list[float]] = {}
    for r in rows:
        series.setdefault(r.policy, []).append(r.mean_accuracy)
    same: dict[tuple[float, ...], list[str]] = {}
    for name, values in series.items():
        same.setdefault(tuple(values), []).append(name)
    overlap = [" and ".join(names) for names in same.values() if len(names) > 1]
    if overlap:
        caption += f" Lines that coincide at every bandwidth hide each other: {'; '.join(overlap)}."
    figure = Figure(
        render(lambda path: plot_policies(rows, path, bundle.accuracy_provenance())),
        f"mean accuracy of the policies over bandwidth at RTT {rtt_ms:g} ms",
        caption,
    )
    names = list(bundle.services)
    changes: list[tuple[object, ...]] = []
    notes: set[str] = set()
    previous: tuple[str, ...] | None = None
    for bandwidth in bandwidths_mbps:
        allocation = bundle.allocate(bandwidth, rtt_ms)
        notes.update(t for t in (allocation.note, allocation.fallback) if t)
        chosen = tuple(c.config for c in allocation.services)
        if chosen != previous:
            mean = sum(c.accuracy for c in allocation.services) / len(allocation.services)
            changes.append((bandwidth, *chosen, allocation.allocated_bps / 1e6, mean))
            previous = chosen
    table = _table(("from B [Mbps]", *names, "sum of b_c [Mbps]", "mean accuracy"), changes)
    return (
        f"<h3>RTT {rtt_ms:g} ms</h3>{figure.html()}{_paragraphs(sorted(notes), 'note')}"
        f"<details><summary>TURBO's allocation at RTT {rtt_ms:g} ms, from each bandwidth of "
        f"the grid where it changes ({len(changes)} rows)</summary>{table}</details>"
    )


def heatmap_section(
    bundle: Bundle,
    services: Sequence[sim.Service],
    rtts_ms: Sequence[float],
    bandwidths_mbps: Sequence[float],
) -> str:
    """TURBO's gain over B0 over bandwidth x RTT (sim.heatmap, plot_heatmap)."""
    rows = sim.heatmap(
        services, [b * 1e6 for b in bandwidths_mbps], [r / 1e3 for r in rtts_ms], bundle.rtt_grid_ms
    )
    mapping = sim.rtt_mapping(rows)
    caption = (
        "Colour: TURBO's mean accuracy minus B0's (every service on its on-vehicle model), in "
        "accuracy points, at each total uplink bandwidth (x) and RTT (y)."
    )
    if mapping:
        caption += f" {mapping}"
    figure = Figure(
        render(lambda path: plot_heatmap(rows, path, bundle.accuracy_provenance())),
        "TURBO's gain over B0 over bandwidth and RTT",
        caption,
    )
    return figure.html()


# --- replay ------------------------------------------------------------------------------------


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _metrics(where: str, value: object) -> dict[str, float | None]:
    """A mapping of metric names to numbers (or null), checked."""
    if not isinstance(value, Mapping):
        raise CurvesInputError(f"replay summary: {where} is not an object")
    found: dict[str, float | None] = {}
    for key, number in value.items():
        if key == "services":
            continue
        if number is not None and not _is_number(number):
            raise CurvesInputError(f"replay summary: {where} {key!r} is {number!r}, not a number")
        found[str(key)] = number
    return found


def _columns(rows: Iterable[Mapping[str, object]]) -> list[str]:
    seen = dict.fromkeys(k for row in rows for k in row)
    return [
        *(m for m in REPLAY_METRICS if m in seen),
        *(k for k in seen if k not in REPLAY_METRICS),
    ]


def replay_section(summary: object) -> str:
    """A replay's summary (the dict `turbo-curves replay --json` prints, issue 21: `traces`
    [{name, duration_s, mean_mbps}], `policies` {policy: {metric: number}} with an optional
    `services` {service: {metric: number}} each) as tables; CurvesInputError naming what is
    malformed."""
    if not isinstance(summary, Mapping):
        raise CurvesInputError("replay summary is not an object")
    traces, policies = summary.get("traces"), summary.get("policies")
    if not isinstance(traces, list) or not isinstance(policies, Mapping) or not policies:
        raise CurvesInputError("replay summary needs a list 'traces' and an object 'policies'")
    trace_rows = []
    for i, trace in enumerate(traces):
        if not (
            isinstance(trace, Mapping)
            and isinstance(trace.get("name"), str)
            and _is_number(trace.get("duration_s"))
            and _is_number(trace.get("mean_mbps"))
        ):
            raise CurvesInputError(
                f"replay summary: trace {i} is not {{name, duration_s, mean_mbps}}"
            )
        trace_rows.append((trace["name"], trace["duration_s"], trace["mean_mbps"]))
    per_policy = {str(p): _metrics(f"policy {p!r}", m) for p, m in policies.items()}
    per_service = {}
    for policy, m in policies.items():
        services = m.get("services") if isinstance(m, Mapping) else None
        if services is None:
            continue
        if not isinstance(services, Mapping):
            raise CurvesInputError(f"replay summary: policy {policy!r} services is not an object")
        for service, values in services.items():
            where = f"policy {policy!r} service {service!r}"
            per_service[str(policy), str(service)] = _metrics(where, values)
    columns = _columns(per_policy.values())
    parts = [
        "<h2>Replay</h2>",
        "<p>Each policy replayed over the network traces below (turbo-curves replay): "
        "the mean delivered accuracy over services and frames, and the fraction of frames "
        "late (the car used its on-vehicle result).</p>",
        _table(("trace", "duration [s]", "mean uplink [Mbps]"), trace_rows),
        _table(
            ("policy", *columns), [(p, *(m.get(c) for c in columns)) for p, m in per_policy.items()]
        ),
    ]
    if per_service:
        service_columns = _columns(per_service.values())
        parts += [
            "<h3>Per service</h3>",
            _table(
                ("policy", "service", *service_columns),
                [(p, s, *(m.get(c) for c in service_columns)) for (p, s), m in per_service.items()],
            ),
        ]
    return "".join(parts)


def read_replay_summary(path: str | Path) -> object:
    """The summary a `turbo-curves replay` output Parquet carries in its `turbo` metadata
    (formats.metadata), under the key `summary` (issue 21: what its --json prints);
    FormatError when the file has none. The merge point with the replay command: its
    docs/replay-format.md names the metadata's kind and key."""
    meta = read_metadata(path)
    if "summary" not in meta:
        raise FormatError(f"{path}: its 'turbo' metadata has no replay summary")
    return meta["summary"]


# --- the page ----------------------------------------------------------------------------------


def report_rtts(bundle: Bundle, rtts_ms: Sequence[float] | None) -> tuple[float, ...]:
    """The RTTs to draw: those given (each within the bundle's grid, else CurvesInputError),
    or the defaults within the grid (its first point when none is)."""
    grid = bundle.rtt_grid_ms
    if rtts_ms is None:
        inside = tuple(r for r in DEFAULT_RTTS_MS if grid[0] <= r <= grid[-1])
        return inside or (grid[0],)
    for rtt in rtts_ms:
        bundle.curves(rtt)  # raises for an RTT outside the grid
    return tuple(rtts_ms)


def build_report(
    bundle: Bundle,
    rtts_ms: Sequence[float],
    bandwidths_mbps: Sequence[float],
    heatmap_rtts_ms: Sequence[float],
    profiles: Sequence[ProfileInput] = (),
    replay: object = None,
) -> str:
    """The whole page. `replay` is a replay summary (`replay_section`), checked first so a
    malformed one fails before any figure is drawn."""
    replay_html = "" if replay is None else replay_section(replay)
    services = sim.bundle_services(bundle)
    now = datetime.now(timezone.utc).isoformat(timespec="seconds")
    body = [
        f"<h1>TURBO bundle report: {_e(Path(bundle.path).name)}</h1>",
        f"<p>Made by turbo-curves report (turbo-toolkit {_e(toolkit_version())}) at {now} "
        "from the files named below; every figure is drawn from the bundle's stored "
        "configurations and curves.</p>",
        provenance_section(bundle),
    ]
    if profiles:
        body.append("<h2>Profiles</h2>")
        body += [profile_section(bundle, p) for p in profiles]
    body.append("<h2>Service curves</h2>")
    body += [curves_section(bundle, rtt) for rtt in rtts_ms]
    body.append("<h2>Allocation over bandwidth</h2>")
    body += [allocation_section(bundle, services, rtt, bandwidths_mbps) for rtt in rtts_ms]
    body += ["<h2>Gain over the on-vehicle models</h2>"]
    body.append(heatmap_section(bundle, services, heatmap_rtts_ms, bandwidths_mbps))
    body.append(replay_html)
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f'<meta http-equiv="Content-Security-Policy" content="{CSP}">'
        f"<title>TURBO report: {_e(Path(bundle.path).name)}</title>"
        f"<style>{STYLE}</style></head><body>{''.join(body)}</body></html>\n"
    )


def write_report(path: str | Path, page: str) -> None:
    """Write the page atomically (formats.atomic)."""
    with atomic_output(path) as tmp:
        tmp.write_text(page, encoding="utf-8")
