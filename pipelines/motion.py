"""The motion task family's steps (paper section 4.2.2).

On the vehicle (`motioncnn-vehicle`): rasterize the scene around each centre agent, then
MotionCNN on the batch of rasters. In the cloud (`mtr-tracks-{codec}`): the vehicle serializes
its agents (the N x 11 x 10 float32 tracks, raw, float16 or zstd, with their types and which
agents to predict: models.motion_payload), which is the payload; the cloud deserializes them,
builds MTR's agent-centred inputs for the centre agents from them and the road map it stored
beforehand, and runs MTR (NMS included). What travels back is the
result: the centre agents' 6 trajectories of 80 x 2 float32 world positions (8 agents: 245.76
kbit), recorded per scene as the pipeline's `result`; on the vehicle nothing travels.

The frame a motion pipeline starts from is a `MotionFrame`: what the vehicle knows (tracks,
road map, agent types, which agents to predict) and the map as the cloud stored it
(`segments`, cut once per map before anything is timed, as MTR takes it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from models.catalog import Catalog, Configuration, ModelRef, Service
from models.checkpoints import CheckpointError, WeightsFile
from models.motion_payload import Agents, RoadMap, deserialize_tracks, serialize_tracks
from models.registry import create_model, get_model_config
from pipelines.core import Op, Options, Payload, Pipeline, StageSpec, Step, register_task

FAMILY = "motion"
#: Catalog codec format -> track encoding (`models.motion_payload.ENCODINGS`).
ENCODING = {"raw": "float32", "float16": "float16", "zstd": "zstd"}


@dataclass(frozen=True, eq=False)
class MotionFrame:
    """One scene as the motion steps take it; `segments` is the cloud's stored map
    (`models.mtr.MapSegments`)."""

    tracks: np.ndarray  # (N, 11, 10) float32
    road_map: RoadMap
    agent_types: np.ndarray  # (N,) AGENT_TYPES codes
    centre_agents: np.ndarray  # (C,) int64
    segments: Any

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.tracks.shape)

    @property
    def nbytes(self) -> int:
        return int(self.tracks.nbytes)


def motion_frame(
    tracks: np.ndarray, road_map: RoadMap, agent_types: np.ndarray, centre_agents: np.ndarray
) -> MotionFrame:
    """A scene with its map cut into MTR's polylines (the cloud's one-off preparation)."""
    from models.mtr import segment_road_map

    return MotionFrame(tracks, road_map, agent_types, centre_agents, segment_road_map(road_map))


@dataclass(frozen=True, eq=False)
class Sent:
    """The bytes the vehicle sends for one scene; `frame` names the scene, so the cloud finds
    the map it stored beforehand (not sent)."""

    data: bytes
    frame: MotionFrame

    @property
    def nbytes(self) -> int:
        return len(self.data)


@dataclass(frozen=True, eq=False)
class Prediction:
    """MTR's answer for one scene: world trajectories (C, 6, 80, 2) float32 and mode scores
    (C, 6). What travels back is counted as the trajectories (`nbytes`), as the paper does."""

    trajectories: np.ndarray
    scores: np.ndarray

    @property
    def nbytes(self) -> int:
        return int(self.trajectories.nbytes)


@dataclass(frozen=True, eq=False)
class Received:
    """The agents decoded in the cloud, with the scene whose stored map they go with."""

    agents: Agents
    frame: MotionFrame


def _spec(op: str, key: str, source: str | None, **params: Any) -> StageSpec:
    return StageSpec(
        id=f"{op}/{key}" + (f"@{source}" if source is not None else ""),
        op=op,
        source=source,
        params=tuple(sorted(params.items())),
    )


def _pure(fn: Callable[[Any], Any]) -> Callable[[str], Op]:
    return lambda _device: Op(fn)


def _weights(model: ModelRef, options: Options) -> WeightsFile | None:
    info = options.weights.get(model.key)
    return info if isinstance(info, WeightsFile) else None


def _model(model: ModelRef, info: WeightsFile | None, device: str) -> Any:
    """Build the model on `device`, loading (and re-checking) the weights read for it."""
    net = create_model(
        model.architecture, checkpoint=info.path if info is not None else None, **model.overrides
    )
    if info is not None and (net.checkpoint is None or net.checkpoint.sha256 != info.sha256):
        raise CheckpointError(f"checkpoint {info.path} changed while the run went on")
    return net.to(torch.device(device))


def _record(model: ModelRef, info: WeightsFile | None) -> tuple[str, dict[str, Any]] | None:
    return None if info is None else (model.key, {"path": info.path, "sha256": info.sha256})


def _motioncnn(model: ModelRef, info: WeightsFile | None) -> Callable[[str], Op]:
    """MotionCNN on the device: the uint8 rasters are copied there, the trajectories (C, 6,
    80, 2) and confidences back (which also waits for the device)."""

    def make(device: str) -> Op:
        net = _model(model, info, device)

        target = torch.device(device)

        def run(rasters: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            with torch.inference_mode():
                logits, trajectories = net(torch.from_numpy(rasters).to(target))
                confidences = torch.softmax(logits, dim=-1)
            return trajectories.cpu().numpy(), confidences.cpu().numpy()

        return Op(run, _record(model, info))

    return make


def _mtr(model: ModelRef, info: WeightsFile | None) -> Callable[[str], Op]:
    """MTR on the device: inputs copied there, NMS-reduced world trajectories back."""

    def make(device: str) -> Op:
        from models.mtr import predict

        net = _model(model, info, device)

        def run(inputs: Any) -> Prediction:
            return Prediction(*predict(net, inputs))

        return Op(run, _record(model, info))

    return make


def _rasterize(config: Any) -> Callable[[str], Op]:
    """The centre agents' rasters, (C, 25, S, S) uint8: MotionCNN's batch."""

    def make(_device: str) -> Op:
        from models.motioncnn import rasterize

        def run(frame: MotionFrame) -> np.ndarray:
            agents = frame.centre_agents
            return np.stack(
                [rasterize(frame.tracks, frame.road_map, int(a), config) for a in agents]
            )

        return Op(run)

    return make


def _mtr_inputs(config: Any) -> Callable[[str], Op]:
    """MTR's agent-centred inputs from the received tracks and the stored map (no SDC flag:
    the payload does not say which agent is the car)."""

    def make(_device: str) -> Op:
        from models.mtr import build_mtr_inputs

        def run(x: Received) -> Any:
            a = x.agents  # what was sent; only the map is the cloud's own
            return build_mtr_inputs(
                a.tracks, x.frame.segments, a.centre_agents, a.agent_types, None, config
            )

        return Op(run)

    return make


def _restore(out: Any, _shape: tuple[int, ...]) -> Any:
    """Motion results are already per scene: nothing to map back."""
    return out


def _result(model: ModelRef, source: str, centres: int, steps: int) -> Payload:
    """What travels back from the cloud: the output of every step."""
    spec = _spec("result", model.key, source, architecture=model.architecture, centres=centres)
    return Payload(spec, steps)


def motion_pipeline(
    catalog: Catalog, service: Service, config: Configuration, source: str, options: Options
) -> Pipeline:
    """The motion data path of `config` (see the module docstring)."""
    model = catalog.models[config.model]
    cfg = get_model_config(model.architecture, **model.overrides)
    info = _weights(model, options)
    weights = info.sha256 if info is not None else "random"
    infer = _spec("infer", model.key, None, architecture=model.architecture, weights=weights)
    centres = int(service.declared["centre_agents"])
    if config.side == "vehicle":
        raster = _spec("rasterize", model.key, source, raster_size=cfg.raster_size)
        on_vehicle = (
            Step(raster, "vehicle", _rasterize(cfg)),
            Step(infer, "vehicle", _motioncnn(model, info), accelerated=True),
        )
        return Pipeline(on_vehicle, None, _restore)
    codec = catalog.codecs[str(config.codec)]
    encoding = ENCODING[codec.format]
    tracks = dict(codec=codec.key, encoding=encoding)
    steps = (
        Step(
            _spec("serialize", codec.key, source, **tracks),
            "vehicle",
            _pure(
                lambda f: Sent(
                    serialize_tracks(f.tracks, f.agent_types, f.centre_agents, encoding), f
                )
            ),
        ),
        Step(
            _spec("deserialize", codec.key, source, **tracks),
            "cloud",
            _pure(lambda s: Received(deserialize_tracks(s.data, encoding), s.frame)),
        ),
        Step(
            _spec("mtr_inputs", model.key, source, architecture=model.architecture),
            "cloud",
            _mtr_inputs(cfg),
        ),
        Step(infer, "cloud", _mtr(model, info), accelerated=True),
    )
    payload = Payload(_spec("payload", f"{codec.key}/tracks", source, **tracks), 1)
    return Pipeline(steps, payload, _restore, _result(model, source, centres, len(steps)))


register_task(FAMILY, motion_pipeline)
