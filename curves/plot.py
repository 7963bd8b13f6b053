"""Every figure of the toolkit: a bundle's service utility curves at one RTT, drawn like the
paper's utility-curve figures (`turbo-curves plot`), and the simulation figures of
`curves.simulate` (`turbo-curves simulate --output`) and of replay (`turbo-curves replay
--plot`). matplotlib is imported here only, on
first use, so importing this module (as the CLI does) stays cheap; the vehicle's
`curves.bundle` needs neither."""

from __future__ import annotations

import os
import textwrap
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from curves.errors import CurvesInputError
from curves.simulate import Policy, SimulationRow, gain_over_b0, rtt_mapping
from formats.atomic import atomic_output

if TYPE_CHECKING:
    import pyarrow as pa
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from curves.bundle import Bundle
    from curves.utility import ServiceCurve

XSCALES = ("symlog", "linear")
NOTE_WIDTH = 120
"""Characters per line of the small type under a figure's axes."""
NOTE_SIZE = 6.5
"""Font size (points) of that small type."""
LABEL_WIDTH = 34
"""Characters per line of a legend entry that names several services."""
NOTE_OFFSET = 36.0
"""Points from the bottom of the axes to the notes' first line: below tick labels and the
x label."""


def set_title_with_provenance(
    axes: Axes, title: str, provenance: str | None, notes: Sequence[str] = ()
) -> None:
    """The title above the axes, and the provenance (e.g. `Bundle.accuracy_provenance()`) and
    any notes in small type under them, each wrapped to NOTE_WIDTH: the figure grows below
    for what there is to say (`_save` keeps it in), and the plot keeps its height. Every
    figure of the toolkit (`plot`, `simulate`) lays its notes out with this."""
    axes.set_title(title)
    texts = [text for text in (provenance, *notes) if text]
    lines = [line for text in texts for line in textwrap.wrap(text, NOTE_WIDTH)]
    if not lines:
        return
    axes.annotate(
        "\n".join(lines),
        xy=(0.0, 0.0),
        xycoords="axes fraction",
        xytext=(0.0, -NOTE_OFFSET),
        textcoords="offset points",
        fontsize=NOTE_SIZE,
        va="top",
        annotation_clip=False,
    )


def figure_format(path: str | os.PathLike[str]) -> str:
    """The image format a figure path names by its suffix; CurvesInputError when matplotlib
    cannot write it (checked before any work, so nothing is written)."""
    from matplotlib.backend_bases import FigureCanvasBase

    file = Path(path)
    fmt = file.suffix.lstrip(".").lower()
    if fmt not in FigureCanvasBase.get_supported_filetypes():
        raise CurvesInputError(f"{file}: unknown image format {fmt!r}")
    return fmt


def trust_notes(bundle: Bundle) -> tuple[str, ...]:
    """What the title must say about the bundle's numbers: payloads from built-in stand-in
    frames, and rows built with --allow-weak."""
    sources = bundle.configurations.column("source").to_pylist()
    stand_ins = sum("stand-in frames" in (s or "") for s in sources)
    weak = bundle.manifest.get("weak_rows", [])
    notes = []
    if stand_ins:
        notes.append(f"payloads of {stand_ins} configurations from built-in stand-in frames")
    if weak:
        notes.append(weak_note(weak))
    return tuple(notes)


def weak_note(weak: Sequence[object]) -> str:
    """The one-line note for rows built with --allow-weak (the manifest's weak_rows)."""
    return f"{len(weak)} weak rows (too few samples/frames, noisy or interfered)"


def late_note(bundle: Bundle) -> str | None:
    """The on-vehicle models that miss their SLO (`Bundle.late_floor_sentences`), in one line
    for a figure: grouped by model, time and SLO."""
    from curves.compile import LateFloor

    bundle.late_floor_sentences()  # BundleError for a malformed entry
    groups: dict[tuple[str, float, float], list[str]] = {}
    for entry in bundle.manifest.get("late_on_vehicle", []):
        floor = LateFloor(**entry)
        groups.setdefault((floor.config, floor.t_exec_ms, floor.slo_ms), []).append(floor.service)
    if not groups:
        return None
    worth = (
        "so they earn nothing (the paper's rule)"
        if bundle.manifest.get("late_fallback", "keep") == "zero"
        else "yet count as on time (--late-fallback keep)"
    )
    late = "; ".join(
        f"{config} takes {t:g} ms against a {slo:g} ms SLO on {', '.join(services)}"
        for (config, t, slo), services in groups.items()
    )
    return f"Late on the vehicle profiled: {late}, {worth}."


def figure_notes(bundle: Bundle) -> tuple[str, ...]:
    """What every figure of a bundle says under its axes besides the provenance."""
    late = late_note(bundle)
    return (*([late] if late else []), *trust_notes(bundle))


def _same_curves(curves: Sequence[ServiceCurve]) -> list[tuple[str, ServiceCurve]]:
    """Services whose staircases are identical (the cameras of one table) drawn once, labelled
    with all their names: one line over another would hide it and its legend entry."""
    groups: dict[tuple[tuple[float, float], ...], list[ServiceCurve]] = {}
    for curve in curves:
        key = tuple((step.bandwidth_mbps, step.utility) for step in curve.steps)
        groups.setdefault(key, []).append(curve)
    return [
        (
            same[0].service
            if len(same) == 1
            else textwrap.fill(f"{', '.join(c.service for c in same)} (identical)", LABEL_WIDTH),
            same[0],
        )
        for same in groups.values()
    ]


def plot_service_curves(
    bundle: Bundle, rtt_ms: float, path: str | os.PathLike[str], xscale: str = "symlog"
) -> float:
    """Draw every service's staircase U_s(b) at the grid RTT at or above `rtt_ms` (services
    with identical staircases as one line), with the bundle's accuracy provenance and notes
    under the axes, and write it atomically to `path` (format from the suffix). Returns the
    grid RTT drawn (ms)."""
    fmt = figure_format(path)
    if xscale not in XSCALES:
        raise CurvesInputError(f"xscale {xscale!r} is not one of {', '.join(XSCALES)}")
    from matplotlib.figure import Figure

    curves = bundle.curves(rtt_ms)
    used = bundle.rtt_grid_ms[bundle.grid_index(rtt_ms)]
    figure = Figure(figsize=(7, 4))
    axes = figure.add_subplot()
    top = max(step.bandwidth_mbps for curve in curves for step in curve.steps)
    right = max(top * 1.15, 1.0)
    for label, curve in _same_curves(curves):
        x = [step.bandwidth_mbps for step in curve.steps] + [right]
        y = [step.utility for step in curve.steps]
        axes.step(x, [*y, y[-1]], where="post", label=label, alpha=0.8)
    axes.set_xlim(0, right)
    if xscale == "symlog":  # steps span 1 Mbps (motion) to Gbps (raw images)
        axes.set_xscale("symlog", linthresh=1.0)
    axes.set_xlabel("bandwidth allocated to the service [Mbps]")
    axes.set_ylabel("service utility $f_s(U_s)$")
    set_title_with_provenance(
        axes,
        f"Service utility curves at RTT {used:g} ms",
        bundle.accuracy_provenance(),
        figure_notes(bundle),
    )
    axes.grid(alpha=0.3)
    axes.legend(fontsize="small")
    _save(figure, path, fmt, dpi=150)
    return used


def policy_legend(
    policies: Iterable[Policy], rows: Iterable[SimulationRow], split: str, bundle: Bundle
) -> tuple[dict[str, str], tuple[str, ...]]:
    """Each policy's legend entry (its name and meaning; B0's says why it is 0 where it is 0
    everywhere: its on-vehicle models miss their SLO) and the note that says how the
    policies that do not allocate optimally share the bandwidth."""
    policies, rows = list(policies), list(rows)
    legend = {p.name: f"{p.name}: {p.meaning}" if p.meaning else p.name for p in policies}
    b0 = [r.mean_accuracy for r in rows if r.policy == "B0"]
    if b0 and not any(b0) and late_note(bundle) is not None:
        legend["B0"] += " (0: each is late, see below)"
    shared = [p.name for p in policies if not p.optimal and p.name != "B0"]
    how = "equally (B/n each)" if split == "equal" else "max-min fair (water-filling)"
    optimal = [p.name for p in policies if p.optimal]
    notes = []
    if shared:
        notes.append(f"{', '.join(shared)} split the bandwidth {how} between the services")
    if optimal:
        notes.append(
            f"{', '.join(optimal)} allocate it by the application frontier (paper section 3.4)"
        )
    return legend, (f"{'; '.join(notes)}.",) if notes else ()


POLICIES_TITLE = "Mean accuracy across services vs bandwidth"
"""The title of `simulate`'s figure (the paper's Figure 5)."""
FACTORS_TITLE = "Factor analysis: what each part of TURBO adds"
"""The title of `simulate --factors`'s figure (the paper's Figure 7)."""


def plot_policies(
    rows: Iterable[SimulationRow],
    path: str | os.PathLike[str],
    provenance: str | None = None,
    *,
    notes: Sequence[str] = (),
    legend: Mapping[str, str] | None = None,
    title: str = POLICIES_TITLE,
) -> None:
    """Figure 5 / 7: mean accuracy versus total bandwidth, one line per policy (and RTT).

    `provenance` (e.g. `Bundle.accuracy_provenance()`) and `notes` (e.g. `figure_notes`) are
    printed under the axes, and so is which RTTs used another grid point's curves
    (`curves.simulate.rtt_mapping`); `legend` maps a policy to its entry (`policy_legend`).
    """
    fmt = figure_format(path)
    from matplotlib.figure import Figure

    rows = list(rows)
    series: dict[tuple[str, float], list[SimulationRow]] = {}
    for row in rows:
        series.setdefault((row.policy, row.rtt_s), []).append(row)
    several_rtts = len({rtt for _, rtt in series}) > 1
    figure = Figure(figsize=(6.4, 4.0))
    axes = figure.add_subplot()
    for (policy, rtt), points in series.items():
        points.sort(key=lambda r: r.bandwidth_bps)
        name = (legend or {}).get(policy, policy)
        axes.plot(
            [p.bandwidth_mbps for p in points],
            [100.0 * p.mean_accuracy for p in points],
            label=f"{name}, RTT {rtt * 1e3:g} ms" if several_rtts else name,
            drawstyle="steps-post",
        )
    axes.set_xlabel("total uplink bandwidth (Mbps)")
    axes.set_ylabel("mean accuracy across services (%)")
    if not several_rtts and series:
        title += f", RTT {next(iter(series))[1] * 1e3:g} ms"
    set_title_with_provenance(axes, title, provenance, (*notes, *_notes(rows)))
    axes.legend(fontsize="small", loc="best")
    axes.grid(alpha=0.3)
    _save(figure, path, fmt)


def plot_heatmap(
    rows: Iterable[SimulationRow],
    path: str | os.PathLike[str],
    provenance: str | None = None,
    *,
    notes: Sequence[str] = (),
) -> None:
    """Figure 1: TURBO's gain over B0 (accuracy points) over bandwidth x RTT; what B0 and
    TURBO are is said under the axes with `provenance` and `notes`."""
    fmt = figure_format(path)
    from matplotlib.figure import Figure

    rows = list(rows)
    bandwidths, rtts, gain = gain_over_b0(rows)
    figure = Figure(figsize=(6.4, 4.0))
    axes = figure.add_subplot()
    mesh = axes.pcolormesh(bandwidths / 1e6, rtts * 1e3, gain, shading="nearest", cmap="viridis")
    figure.colorbar(mesh, ax=axes, label="TURBO gain over B0 (accuracy points)")
    axes.set_xlabel("total uplink bandwidth (Mbps)")
    axes.set_ylabel("RTT (ms)")
    explained = (
        "B0: on-vehicle models only. TURBO: any configuration per service, bandwidth "
        "allocated optimally."
    )
    set_title_with_provenance(
        axes,
        "TURBO's mean accuracy gain over on-vehicle models (B0)",
        provenance,
        (explained, *notes, *_notes(rows)),
    )
    _save(figure, path, fmt)


def _notes(rows: Iterable[SimulationRow]) -> tuple[str, ...]:
    mapping = rtt_mapping(rows)
    return () if mapping is None else (mapping,)


def _save(figure: Figure, path: str | os.PathLike[str], fmt: str, dpi: float | None = None) -> None:
    """Write atomically (formats.atomic.atomic_output: temporary file beside it, fsync,
    rename, folder fsync; the parent folder is created): never a partial figure."""
    with atomic_output(Path(path)) as tmp:
        figure.savefig(tmp, format=fmt, dpi=dpi, bbox_inches="tight")


def plot_replay(
    frames: pa.Table,
    periods: pa.Table,
    path: str | os.PathLike[str],
    provenance: str | None = None,
) -> None:
    """`turbo-curves replay --plot`: for the first trace and `turbo` (else the first policy),
    a time series like the paper's live-drive figure (the link's capacity and the policy's
    estimate over the stacked per-service allocated rates; each service's delivered accuracy
    with its late frames marked), and below it the CDF of per-frame accuracy of every policy
    over all traces."""
    fmt = figure_format(path)
    import numpy as np
    import pyarrow as pa
    import pyarrow.compute as pc
    from matplotlib.figure import Figure

    trace = periods.column("trace")[0].as_py()
    policies = list(dict.fromkeys(frames.column("policy").cast(pa.string()).to_pylist()))
    shown = "turbo" if "turbo" in policies else policies[0]

    def one(table: pa.Table) -> pa.Table:
        mask = pc.and_(
            pc.equal(table.column("trace").cast(pa.string()), trace),
            pc.equal(table.column("policy").cast(pa.string()), shown),
        )
        return table.filter(mask)

    mine, log = one(periods), one(frames)
    services = list(dict.fromkeys(mine.column("service").cast(pa.string()).to_pylist()))
    figure = Figure(figsize=(7.5, 8.5), layout="constrained")
    link, delivered, cdf = figure.subplots(3, 1, gridspec_kw={"height_ratios": [3, 3, 2]})
    first = pc.equal(mine.column("service").cast(pa.string()), services[0])
    per_period = mine.filter(first)
    start = per_period.column("start_s").to_numpy()
    end = per_period.column("end_s").to_numpy()
    x = np.append(start, end[-1])
    rates = np.array(
        [
            mine.filter(pc.equal(mine.column("service").cast(pa.string()), s))
            .column("rate_bps")
            .to_numpy()
            for s in services
        ]
    )
    stacked = np.vstack([np.zeros(len(start)), np.cumsum(rates, axis=0)]) / 1e6
    for k, service in enumerate(services):
        link.fill_between(
            x,
            np.append(stacked[k], stacked[k][-1]),
            np.append(stacked[k + 1], stacked[k + 1][-1]),
            step="post",
            alpha=0.6,
            label=f"allocated to {service}",
        )
    for column, style, label in (
        ("capacity_bps", "-", "capacity (trace, mean per period)"),
        ("estimate_bps", "--", "estimate given to the policy (x headroom)"),
    ):
        y = per_period.column(column).to_numpy() / 1e6
        link.step(
            x,
            np.append(y, y[-1]),
            where="post",
            color="black",
            linestyle=style,
            linewidth=0.9,
            label=label,
        )
    link.set_ylabel("Mbps")
    link.set_xlim(x[0], x[-1])
    link.legend(fontsize="x-small", ncol=2, loc="upper right")
    link.grid(alpha=0.3)
    for service in services:
        rows = log.filter(pc.equal(log.column("service").cast(pa.string()), service))
        t = rows.column("capture_s").to_numpy()
        accuracy = rows.column("accuracy").to_numpy()
        late = rows.column("late").to_numpy(zero_copy_only=False)
        (line,) = delivered.plot(t, accuracy, drawstyle="steps-post", linewidth=0.8, label=service)
        delivered.plot(t[late], accuracy[late], "x", color=line.get_color(), markersize=3)
    delivered.plot([], [], "x", color="grey", label="late frame: the on-vehicle result is used")
    delivered.set_xlim(x[0], x[-1])
    delivered.set_xlabel("time in the trace (s)")
    delivered.set_ylabel("delivered accuracy")
    delivered.legend(fontsize="x-small", ncol=3, loc="lower right")
    delivered.grid(alpha=0.3)
    for policy in policies:
        values = np.sort(
            frames.filter(pc.equal(frames.column("policy").cast(pa.string()), policy))
            .column("accuracy")
            .to_numpy()
        )
        fraction = np.arange(1, len(values) + 1) / len(values)
        cdf.step(
            values, fraction, where="post", label=f"{policy} (mean {100 * values.mean():.2f}%)"
        )
    cdf.set_xlabel("per-frame delivered accuracy (all services, all traces)")
    cdf.set_ylabel("fraction of frames <= x")
    cdf.legend(fontsize="x-small", loc="upper left")
    cdf.grid(alpha=0.3)
    late = log.column("late").to_numpy(zero_copy_only=False)
    set_title_with_provenance(
        link,
        f"Replay of {shown} over {Path(trace).name}",
        provenance,
        (
            f"Top: the link and what {shown} allocated each period; middle: what each frame "
            f"delivered ({int(late.sum())} of {len(late)} frames late); bottom: every policy.",
        ),
    )
    _save(figure, path, fmt, dpi=150)
