"""MotionCNN (Konev et al., kbrodt/waymo-motion-prediction-2021): the on-vehicle motion model.

A scene becomes a 224 x 224 raster of 25 uint8 channels around one target agent, and a timm
`xception71` regresses 6 trajectories of 80 steps plus 6 mode confidences from it (966 outputs).
Rasterizing runs on the vehicle's data path, so it is a pure numpy/OpenCV function here.

Raster layout, channel-first uint8 (25, S, S), S = `raster_size`:

    0-2    road map RGB: polylines coloured by type (`road_colours`)
    3-13   the target agent's box at history steps 0..10 (255 inside)
    14-24  every other agent's box at history steps 0..10

The frame is the target agent's at the current step (10): it sits at pixel `agent_px` (the
raster centre by default) heading to the right (+u); world +y left of the agent is up (-v).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import timm
import torch

from models.checkpoints import WeightsFile, load_state_dict
from models.motion import MotionCNNConfig
from models.motion_payload import (
    HEADING,
    LENGTH,
    POLYLINE_TYPES,
    VALID,
    WIDTH,
    RoadMap,
    X,
    Y,
)


class MotionCNN(torch.nn.Module):
    """The backbone under `model.` (the original's key layout), uint8 raster in."""

    def __init__(self, config: MotionCNNConfig) -> None:
        super().__init__()
        self.config = config
        self.checkpoint: WeightsFile | None = None
        self.model = timm.create_model(
            config.backbone,
            pretrained=False,
            in_chans=config.channels,
            num_classes=config.num_outputs,
        )

    def forward(self, raster: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 25, S, S) uint8 -> confidence logits (B, modes), trajectories (B, modes, T, 2)."""
        out = self.model(raster.float() / 255.0)
        c = self.config
        return out[:, : c.modes], out[:, c.modes :].view(-1, c.modes, c.future_steps, 2)


def _to_pixels(
    xy: np.ndarray, origin: np.ndarray, heading: float, c: MotionCNNConfig
) -> np.ndarray:
    """World (..., 2) metres -> raster (..., 2) pixels in the target agent's frame."""
    cos, sin = np.cos(heading), np.sin(heading)
    d = xy - origin
    fwd = d[..., 0] * cos + d[..., 1] * sin
    left = -d[..., 0] * sin + d[..., 1] * cos
    u = c.agent_px[0] + fwd * c.pixels_per_metre
    v = c.agent_px[1] - left * c.pixels_per_metre
    return np.stack([u, v], axis=-1)


def _box_corners(tracks: np.ndarray) -> np.ndarray:
    """(N, T, 10) tracks -> (N, T, 4, 2) world corners of each agent's footprint."""
    half_l = tracks[..., LENGTH] / 2
    half_w = tracks[..., WIDTH] / 2
    cos, sin = np.cos(tracks[..., HEADING]), np.sin(tracks[..., HEADING])
    signs = np.array([(1, 1), (1, -1), (-1, -1), (-1, 1)], np.float32)
    along = signs[:, 0] * half_l[..., None]
    across = signs[:, 1] * half_w[..., None]
    x = tracks[..., X, None] + along * cos[..., None] - across * sin[..., None]
    y = tracks[..., Y, None] + along * sin[..., None] + across * cos[..., None]
    return np.stack([x, y], axis=-1)


def rasterize(
    tracks: np.ndarray, road_map: RoadMap, agent: int, config: MotionCNNConfig | None = None
) -> np.ndarray:
    """The (25, S, S) uint8 raster around agent `agent` of (N, 11, 10) tracks (module doc)."""
    c = config or MotionCNNConfig()
    s, h = c.raster_size, c.history_steps
    now = tracks[agent, -1]
    origin = now[[X, Y]].astype(np.float64)
    heading = float(now[HEADING])
    raster = np.zeros((c.channels, s, s), np.uint8)

    road = np.zeros((s, s, 3), np.uint8)
    pixels = np.rint(_to_pixels(road_map.points[:, :2], origin, heading, c)).astype(np.int32)
    for code in range(len(POLYLINE_TYPES)):
        lines = [
            pixels[road_map.starts[i] : road_map.starts[i + 1]]
            for i in np.flatnonzero(road_map.types == code)
        ]
        if lines:
            cv2.polylines(road, lines, isClosed=False, color=c.road_colours[code], thickness=1)
    raster[:3] = road.transpose(2, 0, 1)

    corners = np.rint(_to_pixels(_box_corners(tracks), origin, heading, c)).astype(np.int32)
    valid = tracks[..., VALID] > 0.5
    others = np.arange(len(tracks)) != agent
    for t in range(h):
        if valid[agent, t]:
            cv2.fillPoly(raster[3 + t], [corners[agent, t]], 255)
        boxes = list(corners[others & valid[:, t], t])
        if boxes:
            cv2.fillPoly(raster[3 + h + t], boxes, 255)
    return raster


def predict(model: MotionCNN, raster: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One raster -> trajectories (modes, T, 2) in the agent's frame (m), confidences (modes,)."""
    device = next(model.parameters()).device
    with torch.inference_mode():
        x = torch.from_numpy(np.ascontiguousarray(raster))[None].to(device)
        logits, trajectories = model(x)
        confidences = torch.softmax(logits, dim=-1)
    return trajectories[0].cpu().numpy(), confidences[0].cpu().numpy()


def build_motioncnn(config: MotionCNNConfig, *, checkpoint: str | Path | None = None) -> MotionCNN:
    """Random weights, or a state dict checked against the model (`CheckpointError`)."""
    net = MotionCNN(config)
    if checkpoint is not None:
        net.checkpoint = load_state_dict(net, checkpoint, config.name)
    return net.eval()
