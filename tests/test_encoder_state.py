"""The state encoder: shapes, determinism, tokens move with (and only with) their object."""

import numpy as np
import pytest
import torch

from wag_plan.atomic_io import save_torch_atomic
from wag_plan.encoders import ObjectEncoder, StateEncoder, load_encoder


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
    # Goal zone and block share one pose embedding: a block on the goal pose has the goal's token.
    on_goal = s[:1].copy()
    on_goal[0, 2:5] = (256.0, 256.0, np.pi / 4)
    tok = enc.encode(state=on_goal)
    assert torch.allclose(tok[0, 1], tok[0, 2], atol=1e-5)
