"""A set of action plans, each tied to the dataset row it was planned from: what `wag-plan derive --kind
elites` executes.

``wag-plan plan-elites`` (wag_plan/harvest) writes one: at planning calls from a dataset's states it
keeps the cheapest candidates of every planner iteration. Kept in the data layer so that `derive`
can read it without depending on the world model.

File (``.npz``, written atomically), per split S in ``train`` / ``val``:

  S_episode: (M,) int64 the source episode of each plan
  S_row:     (M,) int64 the row within that episode the plan starts at (the planning call's frame)
  S_actions: (M, steps, 2) float32 relative actions in the env's space [-1, 1]
  meta:      uint8 JSON: ``kind``, ``format_version``, ``source_fingerprint`` (of the source's meta.json)
             and whatever the producer records (checkpoint, model, planner budget, ...).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wag_plan.atomic_io import save_npz_atomic

PLAN_SET_KIND = "wag_plan.plan_set"
PLAN_SET_FORMAT_VERSION = 1
SPLITS = ("train", "val")


@dataclass(frozen=True)
class SplitPlans:
    """episode, row: (M,) int64; actions: (M, steps, 2) float32 relative."""

    episode: np.ndarray
    row: np.ndarray
    actions: np.ndarray

    def __post_init__(self) -> None:
        m = len(self.episode)
        if self.row.shape != (m,) or self.actions.ndim != 3 or self.actions.shape[0] != m or \
                self.actions.shape[2] != 2:
            raise ValueError(f"plans of inconsistent shapes: episode {self.episode.shape}, row {self.row.shape}, "
                             f"actions {self.actions.shape} (want (M,), (M,), (M, steps, 2))")

    def __len__(self) -> int:
        return len(self.episode)

    @classmethod
    def empty(cls, steps: int) -> SplitPlans:
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, steps, 2), np.float32))


@dataclass(frozen=True)
class PlanSet:
    """Plans per split (``SplitPlans``) and the producer's meta (module doc)."""

    splits: dict[str, SplitPlans]
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(next(iter(self.splits.values())).actions.shape[1])

    def save(self, path: str | os.PathLike) -> None:
        meta = {**self.meta, "kind": PLAN_SET_KIND, "format_version": PLAN_SET_FORMAT_VERSION}
        arrays: dict[str, np.ndarray] = {"meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)}
        for name, plans in self.splits.items():
            arrays.update({f"{name}_episode": plans.episode.astype(np.int64), f"{name}_row": plans.row.astype(np.int64),
                           f"{name}_actions": plans.actions.astype(np.float32)})
        save_npz_atomic(path, arrays, compressed=True)

    @classmethod
    def load(cls, path: str | os.PathLike) -> PlanSet:
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                splits = {name: SplitPlans(z[f"{name}_episode"], z[f"{name}_row"], z[f"{name}_actions"])
                          for name in SPLITS if f"{name}_episode" in z}
        except (OSError, KeyError, ValueError) as err:
            raise ValueError(f"{path}: not a plan set ({err}); write one with `wag-plan plan-elites`") from err
        if meta.get("kind") != PLAN_SET_KIND or meta.get("format_version") != PLAN_SET_FORMAT_VERSION:
            raise ValueError(f"{path}: a {meta.get('kind')!r} file of version {meta.get('format_version')}, not a "
                             f"plan set of version {PLAN_SET_FORMAT_VERSION}; rewrite it with `wag-plan plan-elites`")
        if not splits:
            raise ValueError(f"{path} holds no plans")
        if len({p.actions.shape[1] for p in splits.values()}) != 1:
            raise ValueError(f"{path}: the splits' plans differ in length")
        return cls(splits, meta)
