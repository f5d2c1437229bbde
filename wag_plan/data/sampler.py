"""Sampling fixed-length windows of frames and action blocks from a split."""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np

from wag_plan.data.format import Split
from wag_plan.data.windows import action_blocks, frame_rows, window_starts


class WindowSampler:
    """Windows of ``n_frames`` frames at ``frameskip`` that never cross an episode end.

    A batch is a dict: each of ``fields`` as (B, n_frames, ...) arrays,
    ``actions`` (B, n_frames - 1, 2 * frameskip) relative action blocks,
    ``rows`` (B, n_frames) the frames' row indices and ``episode`` (B,).
    """

    def __init__(self, split: Split, n_frames: int, frameskip: int,
                 fields: Sequence[str] = ("pixels", "proprio")) -> None:
        missing = [f for f in fields if split.arrays.get(f) is None]
        if missing:
            raise ValueError(f"split {split.folder} has no arrays {missing}")
        self.split = split
        self.n_frames = n_frames
        self.frameskip = frameskip
        self.fields = tuple(fields)
        self.starts = window_starts(split.episode_ends, n_frames, frameskip)
        if len(self.starts) == 0:
            raise ValueError(f"no episode of {split.folder} is long enough for {n_frames} frames at frameskip "
                             f"{frameskip}")

    def __len__(self) -> int:
        return len(self.starts)

    def get(self, indices: np.ndarray) -> dict[str, np.ndarray]:
        """The windows with these indices into ``starts``. indices: (B,) int."""
        starts = self.starts[np.asarray(indices, dtype=np.int64)]
        rows = frame_rows(starts, self.n_frames, self.frameskip)
        # Sorted unique reads keep memory-mapped access sequential.
        flat, inverse = np.unique(rows.reshape(-1), return_inverse=True)
        batch: dict[str, np.ndarray] = {}
        for name in self.fields:
            values = np.asarray(self.split.arrays[name][flat])[inverse]
            batch[name] = values.reshape(*rows.shape, *values.shape[1:])
        batch["actions"] = action_blocks(self.split.arrays["action_rel"], starts, self.n_frames, self.frameskip)
        batch["rows"] = rows
        batch["episode"] = self.split.episode_index(starts)
        return batch

    def batches(self, batch_size: int, seed: int) -> Iterator[dict[str, np.ndarray]]:
        """One epoch: every window exactly once, in an order fixed by ``seed``."""
        order = np.random.default_rng(seed).permutation(len(self.starts))
        for i in range(0, len(order), batch_size):
            yield self.get(order[i:i + batch_size])

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """``batch_size`` windows drawn uniformly with replacement."""
        return self.get(rng.integers(0, len(self.starts), size=batch_size))
