"""A learned pose cost: the oracle's state distance, computed from latents instead of the simulator.

The protocol's latent cost (MSE to the goal's slots) cannot tell a placed block from one 20 px
off, and the predictor's slots are not the encoder's: a ridge readout fitted on encoded frames
reads the block 25 steps ahead at 49 px from the predicted slots, while one fitted on the
predicted slots themselves reads it at 26 px (`wag-plan lab fit-pose-readout`). So two linear
readouts are fitted on the dataset's train split, with its recorded states as targets:

* ``encoder``:   one encoded frame's normalised slots + z-scored proprio -> pose; read on the goal
                 image's latents (and on the simulator's encoded frames for ``--model oracle-latent``);
* ``predicted``: one predicted frame's slots + proprio -> pose; read on every rollout step.

Pose = agent x, y, block x, y, block angle (px, rad). The cost of a predicted step is the
oracle's: ``pos_error / 20 px + angle_error / (pi / 9)``, the success criterion's errors in
units of its thresholds. Planning still sees only observations: the states are training
targets of the readouts, like the dataset's actions are of the proposal policy.

The readouts are a checkpoint file of their own (``CHECKPOINT/pose_readout.pt``), tied to the
encoder's slot hash and to the digest of the predictor file they were fitted on.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from envs.geometry import SUCCESS_ANGLE_RAD, SUCCESS_POS_PX
from wag_plan.atomic_io import load_torch_checked, save_torch_atomic
from wag_plan.evaluation.config import LatentCostConfig
from wag_plan.evaluation.protocol import LatentState
from wag_plan.evaluation.world_model.costs import LatentCost

POSE_READOUT_FILE = "pose_readout.pt"
POSE_READOUT_KIND = "pose_readout"


@dataclass(frozen=True)
class PoseReadouts:
    """encoder, predicted: (S * D + 4 + 1, 6) ridge weights (``encoders.pose_readout.PoseReadout``) from
    [flattened slots, proprio, 1] to agent x, y, block x, y, cos, sin of the block angle.
    encoder_hash: the slot encoder both were fitted through; predictor_digest: ``file_digest`` of
    the predictor file whose rollouts the ``predicted`` one was fitted on; fit: how (counts, ridge,
    held-out errors)."""

    encoder: np.ndarray
    predicted: np.ndarray
    encoder_hash: str
    predictor_digest: str
    fit: dict[str, Any]

    def save(self, path: str | os.PathLike) -> None:
        save_torch_atomic(path, {"kind": POSE_READOUT_KIND, "encoder": torch.from_numpy(self.encoder),
                                 "predicted": torch.from_numpy(self.predicted), "encoder_hash": self.encoder_hash,
                                 "predictor_digest": self.predictor_digest, "fit": self.fit})

    @classmethod
    def load(cls, path: str | os.PathLike) -> PoseReadouts:
        checkpoint = load_torch_checked(path, POSE_READOUT_KIND)
        try:
            encoder, predicted = checkpoint["encoder"].numpy(), checkpoint["predicted"].numpy()
            out = cls(encoder, predicted, str(checkpoint["encoder_hash"]), str(checkpoint["predictor_digest"]),
                      dict(checkpoint["fit"]))
        except (KeyError, AttributeError, TypeError) as err:
            raise ValueError(f"{path}: not a complete pose readout file ({err}); refit it with "
                             "`wag-plan lab fit-pose-readout`") from err
        if encoder.shape != predicted.shape or encoder.ndim != 2 or encoder.shape[1] != 6:
            raise ValueError(f"{path}: readout weights of shapes {encoder.shape} and {predicted.shape}; "
                             "expected two (features, 6) arrays")
        return out

    def check_fits(self, path: Path, encoder_hash: str, predictor_digest: str, n_slots: int, slot_dim: int) -> None:
        """Refuse readouts fitted through another encoder, on another predictor, or of another size."""
        if self.encoder_hash != encoder_hash:
            raise ValueError(f"{path} was fitted on the slots of encoder {self.encoder_hash}, but the checkpoint's "
                             f"encoder is {encoder_hash}; refit it: `wag-plan lab fit-pose-readout`")
        if self.predictor_digest != predictor_digest:
            raise ValueError(f"{path} was fitted on the rollouts of a predictor file with digest "
                             f"{self.predictor_digest}, but the checkpoint's is {predictor_digest}; refit it: "
                             "`wag-plan lab fit-pose-readout`")
        if self.encoder.shape[0] != n_slots * slot_dim + 4 + 1:
            raise ValueError(f"{path} reads {self.encoder.shape[0]} features, the model gives "
                             f"{n_slots * slot_dim + 5} ({n_slots} slots of {slot_dim}, 4 proprio, 1)")


def read_pose(slots: Tensor, proprio: Tensor, weights: Tensor) -> Tensor:
    """slots (B, S, D), proprio (B, 4) -> (B, 5) agent x, y, block x, y, angle; differentiable."""
    flat = torch.cat([slots.flatten(-2), proprio, torch.ones_like(proprio[..., :1])], dim=-1)
    out = flat @ weights
    return torch.cat([out[..., :4], torch.atan2(out[..., 5], out[..., 4])[..., None]], dim=-1)


class PoseCost(LatentCost):
    """``pos_error / 20 + angle_error / (pi / 9)`` between the pose read from a predicted step and the
    goal's (module doc). Same interface as the latent cost (last or best step, within budget, the
    proposal's trust region on top); ``slot_weight``, ``proprio_weight`` and ``slot_weights`` are
    not used.

    step_readout: which readout reads the scored steps, "predicted" (a predictor's rollout) or
    "encoder" (encoded simulator frames: the latent oracle)."""

    def __init__(self, config: LatentCostConfig, readouts: PoseReadouts, device: torch.device | str,
                 step_readout: str = "predicted") -> None:
        super().__init__(config)
        if step_readout not in ("predicted", "encoder"):
            raise ValueError(f"step_readout must be 'predicted' or 'encoder', got {step_readout!r}")
        self.readouts = readouts
        self.goal_weights = torch.as_tensor(readouts.encoder, dtype=torch.float32, device=device)
        self.step_weights = torch.as_tensor(getattr(readouts, step_readout), dtype=torch.float32, device=device)

    def __call__(self, predicted: LatentState, goal: LatentState) -> Tensor:
        """predicted, goal: slots (B or 1, S, D), proprio (B or 1, 4) -> costs (B,)."""
        return self._distance(predicted, self.step_weights, goal)

    def of_encoded(self, encoded: LatentState, goal: LatentState) -> Tensor:
        """Encoded frames are read by the encoder readout, whatever the scored steps' readout."""
        return self._distance(encoded, self.goal_weights, goal)

    def _distance(self, state: LatentState, weights: Tensor, goal: LatentState) -> Tensor:
        step = read_pose(state.slots.float(), state.proprio.float(), weights)
        target = read_pose(goal.slots.float(), goal.proprio.float(), self.goal_weights)
        pos_error = (step[..., :4] - target[..., :4]).square().sum(dim=-1).clamp_min(1e-12).sqrt()
        turn = step[..., 4] - target[..., 4]
        angle_error = torch.atan2(torch.sin(turn), torch.cos(turn)).abs()
        return pos_error / SUCCESS_POS_PX + angle_error / SUCCESS_ANGLE_RAD


def pose_cost_header(readouts: PoseReadouts) -> dict[str, Any]:
    """What results record of the pose cost (part of the resume fingerprint)."""
    return {"space": "pose", "formula": f"pos_error/{SUCCESS_POS_PX:g} + angle_error/(pi/{math.pi / SUCCESS_ANGLE_RAD:.0f})"
            " between the pose read from each predicted step and the goal image's",
            "readout_fit": readouts.fit}
