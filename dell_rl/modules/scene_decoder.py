"""The 11-query scene decoder: BEV tokens + an ego token → ``model/fused`` ``[11, D]``.

As in TransFuser++ (``team_code``): the 8×8 BEV map is flattened to 64 tokens with a learned
positional embedding, one more token encodes the ego state (speed, target point and the rest of
``obs/ego``, normalised by :data:`~dell_rl.modules.backbone.EGO_SCALES`, and with
``ModelConfig.ego_kinematics`` the near-range distances and stopping decelerations of
:func:`~dell_rl.modules.backbone.ego_kinematics`), and a pre-norm
``nn.TransformerDecoder`` with 11 learnable queries (10 waypoints + 1 target speed) pools
them into the fused scene representation. The ego embedding is also added to every query
(a small departure from TF++: the ego speed and target point decide most of a highway plan, and
conditioning the queries on them makes that information available from the first step on
instead of only through attention to one memory token among 65). With
``ModelConfig.decoder_objects`` the memory also holds the backbone's object tokens (padding
masked).

Example:
    >>> import torch
    >>> from dell_rl.data.keys import EGO_FEATURES
    >>> from dell_rl.modules import ModelConfig, SceneDecoder
    >>> cfg = ModelConfig.from_size("tiny")
    >>> SceneDecoder(cfg)(torch.rand(2, 32, 8, 8), torch.zeros(2, len(EGO_FEATURES))).shape
    torch.Size([2, 11, 32])
"""

from __future__ import annotations

import torch
from torch import nn

from dell_rl.data import keys
from dell_rl.modules.backbone import EGO_KINEMATIC_FEATURES, ego_kinematics, normalize_ego
from dell_rl.modules.config import NUM_QUERIES, ModelConfig

__all__ = ["SceneDecoder"]


class SceneDecoder(nn.Module):
    """``forward(bev_map [B, D, 8, 8], ego [B, E], objects=None, padding=None) -> fused [B, 11, D]``."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.dim
        self.queries = nn.Parameter(torch.randn(1, NUM_QUERIES, d) * 0.02)
        self.bev_pos = nn.Parameter(torch.randn(1, 64, d) * 0.02)
        self.ego_pos = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.kinematics = bool(cfg.ego_kinematics)
        width = len(keys.EGO_FEATURES) + (len(EGO_KINEMATIC_FEATURES) if self.kinematics else 0)
        self.ego = nn.Sequential(nn.Linear(width, d), nn.GELU(), nn.Linear(d, d))
        layer = nn.TransformerDecoderLayer(
            d, cfg.decoder_heads, cfg.ffn_ratio * d, dropout=cfg.dropout, activation="gelu",
            batch_first=True, norm_first=True,
        )
        self.decoder = nn.TransformerDecoder(layer, cfg.decoder_layers, norm=nn.LayerNorm(d))
        self.object_pos = nn.Parameter(torch.randn(1, 1, d) * 0.02) if cfg.decoder_objects else None

    def forward(self, bev_map: torch.Tensor, ego: torch.Tensor, objects: torch.Tensor | None = None,
                padding: torch.Tensor | None = None) -> torch.Tensor:
        tokens = bev_map.flatten(2).transpose(1, 2) + self.bev_pos
        ego_in = normalize_ego(ego)
        if self.kinematics:
            ego_in = torch.cat([ego_in, ego_kinematics(ego)], dim=-1)
        ego_emb = self.ego(ego_in).unsqueeze(1)
        memory = [tokens, ego_emb + self.ego_pos]
        mask = None
        if self.object_pos is not None:
            if objects is None:
                raise ValueError("this scene decoder reads the object tokens (model.decoder_objects); pass them")
            memory.append(objects + self.object_pos)
            fixed = padding.new_zeros(padding.shape[0], tokens.shape[1] + 1)
            mask = torch.cat([fixed, padding], dim=1)
        return self.decoder(self.queries + ego_emb, torch.cat(memory, dim=1), memory_key_padding_mask=mask)
