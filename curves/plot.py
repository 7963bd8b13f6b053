"""The service utility curves of a bundle at one RTT, drawn like the paper's utility-curve
figures (`turbo-curves plot`). matplotlib is imported on first use, so importing this module
(as the CLI does) stays cheap; the vehicle's `curves.bundle` needs neither."""

from __future__ import annotations

import os
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from curves.errors import CurvesInputError
from formats.atomic import atomic_output

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from curves.bundle import Bundle

XSCALES = ("symlog", "linear")
SUBTITLE_WIDTH = 105
"""Characters per line of the small type under a figure's title."""
SUBTITLE_SIZE = 6.5
"""Font size (points) of that small type."""


def set_title_with_provenance(
    axes: Axes, title: str, provenance: str | None, notes: Sequence[str] = ()
) -> None:
    """The title, and under it in small type between title and axes: the provenance (e.g.
    `Bundle.accuracy_provenance()`) and any notes, each wrapped to SUBTITLE_WIDTH. Every
    figure of the toolkit (`plot`, `simulate`) lays its subtitle out with this."""
    texts = [text for text in (provenance, *notes) if text]
    lines = [line for text in texts for line in textwrap.wrap(text, SUBTITLE_WIDTH)]
    if not lines:
        axes.set_title(title)
        return
    axes.text(
        0.0,
        1.015,
        "\n".join(lines),
        transform=axes.transAxes,
        fontsize=SUBTITLE_SIZE,
        va="bottom",
    )
    axes.set_title(title, pad=8.0 + 1.25 * SUBTITLE_SIZE * len(lines))


def figure_format(path: str | os.PathLike[str]) -> str:
    """The image format a figure path names by its suffix; CurvesInputError when matplotlib
    cannot write it (checked before any work, so nothing is written)."""
    from matplotlib.backend_bases import FigureCanvasBase

    file = Path(path)
    fmt = file.suffix.lstrip(".").lower()
    if fmt not in FigureCanvasBase.get_supported_filetypes():
        raise CurvesInputError(f"{file}: unknown image format {fmt!r}")
    return fmt


def plot_service_curves(
    bundle: Bundle, rtt_ms: float, path: str | os.PathLike[str], xscale: str = "symlog"
) -> float:
    """Draw every service's staircase U_s(b) at the grid RTT at or above `rtt_ms`, with the
    bundle's accuracy provenance under the title, and write it atomically to `path` (format
    from the suffix). Returns the grid RTT drawn (ms)."""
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
    for curve in curves:
        x = [step.bandwidth_mbps for step in curve.steps] + [right]
        y = [step.utility for step in curve.steps]
        axes.step(x, [*y, y[-1]], where="post", label=curve.service, alpha=0.8)
    axes.set_xlim(0, right)
    if xscale == "symlog":  # steps span 1 Mbps (motion) to Gbps (raw images)
        axes.set_xscale("symlog", linthresh=1.0)
    axes.set_xlabel("bandwidth allocated to the service [Mbps]")
    axes.set_ylabel("service utility $f_s(U_s)$")
    set_title_with_provenance(
        axes, f"Service utility curves at RTT {used:g} ms", bundle.accuracy_provenance()
    )
    axes.grid(alpha=0.3)
    axes.legend(fontsize="small")
    with atomic_output(Path(path)) as tmp:
        figure.savefig(tmp, format=fmt, dpi=150, bbox_inches="tight")
    return used
