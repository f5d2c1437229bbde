"""The PushT gymnasium environment."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from envs.geometry import (COVERAGE_SUCCESS, GOAL_ZONE_POSE, SUCCESS_ANGLE_RAD, SUCCESS_POS_PX, WORLD_SIZE,
                           goal_errors_scalar, goal_zone_coverage)
from envs.physics import SIM_STATE_DIM, PushTWorld
from envs.render import PushTRenderer

ACTION_MODES = ("relative", "absolute")
OBS_TYPES = ("state", "pixels", "dict")
RELATIVE_ACTION_SCALE = 100.0
# The declared action spaces' bounds; step() clips every action into them (see the class docstring).
RELATIVE_ACTION_LOW, RELATIVE_ACTION_HIGH = -1.0, 1.0
ABSOLUTE_ACTION_LOW, ABSOLUTE_ACTION_HIGH = 0.0, float(WORLD_SIZE)
# Largest magnitude reset/set_state accept for any state value (px, rad, px/s): far beyond any state
# the physics reaches from the arena (the agent moves at most ~100 px a step), and small enough
# that the float32 observation stays finite and the physics cannot overflow.
MAX_STATE_MAGNITUDE = 1e9
RENDER_SIZES = (64, 96, 224)  # the sizes the project uses; any size >= 8 works


class PushTEnv(gym.Env):
    """Push a T-shaped block to a goal pose with a disc-shaped agent.

    ## Description
    The reference PushT world of Diffusion Policy / gym-pusht, reproduced in
    pymunk bit for bit (zero friction, zero damping, a kinematic agent driven by
    a PD controller, 10 physics substeps of 0.01 s per env step), rendered
    headless with OpenCV. The frame is 512 x 512 px with the y axis pointing
    down; all positions are in those pixels. The agent is not stopped by the
    walls (it is kinematic); the block is. With pymunk >= 7.4 contact-rich steps
    drift from the reference (see ``envs.physics.REFERENCE_EXACT``).

    ## Action Space
    ``action_mode="relative"`` (default, the world-model convention):
    ``Box(-1, 1, (2,), float32)``; the PD target is ``agent position + 100 *
    action``, computed once per step. ``action_mode="absolute"`` (the gym-pusht /
    Diffusion Policy convention): ``Box(0, 512, (2,), float32)``, the target
    position in px.

    Actions outside the box are **clipped** into it, per component (float64, so
    an action inside the box is executed exactly as given and the gym-pusht
    replay stays bit for bit): ``step([600, 256])`` in relative mode executes
    ``[1, 1]``. Every step's ``info`` says what was done: ``action_clipped``
    (bool: some component was outside the box) and ``action_executed`` ((2,)
    float64: the action after clipping, in the action mode's units). An action
    that is not finite or not of shape (2,) raises ``ValueError`` and leaves the
    state untouched.

    ``step_target(xy)`` bypasses the box: one step towards the absolute PD
    target ``xy`` (px) exactly as given, in either mode. It replays recorded
    targets as they were executed: gym-pusht never clips, so its recordings
    (tests/golden) hold targets outside ``Box(0, 512)``, and so do our
    collector's (its expert follows the agent out through the walls). Agents
    should call ``step``.

    ## Observation Space
    ``obs_type="state"``: float32 (7,) agent x, y, block x, y, block angle in
    [0, 2 pi], agent vx, vy (px, rad, px/s). Positions and velocities are
    unbounded (the agent walks through walls, even with clipped actions) but
    always finite: reset and ``set_state`` refuse values beyond
    ``MAX_STATE_MAGNITUDE`` (1e9), and a step that would leave the state
    non-finite raises instead. A body outside the frame is simply not drawn.
    ``"pixels"``: uint8 (render_size, render_size, 3) RGB. ``"dict"`` (default):
    ``{"pixels", "proprio", "state"}`` where proprio is float32 (4,) agent x, y,
    vx, vy.

    ## Rewards
    Without a goal state: gym-pusht's ``clip(coverage / 0.95, 0, 1)``, where
    coverage is the fraction of the fixed goal zone (256, 256, pi/4) covered by
    the block (exact polygon clipping). With a goal state: 1.0 on success, else 0.0.

    ## Starting State
    Without options: agent x, y integers in [50, 450), block x, y integers in
    [100, 400), angle uniform in [-pi, pi), drawn in that order from the env's
    ``np_random`` (gym-pusht >= 0.1.6 draws the same numbers for the same seed),
    then set with the reference semantics below. A new physics world is built at
    every reset.

    Two ways to place the world:

    ============================  ===================================  ======================================
    ..                            ``reset(options={"state": s})``      ``set_state(x)`` or
                                                                       ``reset(options={"sim_state": x})``
    ============================  ===================================  ======================================
    input                         (5,) or (7,): agent x, y, block x,   (10,) float64 snapshot from
                                  y, angle [, agent vx, vy]            ``get_state()``
    what it does                  the reference's legacy order: agent  restores every body exactly; no
                                  position, block position, THEN       physics step
                                  angle (pymunk rotates about the
                                  centre of gravity, so the block
                                  origin moves unless angle = 0);
                                  (7,): agent velocity; then one
                                  0.01 s physics step
    afterwards                    ``get_state()[2:4] != s[2:4]`` in    ``get_state()`` equals ``x`` bit for
                                  general ([0,10,20,30,1] puts the     bit
                                  block at about (57.87, 50.69))
    use it for                    replaying reference / published      rewinding and branching our own runs
                                  data and their goal states           (planning with the simulator, data)
    ============================  ===================================  ======================================

    ``set_state(get_state())`` changes nothing: the run then continues bit for
    bit, because the world keeps its cached contacts. Restoring a snapshot into
    a *fresh* world (``reset(options={"sim_state": x})``, or ``set_state`` after
    another reset) restores the bodies exactly but not pymunk's cached contact
    impulses (the solver's warm start) nor the order in which its broad phase
    meets contact pairs. The agent is kinematic and stays bit-exact; so does
    the block while a single contact point pushes it. With several contact
    points (the agent wedged into the T's inner corner, the block against a
    wall) the solver's answer changes. Measured over 130 restores along the
    contact-rich golden trajectories, 50 steps each: after one step the block
    differs by median 2e-3 px (90th percentile 0.06 px, max 5 px); pushes with
    several contacts are chaotic (the block may slip past the agent on either
    side), so after 50 steps the median is 0.1-0.3 px but the 90th percentile
    30-70 px. When a branch must match the original run exactly, replay its
    actions from the episode's reset instead: replays are bit-identical
    (tests/test_env_golden.py checks all of this).

    ## Episode End
    Terminates on success. With a goal state, success is the published
    criterion: ``pos_error`` = L2 norm over agent xy AND block xy together
    (so the agent's position counts) < 20 px and ``angle_error`` (wrapped block
    angle difference) < pi/9. Without a goal it is gym-pusht's coverage > 0.95.
    Registered as ``wag_plan/PushT-v0`` with a 300-step TimeLimit (truncation).

    ## Arguments
    - ``obs_type``: "state" | "pixels" | "dict" (default "dict").
    - ``action_mode``: "relative" (default) | "absolute".
    - ``render_size``: side of pixel observations and ``render()`` frames (default 64;
      96 and 224 are also used).
    - ``with_target``: draw the green goal-zone T (default True).
    - ``render_mode``: None or "rgb_array".

    ``reset`` options: ``state`` or ``sim_state`` (above) and ``goal_state``:
    (5,) or (7,) goal; success then means the published criterion.

    ``info`` holds ``pos_error`` and ``angle_error`` (to the goal state; with no
    goal, of the block to the goal zone pose with the agent ignored),
    ``is_success``, ``coverage``, ``n_contacts`` (agent-block contact points
    over the step's substeps), ``block_pose`` (x, y, angle mod 2 pi),
    ``agent_pos`` and ``goal_zone_pose``; after a step also ``action_clipped``
    and ``action_executed`` (Action Space above).

    A step either completes or raises and leaves the env as it was: bad actions
    are refused before anything moves, and should the physics or the renderer
    fail (a non-finite result), every body is restored exactly (``get_state()``
    unchanged) before the error propagates.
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
        self.with_target = bool(with_target)
        self.render_mode = render_mode
        self.renderer = PushTRenderer(self.render_size, with_target=self.with_target)

        if action_mode == "relative":
            low, high = RELATIVE_ACTION_LOW, RELATIVE_ACTION_HIGH
        else:
            low, high = ABSOLUTE_ACTION_LOW, ABSOLUTE_ACTION_HIGH
        self.action_space = spaces.Box(low, high, (2,), dtype=np.float32)
        # step() clips in float64 against these exact bounds (the float32 box's are the same numbers).
        self._action_low, self._action_high = float(low), float(high)
        # Positions and velocities stay unbounded on purpose: the kinematic agent passes through
        # walls, so even clipped relative actions walk it arbitrarily far from the arena.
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
                (see the class docstring), so reference data replays the same.
                Omit it (and ``sim_state``) for a random start.
            ``sim_state``: an exact (10,) snapshot from :meth:`get_state` instead.
            ``goal_state``: (5,) or (7,) goal: success then means the published criterion.
        """
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"state", "sim_state", "goal_state"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; use 'state', 'sim_state' or 'goal_state'")
        if options.get("state") is not None and options.get("sim_state") is not None:
            raise ValueError("give either options['state'] or options['sim_state'], not both")
        # Validate everything before touching the world, so a bad option changes nothing.
        goal = options.get("goal_state")
        goal = None if goal is None else self._checked_state(goal, "options['goal_state']", (5, 7))
        sim_state = options.get("sim_state")
        if sim_state is not None:
            sim_state = self._checked_state(sim_state, "options['sim_state']", (SIM_STATE_DIM,))
        state = options.get("state")
        if state is not None:
            state = self._checked_state(state, "options['state']", (5, 7))
        elif sim_state is None:
            rng = self.np_random
            # The reference's draws, in its order: agent x, y, block x, y, angle.
            state = np.array([rng.integers(50, 450), rng.integers(50, 450),
                              rng.integers(100, 400), rng.integers(100, 400),
                              rng.uniform(-np.pi, np.pi)], dtype=np.float64)

        self.world = PushTWorld()
        if sim_state is not None:
            self.world.set_sim_state(sim_state)
        else:
            self.world.set_reference_state(state)
        self.goal_state = goal
        obs_state = self.world.observation_state()
        info = self._info(obs_state)
        return self._observation(obs_state), info

    def step(self, action: np.ndarray):
        """One env step with ``action`` (2,), clipped into the action space (class docstring).

        Returns (observation, reward, terminated, truncated=False, info); ``info["action_clipped"]``
        and ``info["action_executed"]`` (2,) float64 say what was executed.
        """
        ax, ay = self._checked_action(action)
        # Clip with Python floats: an in-space action passes through unchanged, bit for bit.
        low, high = self._action_low, self._action_high
        ex, ey = min(max(ax, low), high), min(max(ay, low), high)
        if self.action_mode == "relative":
            px, py = self.world.agent.position
            target = (px + RELATIVE_ACTION_SCALE * ex, py + RELATIVE_ACTION_SCALE * ey)
        else:
            target = (ex, ey)
        return self._advance(target, (ex, ey), clipped=(ex, ey) != (ax, ay))

    def step_target(self, target: np.ndarray):
        """One env step towards the absolute PD target ``target`` (2,) px exactly as given, inside
        ``Box(0, 512)`` or not, in either action mode: for replaying recorded targets as they were
        executed (gym-pusht never clips); agents call :meth:`step`. Not finite or not (2,):
        ``ValueError``, state untouched. Returns what :meth:`step` returns (``action_executed`` =
        the target, ``action_clipped`` False)."""
        tx, ty = self._checked_action(target, "target")
        return self._advance((tx, ty), (tx, ty), clipped=False)

    def _advance(self, target: tuple[float, float], executed: tuple[float, float], clipped: bool):
        """Step the physics to the PD ``target`` (px) and build the step's return value; on any
        failure restore every body (and ``n_contacts``) before re-raising."""
        before, contacts = self.world.get_sim_state(), self.world.n_contacts
        try:
            self.world.step_to_target(*target)
            state = self.world.observation_state()
            if not np.isfinite(state.astype(np.float32)).all():
                raise ValueError(f"the step towards PD target {list(target)} would leave the state non-finite "
                                 f"({state.tolist()}); the state is too far out for the physics: reset the env")
            observation = self._observation(state)
            info = self._info(state)
        except BaseException:
            self.world.set_sim_state(before)
            self.world.n_contacts = contacts
            raise
        info["action_clipped"] = clipped
        info["action_executed"] = np.array(executed, dtype=np.float64)
        terminated = info["is_success"]
        if self.goal_state is None:
            reward = min(1.0, max(0.0, info["coverage"] / COVERAGE_SUCCESS))
        else:
            reward = float(terminated)
        return observation, reward, terminated, False, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        return self.renderer.frame(self.world.observation_state())

    # --- state access -----------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        """Exact snapshot of the simulation, (10,) float64: agent x, y, block x, y, angle
        (unwrapped), agent vx, vy, block vx, vy, block angular velocity."""
        return self.world.get_sim_state()

    def set_state(self, sim_state: np.ndarray) -> None:
        """Restore a snapshot from :meth:`get_state` exactly (no settling step).

        Keeps the goal state and the current world (and so its cached contacts);
        see "Two ways to place the world" in the class docstring.
        """
        self.world.set_sim_state(self._checked_state(sim_state, "sim_state", (SIM_STATE_DIM,)))

    def render_state(self, state: np.ndarray) -> np.ndarray:
        """Frame (render_size, render_size, 3) uint8 of any state (>= 5 values: agent x, y,
        block x, y, angle), drawn as a pure pose without touching the env."""
        return self.renderer.frame(self._checked_vector(state, "state", tuple(range(5, 11))))

    def render_mask(self, state: np.ndarray | None = None) -> np.ndarray:
        """Object-id mask (render_size, render_size) uint8 of ``state`` (default: the current one):
        0 background, 1 goal zone, 2 block, 3 agent."""
        if state is None:
            s = self.world.observation_state()
        else:
            s = self._checked_vector(state, "state", tuple(range(5, 11)))
        return self.renderer.mask(s)

    # --- internals --------------------------------------------------------------------
    @staticmethod
    def _checked_action(action: Any, name: str = "action") -> tuple[float, float]:
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{name} must be 2 numbers, got {action!r}") from err
        if a.shape != (2,):
            raise ValueError(f"{name} must have shape (2,), got shape {a.shape}")
        ax, ay = float(a[0]), float(a[1])
        if not (math.isfinite(ax) and math.isfinite(ay)):
            raise ValueError(f"{name} must be finite, got {[ax, ay]}")
        return ax, ay

    @classmethod
    def _checked_state(cls, value: Any, name: str, sizes: tuple[int, ...]) -> np.ndarray:
        """A start, goal or snapshot state: :meth:`_checked_vector`, and every value within
        +-MAX_STATE_MAGNITUDE (so that its observation and its next steps stay finite)."""
        v = cls._checked_vector(value, name, sizes)
        if np.abs(v).max() > MAX_STATE_MAGNITUDE:
            raise ValueError(f"{name} has values beyond +-{MAX_STATE_MAGNITUDE:g} (px, rad, px/s), got {v.tolist()}; "
                             "no reachable PushT state is that far out")
        return v

    @staticmethod
    def _checked_vector(value: Any, name: str, sizes: tuple[int, ...]) -> np.ndarray:
        try:
            v = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{name} must be a vector of numbers, got {value!r}") from err
        if v.ndim != 1 or v.shape[0] not in sizes:
            allowed = f"{sizes[0]}..{sizes[-1]}" if len(sizes) > 2 else " or ".join(map(str, sizes))
            raise ValueError(f"{name} must be a vector of {allowed} values, got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be finite, got {v.tolist()}")
        return v

    def _observation(self, state: np.ndarray):
        if self.obs_type == "state":
            return state.astype(np.float32)
        pixels = self.renderer.frame(state)
        if self.obs_type == "pixels":
            return pixels
        proprio = np.array([state[0], state[1], state[5], state[6]], dtype=np.float32)
        return {"pixels": pixels, "proprio": proprio, "state": state.astype(np.float32)}

    def _info(self, state: np.ndarray) -> dict[str, Any]:
        s = state.tolist()
        coverage = goal_zone_coverage((s[2], s[3], s[4]))
        info: dict[str, Any] = {
            "coverage": coverage,
            "n_contacts": self.world.n_contacts,
            "block_pose": state[2:5].copy(),
            "agent_pos": state[0:2].copy(),
            "goal_zone_pose": np.array(GOAL_ZONE_POSE),
        }
        if self.goal_state is not None:
            pos_error, angle_error = goal_errors_scalar(s, self.goal_state.tolist())
            info["is_success"] = pos_error < SUCCESS_POS_PX and angle_error < SUCCESS_ANGLE_RAD
        else:
            # No goal state: the block against the fixed goal zone, the agent ignored.
            g = GOAL_ZONE_POSE
            pos_error, angle_error = goal_errors_scalar((0.0, 0.0, s[2], s[3], s[4]), (0.0, 0.0, g[0], g[1], g[2]))
            info["is_success"] = coverage > COVERAGE_SUCCESS
        info["pos_error"] = pos_error
        info["angle_error"] = angle_error
        return info
