"""Frozen training configuration with the paper's PushT defaults (AdamW, batch 256, 30 epochs)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

# Fields that may change between a run and its --resume (they do not change what was computed so far).
RESUMABLE_FIELDS: tuple[str, ...] = ("epochs",)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings. Learning rates per parameter group, as in the paper:
    predictor 5e-4, proprio encoder 1e-4, action encoder 5e-4. The paper names no
    schedule, so the rates stay constant; gradients are clipped to norm
    ``grad_clip`` (0 = off) against the rare spike of a recurrent model."""

    epochs: int = 30
    batch_size: int = 256
    lr_predictor: float = 5e-4
    lr_proprio: float = 1e-4
    lr_action: float = 5e-4
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"epochs and batch_size must be >= 1, got {self.epochs}, {self.batch_size}")
        for name in ("lr_predictor", "lr_proprio", "lr_action"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.weight_decay < 0 or self.grad_clip < 0:
            raise ValueError("weight_decay and grad_clip must be >= 0")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def identity(self) -> dict[str, Any]:
        """The fields a resumed run must share with the run it continues."""
        return {k: v for k, v in self.to_dict().items() if k not in RESUMABLE_FIELDS}
