"""Training windows read from a dataset directory and its slot cache (docs/FORMATS.md).

Arrays stay memory-mapped; a batch is read by fancy-indexing the maps with the
rows of its windows (``wag_plan.data.windows``), so an epoch never loads the
whole cache into memory.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wag_plan.data.format import open_split
from wag_plan.data.windows import action_blocks, frame_rows, window_starts
from wag_plan.encoders.slot_cache import load_slot_cache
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


def resolve_slots_hash(data_dir: Path, slots_hash: str) -> str:
    """The encoder hash to read: ``slots_hash`` itself, or with "auto" the single complete cache."""
    if slots_hash != AUTO_HASH:
        return slots_hash
    root = data_dir / "slots"
    complete = sorted(p.name for p in root.iterdir() if (p / "meta.json").is_file()) if root.is_dir() else []
    if len(complete) != 1:
        raise ValueError(f"--slots-hash auto needs exactly one complete slot cache under {root}, found {complete}; "
                         "name one with --slots-hash")
    return complete[0]


def require_slot_cache(data_dir: Path, encoder_hash: str, flag: str, whose: str, encoder: str) -> None:
    """Refuse a dataset without the complete slot cache of ``encoder_hash``, saying how to make it
    (``flag``: the option that named the dataset; ``whose``: which encoder that is; ``encoder``: its file)."""
    if not (data_dir / "slots" / encoder_hash / "meta.json").is_file():
        raise ValueError(f"{flag} {data_dir} has no slot cache {encoder_hash} ({whose}); run "
                         f"`wag-plan encode --data {data_dir} --checkpoint {encoder}` with that encoder")


def open_slot_cache(data_dir: Path, encoder_hash: str, n_slots: int, slot_dim: int) -> dict[str, np.ndarray]:
    """Memory-mapped slots per split, checked by the encoder stage's own loader (encoder hash,
    dataset fingerprint, row counts, dtype) and against the model's slot shape."""
    slots = load_slot_cache(data_dir, encoder_hash)
    for split, array in slots.items():
        if array.shape[1:] != (n_slots, slot_dim):
            raise ValueError(f"slot cache {encoder_hash} ({split}) holds (n_slots, slot_dim) = {array.shape[1:]}, "
                             f"the model expects {(n_slots, slot_dim)}")
    return slots


def check_resumable_checkpoint(path: Path, checkpoint: dict[str, Any], encoder_hash: str,
                               stats: NormStats) -> None:
    """A ``last.pt`` to resume from must hold a training state and come from the slot cache and
    the data this run reads: its weights and normalisation fit those only. ``stats``: the
    normalisation computed now (a re-collected dataset under the same encoder changes them)."""
    if not isinstance(checkpoint.get("training"), dict):
        raise ValueError(f"{path} holds no training state; resume needs a last.pt")
    check_trained_on(path, checkpoint, encoder_hash, stats,
                     other_cache="pass --slots-hash to pick the run's cache or another --out",
                     other_stats="the dataset or its slot cache changed since the run started; train into another --out")


# The same dataset, collected and encoded again on another CPU, gives slot statistics a few 1e-7
# apart; weights trained on one fine-tune on the other.
INIT_FROM_STATS_RTOL = 1e-5


def check_trained_on(path: Path, checkpoint: dict[str, Any], encoder_hash: str, stats: NormStats, *,
                     other_cache: str, other_stats: str, rtol: float = 0.0) -> None:
    """Predictor weights fit the slots of one encoder and one normalisation: refuse others, saying
    what to do (``other_cache`` / ``other_stats``). ``rtol``: see ``NormStats.matches``."""
    if checkpoint.get("encoder_hash") != encoder_hash:
        raise ValueError(f"{path} was trained on slot cache {checkpoint.get('encoder_hash')!r}, this run reads "
                         f"{encoder_hash!r}; {other_cache}")
    saved = checkpoint.get("norm_stats")
    if not isinstance(saved, dict) or not NormStats.from_dict(saved).matches(stats, rtol):
        raise ValueError(f"{path} was trained with other normalisation statistics than this run's data gives: "
                         f"{other_stats}")


class SplitWindows:
    """All windows of one split, and batches of them as tensors.

    slots: the split's (N, n_slots, dim) memory-mapped slots. A window is
    n_frames = T_h + T_p frames at ``frameskip``; slots, proprio and action
    blocks come normalised with ``stats``. ``max_episodes``: only the windows of
    the split's first episodes (a prefix, for data-volume curves).
    """

    def __init__(self, data_dir: Path, split: str, slots: np.ndarray, n_frames: int, frameskip: int,
                 stats: NormStats, max_episodes: int | None = None) -> None:
        # open_split validates every per-step array against episode_ends and meta.json.
        rows = open_split(data_dir, split)
        if slots.shape[0] != rows.n_steps:
            raise ValueError(f"{split}: the slot cache holds {slots.shape[0]} rows, the split {rows.n_steps}; "
                             "re-run `wag-plan encode` on this dataset")
        self.slots = slots
        self.proprio = rows.proprio
        self.action_rel = rows.action_rel
        self.split = split
        self.n_frames = n_frames
        self.frameskip = frameskip
        self.stats = stats
        self.starts = window_starts(rows.episode_ends, n_frames, frameskip)
        if max_episodes is not None:
            n_episodes = len(rows.episode_ends)
            if not 1 <= max_episodes <= n_episodes:
                raise ValueError(f"--max-episodes {max_episodes}: the {split} split of {data_dir} holds "
                                 f"{n_episodes} episodes; give 1 .. {n_episodes}")
            # Windows never cross an episode's end, so a start before the prefix's end lies inside it.
            self.starts = self.starts[self.starts < int(rows.episode_ends[max_episodes - 1])]

    def __len__(self) -> int:
        return len(self.starts)

    def batch(self, window_ids: np.ndarray) -> WindowBatch:
        """window_ids: (B,) indices into this split's windows -> a WindowBatch on the CPU."""
        starts = self.starts[np.asarray(window_ids, dtype=np.int64)]
        rows = frame_rows(starts, self.n_frames, self.frameskip)  # (B, frames)
        slots = np.asarray(self.slots[rows.reshape(-1)], dtype=np.float32)
        slots = self.stats.normalize_slots(slots.reshape(*rows.shape, *slots.shape[1:]))
        proprio = self.stats.normalize_proprio(np.asarray(self.proprio[rows.reshape(-1)], dtype=np.float32))
        blocks = action_blocks(self.action_rel, starts, self.n_frames, self.frameskip).astype(np.float32)
        return WindowBatch(torch.from_numpy(slots), torch.from_numpy(proprio.reshape(*rows.shape, -1)),
                           torch.from_numpy(self.stats.normalize_actions(blocks)))


class MixedWindows:
    """The windows of several splits as one sequence, each source repeated a whole number of
    times (so that a small set, such as the planner's own recorded episodes, weighs more per epoch).

    sources: (windows, repeats) pairs; window i of the mix is read from the source whose range
    holds it, repeated copies mapping back onto the same windows.
    """

    def __init__(self, sources: list[tuple[SplitWindows, int]]) -> None:
        if not sources or any(repeats < 1 for _, repeats in sources):
            raise ValueError(f"give at least one source, each repeated >= 1 times; got {[r for _, r in sources]}")
        if any(len(w) == 0 for w, _ in sources):
            raise ValueError("a source of the mix has no windows (its episodes are shorter than a window)")
        self.sources = sources
        self.bounds = np.cumsum([0] + [len(w) * repeats for w, repeats in sources])

    def __len__(self) -> int:
        return int(self.bounds[-1])

    def batch(self, window_ids: np.ndarray) -> WindowBatch:
        """window_ids: (B,) indices into the mix -> a WindowBatch in the same order."""
        ids = np.asarray(window_ids, dtype=np.int64)
        which = np.searchsorted(self.bounds, ids, side="right") - 1
        parts, order = [], []
        for k, (windows, _) in enumerate(self.sources):
            picked = np.flatnonzero(which == k)
            if len(picked):
                parts.append(windows.batch((ids[picked] - self.bounds[k]) % len(windows)))
                order.append(picked)
        inverse = torch.from_numpy(np.argsort(np.concatenate(order), kind="stable"))
        return WindowBatch(*(torch.cat([getattr(p, name) for p in parts])[inverse]
                             for name in ("slots", "proprio", "actions")))


def extra_repeats(repeat: int | tuple[int, ...] | list[int], n_dirs: int) -> list[int]:
    """``--extra-repeat``: one count for every ``--extra-data`` directory, or one count each."""
    counts = [repeat] if isinstance(repeat, int) else list(repeat)
    if len(counts) not in (1, n_dirs):
        raise ValueError(f"--extra-repeat takes one count for all --extra-data directories or one each; got "
                         f"{len(counts)} counts for {n_dirs} directories")
    if any(count < 1 for count in counts):
        raise ValueError(f"--extra-repeat must be >= 1, got {counts}")
    return counts * n_dirs if len(counts) == 1 else counts


def extra_windows(dirs: tuple[Path, ...] | list[Path], repeat: int | tuple[int, ...], encoder_hash: str,
                  n_frames: int, frameskip: int, stats: NormStats, n_slots: int, slot_dim: int, *, main_data: Path,
                  with_val: bool = True) -> tuple[list[tuple[SplitWindows, int]], MixedWindows | None]:
    """Recorded datasets (``--extra-data``) as sources of an epoch's mix: their train windows as
    (windows, repeats) pairs, ``repeat`` times each (one count, or one per directory), and,
    ``with_val``, their val windows pooled (else None: a caller that validates on ``main_data``
    alone needs no extra val window). They are read through the main dataset's slot encoder and
    normalisation: the extra sets are too small, and too unlike the expert's, to define them."""
    repeats = extra_repeats(repeat, len(dirs))
    resolved = [Path(path).resolve() for path in dirs]
    if len(set(resolved)) < len(resolved):
        raise ValueError(f"--extra-data names a directory twice: {[str(p) for p in dirs]}; "
                         "give each dataset once (--extra-repeat weighs them)")
    if Path(main_data).resolve() in resolved:
        raise ValueError(f"--extra-data names --data's own directory {main_data}: its windows are in every epoch "
                         "already; give only other datasets")
    main_meta = read_dataset_meta(Path(main_data))
    train_parts, val_parts = [], []
    for extra, extra_repeat in zip(map(Path, dirs), repeats):
        meta = read_dataset_meta(extra)
        # One encoder reads them all, so their frames must be of one size and format.
        for key in ("render_size", "format_version"):
            if meta.get(key) != main_meta.get(key):
                raise ValueError(f"--extra-data {extra} has {key} {meta.get(key)}, --data {main_data} "
                                 f"{main_meta.get(key)}: a training mix needs one {key}; make the extra set from "
                                 f"--data (`wag-plan derive --source {main_data}`) or collect it at the same settings")
        require_slot_cache(extra, encoder_hash, "--extra-data", "the encoder of --data's", "ENCODER")
        slots = open_slot_cache(extra, encoder_hash, n_slots, slot_dim)
        train_parts.append((SplitWindows(extra, "train", slots["train"], n_frames, frameskip, stats), extra_repeat))
        if with_val:
            val_parts.append((SplitWindows(extra, "val", slots["val"], n_frames, frameskip, stats), 1))
    # A small recorded set may hold no episode as long as a window in one split; the others still count.
    for split, parts in [("train", train_parts)] + ([("val", val_parts)] if with_val else []):
        if not any(len(windows) for windows, _ in parts):
            raise ValueError(f"--extra-data's {split} splits hold no window of {n_frames} frames at frameskip "
                             f"{frameskip}: record longer or more episodes")
    return ([part for part in train_parts if len(part[0])],
            MixedWindows([part for part in val_parts if len(part[0])]) if with_val else None)
