"""The ego vehicle on a real World: highway-env's lane bookkeeping, found when it is read."""

import numpy as np

from tests.world.test_agents import small_world


def test_lane_is_the_closest_lane_of_the_pose_after_each_frame():
    world, lanes = small_world()
    ego, network = world.ego, world.road.network
    seen = set()
    for t in range(60):  # steer right, across into the other lane
        world.step(np.array([1.5, -0.1]))
        if t % 3:
            continue  # unread frames: the search waits for the next read
        expected = network.get_closest_lane_index(ego.position, ego.heading)
        assert ego.lane_index == expected
        assert ego.lane is network.get_lane(expected)
        seen.add(expected)
    assert len(seen) == 2, "the manoeuvre should cross from one lane into the other"


def test_a_lane_set_by_hand_holds_until_the_next_frame():
    world, lanes = small_world()
    ego, network = world.ego, world.road.network
    world.step(np.zeros(2))
    other = lanes[0].lane_indices[0]
    assert ego.lane_index != other
    ego.lane_index = other
    assert ego.lane_index == other
    assert ego.lane is network.get_lane(network.get_closest_lane_index(ego.position, ego.heading))
    world.step(np.zeros(2))
    assert ego.lane_index == network.get_closest_lane_index(ego.position, ego.heading)
