"""The task families the catalog knows and what their services declare.

Detection services are cameras: each declares its frame size. A motion task will declare its
scene limits here the same way (`register_task`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from models.registry import TaskFamily, is_int, register_task


def _camera(entry: Mapping[str, Any]) -> dict[str, Any]:
    width, height = entry.get("width"), entry.get("height")
    if not (is_int(width) and is_int(height) and width > 0 and height > 0):
        raise ValueError("width and height must be positive integers")
    return {"width": width, "height": height}


DETECTION = TaskFamily("detection", ("width", "height"), _camera)
register_task(DETECTION)


def frame_size(declared: Mapping[str, Any]) -> tuple[int, int]:
    """(width, height) of a camera service's frames."""
    return int(declared["width"]), int(declared["height"])
