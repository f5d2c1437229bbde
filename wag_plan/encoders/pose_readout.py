"""A linear readout of object poses from one frame's latent tokens, in pixels and radians.

The planner compares latents, but success is judged in pixels (20 px, pi/9). To
say how precisely a latent state *locates* the objects, a ridge regression maps
one frame's normalised slots and z-scored proprio to the agent's x, y and the
block's x, y, cos(angle), sin(angle); its errors on held-out frames are the
encoder's precision (true slots) or the predictor's (predicted slots).
`encoder-report` reports them for the encoder's slots, `wag-plan lab probe-predictor` for the
predictor's; the pose cost (``evaluation.world_model.pose_cost``) plans on two such readouts
fitted by `wag-plan lab fit-pose-readout`. It lives with the encoders, the lowest layer that
uses it (model, evaluation and lab import it from here).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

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


def fit_frame_readout(data_dir: Path, train_slots: np.ndarray, stats: Any, frames: int, rng: np.random.Generator,
                      ridge: float) -> tuple[PoseReadout, int]:
    """A readout of encoded frames: ``frames`` train rows drawn with ``rng``, their cached slots
    ``train_slots`` (N, S, D) normalised by ``stats`` (a ``NormStats``) and z-scored proprio -> their
    recorded poses. Returns the readout and the number of frames it was fitted on."""
    rows = np.sort(rng.choice(len(train_slots), min(frames, len(train_slots)), replace=False))
    proprio = np.load(Path(data_dir) / "train" / "proprio.npy", mmap_mode="r")[rows]
    readout = PoseReadout.fit(stats.normalize_slots(np.asarray(train_slots[rows], dtype=np.float32)),
                              stats.normalize_proprio(np.asarray(proprio, dtype=np.float32)),
                              np.load(Path(data_dir) / "train" / "state.npy", mmap_mode="r")[rows], ridge=ridge)
    return readout, len(rows)


def future_states(data_dir: Path, split: str, starts: np.ndarray, history_len: int, pred_len: int,
                  frameskip: int) -> np.ndarray:
    """Recorded states (n, pred_len, 7) of the future frames of windows starting at ``starts``."""
    from wag_plan.data.windows import frame_rows

    rows = frame_rows(starts, history_len + pred_len, frameskip)[:, history_len:]
    states = np.load(Path(data_dir) / split / "state.npy", mmap_mode="r")
    return np.asarray(states[rows.reshape(-1)]).reshape(*rows.shape, -1)


def errors_by_step(readout: PoseReadout, slots: np.ndarray, proprio: np.ndarray,
                   states: np.ndarray) -> list[dict[str, float]]:
    """``pose_errors`` of the readout at every step: slots (n, T, S, D), proprio (n, T, 4), states (n, T, >=5)."""
    return [pose_errors(readout.predict(slots[:, k], proprio[:, k]), states[:, k]) for k in range(states.shape[1])]
