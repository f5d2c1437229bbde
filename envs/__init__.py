"""The PushT gymnasium environment (pymunk + OpenCV, no torch).

Importing this package registers ``wag_plan/PushT-v0``.
"""

from gymnasium.envs.registration import register, registry

from envs.geometry import goal_errors, goal_zone_coverage, is_goal_reached
from envs.pusht_env import PushTEnv
from envs.render import PushTRenderer

ENV_ID = "wag_plan/PushT-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="envs.pusht_env:PushTEnv", max_episode_steps=300)

__all__ = ["ENV_ID", "PushTEnv", "PushTRenderer", "goal_errors", "goal_zone_coverage", "is_goal_reached"]
