"""`wag-plan evaluate --model mlp` on a tiny checkpoint (state encoder + untrained MLP): it plans,
records the model and the state cost's slot scale, and refuses an mlp.pt of another token layout."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np

import pytest

from helpers_eval import write_tiny_checkpoint
from wag_plan.atomic_io import save_torch_atomic
from wag_plan.cli import main
from wag_plan.model import MlpConfig, NormStats, build_predictor, checkpoint_dict, load_predictor

FAST = ["--episodes", "3", "--samples", "8", "--elites", "2", "--iterations", "2", "--device", "cpu",
        "--threads", "1", "--no-progress"]


@pytest.fixture(scope="module")
def checkpoint(dataset, tmp_path_factory):
    return write_tiny_checkpoint(tmp_path_factory.mktemp("ckpt"), dataset, models=("mlp",))


def test_evaluate_model_mlp_plans_on_state_tokens(checkpoint, tmp_path, capsys):
    out = tmp_path / "res"
    assert main(["evaluate", "--seeds", "0", "--model", "mlp", "--checkpoint", str(checkpoint),
                 "--out", str(out), *FAST]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["model"] == "mlp" and results["episodes"] == 3 and len(results["records"]) == 3
    assert results["observation"] == "state (upper-bound ablation)" and results["encoder_kind"] == "state_encoder"
    # State tokens are a pose metric: the slot term is read as the squared pose error.
    assert results["cost"]["slot_scale"] > 0
    assert "model=mlp planner=cem" in capsys.readouterr().out


def test_evaluate_model_mlp_without_mlp_pt_names_the_file(dataset, tmp_path, capsys):
    only_wag = write_tiny_checkpoint(tmp_path / "ckpt", dataset, models=("wag",))
    assert main(["evaluate", "--seeds", "0", "--model", "mlp", "--checkpoint", str(only_wag),
                 "--out", str(tmp_path / "r"), *FAST]) == 2
    assert "mlp.pt" in capsys.readouterr().err


def test_an_mlp_of_another_token_layout_is_refused_by_evaluate(checkpoint, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(checkpoint, broken)
    saved = load_predictor(checkpoint / "mlp.pt")
    stats = NormStats.from_dict({**saved.stats.to_dict(), "slot_mean": [0.0] * (4 * 64)})
    save_torch_atomic(broken / "mlp.pt", checkpoint_dict(build_predictor(MlpConfig(slot_dim=64, width=32)), stats,
                                                         saved.encoder_hash, epoch=0, val_loss=math.nan))
    assert main(["evaluate", "--seeds", "0", "--model", "mlp", "--checkpoint", str(broken),
                 "--out", str(tmp_path / "r"), *FAST]) == 2
    assert "trained on tokens of 4 slots x 64, but these are 4 x 128" in capsys.readouterr().err


def test_the_pose_cost_is_refused_for_the_mlp():
    from wag_plan.evaluation import EvaluateOptions
    from wag_plan.evaluation.config import LatentCostConfig

    with pytest.raises(ValueError, match="not fitted for --model mlp"):
        EvaluateOptions(model="mlp", cost=LatentCostConfig(space="pose"))


def test_check_exploitation_probes_the_mlp(checkpoint, tmp_path, capsys):
    out = tmp_path / "exploit.json"
    assert main(["lab", "check-exploitation", "--model", "mlp", "--checkpoint", str(checkpoint), "--seed", "0",
                 "--episodes", "3", "--samples", "8", "--elites", "2", "--iterations", "2", "--rank-candidates", "4",
                 "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["episodes"] >= 1 and "summary: seed 0" in capsys.readouterr().out
    with pytest.raises(SystemExit):  # the simulator has no model errors to probe
        main(["lab", "check-exploitation", "--model", "oracle", "--checkpoint", str(checkpoint)])


def test_check_exploitation_reports_the_pose_gap_of_the_plan(checkpoint, tmp_path):
    """On state tokens the pose gap is read off the metric slots; the summary is the records' medians."""
    from wag_plan.encoders.pose_readout import pose_errors

    out = tmp_path / "exploit.json"
    assert main(["lab", "check-exploitation", "--model", "mlp", "--checkpoint", str(checkpoint), "--seed", "0",
                 "--episodes", "3", "--samples", "8", "--elites", "2", "--iterations", "2", "--rank-candidates", "0",
                 "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    gap, rows = result["pose_gap"], result["records"]
    assert gap["decoder"] == "the encoder's metric slots" and gap["episodes"] == len(rows) >= 1
    expected = pose_errors(np.array([r["predicted_pose"] for r in rows]), np.array([r["true_pose"] for r in rows]))
    for key, value in expected.items():
        assert gap[key] == pytest.approx(value)


def test_the_pose_gap_of_an_ensemble_reads_its_last_predicted_step(checkpoint, tmp_path):
    """An ensemble's rollout returns every step whatever final_only asks: the gap must still read the
    last. Two copies of one predictor predict what it predicts alone, so the gaps agree; the
    predictor's weights are perturbed so that its blocks move the state (untrained, it copies it)."""
    import torch

    moving = tmp_path / "ckpt"
    shutil.copytree(checkpoint, moving)
    raw = torch.load(moving / "mlp.pt", weights_only=True)
    g = torch.Generator().manual_seed(0)
    raw["state_dict"] = {k: v + 0.05 * torch.randn(v.shape, generator=g) if v.is_floating_point() else v
                         for k, v in raw["state_dict"].items()}
    save_torch_atomic(moving / "mlp.pt", raw)
    flags = ["lab", "check-exploitation", "--model", "mlp", "--checkpoint", str(moving), "--seed", "0",
             "--episodes", "3", "--samples", "8", "--elites", "2", "--iterations", "2", "--rank-candidates", "0"]
    assert main([*flags, "--json", str(tmp_path / "alone.json")]) == 0
    assert main([*flags, "--ensemble", str(moving / "mlp.pt"), "--json", str(tmp_path / "pair.json")]) == 0
    alone, pair = (json.loads((tmp_path / name).read_text())["records"] for name in ("alone.json", "pair.json"))
    np.testing.assert_allclose([r["predicted_pose"] for r in pair], [r["predicted_pose"] for r in alone], atol=1e-3)


def test_the_pose_gap_reads_encoded_latents_exactly_and_executes_the_plan(checkpoint):
    """The decoder returns an encoded state's own pose, and the simulator half of the gap is where the
    plan truly ends: the recorded actions end at the goal (within 2 px, 0.02 rad)."""
    from envs.geometry import goal_errors
    from wag_plan.evaluation.agents.build import build_agent
    from wag_plan.evaluation.config import ProtocolConfig
    from wag_plan.evaluation.episodes import build_episodes, load_bundle
    from wag_plan.evaluation.options import EvaluateOptions
    from wag_plan.lab.exploitation import recorded_relative_actions
    from wag_plan.lab.pose_gap import PlanSimulator, PoseGap, predicted_pose_reader

    protocol = ProtocolConfig(episodes_per_seed=3)
    bundle = load_bundle(checkpoint / "episodes.npz")
    agent, _, _ = build_agent(EvaluateOptions(seeds=(0,), checkpoint=checkpoint, protocol=protocol, model="mlp"),
                              bundle)
    episodes = build_episodes(bundle, 0, 3, protocol.goal_offset)
    reader, why = predicted_pose_reader(checkpoint, agent.model, "mlp")
    assert reader is not None and why == ""
    goals = np.stack([e.goal_state for e in episodes])  # (3, 7)
    pixels = np.zeros((3, 1, bundle.render_size, bundle.render_size, 3), np.uint8)  # the state encoder ignores them
    encoded = agent.model.encode(pixels, goals[:, None, [0, 1, 5, 6]].astype(np.float32),
                                 goals[:, None].astype(np.float32)).take_time(0)
    poses = reader(encoded)
    np.testing.assert_allclose(poses[:, :4], goals[:, :4], atol=1e-2)
    assert np.all(goal_errors(poses, goals)[1] < 1e-3)
    gap = PoseGap(reader, PlanSimulator(episodes, bundle.render_size, bundle.with_target))
    gap.record([0, 1, 2], encoded, recorded_relative_actions(bundle, episodes, protocol.steps_per_plan))
    summary = gap.summary()
    assert summary["block_px"] < 2.0 and summary["angle_rad"] < 0.02 and summary["within_success"] == 1.0


def test_without_a_pose_decoder_the_gap_says_how_to_get_one(checkpoint, tmp_path):
    from types import SimpleNamespace

    from wag_plan.lab.pose_gap import predicted_pose_reader

    pixel_model = SimpleNamespace(encoder=SimpleNamespace(metric_slots=False))
    reader, why = predicted_pose_reader(tmp_path, pixel_model, "wag")
    assert reader is None and "fit-pose-readout" in why and "pose_readout.pt" in why
