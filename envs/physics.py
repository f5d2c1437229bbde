"""The PushT world in pymunk, reproducing the reference simulator exactly.

Quirks kept on purpose (REFERENCE.md section 1): zero damping (pymunk then
zeroes the block's velocity every step, so it only moves while pushed), the
moment of inertia computed twice from the crossbar, friction 0, a kinematic
agent that passes through walls, and the legacy order of setting a state.
"""

from __future__ import annotations

import math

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

_AGENT_TYPE = 1
_BLOCK_TYPE = 2

# Layout of the exact simulation snapshot returned by PushTWorld.get_sim_state.
SIM_STATE_DIM = 10  # agent x, y, block x, y, angle (unwrapped), agent vx, vy, block vx, vy, angular velocity


class PushTWorld:
    """One PushT physics world: a kinematic disc agent pushing a dynamic T block.

    A new pymunk space is built by every constructor call; the env builds a new
    world at each reset, as the reference does.
    """

    def __init__(self) -> None:
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 0.0
        space.iterations = SOLVER_ITERATIONS
        for a, b in zip(WALL_CORNERS, WALL_CORNERS[1:] + WALL_CORNERS[:1]):
            space.add(pymunk.Segment(space.static_body, a, b, WALL_RADIUS))

        self.agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.agent.position = (256.0, 400.0)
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
        cog = (crossbar_shape.center_of_gravity + stem_shape.center_of_gravity) / 2
        self.block.center_of_gravity = cog
        self.block.position = (256.0, 300.0)
        self.block.angle = 0.0
        space.add(self.block, crossbar_shape, stem_shape)

        self.n_contacts = 0
        if hasattr(space, "on_collision"):  # pymunk >= 7
            space.on_collision(_AGENT_TYPE, _BLOCK_TYPE, post_solve=self._count_contacts)
        else:  # pymunk 6
            handler = space.add_collision_handler(_AGENT_TYPE, _BLOCK_TYPE)
            handler.post_solve = lambda arbiter, space_, data: self._count_contacts(arbiter, space_, data)
        self.space = space

    def _count_contacts(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        self.n_contacts += len(arbiter.contact_point_set.points)

    # --- control ---------------------------------------------------------------
    def step_to_target(self, target_x: float, target_y: float) -> None:
        """One env step: 10 substeps of PD velocity control towards the target, 100 Hz physics."""
        self.n_contacts = 0
        agent, step = self.agent, self.space.step
        for _ in range(SUBSTEPS):
            px, py = agent.position
            vx, vy = agent.velocity
            # Same float operations, in the same order, as the reference's vector code.
            ax = K_P * (target_x - px) + K_V * (0.0 - vx)
            ay = K_P * (target_y - py) + K_V * (0.0 - vy)
            agent.velocity = (vx + ax * SIM_DT, vy + ay * SIM_DT)
            step(SIM_DT)

    # --- state ------------------------------------------------------------------
    def set_reference_state(self, state: np.ndarray) -> None:
        """Place the world as the reference does: agent position, block position, THEN angle, then one step.

        state: (5,) agent x, y, block x, y, angle, or (7,) with agent vx, vy appended
        (applied before the settling step).
        """
        values = [float(v) for v in state]
        self.agent.position = (values[0], values[1])
        if len(values) >= 7:
            self.agent.velocity = (values[5], values[6])
        # Legacy order: pymunk rotates about the centre of gravity, so the origin moves when angle != 0.
        self.block.position = (values[2], values[3])
        self.block.angle = values[4]
        self.space.step(SIM_DT)

    def get_sim_state(self) -> np.ndarray:
        """Exact snapshot (SIM_STATE_DIM,) float64; see :data:`SIM_STATE_DIM` for the layout."""
        a, b = self.agent, self.block
        return np.array([a.position.x, a.position.y, b.position.x, b.position.y, b.angle,
                         a.velocity.x, a.velocity.y, b.velocity.x, b.velocity.y, b.angular_velocity],
                        dtype=np.float64)

    def set_sim_state(self, sim_state: np.ndarray) -> None:
        """Restore a snapshot from :meth:`get_sim_state` (no settling step).

        pymunk's cached contact impulses are not part of the snapshot, so the
        following steps agree with an uninterrupted run only to solver tolerance.
        """
        v = [float(x) for x in sim_state]
        if len(v) != SIM_STATE_DIM:
            raise ValueError(f"sim state must have {SIM_STATE_DIM} values, got {len(v)}")
        self.agent.position = (v[0], v[1])
        self.agent.velocity = (v[5], v[6])
        # Angle first, then position: restores the origin exactly whatever the angle.
        self.block.angle = v[4]
        self.block.position = (v[2], v[3])
        self.block.velocity = (v[7], v[8])
        self.block.angular_velocity = v[9]
        self.space.reindex_shapes_for_body(self.block)
        self.space.reindex_shapes_for_body(self.agent)

    def observation_state(self) -> np.ndarray:
        """(7,) float64: agent x, y, block x, y, block angle mod 2 pi, agent vx, vy."""
        s = self.get_sim_state()
        return np.array([s[0], s[1], s[2], s[3], math.fmod(s[4], 2 * math.pi) % (2 * math.pi), s[5], s[6]])
