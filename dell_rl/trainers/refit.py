"""DPMM refits of the knowledge spaces, between epochs: "DPMM and network updated in an
alternating manner" (paper §3.2).

:class:`KnowledgeSpaceRefit` is the trainer hook of DeLL models (and their ablations):

* at the start of a task, the trajectory space (TKS) is refit on the task's expert waypoints
  (they are labels: they do not change while the network trains, so once per task is enough);
* at the start of every stage that trains the plan, and after every epoch while the backbone
  trains, the feature space (FKS) is refit on the fused features ``model/fused`` of the task's
  frames as the current network computes them (with a frozen backbone they stay the same, so
  tasks 2..N refit it once);
* at the end of a task both DPMMs freeze the task's summaries (``end_task``): later tasks add
  clusters without the old data, and old clusters persist.

Each refit uses a seeded subsample of at most ``max_points`` frames. Spaces no module reads
(an ablation) are not refit. New anchors enter the modules' buffers in place, so the optimizer
is untouched.

Under torchrun (a ``world`` of several ranks, :mod:`dell_rl.trainers.distributed`) the DPMMs
run on rank 0 only: every rank draws the same subsample, computes the fused features of its
contiguous part of it, rank 0 gathers them (in the subsample's order), fits, and broadcasts the
knowledge space (anchor table and DPMM state), so every rank holds the same knowledge spaces.
The trajectory space needs no network: rank 0 reads the waypoints and fits alone. The fit
itself does not scale with the ranks; the feature pass does.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from dell_rl.data import keys
    >>> from dell_rl.modules import DeLLModel, ModelConfig
    >>> from dell_rl.trainers.refit import refit_trajectory_space
    >>> model = DeLLModel(ModelConfig.from_size("tiny"))
    >>> wp = torch.cat([torch.randn(100, 10, 2) * 0.1, torch.randn(100, 10, 2) * 0.1 + 5])
    >>> frames = TensorDict({keys.EXPERT_WAYPOINTS: wp}, [200])
    >>> refit_trajectory_space(model, frames, torch.Generator().manual_seed(0)) >= 2
    True
"""

from __future__ import annotations

import logging

import torch

from dell_rl.data import keys
from dell_rl.modules import BaselineModel, DeLLModel
from dell_rl.modules.model import route_frame_base
from dell_rl.trainers.distributed import ONE_PROCESS, World

__all__ = ["SPACE_POINTS", "KnowledgeSpaceRefit", "fused_features", "refit_feature_space", "refit_trajectory_space",
           "read_key", "sample_rows", "trajectory_space_points"]

logger = logging.getLogger(__name__)
_CHUNK = 256


def sample_rows(n: int, max_points: int, generator: torch.Generator) -> torch.Tensor:
    """Sorted rows of a seeded subsample of ``min(n, max_points)`` of ``n`` frames."""
    if n <= max_points:
        return torch.arange(n)
    return torch.randperm(n, generator=generator)[:max_points].sort().values


def read_key(data, rows: torch.Tensor, key) -> torch.Tensor:
    """``data[rows][key]``, read in chunks so that only one chunk of whole frames is in memory."""
    return torch.cat([data[rows[i:i + _CHUNK]].get(key) for i in range(0, len(rows), _CHUNK)])


@torch.no_grad()
def fused_features(model: BaselineModel, data, rows: torch.Tensor, batch_size: int = 64) -> torch.Tensor:
    """``model/fused`` ``[len(rows), 11, D]`` of the frames ``rows`` of ``data`` (eval mode, no aux)."""
    device = next(model.parameters()).device
    out = []
    with model.planning():
        for i in range(0, len(rows), batch_size):
            td = data[rows[i:i + batch_size]].select(*model.in_keys).to(device)
            out.append(model.perceive(td)[1].cpu())
    return torch.cat(out)


def trajectory_space_points(model: DeLLModel, data, rows: torch.Tensor) -> torch.Tensor:
    """``[len(rows), 10, 2]``: the expert waypoints of ``data``'s frames ``rows`` as the TKS
    clusters them (relative to the route with ``model.cfg.route_frame``)."""
    waypoints = read_key(data, rows, keys.EXPERT_WAYPOINTS).float()
    if model.cfg.route_frame:
        waypoints = waypoints - route_frame_base(read_key(data, rows, keys.OBS_EGO).float())
    return waypoints


#: knowledge space name → the points it clusters, ``fn(model, data, rows)``
SPACE_POINTS = {"trajectory": trajectory_space_points, "feature": fused_features}


def refit_trajectory_space(model: DeLLModel, data, generator: torch.Generator,
                           max_points: int = 4000, n_laps: int | None = None, world: World = ONE_PROCESS) -> int:
    """Refit the TKS on expert waypoints of ``data`` (with ``model.route_frame``: relative to
    the route, :func:`~dell_rl.modules.model.route_frame_base`); returns the number of anchors.
    Under torchrun rank 0 fits and every rank receives its space."""
    space = model.trajectory_space
    if world.main:
        waypoints = trajectory_space_points(model, data, sample_rows(len(data), max_points, generator))
        space.refit(waypoints.to(space.means.device), n_laps=n_laps)
    world.broadcast_module(space)
    return space.num_active


def refit_feature_space(model: DeLLModel, data, generator: torch.Generator, max_points: int = 4000,
                        n_laps: int | None = None, batch_size: int = 64, world: World = ONE_PROCESS) -> int:
    """Refit the FKS on the current network's fused features of ``data``; returns the anchors.
    Under torchrun each rank computes the features of its part of the subsample, rank 0 fits
    on all of them and every rank receives its space."""
    rows = world.split(sample_rows(len(data), max_points, generator))
    parts = world.gather(fused_features(model, data, rows, batch_size) if len(rows) else None)
    space = model.feature_space
    if world.main:
        feats = torch.cat([p for p in parts if p is not None])
        space.refit(feats.to(space.means.device), n_laps=n_laps)
    world.broadcast_module(space)
    return space.num_active


class KnowledgeSpaceRefit:
    """The trainer hook that keeps a DeLL model's knowledge spaces fitted (module docstring).

    Args:
        model: the model; a :class:`~dell_rl.modules.BaselineModel` makes every call a no-op.
        max_points, every_epoch, n_laps, batch_size: see
            :class:`~dell_rl.trainers.config.RefitConfig`.
        world: the ranks of a torchrun run (every rank calls every hook; rank 0 fits).
    """

    def __init__(self, model: BaselineModel, max_points: int = 4000, every_epoch: bool = True,
                 n_laps: int | None = None, batch_size: int = 64, world: World = ONE_PROCESS) -> None:
        self.model, self.world = model, world
        is_dell = isinstance(model, DeLLModel)
        self.trajectory = is_dell and model.cfg.uses_trajectory_anchors
        self.feature = is_dell and model.cfg.uses_feature_anchors
        self.max_points, self.every_epoch = int(max_points), bool(every_epoch)
        self.n_laps, self.batch_size = n_laps, int(batch_size)
        #: (event, task index, K_f, K_t) of every refit, for the logs
        self.events: list[tuple[str, int, int, int]] = []

    @property
    def active(self) -> bool:
        return self.trajectory or self.feature

    def sizes(self) -> dict[str, int] | None:
        """``{"K_f", "K_t"}``: active anchors of both spaces (None for a model without them)."""
        if not isinstance(self.model, DeLLModel):
            return None
        return {"K_f": self.model.feature_space.num_active, "K_t": self.model.trajectory_space.num_active}

    def _log(self, event: str, index: int) -> None:
        s = self.sizes() or {"K_f": 0, "K_t": 0}
        self.events.append((event, index, s["K_f"], s["K_t"]))
        logger.info("refit %s (task %d): K_f=%d K_t=%d", event, index, s["K_f"], s["K_t"])

    def before_task(self, index: int, data, generator: torch.Generator) -> None:
        if self.trajectory:
            refit_trajectory_space(self.model, data, generator, self.max_points, self.n_laps, self.world)
            self._log("trajectory", index)

    def refit_features(self, index: int, data, generator: torch.Generator) -> None:
        if self.feature:
            refit_feature_space(self.model, data, generator, self.max_points, self.n_laps,
                                self.batch_size, self.world)
            self._log("feature", index)

    def before_stage(self, index: int, stage, data, generator: torch.Generator) -> None:
        if not stage.aux_only:
            self.refit_features(index, data, generator)

    def after_epoch(self, index: int, stage, data, generator: torch.Generator) -> None:
        if self.every_epoch and stage.train_backbone and not stage.aux_only:
            self.refit_features(index, data, generator)

    def after_new_data(self, index: int, data, generator: torch.Generator) -> None:
        """Refit both spaces on a task's grown data (after a DAgger round)."""
        self.before_task(index, data, generator)
        self.refit_features(index, data, generator)

    def after_task(self) -> None:
        if isinstance(self.model, DeLLModel):
            self.model.feature_space.end_task()
            self.model.trajectory_space.end_task()
