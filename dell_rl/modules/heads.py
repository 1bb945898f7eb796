"""Plain planning heads: the TF++ waypoint head and the target-speed head.

* :class:`WaypointHead`: one linear readout per trajectory token (10 tokens → 10 points),
  in metres (outputs scaled by :data:`WAYPOINT_SCALE_M`). The baseline plans with it, and so
  does DeLL with ``evolutionary_decoder=False``. With ``modes > 1`` it reads out ``modes``
  paths and a logit per path (multiple-trajectory prediction, Cui et al. 2019) and executes the
  most probable one; :func:`~dell_rl.objectives.trajectory.multi_path_loss` trains it.
* :class:`SpeedHead`: the speed token → logits over speed bins. ``absolute`` (TransFuser++):
  the bins are target speeds, :data:`dell_rl.data.keys.TARGET_SPEED_CLASSES`, and
  :func:`expected_speed` is the probability-weighted speed the controller tracks. ``relative``:
  the bins are changes of the ego speed, :data:`dell_rl.data.keys.SPEED_CHANGE_BINS` (the target
  is the ego speed plus the expected change), so the head need not reproduce the current speed
  through its bins: an absolute head that copies the ego speed is the "inertia" shortcut of
  behaviour cloning, and its bins 3 m/s apart blur the small differences (creeping at 1.5 m/s
  or holding at 0) that decide a stop.

Example:
    >>> import torch
    >>> from dell_rl.modules import WaypointHead, SpeedHead, expected_speed
    >>> WaypointHead(32)(torch.zeros(2, 10, 32)).shape
    torch.Size([2, 10, 2])
    >>> paths, logits = WaypointHead(32, modes=3).paths(torch.zeros(2, 10, 32))
    >>> paths.shape, logits.shape
    (torch.Size([2, 3, 10, 2]), torch.Size([2, 3]))
    >>> logits = SpeedHead(32)(torch.zeros(2, 32))
    >>> logits.shape, expected_speed(torch.tensor([[0.0] * 9 + [50.0]])).tolist()
    (torch.Size([2, 10]), [30.0])
"""

from __future__ import annotations

import torch
from torch import nn

from dell_rl.data import keys

__all__ = ["ANCHOR_LENGTH_M", "HOLD_BELOW_MS", "MODE_SPACING_M", "WAYPOINT_SCALE_M", "SpeedHead", "WaypointHead", "expected_speed",
           "lane_anchors", "route_anchors", "route_points", "select_path"]

#: waypoint outputs are ``WAYPOINT_SCALE_M ×`` the linear readout (order-one activations)
WAYPOINT_SCALE_M = 10.0
#: lateral spacing (m) of a multi-path head's fixed anchor paths: one lane of the shipped
#: roads, so the anchors are "stay", "one lane left", "one lane right", ...
MODE_SPACING_M = 4.0
#: arc length (m) over which an anchor path reaches its lateral offset (``1 - e^{-x/L}``)
ANCHOR_LENGTH_M = 6.0


def lane_anchors(modes: int) -> torch.Tensor:
    """The fixed anchor paths ``[modes, 10, 2]`` of a multi-path head: straight ahead at the
    waypoint spacing, shifted sideways by 0, +1, -1, +2, ... lanes (:data:`MODE_SPACING_M`).

    Example:
        >>> lane_anchors(3)[:, -1].tolist()
        [[20.0, 0.0], [20.0, 3.8573...], [20.0, -3.8573...]]
    """
    x = keys.WAYPOINT_SPACING * torch.arange(1, keys.NUM_WAYPOINTS + 1, dtype=torch.float32)
    y = _lane_offsets(modes)[:, None] * (1.0 - torch.exp(-x / ANCHOR_LENGTH_M))[None, :]
    return torch.stack([x.expand(modes, -1), y], dim=-1)


def _lane_offsets(modes: int) -> torch.Tensor:
    return torch.tensor([(m + 1) // 2 * (1 if m % 2 else -1) for m in range(modes)], dtype=torch.float32) * MODE_SPACING_M


def route_points(ego: torch.Tensor) -> torch.Tensor:
    """The route's centreline ``[..., 11, 2]`` (ego frame, m) held in ``obs/ego [..., E]``
    (:data:`~dell_rl.data.keys.ROUTE_FEATURES`, at :data:`~dell_rl.data.keys.ROUTE_ARCS`)."""
    i = keys.EGO_FEATURES.index(keys.ROUTE_FEATURES[0])
    return ego[..., i:i + len(keys.ROUTE_FEATURES)].reshape(*ego.shape[:-1], len(keys.ROUTE_ARCS), 2)


def route_anchors(route: torch.Tensor, modes: int) -> torch.Tensor:
    """Anchor paths ``[B, modes, 10, 2]`` that follow the route ``[B, 11, 2]`` (:func:`route_points`).

    Each is the route at the waypoints' arcs, shifted along its left normal by a lateral offset
    that starts at the ego's own offset from the route and decays over :data:`ANCHOR_LENGTH_M`
    to 0, +1, -1, +2, ... lanes (:data:`MODE_SPACING_M`): the path the expert plans along a lane
    beside the route (a Frenet path). On a straight route with the ego on it these are
    :func:`lane_anchors`.

    Example:
        >>> straight = torch.stack([torch.arange(11.0) * 2.0, torch.zeros(11)], -1)[None]
        >>> torch.allclose(route_anchors(straight, 3)[0], lane_anchors(3))
        True
        >>> left_of_route = straight - torch.tensor([0.0, 4.0])  # the ego 4 m left of its route
        >>> route_anchors(left_of_route, 2)[0, 1, :, 1].abs().max() < 1e-5  # "one lane left": hold
        tensor(True)
    """
    tangent = torch.empty_like(route)
    tangent[:, 1:-1] = route[:, 2:] - route[:, :-2]
    tangent[:, 0] = route[:, 1] - route[:, 0]
    tangent[:, -1] = route[:, -1] - route[:, -2]
    tangent = tangent / tangent.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    normal = torch.stack([-tangent[..., 1], tangent[..., 0]], dim=-1)  # left of the route
    own = -(route[:, 0] * normal[:, 0]).sum(-1)  # the ego's signed offset from the route, [B]
    arcs = torch.as_tensor(keys.ROUTE_ARCS[1:], dtype=route.dtype, device=route.device)
    decay = torch.exp(-arcs / ANCHOR_LENGTH_M)  # [10]
    lanes = _lane_offsets(modes).to(route.device, route.dtype)  # [M]
    lateral = own[:, None, None] * decay + lanes[None, :, None] * (1.0 - decay)  # [B, M, 10]
    return route[:, None, 1:] + lateral[..., None] * normal[:, None, 1:]


class WaypointHead(nn.Module):
    """``forward(tokens [B, 10, D]) -> waypoints [B, 10, 2]`` (ego frame, metres).

    Args:
        dim: token width.
        modes: paths read out per frame. One regressed path averages a rare choice into the
            common one (an L1 fit takes the median: a lane change that the expert starts on a
            few frames of a state loses to the many frames that stay in lane); with
            ``modes > 1`` each path is a fixed anchor (:func:`lane_anchors`: stay, one lane
            left, one lane right, ...) plus an offset each token reads out, a pooled readout
            scores the anchors, and ``forward`` returns the highest-scoring path (MultiPath,
            Chai et al. 2019). Fixed anchors, not free paths: paths trained winner-takes-all
            drifted apart by chance and left no path near a right lane change (measured:
            paths at 0, +1 and -11 m on EmgBrake), so those frames trained "stay".

    Attributes:
        anchors: ``[modes, 10, 2]`` buffer (not a parameter; not saved).
    """

    def __init__(self, dim: int, modes: int = 1) -> None:
        super().__init__()
        if int(modes) < 1:
            raise ValueError(f"WaypointHead needs modes >= 1, got {modes!r}")
        self.modes = int(modes)
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, 2 * self.modes))
        anchors = lane_anchors(self.modes) if self.modes > 1 else torch.zeros(1, keys.NUM_WAYPOINTS, 2)
        self.register_buffer("anchors", anchors, persistent=False)
        self.score = (
            nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, self.modes))
            if self.modes > 1 else None
        )

    def paths(self, tokens: torch.Tensor, anchors: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(paths [B, modes, 10, 2], logits [B, modes])``; logits are None for one mode.

        ``anchors`` ``[B, modes, 10, 2]`` (:func:`route_anchors`) replace the fixed ones: the
        offsets are then read out relative to the route (with one mode too).
        """
        b, t, _ = tokens.shape
        out = self.mlp(tokens).reshape(b, t, self.modes, 2).transpose(1, 2) * WAYPOINT_SCALE_M
        if anchors is not None:
            out = out + anchors.to(out.dtype)
        elif self.modes > 1:
            out = out + self.anchors.to(out.dtype)
        logits = self.score(tokens.mean(1)) if self.score is not None else None
        return out, logits

    def forward(self, tokens: torch.Tensor, anchors: torch.Tensor | None = None) -> torch.Tensor:
        paths, logits = self.paths(tokens, anchors)
        if logits is None:
            return paths[:, 0]
        return select_path(paths, logits)


def select_path(paths: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """The most probable path ``[B, 10, 2]`` of ``paths [B, M, 10, 2]`` scored ``logits [B, M]``."""
    idx = logits.argmax(-1)
    return paths[torch.arange(paths.shape[0], device=paths.device), idx]


#: ego speed (m/s) below which a ``hold`` speed head stands still unless it is sure to move off
HOLD_BELOW_MS = 1.0


class SpeedHead(nn.Module):
    """``forward(token [B, D]) -> logits [B, S]`` over :attr:`bins`.

    Args:
        dim: token width.
        relative: bins are changes of the ego speed (``keys.SPEED_CHANGE_BINS``) instead of
            target speeds (``keys.TARGET_SPEED_CLASSES``).
        hold: (relative bins only) below :data:`HOLD_BELOW_MS` the head decides before it
            averages: if the bins that do not speed up (change <= 0) hold more than half the
            probability, the target is 0 (stand), otherwise the probability-weighted speed.
            Waiting at a give-way line and moving off are two modes; their average is a creep
            of 0.5-1.5 m/s that rolls the ego over the line into the priority traffic.

    Example:
        >>> head = SpeedHead(32, relative=True)
        >>> logits = torch.full((1, len(keys.SPEED_CHANGE_BINS)), -1e9); logits[0, 0] = 0.0  # -4 m/s
        >>> head.decode(logits, torch.tensor([10.0])).tolist(), head.decode(logits, torch.tensor([1.0])).tolist()
        ([6.0], [0.0])
        >>> head.encode(torch.tensor([6.0]), torch.tensor([10.0])).tolist()
        [-4.0]
        >>> held = SpeedHead(32, relative=True, hold=True)  # 60 % "stay", 40 % "+1 m/s"
        >>> split = torch.full((1, len(keys.SPEED_CHANGE_BINS)), -1e9)
        >>> split[0, 7], split[0, 10] = torch.tensor(0.6).log(), torch.tensor(0.4).log()
        >>> [round(x, 2) for x in head.decode(split, torch.tensor([0.2])).tolist()], held.decode(split, torch.tensor([0.2])).tolist()
        ([0.6], [0.0])
    """

    def __init__(self, dim: int, relative: bool = False, hold: bool = False) -> None:
        super().__init__()
        if hold and not relative:
            raise ValueError("SpeedHead(hold=True) needs relative bins (model.speed_head: relative)")
        self.relative = bool(relative)
        self.hold = bool(hold)
        bins = keys.SPEED_CHANGE_BINS if self.relative else keys.TARGET_SPEED_CLASSES
        self.register_buffer("bins", torch.as_tensor(bins, dtype=torch.float32), persistent=False)
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, len(bins)))

    def forward(self, token: torch.Tensor) -> torch.Tensor:
        return self.mlp(token)

    def decode(self, logits: torch.Tensor, ego_speed: torch.Tensor) -> torch.Tensor:
        """Target speed (m/s, >= 0) of logits ``[..., S]`` at ego speeds ``[...]``."""
        probs = logits.softmax(-1)
        bins = self.bins.to(logits.dtype)
        value = (probs * bins).sum(-1)
        if not self.relative:
            return value
        ego_speed = ego_speed.to(value.dtype).reshape(value.shape)
        target = (value + ego_speed).clamp(min=0.0)
        if self.hold:
            stays = probs[..., bins <= 0.0].sum(-1) > 0.5
            target = torch.where(stays & (ego_speed < HOLD_BELOW_MS), torch.zeros_like(target), target)
        return target

    def encode(self, target_speed: torch.Tensor, ego_speed: torch.Tensor) -> torch.Tensor:
        """The label in bin units: the target speed, or its difference to the ego speed."""
        target_speed = target_speed.float()
        return target_speed - ego_speed.float().reshape(target_speed.shape) if self.relative else target_speed


def expected_speed(logits: torch.Tensor) -> torch.Tensor:
    """Probability-weighted target speed (m/s) of speed logits ``[..., S]``."""
    classes = torch.as_tensor(keys.TARGET_SPEED_CLASSES, dtype=logits.dtype, device=logits.device)
    return (logits.softmax(-1) * classes).sum(-1)
