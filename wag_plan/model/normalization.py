"""z-scoring of proprio and action blocks with the dataset's train-split statistics.

The dataset's ``meta.json`` holds per-env-step action stats (2-d); an action
block is ``frameskip`` env actions laid out step-major, so its 10-d stats are
the 2-d ones tiled ``frameskip`` times.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

ArrayLike = np.ndarray | Tensor

# A dimension that never varies in the data (std 0) is left unscaled instead of divided by 0.
_MIN_STD = 1e-6


def _vector(name: str, values: Any, size: int) -> tuple[float, ...]:
    array = np.asarray(values, dtype=np.float64).reshape(-1)
    if array.shape != (size,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: expected {size} finite numbers, got {values!r}")
    return tuple(float(v) for v in array)


def _safe_std(std: tuple[float, ...]) -> tuple[float, ...]:
    return tuple(s if s > _MIN_STD else 1.0 for s in std)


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
    """Means and standard deviations: action blocks (2 * frameskip) and proprio (4)."""

    action_mean: tuple[float, ...]
    action_std: tuple[float, ...]
    proprio_mean: tuple[float, ...]
    proprio_std: tuple[float, ...]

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

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NormStats:
        return cls(*(tuple(float(v) for v in data[name]) for name in
                     ("action_mean", "action_std", "proprio_mean", "proprio_std")))

    def to_dict(self) -> dict[str, list[float]]:
        return {"action_mean": list(self.action_mean), "action_std": list(self.action_std),
                "proprio_mean": list(self.proprio_mean), "proprio_std": list(self.proprio_std)}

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
