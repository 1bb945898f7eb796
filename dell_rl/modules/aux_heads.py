"""Auxiliary heads over the BEV map: semantic segmentation and CenterNet detection.

An FPN-style upsampling path (8×8 → 16×16 → 32×32, with the backbone's stage maps as skips)
feeds two heads at the ``aux/bev_semantic`` resolution:

* semantic logits over :data:`dell_rl.data.keys.BEV_SEMANTIC_CLASSES`;
* CenterNet (one class, agents): centre heatmap logits, sub-cell offset, box size (m),
  heading as (sin, cos).

The grid geometry (which cell is where in the ego frame) is
:func:`dell_rl.modules.aux_heads.bev_cell_of`; the detection loss builds its targets with it.

Example:
    >>> import torch
    >>> from dell_rl.modules import ModelConfig, PerceptionBackbone, AuxiliaryHeads
    >>> cfg = ModelConfig.from_size("tiny")
    >>> feats = PerceptionBackbone(cfg)(torch.rand(2, 7, 64, 64), torch.zeros(2, 16, 10))
    >>> out = AuxiliaryHeads(cfg)(feats.bev_map, feats.stage_maps)
    >>> out["bev_semantic_logits"].shape, out["det_heatmap"].shape
    (torch.Size([2, 6, 32, 32]), torch.Size([2, 1, 32, 32]))
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from dell_rl.data import keys
from dell_rl.modules.config import ModelConfig

__all__ = ["AuxiliaryHeads", "bev_cell_of", "semantic_grid_size"]


def semantic_grid_size(spec: keys.ObservationSpec) -> int:
    """Side of the ``aux/bev_semantic`` grid (and of the detection maps)."""
    return spec.bev_size // spec.semantic_stride


def bev_cell_of(
    x: torch.Tensor, y: torch.Tensor, spec: keys.ObservationSpec, grid: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Continuous (row, col) grid coordinates of ego-frame points ``(x, y)`` in metres.

    Convention (the raster's): row 0 is the far front edge (``x = S·res − behind``), rows grow
    backwards; col 0 is the left edge (``y = +S·res/2``), cols grow to the right. A point at the
    centre of cell ``(i, j)`` maps to ``(i + 0.5, j + 0.5)``.
    """
    grid = grid or semantic_grid_size(spec)
    extent = spec.bev_size * spec.bev_resolution
    cell = extent / grid
    row = (extent - spec.bev_behind - x) / cell
    col = (extent / 2.0 - y) / cell
    return row, col


def _up_block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, 1, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)
    )


def _head(c: int, out: int, bias: float = 0.0) -> nn.Conv2d:
    head = nn.Conv2d(c, out, 1)
    nn.init.constant_(head.bias, bias)
    return head


class AuxiliaryHeads(nn.Module):
    """BEV semantic segmentation and CenterNet heads, sharing one upsampling path.

    ``forward(bev_map [B, D, 8, 8], stage_maps) -> dict`` with ``bev_semantic_logits``
    ``[B, C_sem, h, w]``, ``det_heatmap`` ``[B, 1, h, w]`` (logits), ``det_offset``
    ``[B, 2, h, w]`` (in [0, 1) cells, sigmoid), ``det_size`` ``[B, 2, h, w]`` (m, softplus),
    ``det_yaw`` ``[B, 2, h, w]`` (sin, cos; unnormalised).
    """

    def __init__(self, cfg: ModelConfig, spec: keys.ObservationSpec | None = None) -> None:
        super().__init__()
        spec = spec or keys.ObservationSpec()
        c = cfg.aux_channels
        c0, c1, _ = cfg.bev_channels
        self.grid = semantic_grid_size(spec)
        self.lat8 = _up_block(cfg.dim, c)
        self.lat16 = nn.Conv2d(c1, c, 1)
        self.lat32 = nn.Conv2d(c0, c, 1)
        self.smooth16 = _up_block(c, c)
        self.smooth32 = _up_block(c, c)
        # one shared 3×3 trunk, then a 1×1 readout per output
        self.trunk = nn.Sequential(nn.Conv2d(c, c, 3, 1, 1), nn.ReLU(inplace=True))
        self.semantic = _head(c, len(keys.BEV_SEMANTIC_CLASSES))
        # CenterNet's prior: heatmap bias so that sigmoid starts at 0.1
        self.heatmap = _head(c, 1, bias=-math.log((1 - 0.1) / 0.1))
        self.offset = _head(c, 2)
        self.size = _head(c, 2)
        self.yaw = _head(c, 2)
        self.to(memory_format=torch.channels_last)  # as the backbone's maps

    def forward(
        self, bev_map: torch.Tensor, stage_maps: tuple[torch.Tensor, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        x0, x1 = stage_maps
        y = self.lat8(bev_map)
        y = self.smooth16(F.interpolate(y, size=x1.shape[-2:], mode="nearest") + self.lat16(x1))
        y = self.smooth32(F.interpolate(y, size=x0.shape[-2:], mode="nearest") + self.lat32(x0))
        if y.shape[-1] != self.grid:
            y = F.interpolate(y, size=(self.grid, self.grid), mode="bilinear", align_corners=False)
        y = self.trunk(y)
        return {
            "bev_semantic_logits": self.semantic(y),
            "det_heatmap": self.heatmap(y),
            "det_offset": torch.sigmoid(self.offset(y)),
            "det_size": F.softplus(self.size(y)) * 2.0,
            "det_yaw": self.yaw(y),
        }
