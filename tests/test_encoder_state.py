"""The state encoder: shapes, determinism, tokens move with (and only with) their object, slot
distance = pose distance in success units, the pose encoder's slots for the same poses."""

import math

import numpy as np
import pytest
import torch

from wag_plan.atomic_io import save_torch_atomic
from wag_plan.encoders import ObjectEncoder, StateEncoder, load_encoder
from helpers_eval import POSE_PAIR, POSE_PAIR_SQUARED_ERROR, metric_slot_cost


def _states(n=5, seed=0):
    rng = np.random.default_rng(seed)
    s = np.zeros((n, 7), np.float32)
    s[:, :4] = rng.uniform(60, 450, (n, 4))
    s[:, 4] = rng.uniform(0, 6.28, n)
    return s


def test_shapes_determinism_and_roundtrip(tmp_path):
    enc = StateEncoder()
    assert isinstance(enc, ObjectEncoder)
    s = _states()
    a = enc.encode(state=s)
    assert a.shape == (5, 4, 128) and a.dtype == torch.float32
    assert torch.equal(a, StateEncoder().encode(state=torch.as_tensor(s)))
    save_torch_atomic(tmp_path / "state.pt", enc.checkpoint())
    loaded = load_encoder(tmp_path / "state.pt")
    assert isinstance(loaded, StateEncoder) and loaded.encoder_hash() == enc.encoder_hash()
    assert torch.equal(loaded.encode(state=s), a)
    with pytest.raises(ValueError):
        enc.encode(pixels=np.zeros((1, 64, 64, 3), np.uint8))


@pytest.mark.parametrize("column,moved_slot", [(0, 3), (1, 3), (2, 2), (3, 2), (4, 2)])
def test_tokens_change_iff_object_moves(column, moved_slot):
    enc = StateEncoder()
    s = _states()
    t = s.copy()
    t[:, column] += 3.0 if column < 4 else 0.1
    t[:, 5:] += 7.0  # velocities are not pose: no token moves
    a, b = enc.encode(state=s), enc.encode(state=t)
    change = (a - b).abs().amax(dim=(0, 2))
    for k in range(4):
        assert (change[k] > 1e-3) == (k == moved_slot), (k, change)
    # Goal zone and block share one layout: a block on the goal pose holds the goal's pose features.
    on_goal = s[:1].copy()
    on_goal[0, 2:5] = (256.0, 256.0, np.pi / 4)
    tok = enc.encode(state=on_goal)
    features = enc.embedding[:, :4]
    assert torch.allclose(tok[0, 1] @ features, tok[0, 2] @ features, atol=1e-5)


def test_slot_distance_is_the_pose_distance_in_success_units():
    """Squared slot distance = |d agent|^2 / 20^2 + |d block|^2 / 20^2 + (2 sin(da / 2) / (pi/9))^2,
    the same slots as the pose encoder's for the same poses, and the poses read back exactly."""
    from wag_plan.encoders.pose_encoder import PoseSlotEncoder

    enc = StateEncoder()
    a = torch.tensor([[100.0, 120.0, 300.0, 250.0, 0.3, 5.0, -2.0]])
    b = torch.tensor([[130.0, 80.0, 310.0, 230.0, 2.9, 0.0, 0.0]])
    sa, sb = enc.encode(state=a), enc.encode(state=b)
    expected = (30 ** 2 + 40 ** 2 + 10 ** 2 + 20 ** 2) / 400 + (2 * (9 / math.pi) * math.sin(2.6 / 2)) ** 2
    assert float((sa - sb).square().sum()) == pytest.approx(expected, rel=1e-5)
    assert torch.allclose(sa, PoseSlotEncoder().slots_from_poses(a), atol=1e-6)
    back = enc.poses_from_slots(sb)
    assert torch.allclose(back[0, :4], b[0, :4], atol=1e-3) and float(back[0, 4]) == pytest.approx(2.9, abs=1e-5)
    assert enc.metric_slots


def test_the_latent_cost_on_state_tokens_is_the_squared_pose_error():
    enc = StateEncoder()
    a, b = (enc.encode(state=p) for p in POSE_PAIR)
    assert metric_slot_cost(enc, a, b, history_len=1) == pytest.approx(POSE_PAIR_SQUARED_ERROR, rel=1e-4)


def test_a_random_fourier_state_encoder_is_refused_naming_the_command(tmp_path):
    old = {"kind": "state_encoder", "config": {"n_slots": 4, "slot_dim": 128, "frequency_scale": 6.0, "seed": 0},
           "state_dict": {"w_pose": torch.zeros(4, 128)}, "info": {}}
    save_torch_atomic(tmp_path / "old.pt", old)
    with pytest.raises(ValueError, match="random Fourier.*train-encoder --kind state"):
        load_encoder(tmp_path / "old.pt")
