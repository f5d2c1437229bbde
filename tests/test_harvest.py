"""`wag-plan plan-elites` and `wag-plan derive --kind elites`: the planner's elites, planned from a
dataset's train states with a tiny MLP checkpoint, executed in the simulator from the same rows."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from helpers_eval import write_tiny_checkpoint
from wag_plan.cli import main
from wag_plan.data.collect import CollectConfig, collect
from wag_plan.data.derive import DeriveConfig, derive, elites_config, restored_env
from wag_plan.data.format import PushTDataset
from wag_plan.data.plans import PlanSet, SplitPlans
from wag_plan.harvest.elites import EliteRecorder, harvest_rows

BUDGET = ["--samples", "8", "--elites", "2", "--iterations", "2", "--device", "cpu", "--threads", "1",
          "--no-progress"]


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    out = tmp_path_factory.mktemp("source") / "data"
    collect(CollectConfig(episodes=3, val_episodes=2, episode_steps=60, chunk_episodes=2), out, progress=False)
    return out


@pytest.fixture(scope="module")
def plans(source, tmp_path_factory):
    root = tmp_path_factory.mktemp("elites")
    checkpoint = write_tiny_checkpoint(root / "ckpt", source, models=("mlp",))
    path = root / "plans.npz"
    assert main(["plan-elites", "--checkpoint", str(checkpoint), "--model", "mlp", "--data", str(source),
                 "--out", str(path), "--calls", "3", "--val-calls", "1", "--elites-per-iteration", "2",
                 "--batch", "2", *BUDGET]) == 0
    return path


def test_the_recorder_keeps_the_cheapest_candidates_of_every_call():
    recorder = EliteRecorder(k=2)
    cost = recorder.wrap(lambda actions: actions.sum(dim=(2, 3)))  # (P, N, H, A) -> (P, N)
    population = torch.arange(2 * 5 * 3 * 1, dtype=torch.float32).reshape(2, 5, 3, 1).flip(1)
    values = cost(population)
    assert torch.equal(values, population.sum(dim=(2, 3)))  # the planner sees the costs unchanged
    cost(population + 100)
    kept = recorder.take()  # (P, calls * k, H, A)
    assert kept.shape == (2, 4, 3, 1)
    for p in range(2):  # the two cheapest of each call, cheapest first
        assert torch.equal(kept[p, :2], population[p, [4, 3]]) and torch.equal(kept[p, 2:], population[p, [4, 3]] + 100)
    assert recorder.kept == []


def test_harvest_rows_leave_room_for_history_and_goal_and_are_seeded(source):
    split = PushTDataset(source)["train"]
    rows = harvest_rows(split, 20, 0, "train", before=15, after=25)
    episode = np.searchsorted(split.episode_ends, rows, side="right")
    begins = np.concatenate([[0], split.episode_ends[:-1]])[episode]
    assert np.all(rows - begins >= 15) and np.all(rows + 25 < split.episode_ends[episode])
    assert len(set(rows.tolist())) == 20 and np.array_equal(rows, harvest_rows(split, 20, 0, "train", 15, 25))
    assert not np.array_equal(rows, harvest_rows(split, 20, 1, "train", 15, 25))
    with pytest.raises(ValueError, match="fewer than the 1000 planning calls"):
        harvest_rows(split, 1000, 0, "train", 15, 25)


def test_plan_elites_keeps_every_iterations_elites_inside_the_action_space(source, plans):
    plan_set = PlanSet.load(plans)
    # 3 calls x (2 iterations x 2 kept + the returned plan, which CEM scores last); 1 val call
    assert len(plan_set.splits["train"]) == 15 and len(plan_set.splits["val"]) == 5 and plan_set.steps == 25
    train = plan_set.splits["train"]
    assert np.all(np.abs(train.actions) <= 1.0) and np.isfinite(train.actions).all()
    assert plan_set.meta["model"] == "mlp" and plan_set.meta["config"]["calls"] == 3
    assert len(np.unique(train.row + 1000 * train.episode)) == 3  # 5 plans per planning call


def test_elites_episodes_are_the_source_prefix_then_the_plan_executed(source, plans, tmp_path):
    out = tmp_path / "elites"
    assert main(["derive", "--kind", "elites", "--plans", str(plans), "--source", str(source), "--out", str(out),
                 "--workers", "1", "--no-progress"]) == 0
    plan_set, src, derived = PlanSet.load(plans), PushTDataset(source), PushTDataset(out)
    assert derived.meta["pixels"] == "rendered"
    for split_name in ("train", "val"):
        split_plans, rows = plan_set.splits[split_name], derived[split_name]
        assert len(rows.episode_ends) == len(split_plans)
        for i in range(len(split_plans)):
            ep = rows.episode(i)
            begin = src[split_name].episode_bounds(int(split_plans.episode[i]))[0] + int(split_plans.row[i]) - 15
            assert len(ep["sim_state"]) == 41  # the prefix, the plan, the row of the plan's last frame
            assert np.array_equal(ep["sim_state"][0], src[split_name].sim_state[begin])  # a state of the same split
            assert np.array_equal(ep["action_abs"][:15], src[split_name].action_abs[begin:begin + 15])
            np.testing.assert_allclose(ep["action_rel"][15:40], split_plans.actions[i], atol=1e-5)
            np.testing.assert_allclose(ep["action_rel"][40], 0.0, atol=1e-5)  # a hold
            env, _ = restored_env(ep["sim_state"][0], 64)  # a real trajectory: re-simulated, the same rows
            for t in range(40):
                env.step_target(ep["action_abs"][t].astype(np.float64))
                assert np.array_equal(env.get_state(), ep["sim_state"][t + 1])


def test_derive_elites_refuses_counts_and_a_plan_set_of_another_source(source, plans, tmp_path, capsys):
    assert main(["derive", "--kind", "elites", "--plans", str(plans), "--source", str(source),
                 "--out", str(tmp_path / "a"), "--episodes", "5"]) == 2
    assert "takes its episodes from --plans" in capsys.readouterr().err
    other = tmp_path / "other"
    collect(CollectConfig(episodes=2, val_episodes=1, episode_steps=60, chunk_episodes=2, seed=1), other,
            progress=False)
    with pytest.raises(ValueError, match="plan again on this source"):
        derive(elites_config(DeriveConfig(source=str(other), kind="elites", plans=str(plans))), tmp_path / "b",
               progress=False)
    with pytest.raises(ValueError, match="needs --plans"):
        DeriveConfig(source=str(source), kind="elites")
    not_plans = tmp_path / "x.npz"
    np.savez(not_plans, meta=np.frombuffer(json.dumps({"kind": "other"}).encode(), dtype=np.uint8))
    with pytest.raises(ValueError, match="not a plan set"):
        PlanSet.load(not_plans)


def test_a_plan_outside_the_sources_episodes_is_refused(source, plans, tmp_path):
    plan_set = PlanSet.load(plans)
    train = plan_set.splits["train"]
    shifted = SplitPlans(train.episode, np.full_like(train.row, 5), train.actions)  # fewer than 15 steps before
    bad = tmp_path / "bad.npz"
    PlanSet({"train": shifted}, plan_set.meta).save(bad)
    with pytest.raises(ValueError, match="fewer than 15 recorded steps"):
        derive(elites_config(DeriveConfig(source=str(source), kind="elites", plans=str(bad))), tmp_path / "c",
               progress=False)


def test_a_resumed_elites_derive_refuses_a_plan_set_rewritten_at_the_same_path(source, plans, tmp_path):
    plan_set = PlanSet.load(plans)
    mine = tmp_path / "plans.npz"
    plan_set.save(mine)
    cfg = elites_config(DeriveConfig(source=str(source), kind="elites", plans=str(mine), chunk_episodes=2))
    assert derive(cfg, tmp_path / "d", progress=False, max_chunks=1) is None  # interrupted after one chunk
    train = plan_set.splits["train"]
    PlanSet({**plan_set.splits, "train": SplitPlans(train.episode, train.row, -train.actions)}, plan_set.meta).save(mine)
    with pytest.raises(ValueError, match="plans_sha256"):
        derive(cfg, tmp_path / "d", resume=True, progress=False)
