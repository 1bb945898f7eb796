"""ComponentTasks on a real trajectory knowledge space: which task's components each ability's
frames belong to, across tasks and across a checkpoint."""

import io

import torch

from dell_rl.modules import TrajectoryKnowledgeSpace
from dell_rl.study.probes import ComponentTasks


def _standing(seed: int) -> torch.Tensor:
    return torch.randn(200, 10, 2, generator=torch.Generator().manual_seed(seed)) * 0.05


def _left(seed: int) -> torch.Tensor:
    return _standing(seed) + torch.linspace(0, 9, 10)[:, None] * torch.tensor([0.0, 1.0])


def _task(space, tasks, ability, data, points):
    space.refit(data)
    space.end_task()
    return tasks.after_task(space, ability, points)


def test_a_task_that_revisits_an_old_family_owns_none_of_its_frames():
    space, tasks = TrajectoryKnowledgeSpace(max_anchors=8, n_laps=20), ComponentTasks()
    probes = {"A": _standing(10)}
    assert _task(space, tasks, "A", _standing(0), probes) == {"A": {"own_task": 1.0, "same_component": 1.0}}
    probes["B"] = _left(11)
    after_b = _task(space, tasks, "B", _left(1), probes)
    assert after_b["A"] == after_b["B"] == {"own_task": 1.0, "same_component": 1.0}
    # C stands still as A did: its frames sit on A's component, so none are on one born in C
    probes["C"] = _standing(12)
    after_c = _task(space, tasks, "C", _standing(2), probes)
    assert after_c["C"] == {"own_task": 0.0, "same_component": 1.0}
    assert after_c["A"] == after_c["B"] == {"own_task": 1.0, "same_component": 1.0}
    assert set(tasks.born_in.values()) <= {"A", "B", "C"} and tasks.born_in[0] == "A"


def test_the_state_round_trips_through_a_weights_only_checkpoint():
    space, tasks = TrajectoryKnowledgeSpace(max_anchors=8, n_laps=20), ComponentTasks()
    probes = {"A": _standing(10)}
    _task(space, tasks, "A", _standing(0), probes)
    buf = io.BytesIO()
    torch.save({"space": space.state_dict(), "tasks": tasks.state_dict()}, buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    resumed_space, resumed = TrajectoryKnowledgeSpace(max_anchors=8, n_laps=20), ComponentTasks()
    resumed_space.load_state_dict(state["space"])
    resumed.load_state_dict(state["tasks"])
    probes["B"] = _left(11)
    want = _task(space, tasks, "B", _left(1), probes)
    assert _task(resumed_space, resumed, "B", _left(1), probes) == want
    assert resumed.born_in == tasks.born_in
    ComponentTasks().load_state_dict({})  # a checkpoint from before the shares holds none
