"""Window indexing over flat per-step rows split into episodes by ``episode_ends``.

A window of ``n_frames`` frames at frameskip ``f`` starting at row ``t`` holds
frames ``t, t+f, ..., t+(n_frames-1)f`` and never crosses an episode end.
Between frame k and k+1 lies the action block of rows ``t+kf .. t+kf+f-1``,
flattened step-major to ``2f`` numbers (x0, y0, x1, y1, ...).
"""

from __future__ import annotations

import numpy as np


def window_span(n_frames: int, frameskip: int) -> int:
    """Rows covered by one window, first and last frame included."""
    if n_frames < 1 or frameskip < 1:
        raise ValueError(f"n_frames and frameskip must be >= 1, got {n_frames} and {frameskip}")
    return (n_frames - 1) * frameskip + 1


def window_starts(episode_ends: np.ndarray, n_frames: int, frameskip: int) -> np.ndarray:
    """Every start row whose window fits inside its episode.

    episode_ends: (E,) cumulative exclusive ends. Returns (M,) int64, increasing.
    """
    span = window_span(n_frames, frameskip)
    ends = np.asarray(episode_ends, dtype=np.int64)
    begins = np.concatenate([[0], ends[:-1]])
    pieces = [np.arange(b, e - span + 1, dtype=np.int64) for b, e in zip(begins, ends) if e - b >= span]
    return np.concatenate(pieces) if pieces else np.zeros(0, dtype=np.int64)


def frame_rows(starts: np.ndarray, n_frames: int, frameskip: int) -> np.ndarray:
    """Rows of each window's frames. starts: (B,). Returns (B, n_frames) int64."""
    return np.asarray(starts, dtype=np.int64)[:, None] + frameskip * np.arange(n_frames, dtype=np.int64)[None, :]


def action_blocks(actions: np.ndarray, starts: np.ndarray, n_frames: int, frameskip: int) -> np.ndarray:
    """The action blocks between consecutive frames.

    actions: (N, A) per-row actions; starts: (B,). Returns (B, n_frames - 1, frameskip * A).
    """
    starts = np.asarray(starts, dtype=np.int64)
    rows = starts[:, None] + np.arange((n_frames - 1) * frameskip, dtype=np.int64)[None, :]
    picked = np.asarray(actions[rows.reshape(-1)])
    return picked.reshape(len(starts), n_frames - 1, frameskip * picked.shape[-1])
