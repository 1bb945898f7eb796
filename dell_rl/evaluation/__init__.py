"""Closed-loop evaluation on fixed, seeded routes: policies, rollouts, records, summary.

Example:
    >>> from dell_rl.evaluation import make_policy, summarize, RouteRecord
    >>> summarize([RouteRecord("Merge", 0, 1, 100.0, 100.0, True)])["success_rate"]
    100.0
"""

from dell_rl.evaluation.evaluate import EvaluationResult, evaluate, route_jobs
from dell_rl.evaluation.policies import (
    MODEL_TARGET_SPEED,
    ExpertPlanPolicy,
    ExpertPolicy,
    Policy,
    available_policies,
    expected_speed,
    make_policy,
    policy_action,
    policy_actions,
    register_policy,
)
from dell_rl.evaluation.records import RouteRecord, format_table, summarize
from dell_rl.evaluation.rollout import (
    LockstepRoutes,
    make_eval_env,
    observation_batch,
    observation_tensordict,
    run_route,
)

__all__ = [
    "EvaluationResult",
    "evaluate",
    "route_jobs",
    "MODEL_TARGET_SPEED",
    "ExpertPlanPolicy",
    "ExpertPolicy",
    "Policy",
    "available_policies",
    "expected_speed",
    "make_policy",
    "policy_action",
    "policy_actions",
    "register_policy",
    "RouteRecord",
    "format_table",
    "summarize",
    "LockstepRoutes",
    "make_eval_env",
    "observation_batch",
    "observation_tensordict",
    "run_route",
]
