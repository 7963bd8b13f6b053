"""A window's curves (paper section 5.1.1, the N-windowed policy): the bundle's stored
configurations with the window's accuracies (formats.windows; configurations without one keep
the bundle's), recompiled at one grid RTT.

Cost: the base curves are a frontier lookup (microseconds); a window recomputes every
service's staircase from its stored configurations (a sort and a running maximum over each
service's configurations at that RTT) and the allocator then builds the window's application
frontier: milliseconds for the paper's space (5 services x 49 configurations). `Bundle`
caches a window's curves per (window, grid RTT). The compiler's records load here, on the
first window allocation, never with `from curves import Bundle`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace

from curves.compile import Resolution, service_candidates
from curves.utility import ServiceCurve, service_curve


def curves_with_accuracies(
    resolution: Resolution, accuracy: Mapping[tuple[str, str], float], rtt_s: float
) -> tuple[ServiceCurve, ...]:
    """The service curves at `rtt_s` (a grid RTT) of `resolution`'s configurations, each
    (service, config)'s accuracy replaced by `accuracy`'s where it has one (service order)."""
    configs = tuple(
        replace(c, accuracy=float(accuracy.get((c.service, c.row.config), c.accuracy)))
        for c in resolution.configurations
    )
    changed = replace(resolution, configurations=configs)
    return tuple(
        service_curve(s.name, service_candidates(changed, s), rtt_s, s.slo_ms / 1e3)
        for s in changed.services
    )
