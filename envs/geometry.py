"""PushT geometry: the T's polygons, poses, the success criterion and goal-zone coverage.

Pure numpy, no physics: used by the simulator, the renderer, data statistics
and evaluation alike, so that all of them agree on what "at the goal" means.
"""

from __future__ import annotations

import math

import numpy as np

WORLD_SIZE = 512
AGENT_RADIUS = 15.0
# The T in the block's local frame (px). The body origin is the crossbar's outer edge midpoint.
T_CROSSBAR = np.array([(-60.0, 30.0), (60.0, 30.0), (60.0, 0.0), (-60.0, 0.0)])
T_STEM = np.array([(-15.0, 30.0), (-15.0, 120.0), (15.0, 120.0), (15.0, 30.0)])
T_AREA = 120.0 * 30.0 + 30.0 * 90.0
GOAL_ZONE_POSE = (256.0, 256.0, math.pi / 4)

SUCCESS_POS_PX = 20.0
SUCCESS_ANGLE_RAD = math.pi / 9
COVERAGE_SUCCESS = 0.95


def t_polygons(x: float, y: float, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """World vertices (4, 2) of the crossbar and the stem of a T at pose (x, y, angle).

    Matches pymunk's ``body.local_to_world``: rotate about the body origin, then translate.
    """
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    origin = np.array([x, y])
    return T_CROSSBAR @ rot.T + origin, T_STEM @ rot.T + origin


def wrap_angle(angle: float | np.ndarray) -> float | np.ndarray:
    """Angle in [0, 2 pi)."""
    return np.mod(angle, 2 * np.pi)


def angle_distance(a: float | np.ndarray, b: float | np.ndarray) -> float | np.ndarray:
    """Smallest absolute difference between two angles, in [0, pi]."""
    d = np.abs(wrap_angle(a) - wrap_angle(b))
    return np.minimum(d, 2 * np.pi - d)


def goal_errors(state: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position and angle errors of the published PushT criterion.

    state, goal: (..., >=5) with agent x, y, block x, y, block angle first.
    pos_error is the L2 norm over agent xy AND block xy together (px): the agent counts.
    Returns (pos_error, angle_error), each of shape (...).
    """
    state = np.asarray(state, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64)
    pos_error = np.linalg.norm(goal[..., 0:4] - state[..., 0:4], axis=-1)
    return pos_error, angle_distance(goal[..., 4], state[..., 4])


def is_goal_reached(state: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Success iff pos_error < 20 px and angle_error < pi / 9. Shapes as in :func:`goal_errors`."""
    pos_error, angle_error = goal_errors(state, goal)
    return (pos_error < SUCCESS_POS_PX) & (angle_error < SUCCESS_ANGLE_RAD)


def _polygon_area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: the part of convex ``subject`` inside convex ``clip`` (any winding)."""
    # Orientation of the clip polygon decides which side of each edge is "inside".
    orient = np.sign(np.cross(clip[1] - clip[0], clip[2] - clip[1]))
    output = list(subject)
    for i in range(len(clip)):
        a, b = clip[i], clip[(i + 1) % len(clip)]
        edge = b - a
        inputs, output = output, []
        if not inputs:
            break

        def side(p: np.ndarray) -> float:
            return orient * float(edge[0] * (p[1] - a[1]) - edge[1] * (p[0] - a[0]))

        for j, p in enumerate(inputs):
            q = inputs[j - 1]
            sp, sq = side(p), side(q)
            if sp >= 0:
                if sq < 0:
                    output.append(q + (p - q) * (sq / (sq - sp)))
                output.append(p)
            elif sq >= 0:
                output.append(q + (p - q) * (sq / (sq - sp)))
    return np.array(output) if output else np.zeros((0, 2))


def goal_zone_coverage(block_pose: tuple[float, float, float], goal_pose: tuple[float, float, float] = GOAL_ZONE_POSE) -> float:
    """Fraction of the goal zone's area covered by the block (gym-pusht's reward quantity).

    Exact polygon clipping: the T is two non-overlapping convex boxes, so the overlap
    of two Ts is the sum of the four box-box overlaps.
    """
    block = t_polygons(*block_pose)
    goal = t_polygons(*goal_pose)
    overlap = sum(_polygon_area(_clip_convex(b, g)) for b in block for g in goal)
    return min(1.0, overlap / T_AREA)
