"""Dataset format: writer/reader round trip, memory mapping, validation errors, windows, stats."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from wag_plan.data.collect import build_meta
from wag_plan.data.format import PushTDataset, open_split, write_meta, write_split
from wag_plan.data.sampler import WindowSampler
from wag_plan.data.stats import dataset_stats, write_preview

RENDER = 16


def synthetic_episode(length: int, episode_id: int, moving: bool = True) -> dict[str, np.ndarray]:
    """An episode whose rows encode (episode id, step) so that slicing errors show:
    state[:, 0] = episode id, state[:, 1] = step; the block moves 1 px per step when ``moving``."""
    t = np.arange(length, dtype=np.float64)
    state = np.zeros((length, 7), np.float32)
    state[:, 0], state[:, 1] = episode_id, t
    state[:, 2], state[:, 3] = 200.0 + (t if moving else 0.0), 250.0
    sim = np.zeros((length, 10))
    sim[:, [0, 1, 2, 3]] = state[:, [0, 1, 2, 3]]
    return {
        "pixels": np.full((length, RENDER, RENDER, 3), episode_id % 256, np.uint8),
        "state": state,
        "proprio": state[:, [0, 1, 5, 6]].copy(),
        "action_rel": np.stack([np.full(length, episode_id), t], 1).astype(np.float32),
        "action_abs": np.stack([np.full(length, episode_id), t], 1).astype(np.float32),
        "sim_state": sim,
        "contacts": (np.arange(length) % 2).astype(np.int16),  # every other step touches
    }


def make_dataset(root: Path, train_lengths: list[int], val_lengths: list[int] = [30]) -> Path:
    splits = {}
    eid = 0
    for name, lengths in (("train", train_lengths), ("val", val_lengths)):
        eps = []
        for n in lengths:
            eps.append(synthetic_episode(n, eid))
            eid += 1
        write_split(root / name, eps, sum(lengths), RENDER)
        splits[name] = {"episodes": len(lengths), "steps": sum(lengths)}
    write_meta(root, build_meta(RENDER, {"name": "synthetic"}, 0, splits, root))
    return root


def test_round_trip_and_memmap(tmp_path: Path) -> None:
    root = make_dataset(tmp_path / "ds", [7, 3, 12])
    ds = PushTDataset(root, render_size=RENDER)
    train = ds["train"]
    assert train.n_episodes == 3 and train.n_steps == 22
    assert train.episode_ends.tolist() == [7, 10, 22]
    for name in ("pixels", "state", "proprio", "action_rel", "action_abs", "sim_state", "contacts"):
        assert isinstance(train.arrays[name], np.memmap), name
        assert not train.arrays[name].flags.writeable
    ep = train.episode(1)
    np.testing.assert_array_equal(ep["state"][:, 0], 1.0)
    np.testing.assert_array_equal(ep["state"][:, 1], np.arange(3))
    assert train.pixels.shape == (22, RENDER, RENDER, 3) and train.pixels.dtype == np.uint8
    np.testing.assert_array_equal(train.episode_index(np.array([0, 6, 7, 9, 10, 21])), [0, 0, 1, 1, 2, 2])
    meta = json.loads((root / "meta.json").read_text())
    for key in ("format_version", "render_size", "env", "policy", "seed", "wag_plan_version", "splits", "stats"):
        assert key in meta
    # Stats are those of the train split only.
    np.testing.assert_allclose(ds.stats["action_rel_mean"], np.asarray(train.action_rel, np.float64).mean(0))
    assert len(ds.stats["proprio_std"]) == 4
    assert ds["val"].n_steps == 30


def test_windows_never_cross_episodes(tmp_path: Path) -> None:
    root = make_dataset(tmp_path / "ds", [7, 3, 12, 11])
    sampler = WindowSampler(open_split(root, "train"), n_frames=3, frameskip=5, fields=("state", "pixels"))
    # span 11: only the 12- and 11-step episodes fit, with 2 and 1 start rows.
    assert sampler.starts.tolist() == [10, 11, 22]
    batch = sampler.get(np.arange(len(sampler)))
    eid, step = batch["state"][..., 0], batch["state"][..., 1]
    assert (eid == eid[:, :1]).all()  # one episode per window
    np.testing.assert_array_equal(np.diff(step, axis=1), 5)
    assert batch["pixels"].shape == (3, 3, RENDER, RENDER, 3)
    # Action block k holds steps t + 5k ... t + 5k + 4, step-major (x, y) pairs.
    assert batch["actions"].shape == (3, 2, 10)
    np.testing.assert_array_equal(batch["actions"][0, 1, 1::2], step[0, 1] + np.arange(5))
    np.testing.assert_array_equal(batch["actions"][..., 0::2], eid[:, :2, None].repeat(5, -1))
    seen = np.concatenate([b["rows"][:, 0] for b in sampler.batches(2, seed=1)])
    assert sorted(seen.tolist()) == [10, 11, 22]
    sample = sampler.sample(8, np.random.default_rng(0))
    assert sample["episode"].shape == (8,) and set(sample["episode"].tolist()) <= {2, 3}


def test_reader_errors_name_the_problem(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="not found"):
        PushTDataset(tmp_path / "nothing")
    root = make_dataset(tmp_path / "ds", [7, 3])
    with pytest.raises(ValueError, match="render size mismatch.*16 px but 64 px"):
        PushTDataset(root, render_size=64)

    meta = json.loads((root / "meta.json").read_text())
    meta["splits"]["train"]["steps"] = 11
    (root / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="episode_ends.npy.*11 steps"):
        PushTDataset(root)["train"]
    meta["splits"]["train"]["steps"] = 10
    (root / "meta.json").write_text(json.dumps(meta))

    (root / "train" / "proprio.npy").write_bytes(b"garbage")
    with pytest.raises(ValueError, match=r"corrupt dataset array .*proprio\.npy"):
        PushTDataset(root)["train"]
    np.save(root / "train" / "proprio.npy", np.zeros((9, 4), np.float32))
    with pytest.raises(ValueError, match=r"proprio\.npy: shape mismatch"):
        PushTDataset(root)["train"]
    (root / "train" / "proprio.npy").unlink()
    with pytest.raises(FileNotFoundError, match=r"proprio\.npy"):
        PushTDataset(root)["train"]

    (root / "meta.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt .*meta.json"):
        PushTDataset(root)
    (root / "meta.json").unlink()
    with pytest.raises(FileNotFoundError, match="meta.json is missing"):
        PushTDataset(root)
    (root / ".partial").mkdir()
    with pytest.raises(ValueError, match="partial dataset.*--resume"):
        PushTDataset(root)


def test_stats_and_preview(tmp_path: Path) -> None:
    root = make_dataset(tmp_path / "ds", [40, 26, 20], val_lengths=[30])
    stats = dataset_stats(root)
    assert stats["episodes"] == 4 and stats["steps"] == 116
    # Every other step has contact; the block moves 1 px per step, so 25-step windows move 25 px.
    assert stats["contact_fraction"] == pytest.approx(0.5, abs=0.02)
    assert stats["nontrivial_window_fraction"] == 1.0
    assert stats["windows"] == 15 + 1 + 0 + 5
    # Agent y (= step) and block x both advance 25: joint distance 25 * sqrt(2).
    assert stats["goal_distance_px"] == pytest.approx(25 * np.sqrt(2), rel=1e-5)
    assert stats["splits"]["train"]["episodes"] == 3
    png = tmp_path / "preview.png"
    write_preview(root, png, grid=2, tile=64)
    image = cv2.imread(str(png))
    assert image is not None and image.shape == (128, 128, 3)


def test_nontrivial_windows_count_block_motion_only(tmp_path: Path) -> None:
    """The agent walks 25 px per window but the block stays put: no window is a non-trivial goal."""
    root = tmp_path / "still"
    write_split(root / "train", [synthetic_episode(40, 0, moving=False)], 40, RENDER)
    write_meta(root, build_meta(RENDER, {"name": "synthetic"}, 0, {"train": {"episodes": 1, "steps": 40}}, root))
    stats = dataset_stats(root)
    assert stats["windows"] == 15 and stats["nontrivial_window_fraction"] == 0.0
    assert stats["goal_distance_px"] == pytest.approx(25.0)
