"""The motion model family: MotionCNN (on the vehicle) and Motion Transformer (in the cloud),
registered by name as data.

This module is light (no torch, timm or cv2): the variants' configs are here, and the builders
import `models.motioncnn` / `models.mtr` (torch, timm) when a model is first built. A catalog's
`[models.X]` entry for a motion model holds only its architecture.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from models.motion_payload import FUTURE_STEPS, HISTORY_STEPS, MAX_CENTRE_AGENTS
from models.registry import ModelFamily, register_family, register_model

FAMILY = "motion"


@dataclass(frozen=True)
class MotionCNNConfig:
    """A MotionCNN variant: backbone, raster geometry and output shape."""

    name: str = "motioncnn-xception71"
    family: str = FAMILY
    backbone: str = "xception71"
    raster_size: int = 224
    #: ~171 m across at 224 px (the reference notes' 1.31 px/m).
    pixels_per_metre: float = 1.31
    agent_px: tuple[int, int] = (112, 112)
    history_steps: int = HISTORY_STEPS
    modes: int = 6
    future_steps: int = FUTURE_STEPS
    #: RGB per POLYLINE_TYPES code: lanes, road edges, road lines, crosswalks.
    road_colours: tuple[tuple[int, int, int], ...] = (
        (255, 255, 255),
        (255, 0, 0),
        (0, 255, 0),
        (0, 0, 255),
    )

    @property
    def channels(self) -> int:
        return 3 + 2 * self.history_steps

    @property
    def num_outputs(self) -> int:
        return self.modes * self.future_steps * 2 + self.modes


@dataclass(frozen=True)
class MTRConfig:
    """MTR's Waymo configuration (`mtr+100_percent_data.yaml`) as data."""

    name: str = "mtr-waymo"
    family: str = FAMILY
    history_steps: int = HISTORY_STEPS
    future_steps: int = FUTURE_STEPS
    agent_features: int = 29
    map_polylines: int = 768
    map_points: int = 20
    map_features: int = 9
    max_centre_agents: int = MAX_CENTRE_AGENTS
    # encoder
    d_model: int = 256
    encoder_layers: int = 6
    heads: int = 8
    neighbours: int = 16
    agent_mlp_channels: int = 256
    agent_mlp_layers: int = 3
    map_mlp_channels: int = 64
    map_mlp_layers: int = 5
    map_pre_mlp_layers: int = 3
    # decoder
    decoder_d_model: int = 512
    decoder_map_d_model: int = 256
    decoder_layers: int = 6
    queries: int = 64
    base_map_polylines: int = 256
    waypoint_map_polylines: int = 128
    map_centre_offset: tuple[float, float] = (30.0, 0.0)
    modes: int = 6
    nms_distance_m: float = 2.5
    #: the trajectory head's values per step: x, y, log-std x, y, correlation, vx, vy
    step_values: int = 7


def _build_motioncnn(config: MotionCNNConfig, *, checkpoint: str | Path | None = None) -> Any:
    from models.motioncnn import build_motioncnn  # torch and timm load here

    return build_motioncnn(config, checkpoint=checkpoint)


def _build_mtr(config: MTRConfig, *, checkpoint: str | Path | None = None) -> Any:
    from models.mtr import build_mtr  # torch loads here

    return build_mtr(config, checkpoint=checkpoint)


def _check_weights(config: MotionCNNConfig | MTRConfig, path: str) -> Any:
    """Build the model with the weights (checked key by key): what a profile records."""
    if isinstance(config, MotionCNNConfig):
        return _build_motioncnn(config, checkpoint=path).checkpoint
    return _build_mtr(config, checkpoint=path).checkpoint


register_family(ModelFamily(FAMILY, (), lambda _: {}, _check_weights))
register_model(MotionCNNConfig(), _build_motioncnn)
register_model(MTRConfig(), _build_mtr)
