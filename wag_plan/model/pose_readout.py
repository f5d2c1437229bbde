"""A linear readout of object poses from one frame's latent tokens, in pixels and radians.

The planner compares latents, but success is judged in pixels (20 px, pi/9). To
say how precisely a latent state *locates* the objects, a ridge regression maps
one frame's normalised slots and z-scored proprio to the agent's x, y and the
block's x, y, cos(angle), sin(angle); its errors on held-out frames are the
encoder's precision (true slots) or the predictor's (predicted slots). A
diagnostic only: nothing in planning uses it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.geometry import SUCCESS_ANGLE_RAD, SUCCESS_POS_PX, goal_errors


def _features(slots: np.ndarray, proprio: np.ndarray) -> np.ndarray:
    """slots (..., S, D), proprio (..., 4) -> (..., S * D + 4 + 1), the last column a constant 1."""
    flat = np.asarray(slots, dtype=np.float64).reshape(*slots.shape[:-2], -1)
    ones = np.ones((*flat.shape[:-1], 1))
    return np.concatenate([flat, np.asarray(proprio, dtype=np.float64), ones], axis=-1)


def _targets(states: np.ndarray) -> np.ndarray:
    """(..., >=5) agent x, y, block x, y, angle -> (..., 6) agent x, y, block x, y, cos, sin."""
    s = np.asarray(states, dtype=np.float64)
    return np.stack([s[..., 0], s[..., 1], s[..., 2], s[..., 3], np.cos(s[..., 4]), np.sin(s[..., 4])], axis=-1)


@dataclass(frozen=True)
class PoseReadout:
    """weights: (S * D + 4 + 1, 6) ridge solution.

    The features are used as the predictor sees them (slots and proprio already
    normalised), not standardised per dimension: a dimension that barely varies
    in encoded frames would otherwise get a huge weight and turn a predictor's
    small error there into hundreds of pixels.
    """

    weights: np.ndarray

    @classmethod
    def fit(cls, slots: np.ndarray, proprio: np.ndarray, states: np.ndarray, ridge: float = 1.0) -> PoseReadout:
        """slots (N, S, D) and proprio (N, 4) in the predictor's normalised space; states (N, >=5)."""
        x = _features(slots, proprio)
        gram = x.T @ x + ridge * np.eye(x.shape[1])
        return cls(np.linalg.solve(gram, x.T @ _targets(states)))

    def predict(self, slots: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        """(..., S, D), (..., 4) -> (..., 5) agent x, y, block x, y, angle (the observation layout)."""
        out = _features(slots, proprio) @ self.weights
        return np.concatenate([out[..., :4], np.arctan2(out[..., 5], out[..., 4])[..., None]], axis=-1)


def pose_errors(estimate: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Median errors of pose estimates (..., 5) against true states (..., >=5), and the fraction
    that the success criterion would accept as "at" the true state (joint 20 px and pi/9)."""
    est, true = np.asarray(estimate, dtype=np.float64), np.asarray(truth, dtype=np.float64)
    agent = np.linalg.norm(est[..., 0:2] - true[..., 0:2], axis=-1)
    block = np.linalg.norm(est[..., 2:4] - true[..., 2:4], axis=-1)
    joint, angle = goal_errors(est, true)
    within = (joint < SUCCESS_POS_PX) & (angle < SUCCESS_ANGLE_RAD)
    return {"agent_px": float(np.median(agent)), "block_px": float(np.median(block)),
            "angle_rad": float(np.median(angle)), "within_success": float(within.mean())}
