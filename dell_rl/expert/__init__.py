"""The privileged expert planner."""

from dell_rl.expert.planner import ExpertPlan, ExpertPlanner

__all__ = ["ExpertPlan", "ExpertPlanner"]
