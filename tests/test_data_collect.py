"""`collect`: data consistency, determinism across worker counts, interruption and resume, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from envs import PushTEnv
from wag_plan.cli import main
from wag_plan.data.collect import CollectConfig, collect
from wag_plan.data.format import PushTDataset

# 3 train + 2 val episodes of 20 steps in 1-episode chunks: 5 chunks, a few seconds.
TINY = CollectConfig(episodes=3, val_episodes=2, episode_steps=20, render_size=16, chunk_episodes=1)
ARRAYS = ("pixels", "state", "proprio", "action_rel", "action_abs", "sim_state", "contacts", "target_pose",
          "episode_ends")


def _arrays(root: Path) -> dict[str, np.ndarray]:
    ds = PushTDataset(root)
    out = {}
    for split in ("train", "val"):
        s = ds[split]
        for name in ARRAYS:
            out[f"{split}/{name}"] = np.asarray(s.episode_ends if name == "episode_ends" else s.arrays[name])
    return out


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("ref") / "ds"
    collect(TINY, root, workers=1, progress=False)
    return root


def test_collected_rows_are_consistent(reference: Path) -> None:
    ds = PushTDataset(reference, render_size=16)
    train = ds["train"]
    assert train.n_episodes == 3 and train.n_steps == 60 and ds["val"].n_episodes == 2
    assert not (reference / ".partial").exists()
    s, sim = np.asarray(train.state), np.asarray(train.sim_state)
    np.testing.assert_allclose(s[:, :4], sim[:, :4], atol=1e-3)
    np.testing.assert_allclose(train.proprio, s[:, [0, 1, 5, 6]])
    # Relative action = (absolute target - agent position) / 100, within the 25 px pace limit.
    np.testing.assert_allclose(train.action_rel, (np.asarray(train.action_abs, np.float64) - sim[:, :2]) / 100,
                               atol=1e-6)
    assert np.abs(train.action_rel).max() <= 0.25 + 1e-6
    # Frames are the env's own rendering of the stored state.
    env = PushTEnv(render_size=16)
    np.testing.assert_array_equal(train.pixels[5], env.render_state(sim[5]))
    # Replaying the stored float32 absolute targets from row 0 reproduces the episode.
    env = PushTEnv(obs_type="state", action_mode="absolute")
    env.reset(options={"sim_state": sim[0]})
    for t in range(19):
        env.step_target(np.asarray(train.action_abs[t], np.float64))
    np.testing.assert_allclose(env.get_state()[:5], sim[19, :5], atol=1e-6)
    meta = ds.meta
    assert meta["policy"]["name"] == "push_expert" and meta["splits"]["val"] == {"episodes": 2, "steps": 40}
    assert meta["seed"] == 0 and meta["render_size"] == 16


def test_interrupted_collect_resumes_bit_for_bit(tmp_path: Path, reference: Path) -> None:
    out = tmp_path / "ds"
    assert collect(TINY, out, workers=1, progress=False, max_chunks=2) is None
    # An interrupted collect is a clearly partial dataset: chunks in .partial/, no meta.json.
    assert not (out / "meta.json").exists() and len(list((out / ".partial").glob("*.npz"))) == 2
    with pytest.raises(ValueError, match="partial dataset"):
        PushTDataset(out)
    with pytest.raises(ValueError, match="--resume"):
        collect(TINY, out, workers=1, progress=False)
    with pytest.raises(ValueError, match="other settings"):
        collect(CollectConfig(**{**TINY.__dict__, "seed": 1}), out, workers=1, resume=True, progress=False)
    # Resume with 2 workers: same bits as the uninterrupted 1-worker run.
    collect(TINY, out, workers=2, resume=True, progress=False)
    ref, got = _arrays(reference), _arrays(out)
    for key in ref:
        np.testing.assert_array_equal(got[key], ref[key], err_msg=key)
    with pytest.raises(ValueError, match="already holds a complete dataset"):
        collect(TINY, out, workers=1, progress=False)


def test_a_collect_killed_after_its_meta_is_finished_by_resume(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    meta = collect(TINY, out, workers=1, progress=False)
    (out / ".partial").mkdir()  # what a kill between meta.json and the chunks' removal leaves
    assert PushTDataset(out).meta == meta  # meta.json is the completion marker
    assert collect(TINY, out, workers=1, resume=True, progress=False) == meta
    assert not (out / ".partial").exists()


def test_a_resume_under_other_code_versions_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    assert collect(TINY, out, workers=1, progress=False, max_chunks=1) is None
    config = out / ".partial" / "config.json"
    saved = json.loads(config.read_text())
    assert set(saved["made_by"]) == {"wag_plan", "pymunk", "reference_exact"}
    config.write_text(json.dumps({**saved, "made_by": {**saved["made_by"], "pymunk": "6.0.0"}}))
    with pytest.raises(ValueError, match="other settings or code"):
        collect(TINY, out, workers=1, resume=True, progress=False)


@pytest.mark.parametrize("field, value", [("render_size", 4), ("seed", -1), ("goal_zone_prob", 1.5)])
def test_bad_settings_are_refused_before_anything_is_written(tmp_path: Path, field: str, value: float) -> None:
    with pytest.raises(ValueError, match="render_size >= 8 px, seed >= 0 and goal_zone_prob in"):
        collect(CollectConfig(**{**TINY.__dict__, field: value}), tmp_path / "ds", workers=1, progress=False)
    assert not (tmp_path / "ds").exists()


def test_cli_collect_stats_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    assert main(["collect", "--out", str(out), "--episodes", "2", "--val-episodes", "1", "--episode-steps", "30",
                 "--render-size", "16", "--workers", "1", "--no-progress"]) == 0
    assert "collected" in capsys.readouterr().out
    stats_file = tmp_path / "stats.json"
    assert main(["data-stats", str(out), "--json", str(stats_file)]) == 0
    stats = json.loads(stats_file.read_text())
    for key in ("episodes", "steps", "contact_fraction", "nontrivial_window_fraction", "action_std",
                "goal_distance_px"):
        assert key in stats
    assert stats["episodes"] == 3 and stats["steps"] == 90
    assert main(["data-stats", str(tmp_path / "missing")]) == 2
    assert "dataset directory not found" in capsys.readouterr().err
    short = tmp_path / "short"  # episodes shorter than the 25-step goal offset: no goal statistics
    assert main(["collect", "--out", str(short), "--episodes", "1", "--val-episodes", "0", "--episode-steps", "3",
                 "--render-size", "16", "--workers", "1", "--no-progress"]) == 0
    assert main(["data-stats", str(short)]) == 0
    assert "no goal statistics" in capsys.readouterr().out
    assert main(["lab", "expert-eval", "--episodes", "0"]) == 2
    assert "episodes >= 1" in capsys.readouterr().err


def test_pixels_are_rendered_on_read_unless_stored(reference: Path, tmp_path: Path) -> None:
    import dataclasses

    assert not (reference / "train" / "pixels.npy").exists()
    assert PushTDataset(reference).meta["pixels"] == "rendered"
    stored = tmp_path / "stored"
    collect(dataclasses.replace(TINY, store_pixels=True), stored, workers=1, progress=False)
    assert (stored / "train" / "pixels.npy").is_file() and "pixels" not in PushTDataset(stored).meta
    drawn, saved = _arrays(reference), _arrays(stored)
    for name in drawn:
        assert drawn[name].tobytes() == saved[name].tobytes(), name  # what reads it cannot tell


def test_a_full_disk_is_refused_up_front_and_a_resume_finishes_the_same_data(reference: Path, tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch,
                                                                          capsys: pytest.CaptureFixture) -> None:
    import shutil
    from collections import namedtuple

    real = shutil.disk_usage
    usage = namedtuple("usage", "total used free")
    out = tmp_path / "ds"
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10**9, 10**9 - 1000, 1000))
    assert main(["collect", "--out", str(out), "--episodes", "3", "--val-episodes", "2", "--episode-steps", "20",
                 "--render-size", "16", "--chunk-episodes", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "not enough disk space for the dataset" in err and "GB free" in err
    assert not out.exists()  # refused before anything was written
    # The disk fills after the chunks: the split arrays are refused, the chunks stay for --resume.
    monkeypatch.setattr(shutil, "disk_usage", real)
    monkeypatch.setattr("wag_plan.data.collect.write_split",
                        lambda *a, **k: (_ for _ in ()).throw(OSError(28, "not enough disk space for the split")))
    with pytest.raises(OSError, match="not enough disk space"):
        collect(TINY, out, workers=1, progress=False)
    assert (out / ".partial").is_dir() and not (out / "meta.json").exists()
    monkeypatch.undo()
    collect(TINY, out, workers=1, resume=True, progress=False)
    drawn, again = _arrays(reference), _arrays(out)
    assert all(drawn[name].tobytes() == again[name].tobytes() for name in drawn)
