"""Allocators for `turbo-curves replay --allocator replay_allocators:NAME` in the tests: one
that answers well, one that records its requests, and one of each wrong answer."""

from __future__ import annotations

from typing import Any

REQUESTS: list[dict[str, Any]] = []


def equal_share(request: dict[str, Any]) -> dict[str, str]:
    """Each service the best step an equal share of the budget buys (ties: the first)."""
    share = request["bandwidth_mbps"] / len(request["services"])
    return {
        s["service"]: [step for step in s["steps"] if step["bandwidth_mbps"] <= share][-1]["config"]
        for s in request["services"]
    }


def recorder(request: dict[str, Any]) -> dict[str, str]:
    """Keeps the request; answers the floors."""
    REQUESTS.append(request)
    return {s["service"]: s["steps"][0]["config"] for s in request["services"]}


def greedy_top(request: dict[str, Any]) -> dict[str, str]:
    """Every service's top step, whatever the budget: over it when the link is short."""
    return {s["service"]: s["steps"][-1]["config"] for s in request["services"]}


def unknown_config(request: dict[str, Any]) -> dict[str, str]:
    return {s["service"]: "no-such-config" for s in request["services"]}


def missing_service(request: dict[str, Any]) -> dict[str, str]:
    return {s["service"]: s["steps"][0]["config"] for s in request["services"][1:]}


def not_a_mapping(request: dict[str, Any]) -> list[str]:
    return [s["steps"][0]["config"] for s in request["services"]]


def raises(request: dict[str, Any]) -> dict[str, str]:
    raise RuntimeError("the allocator broke")


NOT_CALLABLE = 3
