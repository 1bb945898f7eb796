"""Random observations of the key contract, for the module tests."""

import torch
from tensordict import TensorDict

from dell_rl.data import keys


def random_obs(*batch: int, seed: int = 0) -> TensorDict:
    """Observation keys of the contract, random, with a few present objects."""
    g = torch.Generator().manual_seed(seed)
    spec = keys.ObservationSpec()
    shapes = spec.shapes()
    td = TensorDict({}, batch_size=list(batch))
    for key in (keys.OBS_BEV, keys.OBS_OBJECTS, keys.OBS_EGO):
        td.set(key, torch.rand(*batch, *shapes[key], generator=g))
    objects = td.get(keys.OBS_OBJECTS)
    objects[..., 0] = (objects[..., 0] > 0.5).float()
    objects[..., 1:3] = objects[..., 1:3] * 60 - 20
    ego = td.get(keys.OBS_EGO)
    ego[..., 0] *= 25.0
    # the route's centreline: an arc of random curvature (|1/R| < 1/15 m), the ego beside it
    arcs = torch.as_tensor(keys.ROUTE_ARCS, dtype=torch.float32)
    curvature = (torch.rand(*batch, 1, generator=g) - 0.5) / 7.5
    heading = curvature * arcs
    step = torch.stack([torch.cos(heading), torch.sin(heading)], -1) * keys.WAYPOINT_SPACING
    route = torch.cat([torch.zeros(*batch, 1, 2), step[..., :-1, :].cumsum(-2)], -2)
    route[..., 1] += torch.rand(*batch, 1, generator=g) - 0.5
    i = keys.EGO_FEATURES.index(keys.ROUTE_FEATURES[0])
    ego[..., i:] = route.reshape(*batch, -1)
    return td
