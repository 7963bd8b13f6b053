"""A window's curves (paper section 5.1.1, the N-windowed policy): the bundle's stored
configurations with the window's accuracies (formats.windows; configurations without one keep
the bundle's), recompiled at one grid RTT.

Cost: a window recomputes every service's staircase at that grid RTT from the stored
configurations (a sort and a running maximum over each service's configurations), once per
(window, grid RTT), and `Bundle` allocates it by branch and bound (`curves.knapsack`) from its
cache. The compiler's records load here, on the first window allocation, never with
`from curves import Bundle`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace

from curves.compile import Resolution, Settings, late_utility, service_candidates
from curves.utility import ServiceCurve, service_curve


def curves_with_accuracies(
    settings: Settings,
    resolution: Resolution,
    accuracy: Mapping[tuple[str, str], float],
    rtt_ms: float,
) -> tuple[ServiceCurve, ...]:
    """The service curves at `rtt_ms` (a grid RTT) of `resolution`'s configurations, each
    (service, config)'s accuracy replaced by `accuracy`'s where it has one (service order),
    under the bundle's settings (its late-fallback rule among them)."""
    configs = tuple(
        replace(c, accuracy=float(accuracy.get((c.service, c.row.config), c.accuracy)))
        for c in resolution.configurations
    )
    changed = replace(resolution, configurations=configs)
    return tuple(
        service_curve(
            s.name,
            service_candidates(changed, s, settings.charge_download),
            rtt_ms,
            s.slo_ms,
            late_utility(settings, s),
        )
        for s in changed.services
    )
