"""The proposal policy: training, resume, checkpoints, and the planners that use it."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from test_train_data import FAKE_HASH, make_fake_dataset
from wag_plan.cli import main
from wag_plan.model.normalization import NormStats
from wag_plan.proposal import ProposalConfig, ProposalPolicy, load_proposal, proposal_checkpoint
from wag_plan.proposal.training import ProposalTrainConfig, _loss, train_proposal
from wag_plan.training.data import SplitWindows, open_slot_cache

TINY = ProposalConfig(width=32, hidden_layers=1)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_fake_dataset(tmp_path_factory.mktemp("fake") / "data")


def test_policy_shapes_and_bad_input() -> None:
    policy = ProposalPolicy(TINY)
    slots, proprio = torch.randn(3, 4, 128), torch.randn(3, 4)
    assert policy(slots, proprio, slots, proprio).shape == (3, 5, 10)
    with pytest.raises(ValueError, match=r"slots must be \(batch, 4, 128\)"):
        policy(torch.randn(3, 4, 64), proprio, slots, proprio)
    with pytest.raises(ValueError, match=r"proprio and goal_proprio must be \(3, 4\)"):
        policy(slots, torch.randn(3, 5), slots, torch.randn(3, 5))
    with pytest.raises(ValueError, match=r"proprio and goal_proprio must be \(3, 4\)"):
        policy(slots, proprio, slots, torch.randn(1, 4))
    with pytest.raises(ValueError, match="must be >= 1"):
        ProposalConfig(horizon=0)


def test_a_horizon_conditioned_policy_needs_its_blocks_to_goal_and_reads_them() -> None:
    conditioned = dataclasses.replace(TINY, horizon_conditioned=True)
    torch.manual_seed(0)
    policy = ProposalPolicy(conditioned)
    slots, proprio = torch.randn(3, 4, 128), torch.randn(3, 4)
    with pytest.raises(ValueError, match="pass blocks_to_goal"):
        policy(slots, proprio, slots, proprio)
    with pytest.raises(ValueError, match=r"must lie in 1\.\.5"):
        policy(slots, proprio, slots, proprio, torch.tensor([1, 2, 6]))
    with pytest.raises(ValueError, match="whole blocks"):
        policy(slots, proprio, slots, proprio, torch.tensor([1.0, 1.7, 2.0]))  # would truncate to 1
    with pytest.raises(ValueError, match="not horizon conditioned"):
        ProposalPolicy(TINY)(slots, proprio, slots, proprio, torch.tensor([1, 2, 3]))
    one, five = (policy(slots, proprio, slots, proprio, torch.full((3,), k)) for k in (1, 5))
    assert one.shape == five.shape == (3, 5, 10) and not torch.allclose(one, five)


def test_the_conditioned_loss_reads_goal_frame_k_and_only_the_first_k_blocks() -> None:
    from wag_plan.model.rollout import WindowBatch
    from wag_plan.proposal.training import _loss

    torch.manual_seed(0)
    policy = ProposalPolicy(dataclasses.replace(TINY, horizon_conditioned=True))
    batch = WindowBatch(torch.randn(4, 6, 4, 128), torch.randn(4, 6, 4), torch.randn(4, 5, 10))
    k = torch.tensor([1, 2, 3, 5])
    loss = _loss(policy, batch, k)
    # Blocks at or past k and frames after the goal frame do not enter the loss...
    later = batch.actions.clone()
    later[0, 1:], later[1, 2:], later[2, 3:] = 9.0, 9.0, 9.0
    frames = batch.slots.clone()
    frames[0, 2:], frames[1, 3:], frames[2, 4:] = 9.0, 9.0, 9.0
    torch.testing.assert_close(_loss(policy, WindowBatch(frames, batch.proprio, later), k), loss)
    # ...the goal frame k does.
    goal_moved = batch.slots.clone()
    goal_moved[0, 1] += 1.0
    assert not torch.allclose(_loss(policy, WindowBatch(goal_moved, batch.proprio, batch.actions), k), loss)
    predicted = policy(batch.slots[:, 0], batch.proprio[:, 0], batch.slots[torch.arange(4), k],
                       batch.proprio[torch.arange(4), k], k)
    reached = torch.arange(5)[None, :] < k[:, None]
    torch.testing.assert_close(loss, (predicted - batch.actions).square()[reached].mean())


def test_the_planner_tells_the_policy_the_blocks_left_until_the_goal_is_due() -> None:
    from wag_plan.evaluation.config import ProposalQueryConfig, ProtocolConfig
    from wag_plan.evaluation.world_model.latent_model import PolicyProposal

    policy = ProposalPolicy(dataclasses.replace(TINY, horizon_conditioned=True))
    query = PolicyProposal(policy, ProtocolConfig(), ProposalQueryConfig(late_blocks=2))
    steps_done = np.array([0, 5, 10, 20, 22, 24, 25, 30, 45])
    np.testing.assert_array_equal(query.blocks_to_goal(steps_done), [5, 4, 3, 1, 1, 1, 2, 2, 2])
    with pytest.raises(ValueError, match="late_blocks must lie in 1..5"):
        PolicyProposal(policy, ProtocolConfig(), ProposalQueryConfig(late_blocks=6))


def test_training_learns_resumes_exactly_and_refuses_a_second_run(data_dir: Path, tmp_path: Path) -> None:
    cfg = ProposalTrainConfig(epochs=3, batch_size=32, lr=3e-3)
    straight = train_proposal(data_dir, tmp_path / "straight", cfg, TINY, progress=False)
    losses = [row["train_loss"] for row in straight["history"]]
    assert losses[-1] < losses[0]
    train_proposal(data_dir, tmp_path / "split", ProposalTrainConfig(epochs=2, batch_size=32, lr=3e-3), TINY,
                   progress=False)
    resumed = train_proposal(data_dir, tmp_path / "split", cfg, TINY, resume=True, progress=False)
    assert [r["val_loss"] for r in resumed["history"]] == [r["val_loss"] for r in straight["history"]]
    with pytest.raises(ValueError, match="already holds a run"):
        train_proposal(data_dir, tmp_path / "split", cfg, TINY, progress=False)
    # --max-minutes is the run's total: a resume whose earlier epochs took longer trains no epoch more.
    spent_min = sum(r["seconds"] for r in resumed["history"]) / 60
    longer = ProposalTrainConfig(epochs=5, batch_size=32, lr=3e-3)
    again = train_proposal(data_dir, tmp_path / "split", longer, TINY, resume=True, progress=False,
                           max_minutes=0.5 * spent_min)
    assert len(again["history"]) == 3
    loaded = load_proposal(tmp_path / "straight" / "best.pt", requested=TINY)
    assert loaded.epoch == straight["best_epoch"] and not loaded.policy.training
    assert loaded.stats.slot_mean  # it normalises slots as the predictor does
    with pytest.raises(ValueError, match="different config"):
        load_proposal(tmp_path / "straight" / "best.pt", requested=ProposalConfig(width=64, hidden_layers=1))
    log = json.loads((tmp_path / "straight" / "log.json").read_text())
    assert log["val_loss_of_zero_actions"] > 0 and len(log["epochs"]) == 3


def _window_loss(policy_path: Path, data: Path) -> float:
    """The loaded policy's loss on every train window of ``data``, read with its own statistics."""
    loaded = load_proposal(policy_path)
    windows = SplitWindows(data, "train", open_slot_cache(data, FAKE_HASH, 4, 128)["train"], 6, 5, loaded.stats)
    with torch.no_grad():
        return float(_loss(loaded.policy, windows.batch(np.arange(len(windows)))))


def test_extra_data_windows_join_every_epoch_with_their_own_hindsight_goals(data_dir: Path, tmp_path: Path) -> None:
    extra = make_fake_dataset(tmp_path / "recorded", train_episodes=2, seed=1)
    cfg = ProposalTrainConfig(epochs=2, batch_size=32, lr=3e-3)
    plain = train_proposal(data_dir, tmp_path / "plain", cfg, TINY, progress=False)
    mixed = train_proposal(data_dir, tmp_path / "mixed", cfg, TINY, progress=False, extra_data=(extra,),
                           extra_repeat=30)
    n_extra = len(SplitWindows(extra, "train", open_slot_cache(extra, FAKE_HASH, 4, 128)["train"], 6, 5,
                               load_proposal(tmp_path / "plain" / "last.pt").stats))
    assert n_extra > 0 and mixed["extra_windows_per_epoch"] == 30 * n_extra and "extra_data" not in plain
    assert mixed["extra_data"] == [str(extra)] and mixed["extra_repeat"] == 30
    # The recorded windows are trained on: the mixed policy fits them better than the plain one.
    assert (_window_loss(tmp_path / "mixed" / "last.pt", extra)
            < 0.92 * _window_loss(tmp_path / "plain" / "last.pt", extra))
    again = train_proposal(data_dir, tmp_path / "mixed2", cfg, TINY, progress=False, extra_data=(extra,),
                           extra_repeat=30)
    assert [r["val_loss"] for r in again["history"]] == [r["val_loss"] for r in mixed["history"]]
    # A resume must see the same recorded windows, and a run of a plain dataset is no recorded set.
    with pytest.raises(ValueError, match="extra_repeat"):
        train_proposal(data_dir, tmp_path / "mixed", dataclasses.replace(cfg, epochs=3), TINY, resume=True,
                       progress=False, extra_data=(extra,), extra_repeat=2)
    with pytest.raises(FileNotFoundError, match="meta.json not found"):
        train_proposal(data_dir, tmp_path / "bad", cfg, TINY, progress=False, extra_data=(tmp_path / "plain",))
    with pytest.raises(ValueError, match="--data's own directory"):
        train_proposal(data_dir, tmp_path / "self", cfg, TINY, progress=False, extra_data=(data_dir,))


def test_cli_prints_a_summary(data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["train-proposal", "--data", str(data_dir), "--out", str(tmp_path / "p"), "--epochs", "1",
                 "--batch-size", "32", "--width", "16", "--hidden-layers", "1", "--device", "cpu",
                 "--no-progress"]) == 0
    assert "summary: proposal policy best val" in capsys.readouterr().out
    assert (tmp_path / "p" / "best.pt").is_file()


# --- the planners that read it -------------------------------------------------------------------

def write_proposal_checkpoint(tmp_path_factory: pytest.TempPathFactory, config: ProposalConfig = TINY,
                              train_episodes: int = 1) -> tuple[Path, Path]:
    """The evaluation's tiny checkpoint (state encoder, untrained WaG) plus an untrained proposal,
    and the scripted dataset it was made from: (checkpoint, dataset)."""
    from helpers_scripted_push import ScriptedPushConfig, write_scripted_dataset
    from helpers_eval import write_tiny_checkpoint
    from wag_plan.atomic_io import save_torch_atomic
    from wag_plan.model import load_predictor

    data = write_scripted_dataset(tmp_path_factory.mktemp("data"),
                                  ScriptedPushConfig(n_train_episodes=train_episodes, n_val_episodes=2,
                                                     episode_length=50))
    root = write_tiny_checkpoint(tmp_path_factory.mktemp("ckpt"), data, models=("wag",))
    wag = load_predictor(root / "wag.pt")
    torch.manual_seed(0)
    save_torch_atomic(root / "proposal.pt", proposal_checkpoint(ProposalPolicy(config), wag.stats, wag.encoder_hash,
                                                                epoch=0, val_loss=1.0))
    return root, data


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_proposal_checkpoint(tmp_path_factory)[0]


FAST = ["--seeds", "0", "--episodes", "3", "--device", "cpu", "--threads", "1", "--no-progress"]


def test_policy_and_cem_policy_planners_run_and_are_deterministic(checkpoint: Path, tmp_path: Path) -> None:
    assert main(["evaluate", "--checkpoint", str(checkpoint), "--planner", "policy", "--out",
                 str(tmp_path / "a"), *FAST]) == 0
    assert main(["evaluate", "--checkpoint", str(checkpoint), "--planner", "policy", "--out",
                 str(tmp_path / "b"), *FAST]) == 0
    a, b = (json.loads((tmp_path / d / "results.json").read_text()) for d in "ab")
    assert a["records"] == b["records"] and a["planner"] == "policy"
    assert main(["evaluate", "--checkpoint", str(checkpoint), "--planner", "cem-policy", "--samples", "8",
                 "--elites", "2", "--iterations", "2", "--out", str(tmp_path / "c"), *FAST]) == 0
    c = json.loads((tmp_path / "c" / "results.json").read_text())
    assert c["planner_budget"] == "8/2/2" and c["planner_config"]["init_std"] == 0.5
    # iCEM from the policy, in the trust region: the same start, deterministic.
    for out in ("d", "e"):
        assert main(["evaluate", "--checkpoint", str(checkpoint), "--planner", "icem-policy", "--samples", "8",
                     "--elites", "2", "--iterations", "2", "--proposal-weight", "3", "--out", str(tmp_path / out),
                     *FAST]) == 0
    d, e = (json.loads((tmp_path / x / "results.json").read_text()) for x in "de")
    assert d["planner"] == "icem-policy" and d["planner_config"]["init_std"] == 0.5
    assert d["records"] == e["records"]


def test_a_horizon_conditioned_policy_trains_and_runs_in_a_closed_loop(data_dir: Path, checkpoint: Path,
                                                                      tmp_path: Path) -> None:
    conditioned = dataclasses.replace(TINY, horizon_conditioned=True)
    cfg = ProposalTrainConfig(epochs=2, batch_size=32, lr=3e-3)
    first = train_proposal(data_dir, tmp_path / "hc", cfg, conditioned, progress=False)
    again = train_proposal(data_dir, tmp_path / "hc2", cfg, conditioned, progress=False)
    assert [r["val_loss"] for r in first["history"]] == [r["val_loss"] for r in again["history"]]
    assert first["history"][-1]["train_loss"] < first["history"][0]["train_loss"]
    assert load_proposal(tmp_path / "hc" / "best.pt").policy.config.horizon_conditioned
    # In the evaluator: replanned every block, deterministic, the query rule (its built-in default) in the results.
    from wag_plan.atomic_io import save_torch_atomic
    from wag_plan.model import load_predictor

    root = tmp_path / "ckpt"
    shutil.copytree(checkpoint, root)
    wag = load_predictor(root / "wag.pt")
    torch.manual_seed(0)
    save_torch_atomic(root / "proposal.pt", proposal_checkpoint(ProposalPolicy(conditioned), wag.stats,
                                                                wag.encoder_hash, epoch=0, val_loss=1.0))
    for run in "ab":
        assert main(["evaluate", "--checkpoint", str(root), "--planner", "policy", "--execute-blocks", "1",
                     "--out", str(tmp_path / run), *FAST]) == 0
    a, b = (json.loads((tmp_path / run / "results.json").read_text()) for run in "ab")
    assert a["records"] == b["records"] and a["proposal_query"] == {"late_blocks": 1}


def test_proposal_planners_refuse_a_missing_or_foreign_policy(checkpoint: Path, tmp_path: Path,
                                                                capsys: pytest.CaptureFixture) -> None:
    bare = tmp_path / "bare"
    shutil.copytree(checkpoint, bare)
    (bare / "proposal.pt").unlink()
    assert main(["evaluate", "--checkpoint", str(bare), "--planner", "policy", *FAST]) == 2
    assert "train-proposal" in capsys.readouterr().err
    from wag_plan.atomic_io import save_torch_atomic
    from wag_plan.model import load_predictor

    stats = load_predictor(checkpoint / "wag.pt").stats
    save_torch_atomic(bare / "proposal.pt", proposal_checkpoint(ProposalPolicy(TINY), stats, "anotherencoder", 0, 1.0))
    assert main(["evaluate", "--checkpoint", str(bare), "--planner", "policy", *FAST]) == 2
    assert "mismatched checkpoint" in capsys.readouterr().err
    assert main(["evaluate", "--checkpoint", str(checkpoint), "--planner", "policy", "--model", "oracle", *FAST]) == 2
    assert "--planner policy executes the proposal policy without a model" in capsys.readouterr().err


def test_the_oracle_can_start_from_the_proposal_policy(checkpoint: Path, tmp_path: Path) -> None:
    assert main(["evaluate", "--checkpoint", str(checkpoint), "--model", "oracle", "--planner", "cem-policy",
                 "--samples", "6", "--elites", "2", "--iterations", "1", "--workers", "1", "--out",
                 str(tmp_path / "o"), *FAST]) == 0
    result = json.loads((tmp_path / "o" / "results.json").read_text())
    assert result["model"] == "oracle" and result["planner_config"]["init_std"] == 0.5
    assert "proposal policy" in result["start"]


def test_the_proposal_sees_only_the_last_observation_and_the_goal() -> None:
    from wag_plan.evaluation.agents.latent import LatentPlanningAgent
    from wag_plan.evaluation.config import ProtocolConfig
    from wag_plan.evaluation.world_model.costs import LatentCost
    from wag_plan.evaluation.protocol import PlanRequest
    from helpers_eval import KinematicStubModel

    seen = []

    def proposal(current, goal, steps_done):
        seen.append((current, goal, steps_done))
        return torch.zeros(current.slots.shape[0], 5, 10)

    protocol = ProtocolConfig()
    model = KinematicStubModel()
    agent = LatentPlanningAgent(model, None, LatentCost(), protocol, proposal=proposal)
    rng = np.random.default_rng(0)
    state = rng.uniform(100, 400, (2, 3, 7)).astype(np.float32)
    goal_state = rng.uniform(100, 400, (2, 7)).astype(np.float32)
    request = PlanRequest(history_pixels=np.zeros((2, 3, 8, 8, 3), np.uint8), history_proprio=state[..., :4],
                          history_actions=np.zeros((2, 2, 5, 2), np.float32),
                          goal_pixels=np.zeros((2, 8, 8, 3), np.uint8), goal_proprio=goal_state[:, :4],
                          problem_ids=np.arange(2), steps_left=np.full(2, 50), history_state=state,
                          goal_state=goal_state)
    actions = agent.plan(request, 0)
    assert actions.shape == (2, 25, 2)
    (current, goal, steps_done), = seen
    np.testing.assert_array_equal(steps_done, [0, 0])
    history = model.encode(request.history_pixels, request.history_proprio, request.history_state)
    torch.testing.assert_close(current.slots, history.slots[:, -1])
    expected_goal = model.encode(request.goal_pixels[:, None], request.goal_proprio[:, None],
                                 request.goal_state[:, None])
    torch.testing.assert_close(goal.slots, expected_goal.slots[:, 0])
    with pytest.raises(ValueError, match="needs a proposal"):
        LatentPlanningAgent(model, None, LatentCost(), protocol)


def test_resume_refuses_a_run_trained_on_another_slot_cache(data_dir: Path, tmp_path: Path) -> None:
    cfg = ProposalTrainConfig(epochs=2, batch_size=32, lr=3e-3)
    train_proposal(data_dir, tmp_path / "run", dataclasses.replace(cfg, epochs=1), TINY, progress=False)
    last = tmp_path / "run" / "last.pt"
    checkpoint = torch.load(last, weights_only=True)
    torch.save({**checkpoint, "encoder_hash": "another-encoder"}, last)
    with pytest.raises(ValueError, match="trained on slot cache 'another-encoder'"):
        train_proposal(data_dir, tmp_path / "run", cfg, TINY, resume=True, progress=False)
    torch.save({k: v for k, v in checkpoint.items() if k != "training"}, last)  # a best.pt in last.pt's place
    with pytest.raises(ValueError, match="holds no training state"):
        train_proposal(data_dir, tmp_path / "run", cfg, TINY, resume=True, progress=False)


def test_a_checkpoint_that_predates_a_config_field_loads_against_the_default(tmp_path: Path) -> None:
    """As for predictors: the config check compares the config as loaded, missing fields defaulted."""
    assert TINY.horizon_conditioned == ProposalConfig.horizon_conditioned
    stats = NormStats((0.0,) * 10, (1.0,) * 10, (0.0,) * 4, (1.0,) * 4, slot_mean=(0.0,) * 512, slot_std=1.0)
    saved = proposal_checkpoint(ProposalPolicy(TINY), stats, "somehash", epoch=1, val_loss=0.5)
    del saved["config"]["horizon_conditioned"]
    torch.save(saved, tmp_path / "old.pt")
    assert load_proposal(tmp_path / "old.pt", requested=TINY).policy.config == TINY
    with pytest.raises(ValueError, match="different config"):
        load_proposal(tmp_path / "old.pt", requested=dataclasses.replace(TINY, horizon_conditioned=True))
