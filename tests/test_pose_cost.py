"""The learned pose cost: its arithmetic, `wag-plan lab fit-pose-readout`, and `evaluate --cost pose`."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from envs.geometry import goal_errors
from test_train_data import FAKE_HASH, make_fake_dataset
from wag_plan.atomic_io import save_torch_atomic
from wag_plan.cli import main
from wag_plan.evaluation.config import LatentCostConfig
from wag_plan.evaluation.world_model.pose_cost import POSE_READOUT_FILE, PoseCost, PoseReadouts, read_pose
from wag_plan.evaluation.protocol import LatentState
from helpers_eval import encoded_scripted_checkpoint, write_tiny_checkpoint
from wag_plan.model import NormStats, WagConfig, build_predictor, checkpoint_dict

pytestmark = pytest.mark.usefixtures("one_torch_thread")
FAST = ["--episodes", "3", "--samples", "8", "--elites", "2", "--iterations", "2", "--device", "cpu",
        "--threads", "1", "--no-progress"]


def _identity_readouts() -> PoseReadouts:
    """One slot of 2 dims + 4 proprio + 1: agent x, y = proprio 0, 1; block x, y = slot 0, 1;
    cos = the constant, sin = proprio 2 (so the angle is atan(proprio 2))."""
    weights = np.zeros((7, 6))
    weights[2, 0] = weights[3, 1] = weights[0, 2] = weights[1, 3] = weights[6, 4] = weights[4, 5] = 1.0
    return PoseReadouts(weights, weights.copy(), "h", "d", {})


def test_the_pose_cost_is_the_oracles_state_distance_between_read_poses() -> None:
    cost = PoseCost(LatentCostConfig(space="pose"), _identity_readouts(), "cpu")
    rng = np.random.default_rng(0)
    slots, proprio = rng.normal(size=(5, 1, 2)) * 50, rng.normal(size=(5, 4)) * 50
    goal_slots, goal_proprio = rng.normal(size=(1, 1, 2)) * 50, rng.normal(size=(1, 4)) * 3
    got = cost(LatentState(torch.tensor(slots, dtype=torch.float32), torch.tensor(proprio, dtype=torch.float32)),
               LatentState(torch.tensor(goal_slots, dtype=torch.float32),
                           torch.tensor(goal_proprio, dtype=torch.float32))).numpy()
    pose = np.concatenate([proprio[:, :2], slots[:, 0], np.arctan(proprio[:, 2:3])], axis=1)
    goal = np.concatenate([goal_proprio[:, :2], goal_slots[:, 0], np.arctan(goal_proprio[:, 2:3])], axis=1)
    pos, angle = goal_errors(pose, goal)
    np.testing.assert_allclose(got, pos / 20 + angle / (math.pi / 9), rtol=1e-4)
    same = LatentState(torch.tensor(slots[:1], dtype=torch.float32), torch.tensor(proprio[:1], dtype=torch.float32))
    assert float(cost(same, same)) < 1e-4
    # Encoded frames are read with the encoder readout, predictions with the rollout one.
    readouts = _identity_readouts()
    shifted = PoseReadouts(readouts.encoder, readouts.predicted.copy(), "h", "d", {})
    shifted.predicted[6, 2] = 30.0  # the rollout readout adds 30 px to the block's x
    two = PoseCost(LatentCostConfig(space="pose"), shifted, "cpu")
    assert float(two.of_encoded(same, same)) < 1e-4
    assert float(two(same, same)) == pytest.approx(30 / 20, rel=1e-4)
    # Differentiable (the planners library's GradientRefinement can read it).
    x = torch.tensor(slots, dtype=torch.float32, requires_grad=True)
    read_pose(x, torch.tensor(proprio, dtype=torch.float32), torch.tensor(_identity_readouts().encoder,
                                                                          dtype=torch.float32)).sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


def test_a_bad_cost_space_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown cost space"):
        LatentCostConfig(space="pixels")


@pytest.fixture(scope="module")
def encoded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return encoded_scripted_checkpoint(tmp_path_factory.mktemp("pose"))


def test_fit_pose_readout_reads_held_out_frames_and_writes_the_checkpoint_file(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    # Slots that are a smooth function of the state (tanh of a projection): a linear readout fits them.
    data = make_fake_dataset(tmp_path / "data", train_episodes=20)
    stats = NormStats.from_dataset_meta(json.loads((data / "meta.json").read_text()), 5)
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    save_torch_atomic(ckpt / "wag.pt", checkpoint_dict(build_predictor(WagConfig(mlp_width=16, pred_len=5)), stats,
                                                       FAKE_HASH, epoch=0, val_loss=math.nan))
    args = ["lab", "fit-pose-readout", "--checkpoint", str(ckpt), "--data", str(data), "--windows", "64",
            "--val-windows", "32", "--threads", "1"]
    assert main(args) == 0
    assert "summary: pose readouts fitted" in capsys.readouterr().out
    readouts = PoseReadouts.load(ckpt / POSE_READOUT_FILE)
    held = readouts.fit["held_out_by_step"]
    states = np.load(data / "val" / "state.npy")
    spread = np.median(np.linalg.norm(states[:, :4] - states[:, :4].mean(0), axis=1))  # guessing the mean
    assert all(row["agent_px"] < 0.2 * spread and row["block_px"] < 0.2 * spread
               for row in held["encoder_on_encoded_frames"])
    assert len(held["predicted_on_rollouts"]) == 5 and readouts.fit["windows"] == 64
    assert readouts.encoder_hash == FAKE_HASH
    assert main([*args, "--out", str(tmp_path / "again.pt")]) == 0
    assert np.array_equal(PoseReadouts.load(tmp_path / "again.pt").predicted, readouts.predicted)  # seeded
    # Nothing to fit on is refused before anything is written.
    assert main([*args, "--frames", "0", "--out", str(tmp_path / "none.pt")]) == 2
    assert "--frames" in capsys.readouterr().err and not (tmp_path / "none.pt").exists()
    # So is an --out that names a folder, before the fit rather than after it.
    assert main([*args, "--out", str(tmp_path)]) == 2 and "is a folder" in capsys.readouterr().err


def test_evaluate_with_the_pose_cost_and_refusals(encoded: tuple[Path, Path], tmp_path: Path,
                                                  capsys: pytest.CaptureFixture) -> None:
    data, ckpt = encoded
    assert main(["lab", "fit-pose-readout", "--checkpoint", str(ckpt), "--data", str(data), "--windows", "32",
                 "--val-windows", "16", "--threads", "1"]) == 0
    out = tmp_path / "res"
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(ckpt), "--cost", "pose", "--out", str(out),
                 *FAST]) == 0
    result = json.loads((out / "results.json").read_text())
    assert result["cost"]["space"] == "pose" and "readout_fit" in result["cost"]
    # The latent cost's results keep their header (and fingerprint): no "space" entry.
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(ckpt), "--out", str(tmp_path / "latent"),
                 *FAST]) == 0
    assert "space" not in json.loads((tmp_path / "latent" / "results.json").read_text())["cost"]
    # check-exploitation scores with the same pose cost, the true final frames of its ranking too
    # (through the encoder readout): its costs are the pose cost's, in state-cost units.
    exploit = tmp_path / "exploit.json"
    assert main(["lab", "check-exploitation", "--checkpoint", str(ckpt), "--seed", "0", "--episodes", "3", "--cost",
                 "pose", "--samples", "8", "--elites", "2", "--iterations", "2", "--rank-candidates", "4",
                 "--json", str(exploit)]) == 0
    checked = json.loads(exploit.read_text())
    assert checked["cost"]["space"] == "pose" and checked["records"]
    assert all(np.isfinite(row["encoder_spearman"]) for row in checked["records"])
    latent = tmp_path / "exploit_latent.json"
    assert main(["lab", "check-exploitation", "--checkpoint", str(ckpt), "--seed", "0", "--episodes", "3",
                 "--samples", "8", "--elites", "2", "--iterations", "2", "--rank-candidates", "0",
                 "--json", str(latent)]) == 0
    assert json.loads(latent.read_text())["mean_cost"] != checked["mean_cost"]  # another cost was read
    capsys.readouterr()
    # A readout fitted on another predictor's rollouts, or none at all, is refused with what to do.
    other = tmp_path / "other"
    shutil.copytree(ckpt, other)
    write_tiny_checkpoint(tmp_path / "seed1", data, models=("wag",), seed=1)
    shutil.copy(tmp_path / "seed1" / "wag.pt", other / "wag.pt")
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(other), "--cost", "pose", *FAST]) == 2
    assert "fit-pose-readout" in capsys.readouterr().err
    (other / POSE_READOUT_FILE).unlink()
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(other), "--cost", "pose", *FAST]) == 2
    assert "fit-pose-readout" in capsys.readouterr().err


@pytest.mark.parametrize("flags, says", [
    (["--model", "oracle", "--planner", "cem-policy"], "scores none"),
    (["--planner", "noop"], "scores none"),
    (["--model", "cjepa"], "not fitted for --model cjepa"),
    (["--ensemble", "x.pt"], "drop --ensemble"),
    (["--planner", "policy"], "would change nothing"),
])
def test_the_pose_cost_is_refused_where_no_plan_is_scored_with_it(tmp_path: Path, flags: list[str], says: str,
                                                                     capsys: pytest.CaptureFixture) -> None:
    # Refused before any file is read: the checkpoint folder does not even exist.
    assert main(["evaluate", "--seeds", "0", "--checkpoint", str(tmp_path / "none"), "--cost", "pose", *flags,
                 *FAST]) == 2
    assert says in capsys.readouterr().err
