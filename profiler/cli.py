"""`turbo-profile`: measure the stages of TURBO configurations on this device and write a
versioned Parquet profile; `turbo-profile compare A B` compares two. A thin layer over
`profiler.api` and `profiler.compare`.

Arguments, the catalog, the files named and the device spec are checked before torch, OpenCV
and the model code are imported (`profiler.api` is light until a request runs), so bad input
is refused at once; listing configurations and comparing profiles import none of them."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NoReturn

from formats.cli import EXIT_USAGE, OneLineParser, one_line, os_error, run_command
from formats.errors import FormatError
from formats.extras import MissingExtraError, load_extra
from formats.outputs import Written
from formats.profile import checkpoint_path

if TYPE_CHECKING:
    from profiler.api import ProfileRequest

PROG = "turbo-profile"
MEASURING_IMPORTS = ("torch", "torchvision", "cv2", "effdet")
"""What measuring (and `--list-models`) imports: loaded in one place, after the checks, so a
package that is installed but broken is one line (formats.extras.load_extra)."""


def _parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog=PROG,
        description="Measure the stages of every configuration on this device (cameras: "
        "preprocessing, PNG/JPEG encode/decode, inference; motion: rasterizing, track "
        "(de)serialization, MTR inputs, inference), sharing stages, and write a Parquet profile.",
        epilog="turbo-profile compare A.parquet B.parquet [--fail-on COLUMN:+5%] [--json] "
        "compares two profiles (turbo-profile compare --help).",
    )
    p.add_argument(
        "--device",
        default="cpu",
        help="cpu, cuda[:N], or a class: orin-agx, orin-nx, orin-nano, h100-pcie, h100-sxm, "
        "h100-nvl, or a family: orin, h100 (default cpu)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="profile as --device even on a machine of another class (recorded as forced)",
    )
    p.add_argument(
        "--role",
        default="all",
        choices=["vehicle", "cloud", "all"],
        help="which configurations' stages to measure: the vehicle side, the cloud side, or "
        "all (default all)",
    )
    p.add_argument("--out", help="profile file to write (default: profile-<device>-<role>.parquet)")
    p.add_argument("--catalog", help="configuration catalog (TOML); default: the TURBO space")
    p.add_argument("--services", help="comma-separated services (default: all in the catalog)")
    p.add_argument(
        "--configs",
        default="*",
        help="comma-separated configuration-id globs, e.g. 'ed1-*,ed2-image-jpeg90' (default: all)",
    )
    p.add_argument(
        "--frames",
        action="append",
        metavar="DIR|SERVICE=DIR|FILE.parquet",
        help="frames: one folder for all services, SERVICE=DIR per service (repeat), or a Waymo "
        "v2 camera_image Parquet file; default: the built-in sample set",
    )
    p.add_argument("--max-frames", type=int, help="use at most this many frames per source")
    p.add_argument(
        "--builtin-frames",
        type=int,
        default=4,
        metavar="N",
        help="frames per built-in sample set, when no --frames are given (default 4; a payload "
        "P99 claim needs 459)",
    )
    p.add_argument(
        "--scenes",
        metavar="FILE.parquet|DIR",
        help="motion scenes: a scene file or a folder of them (docs/scene-format.md); default: "
        "synthetic scenes",
    )
    p.add_argument(
        "--builtin-scenes",
        type=int,
        default=8,
        metavar="N",
        help="synthetic scenes per motion service, when no --scenes are given (default 8)",
    )
    p.add_argument(
        "--scene-seed", type=int, default=0, help="seed of the first synthetic scene (default 0)"
    )
    p.add_argument("--samples", type=int, default=500, help="timed runs per stage (default 500)")
    p.add_argument(
        "--precision",
        metavar="PCT%|FRACTION",
        help="adaptive sampling: stop a stage at the first check (918, 1836, ... samples) where "
        "its P99 claim holds and its upper bound lies within this of its P99, e.g. 5%%",
    )
    p.add_argument(
        "--max-samples",
        type=int,
        metavar="N",
        help="with --precision: the most samples per stage (default 3672)",
    )
    p.add_argument(
        "--task-samples",
        action="append",
        default=[],
        metavar="FAMILY=N",
        help="timed runs per stage of one task family's services instead (repeat), e.g. "
        "motion=5 where a model takes seconds a run",
    )
    p.add_argument("--warmup", type=int, default=10, help="untimed runs before (default 10)")
    p.add_argument("--budget", type=float, metavar="SECONDS", help="stop cleanly after this long")
    p.add_argument("--resume", action="store_true", help="continue from the run's checkpoint")
    p.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        metavar="MODEL=PATH",
        help="weights for a catalog model (effdet .pth or TURBO Lightning .ckpt); else random",
    )
    p.add_argument("--preprocess", default="cv2", choices=["cv2", "pil"], help="implementation")
    p.add_argument(
        "--threads",
        type=int,
        help="torch intra-op and OpenCV threads (default: the --cpus count, else theirs)",
    )
    p.add_argument(
        "--cpus",
        metavar="SPEC",
        help="pin the run to these CPUs, e.g. 0-3,6 (recorded; README: a quiet profile)",
    )
    p.add_argument("--list-configs", action="store_true", help="list configurations and exit")
    p.add_argument(
        "--list-models",
        action="store_true",
        help="list every registered model with its family and parameter count, and exit",
    )
    p.add_argument("--json", action="store_true", help="print the summary (or list) as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress (bar, or lines in a log)")
    return p


def _compare_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog=f"{PROG} compare",
        description="Compare two profiles, per stage and per configuration: each statistic on "
        "both sides and its change (B against A); exit 1 when a --fail-on threshold is crossed.",
    )
    p.add_argument("a", metavar="A.parquet", help="the baseline profile")
    p.add_argument("b", metavar="B.parquet", help="the profile compared with it")
    p.add_argument(
        "--fail-on",
        action="append",
        default=[],
        metavar="COLUMN:[+|-]N[%]",
        help="exit 1 when a stage's or configuration's COLUMN changes by more than N%% of A's "
        "value (+: increases, -: decreases, no sign: either; without %%, N in the column's "
        "unit); a value on one side only crosses it; repeatable, e.g. p99_upper_ms:+5%%",
    )
    p.add_argument("--json", action="store_true", help="print the comparison as JSON")
    return p


def _fail(message: str) -> NoReturn:
    """Bad input: one line and SystemExit(2), as argparse does (run_command lets it out)."""
    print(f"{PROG}: error: {one_line(message)}", file=sys.stderr)
    raise SystemExit(EXIT_USAGE)


def _log(message: str) -> None:
    print(f"{PROG}: {message}", file=sys.stderr)


def _kept(request: ProfileRequest | None, written: Written | None) -> str:
    """Ctrl-C or SIGTERM: what was kept and how to go on."""
    if written is not None and written.since():
        return written.sentence()
    ckpt = None if request is None else checkpoint_path(request.out)
    if ckpt is not None and ckpt.is_file():
        return (
            f"the stages measured so far are kept in {ckpt}; "
            "run the same command with --resume to continue"
        )
    return "nothing was written"


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, int) and not isinstance(value, bool):
        return f"{value:,}"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _print_list(rows: list[dict[str, Any]], columns: dict[str, str], as_json: bool) -> None:
    """A `--list-*` answer: JSON, or a table of `columns` (key -> heading) with its header;
    numbers right-aligned."""
    if as_json:
        print(json.dumps(rows, indent=2))
        return
    table = [list(columns.values()), *([_cell(row[k]) for k in columns] for row in rows)]
    numeric = [all(isinstance(row[k], (int, float)) for row in rows) for k in columns]
    widths = [max(len(line[i]) for line in table) for i in range(len(columns))]
    for line in table:
        cells = (
            cell.rjust(w) if right else cell.ljust(w)
            for cell, w, right in zip(line, widths, numeric, strict=True)
        )
        print("  ".join(cells).rstrip())


def compare_main(argv: Sequence[str]) -> int:
    """`turbo-profile compare`: 0 when no threshold is crossed, 1 when one is, 2 bad input."""
    from formats.profile import read_profile
    from profiler.compare import CompareError, Threshold, compare, format_comparison

    args = _compare_parser().parse_args(argv)
    try:
        thresholds = [Threshold.parse(t) for t in args.fail_on]
        result = compare(read_profile(args.a), read_profile(args.b), thresholds)
    except (CompareError, FormatError) as exc:
        _fail(" ".join(str(exc).split()))
    if args.json:
        print(json.dumps(result.to_dict(), indent=2, allow_nan=False))
    else:
        print(format_comparison(result))
    return 1 if result.crossings else 0


def _profile(args: argparse.Namespace, state: dict[str, Any]) -> int:
    from profiler.api import (  # light: the measuring modules are imported when a run starts
        ProfileRequest,
        UsageError,
        format_summary,
        list_configurations,
        list_model_records,
        profile,
        summary,
    )

    try:
        if args.list_models:
            load_extra("profile", PROG, MEASURING_IMPORTS)
            _print_list(
                list_model_records(),
                {"name": "model", "family": "family", "parameters": "parameters"},
                args.json,
            )
            return 0
        request = state["request"] = ProfileRequest.from_args(
            device=args.device,
            role=args.role,
            out=args.out,
            catalog=args.catalog,
            services=args.services.split(",") if args.services else None,
            configs=args.configs,
            frames=args.frames,
            max_frames=args.max_frames,
            samples=args.samples,
            warmup=args.warmup,
            budget_s=args.budget,
            checkpoints=args.checkpoint,
            preprocess=args.preprocess,
            threads=args.threads,
            builtin_frames=args.builtin_frames,
            force=args.force,
            scenes=args.scenes,
            builtin_scenes=args.builtin_scenes,
            scene_seed=args.scene_seed,
            task_samples=args.task_samples,
            cpus=args.cpus,
            precision=args.precision,
            max_samples=args.max_samples,
        )
        if args.list_configs:
            _print_list(list_configurations(request), LIST_COLUMNS, args.json)
            return 0
        load_extra("profile", PROG, MEASURING_IMPORTS)
        state["written"] = Written([request.out])
        result = profile(request, resume=args.resume, progress=not args.quiet, log=_log)
    except (UsageError, MissingExtraError) as exc:
        _fail(str(exc))
    except OSError as exc:  # writing the checkpoint or the profile (disk full, permissions)
        _fail(os_error(exc))
    report = summary(result)
    print(json.dumps(report, indent=2) if args.json else format_summary(report))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args_in = list(sys.argv[1:] if argv is None else argv)
    state: dict[str, Any] = {}

    def body() -> int:
        if args_in[:1] == ["compare"]:  # `turbo-profile` with no subcommand measures, as ever
            return compare_main(args_in[1:])
        return _profile(_parser().parse_args(args_in), state)

    return run_command(
        PROG,
        body,
        kept=lambda: _kept(state.get("request"), state.get("written")),
        final=argv is None,
    )


LIST_COLUMNS = {
    "service": "service",
    "config": "config",
    "side": "side",
    "model": "model",
    "placement": "placement",
    "codec": "codec",
    "slo_ms": "SLO ms",
}
"""What `--list-configs` prints per configuration (`--json`: every field of the record)."""


if __name__ == "__main__":
    raise SystemExit(main())
