"""The task families the catalog knows and what their services declare.

Detection services are cameras: each declares its frame size, and sends images or model inputs
as raw, PNG or JPEG. Motion services declare their scene limits (most agents in a scene, most
centre agents to predict) and send agent tracks raw, as float16 or zstd-compressed.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from models.motion_payload import MAX_AGENTS, MAX_CENTRE_AGENTS
from models.registry import TaskFamily, is_int, register_task


def _camera(entry: Mapping[str, Any]) -> dict[str, Any]:
    width, height = entry.get("width"), entry.get("height")
    if not (is_int(width) and is_int(height) and width > 0 and height > 0):
        raise ValueError("width and height must be positive integers")
    return {"width": width, "height": height}


def _scene_limits(entry: Mapping[str, Any]) -> dict[str, Any]:
    agents = entry.get("max_agents", MAX_AGENTS)
    centres = entry.get("centre_agents", MAX_CENTRE_AGENTS)
    if not (is_int(agents) and 1 <= agents <= MAX_AGENTS):
        raise ValueError(f"max_agents must be an integer in 1..{MAX_AGENTS}")
    if not (is_int(centres) and 1 <= centres <= MAX_CENTRE_AGENTS):
        raise ValueError(f"centre_agents must be an integer in 1..{MAX_CENTRE_AGENTS}")
    return {"max_agents": agents, "centre_agents": centres}


DETECTION = TaskFamily(
    "detection", ("width", "height"), _camera, ("image", "input"), ("raw", "png", "jpeg")
)
MOTION = TaskFamily(
    "motion",
    ("max_agents", "centre_agents"),
    _scene_limits,
    ("tracks",),
    ("raw", "float16", "zstd"),
)
register_task(DETECTION)
register_task(MOTION)


def frame_size(declared: Mapping[str, Any]) -> tuple[int, int]:
    """(width, height) of a camera service's frames."""
    return int(declared["width"]), int(declared["height"])


def scene_limits(declared: Mapping[str, Any]) -> tuple[int, int]:
    """(most agents, most centre agents) of a motion service's scenes."""
    return int(declared["max_agents"]), int(declared["centre_agents"])
