"""Fast numpy observations: BEV raster, object list, ego features and the auxiliary labels.

The static layers of the BEV (drivable area, lane lines, route, speed limits) are drawn once
per episode into a world-frame raster; each step samples it on the rotated ego grid (a gather,
no drawing) and adds the dynamic layers: vehicles drawn in a small window around each one, and
active stop lines. No pandas, no rendering.

Raster convention: row 0 is the far end ahead of the ego, the last row is ``bev_behind`` metres
behind it; column 0 is the far left. The ego frame has x forward and y to the left.

Example:
    >>> import gymnasium as gym, numpy as np
    >>> import dell_rl
    >>> from dell_rl.data import keys
    >>> obs, _ = gym.make("dell/EmgBrake-v0").reset(seed=1)
    >>> obs["obs"]["bev"].shape == keys.ObservationSpec().shapes()[keys.OBS_BEV]
    True
"""

from __future__ import annotations

import numpy as np

from dell_rl.data import keys
from dell_rl.world.path import DASHED, NONE, Path
from dell_rl.world.regulations import RED, STOP_SIGN, YELLOW
from dell_rl.world.world import LANE_CAPTURE, World

_WORLD_RES = 0.5  # m per pixel of the per-episode world raster
_SPEED_SCALE = 30.0  # m/s that maps to 1.0 in the speed layers
_CLIP = 100.0  # m, the clip of distances in the ego features
_C = {name: i for i, name in enumerate(keys.BEV_CHANNELS)}
_SEM = {name: i for i, name in enumerate(keys.BEV_SEMANTIC_CLASSES)}


class StaticRaster:
    """World-frame raster of the episode's static layers."""

    LAYERS = ("drivable", "lane_lines", "route", "speed_limit")

    def __init__(self, lanes: list[Path], route: Path, margin: float = 60.0, line_width: float = _WORLD_RES):
        # a lane line is drawn ``line_width`` wide (the BEV pixel size) so that sampling the
        # raster at BEV pixel centres cannot step over it
        self.line_width = max(float(line_width), _WORLD_RES)
        pts = np.concatenate([p.points for p in lanes] + [route.points])
        self.origin = pts.min(axis=0) - margin
        size = np.ceil((pts.max(axis=0) + margin - self.origin) / _WORLD_RES).astype(int) + 1
        self.shape = (int(size[0]), int(size[1]))
        self.layers = np.zeros((len(self.LAYERS),) + self.shape, dtype=np.float32)
        for lane in lanes:
            self._strip(lane, 0, lane.width, lambda s: 1.0)
            self._strip(lane, 3, lane.width, lambda s, p=lane: p.speed_limit(s) / _SPEED_SCALE)
            for side, kind in zip((1.0, -1.0), lane.lines, strict=True):
                if kind != NONE:
                    self._line(lane, side * lane.width / 2.0, dashed=kind == DASHED)
        self._strip(route, 2, route.width * 0.9, lambda s: 1.0)

    def _index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ij = np.floor((xy - self.origin) / _WORLD_RES).astype(np.int64)
        return (np.minimum(np.maximum(ij[..., 0], 0), self.shape[0] - 1),
                np.minimum(np.maximum(ij[..., 1], 0), self.shape[1] - 1))

    def _strip(self, path: Path, layer: int, width: float, value) -> None:
        s = np.arange(0.0, path.length, _WORLD_RES / 2.0)[:, None]
        lat = np.arange(-width / 2.0, width / 2.0 + 1e-6, _WORLD_RES / 2.0)[None, :]
        i, j = self._index(path.position(s, lat))
        val = np.broadcast_to(np.asarray(value(s), dtype=np.float32), i.shape)
        self.layers[layer, i, j] = val

    def _line(self, path: Path, lat: float, dashed: bool) -> None:
        s = np.arange(0.0, path.length, _WORLD_RES / 2.0)
        if dashed:
            s = s[(s % 6.0) < 3.0]
        half = 0.49 * self.line_width
        offsets = np.linspace(-half, half, int(np.ceil(2.0 * half / (_WORLD_RES / 2.0))) + 1)
        i, j = self._index(path.position(s[:, None], lat + offsets[None, :]))
        self.layers[1, i, j] = 1.0

    def sample(self, xy: np.ndarray) -> np.ndarray:
        """Layer values at world points ``xy[..., 2]`` → ``[4, ...]``."""
        i, j = self._index(xy)
        # a flat take gathers the same values ~3x faster than layers[:, i, j]
        return self.layers.reshape(len(self.LAYERS), -1).take(i * self.shape[1] + j, axis=1)


class ObservationBuilder:
    """Builds the observation and auxiliary labels of the contract from a :class:`World`."""

    def __init__(self, spec: keys.ObservationSpec):
        self.spec = spec
        n, r = spec.bev_size, spec.bev_resolution
        rows = (n - 1 - np.arange(n) + 0.5) * r - spec.bev_behind  # x forward per row
        cols = (n / 2.0 - np.arange(n) - 0.5) * r  # y left per column
        self.grid = np.stack(np.meshgrid(rows, cols, indexing="ij"), axis=-1)  # [n, n, 2] ego frame
        self.x_range = (-spec.bev_behind, n * r - spec.bev_behind)
        self.y_half = n * r / 2.0
        half = int(np.ceil(3.2 / r)) + 1  # a vehicle fits in a (2·half+1)² window
        o = np.arange(-half, half + 1)
        self.window = np.stack(np.meshgrid(o, o, indexing="ij"), axis=-1).reshape(-1, 2)
        self.static: StaticRaster | None = None

    def reset(self, world: World) -> None:
        self.static = StaticRaster(world.lanes, world.route, line_width=self.spec.bev_resolution)

    # --- frames ------------------------------------------------------------------------------
    @staticmethod
    def to_ego(world: World, xy: np.ndarray) -> np.ndarray:
        ego = world.ego
        d = np.asarray(xy, dtype=np.float64) - ego.position
        c, s = np.cos(ego.heading), np.sin(ego.heading)
        out = np.empty(d.shape[:-1] + (2,))
        out[..., 0] = c * d[..., 0] + s * d[..., 1]
        out[..., 1] = -s * d[..., 0] + c * d[..., 1]
        return out

    def _to_world(self, world: World, local: np.ndarray) -> np.ndarray:
        ego = world.ego
        c, s = np.cos(ego.heading), np.sin(ego.heading)
        x, y = local[..., 0], local[..., 1]
        return np.stack([ego.position[0] + c * x - s * y, ego.position[1] + s * x + c * y], axis=-1)

    def _pixel(self, local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = self.spec.bev_resolution
        row = np.floor((self.x_range[1] - local[..., 0]) / r).astype(np.int64)
        col = np.floor((self.y_half - local[..., 1]) / r).astype(np.int64)
        return row, col

    # --- observation -------------------------------------------------------------------------
    def build(self, world: World) -> dict[tuple[str, str], np.ndarray]:
        bev = keys.encode_bev(self._bev(world))
        perceived = world.nearest_agents(self.spec.object_range, self.spec.max_objects)
        objects, boxes, mask = self._objects(world, perceived)
        return {
            keys.OBS_BEV: bev,
            keys.OBS_OBJECTS: objects,
            keys.OBS_EGO: self._ego(world, perceived),
            keys.AUX_BEV_SEMANTIC: self._semantic(bev),
            keys.AUX_BOXES: boxes,
            keys.AUX_BOXES_MASK: mask,
        }

    def _bev(self, world: World) -> np.ndarray:
        n = self.spec.bev_size
        bev = np.zeros((len(keys.BEV_CHANNELS), n, n), dtype=np.float32)
        static = self.static.sample(self._to_world(world, self.grid))
        bev[_C["drivable"]] = static[0]
        bev[_C["lane_lines"]] = static[1]
        bev[_C["route"]] = static[2]
        bev[_C["speed_limit"]] = static[3]
        self._draw_vehicles(world, bev)
        self._draw_stops(world, bev)
        return bev

    def _draw_vehicles(self, world: World, bev: np.ndarray) -> None:
        if not world.agents:
            return
        r = self.spec.bev_resolution
        pos = np.array([a.position for a in world.agents])
        local = self.to_ego(world, pos)
        near = (local[:, 0] > self.x_range[0] - 4) & (local[:, 0] < self.x_range[1] + 4) & (np.abs(local[:, 1]) < self.y_half + 4)
        idx = np.nonzero(near)[0]
        if not len(idx):
            return
        agents = [world.agents[i] for i in idx]
        rel_head = np.array([a.heading for a in agents]) - world.ego.heading
        half = np.array([[a.LENGTH / 2.0, a.WIDTH / 2.0] for a in agents])
        speed = np.array([a.speed for a in agents], dtype=np.float32) / _SPEED_SCALE
        row0, col0 = self._pixel(local[idx])
        rows = row0[:, None] + self.window[None, :, 0]
        cols = col0[:, None] + self.window[None, :, 1]
        # centre of each candidate pixel, ego frame, then in the agent's frame
        px = self.x_range[1] - (rows + 0.5) * r
        py = self.y_half - (cols + 0.5) * r
        dx, dy = px - local[idx, 0:1], py - local[idx, 1:2]
        c, s = np.cos(rel_head)[:, None], np.sin(rel_head)[:, None]
        u, v = c * dx + s * dy, -s * dx + c * dy
        n = self.spec.bev_size
        inside = (np.abs(u) <= half[:, 0:1] + r / 2) & (np.abs(v) <= half[:, 1:2] + r / 2)
        inside &= (rows >= 0) & (rows < n) & (cols >= 0) & (cols < n)
        a_i, p_i = np.nonzero(inside)
        bev[_C["vehicles"], rows[a_i, p_i], cols[a_i, p_i]] = 1.0
        bev[_C["vehicle_speed"], rows[a_i, p_i], cols[a_i, p_i]] = speed[a_i]

    def _draw_stops(self, world: World, bev: np.ndarray) -> None:
        n = self.spec.bev_size
        for line in world.stop_lines:
            if not line.active(world.time, world.served(line)):
                continue
            lat = np.linspace(-line.path.width / 2.0, line.path.width / 2.0, 9)
            s = line.s + np.array([-0.5, 0.0, 0.5])
            pts = line.path.position(s[:, None], lat[None, :])
            row, col = self._pixel(self.to_ego(world, pts))
            ok = (row >= 0) & (row < n) & (col >= 0) & (col < n)
            bev[_C["stop"], row[ok], col[ok]] = 1.0

    def _objects(self, world: World, order: list[int]):
        m = self.spec.max_objects
        objects = np.zeros((m, len(keys.OBJECT_FEATURES)), dtype=np.float32)
        boxes = np.zeros((m, len(keys.BOX_FEATURES)), dtype=np.float32)
        mask = np.zeros((m,), dtype=bool)
        if not world.agents:
            return objects, boxes, mask
        pos = np.array([a.position for a in world.agents])
        local = self.to_ego(world, pos)
        ego_h = world.ego.heading
        for row, i in enumerate(order):
            a = world.agents[i]
            yaw = float(np.arctan2(np.sin(a.heading - ego_h), np.cos(a.heading - ego_h)))
            vx, vy = a.speed * np.cos(yaw), a.speed * np.sin(yaw)
            static = float(a.static)
            objects[row] = (1.0, local[i, 0], local[i, 1], np.cos(yaw), np.sin(yaw), vx, vy, a.LENGTH, a.WIDTH, static)
            boxes[row] = (local[i, 0], local[i, 1], a.LENGTH, a.WIDTH, yaw, a.speed, static)
            mask[row] = True
        return objects, boxes, mask

    def _ego(self, world: World, perceived: list[int]) -> np.ndarray:
        ego, route = world.ego, world.route
        front = world.route_s + ego.LENGTH / 2.0
        target = route.position(min(world.route_s + 30.0, route.length))
        tx, ty = self.to_ego(world, target)
        limit = float(route.speed_limit(front))
        v_next, d_next = route.next_speed_limit(front)
        feats = dict.fromkeys(keys.EGO_FEATURES, 0.0)
        feats.update(
            speed=ego.speed, target_x=tx, target_y=ty, speed_limit=limit,
            next_speed_limit=v_next, dist_next_speed_limit=min(d_next, _CLIP), stop_dist=_CLIP,
        )
        ahead = [ln for ln in world.stop_lines if ln.path is route and ln.s >= front - 0.5]
        if ahead:
            line = min(ahead, key=lambda ln: ln.s)
            feats["stop_dist"] = min(line.s - front, _CLIP)
            if line.kind == STOP_SIGN:
                feats["stop_sign"] = float(not world.served(line))
            else:
                state = line.light.state(world.time)
                feats["light_red" if state == RED else "light_yellow" if state == YELLOW else "light_green"] = 1.0
        feats["must_yield"] = float(any(front < gw.s_line + 0.5 and gw.s_line - front < _CLIP for gw in world.give_ways))
        feats.update(self._yield(world, perceived, front))
        feats.update(self._by_lane(world, perceived))
        centre = self.to_ego(world, route.position(world.route_s + keys.ROUTE_ARCS))
        feats.update(zip(keys.ROUTE_FEATURES, centre.reshape(-1).tolist(), strict=True))
        return np.array([feats[k] for k in keys.EGO_FEATURES], dtype=np.float32)

    @staticmethod
    def _yield(world: World, perceived: list[int], front: float) -> dict[str, float]:
        """:data:`~dell_rl.data.keys.YIELD_FEATURES`: the next give-way line ahead on the route;
        among the perceived, moving priority vehicles not yet through a conflict (of any
        give-way line) that the ego has not driven through, the first to arrive there (when it
        arrives, when its rear leaves) and the second (when it arrives: the gap the ego may
        take behind the first), at constant speed, at least 1 m/s, as the expert predicts them."""
        ahead = [gw.s_line - front for gw in world.give_ways if front < gw.s_line + 0.5]
        times = []
        rear_of_ego = front - world.ego.LENGTH
        for gw in world.give_ways:
            for c in gw.conflicts:
                if rear_of_ego > c.s_out:
                    continue  # the whole ego is through this conflict
                for i in perceived:
                    a = world.agents[i]
                    if a.path is not c.path or a.static or a.s - a.LENGTH / 2.0 > c.p_out:
                        continue
                    v = max(a.speed, 1.0)
                    times.append((max(0.0, (c.p_in - a.s - a.LENGTH / 2.0) / v), (c.p_out - a.s + a.LENGTH / 2.0) / v))
        times.sort()
        times += [(keys.YIELD_ETA_CLIP, keys.YIELD_ETA_CLIP)] * 2
        (eta, clear), (next_eta, _) = ((min(a, keys.YIELD_ETA_CLIP), min(b, keys.YIELD_ETA_CLIP)) for a, b in times[:2])
        return {"yield_dist": float(min(max(min(ahead, default=_CLIP), 0.0), _CLIP)),
                "yield_eta": float(eta), "yield_clear": float(clear), "yield_next_eta": float(next_eta)}

    def _by_lane(self, world: World, perceived: list[int]) -> dict[str, float]:
        """:data:`~dell_rl.data.keys.NEIGHBOUR_FEATURES`: leader and follower of the ego's lane
        and of the nearest drivable lane on each side, among the perceived agents (the object
        list's set), measured along each lane."""
        ego = world.ego
        agents = [world.agents[i] for i in perceived]
        pos = np.array([ego.position] + [a.position for a in agents], dtype=np.float64)
        heading = np.array([ego.heading] + [a.heading for a in agents])
        speed = np.array([ego.speed] + [a.speed for a in agents])
        half = np.array([ego.LENGTH] + [a.LENGTH for a in agents]) / 2.0
        lanes = []
        for spec in world.ego_paths:
            path = spec.path
            s, lat = path.project(pos)
            if not (abs(lat[0]) < 1.5 * path.width + 0.5 and -5.0 < s[0] < path.length):
                continue  # not reachable from here
            side = float(self.to_ego(world, path.position(s[0]))[1])
            along = speed[1:] * np.cos(heading[1:] - path.heading(s[1:])) if len(agents) else np.zeros(0)
            lanes.append((abs(float(lat[0])), side, s, lat, along))
        out = dict.fromkeys(keys.NEIGHBOUR_FEATURES, 0.0)
        if not lanes:
            return out
        lanes.sort(key=lambda ln: ln[0])
        own, others = lanes[0], lanes[1:]
        self._gaps(out, "", own, half, behind=False)
        for name, sign in (("left", 1.0), ("right", -1.0)):
            beside = [ln for ln in others if sign * (ln[1] - own[1]) > 1.0]
            if beside:
                out[f"{name}_lane"] = 1.0
                self._gaps(out, f"{name}_", beside[0], half, behind=True)
        return out

    @staticmethod
    def _gaps(out: dict, prefix: str, lane, half: np.ndarray, behind: bool) -> None:
        _, _, s, lat, along = lane
        on = np.abs(lat[1:]) < LANE_CAPTURE
        rel = s[1:] - s[0]
        gap = np.abs(rel) - half[1:] - half[0]
        for where, mask in (("lead", on & (rel > 0)), ("rear", on & (rel <= 0))):
            if where == "rear" and not behind:
                continue
            if mask.any():
                k = int(np.where(mask, np.abs(rel), np.inf).argmin())
                out[f"{prefix}{where}_gap"] = float(min(max(gap[k], 0.0), _CLIP))
                out[f"{prefix}{where}_speed"] = float(along[k])
            else:
                out[f"{prefix}{where}_gap"] = _CLIP

    def _semantic(self, bev: np.ndarray) -> np.ndarray:
        k = self.spec.semantic_stride
        n = self.spec.bev_size // k
        pooled = bev[:, 0 : n * k : k, 0 : n * k : k].copy()  # max-pool k×k by strided maxima
        for di in range(k):
            for dj in range(k):
                if di or dj:
                    np.maximum(pooled, bev[:, di : n * k : k, dj : n * k : k], out=pooled)
        sem = np.zeros((n, n), dtype=np.uint8)
        sem[pooled[_C["drivable"]] > 0] = _SEM["road"]
        sem[pooled[_C["route"]] > 0] = _SEM["route"]
        sem[pooled[_C["lane_lines"]] > 0] = _SEM["lane_line"]
        sem[pooled[_C["stop"]] > 0] = _SEM["stop"]
        sem[pooled[_C["vehicles"]] > 0] = _SEM["vehicle"]
        return sem
