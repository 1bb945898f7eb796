"""Multi-modal perception backbone: BEV CNN + object-set encoder, cross-attention fusion.

The two modalities stand in for TransFuser++'s camera and LiDAR branches (paper §3.1): the
``obs/bev`` raster goes through ResNet-style stages, the ``obs/objects`` list through a
set encoder (per-object MLP and self-attention), and the two exchange information by
cross-attention at two scales (16×16 and 8×8 for a 64×64 raster). The result is the BEV
feature map ``[D, 8, 8]`` plus the higher-resolution maps the auxiliary heads upsample from.

Inputs are normalised inside the module with fixed, documented scales
(:data:`OBJECT_SCALES`, :data:`EGO_SCALES`): SI units in, order-one numbers out.

Example:
    >>> import torch
    >>> from dell_rl.modules import ModelConfig, PerceptionBackbone
    >>> net = PerceptionBackbone(ModelConfig.from_size("tiny"))
    >>> out = net(torch.rand(2, 7, 64, 64), torch.zeros(2, 16, 10))
    >>> out.bev_map.shape, out.stage_maps[0].shape
    (torch.Size([2, 32, 8, 8]), torch.Size([2, 16, 32, 32]))
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from dell_rl.data import keys
from dell_rl.modules.config import ModelConfig
from dell_rl.world.agents import DEFAULT_IDM

__all__ = [
    "EGO_SCALES",
    "OBJECT_SCALES",
    "BackboneOutput",
    "PerceptionBackbone",
    "normalize_ego",
    "EGO_KINEMATIC_FEATURES",
    "ego_kinematics",
    "normalize_objects",
]

#: divisor of each ``obs/objects`` feature (:data:`keys.OBJECT_FEATURES` order): positions by
#: 50 m, velocities by 30 m/s, sizes by 5 m; flags and cos/sin as they are
OBJECT_SCALES: dict[str, float] = {
    "present": 1.0,
    "x": 50.0,
    "y": 50.0,
    "cos_yaw": 1.0,
    "sin_yaw": 1.0,
    "vx": 30.0,
    "vy": 30.0,
    "length": 5.0,
    "width": 5.0,
    "static": 1.0,
}

#: divisor of each ``obs/ego`` feature (:data:`keys.EGO_FEATURES` order): speeds by 30 m/s,
#: target point by 50 m, distances (clipped to 100 m upstream) by 100 m, the gaps by lane by
#: 50 m (a lane change is decided on gaps of 0-60 m), the route's centreline by its 20 m reach,
#: flags as they are
EGO_SCALES: dict[str, float] = {
    "speed": 30.0,
    "target_x": 50.0,
    "target_y": 50.0,
    "speed_limit": 30.0,
    "next_speed_limit": 30.0,
    "dist_next_speed_limit": 100.0,
    "stop_dist": 100.0,
    "stop_sign": 1.0,
    "light_red": 1.0,
    "light_yellow": 1.0,
    "light_green": 1.0,
    "must_yield": 1.0,
    "yield_dist": 100.0,
    "yield_eta": keys.YIELD_ETA_CLIP,
    "yield_clear": keys.YIELD_ETA_CLIP,
    "yield_next_eta": keys.YIELD_ETA_CLIP,
    "lead_gap": 50.0,
    "lead_speed": 30.0,
    **{f"{side}_{name}": scale for side in ("left", "right")
       for name, scale in (("lane", 1.0), ("lead_gap", 50.0), ("lead_speed", 30.0),
                           ("rear_gap", 50.0), ("rear_speed", 30.0))},
    **dict.fromkeys(keys.ROUTE_FEATURES, float(keys.ROUTE_ARCS[-1])),
}


def _scale_tensor(names: tuple[str, ...], scales: dict[str, float], like: torch.Tensor):
    missing = [n for n in names if n not in scales]
    if missing:
        raise KeyError(f"no normalisation scale for feature(s) {missing}; add them to the table")
    return torch.tensor([scales[n] for n in names], dtype=like.dtype, device=like.device)


def normalize_objects(objects: torch.Tensor) -> torch.Tensor:
    """``obs/objects`` ``[..., N, F]`` divided by :data:`OBJECT_SCALES`."""
    if objects.shape[-1] != len(keys.OBJECT_FEATURES):
        raise ValueError(
            f"obs/objects has {objects.shape[-1]} features per row, the contract has "
            f"{len(keys.OBJECT_FEATURES)} ({', '.join(keys.OBJECT_FEATURES)})"
        )
    return objects / _scale_tensor(keys.OBJECT_FEATURES, OBJECT_SCALES, objects)


def normalize_ego(ego: torch.Tensor) -> torch.Tensor:
    """``obs/ego`` ``[..., E]`` divided by :data:`EGO_SCALES`."""
    if ego.shape[-1] != len(keys.EGO_FEATURES):
        raise ValueError(
            f"obs/ego has {ego.shape[-1]} features, the contract has {len(keys.EGO_FEATURES)} "
            f"({', '.join(keys.EGO_FEATURES)})"
        )
    return ego / _scale_tensor(keys.EGO_FEATURES, EGO_SCALES, ego)


#: the derived ego features of ``model.ego_kinematics`` (:func:`ego_kinematics`), in order
EGO_KINEMATIC_FEATURES: tuple[str, ...] = (
    "stop_near",  # exp(-stop_dist / NEAR_RANGE_M): resolves the last metres before a line
    "lead_near",  # exp(-lead_gap / NEAR_RANGE_M)
    "stop_decel",  # speed² / (2 · stop_dist): the deceleration that stops at the line, / max brake
    "lead_decel",  # closing speed² / (2 · lead_gap): the deceleration that matches the leader
    "yield_near",  # exp(-yield_dist / NEAR_RANGE_M)
    "yield_decel",  # speed² / (2 · yield_dist): the deceleration that stops at the give-way line
    "left_rear_brake",  # the IDM braking of the follower in that lane were the ego its leader
    "right_rear_brake",  # now, a_max · (s* / gap)², / max brake (0: no lane, nobody)
)
#: length scale (m) of the near-range encoding of a distance
NEAR_RANGE_M = 10.0
_NOBODY_M = 99.0  # a lead gap at the contract's clip (100 m) means nobody ahead
_IDX = {name: i for i, name in enumerate(keys.EGO_FEATURES)}


def ego_kinematics(ego: torch.Tensor) -> torch.Tensor:
    """:data:`EGO_KINEMATIC_FEATURES` ``[..., 8]`` of ``obs/ego`` ``[..., E]`` (SI units in).

    Divided by 100 m, the distances of ``obs/ego`` put the last 10 m before a stop line or a
    leader within 0.1 of each other, and the deceleration a stop needs, ``v² / 2d``, is a
    product and a quotient a small MLP approximates badly where it matters most (``d → 0``).
    These numbers give it directly: for the stop line, the give-way line and the leader, and
    for the follower in each neighbouring lane the braking a lane change would force on it
    (the Merge rule: a highway vehicle made to brake harder than 3 m/s² was not yielded to).
    The decelerations are divided by the contract's strongest brake and clipped to ``[0, 2]``
    (0 for a gap at the contract's 100 m clip, nobody there, or a side without a lane); the
    followers' braking is the NPCs' own IDM (:func:`follower_brake`).

    Example:
        >>> import torch
        >>> from dell_rl.data import keys
        >>> from dell_rl.modules.backbone import EGO_KINEMATIC_FEATURES, ego_kinematics
        >>> ego = torch.zeros(len(keys.EGO_FEATURES))
        >>> ego[keys.EGO_FEATURES.index("speed")] = 8.0
        >>> ego[keys.EGO_FEATURES.index("stop_dist")] = 8.0  # 8 m/s, 8 m before a line: 4 m/s²
        >>> for name in ("lead_gap", "yield_dist"):
        ...     ego[keys.EGO_FEATURES.index(name)] = 100.0  # nobody ahead, no give-way line
        >>> feats = dict(zip(EGO_KINEMATIC_FEATURES, ego_kinematics(ego).tolist()))
        >>> round(feats["stop_near"], 3), round(feats["stop_decel"], 3), feats["lead_decel"]
        (0.449, 0.5, 0.0)
    """
    speed = ego[..., _IDX["speed"]].clamp(min=0.0)
    brake = -keys.ACCELERATION_RANGE[0]

    def decel(closing: torch.Tensor, gap: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        need = closing.clamp(min=0.0).square() / (2.0 * gap.clamp(min=0.5)) / brake
        return torch.where(present, need, torch.zeros_like(need)).clamp(max=2.0)

    def gap_of(name: str) -> torch.Tensor:
        return ego[..., _IDX[name]].clamp(min=0.0)

    stop, lead, line = gap_of("stop_dist"), gap_of("lead_gap"), gap_of("yield_dist")
    always = torch.ones_like(speed, dtype=torch.bool)
    feats = [
        (-stop / NEAR_RANGE_M).exp(), (-lead / NEAR_RANGE_M).exp(),
        decel(speed, stop, always), decel(speed - ego[..., _IDX["lead_speed"]], lead, lead < _NOBODY_M),
        (-line / NEAR_RANGE_M).exp(), decel(speed, line, line < _NOBODY_M),
    ]
    for side in ("left", "right"):
        rear = gap_of(f"{side}_rear_gap")
        there = (ego[..., _IDX[f"{side}_lane"]] > 0.5) & (rear < _NOBODY_M)
        feats.append(follower_brake(ego[..., _IDX[f"{side}_rear_speed"]], speed, rear, there))
    return torch.stack(feats, dim=-1)


def follower_brake(follower_speed: torch.Tensor, leader_speed: torch.Tensor, gap: torch.Tensor,
                   present: torch.Tensor) -> torch.Tensor:
    """The interaction term of the NPCs' IDM (:data:`~dell_rl.world.agents.DEFAULT_IDM`),
    ``a_max · (s* / gap)²`` with ``s* = s0 + max(0, v·T + v·Δv / 2√(ab))``: how hard a follower
    brakes behind a leader ``gap`` m ahead, divided by the contract's strongest brake, in
    ``[0, 2]`` (0 where ``present`` is false, or the follower stands or comes the other way).
    The world flags ``fail_to_yield`` when a priority vehicle brakes harder than 3 m/s² behind
    the ego, and at highway speeds it is the headway ``v·T``, not the closing speed, that makes
    it brake: at 25 m/s, 20 m behind and no closing speed, 5.4 m/s², where
    ``closing² / 2·gap`` says 0.

    Example:
        >>> import torch
        >>> from dell_rl.modules.backbone import follower_brake
        >>> yes = torch.tensor(True)
        >>> round(float(follower_brake(torch.tensor(25.0), torch.tensor(25.0), torch.tensor(20.0), yes)) * 8, 1)
        5.4
        >>> float(follower_brake(torch.tensor(25.0), torch.tensor(25.0), torch.tensor(20.0), ~yes))
        0.0
    """
    p = DEFAULT_IDM
    v = follower_speed.clamp(min=0.0)
    s_star = p.min_gap + (v * p.headway + v * (v - leader_speed) / (2.0 * (p.a_max * p.b_comf) ** 0.5)).clamp(min=0.0)
    need = (p.a_max * (s_star / gap.clamp(min=0.1)).square()).clamp(max=p.b_max) / -keys.ACCELERATION_RANGE[0]
    drives = present & (follower_speed > 0.0)
    return torch.where(drives, need, torch.zeros_like(need)).clamp(max=2.0)


class _ResBlock(nn.Module):
    """Basic ResNet block (two 3×3 convs, BN, ReLU), optional stride-2 downsampling."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.act = nn.ReLU(inplace=True)
        self.skip = (
            nn.Identity()
            if stride == 1 and c_in == c_out
            else nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.act(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.act(y + self.skip(x))


def _stage(c_in: int, c_out: int, blocks: int, stride: int) -> nn.Sequential:
    layers = [_ResBlock(c_in, c_out, stride)]
    layers += [_ResBlock(c_out, c_out) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class _ObjectEncoder(nn.Module):
    """Set encoder: per-object MLP, then self-attention among present objects.

    A learned "no object" token is always present, so an empty scene stays finite.
    """

    def __init__(self, dim: int, heads: int, layers: int, ffn_ratio: int) -> None:
        super().__init__()
        n_feat = len(keys.OBJECT_FEATURES)
        self.embed = nn.Sequential(nn.Linear(n_feat, dim), nn.GELU(), nn.Linear(dim, dim))
        self.empty = nn.Parameter(torch.zeros(1, 1, dim))
        layer = nn.TransformerEncoderLayer(
            dim, heads, ffn_ratio * dim, dropout=0.0, activation="gelu",
            batch_first=True, norm_first=True,
        )
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)

    def forward(self, objects: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        present = objects[..., keys.OBJECT_FEATURES.index("present")] > 0.5
        tokens = self.embed(normalize_objects(objects))
        tokens = torch.cat([self.empty.expand(tokens.shape[0], -1, -1), tokens], dim=1)
        pad = torch.cat([present.new_zeros(present.shape[0], 1), ~present], dim=1)
        return self.encoder(tokens, src_key_padding_mask=pad), pad


class _CrossModalFusion(nn.Module):
    """BEV tokens ↔ object tokens, one cross-attention each way (residual, pre-norm)."""

    def __init__(self, channels: int, dim: int, heads: int, size: int) -> None:
        super().__init__()
        self.to_tok = nn.Linear(channels, dim)
        self.from_tok = nn.Linear(dim, channels)
        self.pos = nn.Parameter(torch.randn(1, size * size, dim) * 0.02)
        self.norm_bev = nn.LayerNorm(dim)
        self.norm_obj = nn.LayerNorm(dim)
        self.bev_from_obj = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.obj_from_bev = nn.MultiheadAttention(dim, heads, batch_first=True)

    def forward(
        self, fmap: torch.Tensor, obj: torch.Tensor, pad: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        b, c, h, w = fmap.shape
        tok = self.to_tok(fmap.flatten(2).transpose(1, 2)) + self.pos
        q = self.norm_bev(tok)
        kv = self.norm_obj(obj)
        upd, attn = self.bev_from_obj(q, kv, kv, key_padding_mask=pad, need_weights=True)
        fmap = fmap + self.from_tok(upd).transpose(1, 2).reshape(b, c, h, w)
        obj_upd, _ = self.obj_from_bev(kv, q, q, need_weights=False)
        return fmap, obj + obj_upd, attn


class BackboneOutput(NamedTuple):
    """What :class:`PerceptionBackbone` returns."""

    #: ``[B, D, 8, 8]``, the BEV feature map
    bev_map: torch.Tensor
    #: per-stage maps (``[B, C0, 32, 32]``, ``[B, C1, 16, 16]``) for the auxiliary decoders
    stage_maps: tuple[torch.Tensor, torch.Tensor]
    #: ``[B, 64, 1 + N]`` attention of the 8×8 BEV tokens over the objects (first: "none")
    fusion_attention: torch.Tensor
    #: ``[B, 1 + N, D]`` object tokens after the fusion (first: the "no object" token)
    object_tokens: torch.Tensor
    #: ``[B, 1 + N]`` True where an object token is padding (an absent object)
    object_padding: torch.Tensor


class PerceptionBackbone(nn.Module):
    """BEV CNN + object-set encoder with cross-attention fusion at two scales.

    Args:
        cfg: the model config (``dim``, ``bev_channels``, ``bev_blocks``, ``object_layers``,
            ``fusion_heads``).
        spec: the observation sizes (``bev_size`` must be a multiple of 8).

    ``forward(bev [B, C, S, S], objects [B, N, F]) -> BackboneOutput``; ``bev`` is the
    contract's uint8 raster (divided by :data:`~dell_rl.data.keys.BEV_SCALE` here) or a float
    raster already in [0, 1].
    """

    def __init__(self, cfg: ModelConfig, spec: keys.ObservationSpec | None = None) -> None:
        super().__init__()
        spec = spec or keys.ObservationSpec()
        if spec.bev_size % 8:
            raise ValueError(f"bev_size must be a multiple of 8, got {spec.bev_size}")
        c0, c1, c2 = cfg.bev_channels
        n0, n1, n2 = cfg.bev_blocks
        d = cfg.dim
        self.in_channels = len(keys.BEV_CHANNELS)
        stem = cfg.bev_stem_stride  # stage maps at 1/stem, 1/4 and 1/8 of the raster
        self.stem = nn.Sequential(
            nn.Conv2d(self.in_channels, c0, 3, 2, 1, bias=False) if stem == 2
            else nn.Conv2d(self.in_channels, c0, 4, 4, bias=False),
            nn.BatchNorm2d(c0), nn.ReLU(inplace=True),
        )
        self.stage0 = _stage(c0, c0, n0, 1)
        self.stage1 = _stage(c0, c1, n1, 4 // stem)
        self.stage2 = _stage(c1, c2, n2, 2)
        self.objects = _ObjectEncoder(d, cfg.fusion_heads, cfg.object_layers, cfg.ffn_ratio)
        s = spec.bev_size
        self.fuse1 = _CrossModalFusion(c1, d, cfg.fusion_heads, s // 4) if cfg.fusion_scales == 2 else None
        self.fuse2 = _CrossModalFusion(c2, d, cfg.fusion_heads, s // 8)
        self.to_map = nn.Sequential(nn.Conv2d(c2, d, 1), nn.BatchNorm2d(d), nn.ReLU(inplace=True))
        self.pool = nn.Identity() if s == 64 else nn.AdaptiveAvgPool2d(8)
        # oneDNN's channels-last convolutions: the cpu config's training step 1.15x (baseline) and
        # 1.1x (DeLL) as fast (benchmarks/model.py --contiguous-reference); the raster follows
        # the weights' layout, so model.to(memory_format=torch.contiguous_format) undoes it
        self.to(memory_format=torch.channels_last)

    def forward(self, bev: torch.Tensor, objects: torch.Tensor) -> BackboneOutput:
        if bev.shape[-3] != self.in_channels:
            raise ValueError(
                f"obs/bev has {bev.shape[-3]} channels, the contract has {self.in_channels} "
                f"({', '.join(keys.BEV_CHANNELS)})"
            )
        weight = self.stem[0].weight
        layout = (torch.channels_last if weight.is_contiguous(memory_format=torch.channels_last)
                  else torch.contiguous_format)
        scale = 1.0 if bev.is_floating_point() else keys.BEV_SCALE
        bev = bev.to(weight.dtype, memory_format=layout)
        if scale != 1.0:
            bev = bev / scale
        obj, pad = self.objects(objects)
        x0 = self.stage0(self.stem(bev))
        x1 = self.stage1(x0)
        if self.fuse1 is not None:
            x1, obj, _ = self.fuse1(x1, obj, pad)
        x2 = self.stage2(x1)
        x2, obj, attn = self.fuse2(x2, obj, pad)
        return BackboneOutput(self.pool(self.to_map(x2)), (x0, x1), attn, obj, pad)
