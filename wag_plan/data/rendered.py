"""Pixels drawn on demand from stored simulator states, for datasets too large to hold raw frames.

The renderer is deterministic, so a split can store only ``sim_state.npy`` and draw its
frames when they are read: ``RenderedPixels`` stands where the memory-mapped
``pixels.npy`` would, with the same shape, dtype and indexing, and returns the same bytes
``wag-plan collect`` would have stored (tests/test_derive.py checks them byte for byte).
At 64 px raw frames cost 12 KB each (20,000 episodes of 200 steps: 49 GB); drawing runs
at thousands of frames a second, well above what any encoder reads.
"""

from __future__ import annotations

import numpy as np

from envs.render import PushTRenderer


class RenderedPixels:
    """Read-only array-like of frames (N, H, W, 3) uint8 drawn from ``sim_state`` rows.

    sim_state: (N, 10) float64 snapshots (``env.get_state()``), usually a memory map;
    ``render_size`` and ``with_target`` are the dataset's render settings (meta.json ``env``).
    Indexing takes what a numpy array takes along the first axis (int, slice, int array).
    """

    ndim = 4
    dtype = np.dtype(np.uint8)

    def __init__(self, sim_state: np.ndarray, render_size: int, with_target: bool = True) -> None:
        if sim_state.ndim != 2 or sim_state.shape[1] != 10:
            raise ValueError(f"sim_state must be (N, 10), got {sim_state.shape}")
        self.sim_state = sim_state
        self.shape = (len(sim_state), int(render_size), int(render_size), 3)
        self._renderer = PushTRenderer(int(render_size), with_target=with_target)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, index) -> np.ndarray:
        if isinstance(index, tuple):
            raise TypeError("RenderedPixels indexes rows only (int, slice or int array)")
        if np.isscalar(index):
            return self._renderer.frame(np.asarray(self.sim_state[index], dtype=np.float64))
        states = np.asarray(self.sim_state[index], dtype=np.float64)
        out = np.empty((len(states), *self.shape[1:]), dtype=np.uint8)
        for i, s in enumerate(states):
            out[i] = self._renderer.frame(s)
        return out

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        frames = self[:]
        return frames if dtype is None else frames.astype(dtype)
