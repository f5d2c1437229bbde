"""An ensemble of latent predictors over one encoder: plans are scored by the members' mean cost.

Why: a single predictor's errors are what the planner exploits (``wag-plan lab
check-exploitation``: CEM's plan costs less in the model than the recorded,
goal-reaching actions in nearly every episode). Averaging the cost over
predictors trained apart (another seed, another message function) penalises a
plan on which they disagree: with a squared-error cost, the mean over members
of ``|pred_m - goal|^2`` is ``|mean_m pred_m - goal|^2`` plus the members'
spread around their mean. (This is PETS' and MOPO's remedy for model
exploitation, with the spread as an implicit penalty rather than a tuned one.)

Each member keeps its own normalisation statistics (two runs on re-collected
data differ in the last digits): the planner works in the first member's
latent space, and every other member's inputs and outputs are converted
through raw encoder slots and raw proprio / actions on the way in and out.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from wag_plan.evaluation.protocol import LatentState
from wag_plan.evaluation.world_model.latent_model import EncoderPredictorModel, load_predictor_for
from wag_plan.model.normalization import NormStats


class _Member:
    """One predictor of the ensemble, seen from the first member's latent space.

    ``convert`` False when its statistics are the first member's (nothing to convert, exactly)."""

    def __init__(self, model: EncoderPredictorModel, space: NormStats) -> None:
        self.model, self.space = model, space
        self.convert = model.stats.to_dict() != space.to_dict()

    def _to_member(self, x: LatentState, actions: Sequence[Tensor]) -> tuple[LatentState, list[Tensor]]:
        s, m = self.space, self.model.stats
        state = LatentState(m.normalize_slots(s.denormalize_slots(x.slots)),
                            m.normalize_proprio(s.denormalize_proprio(x.proprio)))
        return state, [m.normalize_actions(s.denormalize_actions(a)) for a in actions]

    def _from_member(self, x: LatentState) -> LatentState:
        s, m = self.space, self.model.stats
        return LatentState(s.normalize_slots(m.denormalize_slots(x.slots)),
                           s.normalize_proprio(m.denormalize_proprio(x.proprio)))

    def rollout(self, history: LatentState, history_actions: Tensor, candidates: Tensor,
                final_only: bool) -> LatentState:
        if not self.convert:
            return self.model.rollout(history, history_actions, candidates, final_only=final_only)
        history, (history_actions, candidates) = self._to_member(history, (history_actions, candidates))
        return self._from_member(self.model.rollout(history, history_actions, candidates, final_only=final_only))


class EnsembleModel:
    """:class:`~wag_plan.evaluation.protocol.LatentWorldModel` over one encoder and M predictors.

    members: EncoderPredictorModels sharing one encoder; the first one's normalisation is the
    planner's latent space (encode, actions, decode, graph all go through it).
    ``member_rollouts`` gives each member's prediction, which the latent planning agent scores
    one by one and averages; ``rollout`` gives their mean (videos and other single-rollout readers).
    """

    def __init__(self, members: Sequence[EncoderPredictorModel]) -> None:
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least 2 predictors, got {len(members)}")
        first = members[0]
        for index, member in enumerate(members[1:], start=1):
            if member.encoder is not first.encoder:
                raise ValueError(f"ensemble member {index} reads another encoder; members share the first's")
            mine = (member.history_len, member.frameskip, member.action_dim)
            theirs = (first.history_len, first.frameskip, first.action_dim)
            if mine != theirs:
                raise ValueError(f"ensemble member {index} was trained with (history_len, frameskip, action_dim) "
                                 f"= {mine}, the first member with {theirs}; members must plan the same blocks")
        self.first = first
        self.members = [_Member(m, first.stats) for m in members]
        self.encoder, self.stats, self.predictor = first.encoder, first.stats, first.predictor
        self.device, self.history_len, self.frameskip = first.device, first.history_len, first.frameskip
        self.action_dim, self.observes_state = first.action_dim, first.observes_state

    @property
    def slot_cost_scale(self) -> float:
        """The members share one encoder and its normalisation (checked above): the first's scale."""
        return self.first.slot_cost_scale

    def __len__(self) -> int:
        return len(self.members)

    def encode(self, pixels: np.ndarray, proprio: np.ndarray, state: np.ndarray | None = None) -> LatentState:
        return self.first.encode(pixels, proprio, state)

    def normalize_actions(self, blocks: np.ndarray) -> Tensor:
        return self.first.normalize_actions(blocks)

    def denormalize_actions(self, tokens: Tensor) -> np.ndarray:
        return self.first.denormalize_actions(tokens)

    def member_rollouts(self, history: LatentState, history_actions: Tensor, candidates: Tensor,
                        final_only: bool = False) -> list[LatentState]:
        """Each member's prediction, in the first member's space: M LatentStates (B, H or 1, ...)."""
        return [m.rollout(history, history_actions, candidates, final_only) for m in self.members]

    def rollout(self, history: LatentState, history_actions: Tensor, candidates: Tensor,
                final_only: bool = False) -> LatentState:
        """The members' mean prediction (B, H, ...): all H steps, whatever ``final_only`` says,
        since members may return different step counts for it."""
        preds = self.member_rollouts(history, history_actions, candidates, final_only=False)
        return LatentState(torch.stack([p.slots for p in preds]).mean(0), torch.stack([p.proprio for p in preds]).mean(0))

    @property
    def can_decode(self) -> bool:
        return self.first.can_decode

    def decode(self, slots: Tensor) -> tuple[Tensor, Tensor]:
        return self.first.decode(slots)

    def slot_graph(self, slots: Tensor) -> Tensor:
        return self.first.slot_graph(slots)


def load_ensemble(first: EncoderPredictorModel, predictor_paths: Sequence[str | os.PathLike],
                  model: str, device: torch.device) -> EnsembleModel:
    """``first`` (a checkpoint's encoder + predictor) and the predictors at ``predictor_paths``, each
    checked to be a ``model`` predictor trained on the slots of ``first``'s encoder."""
    members = [first]
    for path in map(Path, predictor_paths):
        if not path.is_file():
            raise FileNotFoundError(f"--ensemble predictor not found: {path} (give predictor .pt files, e.g. a "
                                    "`wag-plan train` run's best.pt)")
        loaded = load_predictor_for(path, model, first.encoder, device)
        members.append(EncoderPredictorModel(first.encoder, loaded.predictor, loaded.stats, device,
                                             first.encode_chunk))
    return EnsembleModel(members)
