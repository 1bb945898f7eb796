"""The simulated world: paths, NPC agents, traffic rules, stepping (on highway-env)."""

from dell_rl.world.agents import IDM, Agent, idm_acceleration, idm_travel_times
from dell_rl.world.path import Path
from dell_rl.world.world import EgoPath, EgoVehicle, Flow, World

__all__ = ["IDM", "Agent", "EgoPath", "EgoVehicle", "Flow", "Path", "World", "idm_acceleration", "idm_travel_times"]
