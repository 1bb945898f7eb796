"""Synthetic-but-structured driving frames for the learning checks (no simulator needed).

Every frame is a consistent little scene: the ego drives along a circular arc (curvature
``κ``) at speed ``v`` and accelerates, holds or brakes depending on an observable cue (a stop
line ahead and a red light, or a slower speed limit); the expert waypoints are the arc's path
(``keys.WAYPOINT_SPACING`` apart) and the target speed follows the cue,
the route target point lies on the arc, the BEV raster draws the road and the route along the
arc, a few agents stand on it (BEV footprints, object rows, boxes), and the semantic labels are
the BEV classes at stride 2. The plan is thus a function of the observation.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from dell_rl.data import keys

_C = {n: i for i, n in enumerate(keys.BEV_CHANNELS)}
_S = {n: i for i, n in enumerate(keys.BEV_SEMANTIC_CLASSES)}
_E = {n: i for i, n in enumerate(keys.EGO_FEATURES)}
_O = {n: i for i, n in enumerate(keys.OBJECT_FEATURES)}


def _arc(kappa: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    k = np.where(np.abs(kappa) < 1e-6, 1e-6, kappa)
    return np.sin(k * s) / k, (1.0 - np.cos(k * s)) / k


def make_frames(n: int = 256, seed: int = 0, spec: keys.ObservationSpec | None = None) -> TensorDict:
    """``n`` frames with every key of the contract's ``obs``, ``expert`` and ``aux`` groups."""
    spec = spec or keys.ObservationSpec()
    rng = np.random.default_rng(seed)
    size, res, behind = spec.bev_size, spec.bev_resolution, spec.bev_behind
    h = size // spec.semantic_stride
    m = spec.max_objects

    v = rng.uniform(3.0, 22.0, n)
    kappa = rng.uniform(-0.025, 0.025, n)
    mode = rng.integers(0, 3, n)  # 0 hold, 1 brake (red light ahead), 2 accelerate (faster limit)
    acc = np.select([mode == 1, mode == 2], [-3.0, 1.5], 0.0)
    s = (np.arange(keys.NUM_WAYPOINTS) + 1) * keys.WAYPOINT_SPACING
    wx, wy = _arc(kappa[:, None], np.broadcast_to(s, (n, keys.NUM_WAYPOINTS)))
    waypoints = np.stack([wx, wy], -1).astype(np.float32)
    target_speed = np.maximum(v + acc / 2.0, 0.0).astype(np.float32)  # the controller's gain is 2 /s

    ego = np.zeros((n, len(keys.EGO_FEATURES)), np.float32)
    tx, ty = _arc(kappa, np.full(n, 30.0))
    ego[:, _E["speed"]] = v
    ego[:, _E["target_x"]] = tx
    ego[:, _E["target_y"]] = ty
    ego[:, _E["speed_limit"]] = np.where(mode == 2, v + 8.0, v)
    ego[:, _E["next_speed_limit"]] = ego[:, _E["speed_limit"]]
    ego[:, _E["dist_next_speed_limit"]] = 100.0
    ego[:, _E["stop_dist"]] = np.where(mode == 1, 20.0, 100.0)
    ego[:, _E["light_red"]] = (mode == 1).astype(np.float32)

    # BEV: road band (±4 m) and route (±1.5 m) around the arc, stop line, agents
    xs = (size - 1 - np.arange(size) + 0.5) * res - behind
    ys = (size / 2.0 - np.arange(size) - 0.5) * res
    gx, gy = np.meshgrid(xs, ys, indexing="ij")  # [S, S]
    bev = np.zeros((n, len(keys.BEV_CHANNELS), size, size), np.float32)
    objects = np.zeros((n, m, len(keys.OBJECT_FEATURES)), np.float32)
    boxes = np.zeros((n, m, len(keys.BOX_FEATURES)), np.float32)
    mask = np.zeros((n, m), bool)
    for i in range(n):
        k = kappa[i] if abs(kappa[i]) > 1e-6 else 1e-6
        # signed lateral distance to the arc: distance to the circle of radius 1/k around (0, 1/k)
        lat = np.abs(np.hypot(gx, gy - 1.0 / k) - 1.0 / abs(k))
        ahead = gx > -behind
        bev[i, _C["drivable"]] = (lat < 4.0) & ahead
        bev[i, _C["route"]] = (lat < 1.5) & ahead
        bev[i, _C["lane_lines"]] = (np.abs(lat - 4.0) < 0.5) & ahead
        bev[i, _C["speed_limit"]] = bev[i, _C["drivable"]] * ego[i, _E["speed_limit"]] / 30.0
        if mode[i] == 1:
            sx, sy = _arc(np.array(k), np.array(20.0))
            bev[i, _C["stop"]] = (np.hypot(gx - sx, gy - sy) < 3.0) & (lat < 4.0)
        n_agents = int(rng.integers(0, 4))
        for j in range(n_agents):
            sa = rng.uniform(-10.0, 45.0)
            ax, ay = _arc(np.array(k), np.array(sa))
            yaw = float(k * sa)
            speed = rng.uniform(0.0, 15.0)
            c, sn = np.cos(yaw), np.sin(yaw)
            dx, dy = gx - ax, gy - ay
            along, across = dx * c + dy * sn, -dx * sn + dy * c
            foot = (np.abs(along) < 2.5) & (np.abs(across) < 1.0)
            bev[i, _C["vehicles"]][foot] = 1.0
            bev[i, _C["vehicle_speed"]][foot] = speed / 30.0
            objects[i, j] = (1.0, ax, ay, c, sn, speed * c, speed * sn, 5.0, 2.0, 0.0)
            boxes[i, j] = (ax, ay, 5.0, 2.0, yaw, speed, 0.0)
            mask[i, j] = True

    # semantic labels at stride 2 (later classes overwrite earlier ones)
    st = spec.semantic_stride
    sub = bev[:, :, st // 2 :: st, st // 2 :: st]
    sem = np.zeros((n, h, h), np.int64)
    sem[sub[:, _C["drivable"]] > 0.5] = _S["road"]
    sem[sub[:, _C["route"]] > 0.5] = _S["route"]
    sem[sub[:, _C["lane_lines"]] > 0.5] = _S["lane_line"]
    sem[sub[:, _C["stop"]] > 0.5] = _S["stop"]
    sem[sub[:, _C["vehicles"]] > 0.5] = _S["vehicle"]

    return TensorDict(
        {
            keys.OBS_BEV: torch.from_numpy(bev),
            keys.OBS_OBJECTS: torch.from_numpy(objects),
            keys.OBS_EGO: torch.from_numpy(ego),
            keys.EXPERT_WAYPOINTS: torch.from_numpy(waypoints),
            keys.EXPERT_TARGET_SPEED: torch.from_numpy(target_speed),
            keys.AUX_BEV_SEMANTIC: torch.from_numpy(sem),
            keys.AUX_BOXES: torch.from_numpy(boxes),
            keys.AUX_BOXES_MASK: torch.from_numpy(mask),
        },
        batch_size=[n],
    )
