"""Replay policies: each is a callable from an observation (what a car knows at the start of a
period) to a decision (one configuration and one rate per service), and sees nothing else.

`turbo` is the bundle's allocation through its public API (`Bundle.allocate`); `b0`, `b1`
and `b2` are the baselines exactly as `curves.simulate` defines them (its admitted
configurations, RTT rule, split and step choice); any other allocator is a Python callable
named `MODULE:FUNCTION` that answers a request (docs/replay-format.md) with a configuration
per service. An answer that is not one (over the budget, naming a configuration that is not a
step of the service at that RTT, raising) is recorded and the period falls back to the
on-vehicle configurations, as a vehicle would.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from curves.bundle import Bundle
from curves.errors import CurvesInputError
from curves.simulate import (
    RttUse,
    Service,
    baseline_policies,
    policy_curves,
    rtt_use,
    shared_steps,
)
from curves.utility import ServiceCurve

BUILT_IN = ("turbo", "b0", "b1", "b2")
"""The policies replay knows by name, in the order they are replayed by default."""


@dataclass(frozen=True)
class Observation:
    """What a policy sees at the start of a period: the estimate times the headroom, the RTT
    measured now, and the accuracy window in force (None without windows)."""

    period: int
    time_s: float
    bandwidth_mbps: float
    rtt_ms: float
    window: int | None = None


@dataclass(frozen=True)
class Decision:
    """One configuration and one allocated rate (bits/s) per service, in the bundle's service
    order; `fallback` says why the on-vehicle configurations were used instead of an answer,
    `note` carries a caveat (e.g. the grid RTT used)."""

    configs: tuple[str, ...]
    rates_bps: tuple[float, ...]
    fallback: str | None = None
    note: str | None = None


Policy = Callable[[Observation], Decision]


@dataclass(frozen=True)
class Baselines:
    """How `b1`, `b2` are set up, as `turbo-curves simulate` takes it: their cloud
    configuration per service and the split."""

    b1_config: str | Mapping[str, str] = "ed4-image-raw"
    b2_config: str | Mapping[str, str] = "ed4-input-jpeg90"
    split: str = "equal"


def floors(bundle: Bundle) -> tuple[str, ...]:
    """Each service's on-vehicle floor (step 0 of its curve: the same at every RTT)."""
    return tuple(curve.steps[0].config for curve in bundle.curves(bundle.rtt_grid_ms[0]))


def _on_vehicle(bundle: Bundle) -> Callable[[str | None, str | None], Decision]:
    configs = floors(bundle)
    zero = (0.0,) * len(configs)
    return lambda fallback, note: Decision(configs, zero, fallback, note)


def turbo(bundle: Bundle) -> Policy:
    """The bundle's allocation for the observation (`Bundle.allocate`, its default solver);
    each service's rate is the critical bandwidth of its step (0 on the vehicle)."""

    def decide(o: Observation) -> Decision:
        allocation = bundle.allocate(o.bandwidth_mbps, o.rtt_ms, window=o.window)
        return Decision(
            tuple(c.config for c in allocation.services),
            tuple(c.bandwidth_bps for c in allocation.services),
            allocation.fallback,
            allocation.note,
        )

    return decide


def b0(bundle: Bundle) -> Policy:
    """Every service on its on-vehicle floor, always (the paper's B0)."""
    on_vehicle = _on_vehicle(bundle)
    return lambda o: on_vehicle(None, None)


def shared(bundle: Bundle, services: Sequence[Service], name: str, setup: Baselines) -> Policy:
    """`b1` or `b2` as `curves.simulate` defines it: its admitted configurations' curves at the
    grid RTT at or above the RTT (on-vehicle above the grid), the estimate split by
    `setup.split`, and each service the best step its share buys (b_c <= share). A service's
    rate is its share."""
    policy = {"b1": 1, "b2": 2}[name]
    rule = baseline_policies(setup.b1_config, setup.b2_config)[policy]
    on_vehicle = _on_vehicle(bundle)
    cache: dict[float, list[ServiceCurve]] = {}
    uses: dict[float, RttUse] = {}  # an RTT trace has few values; a constant RTT one

    def decide(o: Observation) -> Decision:
        if o.rtt_ms not in uses:
            uses[o.rtt_ms] = rtt_use(o.rtt_ms / 1e3, bundle.rtt_grid_ms)
        use = uses[o.rtt_ms]
        if use.on_vehicle:
            return on_vehicle(use.fallback, None)
        if use.curves_rtt_ms not in cache:
            cache[use.curves_rtt_ms] = policy_curves(services, rule, use.curves_rtt_ms)
        steps = shared_steps(cache[use.curves_rtt_ms], o.bandwidth_mbps * 1e6, setup.split)
        return Decision(
            tuple(step.config for step, _ in steps),
            tuple(share for _, share in steps),
            None,
            use.note,
        )

    return decide


Allocator = Callable[[dict[str, Any]], object]


def load_allocator(spec: str) -> Allocator:
    """The callable `MODULE:FUNCTION` names: MODULE an importable module or a path to a .py
    file. CurvesInputError when it cannot be loaded or is not callable."""
    module_name, sep, function = spec.rpartition(":")
    if not sep or not module_name or not function:
        raise CurvesInputError(f"--allocator {spec!r} is not MODULE:FUNCTION")
    try:
        if module_name.endswith(".py"):
            path = Path(module_name)
            spec_ = importlib.util.spec_from_file_location(f"_turbo_allocator_{path.stem}", path)
            if spec_ is None or spec_.loader is None or not path.is_file():
                raise ImportError(f"no module file {path}")
            module = importlib.util.module_from_spec(spec_)
            sys.modules[spec_.name] = module
            spec_.loader.exec_module(module)
        else:
            module = importlib.import_module(module_name)
        found = getattr(module, function)
    except Exception as exc:  # the user's module: whatever loading it raises is bad input
        raise CurvesInputError(
            f"--allocator {spec!r} cannot be loaded ({type(exc).__name__}: {exc})"
        ) from None
    if not callable(found):
        raise CurvesInputError(f"--allocator {spec!r} is not callable")
    return found


STEP_KEYS = ("config", "bandwidth_mbps", "utility", "accuracy")


def staircases(curves: Sequence[ServiceCurve]) -> list[tuple[str, list[tuple[Any, ...]]]]:
    """The services' steps as the allocator request gives them (`request`): `turbo-curves
    show --json`'s shape, with each step's accuracy."""
    return [
        (c.service, [(s.config, s.bandwidth_mbps, s.utility, s.accuracy) for s in c.steps])
        for c in curves
    ]


def request_services(
    steps: Sequence[tuple[str, Sequence[tuple[Any, ...]]]],
) -> list[dict[str, Any]]:
    """New objects each time, from `staircases`: an allocator may change its request."""
    return [
        {"service": name, "steps": [dict(zip(STEP_KEYS, t, strict=True)) for t in rows]}
        for name, rows in steps
    ]


def allocator(bundle: Bundle, spec: str, function: Allocator) -> Policy:
    """Any allocator: called with the request (docs/replay-format.md) and checked. Its answer
    is a mapping service -> configuration naming a step of each service at that RTT, within
    the budget (the sum of b_c <= the budget, exactly, as every allocator's rule:
    `curves.allocate`); each service's rate is its step's b_c."""
    on_vehicle = _on_vehicle(bundle)
    floor_curves = bundle.curves(bundle.rtt_grid_ms[0])
    floor_only = [
        ServiceCurve(c.service, c.rtt_s, c.steps[:1]) for c in floor_curves
    ]  # above the grid

    cache: dict[tuple[int, int | None], Any] = {}  # staircases per (grid RTT, window)

    def decide(o: Observation) -> Decision:
        at = bundle.grid_index(o.rtt_ms)
        above = at >= len(bundle.rtt_grid_ms)
        if above:
            curves: Sequence[ServiceCurve] = floor_only
        elif o.window is not None:
            curves = bundle.window_curves(o.window, o.rtt_ms)
        else:
            curves = bundle.curves(o.rtt_ms)
        if (at, o.window) not in cache:
            cache[at, o.window] = staircases(curves)
        request = {
            "bundle_id": bundle.bundle_id,
            "period": o.period,
            "time_s": o.time_s,
            "bandwidth_mbps": o.bandwidth_mbps,
            "rtt_ms": o.rtt_ms,
            "grid_rtt_ms": None if above else bundle.rtt_grid_ms[at],
            "window": o.window,
            "services": request_services(cache[at, o.window]),
        }
        try:  # the allocator's code, and its answer's own methods: a failure is recorded
            answer = function(request)
            problem, rates = _check_answer(answer, curves, o.bandwidth_mbps * 1e6)
            if problem is None:
                assert isinstance(answer, Mapping)
                configs = tuple(str(answer[c.service]) for c in curves)
                return Decision(configs, rates)
        except Exception as exc:
            problem = f"raised {type(exc).__name__}: {exc}"
        return on_vehicle(f"{spec} {problem}", None)

    return decide


def _check_answer(
    answer: object, curves: Sequence[ServiceCurve], budget_bps: float
) -> tuple[str | None, tuple[float, ...]]:
    """(what is wrong with an allocator's answer or None, each service's b_c)."""
    if not isinstance(answer, Mapping):
        return f"answered a {type(answer).__name__}, not service -> configuration", ()
    names = [c.service for c in curves]
    unknown = [str(k) for k in answer if k not in names]
    if unknown:
        return f"named unknown services {', '.join(sorted(unknown))}", ()
    rates = []
    for curve in curves:
        if curve.service not in answer:
            return f"gave no configuration for {curve.service}", ()
        config = answer[curve.service]
        step = next((s for s in curve.steps if s.config == config), None)
        if step is None:
            return (
                f"named {config!r} for {curve.service}, not one of its steps at this RTT",
                (),
            )
        rates.append(step.bandwidth_bps)
    if sum(rates) > budget_bps:  # whole bits/s: the sum is exact
        return (
            f"asked for {sum(rates) / 1e6:.6g} Mbps, over the {budget_bps / 1e6:.6g} Mbps budget",
            (),
        )
    return None, tuple(rates)


def make_policy(name: str, bundle: Bundle, services: Sequence[Service], setup: Baselines) -> Policy:
    """The policy `name` names: a built-in (BUILT_IN) or `MODULE:FUNCTION`."""
    if name == "turbo":
        return turbo(bundle)
    if name == "b0":
        return b0(bundle)
    if name in ("b1", "b2"):
        return shared(bundle, services, name, setup)
    if ":" in name:
        return allocator(bundle, name, load_allocator(name))
    raise CurvesInputError(
        f"unknown policy {name!r}: use {', '.join(BUILT_IN)} or --allocator MODULE:FUNCTION"
    )
