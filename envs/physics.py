"""The PushT world in pymunk, reproducing the reference simulator (gym-pusht) exactly.

Quirks kept on purpose (REFERENCE.md section 1): zero damping (pymunk then
zeroes the block's velocity every step, so it only moves while pushed), the
moment of inertia computed twice from the crossbar, friction 0, a kinematic
agent that passes through walls, and the legacy order of setting a state.
The walls, the agent and the block are added to the space in the reference's
order and with its segment orientations, because the order in which the solver
meets contact pairs decides the last bits of every contact-rich step.

pymunk versions: with pymunk 6.x and 7.0-7.3 trajectories are bit-identical to
gym-pusht's (tests/golden). pymunk 7.4 (Munk2D 2.4) orders simultaneous contact
pairs differently in its solver: it agrees bit for bit while at most one shape
pair touches, but once the agent touches both boxes of the T, or the block a
wall, trajectories drift apart (0.01-1 px within a step, then chaotically).
:data:`REFERENCE_EXACT` says which case applies; install ``pymunk<7.4`` to
replay reference data exactly.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pymunk

from envs.geometry import AGENT_RADIUS, T_CROSSBAR, T_STEM

SIM_DT = 0.01
SUBSTEPS = 10
K_P = 100.0
K_V = 20.0
SOLVER_ITERATIONS = 10
WALL_RADIUS = 2.0
WALL_CORNERS = ((5, 5), (5, 506), (506, 506), (506, 5))
# The reference's wall segments: endpoints, orientation and insertion order as it adds them.
WALL_SEGMENTS = (((5, 506), (5, 5)), ((5, 5), (506, 5)), ((506, 5), (506, 506)), ((5, 506), (506, 506)))
AGENT_START = (256.0, 400.0)  # where the reference creates the bodies before setting a state
BLOCK_START = (256.0, 300.0)

_AGENT_TYPE = 1
_BLOCK_TYPE = 2
_TWO_PI = 2 * math.pi

PYMUNK_VERSION: tuple[int, ...] = tuple(int(p) for p in pymunk.version.split(".")[:2] if p.isdigit())
REFERENCE_EXACT: bool = PYMUNK_VERSION < (7, 4)
"""True when this pymunk reproduces gym-pusht bit for bit (see the module docstring)."""

if not REFERENCE_EXACT:
    warnings.warn(
        f"pymunk {pymunk.version} orders simultaneous contacts differently from the reference "
        "PushT world (gym-pusht, pymunk 6.x-7.3): trajectories agree only while at most one "
        "shape pair touches. Install 'pymunk<7.4' to replay reference data exactly.",
        RuntimeWarning, stacklevel=2)

# Layout of the exact simulation snapshot returned by PushTWorld.get_sim_state.
SIM_STATE_DIM = 10  # agent x, y, block x, y, angle (unwrapped), agent vx, vy, block vx, vy, angular velocity


class PushTWorld:
    """One PushT physics world: a kinematic disc agent pushing a dynamic T block.

    A new pymunk space is built by every constructor call; the env builds a new
    world at each reset, as the reference does.

    ``n_contacts`` counts agent-block contact points summed over the substeps of
    the last :meth:`step_to_target` (the reference's ``info["n_contacts"]`` is a
    different, coarser number: ceil(all contact points, walls included, / 1000)).
    """

    def __init__(self) -> None:
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 0.0
        space.iterations = SOLVER_ITERATIONS
        if hasattr(pymunk, "SolverMode"):
            # pymunk >= 7.4 may default to a SIMD solver some day; the reference uses the baseline one.
            space.solver_mode = pymunk.SolverMode.BASELINE
        space.add(*[pymunk.Segment(space.static_body, a, b, WALL_RADIUS) for a, b in WALL_SEGMENTS])

        self.agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.agent.position = AGENT_START
        agent_shape = pymunk.Circle(self.agent, AGENT_RADIUS)
        agent_shape.collision_type = _AGENT_TYPE
        space.add(self.agent, agent_shape)

        crossbar = [tuple(v) for v in T_CROSSBAR]
        stem = [tuple(v) for v in T_STEM]
        # The reference computes the stem's inertia from the crossbar's vertices: keep it (= 3000).
        inertia = pymunk.moment_for_poly(1.0, crossbar) + pymunk.moment_for_poly(1.0, crossbar)
        self.block = pymunk.Body(1.0, inertia)
        crossbar_shape = pymunk.Poly(self.block, crossbar)
        stem_shape = pymunk.Poly(self.block, stem)
        for shape in (crossbar_shape, stem_shape):
            shape.collision_type = _BLOCK_TYPE
        # Plain mean of the two centroids, as the reference (equals (0, 45) here).
        self.block.center_of_gravity = (crossbar_shape.center_of_gravity + stem_shape.center_of_gravity) / 2
        self.block.angle = 0.0
        self.block.position = BLOCK_START
        space.add(self.block, crossbar_shape, stem_shape)

        self.n_contacts = 0
        if hasattr(space, "on_collision"):  # pymunk >= 7
            space.on_collision(_AGENT_TYPE, _BLOCK_TYPE, post_solve=self._count_contacts)
        else:  # pymunk 6
            handler = space.add_collision_handler(_AGENT_TYPE, _BLOCK_TYPE)
            handler.post_solve = self._count_contacts
        self.space = space

    def _count_contacts(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        self.n_contacts += len(arbiter.contact_point_set.points)

    # --- control ---------------------------------------------------------------
    def step_to_target(self, target_x: float, target_y: float) -> None:
        """One env step: 10 substeps of PD velocity control towards the target, 100 Hz physics."""
        self.n_contacts = 0
        agent, step = self.agent, self.space.step
        vx, vy = agent.velocity
        for _ in range(SUBSTEPS):
            px, py = agent.position
            # Same float operations, in the same order, as the reference's vector code.
            vx += (K_P * (target_x - px) + K_V * (0.0 - vx)) * SIM_DT
            vy += (K_P * (target_y - py) + K_V * (0.0 - vy)) * SIM_DT
            agent.velocity = (vx, vy)
            # The agent is kinematic: the solver never changes its velocity (infinite mass)
            # and damping skips it, so the velocity we just set is still exact after the
            # step and need not be read back (the golden tests check the agent's velocity).
            step(SIM_DT)

    # --- state ------------------------------------------------------------------
    def set_reference_state(self, state: np.ndarray) -> None:
        """Place the world as the reference does: agent position, block position, THEN angle, then one step.

        state: (5,) agent x, y, block x, y, angle, or (7,) with agent vx, vy appended
        (applied before the settling step, as DINO-WM does; gym-pusht has no velocity).
        Because pymunk rotates about the centre of gravity, the block origin ends up
        elsewhere than state[2:4] whenever the angle is not 0 (the legacy quirk).
        """
        values = [float(v) for v in state]
        self.agent.position = (values[0], values[1])
        if len(values) >= 7:
            self.agent.velocity = (values[5], values[6])
        self.block.position = (values[2], values[3])
        self.block.angle = values[4]
        self.space.step(SIM_DT)

    def get_sim_state(self) -> np.ndarray:
        """Exact snapshot (SIM_STATE_DIM,) float64; see :data:`SIM_STATE_DIM` for the layout."""
        a, b = self.agent, self.block
        ap, av, bp, bv = a.position, a.velocity, b.position, b.velocity
        return np.array([ap[0], ap[1], bp[0], bp[1], b.angle, av[0], av[1], bv[0], bv[1], b.angular_velocity],
                        dtype=np.float64)

    def set_sim_state(self, sim_state: np.ndarray) -> None:
        """Restore a snapshot from :meth:`get_sim_state` exactly (no settling step).

        Bodies come back bit for bit (``get_sim_state()`` then returns the same
        values). pymunk's cached contacts (warm-start impulses, contact order) are
        not part of the snapshot: ``set_sim_state(get_sim_state())`` is a no-op and
        the run continues bit for bit, but in any other world (a fresh one, or this
        one at another time) the next steps with several contact points differ
        (measured in PushTEnv's docstring).
        """
        v = [float(x) for x in sim_state]
        if len(v) != SIM_STATE_DIM:
            raise ValueError(f"sim state must have {SIM_STATE_DIM} values, got {len(v)}")
        agent, block = self.agent, self.block
        if tuple(agent.position) != (v[0], v[1]):
            agent.position = (v[0], v[1])
            self.space.reindex_shapes_for_body(agent)  # so that space queries see the move at once
        agent.velocity = (v[5], v[6])
        # pymunk stores the centre of gravity's position and derives the origin from it;
        # origin -> centre of gravity -> origin is exact, but the centre of gravity itself can
        # come back 1 ulp off. So leave an unchanged pose alone: then set_state(get_state())
        # is a true no-op and the run continues bit for bit.
        if block.angle != v[4] or tuple(block.position) != (v[2], v[3]):
            # Angle first, then position: setting the position of a rotated body about its
            # centre of gravity then puts the origin where the snapshot says.
            block.angle = v[4]
            block.position = (v[2], v[3])
            self.space.reindex_shapes_for_body(block)
        block.velocity = (v[7], v[8])
        block.angular_velocity = v[9]

    def observation_state(self) -> np.ndarray:
        """(7,) float64: agent x, y, block x, y, block angle mod 2 pi, agent vx, vy."""
        a, b = self.agent, self.block
        ap, av, bp = a.position, a.velocity, b.position
        return np.array([ap[0], ap[1], bp[0], bp[1], b.angle % _TWO_PI, av[0], av[1]], dtype=np.float64)
