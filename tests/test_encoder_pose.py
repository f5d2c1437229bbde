"""Pose encoder: the pose geometry, a tiny training run against an untrained net, the fixed slot
order, determinism, resume, the CLI and the refusals."""

import json
import math

import numpy as np
import pytest
import torch

from envs.render import PushTRenderer
from helpers_eval import POSE_PAIR, POSE_PAIR_SQUARED_ERROR, metric_slot_cost
from wag_plan.cli import main
from wag_plan.encoders import load_encoder
from wag_plan.encoders.frames import random_states, write_random_frames
from wag_plan.encoders.metrics import decomposition_metrics
from wag_plan.encoders.pose_encoder import PoseEncoderConfig, PoseSlotEncoder, block_keypoints, fit_block_pose
from wag_plan.encoders.pose_training import PoseTrainConfig, TrainingFrames, pose_precision, train_pose_encoder
from wag_plan.encoders.ruler import ruler_sweeps

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TINY = PoseEncoderConfig(channels=16, dilations=(1, 2))
TINY_TRAIN = PoseTrainConfig(batch_size=32, steps=300, lr=3e-3, warmup_steps=10, val_every=300, val_frames=64)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("frames")
    write_random_frames(d, n_train=200, n_val=64, seed=0)
    return d


@pytest.fixture(scope="module")
def trained(tmp_path_factory, data):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("pose") / "enc.pt"
    info = train_pose_encoder(out, data, cfg=TINY_TRAIN, model_cfg=TINY, device="cpu", progress=False)
    return out, info


def _held_out(n=64, seed=5):
    st = random_states(n, np.random.default_rng(seed))
    r = PushTRenderer(64)
    return np.stack([r.frame(s) for s in st]), st


def test_keypoint_fit_inverts_the_keypoints_at_every_angle():
    s = torch.tensor(random_states(200, np.random.default_rng(0)), dtype=torch.float64)
    s[:3, 4] = torch.tensor([math.pi, -math.pi + 1e-6, 0.0])
    pose = fit_block_pose(block_keypoints(s)[:, 1:])
    assert torch.allclose(pose[:, :2], s[:, 2:4], atol=1e-6)
    d = torch.remainder(pose[:, 2] - s[:, 4] + math.pi, 2 * math.pi) - math.pi
    assert d.abs().max() < 1e-6


def test_slot_distance_is_the_pose_distance_of_the_module_doc():
    enc = PoseSlotEncoder(PoseEncoderConfig(block_weight=1.5))
    a = torch.tensor([[100.0, 120.0, 300.0, 250.0, 0.3, 0, 0]])
    b = torch.tensor([[130.0, 80.0, 310.0, 230.0, 2.9, 0, 0]])
    sa, sb = enc.slots_from_poses(a), enc.slots_from_poses(b)
    assert sa.shape == (1, 4, 128)
    r, w = 9 / math.pi, 1.5
    agent2 = (30 ** 2 + 40 ** 2) / 400
    block2 = w ** 2 * ((10 ** 2 + 20 ** 2) / 400 + (2 * r * math.sin(2.6 / 2)) ** 2)
    assert float((sa - sb).square().sum()) == pytest.approx(agent2 + block2, rel=1e-5)
    back = enc.poses_from_slots(sb)
    assert torch.allclose(back[0, :4], b[0, :4], atol=1e-3) and float(back[0, 4]) == pytest.approx(2.9, abs=1e-5)


def test_tiny_training_beats_the_untrained_net(trained):
    out, info = trained
    pixels, states = _held_out()
    torch.manual_seed(0)
    untrained = pose_precision(PoseSlotEncoder(TINY), pixels, states)
    ours = pose_precision(load_encoder(out), pixels, states)
    assert ours["agent_px"] < 0.5 * untrained["agent_px"]
    assert ours["block_px"] < untrained["block_px"]
    assert info["total_steps"] == TINY_TRAIN.steps and "val" in info["val"]


def test_slot_order_holds_as_the_block_turns(trained):
    enc = load_encoder(trained[0])
    r = PushTRenderer(64)
    states = np.zeros((16, 7), np.float32)
    states[:, 0:2] = (80.0, 420.0)
    states[:, 2:4] = (300.0, 220.0)
    states[:, 4] = np.linspace(-math.pi, math.pi, 16, endpoint=False)
    pixels = np.stack([r.frame(s) for s in states])
    _, masks = enc.decode(enc.encode(pixels=pixels))
    m = decomposition_metrics(np.stack([r.mask(s) for s in states]), masks.numpy())
    assert m["fixed_assignment"] and m["slot_order_consistency"] == 1.0
    # The structure itself: slot 2 is drawn as the block at the pose it holds, whatever the angle.
    _, exact = enc.decode(enc.slots_from_poses(torch.as_tensor(states)))
    truth = np.stack([r.mask(s) for s in states])
    assert np.array_equal(exact.numpy().argmax(1), truth)


def test_encoding_is_deterministic_and_hash_follows_weights(trained):
    a, b = load_encoder(trained[0]), load_encoder(trained[0])
    pixels, _ = _held_out(8)
    assert torch.equal(a.encode(pixels=pixels), b.encode(pixels=pixels))
    assert a.encoder_hash() == b.encoder_hash()
    with torch.no_grad():
        b.cnn[0].weight.add_(1e-3)
    assert a.encoder_hash() != b.encoder_hash()


def test_resume_refuses_other_settings(data, tmp_path):
    cfg = PoseTrainConfig(batch_size=8, steps=6, val_every=3, val_frames=16, warmup_steps=2)
    whole = train_pose_encoder(tmp_path / "a.pt", data, cfg=cfg, model_cfg=TINY, device="cpu", progress=False,
                               keep="last")
    assert whole["total_steps"] == 6
    # Another schedule length is another run: its learning rates would differ from the saved state's.
    with pytest.raises(ValueError, match="different config"):
        train_pose_encoder(tmp_path / "a.pt", data, cfg=PoseTrainConfig(**{**cfg.__dict__, "steps": 9}),
                           model_cfg=TINY, device="cpu", progress=False, resume=True)
    with pytest.raises(ValueError, match="other data"):
        train_pose_encoder(tmp_path / "a.pt", None, cfg=cfg, model_cfg=TINY, device="cpu", progress=False,
                           resume=True)
    with pytest.raises(ValueError, match="different config"):
        train_pose_encoder(tmp_path / "a.pt", data, cfg=cfg, model_cfg=PoseEncoderConfig(channels=8),
                           device="cpu", progress=False, resume=True)


def test_resume_after_interruption_gives_the_same_weights(data, tmp_path, monkeypatch):
    cfg = PoseTrainConfig(batch_size=8, steps=6, val_every=3, val_frames=16, warmup_steps=2)
    train_pose_encoder(tmp_path / "a.pt", data, cfg=cfg, model_cfg=TINY, device="cpu", progress=False, keep="last")
    # Interrupt after the first validation: the state then holds step 3.
    import wag_plan.encoders.pose_training as pt
    calls = {"n": 0}
    original = pt.keypoint_loss

    def stop_after_three(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 3:
            raise KeyboardInterrupt
        return original(*args, **kwargs)

    monkeypatch.setattr(pt, "keypoint_loss", stop_after_three)
    with pytest.raises(KeyboardInterrupt):
        train_pose_encoder(tmp_path / "b.pt", data, cfg=cfg, model_cfg=TINY, device="cpu", progress=False,
                           keep="last")
    monkeypatch.setattr(pt, "keypoint_loss", original)
    train_pose_encoder(tmp_path / "b.pt", data, cfg=cfg, model_cfg=TINY, device="cpu", progress=False,
                       resume=True, keep="last")
    wa, wb = (torch.load(p, weights_only=True)["state_dict"] for p in (tmp_path / "a.pt", tmp_path / "b.pt"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_mismatched_sizes_are_refused(data, trained):
    enc = load_encoder(trained[0])
    with pytest.raises(ValueError, match="64 px frames, got"):
        enc.encode(pixels=np.zeros((2, 96, 96, 3), np.uint8))
    with pytest.raises(ValueError, match="96 px"):
        TrainingFrames(data, 96, TINY_TRAIN)
    with pytest.raises(ValueError, match="reads pixels"):
        enc.encode(state=np.zeros((2, 7), np.float32))


def test_cli_trains_reports_and_encodes(data, tmp_path, capsys):
    out = tmp_path / "enc.pt"
    assert main(["train-encoder", "--kind", "pose", "--data", str(data), "--out", str(out), "--steps", "4",
                 "--batch-size", "8", "--val-every", "4", "--device", "cpu"]) == 0
    js = tmp_path / "r.json"
    assert main(["encoder-report", "--checkpoint", str(out), "--data", str(data), "--frames", "16",
                 "--readout-frames", "100", "--ruler-bases", "2", "--ruler-png", str(tmp_path / "ruler.png"),
                 "--png", str(tmp_path / "r.png"), "--json", str(js)]) == 0
    rep = json.loads(js.read_text())
    assert {"fg_ari", "slot_order_consistency", "pose_block_px", "readout_block_px",
            "ruler_block_rotation_spearman"} <= set(rep)
    assert rep["encoder_kind"] == "pose_encoder"
    assert (tmp_path / "ruler.png").stat().st_size > 0 and (tmp_path / "r.png").stat().st_size > 0
    capsys.readouterr()
    assert main(["encode", "--data", str(data), "--checkpoint", str(out), "--device", "cpu", "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert "slot cache" in captured.out and "encode train" not in captured.err  # no bar with --no-progress


def test_ruler_of_exact_pose_slots_is_perfect_on_single_moves():
    enc = PoseSlotEncoder()

    class ExactPoses:
        kind = "exact"

        def encode(self, pixels=None, state=None):
            return enc.slots_from_poses(torch.as_tensor(state))

    res = ruler_sweeps(ExactPoses(), n_bases=3, moves_per_base=10)
    for sweep in ("block_translation", "block_rotation", "agent_translation"):
        assert res[f"ruler_{sweep}_spearman"] == pytest.approx(1.0)
    assert 0.8 < res["ruler_block_mixed_spearman"] < 1.0


def test_encode_refuses_a_dataset_of_another_size_before_writing(trained, tmp_path):
    write_random_frames(tmp_path / "d96", n_train=4, n_val=2, seed=0, size=96)
    enc = load_encoder(trained[0])
    from wag_plan.encoders import encode_dataset
    with pytest.raises(ValueError, match="96 px frames but the encoder reads 64 px"):
        encode_dataset(tmp_path / "d96", enc, progress=False)
    assert not (tmp_path / "d96" / "slots").exists()


def test_the_latent_cost_reads_pose_slots_as_the_squared_pose_error():
    from types import SimpleNamespace

    from wag_plan.evaluation.world_model.costs import LatentCost
    from wag_plan.evaluation.world_model.latent_model import EncoderPredictorModel
    from wag_plan.model.normalization import NormStats

    enc = PoseSlotEncoder()
    a, b = (enc.slots_from_poses(p) for p in POSE_PAIR)
    assert metric_slot_cost(enc, a, b) == pytest.approx(POSE_PAIR_SQUARED_ERROR, rel=1e-4)
    # The slot encoders keep the protocol's plain MSE.
    stats = NormStats(action_mean=(0.0,) * 10, action_std=(1.0,) * 10, proprio_mean=(0.0,) * 4,
                      proprio_std=(1.0,) * 4, slot_mean=(0.0,) * 512, slot_std=0.37)
    cfg = SimpleNamespace(history_len=3, frameskip=5, action_dim=10, n_slots=4, slot_dim=128)
    slot_model = EncoderPredictorModel(SimpleNamespace(n_slots=4, slot_dim=128), SimpleNamespace(config=cfg),
                                       stats, torch.device("cpu"))
    assert slot_model.slot_cost_scale == 1.0
    with pytest.raises(ValueError, match="slot_scale"):
        LatentCost(slot_scale=0.0)
