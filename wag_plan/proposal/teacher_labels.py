"""The teacher labels of `wag-plan lab label-proposal` (DAgger): their arrays and their files.

``OUT/labels_seed_S.npz`` holds one seed's labelled states (``TeacherLabels``), ``OUT/labels.json``
the setting they were made with (encoder hash, normalisation statistics) and the seeds done.
``wag-plan train-proposal --labels DIR`` reads them here; the labelling itself, which runs the
evaluation loop, is ``wag_plan.lab.dagger``.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wag_plan.atomic_io import save_npz_atomic
from wag_plan.model.normalization import NormStats
from wag_plan.training.data import INIT_FROM_STATS_RTOL

LABELS_KIND = "proposal_labels"
LABELS_CONFIG = "labels.json"


@dataclass(frozen=True)
class TeacherLabels:
    """n labelled states, in the policy's input units (the predictor's normalisation).

    slots, goal_slots: (n, n_slots, slot_dim) normalised; proprio, goal_proprio: (n, 4) z-scored;
    blocks_to_goal: (n,) int64, what the policy was told; actions: (n, label_blocks, 2 f) the
    teacher's z-scored leading blocks.
    """

    slots: np.ndarray
    proprio: np.ndarray
    goal_slots: np.ndarray
    goal_proprio: np.ndarray
    blocks_to_goal: np.ndarray
    actions: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.slots)
        if self.slots.ndim != 3 or self.goal_slots.shape != self.slots.shape:
            raise ValueError(f"slots and goal_slots must be (n, n_slots, dim) alike, got {self.slots.shape} and "
                             f"{self.goal_slots.shape}")
        for name in ("proprio", "goal_proprio", "blocks_to_goal", "actions"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"TeacherLabels.{name} has {len(getattr(self, name))} rows, slots {n}")
        if self.actions.ndim != 3:
            raise ValueError(f"actions must be (n, label_blocks, action_dim), got {self.actions.shape}")

    def __len__(self) -> int:
        return len(self.slots)

    @staticmethod
    def concat(parts: list["TeacherLabels"]) -> "TeacherLabels":
        if not parts:
            raise ValueError("no labels to join")
        return TeacherLabels(*(np.concatenate([getattr(p, f.name) for p in parts])
                               for f in dataclasses.fields(TeacherLabels)))

    def save(self, path: Path) -> None:
        save_npz_atomic(path, {f.name: getattr(self, f.name) for f in dataclasses.fields(self)})

    @staticmethod
    def load(path: Path) -> "TeacherLabels":
        with np.load(path, allow_pickle=False) as z:
            missing = [f.name for f in dataclasses.fields(TeacherLabels) if f.name not in z.files]
            if missing:
                raise ValueError(f"{path}: not a labels file of `wag-plan lab label-proposal` (missing {missing})")
            return TeacherLabels(*(z[f.name] for f in dataclasses.fields(TeacherLabels)))


def labels_path(out: Path, seed: int) -> Path:
    return Path(out) / f"labels_seed_{seed}.npz"


def load_label_seeds(directory: Path, seeds: tuple[int, ...] | None = None) -> TeacherLabels:
    """The labels of ``seeds`` (default: every seed the directory finished), in that order."""
    config_path = Path(directory) / LABELS_CONFIG
    if not config_path.is_file():
        raise FileNotFoundError(f"{config_path} is missing: give the --out of `wag-plan lab label-proposal`")
    done = [int(s) for s in json.loads(config_path.read_text()).get("seeds", {})]
    wanted = done if seeds is None else list(seeds)
    missing = [s for s in wanted if s not in done]
    if missing or not wanted:
        raise ValueError(f"{directory} holds the labels of seeds {done}, not {missing or 'any'}")
    return TeacherLabels.concat([TeacherLabels.load(labels_path(Path(directory), s)) for s in wanted])


def load_label_dirs(dirs: tuple[Path, ...], encoder_hash: str, stats: NormStats) -> TeacherLabels:
    """Every seed's labels in ``dirs``, checked to be made on ``encoder_hash``'s slots with ``stats``."""
    parts = []
    for directory in dirs:
        config_path = Path(directory) / LABELS_CONFIG
        if not config_path.is_file():
            raise FileNotFoundError(f"{config_path} is missing: --labels takes the --out of `wag-plan lab label-proposal`")
        saved = json.loads(config_path.read_text())
        setting = saved.get("setting", {})
        if setting.get("encoder_hash") != encoder_hash:
            raise ValueError(f"{directory}: labels made on the slots of encoder {setting.get('encoder_hash')}, the "
                             f"dataset's slot cache is encoder {encoder_hash}")
        if not NormStats.from_dict(setting["norm_stats"]).matches(stats, rtol=INIT_FROM_STATS_RTOL):
            raise ValueError(f"{directory}: labels normalised with other statistics than this dataset's (made with a "
                             "checkpoint trained on another dataset)")
        parts.append(load_label_seeds(Path(directory)))
    return TeacherLabels.concat(parts)
