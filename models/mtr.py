"""Motion Transformer (Shi et al., sshaoshuai/MTR), Waymo configuration, in plain PyTorch: the
cloud-side motion model, and the builder of its agent-centred inputs from raw tracks.

The structure follows the original (PointNet polyline encoders, a 6-layer local-attention
encoder, a 6-layer DAB-style decoder of 64 intention queries with object and map cross-attention,
dense future prediction, per-layer heads, endpoint NMS), about 65.8M parameters. Where the
original needs custom CUDA ops (kNN, local attention) this uses `torch.cdist` + `topk` and index
gathers over the flattened batch (each element's indices offset by its start). Inference only:
BatchNorm runs on running statistics, so layers run densely over padded slots and padded slots
are zeroed afterwards, which equals the original's computing on valid slots alone.

Agent features (last axis of `MTRInputs.obj_trajs`, 29), in the centre agent's frame at step 10:

    0-2 x, y, z   3-5 length, width, height   6-10 one-hot vehicle, pedestrian, cyclist,
    is-centre-agent, is-sdc   11-21 time one-hot of steps 0..10   22 time (s, 0.0..1.0)
    23-24 sin, cos of heading   25-26 vx, vy   27-28 ax, ay (velocity difference / 0.1 s,
    step 0 copies step 1); all zero at invalid steps

Map features (last axis of `MTRInputs.map_polylines`, 9): x, y, z, direction x, y, z (unit
vector from the previous point, zero at a polyline's first point), polyline type code, previous
point x, y (the point itself at a segment's first point).

The intention points (64 per agent type) are k-means centres of training-set endpoints in the
original; `intention_points` generates a deterministic stand-in fan of the same shape.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from models.checkpoints import WeightsFile, load_state_dict
from models.motion import MTRConfig
from models.motion_payload import (
    AGENT_TYPES,
    HEADING,
    STEP_S,
    VALID,
    VX,
    VY,
    RoadMap,
    X,
    Y,
    Z,
)

# --- building blocks -------------------------------------------------------------------------


def sine_embedding(pos: torch.Tensor, dim: int) -> torch.Tensor:
    """(..., 2) positions -> (..., dim): interleaved sin/cos of y then x (DAB-DETR's embedding)."""
    half = dim // 2
    idx = torch.arange(half, dtype=torch.float32, device=pos.device)
    freq = 10000.0 ** (2 * torch.div(idx, 2, rounding_mode="floor") / half)

    def one(v: torch.Tensor) -> torch.Tensor:
        a = v[..., None] * (2 * math.pi) / freq
        return torch.stack((a[..., 0::2].sin(), a[..., 1::2].cos()), dim=-1).flatten(-2)

    return torch.cat((one(pos[..., 1]), one(pos[..., 0])), dim=-1)


class MLP(nn.Module):
    """Linear(+BatchNorm)+ReLU layers over the last axis; the last layer plain when `head`."""

    def __init__(self, c_in: int, channels: list[int], *, norm: bool = True, head: bool = True):
        super().__init__()
        layers: list[nn.Module] = []
        for i, c in enumerate(channels):
            if head and i == len(channels) - 1:
                layers.append(nn.Linear(c_in, c))
            elif norm:
                layers += [nn.Linear(c_in, c, bias=False), nn.BatchNorm1d(c), nn.ReLU()]
            else:
                layers += [nn.Linear(c_in, c), nn.ReLU()]
            c_in = c
        self.net = nn.Sequential(*layers)
        self.c_out = c_in

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x.reshape(-1, x.shape[-1])).view(*x.shape[:-1], self.c_out)


class PolylineEncoder(nn.Module):
    """PointNet over each polyline's points: point MLP, max-pool, concat, MLP, max-pool, MLP."""

    def __init__(self, c_in: int, hidden: int, layers: int, pre_layers: int, c_out: int):
        super().__init__()
        self.pre = MLP(c_in, [hidden] * pre_layers, head=False)
        self.mid = MLP(2 * hidden, [hidden] * (layers - pre_layers), head=False)
        self.out = MLP(hidden, [hidden, c_out], norm=False)

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(B, L, P, C), (B, L, P) -> (B, L, c_out), zero for polylines without valid points."""
        m = mask[..., None].to(points.dtype)
        x = self.pre(points) * m
        x = torch.cat((x, x.max(dim=2, keepdim=True).values.expand_as(x)), dim=-1)
        x = (self.mid(x) * m).max(dim=2).values
        return self.out(x) * mask.any(dim=-1, keepdim=True).to(x.dtype)


def knn(pos: torch.Tensor, valid: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Each token's k nearest valid tokens of the same batch element (itself included).

    (B, T, 3), (B, T) -> indices (B, T, k) into that element's tokens, and which are real
    neighbours (an element with fewer than k valid tokens pads with invalid ones).
    """
    k = min(k, pos.shape[1])
    dist = torch.cdist(pos, pos).masked_fill(~valid[:, None, :], float("inf"))
    d, idx = dist.topk(k, dim=-1, largest=False)
    return idx, torch.isfinite(d)


def gather_tokens(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B, T, C) tokens at (B, T', K) per-element indices -> (B, T', K, C), one flat gather."""
    b, t, c = x.shape
    offsets = torch.arange(b, device=x.device).view(b, 1, 1) * t
    return x.reshape(b * t, c)[(idx + offsets).reshape(-1)].view(*idx.shape, c)


def _attend(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, allowed: torch.Tensor, heads: int
) -> torch.Tensor:
    """Masked multi-head attention, batch-first: (B, Lq, Dq), (B, Lk, Dq), (B, Lk, Dv) and
    (B, Lq or 1, Lk) bool -> (B, Lq, Dv); a query with nothing allowed gets zeros."""
    b, lq, _ = q.shape
    lk = k.shape[1]
    split = lambda t: t.view(b, t.shape[1], heads, -1).transpose(1, 2)  # noqa: E731
    any_allowed = allowed.any(dim=-1, keepdim=True)
    mask = (allowed | ~any_allowed).expand(b, lq, lk)[:, None]
    out = F.scaled_dot_product_attention(split(q), split(k), split(v), attn_mask=mask)
    return out.transpose(1, 2).reshape(b, lq, -1) * any_allowed.expand(b, lq, 1).to(out.dtype)


class LocalEncoderLayer(nn.Module):
    """Post-norm transformer layer whose self-attention sees each token's kNN neighbours only."""

    def __init__(self, d: int, heads: int, ffn: int):
        super().__init__()
        self.heads = heads
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))
        self.ffn = nn.Sequential(nn.Linear(d, ffn), nn.ReLU(), nn.Linear(ffn, d))
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)

    def forward(
        self, x: torch.Tensor, pos: torch.Tensor, idx: torch.Tensor, real: torch.Tensor
    ) -> torch.Tensor:
        """x, pos embedding (B, T, d); neighbours idx, real (B, T, K) from `knn`."""
        b, t, d = x.shape
        h = self.heads
        q = self.q(x + pos).view(b, t, 1, h, d // h)
        k = gather_tokens(self.k(x + pos), idx).view(b, t, -1, h, d // h)
        v = gather_tokens(self.v(x), idx).view(b, t, -1, h, d // h)
        scores = (q * k).sum(-1) / math.sqrt(d // h)  # (B, T, K, H)
        weights = scores.masked_fill(~real[..., None], float("-inf")).softmax(dim=2)
        attn = (weights[..., None] * v).sum(2).reshape(b, t, d)
        x = self.norm1(x + self.o(attn))
        return self.norm2(x + self.ffn(x))


class DecoderLayer(nn.Module):
    """MTR's conditional (DAB-DETR style) decoder layer: query self-attention, then
    cross-attention whose queries and keys concatenate content with sine positions per head."""

    def __init__(self, d: int, heads: int, ffn: int):
        super().__init__()
        self.heads = heads
        lin = lambda: nn.Linear(d, d)  # noqa: E731
        self.sa_q, self.sa_qpos, self.sa_k, self.sa_kpos, self.sa_v, self.sa_o = (
            lin() for _ in range(6)
        )
        self.ca_q, self.ca_qpos, self.ca_k, self.ca_kpos, self.ca_v, self.ca_qsine, self.ca_o = (
            lin() for _ in range(7)
        )
        self.ffn = nn.Sequential(nn.Linear(d, ffn), nn.ReLU(), nn.Linear(ffn, d))
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)

    def _heads_cat(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        shape = (*a.shape[:-1], self.heads, -1)
        return torch.cat((a.view(shape), b.view(shape)), dim=-1).flatten(-2)

    def forward(
        self,
        query: torch.Tensor,
        query_pos: torch.Tensor,
        query_sine: torch.Tensor,
        memory: torch.Tensor,
        memory_sine: torch.Tensor,
        allowed: torch.Tensor,
        first: bool,
    ) -> torch.Tensor:
        """query, query_pos, query_sine (B, Q, d); memory, memory_sine (B, M, d);
        allowed (B, Q or 1, M) bool -> (B, Q, d)."""
        everyone = query.new_ones(query.shape[0], 1, query.shape[1], dtype=torch.bool)
        sa = _attend(
            self.sa_q(query) + self.sa_qpos(query_pos),
            self.sa_k(query) + self.sa_kpos(query_pos),
            self.sa_v(query),
            everyone,
            self.heads,
        )
        query = self.norm1(query + self.sa_o(sa))
        q, k = self.ca_q(query), self.ca_k(memory)
        if first:
            q = q + self.ca_qpos(query_pos)
            k = k + self.ca_kpos(memory_sine)
        q = self._heads_cat(q, self.ca_qsine(query_sine))
        k = self._heads_cat(k, self.ca_kpos(memory_sine))
        query = self.norm2(query + self.ca_o(_attend(q, k, self.ca_v(memory), allowed, self.heads)))
        return self.norm3(query + self.ffn(query))


def intention_points(queries: int = 64, types: int = len(AGENT_TYPES)) -> torch.Tensor:
    """A deterministic stand-in for MTR's k-means intention points: (types, queries, 2) metres.

    A forward fan of endpoints per agent type: `queries` = rings x angles, reach per type.
    """
    reach = torch.tensor([64.0, 10.0, 32.0])[:types]  # vehicle, pedestrian, cyclist
    rings = int(math.sqrt(queries))
    angles = queries // rings
    r = torch.arange(1, rings + 1, dtype=torch.float32) / rings
    a = torch.linspace(-math.pi / 4, math.pi / 4, angles)
    grid = torch.stack(torch.meshgrid(r, a, indexing="ij"), dim=-1).reshape(-1, 2)
    fan = torch.stack((grid[:, 0] * grid[:, 1].cos(), grid[:, 0] * grid[:, 1].sin()), dim=-1)
    return reach[:, None, None] * fan[None]


def endpoint_nms(
    trajs: torch.Tensor, scores: torch.Tensor, modes: int, distance: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Greedy NMS on trajectory endpoints: (B, Q, T, F), (B, Q) probabilities -> the `modes`
    best-scored proposals whose endpoints are `distance` m apart ((B, modes, T, F), (B, modes));
    when fewer are that far apart, the best-scored covered ones fill in (as the original)."""
    b = trajs.shape[0]
    order = scores.argsort(dim=-1, descending=True)
    scores = scores.gather(1, order)
    rows = torch.arange(b, device=trajs.device)
    trajs = trajs[rows[:, None], order]
    ends = trajs[:, :, -1, :2]
    covers = torch.cdist(ends, ends) < distance
    value = scores.clone()
    chosen = torch.zeros_like(covers[:, 0])
    picked = []
    for _ in range(modes):
        best = value.argmax(dim=-1)
        picked.append(best)
        chosen[rows, best] = True
        value = (value * ~covers[rows, best]).masked_fill(chosen, -1.0)
    idx = torch.stack(picked, dim=1)
    return trajs[rows[:, None], idx], scores.gather(1, idx)


# --- the model ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class MTRInputs:
    """MTR's agent-centred batch: one element per centre agent (C of them)."""

    obj_trajs: torch.Tensor  # (C, N, 11, 29) float32, layout in the module doc
    obj_trajs_mask: torch.Tensor  # (C, N, 11) bool
    obj_trajs_last_pos: torch.Tensor  # (C, N, 3) last valid position
    obj_types: torch.Tensor  # (N,) int64 AGENT_TYPES codes
    map_polylines: torch.Tensor  # (C, 768, 20, 9) float32
    map_polylines_mask: torch.Tensor  # (C, 768, 20) bool
    map_polylines_center: torch.Tensor  # (C, 768, 3)
    track_index_to_predict: torch.Tensor  # (C,) int64 index into N
    centre_pose: torch.Tensor  # (C, 3) world x, y, heading of each centre agent

    def to(self, device: torch.device | str) -> MTRInputs:
        return MTRInputs(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})


class MTR(nn.Module):
    """Encoder + decoder; `forward` returns the NMS-reduced modes in each centre agent's frame."""

    intention_points: torch.Tensor  # (types, queries, 2), a buffer outside the state dict

    def __init__(self, config: MTRConfig):
        super().__init__()
        c = self.config = config
        self.checkpoint: WeightsFile | None = None
        d, dd, dm = c.d_model, c.decoder_d_model, c.decoder_map_d_model
        self.agent_encoder = PolylineEncoder(
            c.agent_features + 1, c.agent_mlp_channels, c.agent_mlp_layers, 1, d
        )
        self.map_encoder = PolylineEncoder(
            c.map_features, c.map_mlp_channels, c.map_mlp_layers, c.map_pre_mlp_layers, d
        )
        self.encoder = nn.ModuleList(
            LocalEncoderLayer(d, c.heads, 4 * d) for _ in range(c.encoder_layers)
        )
        proj = lambda c_in, c_out: nn.Sequential(  # noqa: E731
            nn.Linear(c_in, c_out), nn.ReLU(), nn.Linear(c_out, c_out)
        )
        self.in_proj_centre, self.in_proj_obj, self.in_proj_map = (
            proj(d, dd),
            proj(d, dd),
            proj(d, dm),
        )
        n = c.decoder_layers
        self.obj_layers = nn.ModuleList(DecoderLayer(dd, c.heads, 4 * dd) for _ in range(n))
        self.map_layers = nn.ModuleList(DecoderLayer(dm, c.heads, 4 * dm) for _ in range(n))
        self.map_query_content = nn.ModuleList(nn.Linear(dd, dm) for _ in range(n))
        self.map_query_embed = nn.Linear(dd, dm)
        step_out = c.future_steps * c.step_values
        self.obj_pos_encoding = MLP(2, [dd, dd, dd], norm=False)
        self.dense_future_head = MLP(2 * dd, [dd, dd, step_out])
        self.future_traj_mlp = MLP(4 * c.future_steps, [dd, dd, dd], norm=False)
        self.traj_fusion_mlp = MLP(2 * dd, [dd, dd, dd], norm=False)
        self.intention_query_mlp = MLP(dd, [dd, dd])
        self.query_fusion = nn.ModuleList(MLP(2 * dd + dm, [dd, dd]) for _ in range(n))
        self.reg_heads = nn.ModuleList(MLP(dd, [dd, dd, step_out]) for _ in range(n))
        self.cls_heads = nn.ModuleList(MLP(dd, [dd, dd, 1]) for _ in range(n))
        self.register_buffer("intention_points", intention_points(c.queries), persistent=False)

    def encode(self, x: MTRInputs) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Agent and map tokens after local self-attention: (C, N, d), (C, M, d), token mask."""
        obj_in = torch.cat((x.obj_trajs, x.obj_trajs_mask[..., None].to(x.obj_trajs.dtype)), -1)
        obj = self.agent_encoder(obj_in, x.obj_trajs_mask)
        roads = self.map_encoder(x.map_polylines, x.map_polylines_mask)
        tokens = torch.cat((obj, roads), dim=1)
        valid = torch.cat((x.obj_trajs_mask.any(-1), x.map_polylines_mask.any(-1)), dim=1)
        pos = torch.cat((x.obj_trajs_last_pos, x.map_polylines_center), dim=1)
        idx, real = knn(pos, valid, self.config.neighbours)
        pos_embed = sine_embedding(pos[..., :2], self.config.d_model)
        for layer in self.encoder:
            tokens = layer(tokens, pos_embed, idx, real)
        tokens = tokens * valid[..., None].to(tokens.dtype)
        n = obj.shape[1]
        return tokens[:, :n], tokens[:, n:], valid

    def _dense_future(
        self, obj: torch.Tensor, mask: torch.Tensor, pos: torch.Tensor
    ) -> torch.Tensor:
        """Fuse each agent's feature with its own predicted future (the original's dense head)."""
        c = self.config
        xy = pos[..., :2]
        dense = self.dense_future_head(torch.cat((self.obj_pos_encoding(xy), obj), dim=-1))
        dense = dense.view(*obj.shape[:2], c.future_steps, c.step_values)
        future = torch.cat((dense[..., :2] + xy[:, :, None], dense[..., -2:]), dim=-1)
        fused = self.traj_fusion_mlp(torch.cat((obj, self.future_traj_mlp(future.flatten(-2))), -1))
        return fused * mask[..., None].to(fused.dtype)

    def map_attention_mask(
        self, map_pos: torch.Tensor, map_valid: torch.Tensor, waypoints: torch.Tensor
    ) -> torch.Tensor:
        """(C, Q, M) bool: the polylines nearest the point `map_centre_offset` ahead, plus the
        ones nearest each query's predicted waypoints (C, Q, T, 2)."""
        c = self.config
        b, q, t, _ = waypoints.shape
        m = map_pos.shape[1]
        xy = map_pos[..., :2]
        base = torch.tensor(c.map_centre_offset, device=xy.device, dtype=xy.dtype)
        base_dist = (xy - base).norm(dim=-1).masked_fill(~map_valid, float("inf"))
        allowed = torch.zeros(b, q, m, dtype=torch.bool, device=xy.device)
        d, i = base_dist.topk(min(c.base_map_polylines, m), dim=-1, largest=False)
        allowed.scatter_(
            2, i[:, None].expand(b, q, -1), torch.isfinite(d)[:, None].expand(b, q, -1)
        )
        way = torch.cdist(waypoints.reshape(b, q * t, 2), xy).view(b, q, t, m).amin(dim=2)
        d, i = way.masked_fill(~map_valid[:, None], float("inf")).topk(
            min(c.waypoint_map_polylines, m), dim=-1, largest=False
        )
        return allowed | torch.zeros_like(allowed).scatter_(2, i, torch.isfinite(d))

    def forward(self, x: MTRInputs) -> tuple[torch.Tensor, torch.Tensor]:
        """-> trajectories (C, modes, 80, 7) in each centre agent's frame, scores (C, modes)."""
        c = self.config
        obj, roads, valid = self.encode(x)
        n = obj.shape[1]
        obj_valid, map_valid = valid[:, :n], valid[:, n:]
        rows = torch.arange(obj.shape[0], device=obj.device)
        centre = self.in_proj_centre(obj[rows, x.track_index_to_predict])
        obj = self.in_proj_obj(obj) * obj_valid[..., None].to(obj.dtype)
        roads = self.in_proj_map(roads) * map_valid[..., None].to(roads.dtype)
        obj = self._dense_future(obj, obj_valid, x.obj_trajs_last_pos)

        dd, dm = c.decoder_d_model, c.decoder_map_d_model
        points = self.intention_points[x.obj_types[x.track_index_to_predict]]  # (C, Q, 2)
        query_pos = self.intention_query_mlp(sine_embedding(points, dd))
        map_query_pos = self.map_query_embed(query_pos)
        obj_sine = sine_embedding(x.obj_trajs_last_pos[..., :2], dd)
        map_sine = sine_embedding(x.map_polylines_center[..., :2], dm)
        content = torch.zeros_like(query_pos)
        centre_q = centre[:, None].expand_as(content)
        ends, waypoints = points, points[:, :, None]
        for layer in range(c.decoder_layers):
            first = layer == 0
            obj_q = self.obj_layers[layer](
                content, query_pos, sine_embedding(ends, dd), obj, obj_sine, obj_valid[:, None],
                first,
            )  # fmt: skip
            allowed = self.map_attention_mask(x.map_polylines_center, map_valid, waypoints)
            map_q = self.map_layers[layer](
                self.map_query_content[layer](content), map_query_pos, sine_embedding(ends, dm),
                roads, map_sine, allowed, first,
            )  # fmt: skip
            content = self.query_fusion[layer](torch.cat((centre_q, obj_q, map_q), dim=-1))
            trajs = self.reg_heads[layer](content).view(*content.shape[:2], c.future_steps, -1)
            waypoints, ends = trajs[..., :2], trajs[:, :, -1, :2]
        # Earlier layers' scores only serve training (deep supervision); inference needs the last.
        scores = self.cls_heads[-1](content).squeeze(-1).softmax(dim=-1)
        return endpoint_nms(trajs, scores, c.modes, c.nms_distance_m)


def predict(model: MTR, inputs: MTRInputs) -> tuple[np.ndarray, np.ndarray]:
    """Trajectories (C, modes, 80, 2) in world metres and mode scores (C, modes)."""
    device = next(model.parameters()).device
    with torch.inference_mode():
        trajs, scores = model(inputs.to(device))
        pose = inputs.centre_pose.to(device)
        cos, sin = pose[:, 2].cos()[:, None, None], pose[:, 2].sin()[:, None, None]
        x, y = trajs[..., 0], trajs[..., 1]
        world = torch.stack(
            (
                x * cos - y * sin + pose[:, None, None, 0],
                x * sin + y * cos + pose[:, None, None, 1],
            ),
            dim=-1,
        )
    return world.cpu().numpy(), scores.cpu().numpy()


def build_mtr(config: MTRConfig, *, checkpoint: str | Path | None = None) -> MTR:
    """Random weights, or a state dict checked against the model (`CheckpointError`)."""
    net = MTR(config)
    if checkpoint is not None:
        net.checkpoint = load_state_dict(net, checkpoint, config.name)
    return net.eval()


# --- the cloud-side input builder --------------------------------------------------------------


@dataclass(frozen=True)
class MapSegments:
    """A stored map cut into MTR's fixed-length polylines, once per map (not per scene)."""

    points: np.ndarray  # (S, 20, 7) float32 world x, y, z, direction x, y, z, type code
    mask: np.ndarray  # (S, 20) bool
    centres: np.ndarray  # (S, 3) mean of each segment's valid points


def segment_road_map(road_map: RoadMap, points_per_segment: int = 20) -> MapSegments:
    """Cut every polyline into runs of `points_per_segment` points, with unit directions."""
    chunks: list[np.ndarray] = []
    for i in range(road_map.num_polylines):
        line = road_map.polyline(i).astype(np.float32)
        diff = np.diff(line, axis=0, prepend=line[:1])
        direction = diff / np.clip(np.linalg.norm(diff, axis=-1, keepdims=True), 1e-6, None)
        feat = np.concatenate((line, direction, np.full((len(line), 1), road_map.types[i])), 1)
        chunks += [
            feat[s : s + points_per_segment] for s in range(0, len(feat), points_per_segment)
        ]
    points = np.zeros((len(chunks), points_per_segment, 7), np.float32)
    mask = np.zeros((len(chunks), points_per_segment), bool)
    for j, chunk in enumerate(chunks):
        points[j, : len(chunk)] = chunk
        mask[j, : len(chunk)] = True
    counts = np.maximum(mask.sum(1, keepdims=True), 1)
    centres = (points[..., :3] * mask[..., None]).sum(1) / counts
    return MapSegments(points=points, mask=mask, centres=centres.astype(np.float32))


def _rotate(xy: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate (C, ..., 2) by -angle (C,): world directions into each centre agent's frame."""
    shape = (-1,) + (1,) * (xy.ndim - 2)
    cos, sin = np.cos(angle).reshape(shape), np.sin(angle).reshape(shape)
    x, y = xy[..., 0], xy[..., 1]
    return np.stack((x * cos + y * sin, -x * sin + y * cos), axis=-1)


def build_mtr_inputs(
    tracks: np.ndarray,
    segments: MapSegments,
    centre_agents: np.ndarray,
    agent_types: np.ndarray | None = None,
    sdc: int | None = None,
    config: MTRConfig | None = None,
) -> MTRInputs:
    """MTR's agent-centred inputs for up to 8 centre agents from raw (N, 11, 10) tracks.

    `agent_types` (N,) AGENT_TYPES codes (None: all vehicles; the payload carries no types);
    `sdc` the self-driving car's index, if it is among the agents.
    """
    c = config or MTRConfig()
    centres = np.asarray(centre_agents, np.int64)
    if not 0 < len(centres) <= c.max_centre_agents:
        raise ValueError(f"{len(centres)} centre agents (MTR takes 1..{c.max_centre_agents})")
    n, t = tracks.shape[:2]
    types = np.zeros(n, np.int64) if agent_types is None else np.asarray(agent_types, np.int64)
    now = tracks[centres, -1]
    origin, heading = now[:, [X, Y, Z]], now[:, HEADING]  # (C, 3), (C,)
    valid = np.asarray(tracks[..., VALID] > 0.5)  # (N, T)

    pos = tracks[None, ..., [X, Y, Z]] - origin[:, None, None]
    pos[..., :2] = _rotate(pos[..., :2], heading)
    vel = _rotate(np.broadcast_to(tracks[None, ..., [VX, VY]], (len(centres), n, t, 2)), heading)
    acc = np.diff(vel, axis=2, prepend=vel[:, :, :1]) / STEP_S
    acc[:, :, 0] = acc[:, :, 1]
    rel_heading = tracks[None, ..., HEADING] - heading[:, None, None]
    onehot = np.zeros((len(centres), n, t, 5), np.float32)
    onehot[:, np.arange(n), :, types] = 1.0
    onehot[np.arange(len(centres)), centres, :, 3] = 1.0
    if sdc is not None:
        onehot[:, sdc, :, 4] = 1.0
    time = np.concatenate((np.eye(t, dtype=np.float32), (np.arange(t) * STEP_S)[:, None]), 1)
    feats = np.concatenate(
        (
            pos,
            np.broadcast_to(tracks[None, ..., 3:6], (len(centres), n, t, 3)),
            onehot,
            np.broadcast_to(time, (len(centres), n, t, t + 1)),
            np.sin(rel_heading)[..., None],
            np.cos(rel_heading)[..., None],
            vel,
            acc,
        ),
        axis=-1,
    ).astype(np.float32)
    feats[:, ~valid] = 0.0
    seen = np.asarray(valid.any(axis=1))
    last = np.where(seen, t - 1 - np.argmax(valid[:, ::-1], axis=1), 0)
    last_pos = pos[:, np.arange(n), last] * seen[None, :, None]

    # the 768 segments nearest the point `map_centre_offset` ahead of each centre agent
    ahead = origin[:, :2] + _rotate(np.asarray(c.map_centre_offset)[None], -heading)
    dist = np.linalg.norm(segments.centres[None, :, :2] - ahead[:, None], axis=-1)
    k = min(c.map_polylines, len(segments.mask))
    chosen = np.argsort(dist, axis=1, kind="stable")[:, :k]
    roads = np.zeros((len(centres), c.map_polylines, c.map_points, c.map_features), np.float32)
    road_mask = np.zeros((len(centres), c.map_polylines, c.map_points), bool)
    sel = segments.points[chosen]  # (C, k, P, 7)
    xyz = sel[..., :3] - origin[:, None, None]
    xyz[..., :2] = _rotate(xyz[..., :2], heading)
    prev = np.concatenate((xyz[:, :, :1, :2], xyz[:, :, :-1, :2]), axis=2)
    roads[:, :k] = np.concatenate((xyz, _rotate(sel[..., 3:5], heading), sel[..., 5:], prev), -1)
    road_mask[:, :k] = segments.mask[chosen]
    roads[~road_mask] = 0.0
    counts = np.maximum(road_mask.sum(2, keepdims=True), 1)
    road_centres = (roads[..., :3] * road_mask[..., None]).sum(2) / counts

    valid_c = np.broadcast_to(valid, (len(centres), n, t))
    pose = np.concatenate((origin[:, :2], heading[:, None]), axis=1)
    return MTRInputs(
        obj_trajs=torch.from_numpy(feats),
        obj_trajs_mask=torch.from_numpy(valid_c.copy()),
        obj_trajs_last_pos=torch.from_numpy(last_pos.astype(np.float32)),
        obj_types=torch.from_numpy(types),
        map_polylines=torch.from_numpy(roads),
        map_polylines_mask=torch.from_numpy(road_mask),
        map_polylines_center=torch.from_numpy(road_centres.astype(np.float32)),
        track_index_to_predict=torch.from_numpy(centres),
        centre_pose=torch.from_numpy(pose.astype(np.float32)),
    )
