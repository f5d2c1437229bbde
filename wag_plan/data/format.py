"""The dataset directory format (docs/FORMATS.md): writer and validating, memory-mapped reader.

A dataset is ``DIR/meta.json`` (written last) plus one folder per split of flat
per-step ``.npy`` arrays and ``episode_ends.npy``. Readers never load a whole
array: everything is memory-mapped read-only.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from wag_plan.atomic_io import require_free_space, save_npy_atomic, write_json_atomic
from wag_plan.data.rendered import RenderedPixels

FORMAT_VERSION = 1
PARTIAL_DIR = ".partial"
PIXELS_RENDERED = "rendered"  # meta.json "pixels": frames drawn from sim_state on read, no pixels.npy


@dataclass(frozen=True)
class ArraySpec:
    """One per-row array: its trailing shape (``None`` = the render size) and dtype."""

    name: str
    tail: tuple[int | None, ...]
    dtype: str
    required: bool = True

    def shape_tail(self, render_size: int) -> tuple[int, ...]:
        return tuple(render_size if d is None else d for d in self.tail)


ROW_ARRAYS: tuple[ArraySpec, ...] = (
    ArraySpec("pixels", (None, None, 3), "uint8"),
    ArraySpec("state", (7,), "float32"),
    ArraySpec("proprio", (4,), "float32"),
    ArraySpec("action_rel", (2,), "float32"),
    ArraySpec("action_abs", (2,), "float32"),
    ArraySpec("sim_state", (10,), "float64"),
    ArraySpec("contacts", (), "int16", required=False),
    ArraySpec("target_pose", (3,), "float32", required=False),
)
ROW_ARRAY_NAMES = tuple(spec.name for spec in ROW_ARRAYS)


def row_bytes(render_size: int, rendered_pixels: bool) -> int:
    """Bytes one row of a split takes on disk, every array included (pixels only when stored)."""
    return sum(int(np.prod(spec.shape_tail(render_size), dtype=np.int64)) * np.dtype(spec.dtype).itemsize
               for spec in ROW_ARRAYS if not (rendered_pixels and spec.name == "pixels"))


def write_split(folder: str | os.PathLike, episodes: Iterable[dict[str, np.ndarray]], n_steps: int,
                render_size: int, rendered_pixels: bool = False) -> None:
    """Write one split from its episodes, in order, without holding them all in memory.

    episodes: dicts of per-row arrays (T_e, ...) named as in ``ROW_ARRAYS``; the
    optional ones are written only when the first episode has them. ``rendered_pixels``:
    write no ``pixels.npy`` (the dataset's meta.json says ``"pixels": "rendered"``, and
    readers draw the frames from ``sim_state``). Each array is filled in a temporary file
    and renamed when complete; ``episode_ends.npy`` goes last.
    """
    folder = Path(folder)
    require_free_space(folder, n_steps * row_bytes(render_size, rendered_pixels), f"the split {folder}")
    folder.mkdir(parents=True, exist_ok=True)
    outputs: dict[str, tuple[Path, np.memmap]] = {}
    ends: list[int] = []
    row = 0
    for episode in episodes:
        length = len(episode["state"])
        if not outputs:
            for spec in ROW_ARRAYS:
                if rendered_pixels and spec.name == "pixels":
                    continue
                if spec.name not in episode:
                    if spec.required:
                        raise ValueError(f"episode lacks the required array {spec.name!r}")
                    continue
                tmp = folder / f".{spec.name}.npy.tmp"
                mm = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.dtype(spec.dtype),
                                               shape=(n_steps, *spec.shape_tail(render_size)))
                outputs[spec.name] = (tmp, mm)
        if row + length > n_steps:
            raise ValueError(f"episodes hold more than the announced {n_steps} steps")
        for name, (_, mm) in outputs.items():
            mm[row:row + length] = episode[name]
        row += length
        ends.append(row)
    if row != n_steps:
        raise ValueError(f"episodes hold {row} steps, {n_steps} were announced")
    for name, (tmp, mm) in outputs.items():
        mm.flush()
        del mm
        os.replace(tmp, folder / f"{name}.npy")
    save_npy_atomic(folder / "episode_ends.npy", np.asarray(ends, dtype=np.int64))


def write_meta(root: str | os.PathLike, meta: dict[str, Any]) -> None:
    """Write ``root/meta.json`` atomically; call it last, it marks the dataset complete."""
    write_json_atomic(Path(root) / "meta.json", meta)


def _load_array(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"dataset array {path} not found (see docs/FORMATS.md; re-collect the dataset)")
    try:
        return np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise ValueError(f"corrupt dataset array {path}: {err}; re-collect the dataset") from err


class Split:
    """One split of a dataset, memory-mapped and validated.

    ``arrays[name]``: (N, ...) read-only memmaps; also reachable as attributes
    (``split.pixels``). Optional arrays that are absent read as ``None``.
    ``episode_ends``: (E,) int64 cumulative exclusive ends. ``rendered_pixels``: the split
    stores no ``pixels.npy``; ``pixels`` is a :class:`RenderedPixels` drawn from ``sim_state``.
    """

    def __init__(self, folder: Path, n_steps: int | None, render_size: int, rendered_pixels: bool = False,
                 with_target: bool = True) -> None:
        self.folder = folder
        ends_path = folder / "episode_ends.npy"
        self.episode_ends = np.asarray(_load_array(ends_path), dtype=np.int64)
        if self.episode_ends.ndim != 1 or len(self.episode_ends) == 0 or np.any(np.diff(self.episode_ends) <= 0) \
                or self.episode_ends[0] <= 0:
            raise ValueError(f"{ends_path}: episode_ends must be strictly increasing positive ends")
        self.n_steps = int(self.episode_ends[-1])
        if n_steps is not None and n_steps != self.n_steps:
            raise ValueError(f"{ends_path} ends at {self.n_steps} rows but meta.json says {n_steps} steps; "
                             "the dataset is inconsistent, re-collect it")
        self.arrays: dict[str, np.ndarray] = {}
        for spec in ROW_ARRAYS:
            path = folder / f"{spec.name}.npy"
            if spec.name == "pixels" and rendered_pixels:
                if path.exists():
                    raise ValueError(f"{path} exists, but meta.json says this dataset's pixels are rendered from "
                                     "sim_state; the dataset is inconsistent, re-collect it")
                continue
            if not spec.required and not path.exists():
                continue
            array = _load_array(path)
            expected = (self.n_steps, *spec.shape_tail(render_size))
            if array.shape != expected or array.dtype != np.dtype(spec.dtype):
                raise ValueError(f"{path}: shape mismatch: {array.shape} {array.dtype}, expected {expected} "
                                 f"{spec.dtype}; re-collect the dataset")
            self.arrays[spec.name] = array
        if rendered_pixels:
            self.arrays["pixels"] = RenderedPixels(self.arrays["sim_state"], render_size, with_target)

    def __getattr__(self, name: str) -> np.ndarray | None:
        if name in ROW_ARRAY_NAMES:
            return self.__dict__["arrays"].get(name)
        raise AttributeError(name)

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    def episode_bounds(self, index: int) -> tuple[int, int]:
        """First row and exclusive end row of episode ``index``."""
        if not 0 <= index < self.n_episodes:
            raise IndexError(f"episode {index} out of range (0..{self.n_episodes - 1})")
        begin = 0 if index == 0 else int(self.episode_ends[index - 1])
        return begin, int(self.episode_ends[index])

    def episode(self, index: int) -> dict[str, np.ndarray]:
        """All arrays of one episode, (T_e, ...) views."""
        begin, end = self.episode_bounds(index)
        return {name: array[begin:end] for name, array in self.arrays.items()}

    def episode_index(self, rows: np.ndarray) -> np.ndarray:
        """Episode of each row. rows: (B,) int. Returns (B,) int64."""
        return np.searchsorted(self.episode_ends, np.asarray(rows, dtype=np.int64), side="right").astype(np.int64)


class PushTDataset:
    """A complete dataset directory. ``ds["train"]`` opens (and validates) a split.

    ``render_size``: the frame size the caller expects; a dataset rendered at
    another size is refused.
    """

    def __init__(self, root: str | os.PathLike, render_size: int | None = None) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"dataset directory not found: {self.root} (run `wag-plan collect --out DIR`)")
        meta_path = self.root / "meta.json"
        # meta.json is written last, atomically: with it the splits are complete, even if a killed
        # collect left its chunk folder behind.
        if not meta_path.is_file():
            if (self.root / PARTIAL_DIR).exists():
                raise ValueError(f"{self.root} is a partial dataset (an interrupted collect); finish it with "
                                 f"`wag-plan collect --out {self.root} --resume`")
            raise FileNotFoundError(f"{meta_path} is missing: {self.root} is not a complete dataset")
        try:
            self.meta: dict[str, Any] = json.loads(meta_path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"corrupt dataset file {meta_path}: {err}; re-collect the dataset") from err
        self.render_size = int(self.meta["render_size"])
        if render_size is not None and render_size != self.render_size:
            raise ValueError(f"render size mismatch: {self.root} holds frames of {self.render_size} px but "
                             f"{render_size} px were asked for")
        self._splits: dict[str, Split] = {}

    @property
    def stats(self) -> dict[str, list[float]]:
        """Train-split normalisation statistics (action_rel / proprio mean and std)."""
        return self.meta["stats"]

    @property
    def rendered_pixels(self) -> bool:
        """True when the frames are drawn from ``sim_state`` on read (no ``pixels.npy``)."""
        mode = self.meta.get("pixels", "stored")
        if mode not in ("stored", PIXELS_RENDERED):
            raise ValueError(f"{self.root}/meta.json: unknown pixels mode {mode!r} (stored or {PIXELS_RENDERED})")
        return mode == PIXELS_RENDERED

    @property
    def split_names(self) -> list[str]:
        return list(self.meta.get("splits", {}))

    def __getitem__(self, name: str) -> Split:
        if name not in self._splits:
            splits = self.meta.get("splits", {})
            if name not in splits:
                raise KeyError(f"{self.root} has no split {name!r} (it has {sorted(splits)})")
            self._splits[name] = Split(self.root / name, splits[name].get("steps"), self.render_size,
                                       rendered_pixels=self.rendered_pixels,
                                       with_target=bool(self.meta.get("env", {}).get("with_target", True)))
        return self._splits[name]


def open_split(root: str | os.PathLike, name: str, render_size: int | None = None) -> Split:
    """Shorthand for ``PushTDataset(root, render_size)[name]``."""
    return PushTDataset(root, render_size)[name]
