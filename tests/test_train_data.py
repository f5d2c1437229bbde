"""The fake dataset + slot cache helper (docs/FORMATS.md) and the training data layer.

``make_fake_dataset`` is imported by the other predictor tests. Its slots are
a fixed random nonlinear function of the true state, and the agent moves with
its actions and pushes the block when close, so a predictor can learn them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import pytest

from wag_plan.data.windows import action_blocks, frame_rows
from wag_plan.model.normalization import NormStats
from wag_plan.encoders.slot_cache import dataset_fingerprint
from wag_plan.training.data import SplitWindows, open_slot_cache, resolve_slots_hash

FAKE_HASH = "fakeenc0123"


def _episode(rng: np.random.Generator, length: int) -> dict[str, np.ndarray]:
    agent = rng.uniform(150, 350, 2)
    block = rng.uniform(200, 300, 2)
    angle = rng.uniform(0, 2 * np.pi)
    velocity = np.zeros(2)
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("state", "proprio", "action_rel", "action_abs", "sim_state")}
    for _ in range(length):
        action = np.clip(rng.normal(0.0, 0.3, 2), -1, 1)
        rows["state"].append(np.array([*agent, *block, angle % (2 * np.pi), *velocity]))
        rows["proprio"].append(np.array([*agent, *velocity]))
        rows["action_rel"].append(action)
        rows["action_abs"].append(agent + 100 * action)
        rows["sim_state"].append(np.array([*agent, *block, angle, *velocity, 0.0, 0.0, 0.0]))
        moved = np.clip(agent + 50 * action, 20, 490)
        velocity = (moved - agent) * 10
        if np.linalg.norm(moved - block) < 80:  # push the block along
            block = np.clip(block + 0.5 * (moved - agent), 20, 490)
            angle += 0.01 * float(moved[0] - agent[0])
        agent = moved
    return {k: np.stack(v) for k, v in rows.items()}


def _slots(state: np.ndarray, projection: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    features = np.stack([state[:, 0] / 256 - 1, state[:, 1] / 256 - 1, state[:, 2] / 256 - 1,
                         state[:, 3] / 256 - 1, np.cos(state[:, 4]), np.sin(state[:, 4])], axis=1)
    slots = np.tanh(np.einsum("nf,kfd->nkd", features, projection))
    return (slots + 0.01 * rng.normal(size=slots.shape)).astype(np.float16)


def make_fake_dataset(root: Path, train_episodes: int = 6, val_episodes: int = 2, length: int = 60,
                      slot_dim: int = 128, seed: int = 0, encoder_hash: str = FAKE_HASH) -> Path:
    """A complete dataset directory with one slot cache, as docs/FORMATS.md lays it out
    (plus the cache meta's dataset fingerprint that ``wag-plan encode`` writes and checks)."""
    rng = np.random.default_rng(seed)
    projection = rng.normal(size=(4, 6, slot_dim)) * 1.5
    splits = {}
    stats = None
    for split, n_episodes in (("train", train_episodes), ("val", val_episodes)):
        episodes = [_episode(rng, length) for _ in range(n_episodes)]
        arrays = {k: np.concatenate([e[k] for e in episodes]) for k in episodes[0]}
        n = len(arrays["state"])
        folder = root / split
        folder.mkdir(parents=True)
        np.save(folder / "pixels.npy", np.zeros((n, 64, 64, 3), dtype=np.uint8))
        np.save(folder / "state.npy", arrays["state"].astype(np.float32))
        np.save(folder / "proprio.npy", arrays["proprio"].astype(np.float32))
        np.save(folder / "action_rel.npy", arrays["action_rel"].astype(np.float32))
        np.save(folder / "action_abs.npy", arrays["action_abs"].astype(np.float32))
        np.save(folder / "sim_state.npy", arrays["sim_state"].astype(np.float64))
        np.save(folder / "episode_ends.npy", np.cumsum([length] * n_episodes).astype(np.int64))
        cache = root / "slots" / encoder_hash / split
        cache.mkdir(parents=True)
        np.save(cache / "slots.npy", _slots(arrays["state"], projection, rng))
        splits[split] = {"episodes": n_episodes, "steps": n}
        if split == "train":
            stats = {"action_rel_mean": arrays["action_rel"].mean(0).tolist(),
                     "action_rel_std": arrays["action_rel"].std(0).tolist(),
                     "proprio_mean": arrays["proprio"].mean(0).tolist(),
                     "proprio_std": arrays["proprio"].std(0).tolist()}
    # meta.json files last: the dataset's, then the cache's, which records the dataset's fingerprint.
    (root / "meta.json").write_text(json.dumps(
        {"format_version": 1, "render_size": 64, "env": {}, "policy": {"name": "fake", "noise": 0.3},
         "seed": seed, "wag_plan_version": "test", "splits": splits, "stats": stats}))
    (root / "slots" / encoder_hash / "meta.json").write_text(json.dumps(
        {"format_version": 1, "encoder_hash": encoder_hash, "encoder_kind": "fake", "n_slots": 4,
         "slot_dim": slot_dim, "dtype": "float16", "dataset_fingerprint": dataset_fingerprint(root),
         "rows": {split: info["steps"] for split, info in splits.items()}}))
    return root


def test_windows_read_the_rows_of_their_frames(tmp_path: Path) -> None:
    root = make_fake_dataset(tmp_path / "data", train_episodes=2, val_episodes=1, length=40)
    meta = json.loads((root / "meta.json").read_text())
    stats = NormStats.from_dataset_meta(meta, frameskip=5)
    slots = open_slot_cache(root, resolve_slots_hash(root, "auto"), 4, 128)
    windows = SplitWindows(root, "train", slots["train"], n_frames=6, frameskip=5, stats=stats)
    assert len(windows) == 2 * (40 - 25)  # a window spans 26 rows and never crosses an episode end
    batch = windows.batch(np.array([0, 16]))
    starts = windows.starts[[0, 16]]
    rows = frame_rows(starts, 6, 5)
    slots = np.load(root / "slots" / FAKE_HASH / "train" / "slots.npy")
    np.testing.assert_allclose(batch.slots.numpy(), slots[rows].astype(np.float32))
    proprio = np.load(root / "train" / "proprio.npy")
    np.testing.assert_allclose(batch.proprio.numpy(), stats.normalize_proprio(proprio[rows]), rtol=1e-5, atol=1e-5)
    blocks = action_blocks(np.load(root / "train" / "action_rel.npy"), starts, 6, 5)
    assert batch.actions.shape == (2, 5, 10)
    np.testing.assert_allclose(stats.denormalize_actions(batch.actions.numpy()), blocks, atol=1e-5)


def test_windows_normalise_slots_with_the_train_split_statistics(tmp_path: Path) -> None:
    root = make_fake_dataset(tmp_path / "data", train_episodes=2, val_episodes=1, length=40)
    cache = open_slot_cache(root, FAKE_HASH, 4, 128)
    stats = NormStats.from_dataset_meta(json.loads((root / "meta.json").read_text()), 5)
    stats = stats.with_slot_statistics(cache["train"])
    raw = cache["train"].astype(np.float64)
    np.testing.assert_allclose(np.asarray(stats.slot_mean).reshape(4, 128), raw.mean(0), atol=1e-5)
    assert stats.slot_std == pytest.approx(float(np.sqrt(((raw - raw.mean(0)) ** 2).mean())), rel=1e-5)
    windows = SplitWindows(root, "train", cache["train"], n_frames=6, frameskip=5, stats=stats)
    batch = windows.batch(np.arange(len(windows)))
    rows = frame_rows(windows.starts, 6, 5)
    np.testing.assert_allclose(stats.denormalize_slots(batch.slots.numpy()), raw[rows], atol=1e-4)
    # Centred and unit-scale over the train split: the predictor's loss weighs the slots like the proprio.
    every_row = stats.normalize_slots(raw.astype(np.float32))
    assert abs(float(every_row.mean())) < 1e-4 and float(every_row.std()) == pytest.approx(1.0, rel=1e-3)
    torch.testing.assert_close(stats.normalize_slots(torch.from_numpy(raw[:3].astype(np.float32))),
                               torch.from_numpy(every_row[:3]))
    with pytest.raises(ValueError, match="do not fit the slot statistics"):
        stats.normalize_slots(np.zeros((2, 4, 64), dtype=np.float32))
    assert NormStats.from_dict(stats.to_dict()) == stats
    # A checkpoint from before slot normalisation carries no slot stats: its slots pass unchanged.
    legacy = {k: v for k, v in stats.to_dict().items() if not k.startswith("slot_")}
    np.testing.assert_array_equal(NormStats.from_dict(legacy).normalize_slots(raw[:2].astype(np.float32)),
                                  raw[:2].astype(np.float32))


def test_slot_cache_resolution_and_checks(tmp_path: Path) -> None:
    root = make_fake_dataset(tmp_path / "data", train_episodes=1, val_episodes=1, length=30)
    assert resolve_slots_hash(root, "auto") == FAKE_HASH
    assert open_slot_cache(root, FAKE_HASH, 4, 128)["val"].shape == (30, 4, 128)
    with pytest.raises(ValueError, match="no complete slot cache for encoder otherhash"):
        open_slot_cache(root, "otherhash", 4, 128)
    with pytest.raises(ValueError, match="n_slots, slot_dim"):
        open_slot_cache(root, FAKE_HASH, 4, 64)
    second = root / "slots" / "secondhash"
    second.mkdir()
    (second / "meta.json").write_text(json.dumps({"encoder_hash": "secondhash"}))
    with pytest.raises(ValueError, match="exactly one complete slot cache"):
        resolve_slots_hash(root, "auto")


def test_windows_refuse_a_slot_array_of_another_length(tmp_path: Path) -> None:
    root = make_fake_dataset(tmp_path / "data", train_episodes=2, val_episodes=1, length=40)
    stats = NormStats.from_dataset_meta(json.loads((root / "meta.json").read_text()), 5)
    cache = open_slot_cache(root, FAKE_HASH, 4, 128)
    with pytest.raises(ValueError, match="slot cache holds 79 rows, the split 80"):
        SplitWindows(root, "train", cache["train"][:-1], n_frames=6, frameskip=5, stats=stats)


def test_a_resume_refuses_a_last_pt_made_with_other_normalisation() -> None:
    from wag_plan.training.data import check_resumable_checkpoint

    stats = NormStats(action_mean=(0.0,) * 10, action_std=(1.0,) * 10, proprio_mean=(0.0,) * 4,
                      proprio_std=(1.0,) * 4)
    checkpoint = {"training": {}, "encoder_hash": "abc", "norm_stats": stats.to_dict()}
    check_resumable_checkpoint(Path("last.pt"), checkpoint, "abc", stats)
    moved = NormStats(action_mean=(0.5,) * 10, action_std=(1.0,) * 10, proprio_mean=(0.0,) * 4,
                      proprio_std=(1.0,) * 4)  # e.g. the dataset was re-collected under the same encoder
    with pytest.raises(ValueError, match="other normalisation statistics"):
        check_resumable_checkpoint(Path("last.pt"), checkpoint, "abc", moved)
    with pytest.raises(ValueError, match="slot cache"):
        check_resumable_checkpoint(Path("last.pt"), checkpoint, "xyz", stats)


def test_max_episodes_takes_the_first_episodes_windows(tmp_path: Path) -> None:
    root = make_fake_dataset(tmp_path / "data", train_episodes=4, val_episodes=1, length=40)
    stats = NormStats.from_dataset_meta(json.loads((root / "meta.json").read_text()), 5)
    cache = open_slot_cache(root, FAKE_HASH, 4, 128)
    full = SplitWindows(root, "train", cache["train"], n_frames=6, frameskip=5, stats=stats)
    prefix = SplitWindows(root, "train", cache["train"], n_frames=6, frameskip=5, stats=stats, max_episodes=3)
    assert len(full) == 4 * 15 and len(prefix) == 3 * 15
    np.testing.assert_array_equal(prefix.starts, full.starts[:45])  # the same windows, in order
    assert frame_rows(prefix.starts, 6, 5).max() < 3 * 40  # no row of episode 4
    for bad in (0, 5):
        with pytest.raises(ValueError, match=f"--max-episodes {bad}: the train split .* holds 4 episodes"):
            SplitWindows(root, "train", cache["train"], n_frames=6, frameskip=5, stats=stats, max_episodes=bad)
