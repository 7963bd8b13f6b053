"""The profiler's Python API: validate a request, run it, write the profile, summarise it.

Everything a request can get wrong is checked before anything is measured or written; what
needs no torch, OpenCV or model code (arguments, the catalog, the files named, the device
spec) before any of it is imported, so `turbo-profile` refuses bad input at once. The
measuring modules are imported where a request is resolved and run.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from formats.errors import FormatError
from formats.outputs import output_lock, refuse_overwriting_inputs
from formats.profile import (
    DEFAULT_STATISTIC,
    SIDES,
    checkpoint_path,
    min_samples_of,
    profile_outputs,
    row_value,
    side_total,
    sidecar_files,
    stand_in_sources,
    weakness,
    write_profile,
)
from models.catalog import (
    Catalog,
    CatalogError,
    Configuration,
    Service,
    configuration_record,
    load_catalog,
)
from models.checkpoints import CheckpointError
from models.registry import count_parameters, get_model_config, list_models, model_family
from models.tasks import frame_size, scene_limits
from profiler.device import DeviceError, DeviceInfo, check_device, resolve_device
from profiler.interference import CpuSpecError, parse_cpus, pinned
from profiler.settings import RunSettings

if TYPE_CHECKING:  # the measuring modules (torch, OpenCV) are imported where they run
    from profiler.plan import Plan
    from profiler.runner import ProfileRun
    from profiler.stages import Source


class UsageError(ValueError):
    """Bad input: the CLI prints it on one line and exits 2."""


@dataclass(frozen=True)
class ProfileRequest:
    device: str
    role: str
    out: Path
    catalog: Catalog
    pairs: tuple[tuple[Service, Configuration], ...]
    frames: tuple[str, ...] | None
    max_frames: int | None
    settings: RunSettings
    threads: int | None
    checkpoints: Mapping[str, str]  # model key -> weights file, as given
    builtin_frames: int = 4  # frames per built-in set (used when `frames` is None)
    force: bool = False  # profile as `device` even if this machine is not that class
    scenes: str | None = None  # scene file or folder for motion services; None: synthetic
    builtin_scenes: int = 8  # synthetic scenes (used when `scenes` is None)
    scene_seed: int = 0  # the first synthetic scene's seed

    @classmethod
    def from_args(
        cls,
        *,
        device: str = "cpu",
        role: str = "all",
        out: str | None = None,
        catalog: str | None = None,
        services: Sequence[str] | None = None,
        configs: str = "*",
        frames: Sequence[str] | None = None,
        max_frames: int | None = None,
        samples: int = 500,
        warmup: int = 10,
        budget_s: float | None = None,
        checkpoints: Sequence[str] = (),
        preprocess: str = "cv2",
        threads: int | None = None,
        builtin_frames: int = 4,
        force: bool = False,
        scenes: str | None = None,
        builtin_scenes: int = 8,
        scene_seed: int = 0,
        task_samples: Sequence[str] = (),
        cpus: str | None = None,
        precision: str | None = None,
        max_samples: int | None = None,
    ) -> ProfileRequest:
        for name, value, low in (
            ("--samples", samples, 1),
            ("--warmup", warmup, 0),
            ("--max-frames", max_frames, 1),
            ("--threads", threads, 1),
            ("--builtin-frames", builtin_frames, 1),
            ("--builtin-scenes", builtin_scenes, 1),
            ("--scene-seed", scene_seed, 0),
            ("--max-samples", max_samples, 1),
        ):
            if value is not None and value < low:
                raise UsageError(f"{name} must be at least {low}, got {value}")
        pinned_cpus = None
        if cpus is not None:
            try:
                pinned_cpus = parse_cpus(cpus, os.sched_getaffinity(0))
            except CpuSpecError as exc:
                raise UsageError(str(exc)) from None
        fraction = parse_precision(precision)
        if max_samples is not None and fraction is None:
            raise UsageError("--max-samples bounds adaptive sampling: give --precision too")
        if budget_s is not None and not (math.isfinite(budget_s) and budget_s > 0):
            raise UsageError(f"--budget must be a finite number of seconds > 0, got {budget_s}")
        try:
            check_device(device)
        except DeviceError as exc:
            raise UsageError(str(exc)) from None
        overrides = []
        for item in task_samples:
            task, sep, count = item.partition("=")
            if not sep or not count.isdigit() or int(count) < 1:
                raise UsageError(f"--task-samples {item!r}: expected TASK_FAMILY=N with N >= 1")
            overrides.append((task, int(count)))
        try:
            cat = load_catalog(catalog)
            pairs = tuple(cat.select(services, configs))
        except CatalogError as exc:
            raise UsageError(str(exc)) from None
        weights = {}
        for item in checkpoints:
            key, sep, path = item.partition("=")
            if not sep or not path:
                raise UsageError(f"--checkpoint {item!r}: expected MODEL=PATH")
            if key not in cat.models:
                raise UsageError(f"--checkpoint {item!r}: no model {key!r} in the catalog")
            if not Path(path).is_file():
                raise UsageError(f"--checkpoint {item!r}: file {path} does not exist")
            weights[key] = path
        target = Path(out) if out else Path(f"profile-{device.replace(':', '')}-{role}.parquet")
        _check_out(target)
        given = [catalog, *weights.values()]
        for item in frames or ():
            paths = [item, item.partition("=")[2] or None]
            if not any(p is not None and Path(p).exists() for p in paths):
                raise UsageError(f"--frames {item!r}: no such folder or file")
            given += paths
        if scenes is not None and not Path(scenes).exists():
            raise UsageError(f"--scenes {scenes}: no such file or folder")
        if scenes is not None:  # its files are inputs too (the module loads torch: only now)
            from profiler.scenes import SceneError, scene_files

            try:
                given += [str(f) for f in scene_files(scenes)]
            except SceneError as exc:
                raise UsageError(str(exc)) from None
        try:
            outputs = dict.fromkeys([*profile_outputs(target), *sidecar_files(target)])  # once
            refuse_overwriting_inputs(outputs, given)
        except FormatError as exc:
            raise UsageError(f"--out {exc}") from None
        return cls(
            device=device,
            role=role,
            out=target,
            catalog=cat,
            pairs=pairs,
            frames=tuple(frames) if frames else None,
            max_frames=max_frames,
            settings=RunSettings(
                samples,
                warmup,
                budget_s,
                preprocess,
                task_samples=tuple(overrides),
                cpus=cpus,
                precision=fraction,
                max_samples=max_samples,
            ),
            # Torch's and OpenCV's pools sized to the pinned CPUs unless --threads says
            threads=threads if threads is not None or pinned_cpus is None else len(pinned_cpus),
            checkpoints=weights,
            builtin_frames=builtin_frames,
            force=force,
            scenes=scenes,
            builtin_scenes=builtin_scenes,
            scene_seed=scene_seed,
        )

    def _cameras(self, services: Mapping[str, Service]) -> dict[str, Source]:
        from profiler.frames import resolve_frames

        sizes = {name: frame_size(s.declared) for name, s in services.items()}
        return dict(
            resolve_frames(
                self.frames, sizes, max_frames=self.max_frames, builtin_count=self.builtin_frames
            )
        )

    def _scenes(self, services: Mapping[str, Service]) -> dict[str, Source]:
        from profiler.scenes import resolve_scenes

        limits = {name: scene_limits(s.declared) for name, s in services.items()}
        return dict(
            resolve_scenes(
                self.scenes,
                limits,
                count=self.builtin_scenes,
                seed=self.scene_seed,
                max_scenes=self.max_frames,
            )
        )

    def sources(self) -> dict[str, Source]:
        """What every selected service is measured on, by its task family's source hook:
        frame sets for cameras, scene sets for motion."""
        hooks = {"detection": self._cameras, "motion": self._scenes}
        by_family: dict[str, dict[str, Service]] = {}
        for s, _ in self.pairs:
            by_family.setdefault(s.family, {})[s.name] = s
        out: dict[str, Source] = {}
        for family, services in by_family.items():
            if family not in hooks:
                raise UsageError(f"task family {family!r} has no profiling source")
            out.update(hooks[family](services))
        return out

    def resolve(self) -> tuple[DeviceInfo, dict[str, Source], Plan]:
        """The device, the frames or scenes of every service (each of the service's size or
        limits), every checkpoint read and checked against its model, and the plan;
        UsageError if any is bad. Nothing is measured or written."""
        from profiler.frames import FrameError
        from profiler.plan import build_plan
        from profiler.scenes import SceneError

        try:
            device = resolve_device(self.device, force=self.force)
            frame_sets = self.sources()
            plan = build_plan(
                self.catalog,
                self.pairs,
                frame_sets,
                self.role,
                implementation=self.settings.implementation,
                weights=self.read_checkpoints(),
            )
        except (DeviceError, FrameError, SceneError, CheckpointError, ValueError) as exc:
            raise UsageError(str(exc)) from None
        return device, frame_sets, plan

    def read_checkpoints(self) -> dict[str, Any]:
        """Read every `--checkpoint` and check it fits its catalog model (for EfficientDets:
        architecture, class count; for all: every tensor's name and shape), as building the
        model will, through the model's family; CheckpointError if not."""
        infos = {}
        for key, path in self.checkpoints.items():
            ref = self.catalog.models[key]
            check = model_family(ref.family).check_weights
            if check is None:
                raise UsageError(f"--checkpoint {key}: family {ref.family} reads no weights")
            infos[key] = check(get_model_config(ref.architecture, **ref.overrides), path)
        return infos


def parse_precision(text: str | None) -> float | None:
    """`--precision`: `5%` or `0.05`, a fraction in (0, 1); None when not given."""
    if text is None:
        return None
    body = text.strip()
    try:
        value = float(body.removesuffix("%")) / (100.0 if body.endswith("%") else 1.0)
    except ValueError:
        raise UsageError(f"--precision {text!r}: expected a fraction like 5% or 0.05") from None
    if not (math.isfinite(value) and 0.0 < value < 1.0):
        raise UsageError(f"--precision {text!r}: must lie between 0 and 100%")
    return value


def _check_out(target: Path) -> None:
    """The profile, its sidecars and their folder must be writable; UsageError if not."""
    if not target.name.endswith(".parquet"):
        raise UsageError(f"--out {target}: a profile file name ends in .parquet")
    for path in profile_outputs(target):
        if path.is_dir():
            raise UsageError(f"--out {target}: {path} is a directory")
    folder = target.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent  # the folders below this one will be created
    if not folder.is_dir():
        raise UsageError(f"--out {target}: {folder} is not a directory")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise UsageError(f"--out {target}: cannot write in {folder}")


def _source_sets(plan: Plan, frame_sets: Mapping[str, Source]) -> list[Source]:
    """The distinct frame sets the plan's configurations run on (payloads come from these)."""
    used = {c.source for c in plan.chains}
    return list({fs.name: fs for fs in frame_sets.values() if fs.name in used}.values())


def payload_warnings(fs: Source) -> list[str]:
    """Why P99s over this frame set are weak: too few frames (payloads, and the times of
    content-dependent stages), stand-in frames."""
    from profiler.stats import P99_MIN_SAMPLES

    out = []
    what = "scenes" if fs.kind == "scenes" else "frames"
    if fs.n_frames < P99_MIN_SAMPLES:
        out.append(
            f"payloads and content-dependent stage times of {fs.name} come from {fs.n_frames} "
            f"{what}, fewer than the {P99_MIN_SAMPLES} a P99 over {what} needs (99% confidence): "
            "turbo-curves build refuses them without --allow-weak"
        )
    if fs.stand_in:
        note = fs.provenance.get("note", "built-in stand-in frames")
        out.append(f"{fs.name}: {note}; turbo-curves build refuses them without --allow-weak")
    return out


def list_configurations(request: ProfileRequest) -> list[dict[str, Any]]:
    return [configuration_record(s, c) for s, c in request.pairs]


def list_model_records() -> list[dict[str, Any]]:
    """Every registered model: its name, family and parameter count (built on the meta
    device, so no weights are made)."""
    logging.getLogger("timm").setLevel(logging.ERROR)  # deprecation notes of some variants
    return [
        {
            "name": name,
            "family": get_model_config(name).family,
            "parameters": count_parameters(name),
        }
        for name in list_models()
    ]


@dataclass(frozen=True)
class ProfileResult:
    path: Path
    run: ProfileRun


def _quiet(_: str) -> None:
    return None


def profile(
    request: ProfileRequest,
    *,
    resume: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = _quiet,
) -> ProfileResult:
    """Measure, then write the profile atomically; the checkpoint goes once it is written.

    `log` receives one-line notes and warnings (the CLI prints them on stderr). Torch's
    thread count is set to `request.threads` for the run and restored afterwards, and the
    process is pinned to `--cpus` (when given) for the run only. OSError
    when writing the checkpoint or the profile propagates."""
    with contextlib.ExitStack() as held:
        try:
            held.enter_context(output_lock(request.out))  # the profile, sidecar and checkpoint
        except FormatError as exc:  # another run holds them
            raise UsageError(str(exc)) from None
        return _profile_locked(request, resume, progress, log)


def _profile_locked(
    request: ProfileRequest, resume: bool, progress: bool, log: Callable[[str], None]
) -> ProfileResult:
    from pipelines.threads import thread_pools  # torch and OpenCV: only to measure
    from profiler.runner import ResumeError, run_plan
    from profiler.stats import P99_MIN_SAMPLES

    ckpt = checkpoint_path(request.out)
    if ckpt.exists() and not resume:
        raise UsageError(
            f"an unfinished run's checkpoint exists at {ckpt}: pass --resume to continue it, "
            "or delete it"
        )
    device, frame_sets, plan = request.resolve()
    if device.class_warning is not None:
        log(f"warning: {device.class_warning}")
    fewest = min(request.settings.stage_samples(plan).values(), default=P99_MIN_SAMPLES)
    if fewest < P99_MIN_SAMPLES and request.settings.precision is None:
        log(
            f"warning: {fewest} samples per stage are fewer than "
            f"the {P99_MIN_SAMPLES} a P99 claim needs (MLPerf early stopping, 99% confidence)"
        )
    for fs in _source_sets(plan, frame_sets):
        for warning in payload_warnings(fs):
            log(f"warning: {warning}")
    try:
        with pinned(request.settings.cpus), thread_pools(request.threads):
            run = run_plan(
                plan,
                request.catalog,
                frame_sets,
                device,
                request.settings,
                checkpoint=ckpt,
                resume=resume,
                progress=progress,
                log=log,
            )
    except (ResumeError, CheckpointError, CpuSpecError) as exc:
        raise UsageError(str(exc)) from None
    write_profile(request.out, run.stages, run.samples, run.meta)
    if run.meta["status"]["complete"]:
        ckpt.unlink(missing_ok=True)
    return ProfileResult(request.out, run)


def summary(result: ProfileResult, statistic: str = DEFAULT_STATISTIC) -> dict[str, Any]:
    """The run's summary as JSON-able data: stages, each configuration's measured sides and
    payload at `statistic` (formats.profile.side_total and row_value: the totals a build at
    that statistic uses), why rows are weak, sharing."""
    rows = {r["stage_id"]: r for r in result.run.stages.to_pylist()}
    meta = result.run.meta
    least, stand_ins = min_samples_of(meta), stand_in_sources(meta)

    def weak(row: dict[str, Any]) -> list[str]:
        return weakness(row, statistic, min_samples=least, stand_ins=stand_ins)

    configs = []
    for ch in meta["configurations"]:
        sides = {
            side: side_total(rows, ch, side, statistic, min_samples=least, stand_ins=stand_ins)
            for side in SIDES
        }
        payload = rows.get(ch["payload"]) if ch["payload"] else None
        bits = row_value(payload, statistic)[0] if payload else 0.0
        reasons = [f"{sid}: {why}" for t in sides.values() for sid, why in t.weak]
        if payload is not None:
            reasons += [f"{payload['stage_id']}: {why}" for why in weak(payload)]
        configs.append(
            {
                "service": ch["service"],
                "config": ch["config"],
                **{
                    f"{side}_ms": None if t.absent else t.total_ms  # not measured here
                    for side, t in sides.items()
                },
                "payload_mbit": None if bits is None else bits / 1e6,
                "payload_n": payload["n"] if payload else None,
                "payload_stand_in": payload["source"] in stand_ins if payload else None,
                "weak": reasons,
            }
        )
    keys = (
        "stage_id",
        "op",
        "n",
        "n_effective",
        "distinct_frames",
        "p50_ms",
        "p99_ms",
        "p99_upper_ms",
        "bits_p99",
        "bits_p99_upper",
        "noisy",
        "interfered",
        "others_cpu_share",
    )
    return {
        "profile": str(result.path),
        "statistic": statistic,
        "device": meta["device"],
        "role": meta["role"],
        "status": meta["status"],
        "executions": meta["executions"],
        "stages": [{**{k: r.get(k) for k in keys}, "weak": weak(r)} for r in rows.values()],
        "configurations": configs,
    }


def _fmt(value: float | None, scale: float = 1.0) -> str:
    return "-" if value is None else f"{value * scale:.2f}"


def format_summary(report: dict[str, Any]) -> str:
    """The summary as the two tables a person reads at the end of a run; the configuration
    totals are at the report's statistic, as `turbo-curves build` sums them."""
    stat = report["statistic"]
    lines = [
        f"{'stage':<40} {'n':>5} {'n_eff':>5} {'frames':>6} {'p50 ms':>9} {'p99 ms':>9} "
        f"{'p99 ub':>9}  flags"
    ]
    for s in report["stages"]:
        if s["bits_p99"] is None:
            flags = [f for f in ("noisy", "interfered") if s[f]] + (["weak"] if s["weak"] else [])
            frames = "-" if s["distinct_frames"] is None else str(s["distinct_frames"])
            lines.append(
                f"{s['stage_id']:<40} {s['n']:>5} {s['n_effective']:>5} {frames:>6} "
                f"{_fmt(s['p50_ms']):>9} {_fmt(s['p99_ms']):>9} {_fmt(s['p99_upper_ms']):>9}  "
                f"{','.join(flags)}"
            )
    lines += [
        "",
        f"per configuration at statistic {stat} (stage sums and payload, as turbo-curves build "
        "uses them):",
        f"{'service':<12} {'config':<20} {'vehicle ms':>11} {'cloud ms':>9} "
        f"{'payload Mb':>11} {'n':>5}",
    ]
    for c in report["configurations"]:
        n = "-" if c["payload_n"] is None else str(c["payload_n"])
        notes = (" (stand-in frames)" if c["payload_stand_in"] else "") + (
            f" weak: {len(c['weak'])} reasons" if c["weak"] else ""
        )
        lines.append(
            f"{c['service']:<12} {c['config']:<20} {_fmt(c['vehicle_ms']):>11} "
            f"{_fmt(c['cloud_ms']):>9} {_fmt(c['payload_mbit']):>11} {n:>5}{notes}"
        )
    ex, st = report["executions"], report["status"]
    lines += [
        "",
        f"stage executions: {ex['executed']} run, {ex['naive']} with one loop per configuration "
        f"({ex['ratio']:.1f}x fewer)"
        if ex["ratio"]
        else "stage executions: none",
        f"wrote {report['profile']} in {st['elapsed_s']:.1f} s"
        + ("" if st["complete"] else f" (stopped: {st['stopped']}; partial)"),
    ]
    return "\n".join(lines)
