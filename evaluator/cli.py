"""`turbo-eval`: measured accuracy per configuration, shard merge, and dynamic utility.
A thin layer over `evaluator.api` and `evaluator.dynamic`."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from curves.errors import CurvesInputError
from evaluator.errors import EvalInputError
from formats.cli import OneLineParser, run_command
from formats.extras import load_extra, require
from formats.outputs import Written, refuse_overwriting_inputs
from models.catalog import CatalogError

PROG = "turbo-eval"
COMMANDS = ("run", "merge", "dynamic", "windows")
COMMAND_EXTRAS = {"run": ("eval", "profile"), "merge": ("eval",)}
"""Scoring needs pycocotools (and Ray for --backend ray); running reads images and folds the
configurations' pipelines (torch, OpenCV)."""


def perframe_path(accuracy: str) -> str:
    """`x.parquet` -> `x.frames.parquet`, beside it."""
    p = Path(accuracy)
    return str(p.with_name(f"{p.name.removesuffix('.parquet')}.frames.parquet"))


def _pairs(values: Sequence[str], flag: str, form: str = "CONFIG=FILE") -> dict[str, str]:
    out = {}
    for value in values:
        key, sep, path = value.partition("=")
        if not sep or not key or not path:
            raise EvalInputError(f"{flag} {value!r}: expected {form}")
        if key in out:
            raise EvalInputError(f"{flag} {key} given twice")
        out[key] = path
    return out


def work_folder(args: argparse.Namespace) -> Path:
    """`run`'s shard folder: --work, else OUT.work beside the output."""
    return Path(args.work) if args.work else Path(f"{args.out}.work")


def outputs(args: argparse.Namespace) -> list[Path]:
    """The files (and folders) a parsed command writes: what must not be an input, and what
    an interrupted command reports as written."""
    if args.command == "run" and args.shard:
        from evaluator.datasets import Shard

        return [Path(args.out) / Shard.parse(args.shard).name]
    if args.command in ("run", "merge"):
        return [Path(args.out), Path(args.per_frame or perframe_path(args.out))]
    return [Path(p) for p in (args.out if args.command == "windows" else args.output,) if p]


def _run(args: argparse.Namespace) -> int:
    from evaluator.api import evaluate, run_shard
    from evaluator.datasets import Shard, survey
    from evaluator.plan import plan_request, random_weight_models

    dataset = survey(args.dataset, args.images)
    known = dataset.services
    services = args.services.split(",") if args.services else list(known)
    if unknown := [s for s in services if s not in known]:
        raise EvalInputError(f"the dataset has no frames of {', '.join(unknown)}")
    detections = _pairs(args.detections, "--detections")
    checkpoints = _pairs(args.checkpoint, "--checkpoint", "MODEL=PATH")
    request = plan_request(
        args.dataset,
        services,
        images=args.images,
        factory=args.factory,
        catalog_path=args.catalog,
        configs_glob=args.configs,
        detections=detections,
        max_frames=args.max_frames,
        checkpoints=checkpoints,
        device=args.device,
    )
    written = outputs(args)
    refuse_overwriting_inputs(
        written if args.shard else [*written, work_folder(args)],
        [*dataset.files, args.catalog, *detections.values(), *checkpoints.values()],
    )
    if random := random_weight_models(request):
        print(
            f"{PROG}: WARNING: models {', '.join(random)} run with RANDOM WEIGHTS (no "
            "--checkpoint): their mAP is meaningless (recorded in the output metadata)",
            file=sys.stderr,
        )
    load_extra("profile", f"{PROG} run", ("torch", "cv2"))  # one line if torch cannot load
    if args.shard:
        shard = Shard.parse(args.shard)
        path = run_shard(request, shard, args.out, threads=args.threads)
        print(json.dumps({"shard": str(path)}))
        return 0
    result = evaluate(
        request,
        *written,
        shards=args.shards,
        backend=args.backend,
        work=args.work,
        keep_work=args.keep_work,
        threads=args.threads,
    )
    _warn_skipped(result)
    print(json.dumps(result, sort_keys=True))
    return 0


def _warn_skipped(result: dict[str, Any]) -> None:
    skipped = result["skipped_boxes"]
    if skipped["count"]:
        reasons = ", ".join(f"{n} {why}" for why, n in sorted(skipped["reasons"].items()))
        print(
            f"{PROG}: warning: skipped {skipped['count']} of {skipped['of_boxes']} boxes "
            f"({reasons}); recorded in the output metadata",
            file=sys.stderr,
        )


def _merge(args: argparse.Namespace) -> int:
    from evaluator.api import merge
    from evaluator.results import shard_files

    written = outputs(args)
    refuse_overwriting_inputs(written, [f for s in args.shards for f in shard_files(s)])
    result = merge(args.shards, *written)
    _warn_skipped(result)
    print(json.dumps(result, sort_keys=True))
    return 0


def _dynamic(args: argparse.Namespace) -> int:
    from curves import Bundle
    from curves.units import parse_bandwidth_mbps, parse_duration_ms, parse_reading
    from evaluator import dynamic
    from evaluator.results import read_perframe

    bandwidth = parse_reading(args.bandwidth, parse_bandwidth_mbps, "--bandwidth", "Mbps")
    rtt = parse_reading(args.rtt, parse_duration_ms, "--rtt", "ms")
    refuse_overwriting_inputs(outputs(args), [args.per_frame, args.bundle])
    table, _ = read_perframe(args.per_frame)
    bundle = Bundle.load(args.bundle)
    m = dynamic.moments(table)
    dynamic.check_against_bundle(m, bundle)
    allocate = dynamic.bundle_allocator(bundle, rtt)
    budget = bandwidth * 1e6
    results = [
        dynamic.summarize(p, dynamic.improvements(m, p, allocate, budget))
        for p in dynamic.policies(args.windows)
    ]
    if args.output:
        from evaluator.plot import plot_policies

        plot_policies(results, args.output, bandwidth, rtt)
    print(
        json.dumps(
            {
                "bandwidth_mbps": bandwidth,
                "rtt_ms": rtt,
                "unit": "%pt accuracy over on-vehicle only, per moment",
                "policies": [r.__dict__ for r in results],
            },
            sort_keys=True,
            allow_nan=False,
        )
    )
    return 0


def _window_table(args: argparse.Namespace) -> int:
    from evaluator import dynamic
    from evaluator.results import read_perframe
    from evaluator.storage import write_window_table

    refuse_overwriting_inputs(outputs(args), [args.per_frame])
    table, meta = read_perframe(args.per_frame)
    windows = dynamic.window_table(dynamic.moments(table), args.window)
    data = meta.get("dataset", {})
    write_window_table(
        args.out,
        windows,
        {
            "policy": f"window{args.window}",
            "window_size": args.window,
            "per_frame": str(args.per_frame),
            "dataset": {k: data.get(k) for k in ("kind", "digest", "frames", "boxes")},
            "frame_metric": meta.get("frame_metric"),
        },
    )
    count = len(set(windows.column("window").to_pylist()))
    print(json.dumps({"windows": count, "rows": windows.num_rows, "out": str(args.out)}))
    return 0


def _windows(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: comma-separated integers") from None
    if any(v < 1 for v in values):
        raise argparse.ArgumentTypeError("window sizes must be at least 1")
    return values


def _size(text: str) -> int:
    values = _windows(text)
    if len(values) != 1:
        raise argparse.ArgumentTypeError(f"{text!r}: one window size")
    return values[0]


def _threads(text: str) -> int:
    try:
        threads = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: not a whole number of threads") from None
    if threads < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {threads}")
    return threads


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description=__doc__)
    sub = p.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    run = sub.add_parser("run", help="score configurations on a labelled dataset (the default)")
    run.add_argument("--dataset", required=True, help="COCO annotations JSON or Waymo v2 folder")
    run.add_argument("--images", help="folder the COCO file_names are relative to")
    run.add_argument(
        "--factory",
        metavar="MODULE:FUNCTION",
        help="custom detector factory (default: each configuration's pipeline, folded)",
    )
    run.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        metavar="MODEL=PATH",
        help="weights of a catalog model (effdet .pth or Lightning .ckpt; default: random)",
    )
    run.add_argument("--device", default="cpu", help="torch device of the models (default cpu)")
    run.add_argument(
        "--threads", type=_threads, help="torch CPU threads per shard (default: torch's)"
    )
    run.add_argument("--catalog", help="configuration catalog (TOML); default: the TURBO space")
    run.add_argument(
        "--configs",
        default="*",
        help="comma-separated configuration-id globs, e.g. 'ed1-*,ed4-input-jpeg90'",
    )
    run.add_argument("--services", help="comma-separated services (default: the dataset's)")
    run.add_argument(
        "--detections",
        action="append",
        default=[],
        metavar="CONFIG=FILE",
        help="COCO results JSON that replaces running CONFIG (repeat)",
    )
    run.add_argument("--max-frames", type=int, help="at most this many frames per service")
    run.add_argument("--shard", metavar="I/N", help="evaluate shard I of N into the folder -o")
    run.add_argument("--shards", type=int, default=1, help="split the run into N shards")
    run.add_argument("--backend", default="local", choices=["local", "ray"])
    run.add_argument("--work", help="shard folder (default: OUT.work); reused to resume")
    run.add_argument("--keep-work", action="store_true", help="keep the shard folder")
    run.add_argument("--per-frame", help="per-frame table (default: OUT stem + .frames.parquet)")
    run.add_argument("-o", "--out", required=True, help="accuracy table (.parquet) or shard folder")
    run.set_defaults(func=_run)
    merge = sub.add_parser("merge", help="merge the shard folders of one run")
    merge.add_argument("shards", nargs="+")
    merge.add_argument("--per-frame")
    merge.add_argument("-o", "--out", required=True)
    merge.set_defaults(func=_merge)
    dyn = sub.add_parser("dynamic", help="dynamic-utility policies (paper section 5.1.1)")
    dyn.add_argument("per_frame", metavar="PERFRAME.parquet")
    dyn.add_argument("--bundle", required=True)
    dyn.add_argument(
        "--bandwidth", required=True, metavar="MBPS", help="Mbps, or with a unit: 1.5Gbps"
    )
    dyn.add_argument("--rtt", required=True, metavar="MS", help="ms, or with a unit: 0.02s")
    dyn.add_argument("--windows", type=_windows, default=(10, 20, 30, 50), metavar="N,N,...")
    dyn.add_argument("-o", "--output", help="plot (PNG/PDF/SVG) as the paper's Figure 10")
    dyn.set_defaults(func=_dynamic)
    win = sub.add_parser(
        "windows", help="per-window accuracies for `turbo-curves build --window-accuracy`"
    )
    win.add_argument("per_frame", metavar="PERFRAME.parquet")
    win.add_argument("--window", type=_size, required=True, metavar="N", help="moments per window")
    win.add_argument("-o", "--out", required=True, help="window-accuracy table (.parquet)")
    win.set_defaults(func=_window_table)
    return p


def _kept(args: argparse.Namespace | None, written: Written | None) -> str:
    """What an interrupted command leaves: outputs written in full (each atomically, at the
    end), and the finished shards of `run`'s work folder, which the same command reuses."""
    said = "nothing was written" if written is None else written.sentence()
    if args is None or args.command != "run" or args.shard:
        return said
    folder = work_folder(args)
    shards = sorted(folder.glob("shard-*-of-*")) if folder.is_dir() else []
    if not shards:
        return said
    return (
        f"{said}; {len(shards)} finished shards are kept in {folder}, which the same command reuses"
    )


def main(argv: Sequence[str] | None = None) -> int:
    args_in = list(sys.argv[1:] if argv is None else argv)
    if args_in and args_in[0] not in (*COMMANDS, "-h", "--help"):
        args_in = ["run", *args_in]  # `turbo-eval --dataset ...` is `turbo-eval run ...`
    parsed: dict[str, Any] = {}

    def body() -> int:
        args = parsed["args"] = build_parser().parse_args(args_in)
        parsed["written"] = Written(outputs(args))
        for extra in COMMAND_EXTRAS.get(args.command, ()):
            require(extra, f"{PROG} {args.command}")
        return int(args.func(args))

    return run_command(
        PROG,
        body,
        kept=lambda: _kept(parsed.get("args"), parsed.get("written")),
        errors=(EvalInputError, CatalogError, CurvesInputError),
        final=argv is None,
    )


if __name__ == "__main__":
    sys.exit(main())
