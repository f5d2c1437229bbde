"""The PushT gymnasium environment (pymunk + OpenCV, no torch).

Importing this package registers ``wag_plan/PushT-v0`` (300-step TimeLimit).
``REFERENCE_EXACT`` tells whether the installed pymunk reproduces the reference
world (gym-pusht) bit for bit: true for pymunk < 7.4 (see ``envs.physics``).
"""

from gymnasium.envs.registration import register, registry

from envs.geometry import goal_errors, goal_zone_coverage, is_goal_reached
from envs.physics import REFERENCE_EXACT
from envs.pusht_env import PushTEnv
from envs.render import PushTRenderer

ENV_ID = "wag_plan/PushT-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="envs.pusht_env:PushTEnv", max_episode_steps=300)

__all__ = ["ENV_ID", "REFERENCE_EXACT", "PushTEnv", "PushTRenderer", "goal_errors", "goal_zone_coverage",
           "is_goal_reached"]
