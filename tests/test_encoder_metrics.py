"""Decomposition metrics on hand-made masks."""

import numpy as np
import pytest

from wag_plan.encoders.metrics import adjusted_rand_index, decomposition_metrics, validation_score


def _scene(n: int = 12, size: int = 16, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    masks = np.zeros((n, size, size), np.uint8)
    masks[:, 2:6, 2:6] = 1                                # goal zone, fixed
    for i in range(n):
        bx, by = rng.integers(7, 11, 2)
        masks[i, by:by + 4, bx:bx + 5] = 2               # block
        ax, ay = rng.integers(0, 14, 2)
        masks[i, ay:ay + 2, ax:ax + 2] = 3               # agent on top
    return masks


def test_ari_known_values():
    a = np.array([0, 0, 1, 1, 2, 2])
    assert adjusted_rand_index(a, a) == pytest.approx(1.0)
    assert adjusted_rand_index(a, (a + 1) % 3) == pytest.approx(1.0)  # relabelling does not matter
    # Textbook value: ARI([0,0,0,1,1,1], [0,0,1,1,2,2]) = 0.2424...
    assert adjusted_rand_index([0, 0, 0, 1, 1, 1], [0, 0, 1, 1, 2, 2]) == pytest.approx(0.24242424, abs=1e-6)
    assert adjusted_rand_index([1, 1, 1], [5, 5, 5]) == 1.0
    assert adjusted_rand_index([1, 1, 2], [5, 5, 5]) < 0.5


def test_perfect_masks_score_one():
    masks = _scene()
    one_hot = (masks[:, None] == np.arange(4)[None, :, None, None]).astype(np.float32)
    m = decomposition_metrics(masks, one_hot)
    assert m["fg_ari"] == pytest.approx(1.0)
    assert m["iou_agent"] == pytest.approx(1.0) and m["iou_block"] == pytest.approx(1.0)
    assert m["slot_order_consistency"] == 1.0 and m["fixed_assignment"] and m["distinct_usual_slots"]
    assert validation_score(m) == pytest.approx(1.0)
    # A fixed permutation of the slots keeps ARI, IoU and consistency, but not the fixed assignment.
    perm = decomposition_metrics(masks, one_hot[:, [0, 3, 1, 2]])
    assert perm["fg_ari"] == pytest.approx(1.0) and perm["slot_order_consistency"] == 1.0
    assert not perm["fixed_assignment"]


def test_shuffled_labels_score_lower():
    masks = _scene()
    rng = np.random.default_rng(1)
    noisy = rng.permutation(masks.reshape(-1)).reshape(masks.shape)    # labels shuffled across pixels
    m = decomposition_metrics(masks, noisy)
    assert m["fg_ari"] < 0.2 and m["iou_agent"] < 0.5 and m["iou_block"] < 0.5
    # Per-frame random slot order: perfect masks, but consistency drops.
    swapped = masks.copy()
    odd = np.arange(len(masks)) % 3 == 0
    swapped[odd] = np.array([0, 1, 3, 2], np.uint8)[masks[odd]]          # agent <-> block in a third of the frames
    s = decomposition_metrics(masks, swapped)
    assert s["fg_ari"] == pytest.approx(1.0) and s["slot_order_consistency"] == pytest.approx(2 / 3)
    # Everything in one slot: ARI 0 on the foreground.
    merged = decomposition_metrics(masks, np.where(masks > 0, 1, 0))
    assert merged["fg_ari"] == pytest.approx(0.0) and not merged["distinct_usual_slots"]
