"""Frames, states and ground-truth object masks for encoder training and evaluation.

Reads the dataset layout of docs/FORMATS.md (``DIR/<split>/pixels.npy`` and
``state.npy``, memory-mapped); masks are redrawn from the state with
``PushTRenderer.mask``. ``write_random_frames`` makes a dataset-shaped folder of
frames from uniformly random poses, for development before a collected
dataset exists and for tests.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from envs.render import PushTRenderer
from wag_plan.atomic_io import save_npy_atomic, write_json_atomic
from wag_plan.data.format import PIXELS_RENDERED
from wag_plan.data.rendered import RenderedPixels

STATE_DIM = 7


def evenly_spaced_rows(n: int, k: int) -> np.ndarray:
    """At most ``k`` sorted, distinct row indices spread evenly over ``0 .. n - 1`` (all episodes of a
    split, and the same set every time)."""
    return np.unique(np.linspace(0, n - 1, num=min(n, k)).round().astype(np.int64))


def _rendered_settings(data_dir: Path) -> tuple[int, bool] | None:
    """(render_size, with_target) when ``data_dir``'s meta.json says its pixels are rendered on read."""
    meta_path = data_dir / "meta.json"
    if not meta_path.is_file():
        return None
    meta = json.loads(meta_path.read_text())
    if meta.get("pixels", "stored") != PIXELS_RENDERED:
        return None
    return int(meta["render_size"]), bool(meta.get("env", {}).get("with_target", True))


class FrameSplit:
    """One split of a dataset: mmapped pixels (N, H, W, 3) uint8 and states (N, 7) float32."""

    def __init__(self, data_dir: str | Path, split: str) -> None:
        root = Path(data_dir) / split
        px, st = root / "pixels.npy", root / "state.npy"
        rendered = _rendered_settings(Path(data_dir))
        for p in (st,) if rendered else (px, st):
            if not p.is_file():
                raise FileNotFoundError(f"{p} not found: is {data_dir} a dataset folder (docs/FORMATS.md)?")
        self.state = np.load(st, mmap_mode="r")
        if rendered:  # frames drawn from the stored snapshots on read (docs/FORMATS.md)
            self.pixels = RenderedPixels(np.load(root / "sim_state.npy", mmap_mode="r"), *rendered)
        else:
            self.pixels = np.load(px, mmap_mode="r")
        if self.pixels.ndim != 4 or self.pixels.shape[-1] != 3 or self.pixels.dtype != np.uint8:
            raise ValueError(f"{px}: expected (N, H, W, 3) uint8, got {self.pixels.shape} {self.pixels.dtype}")
        if len(self.state) != len(self.pixels) or self.state.shape[1] < 5:
            raise ValueError(f"{st}: expected ({len(self.pixels)}, 7), got {self.state.shape}")
        self.size = int(self.pixels.shape[1])
        self._renderer = PushTRenderer(self.size)

    def __len__(self) -> int:
        return len(self.pixels)

    def masks(self, states: np.ndarray) -> np.ndarray:
        """(B, >=5) -> (B, H, W) uint8 object ids (0 bg, 1 goal zone, 2 block, 3 agent)."""
        return np.stack([self._renderer.mask(s) for s in states])

    def batch(self, rows: np.ndarray, with_masks: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Rows (B,) -> pixels (B, H, W, 3) uint8, state (B, 7) float32, masks (B, H, W) uint8 or None."""
        rows = np.sort(np.asarray(rows))  # sorted reads are kinder to a memory map
        px = np.asarray(self.pixels[rows])
        st = np.asarray(self.state[rows], dtype=np.float32)
        return px, st, (self.masks(st) if with_masks else None)


def random_states(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 7) states: agent xy ~ U[20, 492], block xy ~ U[60, 450], angle ~ U[0, 2 pi), zero velocity."""
    s = np.zeros((n, STATE_DIM), dtype=np.float32)
    s[:, 0:2] = rng.uniform(20, 492, (n, 2))
    s[:, 2:4] = rng.uniform(60, 450, (n, 2))
    s[:, 4] = rng.uniform(0, 2 * math.pi, n)
    return s


def write_random_frames(out_dir: str | Path, n_train: int, n_val: int, seed: int = 0, size: int = 64) -> Path:
    """Write ``train/`` and ``val/`` pixels.npy + state.npy from random poses, then meta.json.

    Only the arrays the encoder reads are written; ``meta.json`` says ``"synthetic": true``
    so nobody mistakes the folder for a collected dataset.
    """
    out = Path(out_dir)
    rng = np.random.default_rng(seed)
    renderer = PushTRenderer(size)
    splits = {}
    for split, n in (("train", n_train), ("val", n_val)):
        st = random_states(n, rng)
        px = np.stack([renderer.frame(s) for s in st]) if n else np.zeros((0, size, size, 3), np.uint8)
        (out / split).mkdir(parents=True, exist_ok=True)
        save_npy_atomic(out / split / "pixels.npy", px)
        save_npy_atomic(out / split / "state.npy", st)
        splits[split] = {"episodes": n, "steps": n}
    write_json_atomic(out / "meta.json", {"format_version": 1, "render_size": size, "synthetic": True,
                                          "policy": {"name": "random_states"}, "seed": seed, "splits": splits})
    return out
