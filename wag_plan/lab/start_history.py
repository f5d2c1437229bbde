"""A window's history as an evaluation episode's start gives it (`lab probe-predictor`).

At an episode's start the planner has one real frame, and the evaluation fills the history the
model wants the way ``wag_plan/evaluation/loop.py`` documents: the missing frames repeat the first
real one and the missing action blocks are the zero relative action ("the agent stood still").
With the published CEM three plan calls in four are made from such a history (the first of each
episode), which no expert window shows. ``pad_history`` rebuilds it from a dataset window, so the
probe can measure how much worse a predictor that reads T_h > 1 frames does there. (Training on
such windows as well, `train --history-padding`, gave no measurable gain and was removed: git
ad1c379, docs/EXPERIMENTS.md "The history an evaluation episode starts with".)
"""

from __future__ import annotations

import torch
from torch import Tensor

from wag_plan.model.rollout import WindowBatch


def pad_history(window: WindowBatch, padding: Tensor, zero_block: Tensor) -> WindowBatch:
    """The window with its ``padding[i]`` oldest frames replaced by a copy of frame ``padding[i]``
    (slots and proprio) and the blocks between them by ``zero_block``, the zero relative action
    as the model's statistics z-score it (10,). padding: (batch,) int64 in 0 .. T_h - 1; the
    frames from ``padding[i]`` on and every later block are unchanged."""
    rows = torch.arange(padding.shape[0])
    slots, proprio, actions = window.slots.clone(), window.proprio.clone(), window.actions.clone()
    kept_slots, kept_proprio = window.slots[rows, padding], window.proprio[rows, padding]
    for j in range(int(padding.max().item()) if padding.numel() else 0):
        lost = padding > j  # frame j and block j (frame j -> j + 1) lie before the first real frame
        slots[:, j] = torch.where(lost[:, None, None], kept_slots, slots[:, j])
        proprio[:, j] = torch.where(lost[:, None], kept_proprio, proprio[:, j])
        actions[:, j] = torch.where(lost[:, None], zero_block.to(actions), actions[:, j])
    return WindowBatch(slots, proprio, actions)
