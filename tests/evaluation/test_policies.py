"""The policy interface: action / plan outputs, the expert policies, the registry."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from dell_rl.control import WaypointController
from dell_rl.data import keys
from dell_rl.evaluation import (
    MODEL_TARGET_SPEED,
    ExpertPlanPolicy,
    ExpertPolicy,
    available_policies,
    expected_speed,
    make_policy,
    policy_action,
    register_policy,
)


def straight():
    return torch.stack([torch.arange(1.0, 11.0) * 2.5, torch.zeros(10)], dim=1)


def left_curve():
    x = torch.arange(1.0, 11.0) * 2.5
    return torch.stack([x, 0.02 * x**2], dim=1)


class TestPolicyAction:
    def test_action_passes_through(self):
        out = TensorDict({"action": torch.tensor([1.5, -0.2])}, [])
        np.testing.assert_allclose(policy_action(out, speed=3.0), [1.5, -0.2], rtol=1e-6)

    def test_action_wins_over_plan(self):
        out = TensorDict({"action": torch.tensor([0.0, 0.0]),
                          "model": {"waypoints": left_curve(), "target_speed": torch.tensor(20.0)}}, [])
        assert policy_action(out, speed=3.0).tolist() == [0.0, 0.0]

    def test_float_speed_plan_matches_controller(self):
        wp = left_curve()
        out = TensorDict({"model": {"waypoints": wp, "target_speed": torch.tensor(12.0)}}, [])
        expected = WaypointController()(wp.numpy(), target_speed=12.0, speed=8.0)
        np.testing.assert_allclose(policy_action(out, speed=8.0), expected)
        assert policy_action(out, speed=8.0)[1] > 0  # steers left into the curve

    def test_logits_plan_uses_probability_weighted_speed(self):
        logits = torch.full((keys.NUM_SPEED_CLASSES,), -1e4)
        logits[keys.speed_to_class(6.0)] = 0.0
        logits[keys.speed_to_class(12.0)] = 0.0
        out = TensorDict({"model": {"waypoints": straight(), "target_speed_logits": logits}}, [])
        expected = WaypointController()(straight().numpy(), target_speed=9.0, speed=5.0)
        np.testing.assert_allclose(policy_action(out, speed=5.0), expected, rtol=1e-5)

    def test_float_speed_wins_over_logits(self):
        logits = torch.zeros(keys.NUM_SPEED_CLASSES)
        out = TensorDict({"model": {"waypoints": straight(), "target_speed_logits": logits,
                                    "target_speed": torch.tensor(0.0)}}, [])
        assert policy_action(out, speed=0.0)[0] < 0  # holds the standstill

    def test_expected_speed(self):
        logits = torch.zeros(keys.NUM_SPEED_CLASSES)
        assert expected_speed(logits) == pytest.approx(float(keys.TARGET_SPEED_CLASSES.mean()))
        with pytest.raises(ValueError, match="entries"):
            expected_speed(torch.zeros(3))

    @pytest.mark.parametrize(
        "out, match",
        [
            (TensorDict({"foo": torch.zeros(2)}, []), "neither 'action' nor a plan"),
            (TensorDict({"action": torch.zeros(3)}, []), r"shape \(2,\)"),
            (TensorDict({"model": {"waypoints": torch.zeros(5, 2)}}, []), r"shape \(10, 2\)"),
            (TensorDict({"model": {"waypoints": torch.zeros(10, 2)}}, []), "without a target speed"),
            ({"action": torch.zeros(2)}, "must return a TensorDict"),
        ],
    )
    def test_bad_outputs(self, out, match):
        with pytest.raises(ValueError, match=match):
            policy_action(out, speed=1.0)


class TestExpertPolicies:
    def obs(self):
        return TensorDict({"expert": {"action": torch.tensor([-3.0, 0.1]),
                                      "waypoints": straight(),
                                      "target_speed": torch.tensor(15.0)}}, [])

    def test_expert(self):
        p = ExpertPolicy()
        assert p.privileged
        assert p(self.obs())["action"].tolist() == pytest.approx([-3.0, 0.1])

    def test_expert_plan(self):
        out = ExpertPlanPolicy()(self.obs())
        assert float(out[MODEL_TARGET_SPEED]) == 15.0
        torch.testing.assert_close(out["model", "waypoints"], straight())
        assert policy_action(out, speed=15.0)[0] == pytest.approx(0.0, abs=1e-6)


class TestRegistry:
    def test_make(self):
        assert isinstance(make_policy("expert"), ExpertPolicy)
        assert isinstance(make_policy("expert_plan"), ExpertPlanPolicy)
        assert {"expert", "expert_plan"} <= set(available_policies())

    def test_unknown_lists_valid(self):
        with pytest.raises(ValueError, match="unknown policy 'ckpt'.*expert, expert_plan"):
            make_policy("ckpt")

    def test_register_twice(self):
        with pytest.raises(ValueError, match="already registered"):
            register_policy("expert", ExpertPolicy)


def test_float_speed_key_agrees_with_the_model():
    """The model's DrivingPolicy writes the same float target-speed key the evaluation reads."""
    from dell_rl.modules import outputs

    assert MODEL_TARGET_SPEED == outputs.MODEL_TARGET_SPEED
