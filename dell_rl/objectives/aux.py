"""Auxiliary and speed loss terms: BEV semantic CE, CenterNet detection, target-speed CE.

* :func:`semantic_loss`: cross-entropy of ``[B, C, h, w]`` logits against ``aux/bev_semantic``.
* :func:`centernet_targets` builds CenterNet targets from ``aux/boxes`` / ``aux/boxes_mask`` on
  the detection grid (geometry of :func:`dell_rl.modules.bev_cell_of`, the raster's): a
  Gaussian heatmap peaked at each box's centre cell, and per-box centre cell, sub-cell offset,
  size and heading.
* :func:`detection_loss`: the penalty-reduced focal loss on the heatmap (CenterNet, α = 2,
  β = 4, normalised by the number of boxes) plus L1 on offset, size (in units of
  :data:`SIZE_SCALE_M`) and (sin, cos) heading at the boxes' centre cells.
* :func:`speed_loss`: cross-entropy of the speed logits against the two-hot encoding
  (:func:`~dell_rl.data.keys.speed_two_hot`) of the expert's continuous target speed in m/s
  over :data:`dell_rl.data.keys.TARGET_SPEED_CLASSES`, so the probability-weighted speed the
  controller tracks is trained towards the label itself (TransFuser++'s two-hot target);
  accepts targets shaped ``[B]`` or ``[B, 1]`` (what torchrl's GymWrapper gives a scalar).

Example:
    >>> import torch
    >>> from dell_rl.data import keys
    >>> from dell_rl.objectives.aux import centernet_targets
    >>> boxes = torch.zeros(1, 16, 7); boxes[0, 0, :4] = torch.tensor([10.0, 0.0, 5.0, 2.0])
    >>> mask = torch.zeros(1, 16, dtype=torch.bool); mask[0, 0] = True
    >>> t = centernet_targets(boxes, mask, keys.ObservationSpec(), grid=32)
    >>> t["heatmap"].shape, float(t["heatmap"].max()), t["cell"][0, 0].tolist()
    (torch.Size([1, 32, 32]), 1.0, [19, 16])
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

from dell_rl.data import keys
from dell_rl.modules import bev_cell_of

__all__ = [
    "SIZE_SCALE_M",
    "centernet_targets",
    "detection_loss",
    "focal_heatmap_loss",
    "semantic_loss",
    "speed_loss",
    "speed_two_hot",
]

#: box sizes enter the L1 loss divided by this (metres)
SIZE_SCALE_M = 5.0
_BOX = {name: i for i, name in enumerate(keys.BOX_FEATURES)}


def semantic_loss(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Mean cross-entropy of ``logits [B, C, h, w]`` against int labels ``[B, h, w]``."""
    if logits.shape[-2:] != labels.shape[-2:]:
        raise ValueError(
            f"semantic logits are {tuple(logits.shape[-2:])}, {keys.AUX_BEV_SEMANTIC} is "
            f"{tuple(labels.shape[-2:])}: build the model with the data's ObservationSpec"
        )
    return F.cross_entropy(logits, labels.long())


def speed_two_hot(target: torch.Tensor, classes: torch.Tensor | None = None) -> torch.Tensor:
    """Two-hot weights ``[..., S]`` of target speeds ``[...]`` (m/s) over the speed bins
    (torch twin of :func:`dell_rl.data.keys.speed_two_hot`: same weights, on the target's device).

    Example:
        >>> speed_two_hot(torch.tensor([7.5]))[0, 2:4].tolist()
        [0.5, 0.5]
    """
    if classes is None:
        classes = torch.as_tensor(keys.TARGET_SPEED_CLASSES, device=target.device)
    classes = classes.to(torch.float32)
    v = target.to(torch.float32).clamp(float(classes[0]), float(classes[-1]))
    hi = torch.searchsorted(classes, v.contiguous(), right=True).clamp(1, len(classes) - 1)
    lo = hi - 1
    frac = (v - classes[lo]) / (classes[hi] - classes[lo])
    out = torch.zeros(*v.shape, len(classes), dtype=torch.float32, device=v.device)
    out.scatter_(-1, lo.unsqueeze(-1), (1.0 - frac).unsqueeze(-1))
    out.scatter_add_(-1, hi.unsqueeze(-1), frac.unsqueeze(-1))
    return out


def speed_loss(logits: torch.Tensor, target: torch.Tensor, bins: torch.Tensor | None = None,
               ego_speed: torch.Tensor | None = None, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean cross-entropy of speed logits ``[B, S]`` against the two-hot encoding of target
    speeds in m/s, shaped ``[B]`` or ``[B, 1]``; with per-frame ``weight`` ``[B]`` the weighted
    mean (``sum(w · ce) / sum(w)``, as ``F.cross_entropy`` does with class weights).

    ``bins`` are the logits' bins (default :data:`~dell_rl.data.keys.TARGET_SPEED_CLASSES`);
    with ``ego_speed`` ``[B]`` they are changes of the ego speed (a relative
    :class:`~dell_rl.modules.SpeedHead`) and the label is ``target - ego_speed``.

    Raises:
        ValueError: wrong shape, an integer target (a class index of contract v2: collect the
            data again), or a negative or non-finite speed.
    """
    if target.ndim == logits.ndim and target.shape[-1] == 1:
        target = target.squeeze(-1)
    if target.shape != logits.shape[:-1]:
        raise ValueError(
            f"{keys.EXPERT_TARGET_SPEED} has shape {tuple(target.shape)}, expected "
            f"{tuple(logits.shape[:-1])} or {tuple(logits.shape[:-1]) + (1,)}"
        )
    if not target.is_floating_point():
        raise ValueError(
            f"{keys.EXPERT_TARGET_SPEED} is {target.dtype}: since key contract v3 it holds the "
            "expert's target speed in m/s (float), not a class index; collect the data again"
        )
    if not bool(torch.isfinite(target).all()) or bool((target < 0).any()):
        raise ValueError(f"{keys.EXPERT_TARGET_SPEED} must hold finite speeds >= 0 m/s")
    if ego_speed is not None:
        target = target.float() - ego_speed.float().reshape(target.shape)
    ce = -(speed_two_hot(target, bins) * F.log_softmax(logits.float(), dim=-1)).sum(-1)
    if weight is None:
        return ce.mean()
    weight = weight.float().reshape(ce.shape)
    return (weight * ce).sum() / weight.sum()


@torch.no_grad()
def centernet_targets(
    boxes: torch.Tensor, mask: torch.Tensor, spec: keys.ObservationSpec, grid: int
) -> dict[str, torch.Tensor]:
    """CenterNet targets on a ``grid × grid`` map from boxes ``[B, M, 7]`` and mask ``[B, M]``.

    Returns ``heatmap [B, grid, grid]`` (max over boxes of a Gaussian with σ from the box
    size, exactly 1 at each centre cell), ``valid [B, M]`` (masked and centred on the grid),
    ``cell [B, M, 2]`` (int row, col), ``offset [B, M, 2]`` (sub-cell, in [0, 1)),
    ``size [B, M, 2]`` (length, width in m), ``yaw [B, M, 2]`` (sin, cos).
    """
    x, y = boxes[..., _BOX["x"]], boxes[..., _BOX["y"]]
    row, col = bev_cell_of(x, y, spec, grid)
    cell_r, cell_c = row.floor(), col.floor()
    valid = mask.bool() & (cell_r >= 0) & (cell_r < grid) & (cell_c >= 0) & (cell_c < grid)
    cell_m = spec.bev_size * spec.bev_resolution / grid
    length, width = boxes[..., _BOX["length"]], boxes[..., _BOX["width"]]
    sigma = (0.25 * (length + width) / 2.0 / cell_m).clamp(min=0.5)  # [B, M]
    idx = torch.arange(grid, device=boxes.device, dtype=boxes.dtype)
    dr = (idx.view(1, 1, grid, 1) - cell_r.unsqueeze(-1).unsqueeze(-1)) ** 2
    dc = (idx.view(1, 1, 1, grid) - cell_c.unsqueeze(-1).unsqueeze(-1)) ** 2
    g = torch.exp(-(dr + dc) / (2.0 * sigma.unsqueeze(-1).unsqueeze(-1) ** 2))
    g = g * valid.unsqueeze(-1).unsqueeze(-1)
    heatmap = g.amax(dim=1) if g.shape[1] else g.new_zeros(g.shape[0], grid, grid)
    yaw = boxes[..., _BOX["yaw"]]
    return {
        "heatmap": heatmap,
        "valid": valid,
        "cell": torch.stack([cell_r, cell_c], -1).clamp(0, grid - 1).long(),
        "offset": torch.stack([row - cell_r, col - cell_c], -1),
        "size": torch.stack([length, width], -1),
        "yaw": torch.stack([yaw.sin(), yaw.cos()], -1),
    }


def focal_heatmap_loss(logits: torch.Tensor, target: torch.Tensor, num_pos: torch.Tensor,
                       alpha: float = 2.0, beta: float = 4.0) -> torch.Tensor:
    """CenterNet's penalty-reduced pixel-wise focal loss, summed and divided by ``num_pos``."""
    pos = target.eq(1.0).to(logits.dtype)
    log_p = F.logsigmoid(logits)
    log_1mp = F.logsigmoid(-logits)
    p = log_p.exp()
    pos_loss = -((1 - p) ** alpha) * log_p * pos
    neg_loss = -((1 - target) ** beta) * (p**alpha) * log_1mp * (1 - pos)
    return (pos_loss.sum() + neg_loss.sum()) / num_pos.clamp(min=1.0)


def _gather(maps: torch.Tensor, cell: torch.Tensor) -> torch.Tensor:
    """Values of ``maps [B, C, H, W]`` at ``cell [B, M, 2]`` → ``[B, M, C]``."""
    b, c, h, w = maps.shape
    flat = (cell[..., 0] * w + cell[..., 1]).unsqueeze(1).expand(-1, c, -1)  # [B, C, M]
    return maps.flatten(2).gather(2, flat).transpose(1, 2)


def detection_loss(
    heatmap: torch.Tensor, offset: torch.Tensor, size: torch.Tensor, yaw: torch.Tensor,
    targets: dict[str, torch.Tensor],
) -> dict[str, torch.Tensor]:
    """CenterNet terms: ``heatmap`` (focal), ``offset``, ``size``, ``yaw`` (L1 at box centres).

    Predictions are the ``[B, C, h, w]`` maps of :class:`dell_rl.modules.AuxiliaryHeads`.
    """
    valid = targets["valid"]
    n = valid.sum().to(heatmap.dtype)
    out = {"heatmap": focal_heatmap_loss(heatmap.squeeze(1), targets["heatmap"], n)}
    w = valid.unsqueeze(-1).to(heatmap.dtype)
    denom = (n * 2.0).clamp(min=1.0)
    for name, pred, scale in (("offset", offset, 1.0), ("size", size, SIZE_SCALE_M),
                              ("yaw", yaw, 1.0)):
        got = _gather(pred, targets["cell"])
        out[name] = ((got - targets[name]).abs() / scale * w).sum() / denom
    return out
