"""Normalisation of slots, proprio and action blocks with the train split's statistics.

The dataset's ``meta.json`` holds per-env-step action stats (2-d); an action
block is ``frameskip`` env actions laid out step-major, so its 10-d stats are
the 2-d ones tiled ``frameskip`` times.

Slots are centred per slot and dimension and divided by ONE global std
(``encoders.slot_cache.slot_statistics``, from the slot cache). Why: the encoder's slots are a
large constant per slot (norm ~3, its learned query) plus a small
pose-dependent part (std ~0.08 per dimension), so raw, the pose is a faint
ripple on the inputs and its MSE is ~100x smaller than the z-scored proprio's;
a predictor trained on raw slots learned the proprio and predicted the block
slot no better than its dataset mean. One global scale (not per dimension)
keeps the encoder's own geometry: a slot that barely varies (the background)
stays small in the loss and in the planning cost instead of having its noise
blown up to unit variance.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from wag_plan.encoders.slot_cache import MIN_STD, slot_statistics

ArrayLike = np.ndarray | Tensor


def _vector(name: str, values: Any, size: int) -> tuple[float, ...]:
    array = np.asarray(values, dtype=np.float64).reshape(-1)
    if array.shape != (size,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: expected {size} finite numbers, got {values!r}")
    return tuple(float(v) for v in array)


def _safe_std(std: tuple[float, ...]) -> tuple[float, ...]:
    return tuple(s if s > MIN_STD else 1.0 for s in std)


def _apply(x: ArrayLike, shift: tuple[float, ...], scale: tuple[float, ...], inverse: bool) -> ArrayLike:
    if isinstance(x, Tensor):
        shift_t = torch.tensor(shift, dtype=x.dtype, device=x.device)
        scale_t = torch.tensor(scale, dtype=x.dtype, device=x.device)
        return x * scale_t + shift_t if inverse else (x - shift_t) / scale_t
    shift_a = np.asarray(shift, dtype=np.float32)
    scale_a = np.asarray(scale, dtype=np.float32)
    return (x * scale_a + shift_a if inverse else (x - shift_a) / scale_a).astype(np.float32)


@dataclass(frozen=True)
class NormStats:
    """Means and standard deviations: action blocks (2 * frameskip), proprio (4) and slots.

    slot_mean: n_slots * dim numbers (slot-major), or () for "not centred";
    slot_std: one global scale. The defaults leave slots as they are (checkpoints
    trained before slot normalisation existed).
    """

    action_mean: tuple[float, ...]
    action_std: tuple[float, ...]
    proprio_mean: tuple[float, ...]
    proprio_std: tuple[float, ...]
    slot_mean: tuple[float, ...] = ()
    slot_std: float = 1.0

    @classmethod
    def from_dataset_meta(cls, meta: dict[str, Any], frameskip: int) -> NormStats:
        """From a dataset ``meta.json`` (its ``stats`` entry, see docs/FORMATS.md)."""
        stats = meta.get("stats")
        if not isinstance(stats, dict):
            raise ValueError("dataset meta.json has no 'stats' entry")
        try:
            action_mean = _vector("action_rel_mean", stats["action_rel_mean"], 2)
            action_std = _vector("action_rel_std", stats["action_rel_std"], 2)
            proprio_mean = _vector("proprio_mean", stats["proprio_mean"], 4)
            proprio_std = _vector("proprio_std", stats["proprio_std"], 4)
        except KeyError as err:
            raise ValueError(f"dataset meta.json stats lack {err}") from err
        return cls(action_mean * frameskip, _safe_std(action_std * frameskip), proprio_mean, _safe_std(proprio_std))

    def with_slot_statistics(self, slots: np.ndarray) -> NormStats:
        """These stats plus the slot mean and scale of ``slots`` (N, n_slots, dim), see ``encoders.slot_cache.slot_statistics``."""
        mean, std = slot_statistics(slots)
        return replace(self, slot_mean=tuple(float(v) for v in mean.reshape(-1)), slot_std=std)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NormStats:
        vectors = (tuple(float(v) for v in data[name]) for name in
                   ("action_mean", "action_std", "proprio_mean", "proprio_std"))
        return cls(*vectors, slot_mean=tuple(float(v) for v in data.get("slot_mean", ())),
                   slot_std=float(data.get("slot_std", 1.0)))

    def to_dict(self) -> dict[str, Any]:
        return {"action_mean": list(self.action_mean), "action_std": list(self.action_std),
                "proprio_mean": list(self.proprio_mean), "proprio_std": list(self.proprio_std),
                "slot_mean": list(self.slot_mean), "slot_std": self.slot_std}

    def matches(self, other: NormStats, rtol: float = 0.0) -> bool:
        """Whether every statistic agrees with ``other``'s to within ``rtol`` of the field's largest
        magnitude in either (0: exactly; symmetric; a NaN never matches). The same dataset encoded on
        another CPU moves the slot statistics by float rounding (a few 1e-7 here), which must not
        make weights trained on one refuse the other."""
        mine, theirs = self.to_dict(), other.to_dict()
        for name, values in mine.items():
            a, b = np.asarray(values, dtype=np.float64), np.asarray(theirs[name], dtype=np.float64)
            if a.shape != b.shape:
                return False
            tolerance = rtol * max(float(np.abs(a).max(initial=0.0)), float(np.abs(b).max(initial=0.0)))
            if not np.all(np.abs(a - b) <= tolerance):
                return False
        return True

    def _slot_shift(self, x: ArrayLike) -> ArrayLike | float:
        if not self.slot_mean:
            return 0.0
        n_values = x.shape[-2] * x.shape[-1]
        if n_values != len(self.slot_mean):
            raise ValueError(f"slots of shape (..., {x.shape[-2]}, {x.shape[-1]}) do not fit the slot statistics "
                             f"({len(self.slot_mean)} numbers); the encoder and the predictor do not belong together")
        if isinstance(x, Tensor):
            return torch.tensor(self.slot_mean, dtype=x.dtype, device=x.device).reshape(x.shape[-2:])
        return np.asarray(self.slot_mean, dtype=np.float32).reshape(x.shape[-2:])

    def normalize_slots(self, slots: ArrayLike) -> ArrayLike:
        """(..., n_slots, dim) encoder slots -> the predictor's slot space (centred, globally scaled)."""
        out = (slots - self._slot_shift(slots)) / self.slot_std
        return out if isinstance(out, Tensor) else out.astype(np.float32)

    def denormalize_slots(self, slots: ArrayLike) -> ArrayLike:
        """The inverse of ``normalize_slots``, e.g. before the encoder's decoder draws predicted slots."""
        out = slots * self.slot_std + self._slot_shift(slots)
        return out if isinstance(out, Tensor) else out.astype(np.float32)

    def normalize_actions(self, blocks: ArrayLike) -> ArrayLike:
        """(..., 10) relative action blocks -> z-scored."""
        return _apply(blocks, self.action_mean, self.action_std, inverse=False)

    def denormalize_actions(self, blocks: ArrayLike) -> ArrayLike:
        """(..., 10) z-scored blocks (e.g. CEM samples) -> relative env actions, step-major."""
        return _apply(blocks, self.action_mean, self.action_std, inverse=True)

    def normalize_proprio(self, proprio: ArrayLike) -> ArrayLike:
        """(..., 4) agent x, y, vx, vy -> z-scored."""
        return _apply(proprio, self.proprio_mean, self.proprio_std, inverse=False)

    def denormalize_proprio(self, proprio: ArrayLike) -> ArrayLike:
        return _apply(proprio, self.proprio_mean, self.proprio_std, inverse=True)
