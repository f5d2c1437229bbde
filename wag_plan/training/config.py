"""Frozen training configuration with the paper's PushT defaults (AdamW, batch 256, 30 epochs)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

LrSchedule = Literal["constant", "cosine"]
LR_SCHEDULES: tuple[str, ...] = ("constant", "cosine")
Precision = Literal["float32", "bfloat16"]
PRECISIONS: tuple[str, ...] = ("float32", "bfloat16")

# Fields that may change between a run and its --resume (they do not change what was computed so far).
# With a cosine schedule the epoch count sets every step's learning rate, so it may not change then.
RESUMABLE_FIELDS: tuple[str, ...] = ("epochs",)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings. Learning rates per parameter group, as in the paper:
    predictor 5e-4, proprio encoder 1e-4, action encoder 5e-4. The paper names no
    schedule, so by default the rates stay constant; ``lr_schedule="cosine"``
    lowers every rate along a half cosine, step by step, from its base value at
    the first step to ``lr_final`` times it at the end of epoch ``epochs`` (so a
    run ends at a small rate and its last epochs settle instead of wandering).
    Gradients are clipped to norm ``grad_clip`` (0 = off) against the rare spike
    of a recurrent model. ``precision="bfloat16"`` runs the training forward and backward under
    bfloat16 autocast (weights, optimiser state, validation and checkpoints stay float32): on a CPU
    with AVX512-BF16 or AMX, or a GPU, a wide WaG trains faster (docs/EXPERIMENTS.md); on other CPUs slower.
    ``epoch_batches``: an epoch is at most this many global batches, the first of its shuffled ones
    (None: every full batch), so that runs on datasets of different sizes take the same steps on the
    same schedule (data-volume curves)."""

    epochs: int = 30
    batch_size: int = 256
    lr_predictor: float = 5e-4
    lr_proprio: float = 1e-4
    lr_action: float = 5e-4
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0
    lr_schedule: LrSchedule = "constant"
    lr_final: float = 0.1  # cosine only: the last step's rate, as a fraction of the base rate
    precision: Precision = "float32"
    epoch_batches: int | None = None

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"epochs and batch_size must be >= 1, got {self.epochs}, {self.batch_size}")
        if self.epoch_batches is not None and self.epoch_batches < 1:
            raise ValueError(f"epoch_batches must be >= 1 (or None: whole epochs), got {self.epoch_batches}")
        for name in ("lr_predictor", "lr_proprio", "lr_action"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.weight_decay < 0 or self.grad_clip < 0:
            raise ValueError("weight_decay and grad_clip must be >= 0")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if not 0.0 <= self.lr_final <= 1.0:
            raise ValueError(f"lr_final is a fraction of the base rate, in [0, 1]; got {self.lr_final}")

    def lr_factor(self, epoch: int, step: int, steps_per_epoch: int) -> float:
        """The multiplier of every base rate at ``step`` (0-based) of ``epoch`` (1-based)."""
        if self.lr_schedule == "constant":
            return 1.0
        progress = min(1.0, ((epoch - 1) + step / max(steps_per_epoch, 1)) / self.epochs)
        return self.lr_final + (1.0 - self.lr_final) * 0.5 * (1.0 + math.cos(math.pi * progress))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def identity(self) -> dict[str, Any]:
        """The fields a resumed run must share with the run it continues."""
        resumable = RESUMABLE_FIELDS if self.lr_schedule == "constant" else ()
        return {k: v for k, v in self.to_dict().items() if k not in resumable}
