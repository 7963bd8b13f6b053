"""The service utility curves of a bundle at one RTT, drawn like the paper's utility-curve
figures (`turbo-curves plot`). matplotlib is imported on first use, so importing this module
(as the CLI does) stays cheap; the vehicle's `curves.bundle` needs neither."""

from __future__ import annotations

import os
import textwrap
from pathlib import Path
from typing import TYPE_CHECKING

from curves.errors import CurvesInputError
from profiler.storage import atomic_output

if TYPE_CHECKING:
    from curves.bundle import Bundle

XSCALES = ("symlog", "linear")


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
    provenance = textwrap.wrap(bundle.accuracy_provenance(), 110)
    size = 6.5
    axes.text(
        0.0, 1.015, "\n".join(provenance), transform=axes.transAxes, fontsize=size, va="bottom"
    )
    axes.set_title(
        f"Service utility curves at RTT {used:g} ms", pad=8.0 + 1.25 * size * len(provenance)
    )
    axes.grid(alpha=0.3)
    axes.legend(fontsize="small")
    with atomic_output(Path(path)) as tmp:
        figure.savefig(tmp, format=fmt, dpi=150, bbox_inches="tight")
    return used
