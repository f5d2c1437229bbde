"""PushT geometry: the T's polygons, poses, the success criterion and goal-zone coverage.

Pure numpy, no physics: used by the simulator, the renderer, data statistics
and evaluation alike, so that all of them agree on what "at the goal" means.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache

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
_TWO_PI = 2 * math.pi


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
    d = goal[..., 0:4] - state[..., 0:4]
    # sqrt of a left-to-right sum of squares: the same float operations as goal_errors_scalar.
    pos_error = np.sqrt(((d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2])
                        + d[..., 3] * d[..., 3])
    return pos_error, angle_distance(goal[..., 4], state[..., 4])


def goal_errors_scalar(state: Sequence[float], goal: Sequence[float]) -> tuple[float, float]:
    """:func:`goal_errors` for one state, in plain floats (the env calls it every step).

    Bit-identical to :func:`goal_errors`: same operations in the same order.
    """
    d0, d1 = goal[0] - state[0], goal[1] - state[1]
    d2, d3 = goal[2] - state[2], goal[3] - state[3]
    pos_error = math.sqrt(((d0 * d0 + d1 * d1) + d2 * d2) + d3 * d3)
    d = abs(goal[4] % _TWO_PI - state[4] % _TWO_PI)
    return pos_error, min(d, _TWO_PI - d)


def is_goal_reached(state: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Success iff pos_error < 20 px and angle_error < pi / 9. Shapes as in :func:`goal_errors`."""
    pos_error, angle_error = goal_errors(state, goal)
    return (pos_error < SUCCESS_POS_PX) & (angle_error < SUCCESS_ANGLE_RAD)


# --- goal-zone coverage ------------------------------------------------------------------
# The T is two boxes; each box is described by its centre and its half extents in the
# block frame. Overlap of two Ts = sum of the four box-box overlaps (the boxes of one T
# do not overlap each other).
_BOXES = tuple(
    ((float(p[:, 0].mean()), float(p[:, 1].mean())), float(np.hypot(*(p.max(0) - p.min(0)) / 2)))
    for p in (T_CROSSBAR, T_STEM)
)  # ((centre x, centre y), circumradius) per box
# Smallest circle about a point of the symmetry axis holding the whole T: centre (0, c) with
# equal distance to the crossbar's outer corners and the stem's foot corners.
_T_CIRCLE_Y = (15.0**2 + 120.0**2 - 60.0**2) / (2 * 120.0)
_T_CIRCLE_R = max(math.hypot(x, y - _T_CIRCLE_Y) for x, y in np.vstack([T_CROSSBAR, T_STEM]))


def _t_boxes(x: float, y: float, angle: float) -> list[list[tuple[float, float]]]:
    """World vertices of the crossbar and the stem as float tuples (same values as t_polygons)."""
    c, s = math.cos(angle), math.sin(angle)
    return [[(vx * c - vy * s + x, vx * s + vy * c + y) for vx, vy in box.tolist()]
            for box in (T_CROSSBAR, T_STEM)]


def _convex_overlap_area(subject: list[tuple[float, float]], clip: list[tuple[float, float]]) -> float:
    """Area of the intersection of two convex polygons (Sutherland-Hodgman, any winding)."""
    (ax0, ay0), (ax1, ay1), (ax2, ay2) = clip[0], clip[1], clip[2]
    # The clip polygon's orientation decides which side of an edge is "inside".
    orient = 1.0 if (ax1 - ax0) * (ay2 - ay1) - (ay1 - ay0) * (ax2 - ax1) >= 0 else -1.0
    poly = subject
    n = len(clip)
    for i in range(n):
        ax, ay = clip[i]
        bx, by = clip[(i + 1) % n]
        ex, ey = (bx - ax) * orient, (by - ay) * orient
        out: list[tuple[float, float]] = []
        qx, qy = poly[-1]
        sq = ex * (qy - ay) - ey * (qx - ax)
        for px, py in poly:
            sp = ex * (py - ay) - ey * (px - ax)
            if sp >= 0:
                if sq < 0:
                    t = sq / (sq - sp)
                    out.append((qx + (px - qx) * t, qy + (py - qy) * t))
                out.append((px, py))
            elif sq >= 0:
                t = sq / (sq - sp)
                out.append((qx + (px - qx) * t, qy + (py - qy) * t))
            qx, qy, sq = px, py, sp
        poly = out
        if len(poly) < 3:
            return 0.0
    # Shoelace formula.
    area = 0.0
    qx, qy = poly[-1]
    for px, py in poly:
        area += qx * py - qy * px
        qx, qy = px, py
    return 0.5 * abs(area)


@lru_cache(maxsize=16)
def _goal_geometry(goal_pose: tuple[float, float, float]):
    boxes = _t_boxes(*goal_pose)
    c, s = math.cos(goal_pose[2]), math.sin(goal_pose[2])
    centres = [(bx * c - by * s + goal_pose[0], bx * s + by * c + goal_pose[1]) for (bx, by), _ in _BOXES]
    t_centre = (-_T_CIRCLE_Y * s + goal_pose[0], _T_CIRCLE_Y * c + goal_pose[1])
    return boxes, centres, t_centre


def goal_zone_coverage(block_pose: tuple[float, float, float],
                       goal_pose: tuple[float, float, float] = GOAL_ZONE_POSE) -> float:
    """Fraction of the goal zone's area covered by the block (gym-pusht's reward quantity).

    Exact polygon clipping: the T is two non-overlapping convex boxes, so the overlap
    of two Ts is the sum of the four box-box overlaps. Bounding circles skip pairs
    that cannot touch (the common case), which does not change the result.
    """
    x, y, angle = (float(v) for v in block_pose)
    goal_boxes, goal_centres, (gx, gy) = _goal_geometry(tuple(float(v) for v in goal_pose))
    c, s = math.cos(angle), math.sin(angle)
    # Whole-T early-out: farther apart than two bounding radii means no overlap at all.
    tx, ty = -_T_CIRCLE_Y * s + x, _T_CIRCLE_Y * c + y
    if (tx - gx) ** 2 + (ty - gy) ** 2 >= (2.0 * _T_CIRCLE_R) ** 2:
        return 0.0
    block_boxes = _t_boxes(x, y, angle)
    overlap = 0.0
    for ((bx, by), br), block_box in zip(_BOXES, block_boxes):
        cx, cy = bx * c - by * s + x, bx * s + by * c + y
        for ((_, gr), goal_box, (gcx, gcy)) in zip(_BOXES, goal_boxes, goal_centres):
            if (cx - gcx) ** 2 + (cy - gcy) ** 2 < (br + gr) ** 2:
                overlap += _convex_overlap_area(block_box, goal_box)
    return min(1.0, overlap / T_AREA)
