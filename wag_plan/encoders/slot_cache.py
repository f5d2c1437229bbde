"""The slot cache: every frame of a dataset encoded once, float16, memory-mapped.

Layout (docs/FORMATS.md)::

    DIR/slots/<encoder_hash>/
      meta.json            written LAST (a cache without it is incomplete)
      encoding.json        while unfinished: the dataset fingerprint its splits come from
      train/slots.npy      (N_train, 4, 128) float16, row-aligned with train/pixels.npy
      val/slots.npy

Each split is filled into ``slots.npy.partial`` with its row count checkpointed in
``progress.json``; an interrupted ``encode`` resumes from there, and the split is
renamed into place only once complete. The cache records the hash of the encoder
(config + weights) and of the dataset's meta.json: :func:`load_slot_cache` refuses a
cache made by another encoder or from another dataset, and ``encode`` remakes a cache
(finished or not) made from another version of the dataset.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from wag_plan.atomic_io import write_json_atomic
from wag_plan.encoders.frames import FrameSplit
from wag_plan.encoders.protocol import ObjectEncoder

# A dimension that never varies in the data (std 0) is left unscaled instead of divided by 0.
MIN_STD = 1e-6

SPLITS: tuple[str, ...] = ("train", "val")
CACHE_FORMAT_VERSION = 1


class StaleSlotCacheError(ValueError):
    """The slot cache does not belong to the requested encoder or dataset."""


# In an unfinished cache folder: the fingerprint of the dataset its splits are being encoded from.
PENDING_FILE = "encoding.json"


def cache_dir(data_dir: str | Path, encoder_hash: str) -> Path:
    return Path(data_dir) / "slots" / encoder_hash


def dataset_fingerprint(data_dir: str | Path) -> str:
    """sha256 of the dataset's meta.json (it changes whenever the dataset is re-collected)."""
    meta = Path(data_dir) / "meta.json"
    if not meta.is_file():
        raise FileNotFoundError(f"{meta} not found: the dataset is missing or incomplete")
    return hashlib.sha256(meta.read_bytes()).hexdigest()[:16]


def _encode_split(encoder: ObjectEncoder, split: FrameSplit, target: Path, batch_size: int,
                  progress: bool, desc: str) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    partial = target.with_name(target.name + ".partial")
    prog_path = target.with_name("progress.json")
    n = len(split)
    shape = (n, encoder.n_slots, encoder.slot_dim)
    done = 0
    if partial.is_file() and prog_path.is_file():
        done = int(json.loads(prog_path.read_text()).get("rows_done", 0))
        arr = np.lib.format.open_memmap(partial, mode="r+")
        if arr.shape != shape or arr.dtype != np.float16:
            done, arr = 0, None
    else:
        arr = None
    if arr is None:
        arr = np.lib.format.open_memmap(partial, mode="w+", dtype=np.float16, shape=shape)
    bar = tqdm(total=n, initial=done, desc=desc, unit="frame", disable=not progress, dynamic_ncols=True)
    checkpoint_every = max(batch_size, 16384)
    last_ckpt = done
    for start in range(done, n, batch_size):
        stop = min(n, start + batch_size)
        # An encoder of poses (reads_pixels False) is not made to draw frames it ignores.
        pixels = np.asarray(split.pixels[start:stop]) if getattr(encoder, "reads_pixels", True) else None
        slots = encoder.encode(pixels=pixels,
                               state=np.asarray(split.state[start:stop], dtype=np.float32))
        arr[start:stop] = slots.float().cpu().numpy().astype(np.float16)
        bar.update(stop - start)
        if stop - last_ckpt >= checkpoint_every:
            arr.flush()  # data first, then the row count that vouches for it
            write_json_atomic(prog_path, {"rows_done": stop})
            last_ckpt = stop
    arr.flush()
    del arr
    bar.close()
    os.replace(partial, target)
    prog_path.unlink(missing_ok=True)


def encode_dataset(data_dir: str | Path, encoder: ObjectEncoder, batch_size: int = 512,
                   progress: bool = True) -> Path:
    """Encode both splits into ``DIR/slots/<hash>/`` (skipping completed splits); returns that folder."""
    data_dir = Path(data_dir)
    fingerprint = dataset_fingerprint(data_dir)
    size = getattr(getattr(encoder, "config", None), "image_size", None)
    for split_name in SPLITS:  # before anything is written: a wrong size would fail at the first batch
        frames = FrameSplit(data_dir, split_name).size
        if size is not None and frames != size:
            raise ValueError(f"{data_dir}/{split_name} holds {frames} px frames but the encoder reads {size} px: "
                             f"train an encoder on this dataset (`wag-plan train-encoder --data {data_dir}`) "
                             f"or collect one at {size} px (`wag-plan collect --render-size {size}`)")
    h = encoder.encoder_hash()
    root = cache_dir(data_dir, h)
    if (root / "meta.json").is_file():
        made_from = json.loads((root / "meta.json").read_text()).get("dataset_fingerprint")
        if made_from == fingerprint:
            load_slot_cache(data_dir, h)  # validates; a complete, matching cache is reused as is
            return root
        _discard(root, f"made from another version of the dataset (fingerprint {made_from}, now {fingerprint})")
    pending = root / PENDING_FILE
    if pending.is_file() and json.loads(pending.read_text()).get("dataset_fingerprint") != fingerprint:
        _discard(root, "an interrupted encode of another version of the dataset")
    # Recorded before the first row, so that a resumed encode knows which data its splits came from.
    write_json_atomic(pending, {"dataset_fingerprint": fingerprint})
    rows = {}
    for split_name in SPLITS:
        split = FrameSplit(data_dir, split_name)
        target = root / split_name / "slots.npy"
        if not target.is_file():
            _encode_split(encoder, split, target, batch_size, progress, f"encode {split_name}")
        rows[split_name] = len(split)
    write_json_atomic(root / "meta.json", {
        "format_version": CACHE_FORMAT_VERSION, "encoder_hash": h, "encoder_kind": encoder.kind,
        "n_slots": encoder.n_slots, "slot_dim": encoder.slot_dim, "dtype": "float16",
        "dataset_fingerprint": fingerprint, "rows": rows,
    })
    pending.unlink()
    return root


def _discard(root: Path, why: str) -> None:
    """Remove a cache of stale slots (derived data: the encoder remakes it from the dataset)."""
    print(f"slot cache {root}: {why}; encoding again", file=sys.stderr)
    shutil.rmtree(root)


def load_slot_cache(data_dir: str | Path, encoder_hash: str) -> dict[str, np.ndarray]:
    """Memory-mapped slots of both splits: ``{"train": (N, 4, 128) float16, "val": ...}``.

    Raises :class:`StaleSlotCacheError` (a ``ValueError``) when the cache for ``encoder_hash``
    is missing or incomplete, was written for another encoder, or for another version of
    the dataset, or its row counts do not match the dataset's frames.
    """
    data_dir = Path(data_dir)
    root = cache_dir(data_dir, encoder_hash)
    meta_path = root / "meta.json"
    if not meta_path.is_file():
        found = sorted(p.name for p in (data_dir / "slots").glob("*") if (p / "meta.json").is_file()) \
            if (data_dir / "slots").is_dir() else []
        raise StaleSlotCacheError(
            f"no complete slot cache for encoder {encoder_hash} under {data_dir / 'slots'} "
            f"(complete caches there: {found or 'none'}); run `wag-plan encode --data {data_dir} "
            f"--checkpoint <encoder>` with this encoder")
    meta: dict[str, Any] = json.loads(meta_path.read_text())
    if meta.get("encoder_hash") != encoder_hash:
        raise StaleSlotCacheError(f"{meta_path} was written by encoder {meta.get('encoder_hash')}, "
                                  f"not {encoder_hash}: stale cache, re-run `wag-plan encode`")
    fp = dataset_fingerprint(data_dir)
    if meta.get("dataset_fingerprint") != fp:
        raise StaleSlotCacheError(f"{meta_path} was made from another version of the dataset "
                                  f"({meta.get('dataset_fingerprint')} vs {fp}): re-run `wag-plan encode`")
    out = {}
    for split in SPLITS:
        arr = np.load(root / split / "slots.npy", mmap_mode="r")
        n_frames = len(np.load(data_dir / split / "state.npy", mmap_mode="r"))
        expect = (n_frames, meta["n_slots"], meta["slot_dim"])
        if arr.shape != expect or arr.dtype != np.float16:
            raise StaleSlotCacheError(f"{root / split / 'slots.npy'} is {arr.shape} {arr.dtype}, "
                                      f"expected {expect} float16: re-run `wag-plan encode`")
        out[split] = arr
    return out


def load_slot_cache_for(data_dir: str | Path, encoder: ObjectEncoder) -> dict[str, np.ndarray]:
    """:func:`load_slot_cache` for an encoder object."""
    return load_slot_cache(data_dir, encoder.encoder_hash())


def slot_statistics(slots: np.ndarray, max_rows: int = 20_000) -> tuple[np.ndarray, float]:
    """slots: (N, n_slots, dim), e.g. the memory-mapped train cache -> mean (n_slots, dim), global std.

    Reads at most ``max_rows`` evenly spaced rows (deterministic), enough for 512
    means and one std, without reading a 300k-row cache into memory.
    """
    if slots.ndim != 3 or slots.shape[0] == 0:
        raise ValueError(f"slot statistics need slots of shape (rows > 0, n_slots, dim), got {slots.shape}")
    step = max(1, -(-slots.shape[0] // max_rows))
    sample = np.asarray(slots[::step], dtype=np.float64)
    mean = sample.mean(axis=0)
    std = float(np.sqrt(((sample - mean) ** 2).mean()))
    return mean.astype(np.float32), std if std > MIN_STD else 1.0
