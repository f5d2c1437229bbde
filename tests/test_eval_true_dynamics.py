"""The latent oracle (`--model oracle-latent`): the simulator's frames, scored with the encoder's latent cost."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from envs import PushTEnv
from wag_plan.cli import main
from wag_plan.evaluation.config import (ORACLE_PLANNER, LatentCostConfig, PlannerConfig, ProtocolConfig,
                                        RuntimeConfig, default_budget)
from wag_plan.evaluation.world_model.costs import LatentCost
from wag_plan.evaluation.episodes import PROPRIO_FROM_STATE, build_episodes, load_bundle
from wag_plan.evaluation.world_model.latent_model import load_latent_model
from wag_plan.evaluation.agents.true_dynamics import TrueDynamicsLatentAgent

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CHECKPOINT = Path(__file__).resolve().parent.parent / "checkpoints" / "pusht"  # a real pixel encoder
FAST = ["--episodes", "2", "--samples", "6", "--elites", "2", "--iterations", "2", "--workers", "1",
        "--threads", "1", "--no-progress", "--device", "cpu"]


def _executed_block_frames(start_sim: np.ndarray, rel: np.ndarray, frameskip: int) -> tuple[list, list]:
    """Pixels and proprio of every block's last frame when the candidate is executed in a fresh PushTEnv."""
    env = PushTEnv(obs_type="dict", action_mode="relative")
    env.reset(options={"sim_state": start_sim})
    pixels, proprio = [], []
    for k, action in enumerate(rel, start=1):
        obs, *_ = env.step(action)
        if k % frameskip == 0:
            pixels.append(obs["pixels"])
            proprio.append(obs["proprio"])
    return pixels, proprio


@pytest.mark.parametrize("cost_over", ["last", "min"])
def test_the_cost_is_the_latent_cost_of_the_encoded_true_frames(cost_over: str) -> None:
    model = load_latent_model(CHECKPOINT, "wag", torch.device("cpu"))
    bundle = load_bundle(CHECKPOINT / "episodes.npz")
    episodes = build_episodes(bundle, 0, 2, 25)
    protocol = ProtocolConfig()
    cost = LatentCost(LatentCostConfig(cost_over=cost_over))
    agent = TrueDynamicsLatentAgent(model, lambda seed: None, cost, protocol, bundle.render_size,
                                    runtime=RuntimeConfig(workers=1))
    env = PushTEnv(obs_type="dict")
    goal_pixels = np.stack([env.render_state(e.goal_state) for e in episodes])
    goal_proprio = np.stack([e.goal_state[list(PROPRIO_FROM_STATE)] for e in episodes]).astype(np.float32)
    goal = model.encode(goal_pixels[:, None], goal_proprio[:, None]).take_time(0)
    snapshots = np.stack([e.start_sim for e in episodes])
    actions = torch.randn(2, 3, protocol.horizon, protocol.action_dim, generator=torch.Generator().manual_seed(0))
    got = agent.true_cost_fn(snapshots, goal)(actions)
    rel = model.denormalize_actions(actions).reshape(2, 3, -1, 2)
    for i in range(2):
        for j in range(3):
            pixels, proprio = _executed_block_frames(snapshots[i], rel[i, j], protocol.frameskip)
            frames = model.encode(np.stack(pixels)[None], np.stack(proprio)[None])
            target = type(goal)(goal.slots[i:i + 1], goal.proprio[i:i + 1])
            expected = cost.of_rollout(frames, target)
            assert got[i, j].item() == pytest.approx(expected.item(), rel=1e-4, abs=1e-6)
    # Only the blocks inside the budget count when asked: one block is the first block's frame alone.
    one_block = agent.true_cost_fn(snapshots, goal, blocks=np.array([1, 5]))(actions)
    first = _executed_block_frames(snapshots[0], rel[0, 0, :protocol.frameskip], protocol.frameskip)
    frames = model.encode(np.stack(first[0])[None], np.stack(first[1])[None])
    assert one_block[0, 0].item() == pytest.approx(cost.of_rollout(
        frames, type(goal)(goal.slots[:1], goal.proprio[:1])).item(), rel=1e-4, abs=1e-6)
    assert torch.equal(one_block[1], got[1])
    agent.close()


def test_evaluate_with_the_latent_oracle_is_privileged_and_never_uses_the_predictor(tmp_path: Path,
                                                                                   monkeypatch) -> None:
    from wag_plan.model.wag import WagPredictor

    def no_rollout(*args, **kwargs):
        raise AssertionError("the latent oracle rolled the predictor out")

    monkeypatch.setattr(WagPredictor, "rollout", no_rollout)
    out = tmp_path / "ol"
    assert main(["evaluate", "--seeds", "0", "--model", "oracle-latent", "--planner", "cem-policy",
                 "--checkpoint", str(CHECKPOINT), "--out", str(out), *FAST]) == 0
    result = json.loads((out / "results.json").read_text())
    assert result["model"] == "oracle-latent" and result["observation"].startswith("simulator")
    assert "encoded by the checkpoint's encoder" in result["oracle_note"]
    assert result["planner_budget"] == "6/2/2" and result["seeds"][0]["episodes"] == 2


def test_the_latent_oracle_refuses_what_it_cannot_do(tmp_path: Path, capsys) -> None:
    for extra, message in ((["--planner", "policy"], "--model oracle-latent takes --planner cem-policy"),
                           (["--ensemble", str(CHECKPOINT / "wag.pt")], "drop --ensemble")):
        code = main(["evaluate", "--seeds", "0", "--model", "oracle-latent", "--checkpoint", str(CHECKPOINT),
                     "--out", str(tmp_path / "x"), *FAST, *extra])
        assert code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_the_latent_oracle_refuses_a_state_encoder(tmp_path: Path, capsys) -> None:
    from helpers_scripted_push import ScriptedPushConfig, write_scripted_dataset
    from helpers_eval import write_tiny_checkpoint

    data = write_scripted_dataset(tmp_path / "data", ScriptedPushConfig(n_train_episodes=2, n_val_episodes=2,
                                                                        episode_length=60))
    ckpt = write_tiny_checkpoint(tmp_path / "ckpt", data)
    assert main(["evaluate", "--seeds", "0", "--model", "oracle-latent", "--checkpoint", str(ckpt),
                 "--out", str(tmp_path / "x"), *FAST]) == 2
    assert "renders and encodes frames" in capsys.readouterr().err


def test_the_budget_defaults_to_the_oracles() -> None:
    assert default_budget("oracle-latent", "cem") == ORACLE_PLANNER == default_budget("oracle", "cem")
    assert default_budget("wag", "cem") == PlannerConfig()
