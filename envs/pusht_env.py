"""The PushT gymnasium environment."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from envs.geometry import (COVERAGE_SUCCESS, GOAL_ZONE_POSE, goal_errors, goal_zone_coverage,
                           SUCCESS_ANGLE_RAD, SUCCESS_POS_PX)
from envs.physics import SIM_STATE_DIM, PushTWorld
from envs.render import PushTRenderer

ACTION_MODES = ("relative", "absolute")
OBS_TYPES = ("state", "pixels", "dict")
RELATIVE_ACTION_SCALE = 100.0


class PushTEnv(gym.Env):
    """Push a T-shaped block to a goal pose with a disc-shaped agent.

    ## Description
    The reference PushT world of Diffusion Policy / gym-pusht, reproduced in
    pymunk bit for bit (zero friction, zero damping, a kinematic agent driven by
    a PD controller, 10 physics substeps of 0.01 s per env step), rendered
    headless with OpenCV. The frame is 512 x 512 px with the y axis pointing
    down; all positions are in those pixels.

    ## Action Space
    ``Box(-1, 1, (2,))`` with ``action_mode="relative"`` (default, the world-model
    convention): the PD target is ``agent position + 100 * action``, computed
    once per step. ``Box(0, 512, (2,))`` with ``action_mode="absolute"`` (the
    gym-pusht convention): the target position in px. Actions are not clipped.
    An action that is not finite or not of shape (2,) raises ``ValueError`` and
    leaves the state untouched.

    ## Observation Space
    ``obs_type="state"``: float32 (7,) agent x, y, block x, y, block angle in
    [0, 2 pi), agent vx, vy. ``"pixels"``: uint8 (render_size, render_size, 3).
    ``"dict"`` (default): ``{"pixels", "proprio", "state"}`` where proprio is
    float32 (4,) agent x, y, vx, vy.

    ## Rewards
    Without a goal state: gym-pusht's ``clip(coverage / 0.95, 0, 1)``, where
    coverage is the fraction of the fixed goal zone (256, 256, pi/4) covered by
    the block. With a goal state: 1.0 on success, else 0.0.

    ## Starting State
    Without options: agent x, y integers in [50, 450), block x, y integers in
    [100, 400), angle uniform in [-pi, pi), from the env's ``np_random``, set
    with the reference semantics (see ``reset``).

    ## Episode End
    Terminates on success. With a goal state, success is the published
    criterion: ``pos_error`` (L2 over agent xy AND block xy together) < 20 px
    and ``angle_error`` < pi/9 (the agent's position counts). Without one it is
    gym-pusht's coverage > 0.95. Registered with a 300-step TimeLimit.

    ## Arguments
    - ``obs_type``: "state" | "pixels" | "dict".
    - ``action_mode``: "relative" | "absolute".
    - ``render_size``: side of pixel observations and ``render()`` (default 64).
    - ``with_target``: draw the green goal zone (default True).
    - ``render_mode``: None or "rgb_array".

    ``info`` holds ``pos_error``, ``angle_error`` and ``is_success`` (goal
    criterion when a goal is set, else the coverage rule), ``coverage``,
    ``n_contacts`` (agent-block contact points over the step's substeps),
    ``block_pose`` and ``agent_pos``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, obs_type: str = "dict", action_mode: str = "relative", render_size: int = 64,
                 with_target: bool = True, render_mode: str | None = None) -> None:
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type must be one of {OBS_TYPES}, got {obs_type!r}")
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.obs_type = obs_type
        self.action_mode = action_mode
        self.render_size = int(render_size)
        self.render_mode = render_mode
        self.renderer = PushTRenderer(self.render_size, with_target=with_target)

        if action_mode == "relative":
            self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        else:
            self.action_space = spaces.Box(0.0, 512.0, (2,), dtype=np.float32)
        inf = np.inf
        state_low = np.array([-inf, -inf, -inf, -inf, 0.0, -inf, -inf], dtype=np.float32)
        state_high = np.array([inf, inf, inf, inf, 2 * np.pi, inf, inf], dtype=np.float32)
        state_space = spaces.Box(state_low, state_high, dtype=np.float32)
        pixel_space = spaces.Box(0, 255, (self.render_size, self.render_size, 3), dtype=np.uint8)
        proprio_space = spaces.Box(-inf, inf, (4,), dtype=np.float32)
        self.observation_space = {
            "state": state_space,
            "pixels": pixel_space,
            "dict": spaces.Dict({"pixels": pixel_space, "proprio": proprio_space, "state": state_space}),
        }[obs_type]

        self.world = PushTWorld()
        self.goal_state: np.ndarray | None = None

    # --- gymnasium API -------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start a new episode in a freshly built world.

        options:
            ``state``: (5,) or (7,) start state, set with the reference semantics
                (agent position, block position, THEN angle, one 0.01 s step), so
                reference data replays the same. Omit for a random start.
            ``sim_state``: an exact snapshot from :meth:`get_state` instead.
            ``goal_state``: (>=5,) goal: success then means the published criterion.
        """
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"state", "sim_state", "goal_state"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; use 'state', 'sim_state' or 'goal_state'")
        if "state" in options and "sim_state" in options:
            raise ValueError("give either options['state'] or options['sim_state'], not both")
        self.world = PushTWorld()
        if "sim_state" in options:
            self.set_state(options["sim_state"])
        else:
            state = options.get("state")
            if state is None:
                rng = self.np_random
                state = np.array([rng.integers(50, 450), rng.integers(50, 450),
                                  rng.integers(100, 400), rng.integers(100, 400),
                                  rng.uniform() * 2 * np.pi - np.pi], dtype=np.float64)
            state = self._checked_vector(state, "options['state']", (5, 7))
            self.world.set_reference_state(state)
        goal = options.get("goal_state")
        self.goal_state = None if goal is None else self._checked_vector(goal, "options['goal_state']", (5, 7))
        return self._observation(), self._info()

    def step(self, action: np.ndarray):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        if self.action_mode == "relative":
            px, py = self.world.agent.position
            target = (px + RELATIVE_ACTION_SCALE * float(a[0]), py + RELATIVE_ACTION_SCALE * float(a[1]))
        else:
            target = (float(a[0]), float(a[1]))
        self.world.step_to_target(*target)
        info = self._info()
        terminated = bool(info["is_success"])
        if self.goal_state is None:
            reward = float(np.clip(info["coverage"] / COVERAGE_SUCCESS, 0.0, 1.0))
        else:
            reward = float(terminated)
        return self._observation(), reward, terminated, False, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        return self.renderer.frame(self.world.observation_state())

    # --- state access -----------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        """Exact snapshot of the simulation, (10,) float64: agent x, y, block x, y, angle,
        agent vx, vy, block vx, vy, block angular velocity."""
        return self.world.get_sim_state()

    def set_state(self, sim_state: np.ndarray) -> None:
        """Restore a snapshot from :meth:`get_state` exactly (no settling step)."""
        self.world.set_sim_state(self._checked_vector(sim_state, "sim_state", (SIM_STATE_DIM,)))

    def render_state(self, state: np.ndarray) -> np.ndarray:
        """Frame (render_size, render_size, 3) uint8 of any state, without touching the env."""
        return self.renderer.frame(np.asarray(state, dtype=np.float64))

    def render_mask(self, state: np.ndarray | None = None) -> np.ndarray:
        """Object-id mask (render_size, render_size) uint8 of ``state`` (default: the current one):
        0 background, 1 goal zone, 2 block, 3 agent."""
        s = self.world.observation_state() if state is None else np.asarray(state, dtype=np.float64)
        return self.renderer.mask(s)

    # --- internals --------------------------------------------------------------------
    @staticmethod
    def _checked_vector(value: Any, name: str, sizes: tuple[int, ...]) -> np.ndarray:
        v = np.asarray(value, dtype=np.float64).reshape(-1) if np.ndim(value) <= 1 else None
        if v is None or v.shape[0] not in sizes:
            raise ValueError(f"{name} must be a vector of {' or '.join(map(str, sizes))} values, "
                             f"got shape {np.shape(value)}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be finite, got {v.tolist()}")
        return v

    def _observation(self):
        state = self.world.observation_state()
        if self.obs_type == "state":
            return state.astype(np.float32)
        pixels = self.renderer.frame(state)
        if self.obs_type == "pixels":
            return pixels
        proprio = np.array([state[0], state[1], state[5], state[6]], dtype=np.float32)
        return {"pixels": pixels, "proprio": proprio, "state": state.astype(np.float32)}

    def _info(self) -> dict[str, Any]:
        state = self.world.observation_state()
        block_pose = (float(state[2]), float(state[3]), float(state[4]))
        coverage = goal_zone_coverage(block_pose)
        info: dict[str, Any] = {
            "coverage": coverage,
            "n_contacts": self.world.n_contacts,
            "block_pose": np.array(block_pose),
            "agent_pos": state[:2].copy(),
            "goal_zone_pose": np.array(GOAL_ZONE_POSE),
        }
        if self.goal_state is not None:
            pos_error, angle_error = goal_errors(state, self.goal_state)
            info["pos_error"] = float(pos_error)
            info["angle_error"] = float(angle_error)
            info["is_success"] = bool(pos_error < SUCCESS_POS_PX and angle_error < SUCCESS_ANGLE_RAD)
        else:
            info["is_success"] = coverage > COVERAGE_SUCCESS
        return info
