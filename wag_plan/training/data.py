"""Training windows read from a dataset directory and its slot cache (docs/FORMATS.md).

Arrays stay memory-mapped; a batch is read by fancy-indexing the maps with the
rows of its windows (``wag_plan.data.windows``), so an epoch never loads the
whole cache into memory.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wag_plan.data.windows import action_blocks, frame_rows, window_starts
from wag_plan.model.normalization import NormStats
from wag_plan.model.rollout import WindowBatch

AUTO_HASH = "auto"


def _read_json(path: Path, what: str) -> dict[str, Any]:
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path} (is it complete? meta.json is written last)")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON: {err}") from err
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object")
    return data


def read_dataset_meta(data_dir: Path) -> dict[str, Any]:
    return _read_json(data_dir / "meta.json", "dataset meta.json")


def resolve_slot_cache(data_dir: Path, slots_hash: str) -> Path:
    """DIR/slots/<hash>; with "auto" the single complete cache there."""
    root = data_dir / "slots"
    if slots_hash != AUTO_HASH:
        cache = root / slots_hash
        if not (cache / "meta.json").is_file():
            available = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
            raise FileNotFoundError(f"no complete slot cache {cache} (available: {available})")
        return cache
    complete = sorted(p for p in root.iterdir() if (p / "meta.json").is_file()) if root.is_dir() else []
    if len(complete) != 1:
        names = [p.name for p in complete]
        raise ValueError(f"--slots-hash auto needs exactly one complete slot cache under {root}, found {names}; "
                         "name one with --slots-hash")
    return complete[0]


@dataclass(frozen=True)
class SlotCacheInfo:
    path: Path
    encoder_hash: str
    n_slots: int
    slot_dim: int


def read_slot_cache_meta(cache: Path, n_slots: int, slot_dim: int) -> SlotCacheInfo:
    """Check the cache's meta against its folder name and the model's slot shape."""
    meta = _read_json(cache / "meta.json", "slot cache meta.json")
    encoder_hash = str(meta.get("encoder_hash"))
    if encoder_hash != cache.name:
        raise ValueError(f"{cache}: meta.json encoder_hash {encoder_hash!r} does not match its folder name")
    got = (meta.get("n_slots"), meta.get("slot_dim"))
    if got != (n_slots, slot_dim):
        raise ValueError(f"{cache}: slots are (n_slots, slot_dim) = {got}, the model expects {(n_slots, slot_dim)}")
    return SlotCacheInfo(cache, encoder_hash, n_slots, slot_dim)


class SplitWindows:
    """All windows of one split, and batches of them as tensors.

    n_frames = T_h + T_p frames at ``frameskip``; proprio and action blocks are
    z-scored with ``stats``.
    """

    def __init__(self, data_dir: Path, cache: SlotCacheInfo, split: str, n_frames: int, frameskip: int,
                 stats: NormStats) -> None:
        folder = data_dir / split
        self.slots = np.load(cache.path / split / "slots.npy", mmap_mode="r")
        self.proprio = np.load(folder / "proprio.npy", mmap_mode="r")
        self.action_rel = np.load(folder / "action_rel.npy", mmap_mode="r")
        episode_ends = np.load(folder / "episode_ends.npy")
        rows = self.proprio.shape[0]
        expected = {"slots.npy": (rows, cache.n_slots, cache.slot_dim), "action_rel.npy": (rows, 2)}
        for name, array in (("slots.npy", self.slots), ("action_rel.npy", self.action_rel)):
            if array.shape != expected[name]:
                raise ValueError(f"{split}/{name}: expected shape {expected[name]}, got {array.shape}")
        if self.proprio.ndim != 2 or self.proprio.shape[1] != 4:
            raise ValueError(f"{split}/proprio.npy: expected shape (N, 4), got {self.proprio.shape}")
        if len(episode_ends) == 0 or int(episode_ends[-1]) != rows:
            raise ValueError(f"{split}/episode_ends.npy must end at the row count {rows}")
        self.split = split
        self.n_frames = n_frames
        self.frameskip = frameskip
        self.stats = stats
        self.starts = window_starts(episode_ends, n_frames, frameskip)

    def __len__(self) -> int:
        return len(self.starts)

    def batch(self, window_ids: np.ndarray) -> WindowBatch:
        """window_ids: (B,) indices into this split's windows -> a WindowBatch on the CPU."""
        starts = self.starts[np.asarray(window_ids, dtype=np.int64)]
        rows = frame_rows(starts, self.n_frames, self.frameskip)  # (B, frames)
        slots = np.asarray(self.slots[rows.reshape(-1)], dtype=np.float32)
        slots = slots.reshape(*rows.shape, *slots.shape[1:])
        proprio = self.stats.normalize_proprio(np.asarray(self.proprio[rows.reshape(-1)], dtype=np.float32))
        blocks = action_blocks(self.action_rel, starts, self.n_frames, self.frameskip).astype(np.float32)
        return WindowBatch(torch.from_numpy(slots), torch.from_numpy(proprio.reshape(*rows.shape, -1)),
                           torch.from_numpy(self.stats.normalize_actions(blocks)))
