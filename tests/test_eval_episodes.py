"""Start/goal sampling, the episode bundle and the goal replay of `wag-plan evaluate`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from wag_plan.evaluation.episodes import (build_episodes, episode_and_step, export_bundle, load_bundle,
                                          sample_start_rows, valid_start_rows)
from helpers_scripted_push import ScriptedPushConfig, write_scripted_dataset

OFFSET = 25


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_scripted_dataset(tmp_path_factory.mktemp("data"),
                                  ScriptedPushConfig(n_train_episodes=1, n_val_episodes=3, episode_length=60))


@pytest.fixture(scope="module")
def bundle_path(dataset, tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "episodes.npz"
    export_bundle(dataset, path)
    return path


def test_valid_rows_stop_26_steps_before_each_episode_end():
    # Lengths 30, 26, 44, 25: steps 0..L-26 qualify; a 25-step episode has none.
    ends = np.array([30, 56, 100, 125])
    rows = valid_start_rows(ends, OFFSET)
    expected = np.concatenate([np.arange(0, 5), [30], np.arange(56, 75)])
    np.testing.assert_array_equal(rows, expected)
    episode, step = episode_and_step(ends, rows)
    lengths = np.diff(np.concatenate([[0], ends]))
    assert np.all(step <= lengths[episode] - 26)
    # Off by one: the goal row start + 25 is always inside the same episode, start + 26 not always.
    goal_episode, _ = episode_and_step(ends, rows + OFFSET)
    np.testing.assert_array_equal(goal_episode, episode)
    assert np.any(episode_and_step(ends, rows + OFFSET + 1)[0] != episode)


def test_sampler_is_the_protocols_draw_and_deterministic():
    ends = np.array([80, 150, 260])
    rows = valid_start_rows(ends, OFFSET)
    a = sample_start_rows(ends, 3, 40, OFFSET)
    np.testing.assert_array_equal(a, sample_start_rows(ends, 3, 40, OFFSET))
    # Exactly default_rng(seed).choice over the valid rows, without replacement, in draw order.
    np.testing.assert_array_equal(a, rows[np.random.default_rng(3).choice(len(rows), 40, replace=False)])
    assert len(set(a.tolist())) == 40
    assert not np.array_equal(a, sample_start_rows(ends, 4, 40, OFFSET))
    with pytest.raises(ValueError, match="only"):
        sample_start_rows(ends, 0, len(rows) + 1, OFFSET)


def test_goal_is_exactly_25_recorded_steps_ahead(dataset, bundle_path):
    bundle = load_bundle(bundle_path)
    episodes = build_episodes(bundle, seed=0, n=20, goal_offset=OFFSET)
    recorded = np.load(dataset / "val" / "sim_state.npy")
    ends = np.load(dataset / "val" / "episode_ends.npy")
    dev = {}
    for k in (24, 25, 26):
        dev[k] = []
        for e in episodes:
            row = min(e.start_row + k, len(recorded) - 1)
            dev[k].append(np.abs(e.goal_sim[:5] - recorded[row, :5]).max())
    for e in episodes:
        assert e.goal_row == e.start_row + OFFSET
        assert episode_and_step(ends, np.array([e.goal_row]))[0][0] == e.episode
        np.testing.assert_array_equal(e.start_sim, recorded[e.start_row])
    # The replay agrees with the recording at +25 (to solver tolerance), not at +24 or +26.
    assert np.median(dev[25]) < 1e-6
    assert np.median(dev[24]) > 0.1 and np.median(dev[26]) > 0.1
    assert max(e.goal_deviation for e in episodes) == pytest.approx(max(dev[25]))


def test_window_bundle_reproduces_the_whole_split(dataset, tmp_path, bundle_path):
    windows = tmp_path / "w.npz"
    meta = export_bundle(dataset, windows, window_seeds=(0, 1), window_episodes=10, whole_max_bytes=0)
    assert meta["mode"] == "windows"
    small, whole = load_bundle(windows), load_bundle(bundle_path)
    assert len(small.rows) < len(whole.rows)
    for a, b in zip(build_episodes(small, 1, 10, OFFSET), build_episodes(whole, 1, 10, OFFSET)):
        np.testing.assert_array_equal(a.goal_sim, b.goal_sim)
    with pytest.raises(ValueError, match="lacks rows"):
        build_episodes(small, 7, 10, OFFSET)


def test_bad_bundles_are_refused(tmp_path, bundle_path):
    with pytest.raises(FileNotFoundError):
        load_bundle(tmp_path / "missing.npz")
    partial = tmp_path / "partial.npz"
    partial.write_bytes(bundle_path.read_bytes()[:1000])
    with pytest.raises(ValueError, match="cannot read"):
        load_bundle(partial)
    with pytest.raises(FileNotFoundError, match="meta.json"):
        export_bundle(tmp_path, tmp_path / "x.npz")
    with pytest.raises(ValueError, match="window_episodes >= 1"):
        export_bundle(tmp_path, tmp_path / "x.npz", window_episodes=0)
    assert not (tmp_path / "x.npz").exists()


def test_goal_replay_executes_recorded_targets_outside_the_action_space_as_recorded():
    # The shipped bundle's expert drove the agent out through the walls: 6% of its 25-step windows
    # hold absolute targets outside Box(0, 512), which env.step would clip. The goal replay executes
    # them as recorded (the collector did), so the goals stay the recorded trajectory's.
    from envs import PushTEnv
    from envs.physics import PushTWorld
    from wag_plan.evaluation.episodes import replay_goal

    bundle = load_bundle(Path(__file__).parents[1] / "checkpoints" / "pusht" / "episodes.npz")
    rows = valid_start_rows(bundle.episode_ends, OFFSET)
    outside = ((bundle.action_abs < 0) | (bundle.action_abs > 512)).any(axis=1)
    crossing = [r for r in rows if outside[r:r + OFFSET].any()][:40]
    assert len(crossing) == 40
    env = PushTEnv(obs_type="state", action_mode="absolute")
    moved_by_clipping = 0.0
    for r in crossing:
        start, actions, _ = bundle.window(np.array([r]), OFFSET)
        goal = replay_goal(env, start[0], actions[0])
        world = PushTWorld()  # the targets as recorded, straight into the physics
        world.set_sim_state(start[0])
        for a in actions[0]:
            world.step_to_target(float(a[0]), float(a[1]))
        np.testing.assert_array_equal(goal, world.get_sim_state())
        env.reset(options={"sim_state": start[0]})
        clipped = [env.step(a.astype(np.float64))[4]["action_clipped"] for a in actions[0]]
        assert any(clipped)
        moved_by_clipping = max(moved_by_clipping, float(np.abs(env.get_state()[:4] - goal[:4]).max()))
    assert moved_by_clipping > 5.0  # px: clipping would have moved these goals
