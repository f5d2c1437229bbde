"""`wag-plan derive`: planner-style and noisy-replay episodes from a dataset's states, and
datasets whose pixels are rendered on read."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from wag_plan.data.collect import CollectConfig, collect
from wag_plan.data.derive import DeriveConfig, derive, derive_episode, derive_origin, restored_env
from wag_plan.data.format import PushTDataset
from wag_plan.data.rendered import RenderedPixels
from wag_plan.encoders.frames import FrameSplit


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    out = tmp_path_factory.mktemp("source") / "data"
    collect(CollectConfig(episodes=4, val_episodes=2, episode_steps=60, chunk_episodes=2), out, progress=False)
    return out


def _cfg(source, kind: str, **kw) -> DeriveConfig:
    base = dict(source=str(source), kind=kind, episodes=6, val_episodes=2, episode_steps=40, chunk_episodes=2)
    return DeriveConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def derived(source, tmp_path_factory):
    outs = {}
    for kind in ("planner", "replay"):
        outs[kind] = tmp_path_factory.mktemp(kind) / "data"
        derive(_cfg(source, kind), outs[kind], progress=False)
    return outs


def test_rendered_pixels_equal_the_stored_frames(source):
    split = PushTDataset(source)["train"]
    rendered = RenderedPixels(split.sim_state, 64)
    assert rendered.shape == split.pixels.shape and rendered.dtype == split.pixels.dtype
    assert np.array_equal(rendered[np.arange(0, len(split.pixels), 7)], split.pixels[::7])
    assert np.array_equal(rendered[5], split.pixels[5]) and np.array_equal(rendered[3:9], split.pixels[3:9])


def test_a_derived_dataset_reads_like_a_collected_one(derived):
    ds = PushTDataset(derived["planner"])
    assert ds.meta["pixels"] == "rendered" and not (derived["planner"] / "train" / "pixels.npy").exists()
    split = ds["train"]
    assert isinstance(split.pixels, RenderedPixels) and split.pixels.shape == (6 * 40, 64, 64, 3)
    frames = FrameSplit(derived["planner"], "train")
    pixels, state, masks = frames.batch(np.array([0, 17, 39]))
    assert pixels.shape == (3, 64, 64, 3) and masks.shape == (3, 64, 64) and pixels.any()
    assert np.array_equal(pixels[1], RenderedPixels(split.sim_state, 64)[17])


def test_a_rendered_dataset_with_a_pixels_file_is_refused(derived, tmp_path):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(derived["planner"], broken)
    np.save(broken / "train" / "pixels.npy", np.zeros((240, 64, 64, 3), np.uint8))
    with pytest.raises(ValueError, match="rendered from sim_state"):
        PushTDataset(broken)["train"]


@pytest.mark.parametrize("kind", ["planner", "replay"])
def test_derived_episodes_obey_the_simulator(source, derived, kind):
    """Re-simulating each episode from its source state with its recorded targets gives its rows bit for bit,
    and every train episode starts from a train-split state (never a held-out one)."""
    cfg = _cfg(source, kind)
    src, out = PushTDataset(source), PushTDataset(derived[kind])
    for split_name, n in (("train", 6), ("val", 2)):
        rows = out[split_name]
        for i in range(n):
            episode, offset, _ = derive_origin(cfg, split_name, i)
            ep = rows.episode(i)
            begin = src[split_name].episode_bounds(episode)[0] + offset
            env, _ = restored_env(ep["sim_state"][0], 64)
            assert np.array_equal(ep["sim_state"][0], src[split_name].sim_state[begin])
            for t in range(len(ep["sim_state"]) - 1):
                env.step_target(ep["action_abs"][t].astype(np.float64))
                assert np.array_equal(env.get_state(), ep["sim_state"][t + 1]), (kind, split_name, i, t)
    val_states = {tuple(r) for r in np.asarray(src["val"].sim_state)}
    assert not any(tuple(r) in val_states for r in np.asarray(out["train"].sim_state))


def test_planner_episodes_start_with_the_source_then_take_cem_style_blocks(source, derived):
    cfg = _cfg(source, "planner")
    src, out = PushTDataset(source)["train"], PushTDataset(derived["planner"])["train"]
    sigma = np.asarray(PushTDataset(source).stats["action_rel_std"])
    for i in range(6):
        episode, offset, _ = derive_origin(cfg, "train", i)
        begin = src.episode_bounds(episode)[0] + offset
        ep = out.episode(i)
        # The prefix takes the source's recorded targets, from the source's state.
        assert np.array_equal(ep["action_abs"][:cfg.prefix_steps], src.action_abs[begin:begin + cfg.prefix_steps])
        assert np.array_equal(ep["sim_state"][0], src.sim_state[begin])
        drift = np.abs(ep["sim_state"][:cfg.prefix_steps + 1, :2] - src.sim_state[begin:begin + cfg.prefix_steps + 1, :2])
        assert drift.max() < 1e-6  # the kinematic agent follows its targets exactly
    free = np.concatenate([derive_episode(cfg, "train", i)["action_rel"][cfg.prefix_steps:] for i in range(80)])
    # Each step is marginally N(mu, sigma^2), as CEM's first iteration samples (to sampling error).
    assert np.all(np.abs(free.std(0) / sigma - 1) < 0.2), free.std(0) / sigma


def test_replay_episodes_are_the_source_actions_plus_noise(source, derived):
    cfg = _cfg(source, "replay")
    src, out = PushTDataset(source)["train"], PushTDataset(derived["replay"])["train"]
    sigma = np.asarray(PushTDataset(source).stats["action_rel_std"])
    for i in range(6):
        episode, offset, rng = derive_origin(cfg, "train", i)
        level = float(rng.choice(cfg.noise_levels))
        begin = src.episode_bounds(episode)[0] + offset
        noise = np.asarray(out.episode(i)["action_rel"]) - np.asarray(src.action_rel[begin:begin + cfg.episode_steps])
        # float32 targets round the relative action by ~1e-5; the noise std is level x sigma.
        assert np.all(np.abs(noise.std(0) / (level * sigma) - 1) < 0.45), (level, noise.std(0) / sigma)


def test_derive_is_deterministic_across_workers_and_resumes(source, derived, tmp_path):
    cfg = _cfg(source, "planner")
    out = tmp_path / "two_workers"
    derive(cfg, out, workers=2, progress=False)
    stopped = tmp_path / "resumed"
    assert derive(cfg, stopped, progress=False, max_chunks=2) is None
    with pytest.raises(ValueError, match="--resume"):
        derive(cfg, stopped, progress=False)
    derive(cfg, stopped, resume=True, progress=False)
    for other in (out, stopped):
        for split in ("train", "val"):
            for name in ("sim_state", "action_rel", "action_abs", "state", "proprio", "contacts", "episode_ends"):
                a = np.load(derived["planner"] / split / f"{name}.npy")
                assert np.array_equal(a, np.load(other / split / f"{name}.npy")), (other, split, name)


def test_derive_refuses_a_changed_source_on_resume_and_its_own_source(source, tmp_path):
    import shutil

    copy = tmp_path / "source"
    shutil.copytree(source, copy)
    cfg = _cfg(copy, "planner")
    out = tmp_path / "out"
    derive(cfg, out, progress=False, max_chunks=1)
    meta = json.loads((copy / "meta.json").read_text())
    meta["seed"] = 99
    (copy / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="other settings"):
        derive(cfg, out, resume=True, progress=False)
    with pytest.raises(ValueError, match="source dataset itself"):
        derive(cfg, copy, progress=False)
    with pytest.raises(ValueError, match="kind"):
        DeriveConfig(source=str(copy), kind="expert")


def test_derived_episodes_encode_with_the_state_encoder(derived):
    from wag_plan.encoders.slot_cache import encode_dataset, load_slot_cache
    from wag_plan.encoders.state_encoder import StateEncoder

    encoder = StateEncoder()
    folder = encode_dataset(derived["replay"], encoder, progress=False)
    slots = load_slot_cache(derived["replay"], encoder.encoder_hash())
    assert folder.is_dir() and slots["train"].shape == (240, encoder.n_slots, encoder.slot_dim)
    # Metric state slots hold the poses exactly: the cache is of the derived states, row for row.
    poses = encoder.poses_from_slots(torch.as_tensor(np.asarray(slots["train"], np.float32)))
    state = np.asarray(PushTDataset(derived["replay"])["train"].state)
    assert np.abs(poses[:, :4].numpy() - state[:, :4]).max() < 0.5
