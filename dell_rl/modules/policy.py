"""Closed-loop policy: any model of this package + the world's waypoint controller → ``action``.

:class:`DrivingPolicy` runs the model (eval mode, no gradients, auxiliary heads off), takes its
plan (``model/waypoints`` and the probability-weighted speed of ``model/target_speed_logits``
over :data:`dell_rl.data.keys.TARGET_SPEED_CLASSES`) and turns it into
``action = [acceleration, steering]`` with :class:`dell_rl.control.WaypointController`, the
controller the expert drives with. It works on one frame (batch ``[]``, the evaluation
interface) and on batches (a torchrl collector), and returns the plan keys too.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from dell_rl.data import keys
    >>> from dell_rl.modules import BaselineModel, DrivingPolicy, ModelConfig
    >>> policy = DrivingPolicy(BaselineModel(ModelConfig.from_size("tiny")))
    >>> td = TensorDict({keys.OBS_BEV: torch.rand(7, 64, 64), keys.OBS_OBJECTS: torch.zeros(16, 10),
    ...                  keys.OBS_EGO: torch.zeros(len(keys.EGO_FEATURES))}, batch_size=[])
    >>> out = policy(td)
    >>> out[keys.ACTION].shape, out[keys.MODEL_WAYPOINTS].shape
    (torch.Size([2]), torch.Size([10, 2]))
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from dell_rl.control import WaypointController
from dell_rl.data import keys
from dell_rl.modules import outputs
from dell_rl.modules.model import BaselineModel

__all__ = ["DrivingPolicy"]

_SPEED = keys.EGO_FEATURES.index("speed")


class DrivingPolicy(TensorDictModuleBase):
    """Model plan → controller action.

    Args:
        model: a :class:`~dell_rl.modules.BaselineModel` or :class:`~dell_rl.modules.DeLLModel`.
        controller: the waypoint controller (default: :class:`dell_rl.control.WaypointController`).

    Reads ``obs/bev``, ``obs/objects``, ``obs/ego``; writes ``action`` (float32 ``[2]``),
    ``model/waypoints``, ``model/target_speed_logits`` and ``model/target_speed`` (m/s). The
    model may live on another device than the observations (``policy.to("cuda")``): they go to
    it for the forward, and the plan and action come back to the CPU for the controller.
    """

    privileged = False
    #: takes a batch of frames of different routes (the evaluation drives them in lockstep)
    batched = True

    def __init__(self, model: BaselineModel, controller: WaypointController | None = None) -> None:
        super().__init__()
        if not isinstance(model, BaselineModel):
            raise TypeError(
                f"DrivingPolicy needs a dell_rl.modules model, got {type(model).__name__}"
            )
        self.model = model
        self.controller = controller if controller is not None else WaypointController()
        self.in_keys = list(model.in_keys)
        self.out_keys = [
            keys.ACTION, keys.MODEL_WAYPOINTS, keys.MODEL_TARGET_SPEED_LOGITS,
            outputs.MODEL_TARGET_SPEED,
        ]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        seen = tensordict.select(*self.in_keys, strict=True)
        device = next(self.model.parameters()).device
        seen = seen.to(device) if seen.device != device else seen.clone(False)
        with self.model.planning():
            out = self.model(seen)
        waypoints = out.get(keys.MODEL_WAYPOINTS)
        speed_target = out.get(outputs.MODEL_TARGET_SPEED)
        ego_speed = tensordict.get(keys.OBS_EGO)[..., _SPEED]
        lead = waypoints.shape[:-2]
        wp = waypoints.reshape(-1, keys.NUM_WAYPOINTS, 2).float().cpu().numpy()
        ts = speed_target.reshape(-1).float().cpu().numpy()
        sp = ego_speed.reshape(-1).float().cpu().numpy()
        actions = np.stack(
            [self.controller(wp[i], target_speed=float(ts[i]), speed=float(sp[i]))
             for i in range(wp.shape[0])]
        ).astype(np.float32)
        action = torch.from_numpy(actions).reshape(*lead, 2)
        tensordict.set(keys.ACTION, action)
        for key in self.out_keys[1:]:
            tensordict.set(key, out.get(key).to(action.device))
        return tensordict

    def reset(self) -> None:
        """Nothing to reset (the controller is stateless); kept for the evaluation interface."""
