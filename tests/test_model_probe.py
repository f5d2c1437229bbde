"""`wag-plan lab probe-predictor` on a fake dataset: the copy baseline is computed right, and a model
whose rollout ignores the actions is reported as such."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from test_train_data import FAKE_HASH, make_fake_dataset
from wag_plan.atomic_io import save_torch_atomic
from wag_plan.cli import main
from wag_plan.data.windows import frame_rows
from wag_plan.model import WagConfig, build_predictor
from wag_plan.model.checkpoint import checkpoint_dict
from wag_plan.model.normalization import NormStats


def _checkpoint(root: Path, path: Path, cut_actions: bool) -> Path:
    torch.manual_seed(0)
    model = build_predictor(WagConfig(slot_dim=128, mlp_width=32, proprio_head_width=16))
    if cut_actions:  # an action embedding of zeros: nothing can depend on the actions
        for p in model.tokenizer.action_encoder.parameters():
            torch.nn.init.zeros_(p)
    stats = NormStats.from_dataset_meta(json.loads((root / "meta.json").read_text()), frameskip=5)
    save_torch_atomic(path, checkpoint_dict(model, stats, FAKE_HASH, epoch=0, val_loss=0.0))
    return path


def test_probe_reports_copy_baseline_and_action_effect(tmp_path: Path, capsys) -> None:
    root = make_fake_dataset(tmp_path / "data", train_episodes=2, val_episodes=2, length=40)
    out = tmp_path / "probe.json"
    assert main(["lab", "probe-predictor", "--predictor", str(_checkpoint(root, tmp_path / "wag.pt", False)),
                 "--data", str(root), "--windows", "20", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["windows"] == 20 and set(result["tokens"]) == {"background", "goal_zone", "block", "agent",
                                                                 "proprio"}
    assert all(row["action_effect"] > 0 for row in result["tokens"].values())
    # The copy baseline over ALL val windows, by hand, bounds the sampled one's scale.
    slots = np.load(root / "slots" / FAKE_HASH / "val" / "slots.npy").astype(np.float32)
    starts = np.concatenate([np.arange(0, 15), np.arange(40, 55)])
    rows = frame_rows(starts, 6, 5)
    by_hand = ((slots[rows[:, 3:], 2] - slots[rows[:, 2:3], 2]) ** 2).mean()
    assert 0.3 * by_hand < result["tokens"]["block"]["copy_mse"] < 3 * by_hand
    printed = capsys.readouterr().out
    assert "tokens that ignore the actions: none" in printed
    # Pose errors at every future step; the last is the one the last-step table reports.
    by_step = result["poses_by_step"]
    assert set(by_step) == {"encoder", "predicted", "copy", "predicted_at_start"}
    # From an episode start's history the model sees other inputs, so it predicts other poses.
    assert by_step["predicted_at_start"] != by_step["predicted"]
    assert "from an episode start's history" in printed
    for name, rows in by_step.items():
        assert len(rows) == result["config"]["pred_len"] and rows[-1] == result["poses_at_last_step"][name]
    assert by_step["copy"][0] != by_step["copy"][-1]  # each step is read against its own frame
    # The objective per block: its mean over the blocks is the whole rollout's loss, by hand for the copy.
    losses = result["rollout_loss_by_step"]
    assert set(losses) == {"predicted", "predicted_at_start", "copy"}
    assert all(len(v) == result["config"]["pred_len"] for v in losses.values())
    assert losses["predicted_at_start"] != losses["predicted"]
    tokens = result["tokens"]
    for name in ("predicted", "copy"):
        column = "pred_mse" if name == "predicted" else "copy_mse"
        whole = np.mean([tokens[t][column] for t in ("background", "goal_zone", "block", "agent")]) + \
            result["config"]["proprio_loss_weight"] * tokens["proprio"][column]
        assert np.isclose(np.mean(losses[name]), whole, rtol=1e-5)
    assert "rollout loss k blocks ahead" in printed
    # Which tokens each token hears: a K-NN graph gives every receiver exactly K distinct others.
    shares = result["neighbour_shares"]
    assert set(shares) == {"history", "future"}
    for phase in shares.values():
        assert set(phase) == {"background", "goal_zone", "block", "agent", "proprio"}
        for receiver, row in phase.items():
            assert receiver not in row and set(row) >= {"action"}
            assert abs(sum(row.values()) - 2) < 1e-9 and all(0 <= v <= 1 for v in row.values())

    assert main(["lab", "probe-predictor", "--predictor", str(_checkpoint(root, tmp_path / "cut.pt", True)),
                 "--data", str(root), "--windows", "20"]) == 0
    assert "ignore the actions: goal_zone, block, agent, proprio" in capsys.readouterr().out


def test_neighbour_shares_count_the_fixed_action_edge_and_split_history_from_future() -> None:
    from wag_plan.lab.probe_predictor import neighbour_shares

    torch.manual_seed(0)
    model = build_predictor(WagConfig(slot_dim=16, mlp_width=8, proprio_head_width=8, pred_len=4,
                                      action_edges="all", k_neighbours=1)).eval()
    history = (torch.randn(6, 3, 4, 16), torch.randn(6, 3, 4), torch.randn(6, 2, 10))
    future_actions = torch.randn(6, 4, 10)
    with torch.inference_mode():
        before = model.predict_chunk(*history, future_actions)[0]
        shares = neighbour_shares(model, history, future_actions,
                                  ("background", "goal_zone", "block", "agent", "proprio", "action"))
        after = model.predict_chunk(*history, future_actions)[0]
    for phase in shares.values():
        for row in phase.values():
            assert row["action"] == 1.0  # the fixed action -> every node edge
            # plus K = 1 latent neighbour, unless that one is the action token too (counted once)
            assert 1.0 <= sum(row.values()) <= 2.0 + 1e-9
    # The recorder is removed again and the rollout is unchanged.
    assert type(model.graph_constructor).__name__ == "ActionToAllGraph"
    assert model.future_predictor.graph_constructor is model.graph_constructor
    torch.testing.assert_close(after, before)


def test_pose_readout_recovers_linearly_encoded_poses_and_its_errors_are_in_pixels():
    from wag_plan.encoders.pose_readout import PoseReadout, pose_errors

    rng = np.random.default_rng(0)
    n = 2000
    states = np.stack([rng.uniform(50, 450, n), rng.uniform(50, 450, n), rng.uniform(50, 450, n),
                       rng.uniform(50, 450, n), rng.uniform(0, 2 * np.pi, n)], axis=1)
    targets = np.stack([states[:, 2] / 100, states[:, 3] / 100, np.cos(states[:, 4]), np.sin(states[:, 4])], 1)
    mix = rng.normal(size=(4, 2 * 8))
    slots = (targets @ mix).reshape(n, 2, 8)  # block pose linearly in the slots
    proprio = np.c_[states[:, :2] / 100, np.zeros((n, 2))]  # agent position in the proprio
    readout = PoseReadout.fit(slots[:1500], proprio[:1500], states[:1500], ridge=1e-6)
    exact = pose_errors(readout.predict(slots[1500:], proprio[1500:]), states[1500:])
    assert exact["block_px"] < 1e-3 and exact["agent_px"] < 1e-3 and exact["angle_rad"] < 1e-5
    assert exact["within_success"] == 1.0
    shuffled = pose_errors(readout.predict(slots[1500:][::-1], proprio[1500:]), states[1500:])
    assert shuffled["block_px"] > 100 and shuffled["within_success"] < 0.05
