"""The observation of the TensorDict contract: shapes, dtypes, ranges and agreement with the world."""

import numpy as np
import pytest
from env_helpers import expert_action, flat_obs, make

from dell_rl.data import keys
from dell_rl.world.regulations import LIGHT, STOP_SIGN

EGO = {name: i for i, name in enumerate(keys.EGO_FEATURES)}
OBJ = {name: i for i, name in enumerate(keys.OBJECT_FEATURES)}
VEHICLES = keys.BEV_CHANNELS.index("vehicles")
VEHICLE_SPEED = keys.BEV_CHANNELS.index("vehicle_speed")
STOP = keys.BEV_CHANNELS.index("stop")


def pixel(spec: keys.ObservationSpec, x, y):
    """Ego-frame point → (row, col), the convention documented in ``dell_rl.envs.observation``:
    row 0 is the far end ahead, the last row ``bev_behind`` m behind the ego; column 0 is the
    far left (y left)."""
    n, r = spec.bev_size, spec.bev_resolution
    row = np.floor((n * r - spec.bev_behind - np.asarray(x)) / r).astype(int)
    col = np.floor((n * r / 2.0 - np.asarray(y)) / r).astype(int)
    return row, col


def frames(ability, seed, steps, config=None):
    """(observation, env) after each of ``steps`` expert steps (including the reset frame)."""
    env = make(ability, config)
    obs, _ = env.reset(seed=seed)
    yield flat_obs(obs), env.unwrapped
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(expert_action(obs))
        yield flat_obs(obs), env.unwrapped
        if terminated or truncated:
            return


class TestLayout:
    def test_shapes_and_dtypes(self, ability):
        spec = keys.ObservationSpec()
        for obs, _ in frames(ability, seed=0, steps=3):
            assert obs.keys() == spec.shapes().keys()
            for key, shape in spec.shapes().items():
                assert obs[key].shape == shape, key
                assert obs[key].dtype == spec.dtypes()[key], key

    def test_ranges(self, ability):
        for obs, _ in frames(ability, seed=2, steps=20):
            assert obs[keys.OBS_BEV].dtype == np.uint8
            bev = obs[keys.OBS_BEV] / keys.BEV_SCALE
            assert bev.min() >= 0.0 and bev.max() <= 1.0
            sem = obs[keys.AUX_BEV_SEMANTIC]
            assert sem.min() >= 0 and sem.max() < len(keys.BEV_SEMANTIC_CLASSES)
            assert obs[keys.EXPERT_TARGET_SPEED].dtype == np.float32 and float(obs[keys.EXPERT_TARGET_SPEED]) >= 0.0
            for key in (keys.OBS_OBJECTS, keys.OBS_EGO, keys.EXPERT_WAYPOINTS, keys.AUX_BOXES):
                assert np.isfinite(obs[key]).all(), key

    def test_static_layers_present(self, ability):
        obs, _ = next(frames(ability, seed=0, steps=0))
        bev = obs[keys.OBS_BEV] / keys.BEV_SCALE
        for name in ("drivable", "lane_lines", "route", "speed_limit"):
            assert bev[keys.BEV_CHANNELS.index(name)].any(), name
        # the ego stands on its route: the pixels just around the ego are route and drivable
        spec = keys.ObservationSpec()
        row, col = pixel(spec, 0.0, 0.0)
        assert bev[keys.BEV_CHANNELS.index("route"), row, col] == 1.0
        assert bev[keys.BEV_CHANNELS.index("drivable"), row, col] == 1.0

    def test_custom_sizes(self):
        config = {"observation": {"bev_size": 32, "max_objects": 8, "semantic_stride": 4}}
        spec = keys.ObservationSpec(bev_size=32, max_objects=8, semantic_stride=4)
        env = make("EmgBrake", config)
        space = env.observation_space
        for obs, _ in frames("EmgBrake", seed=0, steps=2, config=config):
            for key, shape in spec.shapes().items():
                assert obs[key].shape == shape, key
                assert space[key[0]][key[1]].shape == shape, key
        assert spec.shapes()[keys.OBS_BEV] == (len(keys.BEV_CHANNELS), 32, 32)
        assert spec.shapes()[keys.AUX_BEV_SEMANTIC] == (8, 8)


class TestObjects:
    def test_mask_matches_present(self, ability):
        for obs, _ in frames(ability, seed=1, steps=10):
            np.testing.assert_array_equal(obs[keys.AUX_BOXES_MASK], obs[keys.OBS_OBJECTS][:, 0] > 0)

    def test_objects_match_world(self, ability):
        for obs, env in frames(ability, seed=3, steps=5):
            world = env.world
            objects = obs[keys.OBS_OBJECTS][obs[keys.AUX_BOXES_MASK]]
            local = env.obs_builder.to_ego(world, np.array([a.position for a in world.agents]).reshape(-1, 2))
            dist = np.linalg.norm(local, axis=1)
            # the nearest agents, nearest first
            spec = keys.ObservationSpec()
            assert len(objects) == min(spec.max_objects, int((dist < spec.object_range).sum()))
            np.testing.assert_allclose(np.linalg.norm(objects[:, 1:3], axis=1), np.sort(dist)[: len(objects)], atol=1e-4)
            for row in objects:
                i = int(np.argmin(np.linalg.norm(local - row[1:3], axis=1)))
                agent = world.agents[i]
                assert np.hypot(row[OBJ["vx"]], row[OBJ["vy"]]) == pytest.approx(agent.speed, abs=1e-4)
                assert row[OBJ["length"]] == pytest.approx(agent.LENGTH)
                assert row[OBJ["static"]] == float(agent.static)
                assert row[OBJ["cos_yaw"]] ** 2 + row[OBJ["sin_yaw"]] ** 2 == pytest.approx(1.0, abs=1e-5)
            boxes = obs[keys.AUX_BOXES][obs[keys.AUX_BOXES_MASK]]
            np.testing.assert_allclose(boxes[:, :2], objects[:, 1:3])
            np.testing.assert_allclose(np.cos(boxes[:, 4]), objects[:, OBJ["cos_yaw"]], atol=1e-5)

    def test_vehicle_layer_lights_up_at_objects(self, ability):
        spec = keys.ObservationSpec()
        seen = 0
        every_frame = (f for seed in (2, 3, 4) for f in frames(ability, seed=seed, steps=60))
        for obs, env in every_frame:
            bev = obs[keys.OBS_BEV] / keys.BEV_SCALE
            objects = obs[keys.OBS_OBJECTS][obs[keys.AUX_BOXES_MASK]]
            row, col = pixel(spec, objects[:, 1], objects[:, 2])
            inside = (row >= 0) & (row < spec.bev_size) & (col >= 0) & (col < spec.bev_size)
            assert (bev[VEHICLES, row[inside], col[inside]] == 1.0).all()
            seen += int(inside.sum())
            # and nowhere far from an agent
            lit_r, lit_c = np.nonzero(bev[VEHICLES])
            if len(lit_r):
                r = spec.bev_resolution
                px = spec.bev_size * r - spec.bev_behind - (lit_r + 0.5) * r
                py = spec.bev_size * r / 2.0 - (lit_c + 0.5) * r
                local = env.obs_builder.to_ego(env.world, np.array([a.position for a in env.world.agents]))
                d = np.linalg.norm(np.stack([px, py], 1)[:, None] - local[None], axis=-1).min(axis=1)
                assert d.max() < np.hypot(5.0, 2.0) / 2.0 + r
            assert (bev[VEHICLE_SPEED] > 0).sum() <= (bev[VEHICLES] > 0).sum()
        assert seen > 0, "no object inside the BEV in 3 routes of 60 steps"

    def test_semantic_marks_vehicles(self):
        spec = keys.ObservationSpec()
        k = spec.semantic_stride
        vehicle = keys.BEV_SEMANTIC_CLASSES.index("vehicle")
        seen = 0
        for obs, _ in frames("EmgBrake", seed=1, steps=10):
            objects = obs[keys.OBS_OBJECTS][obs[keys.AUX_BOXES_MASK]]
            row, col = pixel(spec, objects[:, 1], objects[:, 2])
            inside = (row >= 0) & (row < spec.bev_size) & (col >= 0) & (col < spec.bev_size)
            sem = obs[keys.AUX_BEV_SEMANTIC]
            assert (sem[row[inside] // k, col[inside] // k] == vehicle).all()
            assert ((sem == vehicle) == (obs[keys.OBS_BEV][VEHICLES].reshape(sem.shape[0], k, sem.shape[1], k).max(axis=(1, 3)) > 0)).all()
            seen += int(inside.sum())
        assert seen > 0


class TestEgoFeatures:
    def test_speed_and_target(self, ability):
        for obs, env in frames(ability, seed=0, steps=10):
            ego = obs[keys.OBS_EGO]
            assert ego[EGO["speed"]] == pytest.approx(env.world.ego.speed, abs=1e-4)
            assert ego[EGO["target_x"]] > 0.0  # the route target lies ahead
            limit = float(env.world.route.speed_limit(env.world.route_s + env.world.ego.LENGTH / 2.0))
            assert ego[EGO["speed_limit"]] == pytest.approx(limit, abs=1e-4)

    def test_must_yield_on_give_way(self):
        obs, _ = next(frames("GiveWay", seed=0, steps=0))
        assert obs[keys.OBS_EGO][EGO["must_yield"]] == 1.0
        obs, _ = next(frames("EmgBrake", seed=0, steps=0))
        assert obs[keys.OBS_EGO][EGO["must_yield"]] == 0.0
        assert obs[keys.OBS_EGO][EGO["yield_dist"]] == 100.0
        assert obs[keys.OBS_EGO][EGO["yield_eta"]] == obs[keys.OBS_EGO][EGO["yield_clear"]] == keys.YIELD_ETA_CLIP

    def test_yield_features_count_down_to_the_line_and_time_the_priority_traffic(self):
        """GiveWay: ``yield_dist`` is the give-way line's distance from the ego's front while it
        lies ahead; the times are ordered (first arrival, its clearing, the second arrival), within
        the clip, and at the clip while no priority vehicle is perceived."""
        seen_eta = []
        for obs, env in frames("GiveWay", seed=0, steps=60):
            ego, world = obs[keys.OBS_EGO], env.world
            (gw,) = world.give_ways
            front = world.route_s + world.ego.LENGTH / 2.0
            if front < gw.s_line + 0.5:
                assert ego[EGO["yield_dist"]] == pytest.approx(max(0.0, min(gw.s_line - front, 100.0)), abs=1e-3)
            else:
                assert ego[EGO["yield_dist"]] == 100.0
            assert 0.0 <= ego[EGO["yield_eta"]] <= ego[EGO["yield_clear"]] <= keys.YIELD_ETA_CLIP
            assert ego[EGO["yield_eta"]] <= ego[EGO["yield_next_eta"]] <= keys.YIELD_ETA_CLIP
            seen_eta.append(float(ego[EGO["yield_eta"]]))
            perceived = world.nearest_agents(env.obs_builder.spec.object_range, env.obs_builder.spec.max_objects)
            on_conflict = [world.agents[i] for i in perceived for c in gw.conflicts if world.agents[i].path is c.path]
            if not on_conflict:
                assert ego[EGO["yield_eta"]] == keys.YIELD_ETA_CLIP
        assert min(seen_eta) < keys.YIELD_ETA_CLIP  # priority traffic comes on this route

    def test_stop_sign(self):
        """TSign seed 0 has a stop sign: flagged until served, distance counts down to it,
        and the BEV shows the stop line while it is unserved and in view."""
        flags, dists, stop_pixels = [], [], []
        for obs, env in frames("TSign", seed=0, steps=400):
            assert env.world.stop_lines[0].kind == STOP_SIGN
            ego = obs[keys.OBS_EGO]
            line = env.world.stop_lines[0]
            front = env.world.route_s + env.world.ego.LENGTH / 2.0
            if line.s < front - 0.5:
                break
            flags.append(ego[EGO["stop_sign"]])
            dists.append(ego[EGO["stop_dist"]])
            assert ego[EGO["stop_dist"]] == pytest.approx(min(line.s - front, 100.0), abs=1e-3)
            assert ego[[EGO["light_red"], EGO["light_yellow"], EGO["light_green"]]].sum() == 0.0
            in_view = line.s - front < 40.0
            if in_view:
                stop_pixels.append((obs[keys.OBS_BEV][STOP] > 0).any() == bool(flags[-1]))
        assert flags[0] == 1.0 and flags[-1] == 0.0, "the stop sign was never served"
        assert dists[0] == 100.0 and min(dists) < 6.0
        assert stop_pixels and all(stop_pixels)

    def test_traffic_light(self):
        """TSign seed 1 has a traffic light: the one-hot light state follows the light."""
        states = set()
        for obs, env in frames("TSign", seed=1, steps=400):
            line = env.world.stop_lines[0]
            assert line.kind == LIGHT
            front = env.world.route_s + env.world.ego.LENGTH / 2.0
            if line.s < front - 0.5:
                break
            ego = obs[keys.OBS_EGO]
            onehot = ego[[EGO["light_red"], EGO["light_yellow"], EGO["light_green"]]]
            state = line.light.state(env.world.time)
            assert onehot.tolist() == [float(state == s) for s in ("red", "yellow", "green")]
            assert ego[EGO["stop_sign"]] == 0.0
            states.add(state)
        assert len(states) >= 2


class TestTrafficByLane:
    """``obs/ego``'s NEIGHBOUR_FEATURES (contract 5) against the object list, on the straight
    three-lane EmgBrake road (lanes 4 m apart, ego frame aligned with the lanes)."""

    @staticmethod
    def _nearest(obj, ego_len, lane_y, ahead):
        on = (obj[:, 0] > 0.5) & (np.abs(obj[:, 2] - lane_y) < 2.8) & ((obj[:, 1] > 0) if ahead else (obj[:, 1] <= 0))
        if not on.any():
            return None
        k = int(np.where(on, np.abs(obj[:, 1]), np.inf).argmin())
        return abs(obj[k, 1]) - (obj[k, 7] + ego_len) / 2.0, obj[k, 5]

    def test_gaps_and_speeds_match_the_object_list(self):
        checked = 0
        for seed in range(6):
            for t, (obs, env) in enumerate(frames("EmgBrake", seed=seed, steps=60)):
                if t % 10:
                    continue
                ego, obj = obs[keys.OBS_EGO], obs[keys.OBS_OBJECTS]
                if abs(env.world.ego.heading) > 0.02:
                    continue  # mid lane change: the ego frame is not the lanes' frame
                for prefix, lane_y, flag in (("", 0.0, None), ("left_", 4.0, "left_lane"), ("right_", -4.0, "right_lane")):
                    if flag is not None and ego[EGO[flag]] == 0.0:
                        continue
                    for where, ahead in (("lead", True), ("rear", False)):
                        if prefix == "" and not ahead:
                            continue
                        near = self._nearest(obj, env.world.ego.LENGTH, lane_y, ahead)
                        gap = ego[EGO[f"{prefix}{where}_gap"]]
                        if near is None:
                            assert gap == 100.0
                        elif near[0] < 99.0:
                            assert gap == pytest.approx(max(near[0], 0.0), abs=0.6), (seed, t, prefix, where)
                            assert ego[EGO[f"{prefix}{where}_speed"]] == pytest.approx(near[1], abs=0.3)
                            checked += 1
        assert checked > 20

    def test_lane_flags_say_which_sides_have_a_lane(self):
        seen = set()
        for seed in range(12):
            obs, env = next(frames("EmgBrake", seed=seed, steps=0))
            ego = obs[keys.OBS_EGO]
            route = env.world.route
            others = [p.path for p in env.world.ego_paths if p.path is not route]
            ys = [float(np.asarray(p.project(np.asarray(route.position(env.world.route_s))[None]))[1][0]) for p in others]
            left, right = any(y < -1.0 for y in ys), any(y > 1.0 for y in ys)  # the route lies right of a left lane
            assert (ego[EGO["left_lane"]], ego[EGO["right_lane"]]) in {(1.0, 1.0), (1.0, 0.0), (0.0, 1.0)}
            assert ego[EGO["left_lane"]] + ego[EGO["right_lane"]] == float(left) + float(right)
            seen.add((ego[EGO["left_lane"]], ego[EGO["right_lane"]]))
            for side in ("left", "right"):
                if ego[EGO[f"{side}_lane"]] == 0.0:
                    assert all(ego[EGO[f"{side}_{w}"]] == 0.0 for w in ("lead_gap", "lead_speed", "rear_gap", "rear_speed"))
        assert len(seen) == 3  # centre lane and both edges occur

    @pytest.mark.parametrize("ability", ["TSign", "GiveWay"])
    def test_single_lane_routes_have_no_side_lanes(self, ability):
        for obs, _ in frames(ability, seed=1, steps=30):
            ego = obs[keys.OBS_EGO]
            assert ego[EGO["left_lane"]] == 0.0 and ego[EGO["right_lane"]] == 0.0

    def test_a_blockage_is_the_lead_at_standstill(self):
        for seed in range(20):
            env = make("EmgBrake")
            obs, _ = env.reset(seed=seed)
            static = [a for a in env.unwrapped.world.agents if a.static]
            if not static:
                continue
            ego = obs["obs"]["ego"]
            w = env.unwrapped.world
            gap = float(np.linalg.norm(static[0].position - w.ego.position)) - (static[0].LENGTH + w.ego.LENGTH) / 2.0
            if gap < 100.0:
                assert ego[EGO["lead_gap"]] == pytest.approx(gap, abs=0.3) and ego[EGO["lead_speed"]] == 0.0
            return
        pytest.fail("no blocked EmgBrake route in seeds 0-19")


@pytest.mark.parametrize("seed", [0, 2])  # a roundabout, a right turn at a crossroads
def test_route_features_are_the_route_and_the_path_the_expert_follows_on_it(seed):
    """``obs/ego``'s ROUTE_FEATURES (contract 7): the route's centreline at ROUTE_ARCS from the
    ego's projection, in the ego frame; through a GiveWay junction the expert's waypoints lie
    on the route-frame "stay" anchor (the route with the ego's small offset decaying)."""
    import torch

    from dell_rl.modules.heads import route_anchors, route_points

    worst = 0.0
    for obs, env in frames("GiveWay", seed, 400):
        world = env.world
        ego = obs[keys.OBS_EGO]
        route = route_points(torch.as_tensor(ego))
        expected = env.obs_builder.to_ego(world, world.route.position(world.route_s + keys.ROUTE_ARCS))
        np.testing.assert_allclose(route.numpy(), expected, atol=1e-3)
        assert np.allclose(np.linalg.norm(np.diff(route.numpy(), axis=0), axis=-1), keys.WAYPOINT_SPACING, atol=0.3)
        stay = route_anchors(route[None], 1)[0, 0].numpy()
        worst = max(worst, float(np.abs(stay - obs[keys.EXPERT_WAYPOINTS]).max()))
    assert worst < 0.3
