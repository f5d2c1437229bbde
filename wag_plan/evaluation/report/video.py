"""Episode videos: what the agent saw, where the goal is, what the model predicted, its latent graph.

Left panel: the observed frames, the goal pose overlaid (red T outline, red
agent circle), a green border from the step of success on. Right panel (models
whose encoder has a decoder): the frame the decoder draws from the PREDICTED
slots of the executed plan (predicted step k shown from env step
``plan_start + f k + 1`` to ``plan_start + f (k + 1)``; the plan's first frame
shows the decoded observation). Both panels draw the latent KNN graph of their
slots as arrows between slot centroids: the centroids of the decoder's masks,
or, for encoders without a decoder, of the ground-truth object masks (slot k =
object id k in the fixed slot order). Videos are drawn after the episode ran,
from its recorded trace; nothing here feeds back into planning.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from envs import PushTRenderer
from envs.geometry import AGENT_RADIUS, WORLD_SIZE, t_polygons
from wag_plan.atomic_io import write_png_atomic
from wag_plan.evaluation.agents.latent import clip_to_action_space
from wag_plan.evaluation.config import ProtocolConfig
from wag_plan.evaluation.loop import SeedOutcome, build_request

PANEL = 256
FPS = 10
STRIP_COLUMNS = 8  # steps shown by an episode's PNG frame strip
_SLOT_COLOURS = [(128, 128, 128), (60, 180, 75), (0, 130, 200), (230, 25, 75)]  # BGR-agnostic distinct colours


def _upscale(rgb: np.ndarray) -> np.ndarray:
    return cv2.resize(rgb, (PANEL, PANEL), interpolation=cv2.INTER_NEAREST)


def _draw_goal(img: np.ndarray, goal_state: np.ndarray) -> None:
    s = PANEL / WORLD_SIZE
    for poly in t_polygons(float(goal_state[2]), float(goal_state[3]), float(goal_state[4])):
        cv2.polylines(img, [np.round(poly * s).astype(np.int32)], True, (220, 30, 30), 1, cv2.LINE_AA)
    centre = (int(round(goal_state[0] * s)), int(round(goal_state[1] * s)))
    cv2.circle(img, centre, int(round(AGENT_RADIUS * s)), (220, 30, 30), 1, cv2.LINE_AA)


def _centroids(masks: np.ndarray) -> np.ndarray:
    """masks (S, H, W) weights -> (S, 2) centroids (x, y) in panel pixels."""
    s, h, w = masks.shape
    ys, xs = np.mgrid[0:h, 0:w]
    total = masks.reshape(s, -1).sum(1) + 1e-8
    cx = (masks * xs).reshape(s, -1).sum(1) / total
    cy = (masks * ys).reshape(s, -1).sum(1) / total
    return np.stack([(cx + 0.5) * PANEL / w, (cy + 0.5) * PANEL / h], axis=1)


def _draw_graph(img: np.ndarray, centroids: np.ndarray, neighbours: np.ndarray) -> None:
    """Arrow j -> i for every neighbour j of slot i (messages flow from j to i)."""
    for i, nbrs in enumerate(neighbours):
        for j in nbrs:
            a = tuple(int(v) for v in centroids[int(j)])
            b = tuple(int(v) for v in centroids[i])
            cv2.arrowedLine(img, a, b, (255, 160, 0), 1, cv2.LINE_AA, tipLength=0.08)
    for k, c in enumerate(centroids):
        cv2.circle(img, (int(c[0]), int(c[1])), 4, _SLOT_COLOURS[k % len(_SLOT_COLOURS)], -1, cv2.LINE_AA)


def _label(img: np.ndarray, text: str, y: int = 14, colour: tuple[int, int, int] = (0, 0, 0)) -> None:
    cv2.putText(img, text, (4, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)


def _model_views(agent: Any, outcome: SeedOutcome, i: int, protocol: ProtocolConfig, render_size: int,
                 with_target: bool) -> dict[str, Any] | None:
    """Observed/predicted slots, decoded frames and masks of episode i, or None without a latent model."""
    model = getattr(agent, "model", None)
    if model is None or not hasattr(model, "rollout"):
        return None
    tr = outcome.traces[i]
    with torch.inference_mode():
        state = np.stack(tr.state)[None].astype(np.float32) if model.observes_state else None
        observed = model.encode(np.stack(tr.pixels)[None], np.stack(tr.proprio)[None].astype(np.float32), state)
        goals = np.stack([e.goal_state for e in outcome.episodes])
        predicted = []
        for plan, t in zip(tr.plans, tr.plan_steps):
            req = build_request(outcome.traces, [i], t, protocol, outcome.goal_pixels, goals,
                                protocol.budget_steps - t, model.observes_state)
            history, hist_actions, _ = agent.encode_request(req)
            steps = plan.shape[0] // protocol.frameskip
            # Clipped into the action space as the env executed it (a policy's plan may leave it).
            executed = clip_to_action_space(plan[: steps * protocol.frameskip])
            tokens = model.normalize_actions(executed.reshape(1, steps, protocol.frameskip, 2))
            predicted.append(model.rollout(history, hist_actions, tokens).slots[0])  # (H, S, D)
        views: dict[str, Any] = {"observed": observed.slots[0], "predicted": predicted}
        views["observed_graph"] = model.slot_graph(observed.slots[0]).cpu().numpy()
        views["predicted_graph"] = [model.slot_graph(p).cpu().numpy() for p in predicted]
        if getattr(model, "can_decode", False):
            rec, masks = model.decode(observed.slots[0])
            views["observed_masks"] = masks.cpu().numpy()
            views["predicted_frames"], views["predicted_masks"] = [], []
            for p in predicted:
                rec_p, masks_p = model.decode(p)
                img = ((rec_p.clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
                views["predicted_frames"].append(img)
                views["predicted_masks"].append(masks_p.cpu().numpy())
            views["observed_frames"] = ((rec.clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8).permute(
                0, 2, 3, 1).cpu().numpy()
        else:
            renderer = PushTRenderer(render_size, with_target=with_target)
            gt = np.stack([renderer.mask(s) for s in tr.state])  # (T+1, H, W) object ids
            views["observed_masks"] = np.stack([(gt == k) for k in range(observed.slots.shape[-2])], 1).astype(float)
    return views


def _prediction_at(tr: Any, t: int, frameskip: int) -> tuple[int, int] | None:
    """(plan index, predicted step) shown at env step t; None at a plan's first frame."""
    j = max(k for k, start in enumerate(tr.plan_steps) if start <= t) if tr.plan_steps else None
    if j is None or t == tr.plan_steps[j]:
        return None
    return j, (t - tr.plan_steps[j] - 1) // frameskip


def check_video_writable(out_dir: Path) -> None:
    """Fail before any episode is planned, not after a whole seed, when OpenCV cannot write mp4v
    files into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    probe = out_dir / ".codec-check.mp4"
    writer = cv2.VideoWriter(str(probe), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (PANEL, PANEL))
    opened = writer.isOpened()
    writer.release()
    probe.unlink(missing_ok=True)
    if not opened:
        raise ValueError(f"OpenCV cannot write mp4v videos into {out_dir}; pass another --video folder or leave "
                         "--video out")


def _panels_at(t: int, tr: Any, ep: Any, views: dict[str, Any] | None, protocol: ProtocolConfig) -> list[np.ndarray]:
    """The panels of env step ``t``: the observed frame with the goal overlay, and (with a decoder)
    the decoded prediction shown at that step; each (PANEL, PANEL, 3) RGB uint8."""
    left = _upscale(tr.pixels[t]).copy()
    _draw_goal(left, ep.goal_state)
    if views is not None:
        _draw_graph(left, _centroids(views["observed_masks"][t]), views["observed_graph"][t])
    _label(left, f"step {t}/{protocol.budget_steps}")
    if tr.success_step is not None and t >= tr.success_step:
        cv2.rectangle(left, (0, 0), (PANEL - 1, PANEL - 1), (0, 200, 0), 4)
        _label(left, f"success at step {tr.success_step}", 30, (0, 140, 0))
    if views is None or "predicted_frames" not in views:
        return [left]
    at = _prediction_at(tr, t, protocol.frameskip)
    if at is None:
        right = _upscale(views["observed_frames"][t]).copy()
        cen, nbr, text = _centroids(views["observed_masks"][t]), views["observed_graph"][t], "decoded obs"
    else:
        j, k = at
        right = _upscale(views["predicted_frames"][j][k]).copy()
        cen = _centroids(views["predicted_masks"][j][k])
        nbr, text = views["predicted_graph"][j][k], f"predicted (plan {j}, step {k + 1})"
    _draw_graph(right, cen, nbr)
    _label(right, text)
    return [left, right]


def strip_steps(n_frames: int, columns: int = STRIP_COLUMNS) -> list[int]:
    """The env steps a frame strip shows: ``columns`` (fewer for a short episode) spread evenly over
    the ``n_frames`` observed frames, the first and the last included."""
    return sorted({int(round(v)) for v in np.linspace(0, n_frames - 1, min(columns, n_frames))})


def frame_strip(tr: Any, ep: Any, views: dict[str, Any] | None, protocol: ProtocolConfig,
                columns: int = STRIP_COLUMNS) -> np.ndarray:
    """(rows * PANEL, n_columns * PANEL, 3) RGB: one column per step of :func:`strip_steps`, the
    video's panels stacked (top: observed with the goal; bottom, with a decoder: imagined)."""
    cells = [np.concatenate(_panels_at(t, tr, ep, views, protocol), axis=0) for t in strip_steps(len(tr.pixels), columns)]
    return np.concatenate(cells, axis=1)


def write_videos(out_dir: Path, outcome: SeedOutcome, agent: Any, protocol: ProtocolConfig, n_episodes: int,
                 render_size: int, with_target: bool = True) -> list[Path]:
    """One mp4 (OpenCV 'mp4v') per episode for the first ``n_episodes`` of ``outcome``, each written
    to a hidden partial file and renamed when complete, so a crash leaves no truncated video; beside
    each, a PNG frame strip of the same panels (:func:`frame_strip`). Returns the mp4 paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(min(n_episodes, len(outcome.traces))):
        tr, ep = outcome.traces[i], outcome.episodes[i]
        views = _model_views(agent, outcome, i, protocol, render_size, with_target)
        n_panels = len(_panels_at(0, tr, ep, views, protocol))
        path = out_dir / f"seed{ep.seed}_episode{ep.index:03d}.mp4"
        partial = path.with_name(f".{path.stem}.partial.mp4")  # OpenCV picks the container by the suffix
        writer = cv2.VideoWriter(str(partial), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (PANEL * n_panels, PANEL))
        if not writer.isOpened():
            raise ValueError(f"OpenCV cannot write {partial} with the mp4v codec")
        complete = False
        try:
            for t in range(len(tr.pixels)):
                frame = np.concatenate(_panels_at(t, tr, ep, views, protocol), axis=1)
                writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            complete = True
        finally:
            writer.release()
            if not complete:
                partial.unlink(missing_ok=True)
        partial.replace(path)
        write_png_atomic(path.with_suffix(".png"), cv2.cvtColor(frame_strip(tr, ep, views, protocol), cv2.COLOR_RGB2BGR))
        paths.append(path)
    return paths
