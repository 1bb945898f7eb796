"""Plain planning heads: the TF++ waypoint head and the target-speed head.

* :class:`WaypointHead`: one linear readout per trajectory token (10 tokens → 10 points),
  in metres (outputs scaled by :data:`WAYPOINT_SCALE_M`). The baseline plans with it, and so
  does DeLL with ``evolutionary_decoder=False``.
* :class:`SpeedHead`: the speed token → logits over :data:`dell_rl.data.keys.TARGET_SPEED_CLASSES`;
  :func:`expected_speed` is the probability-weighted speed the controller tracks.

Example:
    >>> import torch
    >>> from dell_rl.modules import WaypointHead, SpeedHead, expected_speed
    >>> WaypointHead(32)(torch.zeros(2, 10, 32)).shape
    torch.Size([2, 10, 2])
    >>> logits = SpeedHead(32)(torch.zeros(2, 32))
    >>> logits.shape, expected_speed(torch.tensor([[0.0] * 9 + [50.0]])).tolist()
    (torch.Size([2, 10]), [30.0])
"""

from __future__ import annotations

import torch
from torch import nn

from dell_rl.data import keys

__all__ = ["WAYPOINT_SCALE_M", "SpeedHead", "WaypointHead", "expected_speed"]

#: waypoint outputs are ``WAYPOINT_SCALE_M ×`` the linear readout (order-one activations)
WAYPOINT_SCALE_M = 10.0


class WaypointHead(nn.Module):
    """``forward(tokens [B, 10, D]) -> waypoints [B, 10, 2]`` (ego frame, metres)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, 2))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.mlp(tokens) * WAYPOINT_SCALE_M


class SpeedHead(nn.Module):
    """``forward(token [B, D]) -> logits [B, S]`` over ``keys.TARGET_SPEED_CLASSES``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, keys.NUM_SPEED_CLASSES))

    def forward(self, token: torch.Tensor) -> torch.Tensor:
        return self.mlp(token)


def expected_speed(logits: torch.Tensor) -> torch.Tensor:
    """Probability-weighted target speed (m/s) of speed logits ``[..., S]``."""
    classes = torch.as_tensor(keys.TARGET_SPEED_CLASSES, dtype=logits.dtype, device=logits.device)
    return (logits.softmax(-1) * classes).sum(-1)
