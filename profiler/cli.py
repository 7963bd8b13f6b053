"""`turbo-profile`: measure the stages of TURBO configurations on this device and write a
versioned Parquet profile. A thin layer over `profiler.api`."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NoReturn

from formats.cli import EXIT_INTERRUPTED, EXIT_USAGE, OneLineParser
from formats.extras import MissingExtraError, require
from formats.profile import checkpoint_path

if TYPE_CHECKING:  # imported in main, after the check for the profile extra
    from profiler.api import ProfileRequest


def _parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog="turbo-profile",
        description="Measure the stages of every configuration on this device (cameras: "
        "preprocessing, PNG/JPEG encode/decode, inference; motion: rasterizing, track "
        "(de)serialization, MTR inputs, inference), sharing stages, and write a Parquet profile.",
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
    p.add_argument("--role", default="all", choices=["vehicle", "cloud", "all"])
    p.add_argument("--out", help="profile file to write (default: profile-<device>-<role>.parquet)")
    p.add_argument("--catalog", help="configuration catalog (TOML); default: the TURBO space")
    p.add_argument("--services", help="comma-separated services (default: all in the catalog)")
    p.add_argument("--configs", default="*", help="configuration-id glob, e.g. 'ed2-*'")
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
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _fail(message: str) -> NoReturn:
    print(f"turbo-profile: error: {message}", file=sys.stderr)
    raise SystemExit(EXIT_USAGE)


def _log(message: str) -> None:
    print(f"turbo-profile: {message}", file=sys.stderr)


def _os_error(exc: OSError) -> str:
    """An OSError on one line: the file, and what went wrong."""
    what = exc.strerror or next(iter(str(exc).splitlines()), "") or type(exc).__name__
    return f"{exc.filename}: {what}" if exc.filename else what


def _interrupted(request: ProfileRequest | None) -> int:
    """Ctrl-C: one line saying what was kept and how to go on."""
    ckpt = None if request is None else checkpoint_path(request.out)
    if ckpt is not None and ckpt.is_file():
        _log(
            f"interrupted: the stages measured so far are kept in {ckpt}; "
            "run the same command with --resume to continue"
        )
    else:
        _log("interrupted: nothing was written")
    return EXIT_INTERRUPTED


def _print_list(rows: list[dict[str, Any]], line: str, as_json: bool) -> None:
    """A `--list-*` answer: JSON, or one formatted line per row."""
    if as_json:
        print(json.dumps(rows, indent=2))
    else:
        for row in rows:
            print(line.format(**row))


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    request = None
    try:
        require("profile", "turbo-profile")
    except MissingExtraError as exc:
        _fail(str(exc))
    # After the check: the API imports torch, OpenCV and the model families.
    from profiler.api import (
        ProfileRequest,
        UsageError,
        format_summary,
        list_configurations,
        list_model_records,
        profile,
        summary,
    )

    if args.list_models:
        _print_list(list_model_records(), "{name:<24} {family:<13} {parameters:>12,}", args.json)
        return 0
    try:
        request = ProfileRequest.from_args(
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
            _print_list(
                list_configurations(request), "{service:<12} {config:<20} {side}", args.json
            )
            return 0
        result = profile(request, resume=args.resume, progress=not args.quiet, log=_log)
    except UsageError as exc:
        _fail(str(exc))
    except OSError as exc:  # writing the checkpoint or the profile (disk full, permissions)
        _fail(_os_error(exc))
    except KeyboardInterrupt:
        return _interrupted(request)
    report = summary(result)
    print(json.dumps(report, indent=2) if args.json else format_summary(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
