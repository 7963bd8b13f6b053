"""The replay loop (docs/replay-format.md): the one holder of the simulated clock.

For one trace and one policy: every period the policy gets an observation (the estimate from
the past times the headroom, the RTT now, the window) and decides; every service captures
frames at its rate with a fixed phase, each sent with the configuration in force when it was
captured; the transport (`curves.replay.transport.fluid`) carries them over the trace; and the
harness writes the per-frame and per-period log. Metrics are computed from that log afterwards
(`curves.replay.metrics`), never here.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from curves.bundle import Bundle
from curves.errors import CurvesInputError
from curves.replay.estimators import Estimator, estimates
from curves.replay.link import cut, repeated, value_at
from curves.replay.policies import BUILT_IN, Baselines, Observation, make_policy
from curves.replay.transport import Sends, fluid
from curves.simulate import SPLITS, Service, bundle_services
from curves.utility import slack
from formats.traces import Trace
from formats.windows import window_accuracies

DEFAULT_PERIOD_S = 0.5
"""The paper's runtime re-allocates every 500 ms (section 5.2)."""
DEFAULT_FPS = 10.0
"""The Waymo cameras' frame rate."""
WINDOW_MOMENT_S = 0.1
"""The default length of a window's moment (an assumption: the Waymo Open Dataset's 10 Hz
frames, the moments `turbo-eval windows` counts), for `window_s`."""
MAX_FRAMES = 5_000_000
"""The most frame rows one command may log: the product of traces, policies, duration and
frame rates is checked before anything runs. An hour of six services at 10 Hz and five
policies (1.08 million frames) peaked at 0.49 GB resident, output written: the limit keeps a
command near 2 GB."""


@dataclass(frozen=True)
class ReplaySettings:
    """Everything a replay is run with except the bundle and the traces (all recorded in the
    output's metadata). `policies` are built-in names (`BUILT_IN`) and `MODULE:FUNCTION`
    allocators; `fps` maps services to frame rates (the others DEFAULT_FPS); `rtt_ms` is a
    constant RTT used instead of the trace's own; `duration_s` None replays the trace once;
    `window_s` the length of an accuracy window when `windows` is on (None: the bundle's
    window size times WINDOW_MOMENT_S)."""

    period_s: float = DEFAULT_PERIOD_S
    estimator: Estimator = field(default_factory=Estimator)
    headroom: float = 1.0
    policies: tuple[str, ...] = BUILT_IN
    baselines: Baselines = field(default_factory=Baselines)
    fps: Mapping[str, float] = field(default_factory=dict)
    rtt_ms: float | None = None
    scale: float = 1.0
    duration_s: float | None = None
    windows: bool = False
    window_s: float | None = None

    def __post_init__(self) -> None:
        for name, value in (("period", self.period_s), ("headroom", self.headroom)):
            if not (math.isfinite(value) and value > 0.0):
                raise CurvesInputError(f"{name} must be a positive number, got {value:g}")
        if not (math.isfinite(self.scale) and self.scale > 0.0):
            raise CurvesInputError(f"--scale must be a positive number, got {self.scale:g}")
        if self.rtt_ms is not None and not (math.isfinite(self.rtt_ms) and self.rtt_ms >= 0):
            raise CurvesInputError(f"--rtt must be finite and >= 0 ms, got {self.rtt_ms:g}")
        if self.duration_s is not None and not (
            math.isfinite(self.duration_s) and self.duration_s > 0.0
        ):
            raise CurvesInputError(f"--duration must be positive, got {self.duration_s:g}")
        if self.window_s is not None and not (math.isfinite(self.window_s) and self.window_s > 0.0):
            raise CurvesInputError(f"--window-s must be positive, got {self.window_s:g}")
        for service, hz in self.fps.items():
            if not (math.isfinite(hz) and 0.0 < hz <= 1000.0):
                raise CurvesInputError(f"--fps {service}={hz:g}: a rate in (0, 1000] Hz")
        if not self.policies or len(set(self.policies)) != len(self.policies):
            raise CurvesInputError("--policy: name each policy once, at least one")
        if self.baselines.split not in SPLITS:
            raise CurvesInputError(f"--split {self.baselines.split!r}: use {', '.join(SPLITS)}")

    def to_dict(self) -> dict[str, object]:
        """The settings as the output's metadata records them."""
        return {
            "period_s": self.period_s,
            "estimator": self.estimator.spec,
            "headroom": self.headroom,
            "policies": list(self.policies),
            "split": self.baselines.split,
            "b1_config": self.baselines.b1_config,
            "b2_config": self.baselines.b2_config,
            "fps": dict(self.fps),
            "rtt_ms": self.rtt_ms,
            "scale": self.scale,
            "duration_s": self.duration_s,
            "windows": self.windows,
            "window_s": self.window_s,
        }


@dataclass(frozen=True)
class Catalog:
    """What the harness needs of a bundle's services, read once: SLOs and frame rates, and
    per configuration (a flat index over every service's) its size S (the bits its b_c
    counts), t_exec, the vehicle time before sending (t_vehicle where the bundle records the
    split, else 0), side and accuracy; each service's floor and what the floor delivers (its
    step 0: the late-floor rule applied)."""

    services: tuple[str, ...]
    slo_ms: npt.NDArray[np.float64]
    fps: npt.NDArray[np.float64]
    index: tuple[dict[str, int], ...]
    config: tuple[str, ...]
    size_bits: npt.NDArray[np.float64]
    t_exec_ms: npt.NDArray[np.float64]
    t_vehicle_ms: npt.NDArray[np.float64]
    on_vehicle: npt.NDArray[np.bool_]
    accuracy: npt.NDArray[np.float64]
    floor: npt.NDArray[np.int64]
    late_floor: npt.NDArray[np.bool_]
    """Floors slower than their SLO whose step the late-floor rule set to accuracy 0."""


@functools.lru_cache(maxsize=4)
def services_of(bundle: Bundle) -> tuple[Service, ...]:
    """`curves.simulate.bundle_services`, read once per bundle (a process replays many)."""
    return bundle_services(bundle)


def catalog(
    bundle: Bundle, fps: Mapping[str, float], services: Sequence[Service] | None = None
) -> Catalog:
    """The bundle's services and configurations as the harness uses them (`services`, or
    `bundle_services`: the candidates the curves were compiled from)."""
    unknown = sorted(set(fps) - set(bundle.services))
    if unknown:
        raise CurvesInputError(f"--fps names services the bundle lacks: {', '.join(unknown)}")
    services = services_of(bundle) if services is None else services
    split = bundle.configurations.select(["service", "config", "t_vehicle_ms"]).to_pylist()
    vehicle_ms = {(r["service"], r["config"]): r["t_vehicle_ms"] or 0.0 for r in split}
    index: list[dict[str, int]] = []
    rows: list[tuple[str, float, float, float, bool, float]] = []
    floor_steps = bundle.curves(bundle.rtt_grid_ms[0])
    floor, late = [], []
    for service, curve in zip(services, floor_steps, strict=True):
        index.append({})
        for c in service.candidates:
            index[-1][c.config] = len(rows)
            is_floor = c.config == curve.steps[0].config
            delivers = curve.steps[0].accuracy if is_floor else c.accuracy
            late.append(is_floor and delivers != c.accuracy)
            rows.append(
                (
                    c.config,
                    c.size_bits,
                    c.t_exec_ms,
                    vehicle_ms.get((service.name, c.config), 0.0),
                    c.on_vehicle,
                    delivers,
                )
            )
        floor.append(index[-1][curve.steps[0].config])
    config, size, t_exec, t_vehicle, side, accuracy = zip(*rows, strict=True)
    return Catalog(
        tuple(s.name for s in services),
        np.array([s.t_slo_ms for s in services]),
        np.array([fps.get(s.name, DEFAULT_FPS) for s in services]),
        tuple(index),
        config,
        np.array(size),
        np.array(t_exec),
        np.array(t_vehicle),
        np.array(side, dtype=bool),
        np.array(accuracy),
        np.array(floor),
        np.array(late, dtype=bool),
    )


def replay_duration(trace: Trace, settings: ReplaySettings) -> float:
    """How long a trace is replayed; CurvesInputError when shorter than one period."""
    duration = settings.duration_s if settings.duration_s is not None else trace.duration_s
    if duration < settings.period_s:
        raise CurvesInputError(
            f"{trace.path}: replays {duration:g} s, shorter than one {settings.period_s:g} s period"
        )
    return duration


def frame_count(duration_s: float, rates_hz: Sequence[float]) -> int:
    """Frames the services capture in [0, duration) (at most)."""
    return sum(math.ceil(duration_s * hz) for hz in rates_hz)


@dataclass(frozen=True)
class Log:
    """One (trace, policy) replay's log, in formats.replay's FRAME_SCHEMA and
    PERIOD_SCHEMA."""

    frames: pa.Table
    periods: pa.Table


def _text(values: Sequence[str | None] | npt.NDArray[np.int64], names: Sequence[str]) -> pa.Array:
    """A dictionary column: codes into `names`, or strings (None for null)."""
    if isinstance(values, np.ndarray):
        return pa.DictionaryArray.from_arrays(pa.array(values, pa.int32()), pa.array(names))
    return pa.array(values, pa.string()).dictionary_encode()


def _constant(value: str, n: int) -> pa.Array:
    return pa.DictionaryArray.from_arrays(pa.array(np.zeros(n, np.int32)), pa.array([value]))


def replay(
    bundle: Bundle,
    trace: Trace,
    rtt: Trace | None,
    settings: ReplaySettings,
    policy_name: str,
    name: str | None = None,
) -> Log:
    """Replay one policy over one trace (RTT: `settings.rtt_ms`, else `rtt`'s, else the
    trace's own column; CurvesInputError without one)."""
    assert trace.uplink_bps is not None
    name = name or trace.path
    services = services_of(bundle)
    info = catalog(bundle, settings.fps, services)
    n_services = len(info.services)
    period = settings.period_s
    duration = replay_duration(trace, settings)
    n_periods = max(1, math.ceil(duration / period * (1.0 - 1e-12)))
    starts = np.arange(n_periods, dtype=np.float64) * period
    horizon = duration + float(info.slo_ms.max()) / 1e3  # every frame's deadline is before it
    bounds = np.append(starts, horizon)
    edges, capacity = repeated(trace.edges_s, trace.uplink_bps * settings.scale, horizon)
    link = cut(edges, capacity, bounds)
    rtt_at = rtt_source(trace, rtt, settings)
    window_at = _windows(bundle, settings)

    # The clock: one decision per period, from the past only.
    estimate = np.asarray(
        estimates(settings.estimator, link.mean, float(capacity[0])) * settings.headroom,
        dtype=np.float64,
    )
    period_rtt = rtt_at(starts)
    period_window = window_at(starts)
    policy = make_policy(policy_name, bundle, services, settings.baselines)
    picked: list[list[int]] = []
    allocated: list[tuple[float, ...]] = []
    fallback: list[str | None] = []
    note: list[str | None] = []
    windows = [None] * n_periods if period_window is None else period_window.tolist()
    for j, (t, mbps, rtt_ms, window) in enumerate(
        zip(starts.tolist(), (estimate / 1e6).tolist(), period_rtt.tolist(), windows, strict=True)
    ):
        decision = policy(Observation(j, t, mbps, rtt_ms, window))
        picked.append([index[c] for index, c in zip(info.index, decision.configs, strict=True)])
        allocated.append(decision.rates_bps)
        fallback.append(decision.fallback)
        note.append(decision.note)
    chosen = np.array(picked, dtype=np.int64).reshape(n_periods, n_services)
    rates = np.array(allocated, dtype=np.float64).reshape(n_periods, n_services)

    # The frames: captured at each service's rate with a fixed phase.
    service, frame, capture = _captures(info.fps, duration)
    captured_in = np.searchsorted(starts, capture, side="right") - 1
    config = chosen[captured_in, service]
    frame_rtt = rtt_at(capture)
    offloaded = ~info.on_vehicle[config]
    window_s = slack(info.slo_ms[service], info.t_exec_ms[config], frame_rtt) / 1e3
    send = capture + info.t_vehicle_ms[config] / 1e3
    sendable = offloaded & (window_s > 0.0)  # a window <= 0 cannot be met: late unsent
    sends = _sends(
        service[sendable],
        send[sendable],
        window_s[sendable],
        info,
        config[sendable],
        starts,
        np.diff(bounds),
    )
    delivery = fluid(starts.tolist(), np.diff(bounds).tolist(), link, rates, sends)
    on_time = np.zeros(len(capture), dtype=bool)
    on_time[sendable] = delivery.on_time
    delivered = np.zeros(len(capture))
    delivered[sendable] = delivery.delivered_bits
    done = np.full(len(capture), np.nan)
    done[sendable] = delivery.done_s
    dropped = np.zeros(len(capture), dtype=bool)
    dropped[sendable] = delivery.dropped
    frame_window = window_at(capture)
    used = np.where(~offloaded | on_time, config, info.floor[service])
    accuracy = _accuracy(bundle, info, used, frame_window)

    nulls = np.where(offloaded, 0.0, np.nan)
    frames = pa.table(
        {
            "trace": _constant(name, len(capture)),
            "policy": _constant(policy_name, len(capture)),
            "service": _text(service, info.services),
            "period": pa.array(captured_in, pa.int32()),
            "config": _text(config, info.config),
            "rate_bps": rates[captured_in, service],
            "rtt_ms": frame_rtt,
            "window": _window_column(frame_window, len(capture)),
            "frame": pa.array(frame, pa.int32()),
            "capture_s": capture,
            "offloaded": offloaded,
            "size_bits": np.where(offloaded, info.size_bits[config], 0.0),
            "send_s": pa.array(send + nulls, from_pandas=True),
            "deadline_s": pa.array(send + window_s + nulls, from_pandas=True),
            "delivered_bits": delivered,
            "done_s": pa.array(done, from_pandas=True),
            "late": offloaded & ~on_time,
            "dropped": dropped,
            "accuracy": accuracy,
        }
    )
    n_rows = n_periods * n_services
    periods = pa.table(
        {
            "trace": _constant(name, n_rows),
            "policy": _constant(policy_name, n_rows),
            "service": _text(np.tile(np.arange(n_services), n_periods), info.services),
            "period": pa.array(np.repeat(np.arange(n_periods), n_services), pa.int32()),
            "config": _text(chosen.reshape(-1), info.config),
            "rate_bps": rates.reshape(-1),
            "rtt_ms": np.repeat(period_rtt, n_services),
            "window": _window_column(
                None if period_window is None else np.repeat(period_window, n_services), n_rows
            ),
            "start_s": np.repeat(starts, n_services),
            "end_s": np.repeat(bounds[1:], n_services),
            "capacity_bps": np.repeat(link.mean, n_services),
            "estimate_bps": np.repeat(estimate, n_services),
            "sent_bits": delivery.sent_bits.reshape(-1),
            "fallback": _text([f for f in fallback for _ in range(n_services)], ()),
            "note": _text([t for t in note for _ in range(n_services)], ()),
        }
    )
    return Log(frames, periods)


def _captures(
    fps: npt.NDArray[np.float64], duration_s: float
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """(service, frame number, capture time) of every frame in [0, duration): service i of n
    captures at (k + i / n) / fps_i, spreading the services' frames over an interval."""
    parts = []
    n = len(fps)
    for i, hz in enumerate(fps.tolist()):
        k = np.arange(math.ceil(duration_s * hz) + 1)
        t = (k + i / n) / hz
        keep = t < duration_s
        parts.append((np.full(int(keep.sum()), i), k[keep], t[keep]))
    service, frame, capture = (np.concatenate(p) for p in zip(*parts, strict=True))
    return service.astype(np.int64), frame.astype(np.int64), capture


def _sends(
    service: npt.NDArray[np.int64],
    send_s: npt.NDArray[np.float64],
    window_s: npt.NDArray[np.float64],
    info: Catalog,
    config: npt.NDArray[np.int64],
    starts: npt.NDArray[np.float64],
    lengths: npt.NDArray[np.float64],
) -> Sends:
    """The frames the transport carries, each in the period its sending starts in (an offset
    that rounds to the period's length starts the next one)."""
    period = np.searchsorted(starts, send_s, side="right") - 1
    offset = send_s - starts[period]
    over = (offset >= lengths[period]) & (period + 1 < len(starts))
    period = np.where(over, period + 1, period)
    offset = np.where(over, 0.0, offset)
    return Sends(service, period, offset, window_s, info.size_bits[config])


def rtt_source(
    trace: Trace, rtt: Trace | None, settings: ReplaySettings
) -> Callable[[npt.NDArray[np.float64]], npt.NDArray[np.float64]]:
    """The RTT at given times: the constant, the RTT trace or the trace's own column."""
    if settings.rtt_ms is not None:
        constant = settings.rtt_ms
        return lambda t: np.full(len(t), constant)
    source = rtt if rtt is not None else trace
    if source.rtt_ms is None:
        raise CurvesInputError(
            f"{trace.path}: no RTT (the trace has no rtt_ms column): give --rtt MS or "
            "--rtt-trace FILE"
        )
    edges, values = source.edges_s, source.rtt_ms
    return lambda t: value_at(edges, values, t)


def _windows(
    bundle: Bundle, settings: ReplaySettings
) -> Callable[[npt.NDArray[np.float64]], npt.NDArray[np.int64] | None]:
    """The accuracy window in force at given times (None without windows): window i covers
    [i w, (i + 1) w), w = `window_s`, repeating after the last as a trace does."""
    if not settings.windows:
        return lambda t: None
    count = bundle.window_count
    if count == 0:
        raise CurvesInputError(f"{bundle.path}: --windows, but the bundle has no window accuracies")
    length = settings.window_s or float(bundle.manifest["windows"]["size"]) * WINDOW_MOMENT_S
    return lambda t: np.floor(t / length).astype(np.int64) % count


def _window_column(window: npt.NDArray[np.int64] | None, n: int) -> pa.Array:
    return pa.nulls(n, pa.int32()) if window is None else pa.array(window, pa.int32())


def _accuracy(
    bundle: Bundle,
    info: Catalog,
    config: npt.NDArray[np.int64],
    window: npt.NDArray[np.int64] | None,
) -> npt.NDArray[np.float64]:
    """What each frame delivers with the configuration it ends up with: its accuracy, or in
    its window the window's (a configuration without one keeps the bundle's); a floor that
    misses its SLO stays at what the late-floor rule gives it."""
    if window is None:
        return info.accuracy[config]
    assert bundle.window_table is not None
    per_window = np.tile(info.accuracy, (bundle.window_count, 1))
    position = {name: s for s, name in enumerate(info.services)}
    for w in range(bundle.window_count):
        for (service, config_id), value in window_accuracies(bundle.window_table, w).items():
            s = position.get(service)
            flat = None if s is None else info.index[s].get(config_id)
            if flat is not None and not info.late_floor[flat]:
                per_window[w, flat] = value
    return per_window[window, config]
