"""Forgetting probes: what a lifelong run does to the plans of the abilities it already learned.

A fixed probe set of frames per ability (``n`` expert frames drawn once from the ability's
storage with the run's seed) is run through the model after every task. The outputs at the end
of an ability's own task are its reference; after each later task the probes report, per earlier
ability, how far the executed plan moved (mean waypoint displacement, m), how much the target
speed changed (mean absolute change, m/s) and which fraction of the frames now select another
anchor or mode. For a DeLL model they also report the drift of every trajectory anchor since it
was born (anchors are identified by their DPMM id, which survives refits until a merge or a
delete removes it).

These are the open-loop measurements that say *where* a strategy forgets (the backbone, the
plan head, the anchors), next to the closed-loop SR matrix that says *that* it does.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from dell_rl.data import keys
    >>> from dell_rl.modules import BaselineModel, ModelConfig
    >>> from dell_rl.study.probes import PlanProbes
    >>> shapes = keys.ObservationSpec().shapes()
    >>> def frames(n):
    ...     return TensorDict({k: torch.rand(n, *s) for k, s in shapes.items() if k[0] == "obs"}, [n])
    >>> model = BaselineModel(ModelConfig.from_size("tiny", architecture="baseline")).eval()
    >>> probes = PlanProbes({"EmgBrake": frames(6), "TSign": frames(6)}, n=4)
    >>> probes.after_task(model, "EmgBrake")["EmgBrake"]["plan_change_m"]
    0.0
    >>> with torch.no_grad():
    ...     _ = model.waypoint_head.mlp[-1].bias.add_(1.0)  # "forget": every plan moves
    >>> probes.after_task(model, "TSign")["EmgBrake"]["plan_change_m"] > 0.5
    True
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDictBase

from dell_rl.data import keys
from dell_rl.modules import BaselineModel, DeLLModel, outputs
from dell_rl.trainers.refit import sample_rows

__all__ = ["PlanProbes"]


class PlanProbes:
    """Probe frames per ability and the model's outputs on them at the end of each task.

    Args:
        storages: ability → its frames (``len`` and ``[index_tensor]``; a
            :class:`~dell_rl.data.TaskStorage`).
        n: probe frames per ability (fewer if the ability has fewer).
        seed: draws the probe rows.
    """

    def __init__(self, storages: Mapping[str, Any], n: int = 64, seed: int = 0) -> None:
        if n < 1:
            raise ValueError(f"a probe set needs n >= 1 frames per ability, got {n}")
        self.frames: dict[str, TensorDictBase] = {}
        for i, (ability, data) in enumerate(storages.items()):
            rows = sample_rows(len(data), n, torch.Generator().manual_seed(int(seed) * 104729 + i))
            self.frames[ability] = data[rows]
        #: ability → its outputs at the end of its own task
        self.reference: dict[str, dict[str, torch.Tensor]] = {}
        #: DPMM id → trajectory anchor mean ``[20]`` when it was first seen
        self.anchor_birth: dict[int, torch.Tensor] = {}

    @torch.no_grad()
    def outputs(self, model: BaselineModel, ability: str) -> dict[str, torch.Tensor]:
        """``plan [n, 10, 2]``, ``speed [n]`` and ``choice [n]`` (the selected anchor's DPMM id,
        the selected mode, or -1 for a single-path head) of ``model`` on ``ability``'s probes."""
        with model.planning():
            device = next(model.parameters()).device
            td = model(self.frames[ability].select(*model.in_keys).to(device))
        plan = td.get(keys.MODEL_WAYPOINTS).float().cpu()
        choice = torch.full((plan.shape[0],), -1, dtype=torch.int64)
        if isinstance(model, DeLLModel) and outputs.MODEL_ANCHOR_PROBS in td.keys(True):
            rows = td.get(outputs.MODEL_ANCHOR_PROBS).argmax(-1).cpu()
            choice = model.trajectory_space.ids.cpu()[rows]
        elif outputs.MODEL_WAYPOINT_MODE_LOGITS in td.keys(True):
            choice = td.get(outputs.MODEL_WAYPOINT_MODE_LOGITS).argmax(-1).cpu()
        return {"plan": plan, "speed": td.get(keys.MODEL_TARGET_SPEED).float().reshape(-1).cpu(),
                "choice": choice}

    def after_task(self, model: BaselineModel, ability: str) -> dict[str, Any]:
        """Record the end of ``ability``'s task: its reference outputs, and for every ability
        learned before it the change since its own task. Returns ``{ability: {plan_change_m,
        speed_change_ms, choice_changed}}`` (the task's own ability at 0) plus, for a DeLL
        model, ``"trajectory_anchors"``: ``{alive, born, mean_drift_m, max_drift_m}``."""
        if ability not in self.frames:
            raise KeyError(f"no probe frames for {ability!r}; the probes hold {', '.join(self.frames)}")
        self.reference[ability] = self.outputs(model, ability)
        record: dict[str, Any] = {}
        for seen, ref in self.reference.items():
            now = self.outputs(model, seen) if seen != ability else ref
            record[seen] = {
                "plan_change_m": float((now["plan"] - ref["plan"]).norm(dim=-1).mean()),
                "speed_change_ms": float((now["speed"] - ref["speed"]).abs().mean()),
                "choice_changed": float((now["choice"] != ref["choice"]).float().mean()),
            }
        if isinstance(model, DeLLModel):
            record["trajectory_anchors"] = self._anchor_drift(model)
        return record

    def _anchor_drift(self, model: DeLLModel) -> dict[str, float | int]:
        anchors = model.trajectory_space.anchors()
        drift = []
        for aid, mean in zip(anchors["ids"].tolist(), anchors["means"].float().cpu(), strict=True):
            born = self.anchor_birth.setdefault(int(aid), mean.clone())
            drift.append(float((mean - born).reshape(-1, 2).norm(dim=-1).mean()))
        return {"alive": len(drift), "born": len(self.anchor_birth),
                "mean_drift_m": sum(drift) / len(drift) if drift else 0.0,
                "max_drift_m": max(drift, default=0.0)}

    # --- checkpoints: the references and births; the frames are drawn again from the seed ----
    def state_dict(self) -> dict[str, Any]:
        return {"reference": self.reference, "anchor_birth": self.anchor_birth}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.reference = {a: dict(v) for a, v in state["reference"].items()}
        self.anchor_birth = {int(k): v for k, v in state["anchor_birth"].items()}
