"""`wag-plan lab probe-predictor`: does a trained predictor's rollout follow the actions it is given?

On held-out windows (T_h history frames, then T_p future frames, all from the
dataset and its slot cache), the predictor is rolled out twice: with the
recorded action blocks and with the blocks of other windows (a fixed
permutation). Per token it reports

  pred_mse:      prediction vs the recorded future (both in the predictor's normalised space),
  copy_mse:      the last history frame held still vs the recorded future (the
                 baseline a dynamics model must beat),
  action_effect: MSE between the two rollouts (0 = the actions are ignored).

A planner can only steer what responds to the actions, so a slot whose
action_effect is 0 gives the latent cost nothing to optimise.

Poses, in pixels: a ridge readout (``PoseReadout``) fitted on the train split
maps one frame's tokens to agent and block poses; on the held-out windows'
last future frame it reports the median agent / block error (px), the block
angle error (rad) and the fraction the success criterion would accept, read
from the TRUE slots (the encoder's precision, a floor for planning), the
predicted ones and the copied last history frame; ``poses_by_step`` holds the
same at every future step (how fast the prediction falls behind). ``predicted_at_start``: the
same rollout from the history an evaluation episode's first plan sees (T_h - 1 frames lost to the
start: the first frame repeated, zero actions; ``wag_plan.lab.start_history``).
``rollout_loss_by_step``: the training objective's L_futu (slots' MSE + proprio weight x the
proprio's, normalised) of each rollout at each predicted block; their mean over the blocks is the
log's val_rollout on these windows.

Graph (WaG only): which tokens each token hears. For every receiving token,
the share of (window, step) pairs in which each other token is among its
graph neighbours, separately over the observed history and the predicted
steps of the recorded-action rollout. The block can only learn how a push
moves it if the agent (or proprio) reaches it through an edge.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wag_plan.atomic_io import write_json_atomic
from wag_plan.device import apply_threads
from wag_plan.encoders.protocol import SLOT_NAMES
from wag_plan.model.graph import Graph, GraphConstructor


class GraphRecorder:
    """Wraps a graph constructor and keeps, per call, how often each sender is a receiver's neighbour.

    ``calls``: one (n_nodes, n_nodes) array a call, entry [i, j] = the share of the batch in
    which j is in N(i).
    """

    def __init__(self, base: GraphConstructor) -> None:
        self.base = base
        self.calls: list[np.ndarray] = []

    def __call__(self, nodes: torch.Tensor) -> Graph:
        graph = self.base(nodes)
        member = graph.membership().reshape(-1, graph.n_nodes, graph.n_nodes).double()
        self.calls.append(member.mean(0).numpy())
        return graph


def neighbour_shares(model: torch.nn.Module, history: tuple[torch.Tensor, ...], future_actions: torch.Tensor,
                     token_names: tuple[str, ...]) -> dict[str, dict[str, dict[str, float]]]:
    """``{phase: {receiver: {sender: share}}}`` over one WaG rollout's graphs; phase "history"
    (the T_h - 1 observed steps the encoder reads) or "future" (the predicted steps).

    The recorder replaces the graph constructor that the transition encoder and
    the memory predictor share for one ``predict_chunk`` call, then is removed.
    The history's graphs are built first, so the first T_h - 1 calls are theirs.
    """
    base = model.graph_constructor
    recorder = GraphRecorder(base)
    future_predictor = model.future_predictor
    shares_future_graph = getattr(future_predictor, "graph_constructor", None) is base
    model.graph_constructor = recorder
    if shares_future_graph:
        future_predictor.graph_constructor = recorder
    try:
        model.predict_chunk(*history, future_actions)
    finally:
        model.graph_constructor = base
        if shares_future_graph:
            future_predictor.graph_constructor = base
    n_history = model.config.history_len - 1
    n_memory = len(token_names) - 1  # the action token receives nothing
    phases = {"history": recorder.calls[:n_history], "future": recorder.calls[n_history:]}
    return {phase: {token_names[i]: {token_names[j]: float(np.mean([c[i, j] for c in calls]))
                                     for j in range(len(token_names)) if j != i}
                    for i in range(n_memory)}
            for phase, calls in phases.items() if calls}


@torch.inference_mode()
def probe_predictor(predictor_path: Path, data_dir: Path, windows: int = 512, seed: int = 0,
                    split: str = "val", readout_frames: int = 40_000, readout_ridge: float = 1.0) -> dict[str, Any]:
    """The table above as a dict: ``{token: {pred_mse, copy_mse, action_effect}}`` plus counts."""
    from wag_plan.model import load_predictor
    from wag_plan.model.rollout import future_loss
    from wag_plan.encoders.pose_readout import errors_by_step, fit_frame_readout, future_states
    from wag_plan.training.data import SplitWindows, open_slot_cache
    from wag_plan.lab.start_history import pad_history

    loaded = load_predictor(predictor_path)
    model, cfg = loaded.predictor.eval(), loaded.predictor.config
    slots = open_slot_cache(data_dir, loaded.encoder_hash, cfg.n_slots, cfg.slot_dim)
    split_windows = SplitWindows(data_dir, split, slots[split], cfg.history_len + cfg.pred_len, cfg.frameskip,
                                 loaded.stats)
    rng = np.random.default_rng(seed)
    n = min(windows, len(split_windows))
    window_ids = np.sort(rng.choice(len(split_windows), n, replace=False))
    batch = split_windows.batch(window_ids)
    th = cfg.history_len
    *history, future_actions = batch.rollout_inputs(th)
    permutation = torch.from_numpy(rng.permutation(n))
    recorded = model.rollout(*history, future_actions)
    shuffled = model.rollout(*history, future_actions[permutation])
    # The history of an evaluation episode's first plan: T_h - 1 frames lost to the episode's start.
    zero_block = torch.from_numpy(loaded.stats.normalize_actions(np.zeros(cfg.action_dim, dtype=np.float32)))
    from_start = pad_history(batch, torch.full((n,), th - 1), zero_block)
    at_start = model.rollout(*from_start.rollout_inputs(th))  # the future blocks are the recorded ones
    true_slots, true_proprio = batch.slots[:, th:], batch.proprio[:, th:]
    copy_slots = batch.slots[:, th - 1:th].expand_as(true_slots)
    copy_proprio = batch.proprio[:, th - 1:th].expand_as(true_proprio)

    def mse(a: torch.Tensor, b: torch.Tensor) -> float:
        return float(((a - b) ** 2).mean())

    names = SLOT_NAMES if cfg.n_slots == len(SLOT_NAMES) else tuple(f"slot_{k}" for k in range(cfg.n_slots))
    tokens: dict[str, dict[str, float]] = {}
    for k, name in enumerate(names):
        tokens[name] = {"pred_mse": mse(recorded.slots[:, :, k], true_slots[:, :, k]),
                        "copy_mse": mse(copy_slots[:, :, k], true_slots[:, :, k]),
                        "action_effect": mse(recorded.slots[:, :, k], shuffled.slots[:, :, k])}
    tokens["proprio"] = {"pred_mse": mse(recorded.proprio, true_proprio), "copy_mse": mse(copy_proprio, true_proprio),
                         "action_effect": mse(recorded.proprio, shuffled.proprio)}

    def loss_by_step(pred_slots: torch.Tensor, pred_proprio: torch.Tensor) -> list[float]:
        return [float(future_loss(pred_slots[:, k], pred_proprio[:, k], true_slots[:, k], true_proprio[:, k],
                                  cfg.proprio_loss_weight)) for k in range(true_slots.shape[1])]

    losses = {"predicted": loss_by_step(recorded.slots, recorded.proprio),
              "predicted_at_start": loss_by_step(at_start.slots, at_start.proprio),
              "copy": loss_by_step(copy_slots, copy_proprio)}

    # Poses in pixels, through a readout fitted on the train split.
    readout, n_readout = fit_frame_readout(Path(data_dir), slots["train"], loaded.stats, readout_frames, rng,
                                           readout_ridge)
    states = future_states(Path(data_dir), split, split_windows.starts[window_ids], th, cfg.pred_len, cfg.frameskip)
    sources = {"encoder": (true_slots, true_proprio), "predicted": (recorded.slots, recorded.proprio),
               "copy": (copy_slots, copy_proprio), "predicted_at_start": (at_start.slots, at_start.proprio)}
    # by_step[name][k]: the errors k + 1 blocks ahead; the planner's cost reads the last (or the best) step.
    by_step = {name: errors_by_step(readout, s_.numpy(), p_.numpy(), states) for name, (s_, p_) in sources.items()}
    poses = {name: rows[-1] for name, rows in by_step.items()}
    result = {"predictor": str(predictor_path), "data": str(data_dir), "split": split, "windows": n, "seed": seed,
              "config": cfg.to_dict(), "tokens": tokens, "rollout_loss_by_step": losses, "readout_frames": n_readout,
              "poses_at_last_step": poses, "poses_by_step": by_step}
    if cfg.to_dict()["predictor"] == "wag":
        result["neighbour_shares"] = neighbour_shares(model, tuple(history), future_actions,
                                                      (*names, "proprio", "action"))
    return result


def _run(args: argparse.Namespace) -> int:
    apply_threads(args.threads)
    result = probe_predictor(args.predictor, args.data, args.windows, args.seed, args.split, args.readout_frames,
                             args.readout_ridge)
    print(f"{'token':12s} {'pred_mse':>10s} {'copy_mse':>10s} {'action_effect':>14s}")
    for name, row in result["tokens"].items():
        print(f"{name:12s} {row['pred_mse']:10.5f} {row['copy_mse']:10.5f} {row['action_effect']:14.5f}")
    if args.json:
        write_json_atomic(args.json, result)
    steps = result["config"]["pred_len"]
    print(f"poses read out {steps} steps ahead ({result['readout_frames']} train frames fitted; median errors):")
    print(f"{'from':10s} {'agent px':>9s} {'block px':>9s} {'angle rad':>10s} {'within success':>15s}")
    for name, row in result["poses_at_last_step"].items():
        print(f"{name:10s} {row['agent_px']:9.1f} {row['block_px']:9.1f} {row['angle_rad']:10.3f} "
              f"{row['within_success']:15.1%}")
    print("the block read out k blocks ahead (median px; predicted / copied last frame / encoder):")
    by_step = result["poses_by_step"]
    for k in range(steps):
        print(f"  k = {k + 1}: {by_step['predicted'][k]['block_px']:6.1f} / {by_step['copy'][k]['block_px']:6.1f} / "
              f"{by_step['encoder'][k]['block_px']:6.1f} px, within success "
              f"{by_step['predicted'][k]['within_success']:.1%} / {by_step['copy'][k]['within_success']:.1%} / "
              f"{by_step['encoder'][k]['within_success']:.1%}")
    losses = result["rollout_loss_by_step"]
    print("rollout loss k blocks ahead (L_futu; predicted / from an episode start's history / copied last frame): "
          + ", ".join(f"k = {k + 1}: {losses['predicted'][k]:.5f} / {losses['predicted_at_start'][k]:.5f} / "
                      f"{losses['copy'][k]:.5f}" for k in range(steps)))
    if steps and result["config"]["history_len"] > 1:
        row = by_step["predicted_at_start"]
        print("the block k blocks ahead from an episode start's history (the first frame repeated, zero actions; "
              "median px): " + ", ".join(f"k = {k + 1}: {row[k]['block_px']:.1f}" for k in range(steps)))
    for phase, receivers in result.get("neighbour_shares", {}).items():
        names = list(receivers) + ["action"]
        print(f"share of {phase} steps in which the column token is a neighbour of the row token:")
        print(f"{'':12s}" + "".join(f"{n:>11s}" for n in names))
        for receiver, row in receivers.items():
            print(f"{receiver:12s}" + "".join(f"{'-' if n == receiver else format(row[n], '.1%'):>11s}"
                                              for n in names))
    ignored = [n for n, r in result["tokens"].items() if r["action_effect"] < 1e-8 and n != "background"]
    print(f"probe: {result['windows']} {args.split} windows; tokens that ignore the actions: "
          f"{', '.join(ignored) if ignored else 'none'}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("probe-predictor", help="does the predictor's rollout follow its actions?",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--predictor", type=Path, required=True, help="a predictor checkpoint (best.pt, wag.pt)")
    p.add_argument("--data", type=Path, required=True, help="the dataset with the slot cache it was trained on")
    p.add_argument("--windows", type=int, default=512)
    p.add_argument("--split", default="val")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--readout-frames", type=int, default=40_000, help="train frames the pose readout is fitted on")
    p.add_argument("--readout-ridge", type=float, default=1.0, help="the readout's ridge penalty")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=Path, help="also write the result here")
    p.set_defaults(func=_run)


