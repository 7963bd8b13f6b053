"""`turbo-curves`: build, inspect and verify utility-curve bundles (docs/bundle-format.md).

A thin layer over the Python API: each subcommand is one small function, its parser added
by a function in `SUBCOMMANDS`, so later subcommands (allocate, simulate) sit beside these.
Bad input, and an ILP solver that fails (`allocate --solver pulp|highs`), is one line on
stderr, `turbo-curves: error: ...`, exit 2, and nothing written; a bundle that fails `verify`
exits 1, and so does `diff` of two bundles whose curves differ.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from curves.allocate import AUTO, SOLVERS
from curves.build import build, default_statistic
from curves.bundle import Bundle
from curves.compile import DEFAULT_SLO_MS, Settings
from curves.errors import BundleError, CurvesInputError, SolverError
from curves.frontier import DEFAULT_MAX_POINTS
from curves.plot import (
    FACTORS_TITLE,
    POLICIES_TITLE,
    XSCALES,
    figure_format,
    figure_notes,
    plot_heatmap,
    plot_policies,
    plot_service_curves,
    policy_legend,
    trust_notes,
    weak_note,
)
from curves.profiles import DEFAULT_STATISTIC, STATISTICS
from curves.simulate import SPLITS
from curves.solvers import ILP_IMPORTS
from curves.units import (
    DEFAULT_BANDWIDTHS,
    parse_bandwidth_mbps,
    parse_duration_ms,
    parse_range,
    parse_ranges,
    parse_reading,
)
from curves.utility import LATE_FALLBACKS, AffineWeight, between_grid_points, grid_point
from formats.atomic import atomic_output
from formats.cli import OneLineParser, run_command
from formats.extras import require
from formats.outputs import Written, output_lock, refuse_overwriting_inputs, same_file
from formats.tables import import_turbo_csv, write_config_table
from shipping.cli import add_shipping_commands

PROG = "turbo-curves"


def _key_value(text: str, what: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key or not value:
        raise CurvesInputError(f"{what} {text!r} is not NAME=VALUE")
    return key, value


def parse_slo(items: Sequence[str]) -> dict[str, float]:
    """Defaults (detection=150ms, motion=250ms) overridden by TASK=DURATION items."""
    slo = dict(DEFAULT_SLO_MS)
    for item in items:
        task, value = _key_value(item, "--slo")
        slo[task] = parse_duration_ms(value)
    return slo


def parse_weights(items: Sequence[str]) -> dict[str, AffineWeight]:
    """SERVICE=A[,B] -> f_s(u) = A*u + B."""
    weights = {}
    for item in items:
        service, value = _key_value(item, "--weight")
        try:
            numbers = [float(v) for v in value.split(",")]
            if len(numbers) not in (1, 2):
                raise ValueError("needs A or A,B")
            weights[service] = AffineWeight(*numbers)
        except ValueError as exc:
            raise CurvesInputError(f"--weight {item!r}: {exc}") from None
    return weights


def parse_frontier_epsilon(text: str) -> tuple[float, bool]:
    """EPS (absolute utility) or PCT% (that fraction of each RTT's best utility) ->
    (frontier_epsilon, frontier_relative) of Settings."""
    relative = text.endswith("%")
    try:
        value = float(text[:-1] if relative else text)
    except ValueError:
        raise CurvesInputError(f"--frontier-epsilon {text!r} is not a number or N%") from None
    return (value / 100.0 if relative else value), relative


def _print_warnings(warnings: Sequence[str]) -> None:
    for warning in warnings:
        print(f"{PROG}: warning: {warning}", file=sys.stderr)


def weak_summary(weak: Sequence[Mapping[str, str]]) -> list[str]:
    """Weak rows (built with --allow-weak) as lines: one per (stage, why), with how many
    configurations use it."""
    counts: dict[tuple[str, str], int] = {}
    for w in weak:
        counts[w["stage"], w["why"]] = counts.get((w["stage"], w["why"]), 0) + 1
    return [f"{stage}: {why} ({n} configurations)" for (stage, why), n in counts.items()]


def _print_weak(weak: Sequence[Mapping[str, str]]) -> None:
    if weak:
        print(
            f"{PROG}: warning: {len(weak)} weak rows (built with --allow-weak; manifest "
            "weak_rows):",
            file=sys.stderr,
        )
        for line in weak_summary(weak):
            print(f"  {line}", file=sys.stderr)


# --- subcommands --------------------------------------------------------------------------


def cmd_build(args: argparse.Namespace) -> int:
    epsilon, relative = parse_frontier_epsilon(args.frontier_epsilon)
    settings = Settings(
        slo_ms=parse_slo(args.slo),
        weights=parse_weights(args.weight),
        statistic=args.statistic
        or default_statistic(args.config_table, bool(args.vehicle_profile or args.cloud_profile)),
        strict=args.strict,
        late_fallback=args.late_fallback,
        frontier_epsilon=epsilon,
        frontier_relative=relative,
        max_points=args.max_points or None,
        charge_download=args.charge_download,
    )
    if args.rtt is not None:  # else the default grid, to the largest SLO
        settings = replace(settings, rtt_ms=parse_range(args.rtt, parse_duration_ms, "--rtt", "ms"))
    result = build(
        args.output,
        accuracy=args.accuracy,
        config_tables=args.config_table,
        vehicle_profile=args.vehicle_profile,
        cloud_profile=args.cloud_profile,
        settings=settings,
        window_accuracy=args.window_accuracy,
        allow_weak=args.allow_weak,
    )
    _print_warnings(result.warnings)
    _print_weak([w.to_dict() for w in result.weak])
    compilation = result.compilation
    resolution = compilation.resolution
    for late in resolution.late:
        print(f"{PROG}: note: {late.sentence(settings.late_fallback)}", file=sys.stderr)
    unstored = [
        rtt for rtt, f in zip(settings.rtt_ms, compilation.frontiers, strict=True) if f is None
    ]
    if unstored:
        print(
            f"{PROG}: note: no frontier stored at {len(unstored)} of {len(settings.rtt_ms)} RTTs "
            f"({unstored[0]:g}-{unstored[-1]:g} ms; more than {settings.max_points} points): "
            "the vehicle allocates there exactly by branch and bound, in milliseconds",
            file=sys.stderr,
        )
    print(
        f"wrote {args.output}: {len(resolution.services)} services, "
        f"{len(resolution.configurations)} configurations ({len(resolution.excluded)} left "
        f"out), {len(settings.rtt_ms)} RTTs {settings.rtt_ms[0]:g}-{settings.rtt_ms[-1]:g} ms"
    )
    return 0


def cmd_import_turbo_csv(args: argparse.Namespace) -> int:
    refuse_overwriting_inputs([args.output], [args.file])
    table = import_turbo_csv(args.file)
    with output_lock(args.output):
        write_config_table(args.output, table)
    print(f"wrote {args.output}: {len(table.rows)} configurations")
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    try:
        bundle = Bundle.load(args.bundle)
        bundle.verify()
    except BundleError as exc:
        if args.json:
            print(json.dumps({"bundle": str(args.bundle), "valid": False, "error": str(exc)}))
        else:
            print(f"{PROG}: invalid: {exc}", file=sys.stderr)
        return 1
    weak = bundle.manifest.get("weak_rows", [])
    if args.json:
        report = {
            "bundle": str(args.bundle),
            "valid": True,
            "bundle_id": bundle.bundle_id,
            "schema_version": bundle.manifest["schema_version"],
            "services": list(bundle.services),
            "rtt_ms": list(bundle.rtt_grid_ms),
            "weak_rows": weak,
        }
        print(json.dumps(report, allow_nan=False))
        return 0
    print(
        f"{args.bundle}: valid (schema {bundle.manifest['schema_version']}, "
        f"{len(bundle.services)} services, {len(bundle.rtt_grid_ms)} RTTs"
        + (f"; {len(weak)} weak rows, built with --allow-weak: `show` lists them" if weak else "")
        + ")"
    )
    return 0


def _grid_notes(bundle: Bundle, rtt_ms: float, used: str) -> list[str]:
    """The note for an RTT between grid points (the next grid point's curves are used)."""
    if grid_point(bundle.rtt_grid_s, rtt_ms / 1e3)[1]:
        return []
    return [between_grid_points(rtt_ms, bundle.show(rtt_ms)["rtt_ms"], used)]


def _verified(path: Path) -> Bundle:
    """Load and verify: a bundle whose curves do not follow from its configurations is bad
    input (exit 2) for every command but `verify` (exit 1), not a wrong answer."""
    bundle = Bundle.load(path)
    bundle.verify()
    return bundle


def cmd_show(args: argparse.Namespace) -> int:
    rtt = parse_reading(args.rtt, parse_duration_ms, "--rtt", "ms")
    bundle = _verified(args.bundle)
    shown = bundle.show(rtt)
    weak = bundle.manifest.get("weak_rows", [])
    notes = [*_grid_notes(bundle, rtt, "showing"), *trust_notes(bundle)]
    if args.json:
        print(json.dumps({**shown, "weak_rows": weak, "notes": notes}, allow_nan=False))
        return 0
    print(f"bundle {shown['bundle_id']}")
    print(bundle.accuracy_provenance())
    for sentence in bundle.late_floor_sentences():
        print(sentence)
    for note in notes:
        if not (weak and note == weak_note(weak)):  # the list below says it, once
            print(f"note: {note}")
    if weak:
        print(f"weak rows (built with --allow-weak): {len(weak)}")
        for line in weak_summary(weak):
            print(f"  {line}")
    print(f"RTT {shown['rtt_ms']:g} ms")
    for curve in bundle.curves(rtt):
        print(f"\n{curve.service}")
        print(f"  {'config':<22} {'b_c [Mbps]':>12} {'accuracy':>9} {'utility':>9}")
        for step in curve.steps:
            print(
                f"  {step.config:<22} {step.bandwidth_mbps:>12.3f} {step.accuracy:>9.4f} "
                f"{step.utility:>9.4f}"
            )
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    exporter = EXPORT_FORMATS.get(args.format)
    if exporter is not None:
        if args.json:
            raise CurvesInputError(
                f"--json means --format json; it cannot go with --format {args.format}"
            )
        return exporter(args)
    if args.window_accuracy is not None:
        raise CurvesInputError("--window-accuracy applies to --format turbo-runtime")
    if args.output is not None:
        refuse_overwriting_inputs([args.output], [args.bundle])
    text = json.dumps(_verified(args.bundle).export(), allow_nan=False)
    if args.output is None:
        print(text)
        return 0
    with atomic_output(args.output) as tmp:
        tmp.write_text(text + "\n", encoding="utf-8")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    figure_format(args.output)
    refuse_overwriting_inputs([args.output], [args.bundle])
    rtt = parse_reading(args.rtt, parse_duration_ms, "--rtt", "ms")
    bundle = _verified(args.bundle)
    for note in _grid_notes(bundle, rtt, "plotting"):
        print(f"{PROG}: note: {note}", file=sys.stderr)
    plot_service_curves(bundle, rtt, args.output, args.xscale)
    print(f"wrote {args.output}")
    return 0


Command = Callable[[argparse.Namespace], int]


def _add_build(sub: Any) -> None:
    p = sub.add_parser("build", help="compile profiles or config tables into a bundle")
    p.add_argument(
        "--config-table",
        type=Path,
        action="append",
        default=[],
        metavar="FILE",
        help="configuration table (repeatable)",
    )
    p.add_argument("--vehicle-profile", type=Path, metavar="FILE")
    p.add_argument("--cloud-profile", type=Path, metavar="FILE")
    p.add_argument(
        "--accuracy",
        type=Path,
        required=True,
        metavar="FILE",
        help="accuracy table (CSV or Parquet)",
    )
    p.add_argument(
        "--window-accuracy",
        type=Path,
        metavar="FILE",
        help="per-window accuracies (`turbo-eval windows`): Bundle.allocate(..., window=i)",
    )
    p.add_argument(
        "--slo",
        action="append",
        default=[],
        metavar="TASK=DURATION",
        help="SLO per task (defaults detection=150ms, motion=250ms)",
    )
    p.add_argument(
        "--rtt",
        metavar="START:STOP:STEP",
        help="RTT grid in ms, stop inclusive (default 0 to the largest SLO in 1 ms steps, "
        "0:250:1 with the default SLOs)",
    )
    p.add_argument(
        "--weight",
        action="append",
        default=[],
        metavar="SERVICE=A[,B]",
        help="f_s(u) = A*u + B (default identity)",
    )
    p.add_argument(
        "--statistic",
        choices=tuple(STATISTICS),
        help=f"per-stage t_exec statistic (default {DEFAULT_STATISTIC}, the upper confidence "
        "bound of P99 at 99%%, when building from profiles; from tables alone, theirs; p99: "
        "the point estimate)",
    )
    p.add_argument(
        "--allow-weak",
        action="store_true",
        help="build from profile rows that cannot support the P99 (too few samples or frames, "
        "noisy, interfered), recording each in the manifest's weak_rows",
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help="refuse configurations without an accuracy or with missing stages",
    )
    p.add_argument(
        "--late-fallback",
        choices=LATE_FALLBACKS,
        default="zero",
        help="what an on-vehicle model slower than its SLO earns: zero (the paper's rule, "
        "default) or keep (its accuracy, as before; recorded in the bundle)",
    )
    p.add_argument(
        "--frontier-epsilon",
        default="0",
        metavar="EPS|PCT%",
        help="let each RTT's allocation lie up to EPS utility (or PCT%% of the RTT's best "
        "utility) below the optimum, for a smaller frontier (default 0: exact)",
    )
    p.add_argument(
        "--max-points",
        type=int,
        default=DEFAULT_MAX_POINTS,
        metavar="N",
        help=f"store each RTT's frontier (the vehicle's lookup) only where it has at most N "
        f"points; elsewhere the vehicle solves exactly (default {DEFAULT_MAX_POINTS}, 0: store "
        "every frontier)",
    )
    p.add_argument(
        "--charge-download",
        action="store_true",
        help="count the result's download (output_bits) with the upload in each critical "
        "bandwidth (default: upload only, as the paper); recorded in the manifest",
    )
    p.add_argument("-o", "--output", type=Path, required=True, metavar="BUNDLE")
    p.set_defaults(func=cmd_build)


def _add_import(sub: Any) -> None:
    p = sub.add_parser("import-turbo-csv", help="convert the TURBO authors' table")
    p.add_argument("file", type=Path)
    p.add_argument("-o", "--output", type=Path, required=True, metavar="TABLE.parquet")
    p.set_defaults(func=cmd_import_turbo_csv)


def _add_inspect(sub: Any) -> None:
    p = sub.add_parser("verify", help="check digests, schema version, steps and frontiers")
    p.add_argument("bundle", type=Path)
    p.add_argument(
        "--json", action="store_true", help="the verdict as JSON (docs/bundle-format.md, JSON)"
    )
    p.set_defaults(func=cmd_verify)
    p = sub.add_parser("show", help="service staircases at one RTT")
    p.add_argument("bundle", type=Path)
    p.add_argument("--rtt", required=True, help="RTT (ms, or with a unit: 0.02s)")
    p.add_argument(
        "--json", action="store_true", help="the staircases, weak rows and notes as JSON"
    )
    p.set_defaults(func=cmd_show)
    p = sub.add_parser(
        "export", help="the whole bundle as JSON (default), or the authors' runtime inputs"
    )
    p.add_argument("bundle", type=Path)
    p.add_argument("--json", action="store_true", help="the same as --format json")
    _add_export_formats(p)
    p.add_argument(
        "-o", "--output", type=Path, help="file (default: stdout); DIR for turbo-runtime"
    )
    p.set_defaults(func=cmd_export)
    p = sub.add_parser("plot", help="plot the service curves at one RTT")
    p.add_argument("bundle", type=Path)
    p.add_argument("--rtt", required=True, help="RTT (ms, or with a unit: 0.02s)")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="FIGURE.png")
    p.add_argument(
        "--xscale",
        choices=XSCALES,
        default="symlog",
        help="bandwidth axis: linear below 1 Mbps, log above (default), or linear",
    )
    p.set_defaults(func=cmd_plot)


# --- allocate and simulate ------------------------------------------------------------------


def cmd_allocate(args: argparse.Namespace) -> int:
    bandwidth = parse_reading(args.bandwidth, parse_bandwidth_mbps, "--bandwidth", "Mbps")
    rtt = parse_reading(args.rtt, parse_duration_ms, "--rtt", "ms")
    allocation = _verified(args.bundle).allocate(
        bandwidth_mbps=bandwidth, rtt_ms=rtt, solver=args.solver
    )
    if args.json:
        print(json.dumps(allocation.to_dict(), allow_nan=False))
        return 0
    print(f"{bandwidth:g} Mbps at RTT {rtt:g} ms, solver {allocation.solver}")
    for label, text in (("note", allocation.note), ("fallback", allocation.fallback)):
        if text is not None:
            print(f"{label}: {text}")
    if allocation.bound is not None:
        print(f"bound: the optimum's utility is at most {allocation.bound:.6g}")
    width = max(len("service"), *(len(c.service) for c in allocation.services))
    config_width = max(len("config"), *(len(c.config) for c in allocation.services))
    print(f"{'service':<{width}}  {'config':<{config_width}}  {'b_c [Mbps]':>12}  {'accuracy':>8}")
    for c in allocation.services:
        print(
            f"{c.service:<{width}}  {c.config:<{config_width}}  {c.bandwidth_mbps:>12.3f}  "
            f"{c.accuracy:>8.4f}"
        )
    total = allocation.allocated_bps / 1e6
    print(f"{'total':<{width}}  {'':<{config_width}}  {total:>12.3f}")
    mean = sum(c.accuracy for c in allocation.services) / len(allocation.services)
    print(f"utility {allocation.utility:.4f} (sum of f_s(U_s)), mean accuracy {mean:.4f}")
    return 0


BASELINE_DEFAULTS = {"b1": "ed4-image-raw", "b2": "ed4-input-jpeg90"}
"""B1's and B2's cloud configuration unless --b1-config / --b2-config say otherwise (the
defaults of `curves.simulate.baseline_policies`)."""


def _cloud_config_option(
    items: Sequence[str], default: str, what: str, services: Sequence[Any]
) -> dict[str, str]:
    """CONFIG (every service) and SERVICE=CONFIG (one service) items -> config per service,
    each checked to be one the service offers (or its only cloud configuration)."""
    from curves.simulate import single_cloud_config

    names = [s.name for s in services]
    chosen = dict.fromkeys(names, default)
    for item in items:
        if "=" not in item:
            chosen = dict.fromkeys(names, item)
    for item in items:
        if "=" in item:
            service, config = _key_value(item, what)
            if service not in chosen:
                raise CurvesInputError(f"{what} {item!r}: the bundle has no service {service}")
            chosen[service] = config
    try:
        return {s.name: single_cloud_config(s, chosen[s.name]) for s in services}
    except ValueError as exc:
        raise CurvesInputError(f"{what}: {exc}") from None


def _print_rows_table(rows: Sequence[Any], heatmap: bool) -> None:
    """One line per (RTT, bandwidth), one column per policy (mean accuracy, %)."""
    policies = list(dict.fromkeys(r.policy for r in rows))
    grid: dict[tuple[float, float], dict[str, float]] = {}
    for r in rows:
        grid.setdefault((r.rtt_s, r.bandwidth_bps), {})[r.policy] = 100.0 * r.mean_accuracy
    columns = [*policies, "gain [pt]"] if heatmap else policies
    print(f"{'RTT [ms]':>9}  {'B [Mbps]':>10}  " + "  ".join(f"{c:>9}" for c in columns))
    for (rtt, bandwidth), accuracy in sorted(grid.items()):
        values = [accuracy[p] for p in policies]
        if heatmap:
            values.append(accuracy["TURBO"] - accuracy["B0"])
        print(
            f"{rtt * 1e3:>9g}  {bandwidth / 1e6:>10g}  " + "  ".join(f"{v:>9.3f}" for v in values)
        )


def cmd_simulate(args: argparse.Namespace) -> int:
    from curves import simulate as sim

    bandwidths = parse_range(args.bandwidth, parse_bandwidth_mbps, "--bandwidth", "Mbps")
    rtt_text = args.rtt if args.rtt is not None else ("0:100:5" if args.heatmap else "20")
    rtts = parse_range(rtt_text, parse_duration_ms, "--rtt", "ms")
    if (args.heatmap or args.factors) and (args.b1_config or args.b2_config):
        raise CurvesInputError("--b1-config and --b2-config apply to the baseline comparison")
    if args.heatmap and args.split != "equal":
        raise CurvesInputError("--split applies to the policies that share bandwidth (B1, B2, D1)")
    if args.output is not None:
        figure_format(args.output)
        refuse_overwriting_inputs([args.output], [args.bundle])
    bundle = _verified(args.bundle)
    services = sim.bundle_services(bundle)
    bandwidths_bps, rtts_s = [b * 1e6 for b in bandwidths], [r / 1e3 for r in rtts]
    grid_ms = None if args.exact_rtt else bundle.rtt_grid_ms
    if args.heatmap:
        rows = sim.heatmap(services, bandwidths_bps, rtts_s, grid_ms)
    else:
        policies = (
            sim.factor_policies(sim.bundle_compressed(bundle))
            if args.factors
            else sim.baseline_policies(*baseline_configs(args, services))
        )
        rows = sim.simulate(services, policies, bandwidths_bps, rtts_s, grid_ms, args.split)
    mapping = sim.rtt_mapping(rows)
    if mapping is not None:
        print(f"{PROG}: note: {mapping}", file=sys.stderr)
    data = args.json or args.csv
    if args.output is not None:
        provenance, notes = bundle.accuracy_provenance(), figure_notes(bundle)
        if args.heatmap:
            plot_heatmap(rows, args.output, provenance, notes=notes)
        else:
            legend, sharing = policy_legend(policies, rows, args.split, bundle)
            plot_policies(
                rows,
                args.output,
                provenance,
                notes=(*sharing, *notes),
                legend=legend,
                title=FACTORS_TITLE if args.factors else POLICIES_TITLE,
            )
        print(f"wrote {args.output}", file=sys.stderr if data else sys.stdout)
    if args.json:
        print(json.dumps([r.to_dict() for r in rows], allow_nan=False))
    elif args.csv:
        import csv

        # note and fallback are on stderr (above), not columns
        writer = csv.DictWriter(sys.stdout, fieldnames=sim.ROW_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(r.to_dict() for r in rows)
    elif args.output is None:
        _print_rows_table(rows, args.heatmap)
    return 0


def _add_allocate(sub: Any) -> None:
    p = sub.add_parser("allocate", help="the best allocation for a bandwidth and RTT")
    p.add_argument("bundle", type=Path)
    p.add_argument(
        "--bandwidth", required=True, help="total uplink bandwidth (Mbps, or 150Mbps, 1.5Gbps)"
    )
    p.add_argument("--rtt", required=True, help="RTT (ms, or with a unit: 0.02s)")
    p.add_argument(
        "--solver",
        choices=(AUTO, *SOLVERS),
        default=AUTO,
        help="auto (default, exact): the stored frontier's lookup, else the branch and bound; "
        "frontier: the lookup only; bnb: the branch and bound; pulp, highs: the paper's ILP in "
        "PuLP/CBC or HiGHS (independent references)",
    )
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_allocate)


def _add_baseline_options(p: argparse.ArgumentParser) -> None:
    """B1's and B2's cloud configurations and how the baselines share the bandwidth, as
    `simulate` and `replay` take them (`baseline_configs` reads them)."""
    for name, default in BASELINE_DEFAULTS.items():
        p.add_argument(
            f"--{name}-config",
            action="append",
            default=[],
            metavar="[SERVICE=]CONFIG",
            help=f"{name.upper()}'s cloud configuration (default {default}; a service with one "
            "cloud configuration uses it); repeatable",
        )
    p.add_argument(
        "--split",
        choices=SPLITS,
        default="equal",
        help="how B1, B2 and D1 share the bandwidth: equal (B/n each, the paper's, default) or "
        "maxmin (max-min fair, as TCP: a service needing less leaves the rest to the others)",
    )


def baseline_configs(
    args: argparse.Namespace, services: Sequence[Any]
) -> tuple[dict[str, str], dict[str, str]]:
    """B1's and B2's configuration per service from --b1-config and --b2-config."""
    b1, b2 = (
        _cloud_config_option(getattr(args, f"{name}_config"), default, f"--{name}-config", services)
        for name, default in BASELINE_DEFAULTS.items()
    )
    return b1, b2


def _add_simulate(sub: Any) -> None:
    p = sub.add_parser("simulate", help="the paper's policy comparison, heatmap, factors")
    p.add_argument("bundle", type=Path)
    p.add_argument(
        "--bandwidth",
        default="0:1000:5",
        metavar="START:STOP:STEP",
        help="total bandwidths, stop inclusive, Mbps or with units (default 0:1000:5)",
    )
    p.add_argument(
        "--rtt",
        metavar="START:STOP:STEP",
        help="RTT or RTTs in ms or with units (default 20; 0:100:5 with --heatmap)",
    )
    what = p.add_mutually_exclusive_group()
    what.add_argument(
        "--heatmap", action="store_true", help="TURBO's gain over B0 over bandwidth x RTT"
    )
    what.add_argument("--factors", action="store_true", help="factor analysis D1, D2, D3")
    _add_baseline_options(p)
    p.add_argument(
        "--exact-rtt",
        action="store_true",
        help="compute the curves at each RTT itself instead of using the bundle's curves at "
        "the grid point at or above it (on-vehicle above the grid), as the vehicle does",
    )
    p.add_argument("-o", "--output", type=Path, metavar="FIGURE.png")
    fmt = p.add_mutually_exclusive_group()
    fmt.add_argument("--json", action="store_true", help="rows as a JSON array")
    fmt.add_argument("--csv", action="store_true", help="rows as CSV")
    p.set_defaults(func=cmd_simulate)


# --- replay ---------------------------------------------------------------------------------


def parse_fps(items: Sequence[str]) -> dict[str, float]:
    """SERVICE=HZ items -> frame rate per service."""
    fps = {}
    for item in items:
        service, value = _key_value(item, "--fps")
        try:
            fps[service] = float(value)
        except ValueError:
            raise CurvesInputError(f"--fps {item!r}: {value!r} is not a number of Hz") from None
    return fps


def _replay_settings(args: argparse.Namespace, bundle: Bundle) -> Any:
    from curves.replay.estimators import parse_estimator
    from curves.replay.harness import ReplaySettings
    from curves.replay.policies import Baselines
    from curves.simulate import bundle_services

    services = bundle_services(bundle)
    policies = [p for p in args.policy.split(",") if p] + list(args.allocator)
    duration = args.duration and parse_reading(args.duration, parse_duration_ms, "--duration", "ms")
    window = args.window_s and parse_reading(args.window_s, parse_duration_ms, "--window-s", "ms")
    return ReplaySettings(
        period_s=parse_reading(args.period, parse_duration_ms, "--period", "ms") / 1e3,
        estimator=parse_estimator(args.estimator),
        headroom=args.headroom,
        policies=tuple(policies),
        baselines=Baselines(*baseline_configs(args, services), args.split),
        fps=parse_fps(args.fps),
        rtt_ms=None
        if args.rtt is None
        else parse_reading(args.rtt, parse_duration_ms, "--rtt", "ms"),
        scale=args.scale,
        duration_s=None if duration is None else duration / 1e3,
        windows=args.windows,
        window_s=None if window is None else window / 1e3,
    )


def _print_replay(summary: Mapping[str, Any]) -> None:
    """Per trace (and pooled, with several), one line per policy; then the findings."""

    def table(policies: Mapping[str, Any]) -> None:
        width = max(len("policy"), *map(len, policies))
        print(
            f"  {'policy':<{width}}  {'accuracy [%]':>12}  {'late [%]':>8}  "
            f"{'offloaded [%]':>13}  {'gain [pt]':>9}  {'frames':>8}"
        )
        for name, m in policies.items():
            gain = "" if m["gain_over_b0"] is None else f"{m['gain_over_b0']:.3f}"
            print(
                f"  {name:<{width}}  {100 * m['mean_accuracy']:>12.3f}  "
                f"{100 * m['late_fraction']:>8.3f}  {100 * m['offloaded_fraction']:>13.3f}  "
                f"{gain:>9}  {m['frames']:>8}"
            )

    for trace in summary["traces"]:
        print(f"{trace['name']}: {trace['duration_s']:g} s, mean {trace['mean_mbps']:.3f} Mbps")
        table(trace["policies"])
    if len(summary["traces"]) > 1:
        print("all traces:")
        table(summary["policies"])
    for f in summary["sustained_over_rate"]:
        print(
            f"note: {f['policy']} offloaded {f['service']}/{f['config']} at "
            f"{f['rate_mbps_min']:.3f}-{f['rate_mbps_max']:.3f} Mbps, below its sustained "
            f"{f['sustained_mbps']:.3f} Mbps (S x fps: b_c counts one frame at a time); "
            f"{100 * f['late_fraction']:.1f}% of those {f['frames']} frames late"
        )
    for name, m in summary["policies"].items():
        if m["fallback_periods"]:
            print(f"note: {name} fell back to the vehicle in {m['fallback_periods']} periods")


def cmd_replay(args: argparse.Namespace) -> int:
    from curves.replay.api import read_traces, run
    from formats.traces import read_trace

    if args.backend == "ray":
        require("eval", f"{PROG} replay --backend ray")
    outputs = [p for p in (args.output, args.plot) if p is not None]
    if args.plot is not None:
        figure_format(args.plot)
        if args.output is not None and same_file(args.output, args.plot):
            raise CurvesInputError("-o and --plot name the same file")
    modules = [Path(a.rpartition(":")[0]) for a in args.allocator if ".py:" in a]
    refuse_overwriting_inputs(outputs, [args.bundle, *args.trace, args.rtt_trace, *modules])
    bundle = _verified(args.bundle)
    settings = _replay_settings(args, bundle)
    traces = read_traces(args.trace, args.trace_format)
    rtt = None if args.rtt_trace is None else read_trace(args.rtt_trace, uplink=False)
    with contextlib.ExitStack() as locks:
        if args.output is not None:
            locks.enter_context(output_lock(args.output))
        result = run(bundle, traces, settings, rtt=rtt, workers=args.jobs, backend=args.backend)
        wrote = sys.stderr if args.json else sys.stdout
        if args.output is not None:
            result.write(args.output)
            print(f"wrote {args.output}", file=wrote)
    if args.plot is not None:
        from curves.plot import plot_replay

        plot_replay(result.frames, result.periods, args.plot, bundle.accuracy_provenance())
        print(f"wrote {args.plot}", file=wrote)
    if args.json:
        print(json.dumps(result.summary, allow_nan=False))
    else:
        _print_replay(result.summary)
    return 0


def _add_replay(sub: Any) -> None:
    from curves.replay.estimators import SPEC
    from curves.replay.jobs import BACKENDS
    from curves.replay.policies import BUILT_IN
    from formats.traces import TRACE_FORMATS

    p = sub.add_parser("replay", help="replay allocators over network traces (fluid link)")
    p.add_argument("bundle", type=Path)
    p.add_argument(
        "--trace",
        type=Path,
        action="append",
        required=True,
        metavar="FILE",
        help="capacity trace: Mahimahi, or CSV/Parquet with time_s, uplink_mbps[, rtt_ms] "
        "(repeatable; docs/trace-format.md)",
    )
    p.add_argument(
        "--trace-format", choices=TRACE_FORMATS, help="force the format (default: from content)"
    )
    rtt = p.add_mutually_exclusive_group()
    rtt.add_argument("--rtt", help="a constant RTT (ms, or with a unit) instead of the trace's")
    rtt.add_argument(
        "--rtt-trace", type=Path, metavar="FILE", help="RTT over time: a table with time_s, rtt_ms"
    )
    p.add_argument(
        "--scale", type=float, default=1.0, metavar="F", help="multiply the capacity by F"
    )
    p.add_argument(
        "--duration",
        help="replay this long (ms, or with a unit: 90s; default: the trace once, longer "
        "repeats it)",
    )
    p.add_argument(
        "--period",
        default="500ms",
        help="allocation period (ms, or with a unit; default 500ms, the paper's)",
    )
    p.add_argument(
        "--estimator",
        default="last",
        metavar=SPEC,
        help="bandwidth estimate from past periods (default last: the last period's mean)",
    )
    p.add_argument(
        "--headroom",
        type=float,
        default=1.0,
        metavar="F",
        help="policies allocate F x the estimate (default 1)",
    )
    p.add_argument(
        "--policy",
        default=",".join(BUILT_IN),
        metavar="LIST",
        help=f"comma-separated built-in policies (default {','.join(BUILT_IN)})",
    )
    p.add_argument(
        "--allocator",
        action="append",
        default=[],
        metavar="MODULE:FUNCTION",
        help="also replay this allocator (a module or a .py file; request and response in "
        "docs/replay-format.md); repeatable",
    )
    _add_baseline_options(p)
    p.add_argument(
        "--fps",
        action="append",
        default=[],
        metavar="SERVICE=HZ",
        help="a service's frame rate (default 10 Hz each); repeatable",
    )
    p.add_argument(
        "--windows",
        action="store_true",
        help="use the bundle's per-window accuracies: window i covers [i w, (i + 1) w)",
    )
    p.add_argument(
        "--window-s",
        metavar="DURATION",
        help="w (default: the bundle's window size x 100 ms, Waymo's 10 Hz moments)",
    )
    p.add_argument("--jobs", type=int, default=1, metavar="N", help="replays in parallel")
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default="local",
        help="local processes (default) or ray (a local Ray instance of N CPUs)",
    )
    p.add_argument(
        "-o", "--output", type=Path, metavar="OUT.parquet", help="per-frame and per-period log"
    )
    p.add_argument("--plot", type=Path, metavar="FIGURE.png", help="time series and accuracy CDF")
    p.add_argument("--json", action="store_true", help="the summary as JSON on stdout")
    p.set_defaults(func=cmd_replay)


# --- diff, report and the turbo-runtime export ------------------------------------------------


def cmd_diff(args: argparse.Namespace) -> int:
    from curves.diff import diff, format_diff

    rtts = None if args.rtt is None else parse_ranges(args.rtt, parse_duration_ms, "--rtt", "ms")
    bandwidths = parse_ranges(args.bandwidth, parse_bandwidth_mbps, "--bandwidth", "Mbps")
    result = diff(_verified(args.a), _verified(args.b), rtts, bandwidths)
    if args.json:
        print(json.dumps(result.to_dict(), allow_nan=False))
    else:
        print("\n".join(format_diff(result)))
    return 1 if result.differs else 0


def cmd_report(args: argparse.Namespace) -> int:
    from curves import report
    from formats.profile import sidecar_files

    inputs = [args.bundle, *args.profile, *(s for p in args.profile for s in sidecar_files(p))]
    refuse_overwriting_inputs([args.output], [*inputs, args.replay])
    rtts = None if args.rtt is None else parse_ranges(args.rtt, parse_duration_ms, "--rtt", "ms")
    bandwidths = parse_ranges(args.bandwidth, parse_bandwidth_mbps, "--bandwidth", "Mbps")
    heatmap_rtts = parse_ranges(args.heatmap_rtt, parse_duration_ms, "--heatmap-rtt", "ms")
    with output_lock(args.output):
        bundle = _verified(args.bundle)
        profiles = report.read_profiles(args.profile)
        replay = None if args.replay is None else report.read_replay_summary(args.replay)
        page = report.build_report(
            bundle, report.report_rtts(bundle, rtts), bandwidths, heatmap_rtts, profiles, replay
        )
        report.write_report(args.output, page)
    print(f"wrote {args.output}")
    return 0


def cmd_export_turbo_runtime(args: argparse.Namespace) -> int:
    from curves import turbo_runtime as rt

    if args.output is None:
        raise CurvesInputError("--format turbo-runtime needs -o DIR")
    bundle = _verified(args.bundle)
    windows = (
        rt.bundle_windows(bundle)
        if args.window_accuracy is None
        else rt.file_windows(args.window_accuracy)
    )
    export = rt.plan_export(bundle, windows)
    rt.write_export(args.output, export, [args.bundle, args.window_accuracy], str(args.bundle))
    for note in export.notes:
        print(f"{PROG}: note: {note}", file=sys.stderr)
    sizes = ", ".join(str(w) for w in export.window_sizes)
    print(
        f"wrote {args.output}: {rt.MODEL_INFO} ({len(export.model_info)} configurations), "
        f"{len(export.files)} accuracy files (window sizes {sizes}) for "
        f"{', '.join(export.cameras)}"
    )
    return 0


EXPORT_FORMATS: dict[str, Command] = {"turbo-runtime": cmd_export_turbo_runtime}
"""`export --format` values beyond json, each a command of its own."""


def _add_export_formats(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--format",
        choices=("json", *EXPORT_FORMATS),
        help="json (default): the whole bundle; turbo-runtime: the TURBO authors' runtime "
        "inputs, experiment_model_info.csv and per-model accuracy Parquet files, into -o DIR "
        "(docs/turbo-runtime-export.md)",
    )
    p.add_argument(
        "--window-accuracy",
        type=Path,
        metavar="FILE",
        help="turbo-runtime: per-window accuracies from this `turbo-eval windows` table "
        "instead of the bundle's own",
    )


def _add_diff(sub: Any) -> None:
    p = sub.add_parser(
        "diff",
        help="what changed between two bundles (exit 0 same curves, 1 different, 2 bad input)",
    )
    p.add_argument("a", type=Path, metavar="A.curves.zip", help="the old bundle")
    p.add_argument("b", type=Path, metavar="B.curves.zip", help="the new bundle")
    p.add_argument(
        "--rtt",
        metavar="RTTS",
        help="RTTs to compare steps and allocations at: values and START:STOP:STEP ranges, "
        "comma-separated, ms or with units (default: every grid RTT both bundles have)",
    )
    p.add_argument(
        "--bandwidth",
        default=DEFAULT_BANDWIDTHS,
        metavar="BANDWIDTHS",
        help=f"total bandwidths to compare allocations at (default {DEFAULT_BANDWIDTHS} Mbps)",
    )
    p.add_argument("--json", action="store_true", help="the differences as JSON")
    p.set_defaults(func=cmd_diff)


def _add_report(sub: Any) -> None:
    p = sub.add_parser("report", help="one self-contained HTML report of a bundle")
    p.add_argument("bundle", type=Path)
    p.add_argument(
        "--profile",
        type=Path,
        action="append",
        default=[],
        metavar="FILE",
        help="a stage profile whose table to include (repeatable)",
    )
    p.add_argument("--replay", type=Path, metavar="FILE", help="a `turbo-curves replay` output")
    p.add_argument(
        "--rtt",
        metavar="RTTS",
        help="RTTs of the curves and allocations, comma-separated values or ranges (default "
        "20,50,100 ms, those within the bundle's grid)",
    )
    p.add_argument(
        "--bandwidth",
        default=DEFAULT_BANDWIDTHS,
        metavar="BANDWIDTHS",
        help=f"total bandwidths of the allocation figures (default {DEFAULT_BANDWIDTHS} Mbps)",
    )
    p.add_argument(
        "--heatmap-rtt",
        default="0:100:5",
        metavar="RTTS",
        help="RTTs of the heatmap (default 0:100:5 ms)",
    )
    p.add_argument("-o", "--output", type=Path, required=True, metavar="REPORT.html")
    p.set_defaults(func=cmd_report)


SUBCOMMANDS: list[Callable[[Any], None]] = [
    _add_build,
    _add_import,
    _add_inspect,
    _add_allocate,
    _add_simulate,
    _add_replay,
    add_shipping_commands,
    _add_diff,
    _add_report,
]
"""Each adds its parsers to the subparsers object; append to add a subcommand."""


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog=PROG, description="TURBO utility-curve bundles")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    for add in SUBCOMMANDS:
        add(sub)
    return parser


COMMAND_EXTRAS = {
    "build": "compile",
    "plot": "compile",
    "simulate": "compile",
    "replay": "compile",
    "report": "compile",
}
"""What each command needs beyond the vehicle runtime (the base install): the fleet's build
machines install the `compile` extra; `allocate` needs one only for an ILP named by
`--solver` (`curves.solvers.ILP_IMPORTS`: `ilp` for highs, `compile` for pulp)."""


def required_extra(args: argparse.Namespace) -> str | None:
    """The optional extra the parsed command needs, if any."""
    if args.command == "allocate" and args.solver in ILP_IMPORTS:
        return ILP_IMPORTS[args.solver][1]
    return COMMAND_EXTRAS.get(args.command)


def _kept(args: argparse.Namespace | None, written: Written | None) -> str:
    """What an interrupted command leaves: a subcommand that writes in stages says it
    (`interrupted` in its parser's defaults); every other output is written atomically at the
    end, so it is there in full or not at all."""
    said = getattr(args, "interrupted", None)
    if callable(said):
        return str(said(args))
    return "nothing was written" if written is None else written.sentence()


def main(argv: Sequence[str] | None = None) -> int:
    parsed: dict[str, Any] = {}

    def body() -> int:
        args = parsed["args"] = build_parser().parse_args(argv)
        output = getattr(args, "output", None)
        parsed["written"] = Written([output] if output is not None else [])
        extra = required_extra(args)
        if extra is not None:
            require(extra, f"{PROG} {args.command}")
        func: Command = args.func
        return func(args)

    return run_command(
        PROG,
        body,
        kept=lambda: _kept(parsed.get("args"), parsed.get("written")),
        errors=(CurvesInputError, SolverError),
        final=argv is None,
    )


if __name__ == "__main__":
    sys.exit(main())
