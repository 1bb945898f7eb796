"""Forgetting probes: what a lifelong run does to the plans of the abilities it already learned.

A fixed probe set of frames per ability (``n`` expert frames drawn once from the ability's
storage with the run's seed) is run through the model after every task. The outputs at the end
of an ability's own task are its reference; after each later task the probes report, per earlier
ability, how far the executed plan moved (mean waypoint displacement, m), how much the target
speed changed (mean absolute change, m/s) and which fraction of the frames now select another
anchor or mode. For a DeLL model they also report the drift of every trajectory anchor since it
was born (anchors are identified by their DPMM id, which survives refits until a merge or a
delete removes it), and, per knowledge space, which task's components the probe frames of each
ability belong to: the share assigned to components born in that ability's own task (a
component is born in the task at whose end its id is first seen), and the share assigned to
the same component as at the end of the ability's own task (issue 14: old abilities' frames
should stay on their own anchors while later tasks add theirs).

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
from dell_rl.trainers.refit import SPACE_POINTS, sample_rows

__all__ = ["ComponentTasks", "PlanProbes"]


class ComponentTasks:
    """Which task's DPMM components the frames of each ability belong to, in one knowledge space.

    Call :meth:`after_task` at the end of every task (after ``end_task``): a component whose id
    is first seen then is born in that task; each ability's frames are assigned to components
    (:meth:`~dell_rl.modules.knowledge_space.KnowledgeSpace.assign`), and the assignment at the
    end of the ability's own task is its reference.

    Example:
        >>> import torch
        >>> from dell_rl.modules import TrajectoryKnowledgeSpace
        >>> from dell_rl.study.probes import ComponentTasks
        >>> space, tasks = TrajectoryKnowledgeSpace(max_anchors=8), ComponentTasks()
        >>> straight = torch.zeros(200, 10, 2) + torch.randn(200, 10, 2) * 0.05
        >>> _ = space.refit(straight); space.end_task()
        >>> tasks.after_task(space, "A", {"A": straight})["A"]
        {'own_task': 1.0, 'same_component': 1.0}
        >>> left = straight + torch.linspace(0, 9, 10)[:, None] * torch.tensor([0.0, 1.0])
        >>> _ = space.refit(left); space.end_task()
        >>> shares = tasks.after_task(space, "B", {"A": straight, "B": left})
        >>> shares["A"]["own_task"], shares["B"]["own_task"]
        (1.0, 1.0)
    """

    def __init__(self) -> None:
        #: DPMM id → the ability in whose task it was first seen
        self.born_in: dict[int, str] = {}
        #: ability → its frames' component ids at the end of its own task
        self.reference: dict[str, torch.Tensor] = {}

    def after_task(self, space: Any, ability: str,
                   points: Mapping[str, torch.Tensor]) -> dict[str, dict[str, float]]:
        """Record ``ability``'s task; ``points``: every ability seen so far → its frames in
        ``space``'s input shape. Returns ``{seen: {own_task, same_component}}``: the shares of
        its frames assigned to components born in its own task, and to the component they were
        assigned at the end of its own task."""
        for cid in space.dpmm.ids.tolist():
            self.born_in.setdefault(int(cid), ability)
        now = {seen: space.assign(x) for seen, x in points.items()}
        self.reference.setdefault(ability, now[ability])
        return {seen: {
            "own_task": sum(self.born_in.get(int(c)) == seen for c in ids.tolist()) / len(ids),
            "same_component": float((ids == self.reference[seen]).float().mean()),
        } for seen, ids in now.items()}

    def state_dict(self) -> dict[str, Any]:
        return {"born_in": self.born_in, "reference": self.reference}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.born_in = {int(k): v for k, v in state.get("born_in", {}).items()}
        self.reference = dict(state.get("reference", {}))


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
        #: knowledge space (``"trajectory"``, ``"feature"``) → its components' tasks
        self.components = {space: ComponentTasks() for space in SPACE_POINTS}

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
        model, ``"trajectory_anchors"``: ``{alive, born, mean_drift_m, max_drift_m}``, and
        ``"knowledge_spaces"``: ``{space: {ability: {own_task, same_component}}}`` for each
        space the model refits (shares of the ability's probe frames, see the module doc)."""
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
            record["knowledge_spaces"] = self._components(model, ability)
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

    def _components(self, model: DeLLModel, ability: str) -> dict[str, dict[str, dict[str, float]]]:
        out = {}
        for name, points_of in SPACE_POINTS.items():
            space = getattr(model, f"{name}_space")
            if space.dpmm is None or not space.dpmm.is_fitted:
                continue  # an ablation that does not refit this space
            points = {seen: points_of(model, self.frames[seen], torch.arange(len(self.frames[seen])))
                      for seen in self.reference}
            out[name] = self.components[name].after_task(space, ability, points)
        return out

    # --- checkpoints: the references and births; the frames are drawn again from the seed ----
    def state_dict(self) -> dict[str, Any]:
        return {"reference": self.reference, "anchor_birth": self.anchor_birth,
                "components": {space: c.state_dict() for space, c in self.components.items()}}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.reference = {a: dict(v) for a, v in state["reference"].items()}
        self.anchor_birth = {int(k): v for k, v in state["anchor_birth"].items()}
        for space, c in self.components.items():  # checkpoints from before the shares have none
            c.load_state_dict(state.get("components", {}).get(space, {}))
