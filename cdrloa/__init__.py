"""CDRLOA: concise deep reinforcement learning obstacle avoidance for underactuated vessels.

Importing the package registers the Gymnasium environment ``cdrloa/VesselAvoid-v0``."""

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"
ENV_ID = "cdrloa/VesselAvoid-v0"

if ENV_ID not in registry:
    # T_c truncation is the environment's own (max_steps), so no TimeLimit wrapper is added
    register(id=ENV_ID, entry_point="cdrloa.env:VesselAvoidEnv")
