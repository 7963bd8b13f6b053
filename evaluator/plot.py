"""The dynamic-utility figure (paper Figure 10): matplotlib, imported only here."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from evaluator.dynamic import PolicyResult
from evaluator.storage import atomic_output

LABELS = {"global": "Global\nstatic", "scenario": "Scenario\nstatic", "oracle": "Per-frame\noracle"}


def plot_policies(
    results: Sequence[PolicyResult], path: str | Path, bandwidth_mbps: float, rtt_ms: float
) -> None:
    """%pt improvement over on-vehicle-only per policy, static left to dynamic right: boxes
    at the 25/50/75th percentiles, whiskers at the 5th and 95th (as the paper's figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stats = [
        {
            "label": LABELS.get(r.policy, f"N={r.policy.removeprefix('window')}"),
            "whislo": r.percentiles["p5"],
            "q1": r.percentiles["p25"],
            "med": r.percentiles["p50"],
            "q3": r.percentiles["p75"],
            "whishi": r.percentiles["p95"],
            "fliers": [],
        }
        for r in results
    ]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.bxp(stats, showfliers=False)
    ax.set_ylabel("%pt improvement over on-vehicle only")
    ax.set_title(f"Dynamic utility at {bandwidth_mbps:g} Mbps, {rtt_ms:g} ms RTT")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, format=Path(path).suffix.lstrip(".") or "png")
    plt.close(fig)
