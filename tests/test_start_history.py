"""A window's history as an evaluation episode's start gives it (wag_plan/lab/start_history.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wag_plan.evaluation.config import ProtocolConfig
from wag_plan.evaluation.loop import EpisodeTrace, build_request
from wag_plan.model.rollout import WindowBatch
from wag_plan.lab.start_history import pad_history

F, TH, TP = 5, 3, 2


def _trajectory(steps: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    return rng.normal(size=(steps + 1, 4)).astype(np.float32), rng.normal(size=(steps, 2)).astype(np.float32)


def _window(proprio: np.ndarray, actions: np.ndarray, start: int) -> WindowBatch:
    """A window of T_h + T_p frames F steps apart from ``start``: proprio stands in for the slots too."""
    frames = start + F * np.arange(TH + TP)
    blocks = np.stack([actions[t:t + F].reshape(-1) for t in frames[:-1]])  # (T - 1, 10)
    slots = torch.from_numpy(proprio[frames])[None, :, None, :].repeat(1, 1, 2, 1)  # (1, T, 2 "slots", 4)
    return WindowBatch(slots, torch.from_numpy(proprio[frames])[None], torch.from_numpy(blocks)[None])


@pytest.mark.parametrize("t", [0, 5])
def test_a_padded_window_is_the_history_the_evaluation_builds_at_an_episodes_start(t: int) -> None:
    proprio, actions = _trajectory(60)
    begin = 2 * F  # the evaluation episode starts here; the window below reaches back before it
    trace = EpisodeTrace(pixels=[np.zeros((8, 8, 3), np.uint8)] * (t + 1), proprio=list(proprio[begin:begin + t + 1]),
                         state=[np.zeros(7, np.float32)] * (t + 1), actions=list(actions[begin:begin + t]),
                         plans=[], plan_steps=[])
    request = build_request([trace], [0], t, ProtocolConfig(frameskip=F, history_len=TH),
                            np.zeros((1, 8, 8, 3), np.uint8), np.zeros((1, 7), np.float32), 50, with_state=False)
    lost = (TH - 1) - t // F  # history frames before the episode's start
    window = _window(proprio, actions, begin + t - F * (TH - 1))
    padded = pad_history(window, torch.tensor([lost]), torch.zeros(10))
    np.testing.assert_array_equal(padded.proprio[0, :TH].numpy(), request.history_proprio[0])
    np.testing.assert_array_equal(padded.actions[0, :TH - 1].numpy(), request.history_actions[0].reshape(TH - 1, -1))
    np.testing.assert_array_equal(padded.slots[0, :TH, 0].numpy(), request.history_proprio[0])
    # The future, and the block that leads into it, are untouched.
    assert torch.equal(padded.proprio[:, TH:], window.proprio[:, TH:])
    assert torch.equal(padded.actions[:, TH - 1:], window.actions[:, TH - 1:])


def test_padding_zero_leaves_a_window_as_it_was_and_the_zero_block_is_the_one_given() -> None:
    proprio, actions = _trajectory(60)
    window = _window(proprio, actions, 20)
    batch = WindowBatch(*(torch.cat([x, x]) for x in (window.slots, window.proprio, window.actions)))
    zero_block = torch.arange(10, dtype=torch.float32)
    padded = pad_history(batch, torch.tensor([0, 2]), zero_block)
    assert all(torch.equal(a[0], b[0]) for a, b in zip((padded.slots, padded.proprio, padded.actions),
                                                      (batch.slots, batch.proprio, batch.actions)))
    assert torch.equal(padded.actions[1, 0], zero_block) and torch.equal(padded.actions[1, 1], zero_block)
    assert torch.equal(padded.slots[1, 0], batch.slots[1, 2]) and torch.equal(padded.slots[1, 1], batch.slots[1, 2])
    assert torch.equal(batch.slots[1, 0], window.slots[0, 0])  # the input is not modified
