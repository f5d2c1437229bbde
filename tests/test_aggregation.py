"""Training the world model on what the planner executes: `evaluate --record`, the recorded
dataset, and `train --extra-data / --extra-repeat / --init-from`."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from envs import PushTEnv
from envs.geometry import goal_errors
from test_train_data import FAKE_HASH, make_fake_dataset
from wag_plan.cli import main
from wag_plan.data.format import open_split
from wag_plan.data.record import ExecutedEpisode, record_dataset
from wag_plan.data.windows import window_starts
from helpers_scripted_push import ScriptedPushConfig, write_scripted_dataset
from helpers_eval import write_tiny_checkpoint
from wag_plan.model import WagConfig
from wag_plan.model.normalization import NormStats
from wag_plan.training.config import TrainConfig
from wag_plan.training.data import MixedWindows, SplitWindows, open_slot_cache
from wag_plan.training.loop import TrainOptions, train

pytestmark = pytest.mark.usefixtures("one_torch_thread")
FAST = ["--episodes", "6", "--samples", "8", "--elites", "2", "--iterations", "2", "--device", "cpu",
        "--threads", "1", "--no-progress"]


def _random_episode(seed: int, steps: int) -> ExecutedEpisode:
    env = PushTEnv(obs_type="state")
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    goal = np.array([256.0, 256.0, 300.0, 300.0, 0.5, 0.0, 0.0], np.float32)
    return ExecutedEpisode(env.get_state(), rng.uniform(-0.3, 0.3, (steps, 2)).astype(np.float32), goal)


def test_recorded_rows_are_the_replayed_episode(tmp_path: Path) -> None:
    episodes = [_random_episode(seed, 36 + seed) for seed in range(10)]
    meta = record_dataset(episodes, tmp_path / "rec", render_size=64, source={"planner": "test"})
    assert meta["splits"] == {"train": {"episodes": 9, "steps": sum(37 + s for s in range(1, 10))},
                              "val": {"episodes": 1, "steps": 37}}
    assert meta["policy"]["kind"] == "executed plans" and meta["policy"]["planner"] == "test"
    val = open_split(tmp_path / "rec", "val")  # episode 0 (the first of every ten goes to val)
    env = PushTEnv(obs_type="state", render_size=64)
    env.reset(options={"sim_state": episodes[0].start_sim})
    for t, action in enumerate(episodes[0].actions_rel):
        assert np.array_equal(val.sim_state[t], env.get_state())
        assert np.array_equal(val.pixels[t], env.render_state(env.get_state()))
        assert np.array_equal(val.action_rel[t], action)
        # The absolute PD target is where the relative action aims.
        np.testing.assert_allclose(val.action_abs[t], val.sim_state[t, :2] + 100.0 * action, atol=1e-3)
        obs, *_ = env.step(action.astype(np.float64))
    assert np.array_equal(val.state[36], obs) and np.array_equal(val.action_rel[36], [0.0, 0.0])
    # T actions give T + 1 rows, and every window of 8 frames at frameskip 5 fits: 37 rows, 2 windows.
    assert len(window_starts(val.episode_ends, 8, 5)) == 2


def test_recorded_actions_outside_the_space_are_the_clipped_ones_the_env_executes() -> None:
    from wag_plan.data.record import replay_rows

    episode = _random_episode(3, 12)
    wild = episode.actions_rel.copy()
    wild[::3] *= 10.0  # a recording from before the env clipped: |a| up to 3
    assert (np.abs(wild) > 1).any()
    rows = replay_rows(ExecutedEpisode(episode.start_sim, wild, episode.goal_state), render_size=16)
    executed = np.clip(wild, -1.0, 1.0)
    np.testing.assert_array_equal(rows["action_rel"][:-1], executed)
    np.testing.assert_allclose(rows["action_abs"][:-1], rows["sim_state"][:-1, :2] + 100.0 * executed, atol=1e-3)
    env = PushTEnv(obs_type="state")
    env.reset(options={"sim_state": episode.start_sim})
    for action in executed:
        env.step(action.astype(np.float64))
    np.testing.assert_array_equal(rows["sim_state"][-1], env.get_state())


def test_record_refuses_too_few_episodes_and_an_existing_dataset(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="val split empty|train split empty"):
        record_dataset([_random_episode(0, 10)], tmp_path / "one", 64, {})
    record_dataset([_random_episode(s, 5) for s in range(11)], tmp_path / "rec", 64, {})
    with pytest.raises(ValueError, match="already holds a dataset"):
        record_dataset([_random_episode(s, 5) for s in range(11)], tmp_path / "rec", 64, {})


@pytest.fixture(scope="module")
def two_datasets(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("mix")
    return make_fake_dataset(root / "main"), make_fake_dataset(root / "extra", train_episodes=2, seed=1)


def _windows(data: Path, stats_from: Path, split: str = "train") -> SplitWindows:
    slots = open_slot_cache(data, FAKE_HASH, 4, 128)
    main_slots = open_slot_cache(stats_from, FAKE_HASH, 4, 128)
    stats = NormStats.from_dataset_meta(json.loads((stats_from / "meta.json").read_text()), 5) \
        .with_slot_statistics(main_slots["train"])
    return SplitWindows(data, split, slots[split], 8, 5, stats)


def test_mixed_windows_repeat_the_extra_set_and_keep_the_batch_order(two_datasets: tuple[Path, Path]) -> None:
    main_dir, extra_dir = two_datasets
    main, extra = _windows(main_dir, main_dir), _windows(extra_dir, main_dir)
    mix = MixedWindows([(main, 1), (extra, 3)])
    assert len(mix) == len(main) + 3 * len(extra)
    ids = np.array([len(main) + 2 * len(extra) + 1, 0, len(main) + 1, 5])  # extra, main, extra, main
    batch = mix.batch(ids)
    expected = [extra.batch(np.array([1])), main.batch(np.array([0])), extra.batch(np.array([1])),
                main.batch(np.array([5]))]
    for name in ("slots", "proprio", "actions"):
        assert torch.equal(getattr(batch, name), torch.cat([getattr(e, name) for e in expected]))
    with pytest.raises(ValueError, match="repeated >= 1"):
        MixedWindows([(main, 1), (extra, 0)])


def _options(main_dir: Path, out: Path, **kw: object) -> TrainOptions:
    return TrainOptions(data_dir=main_dir, out_dir=out, model=WagConfig(mlp_width=32, pred_len=5),
                        train=TrainConfig(**{"epochs": 1, "batch_size": 32, **kw.pop("train", {})}), device="cpu",
                        progress=False, **kw)


def test_extra_data_joins_the_epoch_and_is_reported_apart(two_datasets: tuple[Path, Path], tmp_path: Path) -> None:
    main_dir, extra_dir = two_datasets
    plain = train(_options(main_dir, tmp_path / "plain"))
    mixed = train(_options(main_dir, tmp_path / "mixed", extra_data=(extra_dir,), extra_repeat=2))
    log = json.loads((tmp_path / "mixed" / "log.json").read_text())
    n_main, n_extra = len(_windows(main_dir, main_dir)), len(_windows(extra_dir, main_dir))
    assert log["data"]["train_windows"] == n_main and log["data"]["extra_windows"] == 2 * n_extra
    assert mixed.history[0]["batches"] == (n_main + 2 * n_extra) // 32 > plain.history[0]["batches"]
    assert "val_extra_rollout" in mixed.history[0] and "val_extra_rollout" not in plain.history[0]
    assert (tmp_path / "mixed" / "log.csv").read_text().splitlines()[0].endswith(",best,val_extra_rollout")
    assert (tmp_path / "plain" / "log.csv").read_text().splitlines()[0].endswith(",best")
    # Resuming with other extra data is refused: the epochs so far saw these windows.
    with pytest.raises(ValueError, match="extra_repeat"):
        train(_options(main_dir, tmp_path / "mixed", extra_data=(extra_dir,), extra_repeat=1, resume=True))
    with pytest.raises(FileNotFoundError, match="meta.json not found"):
        train(_options(main_dir, tmp_path / "bad", extra_data=(tmp_path / "plain",)))  # a run, not a dataset
    other_encoder = make_fake_dataset(tmp_path / "other", train_episodes=2, encoder_hash="f" * 16)
    with pytest.raises(ValueError, match="no slot cache"):
        train(_options(main_dir, tmp_path / "bad", extra_data=(other_encoder,)))


def test_several_extra_datasets_join_the_epoch_once_each(two_datasets: tuple[Path, Path], tmp_path: Path) -> None:
    main_dir, extra_dir = two_datasets
    second = make_fake_dataset(tmp_path / "second", train_episodes=3, seed=2)
    train(_options(main_dir, tmp_path / "two", extra_data=(extra_dir, second), extra_repeat=2))
    log = json.loads((tmp_path / "two" / "log.json").read_text())
    n_extra, n_second = len(_windows(extra_dir, main_dir)), len(_windows(second, main_dir))
    assert log["data"]["extra_windows"] == 2 * (n_extra + n_second)
    assert log["data"]["extra_data"] == [str(extra_dir), str(second)]
    assert np.isfinite(log["epochs"][0]["val_extra_rollout"])
    with pytest.raises(ValueError, match="names a directory twice"):
        train(_options(main_dir, tmp_path / "dup", extra_data=(extra_dir, second, extra_dir)))
    # A resume must name the same datasets in the same order.
    with pytest.raises(ValueError, match="extra_data"):
        train(_options(main_dir, tmp_path / "two", extra_data=(second, extra_dir), extra_repeat=2, resume=True))


def test_extra_repeat_weighs_each_extra_dataset_by_its_own_count(two_datasets: tuple[Path, Path],
                                                                   tmp_path: Path) -> None:
    main_dir, extra_dir = two_datasets
    second = make_fake_dataset(tmp_path / "second", train_episodes=3, seed=2)
    train(_options(main_dir, tmp_path / "each", extra_data=(extra_dir, second), extra_repeat=(1, 3)))
    log = json.loads((tmp_path / "each" / "log.json").read_text())
    n_extra, n_second = len(_windows(extra_dir, main_dir)), len(_windows(second, main_dir))
    assert log["data"]["extra_windows"] == n_extra + 3 * n_second
    assert log["data"]["extra_repeat"] == [1, 3]
    with pytest.raises(ValueError, match="one count for all --extra-data directories or one each"):
        train(_options(main_dir, tmp_path / "bad", extra_data=(extra_dir, second), extra_repeat=(1, 2, 3)))
    with pytest.raises(ValueError, match="must be >= 1"):
        train(_options(main_dir, tmp_path / "bad", extra_data=(extra_dir, second), extra_repeat=(1, 0)))


def test_a_recorded_set_too_short_for_a_window_is_skipped_but_not_all_of_them(two_datasets: tuple[Path, Path],
                                                                              tmp_path: Path) -> None:
    main_dir, extra_dir = two_datasets
    short = make_fake_dataset(tmp_path / "short", train_episodes=2, length=20, seed=4)  # a window spans 36 rows
    train(_options(main_dir, tmp_path / "mixed", extra_data=(extra_dir, short)))
    log = json.loads((tmp_path / "mixed" / "log.json").read_text())
    assert log["data"]["extra_windows"] == len(_windows(extra_dir, main_dir))
    with pytest.raises(ValueError, match="hold no window of 8 frames"):
        train(_options(main_dir, tmp_path / "none", extra_data=(short,)))


def test_a_run_saved_when_extra_data_was_one_directory_still_resumes(two_datasets: tuple[Path, Path],
                                                                      tmp_path: Path) -> None:
    main_dir, extra_dir = two_datasets
    options = _options(main_dir, tmp_path / "old", extra_data=(extra_dir,), train={"epochs": 2})
    train(replace(options, max_minutes=1e-9))  # stops after its first epoch
    last = tmp_path / "old" / "last.pt"
    checkpoint = torch.load(last, weights_only=True)
    checkpoint["training"]["sources"]["extra_data"] = str(extra_dir)  # how such runs recorded it
    torch.save(checkpoint, last)
    assert len(train(replace(options, resume=True)).history) == 2
    with pytest.raises(ValueError, match="extra_data"):
        train(replace(options, extra_data=(make_fake_dataset(tmp_path / "elsewhere", train_episodes=2, seed=3),),
                      resume=True))


def test_init_from_accepts_statistics_within_float_rounding_only(two_datasets: tuple[Path, Path],
                                                                 tmp_path: Path) -> None:
    """The same data encoded on another CPU gives slot statistics a few 1e-7 apart: fine-tuning
    across them is allowed; weights of really other statistics are refused."""
    main_dir, _ = two_datasets
    train(_options(main_dir, tmp_path / "first"))
    checkpoint = torch.load(tmp_path / "first" / "best.pt", weights_only=True)
    for name, shift in (("rounded", 1e-7), ("other", 1e-3)):
        moved = dict(checkpoint, norm_stats=dict(checkpoint["norm_stats"]))
        moved["norm_stats"]["slot_mean"] = [v + shift for v in moved["norm_stats"]["slot_mean"]]
        torch.save(moved, tmp_path / f"{name}.pt")
    train(_options(main_dir, tmp_path / "tuned", init_from=tmp_path / "rounded.pt"))
    with pytest.raises(ValueError, match="other normalisation statistics"):
        train(_options(main_dir, tmp_path / "refused", init_from=tmp_path / "other.pt"))


def test_norm_stats_match_exactly_or_within_a_relative_tolerance() -> None:
    stats = NormStats((0.0,) * 10, (1.0,) * 10, (0.0,) * 4, (2.0,) * 4, slot_mean=(3.0, -1.0, 0.001), slot_std=0.5)
    near = replace(stats, slot_mean=(3.0 + 2e-7, -1.0, 0.001 + 2e-7))
    assert stats.matches(stats) and not stats.matches(near)
    assert stats.matches(near, rtol=1e-5) and not stats.matches(replace(stats, slot_std=0.51), rtol=1e-5)
    assert not stats.matches(replace(stats, slot_mean=(3.0, -1.0)), rtol=1.0)  # another slot layout
    assert near.matches(stats, rtol=1e-5)  # symmetric
    assert not stats.matches(replace(stats, slot_std=float("nan")), rtol=1.0)


def test_init_from_starts_from_the_given_weights_and_refuses_another_model(two_datasets: tuple[Path, Path],
                                                                           tmp_path: Path) -> None:
    main_dir, _ = two_datasets
    train(_options(main_dir, tmp_path / "first", train={"seed": 3}))
    start = torch.load(tmp_path / "first" / "last.pt", weights_only=True)["state_dict"]
    # At a negligible rate, an epoch from --init-from stays where it started; from scratch it does not.
    frozen = {"lr_predictor": 1e-12, "lr_proprio": 1e-12, "lr_action": 1e-12}
    train(_options(main_dir, tmp_path / "tuned", init_from=tmp_path / "first" / "best.pt", train=frozen))
    train(_options(main_dir, tmp_path / "fresh", train=frozen))
    tuned = torch.load(tmp_path / "tuned" / "last.pt", weights_only=True)["state_dict"]
    fresh = torch.load(tmp_path / "fresh" / "last.pt", weights_only=True)["state_dict"]
    assert all(torch.allclose(start[k], tuned[k], atol=1e-8) for k in start)
    assert not all(torch.allclose(start[k], fresh[k], atol=1e-3) for k in start)
    other = TrainOptions(data_dir=main_dir, out_dir=tmp_path / "other", model=WagConfig(mlp_width=64, pred_len=5),
                         train=TrainConfig(epochs=1, batch_size=32), device="cpu", progress=False,
                         init_from=tmp_path / "first" / "best.pt")
    with pytest.raises(ValueError, match="mlp_width"):
        train(other)
    # The graph holds no weights: the same weights start a run on a denser graph, exactly.
    denser = TrainOptions(data_dir=main_dir, out_dir=tmp_path / "denser", model=WagConfig(mlp_width=32, pred_len=5, k_neighbours=5),
                          train=TrainConfig(epochs=1, batch_size=32, **frozen), device="cpu", progress=False,
                          init_from=tmp_path / "first" / "best.pt")
    train(denser)
    regraphed = torch.load(tmp_path / "denser" / "last.pt", weights_only=True)
    assert regraphed["config"]["k_neighbours"] == 5
    assert all(torch.allclose(start[k], regraphed["state_dict"][k], atol=1e-8) for k in start)


def test_evaluate_record_then_fine_tune_on_it(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """The whole loop on a tiny checkpoint: plan, record, encode, fine-tune the predictor."""
    data = write_scripted_dataset(tmp_path / "data", ScriptedPushConfig(n_train_episodes=2, n_val_episodes=2,
                                                                       episode_length=60))
    ckpt = write_tiny_checkpoint(tmp_path / "ckpt", data, models=("wag",))
    rec, out = tmp_path / "rec", tmp_path / "res"
    assert main(["evaluate", "--seeds", "0", "1", "--checkpoint", str(ckpt), "--out", str(out), "--record", str(rec),
                 *FAST]) == 0
    assert "recorded 12 executed episodes" in capsys.readouterr().out
    results = json.loads((out / "results.json").read_text())
    meta = json.loads((rec / "meta.json").read_text())
    assert meta["policy"]["seeds"] == [0, 1] and meta["splits"]["val"]["episodes"] == 2
    # Replayed from their starts, the recorded episodes end where the evaluation's did.
    rows = {name: open_split(rec, name) for name in ("train", "val")}
    order = [("val" if i % 10 == 0 else "train") for i in range(12)]
    seen = {"train": 0, "val": 0}
    for record, split in zip(results["records"], order):
        arrays = rows[split]
        end = int(arrays.episode_ends[seen[split]])
        seen[split] += 1
        final = arrays.state[end - 1]
        assert end - (int(arrays.episode_ends[seen[split] - 2]) if seen[split] > 1 else 0) == record["steps"] + 1
        np.testing.assert_allclose(final[:5], record["final_state"], atol=1e-3)
        pos_error, _ = goal_errors(final, np.asarray(record["goal_state"]))
        assert pos_error == pytest.approx(record["final_pos_error_px"], abs=1e-3)
    # Recording again into the same directory is refused; so is resuming seeds run without --record.
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(ckpt), "--out", str(out), "--record", str(rec),
                 *FAST]) == 2
    assert "already holds a dataset" in capsys.readouterr().err
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(ckpt), "--out", str(out), "--record",
                 str(tmp_path / "rec2"), *FAST]) == 2
    assert "run without --record" in capsys.readouterr().err
    # Past success, every recorded episode holds the whole budget; without --record the flag is refused.
    past, past_out = tmp_path / "rec_past", tmp_path / "res_past"
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(ckpt), "--out", str(past_out), "--record", str(past),
                 "--record-past-success", *FAST]) == 0
    past_results = json.loads((past_out / "results.json").read_text())
    assert past_results["runs_past_success"] is True
    assert all(r["steps"] == past_results["protocol"]["budget_steps"] for r in past_results["records"])
    seed_0 = [r["success_step"] for r in results["records"] if r["seed"] == 0]
    assert [r["success_step"] for r in past_results["records"]] == seed_0
    past_meta = json.loads((past / "meta.json").read_text())
    assert sum(past_meta["splits"][k]["steps"] for k in ("train", "val")) == 6 * (50 + 1)
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(ckpt), "--record-past-success", *FAST]) == 2
    assert "give --record DIR" in capsys.readouterr().err

    assert main(["encode", "--data", str(data), "--checkpoint", str(ckpt / "encoder.pt"), "--device", "cpu"]) == 0
    assert main(["encode", "--data", str(rec), "--checkpoint", str(ckpt / "encoder.pt"), "--device", "cpu"]) == 0
    common = ["--data", str(data), "--epochs", "1", "--batch-size", "8", "--mlp-width", "32", "--device", "cpu",
              "--no-progress"]
    assert main(["train", *common, "--out", str(tmp_path / "base")]) == 0
    assert main(["train", *common, "--out", str(tmp_path / "tuned"), "--init-from", str(tmp_path / "base" / "best.pt"),
                 "--extra-data", str(rec), "--extra-repeat", "2"]) == 0
    log = json.loads((tmp_path / "tuned" / "log.json").read_text())
    assert log["data"]["init_from"] == str(tmp_path / "base" / "best.pt") and log["data"]["extra_windows"] > 0
    assert np.isfinite(log["epochs"][0]["val_extra_rollout"])


def test_config_from_takes_a_checkpoints_model_config_and_flags_override_it(two_datasets: tuple[Path, Path],
                                                                            tmp_path: Path) -> None:
    import argparse

    from wag_plan.training.command import model_config_from_args, register

    main_dir, _ = two_datasets
    train(replace(_options(main_dir, tmp_path / "base"), model=WagConfig(mlp_width=32, pred_len=5, k_neighbours=3)))
    saved = tmp_path / "base" / "best.pt"
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())

    def config(*flags: str) -> object:
        return model_config_from_args(parser.parse_args(["train", "--data", str(main_dir), *flags]))

    assert config("--config-from", str(saved)) == WagConfig(mlp_width=32, pred_len=5, k_neighbours=3)
    assert config("--config-from", str(saved), "--k", "2", "--no-tgnn") == \
        WagConfig(mlp_width=32, pred_len=5, k_neighbours=2, tgnn=False)
    assert config() == WagConfig()  # without it, the defaults as before
    with pytest.raises(ValueError, match="not --predictor cjepa"):
        config("--config-from", str(saved), "--predictor", "cjepa")
    with pytest.raises(FileNotFoundError):
        config("--config-from", str(tmp_path / "missing.pt"))


def test_extra_data_of_another_render_size_or_format_is_refused(two_datasets: tuple[Path, Path],
                                                                 tmp_path: Path) -> None:
    main_dir, _ = two_datasets
    for key, value in (("render_size", 96), ("format_version", 2)):
        other = make_fake_dataset(tmp_path / f"other_{key}", train_episodes=2, seed=2)
        meta = json.loads((other / "meta.json").read_text())
        (other / "meta.json").write_text(json.dumps({**meta, key: value}))
        with pytest.raises(ValueError, match=f"has {key} {value}, --data .* a training mix needs one {key}"):
            train(_options(main_dir, tmp_path / f"refused_{key}", extra_data=(other,)))
        assert not (tmp_path / f"refused_{key}" / "last.pt").exists()
