"""`turbo-curves`: build, inspect and verify utility-curve bundles (docs/bundle-format.md).

A thin layer over the Python API: each subcommand is one small function, its parser added
by a function in `SUBCOMMANDS`, so later subcommands (allocate, simulate) sit beside these.
Bad input is one line on stderr, `turbo-curves: error: ...`, exit 2, and nothing written; a
bundle that fails `verify` exits 1.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from curves.build import build
from curves.bundle import Bundle
from curves.compile import DEFAULT_SLO_MS, Settings, rtt_grid
from curves.errors import BundleError, CurvesInputError
from curves.profiles import STATISTICS
from curves.tables import (
    import_turbo_csv,
    write_config_table,
)
from curves.utility import AffineWeight
from profiler.storage import ProfileFormatError, atomic_output

PROG = "turbo-curves"
_UNITS_MS = {"ms": 1.0, "s": 1e3, "us": 1e-3}
_DURATION = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(ms|s|us)?\s*$")


class _Parser(argparse.ArgumentParser):
    """argparse with the one-line error the toolkit promises (no usage dump)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{PROG}: error: {message}\n")


def parse_duration_ms(text: str) -> float:
    """'150ms', '0.15s', '150' (ms) -> milliseconds."""
    match = _DURATION.match(text)
    if match is None:
        raise CurvesInputError(f"{text!r} is not a duration (e.g. 150ms, 0.15s)")
    return float(match[1]) * _UNITS_MS[match[2] or "ms"]


def parse_rtt_grid(text: str) -> tuple[float, ...]:
    """'start:stop:step' (ms, stop inclusive) or a single RTT."""
    parts = text.split(":")
    if len(parts) not in (1, 3):
        raise CurvesInputError(f"RTT grid {text!r} is not start:stop:step")
    values = (
        [parse_duration_ms(p) for p in parts]
        if len(parts) == 3
        else [parse_duration_ms(text)] * 2 + [1.0]
    )
    if values[0] < 0.0:
        raise CurvesInputError(f"RTT grid {text!r} starts below 0 ms")
    return rtt_grid(values[0], values[1], values[2])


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


def _print_warnings(warnings: Sequence[str]) -> None:
    for warning in warnings:
        print(f"{PROG}: warning: {warning}", file=sys.stderr)


# --- subcommands --------------------------------------------------------------------------


def cmd_build(args: argparse.Namespace) -> int:
    settings = Settings(
        slo_ms=parse_slo(args.slo),
        rtt_ms=parse_rtt_grid(args.rtt),
        weights=parse_weights(args.weight),
        statistic=args.statistic,
        strict=args.strict,
    )
    result = build(
        args.output,
        accuracy=args.accuracy,
        config_tables=args.config_table,
        vehicle_profile=args.vehicle_profile,
        cloud_profile=args.cloud_profile,
        settings=settings,
    )
    _print_warnings(result.warnings)
    compilation = result.compilation
    resolution = compilation.resolution
    print(
        f"wrote {args.output}: {len(resolution.services)} services, "
        f"{len(resolution.configurations)} configurations ({len(resolution.excluded)} left "
        f"out), {len(settings.rtt_ms)} RTTs {settings.rtt_ms[0]:g}-{settings.rtt_ms[-1]:g} ms"
    )
    return 0


def cmd_import_turbo_csv(args: argparse.Namespace) -> int:
    table = import_turbo_csv(args.file)
    write_config_table(args.output, table)
    print(f"wrote {args.output}: {len(table.rows)} configurations")
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    try:
        bundle = Bundle.load(args.bundle)
        bundle.verify()
    except BundleError as exc:
        print(f"{PROG}: invalid: {exc}", file=sys.stderr)
        return 1
    print(
        f"{args.bundle}: valid (schema {bundle.manifest['schema_version']}, "
        f"{len(bundle.services)} services, {len(bundle.rtt_grid_ms)} RTTs)"
    )
    return 0


def _note_grid(bundle: Bundle, rtt_ms: float) -> None:
    used = bundle.show(rtt_ms)["rtt_ms"]
    if abs(used - rtt_ms) > 1e-9:
        print(
            f"{PROG}: note: RTT {rtt_ms:g} ms is between grid points: showing {used:g} ms",
            file=sys.stderr,
        )


def cmd_show(args: argparse.Namespace) -> int:
    bundle = Bundle.load(args.bundle)
    rtt = parse_duration_ms(args.rtt)
    shown = bundle.show(rtt)
    _note_grid(bundle, rtt)
    if args.json:
        print(json.dumps(shown, allow_nan=False))
        return 0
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
    if not args.json:
        raise CurvesInputError("export needs --json (the only export format)")
    text = json.dumps(Bundle.load(args.bundle).export(), allow_nan=False)
    if args.output is None:
        print(text)
        return 0
    with atomic_output(args.output) as tmp:
        tmp.write_text(text + "\n", encoding="utf-8")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    fmt = args.output.suffix.lstrip(".").lower()
    if fmt not in fig.canvas.get_supported_filetypes():
        raise CurvesInputError(f"{args.output}: unknown image format {fmt!r}")
    bundle = Bundle.load(args.bundle)
    rtt = parse_duration_ms(args.rtt)
    curves = bundle.curves(rtt)
    _note_grid(bundle, rtt)
    top = max(step.bandwidth_mbps for curve in curves for step in curve.steps)
    right = max(top * 1.15, 1.0)
    for curve in curves:
        x = [step.bandwidth_mbps for step in curve.steps] + [right]
        y = [step.utility for step in curve.steps]
        ax.step(x, [*y, y[-1]], where="post", label=curve.service, alpha=0.8)
    ax.set_xlim(0, right)
    if args.xscale == "symlog":  # steps span 1 Mbps (motion) to Gbps (raw images)
        ax.set_xscale("symlog", linthresh=1.0)
    ax.set_xlabel("bandwidth allocated to the service [Mbps]")
    ax.set_ylabel("service utility $f_s(U_s)$")
    ax.set_title(f"Service utility curves at RTT {bundle.show(rtt)['rtt_ms']:g} ms")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    with atomic_output(args.output) as tmp:
        fig.savefig(tmp, format=fmt, dpi=150)
    plt.close(fig)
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
        "--slo",
        action="append",
        default=[],
        metavar="TASK=DURATION",
        help="SLO per task (defaults detection=150ms, motion=250ms)",
    )
    p.add_argument(
        "--rtt",
        default="0:200:1",
        metavar="START:STOP:STEP",
        help="RTT grid in ms, stop inclusive (default 0:200:1)",
    )
    p.add_argument(
        "--weight",
        action="append",
        default=[],
        metavar="SERVICE=A[,B]",
        help="f_s(u) = A*u + B (default identity)",
    )
    p.add_argument("--statistic", choices=tuple(STATISTICS), default="p99")
    p.add_argument(
        "--strict",
        action="store_true",
        help="refuse configurations without an accuracy or with missing stages",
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
    p.set_defaults(func=cmd_verify)
    p = sub.add_parser("show", help="service staircases at one RTT")
    p.add_argument("bundle", type=Path)
    p.add_argument("--rtt", required=True, help="RTT (ms, or with a unit: 0.02s)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_show)
    p = sub.add_parser("export", help="the whole bundle as JSON")
    p.add_argument("bundle", type=Path)
    p.add_argument("--json", action="store_true", help="JSON (the only format)")
    p.add_argument("-o", "--output", type=Path, help="file (default: stdout)")
    p.set_defaults(func=cmd_export)
    p = sub.add_parser("plot", help="plot the service curves at one RTT")
    p.add_argument("bundle", type=Path)
    p.add_argument("--rtt", required=True, help="RTT (ms, or with a unit: 0.02s)")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="FIGURE.png")
    p.add_argument(
        "--xscale",
        choices=("symlog", "linear"),
        default="symlog",
        help="bandwidth axis: linear below 1 Mbps, log above (default), or linear",
    )
    p.set_defaults(func=cmd_plot)


SUBCOMMANDS: list[Callable[[Any], None]] = [_add_build, _add_import, _add_inspect]
"""Each adds its parsers to the subparsers object; append to add a subcommand."""


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="TURBO utility-curve bundles")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for add in SUBCOMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    func: Command = args.func
    try:
        return func(args)
    except (CurvesInputError, ProfileFormatError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. piped into head: stop quietly, as cat does
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except OSError as exc:
        print(f"{PROG}: error: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
