"""Decomposition metrics against ground-truth object masks (numpy only).

    fg-ARI:   adjusted Rand index over the foreground pixels (goal zone, block, agent;
              background and walls excluded), averaged over frames.
    IoU:      per object, the IoU of its mask with the best-matching slot's mask
              (hard argmax over slots), averaged over frames where the object is visible.
    order:    an object's *usual* slot is the slot that most often best-matches it;
              slot-order consistency is the fraction of frames in which every visible
              object is held by its usual slot (planning needs a fixed order).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from wag_plan.encoders.protocol import SLOT_NAMES

FOREGROUND_IDS: tuple[int, ...] = (1, 2, 3)   # goal zone, block, agent


def _comb2(x: np.ndarray) -> float:
    x = x.astype(np.float64)
    return float((x * (x - 1.0) / 2.0).sum())


def adjusted_rand_index(true: np.ndarray, pred: np.ndarray) -> float:
    """ARI between two labelings of the same points (any integer labels, shape (n,)).

    Degenerate case (both labelings a single cluster, or no pairs at all): 1.0 when the two
    partitions are identical, else 0.0 -- the chance correction is undefined there.
    """
    true = np.asarray(true).ravel()
    pred = np.asarray(pred).ravel()
    if true.shape != pred.shape:
        raise ValueError(f"labelings differ in size: {true.shape} vs {pred.shape}")
    n = true.size
    if n < 2:
        return 1.0
    _, t = np.unique(true, return_inverse=True)
    _, p = np.unique(pred, return_inverse=True)
    table = np.bincount(t * (p.max() + 1) + p, minlength=(t.max() + 1) * (p.max() + 1))
    table = table.reshape(t.max() + 1, p.max() + 1)
    index = _comb2(table)
    a, b = _comb2(table.sum(1)), _comb2(table.sum(0))
    expected = a * b / (n * (n - 1) / 2.0)
    max_index = (a + b) / 2.0
    if max_index == expected:
        # Identical partitions <=> every row and column of the table has one non-zero cell.
        nz = table > 0
        return 1.0 if (nz.sum(0) <= 1).all() and (nz.sum(1) <= 1).all() else 0.0
    return (index - expected) / (max_index - expected)


def foreground_ari(true_masks: np.ndarray, pred_labels: np.ndarray) -> np.ndarray:
    """true_masks, pred_labels: (B, H, W) int -> (B,) fg-ARI (nan where no foreground pixel)."""
    out = np.full(len(true_masks), np.nan)
    for i, (t, p) in enumerate(zip(true_masks, pred_labels)):
        fg = t > 0
        if fg.sum() >= 2:
            out[i] = adjusted_rand_index(t[fg], p[fg])
    return out


def best_slot_iou(true_masks: np.ndarray, pred_labels: np.ndarray, n_slots: int,
                  object_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the best IoU of object ``object_id`` with any slot, and that slot.

    Returns (iou (B,), slot (B,) int); both nan / -1 where the object is not visible.
    """
    obj = true_masks == object_id                                        # (B, H, W)
    slots = pred_labels[:, None] == np.arange(n_slots)[None, :, None, None]   # (B, S, H, W)
    inter = (obj[:, None] & slots).sum((2, 3))
    union = (obj[:, None] | slots).sum((2, 3))
    iou = inter / np.maximum(union, 1)
    visible = obj.any((1, 2))
    best = np.where(visible, iou.argmax(1), -1)
    return np.where(visible, iou.max(1), np.nan), best


def decomposition_metrics(true_masks: np.ndarray, slot_masks: np.ndarray) -> dict[str, Any]:
    """true_masks (B, H, W) object ids; slot_masks (B, S, H, W) soft masks or (B, H, W) slot labels.

    Returns fg_ari, iou_<object>, usual_slot_<object>, consistency_<object>,
    slot_order_consistency, distinct_usual_slots and, for the fixed supervised assignment
    (slot k = object k), fixed_assignment (usual slots equal the object ids).
    """
    true_masks = np.asarray(true_masks)
    if slot_masks.ndim == 4:
        n_slots = slot_masks.shape[1]
        pred = np.asarray(slot_masks).argmax(1)
    else:
        pred = np.asarray(slot_masks)
        n_slots = int(max(pred.max() + 1, len(SLOT_NAMES)))
    res: dict[str, Any] = {"n_frames": int(len(true_masks)),
                           "fg_ari": float(np.nanmean(foreground_ari(true_masks, pred)))}
    held = np.ones(len(true_masks), dtype=bool)
    usual: dict[str, int] = {}
    for oid in FOREGROUND_IDS:
        name = SLOT_NAMES[oid]
        iou, best = best_slot_iou(true_masks, pred, n_slots, oid)
        vis = best >= 0
        res[f"iou_{name}"] = float(np.nanmean(iou)) if vis.any() else float("nan")
        if vis.any():
            u = int(np.bincount(best[vis], minlength=n_slots).argmax())
            usual[name] = u
            res[f"usual_slot_{name}"] = u
            res[f"consistency_{name}"] = float((best[vis] == u).mean())
            held &= ~vis | (best == u)
    res["slot_order_consistency"] = float(held.mean())
    res["distinct_usual_slots"] = len(set(usual.values())) == len(usual)
    res["fixed_assignment"] = all(usual.get(SLOT_NAMES[o]) == o for o in FOREGROUND_IDS)
    return res


def validation_score(m: dict[str, Any]) -> float:
    """One number to keep the best checkpoint by: mean of the four target metrics.

    Slots that share one usual slot between objects score 0 on consistency, whatever the frame count.
    """
    consistency = m["slot_order_consistency"] if m.get("distinct_usual_slots", False) else 0.0
    parts = [m["fg_ari"], m.get("iou_agent", 0.0), m.get("iou_block", 0.0), consistency]
    return float(np.mean([0.0 if np.isnan(p) else p for p in parts]))
