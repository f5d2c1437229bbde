"""Batched rollouts in the true simulator, for the oracle (numpy + pymunk only: cheap to spawn)."""

from __future__ import annotations

import numpy as np

from envs.geometry import goal_errors
from envs.physics import PushTWorld
from envs.pusht_env import RELATIVE_ACTION_HIGH, RELATIVE_ACTION_LOW, RELATIVE_ACTION_SCALE


def rollout_states(snapshots: np.ndarray, actions_rel: np.ndarray, every_step: bool = True,
                   with_velocity: bool = False) -> np.ndarray:
    """Observation states of every candidate after each step (or, ``every_step=False``, the last).

    snapshots: (P, 10) start snapshots; actions_rel: (P, N, T, 2) relative actions.
    Returns (P, N, T or 1, 5): agent x, y, block x, y, angle (unwrapped) after steps 1..T (or T);
    with ``with_velocity`` (P, N, T or 1, 7), the agent's vx, vy appended (what a frame's proprio reads).

    Each candidate runs in a freshly built world: reusing one would carry
    pymunk's cached contact impulses from one candidate into the next, making
    costs depend on evaluation order (and so on how work is split over workers).
    Actions outside the env's space ``Box(-1, 1)`` are clipped into it, as the env's
    ``step`` does (actions inside it are unchanged, bit for bit).
    """
    actions_rel = np.clip(actions_rel, RELATIVE_ACTION_LOW, RELATIVE_ACTION_HIGH)
    p, n, steps, _ = actions_rel.shape
    width = 7 if with_velocity else 5  # the snapshot's first 7 values are the observation layout
    out = np.empty((p, n, steps if every_step else 1, width))
    for i in range(p):
        for j in range(n):
            world = PushTWorld()
            world.set_sim_state(snapshots[i])
            agent = world.agent
            for k, a in enumerate(actions_rel[i, j]):
                px, py = agent.position
                world.step_to_target(px + RELATIVE_ACTION_SCALE * float(a[0]), py + RELATIVE_ACTION_SCALE * float(a[1]))
                if every_step:  # reading the state costs ~12% of a step: only when it is used
                    out[i, j, k] = world.get_sim_state()[:width]
            if not every_step:
                out[i, j, 0] = world.get_sim_state()[:width]
    return out


def rollout_costs(snapshots: np.ndarray, goals: np.ndarray, actions_rel: np.ndarray,
                  pos_scale: float, angle_scale: float, over: str = "last") -> np.ndarray:
    """(P, 10), (P, >=5), (P, N, T, 2) -> (P, N) ``pos_error / pos_scale + angle_error / angle_scale``
    after the last step (``over="last"``) or at the best step (``"min"``)."""
    if over not in ("last", "min"):
        raise ValueError(f"over must be 'last' or 'min', got {over!r}")
    states = rollout_states(snapshots, actions_rel, every_step=over == "min")
    pos, ang = goal_errors(states, np.asarray(goals)[:, None, None, :5])
    return (pos / pos_scale + ang / angle_scale).min(axis=-1)
