"""`turbo-profile`: measure the stages of TURBO configurations on this device and write a
versioned Parquet profile. A thin layer over `profiler.api`."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import NoReturn

from profiler.api import (
    ProfileRequest,
    UsageError,
    format_summary,
    list_configurations,
    profile,
    summary,
)

EXIT_USAGE = 2


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="turbo-profile",
        description="Measure preprocessing, PNG/JPEG encode/decode and inference of every "
        "configuration on this device, sharing stages, and write a Parquet profile.",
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
    p.add_argument("--samples", type=int, default=500, help="timed runs per stage (default 500)")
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
    p.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's)")
    p.add_argument(
        "--cpus",
        metavar="SPEC",
        help="pin the run to these CPUs, e.g. 0-3,6 (recorded; README: a quiet profile)",
    )
    p.add_argument("--list-configs", action="store_true", help="list configurations and exit")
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


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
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
            cpus=args.cpus,
        )
        if args.list_configs:
            rows = list_configurations(request)
            if args.json:
                print(json.dumps(rows, indent=2))
            else:
                for r in rows:
                    print(f"{r['service']:<12} {r['config']:<20} {r['side']}")
            return 0
        result = profile(request, resume=args.resume, progress=not args.quiet, log=_log)
    except UsageError as exc:
        _fail(str(exc))
    except OSError as exc:  # writing the checkpoint or the profile (disk full, permissions)
        _fail(_os_error(exc))
    report = summary(result)
    print(json.dumps(report, indent=2) if args.json else format_summary(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
