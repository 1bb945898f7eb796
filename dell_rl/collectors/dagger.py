"""DAgger collection: the learner drives part of the time, the expert labels every state.

:func:`collect_dagger` runs one round on an existing task storage: at each step (or for a whole
episode, ``per="episode"``) the expert's action is executed with probability ``beta`` and the
learner's otherwise; the in-env expert labels every visited state either way. The frames are
appended with ``source`` (0 = the expert drove, 1 = the learner) and the round number, so a
trainer can aggregate them with the expert data and account for them.

The learner is any ``TensorDictModule`` that reads observation keys (``obs/...``, ``task``,
``step``) and writes ``action`` — e.g. :class:`dell_rl.modules.DrivingPolicy`. It never sees the
expert's labels. The mixing draws are a pure function of ``(seed, round, episode, step)``, so a
round is reproducible whatever the process layout.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict.nn import TensorDictModule
    >>> from dell_rl.collectors.dagger import BetaMixture, ConstantAction
    >>> from dell_rl.data.keys import EGO_FEATURES
    >>> learner = TensorDictModule(ConstantAction([0.5, 0.0]), in_keys=[("obs", "ego")], out_keys=["action"])
    >>> mix = BetaMixture(learner, beta=0.0)
    >>> td = TensorDict({("obs", "ego"): torch.zeros(len(EGO_FEATURES)), ("expert", "action"): torch.tensor([-2.0, 0.1]),
    ...                  "episode": torch.tensor(0), "step": torch.tensor(3)}, [])
    >>> out = mix(td)
    >>> out["action"].tolist(), int(out["source"])
    ([0.5, 0.0], 1)
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from dell_rl.cluster import check_backend
from dell_rl.collectors.collect import SOURCE_DAGGER, SOURCE_EXPERT, _run_round
from dell_rl.collectors.env_factory import config_hash
from dell_rl.data import keys
from dell_rl.data.storage import StorageError, TaskStorage

__all__ = ["BetaMixture", "ConstantAction", "collect_dagger"]


class ConstantAction(torch.nn.Module):
    """A trivial learner (for tests and smoke runs): always the same action."""

    def __init__(self, action):
        super().__init__()
        self.register_buffer("value", torch.as_tensor(action, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.value.expand(*x.shape[:-1], 2).clone()


class BetaMixture(TensorDictModuleBase):
    """Executes the expert's action with probability ``beta``, the learner's otherwise.

    Args:
        learner: module reading observation keys and writing ``action``.
        beta: probability that the expert drives (per step or per episode).
        per: ``"step"`` or ``"episode"``.
        seed, round_id: with the episode (and step) index, they fix every draw.
    """

    def __init__(self, learner, beta: float, per: str = "step", seed: int = 0, round_id: int = 0):
        super().__init__()
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta must lie in [0, 1], got {beta}")
        if per not in ("step", "episode"):
            raise ValueError(f"per must be 'step' or 'episode', got {per!r}")
        self.learner, self.beta, self.per, self.seed, self.round_id = learner, float(beta), per, int(seed), int(round_id)
        self.in_keys = [*learner.in_keys, keys.EXPERT_ACTION, keys.EPISODE, keys.STEP]
        self.out_keys = [keys.ACTION, keys.SOURCE]

    def _expert_drives(self, episode: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        ep = episode.reshape(-1).tolist()
        st = step.reshape(-1).tolist() if self.per == "step" else [0] * len(ep)
        draws = [np.random.default_rng([self.seed, self.round_id, int(e), int(s)]).random() for e, s in zip(ep, st, strict=True)]
        return torch.tensor(draws).reshape(episode.shape) < self.beta

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        seen = td.select(*self.learner.in_keys).clone()  # the learner never sees the labels
        learner_action = self.learner(seen).get(keys.ACTION).to(torch.float32)
        expert = self._expert_drives(td.get(keys.EPISODE), td.get(keys.STEP))
        action = torch.where(expert.unsqueeze(-1), td.get(keys.EXPERT_ACTION), learner_action)
        td.set(keys.ACTION, action)
        td.set(keys.SOURCE, torch.where(expert, SOURCE_EXPERT, SOURCE_DAGGER).to(torch.int64))
        return td


def collect_dagger(
    learner,
    ability: str,
    frames: int,
    out_dir: str | Path,
    beta: float,
    *,
    per: str = "step",
    workers: int = 1,
    seed: int = 0,
    env_config: Mapping | None = None,
    progress: bool = True,
    steps_per_batch: int = 200,
    envs_per_worker: int | None = None,
    backend: str = "local",
    keep_unfinished: bool = False,
) -> TaskStorage:
    """Append one DAgger round of at least ``frames`` frames to ``<out_dir>/<ability>/``.

    The task storage must exist (collect it with :func:`~dell_rl.collectors.collect_task` and
    enough ``headroom`` for the rounds to come) and have been collected with ``env_config``.
    ``backend="ray"`` runs the ``workers`` collectors as Ray actors (:mod:`dell_rl.cluster`; Ray
    must be connected or startable here); episodes are committed as they finish either way.
    ``keep_unfinished`` also commits the episodes still running when the round has its frames,
    cut there (``next/truncated``), instead of discarding them: a learner stuck at a line or
    behind a car drives the longest episodes, which a round that keeps only finished ones drops
    first (they are the states it most needs labelled), and their steps are not thrown away.
    """
    root = Path(out_dir) / ability
    st = TaskStorage.open(root)
    env_config = dict(env_config or {})
    if st.meta["config_hash"] != config_hash(env_config):
        raise StorageError(f"{root} was collected with another env config; pass the same env_config")
    target = len(st) + int(frames)
    if target > st.meta["capacity"]:
        raise StorageError(
            f"{root} has room for {st.meta['capacity']} frames; {len(st)} stored + {frames} DAgger "
            "frames do not fit — collect the task with a larger headroom (collect_task(headroom=...))"
        )
    policy = BetaMixture(learner, beta, per=per, seed=seed, round_id=len(st.meta["rounds"]))
    st = _run_round(st, ability, target, policy, f"dagger beta={beta:g} per={per}", workers, seed,
                    env_config, progress, steps_per_batch, envs_per_worker, backend=check_backend(backend),
                    in_route_order=False, keep_unfinished=keep_unfinished)
    rounds = st.meta["rounds"]
    rounds[-1]["beta"], rounds[-1]["per"] = beta, per
    st.update_meta(rounds=rounds)
    return st
