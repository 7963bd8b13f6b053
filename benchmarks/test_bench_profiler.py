"""Profiler targets: harness overhead per sample, and what stage sharing saves.

Run with `.venv/bin/pytest benchmarks --benchmark-only`.
"""

from __future__ import annotations

import os
from pathlib import Path

from profiler.harness import measure

TINY = str(Path(__file__).resolve().parents[1] / "tests" / "data" / "tiny_catalog.toml")

SAMPLES = 100_000
# Per sample, on an empty stage: what lands inside the wall-clock reads (floor: ~0.1 us for the
# clock + call), and the whole loop, which also reads the process CPU clock twice per sample
# outside them (CLOCK_PROCESS_CPUTIME_ID is a system call, 0.6-1.5 us each on a VM).
INSIDE_CLOCK_TARGET_S = 1e-6
OVERHEAD_TARGET_S = 10e-6
SHARING_TARGET = 5.0  # naive executions / executed, default catalog, role all


class EmptyStage:
    def prepare(self, frame: int) -> None:
        return None

    def run(self, x: None) -> None:
        return None


def test_harness_overhead_per_sample(benchmark):
    stage = EmptyStage()
    m = benchmark.pedantic(
        measure,
        args=("empty", stage, [0]),
        kwargs={"samples": SAMPLES, "warmup": 0},
        rounds=5,
        iterations=1,
    )
    if benchmark.disabled:
        return
    per_sample = benchmark.stats.stats.median / SAMPLES
    timed_ns = float(m.times_ns.mean())
    benchmark.extra_info.update(per_sample_us=per_sample * 1e6, timed_interval_ns=timed_ns)
    print(f"\nharness: {per_sample * 1e9:.0f} ns per sample, {timed_ns:.0f} ns inside the clock")
    assert per_sample <= OVERHEAD_TARGET_S
    assert timed_ns * 1e-9 <= INSIDE_CLOCK_TARGET_S


def test_stage_sharing_ratio_default_catalog(benchmark, tmp_path):
    from profiler.api import ProfileRequest
    from profiler.plan import build_plan

    # The default catalog's frames (detection) and scenes (motion), as `turbo-profile` finds them.
    request = ProfileRequest.from_args(out=str(tmp_path / "p.parquet"))
    catalog, sources = request.catalog, request.sources()
    plan = benchmark(build_plan, catalog, request.pairs, sources, "all")
    executed, naive = plan.executions(samples=500, warmup=10)
    ratio = naive / executed
    benchmark.extra_info.update(executed=executed, naive=naive, ratio=ratio)
    print(f"\nstage sharing: {naive} naive / {executed} executed = {ratio:.1f}x")
    assert ratio > SHARING_TARGET


def test_preprocess_cv2_against_pil(benchmark):
    """Why cv2 is the default: the same transform (tests check faithfulness), several x faster."""
    import time

    from pipelines.preprocess import ResizePad
    from profiler.frames import builtin_frames

    frame = builtin_frames({"front": (1920, 1280)}, 1)["front"].frames[0]
    cv2_fn = ResizePad(1024, (124, 116, 104), implementation="cv2").function()
    pil_fn = ResizePad(1024, (124, 116, 104), implementation="pil").function()
    benchmark(cv2_fn, frame)
    if benchmark.disabled:
        return
    t0 = time.perf_counter()
    for _ in range(20):
        pil_fn(frame)
    pil_s = (time.perf_counter() - t0) / 20
    ratio = pil_s / benchmark.stats.stats.median
    benchmark.extra_info.update(pil_ms=pil_s * 1e3, speedup=ratio)
    print(
        f"\npreprocess 1920x1280 -> 1024: cv2 {benchmark.stats.stats.median * 1e3:.2f} ms, "
        f"PIL {pil_s * 1e3:.2f} ms ({ratio:.1f}x)"
    )
    assert ratio > 1.0


COPY_MAKE_BORDER_TARGET = 1.0  # speed-up of copyMakeBorder over canvas-then-paste, at least


def test_preprocess_copy_make_border_against_canvas_then_paste(benchmark):
    """The cv2 path pads with copyMakeBorder (byte-identical, tests/test_preprocess.py) instead
    of filling an S x S canvas and pasting: the fill wrote the content area twice."""
    import time

    from pipelines.preprocess import ResizePad
    from profiler.frames import builtin_frames
    from tests.helpers import canvas_then_paste

    frame = builtin_frames({"front": (1920, 1280)}, 1)["front"].frames[0]
    resize = ResizePad(1536, (124, 116, 104), implementation="cv2")
    benchmark(resize.function(), frame)
    if benchmark.disabled:
        return
    runs = []
    for _ in range(30):
        t0 = time.perf_counter()
        canvas_then_paste(resize, frame)
        runs.append(time.perf_counter() - t0)
    old_s = sorted(runs)[len(runs) // 2]
    ratio = old_s / benchmark.stats.stats.median
    benchmark.extra_info.update(canvas_then_paste_ms=old_s * 1e3, speedup=ratio)
    print(
        f"\npreprocess 1920x1280 -> 1536: copyMakeBorder {benchmark.stats.stats.median * 1e3:.2f}"
        f" ms, np.full + paste {old_s * 1e3:.2f} ms ({ratio:.2f}x)"
    )
    assert ratio > COPY_MAKE_BORDER_TARGET


FLOOR_TARGET = 1.5
"""Aim (not asserted): the full vehicle profile's wall time within 1.5x of its floor."""
CAMERAS = "front,front_left,front_right,side_left,side_right"


def _write_frames(folder: Path, width: int, height: int, count: int) -> Path:
    """`count` distinct frames as PNG files: mosaics of the built-in photos (frame i is the
    i-th mosaic), written to a folder so the profile reads them as given frames."""
    import cv2

    from profiler.frames import _mosaic

    folder.mkdir(parents=True, exist_ok=True)
    for i in range(count):
        frame = cv2.cvtColor(_mosaic(width, height, i), cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(folder / f"{i:04d}.png"), frame)
    return folder


def test_vehicle_profile_against_its_floor(benchmark, summary, tmp_path_factory):
    """The default catalog's vehicle profile at the default settings on 459 distinct frames per
    camera size: its wall time against the floor, the sum over its distinct stages of the
    samples they took times their median time (what measuring them alone back to back, with
    nothing else, would take). Every stage must reach a P99 claim (n_effective and distinct
    frames enough). Timed: TURBO_BENCH_SERVICES (default the five cameras; motion's MotionCNN
    takes seconds a run on a CPU), TURBO_BENCH_CONFIGS (a configuration glob, default all),
    TURBO_BENCH_CATALOG (default the TURBO space), TURBO_BENCH_FRAMES (default 459),
    TURBO_BENCH_PRECISION (adaptive sampling, e.g. 5%). Untimed (scripts/test.sh): the tiny
    catalog, 6 frames."""
    import time

    from models.catalog import load_catalog
    from models.tasks import frame_size
    from profiler.api import ProfileRequest, profile

    root = tmp_path_factory.mktemp("vehicle")
    configs = "*"
    if benchmark.disabled:
        catalog, names, count, samples = TINY, ["front"], 6, 20
    else:
        catalog = os.environ.get("TURBO_BENCH_CATALOG")
        count, samples = int(os.environ.get("TURBO_BENCH_FRAMES", "459")), 500
        names = os.environ.get("TURBO_BENCH_SERVICES", CAMERAS).split(",")
        configs = os.environ.get("TURBO_BENCH_CONFIGS", "*")
    declared = load_catalog(catalog).services
    sizes = {s: frame_size(declared[s].declared) for s in names if declared[s].family != "motion"}
    folders: dict[tuple[int, int], Path] = {}
    for w, h in sizes.values():
        if (w, h) not in folders:
            folders[w, h] = _write_frames(root / f"{w}x{h}", w, h, count)
    request = ProfileRequest.from_args(
        catalog=catalog,
        role="vehicle",
        services=names,
        configs=configs,
        frames=[f"{s}={folders[size]}" for s, size in sizes.items()],
        builtin_scenes=count,
        samples=samples,
        precision=os.environ.get("TURBO_BENCH_PRECISION"),
        out=str(root / "vehicle.parquet"),
    )
    t0 = time.perf_counter()
    result = benchmark.pedantic(profile, args=(request,), kwargs={"progress": False}, rounds=1)
    wall = time.perf_counter() - t0
    rows = [r for r in result.run.stages.to_pylist() if r["op"] not in ("payload", "result")]
    floor = sum(r["n"] * r["p50_ms"] for r in rows) / 1e3
    # What the kept samples themselves took (their mean, not median, times n): wall time
    # above it is the harness's own (preparing inputs, building, warm-ups, measuring again).
    sampled = sum(r["n"] * r["mean_ms"] for r in rows) / 1e3
    status = result.run.meta["status"]
    again = sum(1 for e in result.run.meta["interference"]["stages"].values() if e["remeasured"])
    claims = sum(1 for r in rows if r["enough_for_p99"])
    line = (
        f"vehicle profile ({','.join(names)}, {count} frames per size, {samples} samples): "
        f"{wall:.0f} s against a floor of {floor:.0f} s ({wall / floor:.2f}x; aim "
        f"{FLOOR_TARGET}x), the kept samples themselves {sampled:.0f} s; {len(rows)} stages, "
        f"{claims} with a P99 claim, {again} measured again; phases {status['phases_s']}"
    )
    summary.append(line)
    print("\n" + line)
    benchmark.extra_info.update(
        wall_s=wall, floor_s=floor, sampled_s=sampled, ratio=wall / floor, again=again
    )
    if not benchmark.disabled:  # 459 distinct frames: on a quiet machine every stage claims
        weak = {r["stage_id"]: r["n_effective"] for r in rows if not r["enough_for_p99"]}
        assert not weak, f"n_effective below the claim (a busy machine's load drifts): {weak}"
