"""Bundle verification: recompute every curve and frontier from the stored configurations
and settings with the compiler, and compare with what the bundle holds.

Loading (curves.bundle) already checks digests; this adds what a digest cannot: that the
stored curves are the ones their configurations give.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow as pa

from curves.build import curve_tables
from curves.bundle import MALFORMED, Bundle
from curves.compile import Resolution, ServiceConfig, ServiceSpec, Settings, compile_curves
from curves.errors import BundleError, CurvesInputError
from curves.frontier import ApplicationFrontier, sums_mismatch
from curves.profiles import PROFILE_SOURCE, STATISTICS
from curves.utility import AffineWeight, ServiceCurve
from formats.tables import ACCURACY_SOURCES, CONFIG_SCHEMA, INHERITED, ConfigRow

_REL_TOL = 1e-9
"""verify's tolerance between stored and recomputed floats (Parquet stores them exactly)."""
_INHERITED_FROM = re.compile(r"^from (?P<service>[^/\s]+)/(?P<config>\S+) \((?P<source>\w+)\)")
"""The row an inherited accuracy's note names: service, configuration or model, source."""


def _settings(manifest: Mapping[str, Any]) -> tuple[Settings, tuple[ServiceSpec, ...]]:
    for s in manifest["services"]:
        if not (isinstance(s["name"], str) and isinstance(s["task"], str)):
            raise TypeError(f"service name and task must be strings: {s['name']!r}, {s['task']!r}")
    specs = tuple(
        ServiceSpec(s["name"], s["task"], float(s["slo_ms"]), AffineWeight(**s["weight"]))
        for s in manifest["services"]
    )
    frontier = manifest.get("frontier", {})
    settings = Settings(
        slo_ms={k: float(v) for k, v in manifest["slo_ms"].items()},
        rtt_ms=tuple(float(r) for r in manifest["rtt_ms"]),
        weights={s.name: s.weight for s in specs},
        statistic=str(manifest["statistic"]),
        # Table rows at another statistic beside the measured ones.
        table_statistics=tuple(
            sorted({str(e["statistic"]) for e in manifest.get("table_statistics", [])})
        ),
        # Bundles before schema 1.2.0 have no late_fallback: they kept late floors' accuracy.
        late_fallback=str(manifest.get("late_fallback", "keep")),
        frontier_epsilon=float(frontier.get("epsilon", 0.0)),
        frontier_relative=bool(frontier.get("relative", False)),
        max_points=None if frontier.get("max_points") is None else int(frontier["max_points"]),
        charge_download=bool(manifest.get("charge_download", False)),
    )
    return settings, specs


def _service_configs(table: pa.Table) -> tuple[ServiceConfig, ...]:
    names = set(CONFIG_SCHEMA.names)
    return tuple(
        ServiceConfig(
            service=r["service"],
            row=ConfigRow(**{k: v for k, v in r.items() if k in names}),
            accuracy=r["accuracy"],
            accuracy_source=r["accuracy_source"],
            accuracy_note=r["accuracy_note"],
        )
        for r in table.to_pylist()
    )


def _column(curve: ServiceCurve, name: str) -> np.ndarray:
    return np.array([getattr(step, name) for step in curve.steps])


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=_REL_TOL, atol=0.0))


def resolution(bundle: Bundle) -> tuple[Settings, Resolution]:
    """The settings and configurations (with their accuracies) the bundle was compiled
    from, as the compiler's records: what `verify` recomputes the curves from and what
    simulations start from. Raises BundleError when they cannot be read back."""
    try:
        settings, specs = _settings(bundle.manifest)
        configs = _service_configs(bundle.configurations)
    except (CurvesInputError, *MALFORMED) as exc:
        raise BundleError(f"{bundle.path}: cannot read the stored settings ({exc})") from None
    return settings, Resolution(specs, configs, (), ())


def verify(bundle: Bundle) -> None:
    """Recompute every curve and frontier from the stored configurations and settings and
    compare with what is stored; raises BundleError naming the first difference."""
    settings, stored = resolution(bundle)
    specs = stored.services
    _check_provenance(bundle, settings, stored)
    try:
        expected = compile_curves(stored, settings)
    except (CurvesInputError, *MALFORMED) as exc:
        raise BundleError(f"{bundle.path}: cannot recompute the curves ({exc})") from None
    for spec in specs:
        if settings.slo_ms.get(spec.task) != spec.slo_ms:
            raise BundleError(
                f"{bundle.path}: SLO of service {spec.name} differs from its task {spec.task}'s"
            )
    want_steps, want_dropped, want_frontier = curve_tables(expected)
    if not (
        _same_rows(want_steps, bundle.steps, ("bandwidth_bps", "utility", "accuracy"))
        and _same_rows(want_dropped, bundle.dropped, ())
    ):
        _compare_curves(bundle, expected.curves)
    stored_epsilons = bundle.manifest["frontier"]["epsilon_per_rtt"]
    want_epsilons = [None if f is None else f.epsilon for f in expected.frontiers]
    if not (
        [e is None for e in stored_epsilons] == [e is None for e in want_epsilons]
        and _same(
            np.array([e for e in stored_epsilons if e is not None], dtype=np.float64),
            np.array([e for e in want_epsilons if e is not None], dtype=np.float64),
        )
        and _same_rows(want_frontier, bundle.frontier_table, ("bandwidth_bps", "utility"))
    ):
        _compare_frontiers(bundle, expected.frontiers, settings)
    _check_weak_rows(bundle, stored)


def _compare_frontiers(
    bundle: Bundle, frontiers: Sequence[ApplicationFrontier | None], settings: Settings
) -> None:
    """Compare each stored frontier with the recomputed one; raises BundleError naming the first
    RTT that differs (a frontier that chooses other steps of the same sums, twins swapped, is
    right if it adds up)."""
    for rtt, want_f in zip(bundle.rtt_grid_ms, frontiers, strict=True):
        got_f = bundle.frontier(rtt)
        if want_f is None or got_f is None:
            if want_f is not got_f:
                why = "stores none" if got_f is None else "stores one"
                raise BundleError(
                    f"{bundle.path}: application frontier at {rtt:g} ms: the bundle {why}, its "
                    f"settings (max_points {settings.max_points}) say otherwise"
                )
            continue
        if not (
            _same(want_f.bandwidth_bps, got_f.bandwidth_bps)
            and _same(want_f.utility, got_f.utility)
            and _same(np.array([want_f.epsilon]), np.array([got_f.epsilon]))
        ):
            raise BundleError(f"{bundle.path}: application frontier at {rtt:g} ms is not exact")
        problem = sums_mismatch(got_f, bundle.curves(rtt))
        if problem is not None:
            raise BundleError(f"{bundle.path}: frontier at {rtt:g} ms: {problem}")


def _same_rows(want: pa.Table, got: pa.Table, floats: tuple[str, ...]) -> bool:
    """Whether a stored long table holds the recomputed rows in the same order: the `floats`
    columns within _REL_TOL, the others exactly. The fast path of the comparison: tables that
    differ are compared curve by curve (`_compare_curves`)."""
    if want.num_rows != got.num_rows:
        return False
    try:
        return all(
            _same(want[name].to_numpy(), got[name].to_numpy())
            if name in floats
            else want[name].equals(got[name].cast(want[name].type))
            for name in want.column_names
        )
    except pa.ArrowException:
        return False


def _compare_curves(bundle: Bundle, curves: tuple[tuple[ServiceCurve, ...], ...]) -> None:
    """Compare each stored curve with the recomputed one (steps in order, dropped candidates
    in any order); raises BundleError naming the first that differs."""
    for rtt, want in zip(bundle.rtt_grid_ms, curves, strict=True):
        for w, g in zip(want, bundle.curves(rtt), strict=True):
            if not (
                [s.config for s in w.steps] == [s.config for s in g.steps]
                and _same(_column(w, "bandwidth_bps"), _column(g, "bandwidth_bps"))
                and _same(_column(w, "utility"), _column(g, "utility"))
                and _same(_column(w, "accuracy"), _column(g, "accuracy"))
                and sorted(w.dropped) == sorted(g.dropped)
            ):
                raise BundleError(
                    f"{bundle.path}: steps of {g.service} at {rtt:g} ms differ from the "
                    "ones its configurations give"
                )


def _check_weak_rows(bundle: Bundle, stored: Resolution) -> None:
    """Each weak row (built with --allow-weak) names a configuration the bundle holds, and says
    why it is weak."""
    held = {(c.service, c.row.config) for c in stored.configurations}
    for w in bundle.manifest.get("weak_rows", []):
        if not isinstance(w, dict) or (w.get("service"), w.get("config")) not in held:
            raise BundleError(f"{bundle.path}: weak row {w!r} names no configuration of it")
        if not w.get("stage") or not w.get("why"):
            raise BundleError(f"{bundle.path}: weak row {w!r} lacks its stage or why")


def _check_provenance(bundle: Bundle, settings: Settings, resolution: Resolution) -> None:
    """The configurations' services, statistics and accuracy sources agree with the
    manifest and with each other: an inherited accuracy is the one of the row its note
    names (a configuration of the service, or its model, which all inheritors share)."""
    if settings.statistic not in STATISTICS:
        raise BundleError(f"{bundle.path}: unknown statistic {settings.statistic!r}")
    names = {spec.name for spec in resolution.services}
    sources = (*ACCURACY_SOURCES, INHERITED)
    by_key = {(c.service, c.row.config): c for c in resolution.configurations}
    model_rows: dict[tuple[str, str], float] = {}
    for c in resolution.configurations:
        where = f"{bundle.path}: configuration {c.service}/{c.row.config}"
        if c.service not in names:
            raise BundleError(f"{where}: service {c.service} is not in the manifest")
        beside = c.row.statistic in settings.table_statistics and not c.row.source.startswith(
            PROFILE_SOURCE
        )
        if c.row.statistic != settings.statistic and not beside:
            raise BundleError(
                f"{where}: statistic {c.row.statistic}, the manifest's is {settings.statistic}"
                + (
                    f" (tables may add {', '.join(settings.table_statistics)})"
                    if settings.table_statistics
                    else ""
                )
            )
        if c.accuracy_source not in sources:
            raise BundleError(
                f"{where}: accuracy_source {c.accuracy_source!r} is not one of {', '.join(sources)}"
            )
        if c.accuracy_source != INHERITED:
            continue
        named = _INHERITED_FROM.match(c.accuracy_note or "")
        if named is None or named["service"] != c.service or not c.row.lossless:
            raise BundleError(f"{where}: inherited accuracy without a lossless source row")
        row = by_key.get((c.service, named["config"]))
        if row is None and named["config"] == c.row.model:
            value = model_rows.setdefault((c.service, c.row.model), c.accuracy)
            consistent = value == c.accuracy and named["source"] in ACCURACY_SOURCES
        else:
            consistent = (
                row is not None
                and row.row.model == c.row.model
                and row.accuracy_source == named["source"]
                and row.accuracy_source != INHERITED
                and row.accuracy == c.accuracy
            )
        if not consistent:
            raise BundleError(
                f"{where}: inherited accuracy {c.accuracy:g} is not that of "
                f"{c.service}/{named['config']}, the row its note names"
            )
