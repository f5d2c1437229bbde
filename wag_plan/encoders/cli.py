"""Sub-commands ``train-encoder``, ``encoder-report`` and ``encode``."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import torch

from wag_plan.atomic_io import save_torch_atomic, write_json_atomic


def _threads(args: argparse.Namespace) -> None:
    if getattr(args, "threads", None):
        torch.set_num_threads(args.threads)


def _train(args: argparse.Namespace) -> int:
    _threads(args)
    if args.kind == "state":
        from wag_plan.encoders.state_encoder import StateEncoder, StateEncoderConfig
        enc = StateEncoder(StateEncoderConfig(embedding_seed=args.seed))
        save_torch_atomic(args.out, enc.checkpoint({"objective": "state"}))
        print(f"wrote state encoder {args.out} (hash {enc.encoder_hash()}); it has nothing to train")
        return 0
    if args.kind == "pose":
        return _train_pose(args)
    from wag_plan.encoders.training import TrainConfig, train_slot_encoder
    if args.steps is None and args.minutes is None:
        raise ValueError("give --minutes and/or --steps")
    cfg = TrainConfig(seed=args.seed)
    if args.batch_size:
        cfg = replace(cfg, batch_size=args.batch_size)
    if args.val_every:
        cfg = replace(cfg, val_every=args.val_every)
    info = train_slot_encoder(args.data, args.out, objective=args.kind, steps=args.steps, minutes=args.minutes,
                              cfg=cfg, resume=args.resume, device=args.device, keep=args.keep)
    v = info["val"]
    print(f"{args.keep} checkpoint {args.out}: step {info['step']} ({info['train_s'] / 60:.1f} min) "
          f"decoder masks: fg_ari {v['fg_ari']:.3f} iou agent {v['iou_agent']:.3f} block {v['iou_block']:.3f} "
          f"order {v['slot_order_consistency']:.3f}; trained {info['total_steps']} steps in all")
    return 0


def _train_pose(args: argparse.Namespace) -> int:
    from wag_plan.encoders.pose_encoder import PoseEncoderConfig
    from wag_plan.encoders.pose_training import PoseTrainConfig, train_pose_encoder
    given = {name: getattr(args, name) for name in ("steps", "batch_size", "val_every") if getattr(args, name)}
    cfg = PoseTrainConfig(seed=args.seed, **given)
    info = train_pose_encoder(args.out, args.data, minutes=args.minutes, cfg=cfg,
                              model_cfg=PoseEncoderConfig(image_size=args.image_size), resume=args.resume,
                              device=args.device, keep=args.keep)
    e = info["val"]["val" if "val" in info["val"] else "random"]
    print(f"{args.keep} checkpoint {args.out}: step {info['step']} ({info['train_s'] / 60:.1f} min) pose errors: "
          f"agent {e['agent_px']:.2f} px, block {e['block_px']:.2f} px / {e['angle_rad']:.4f} rad, "
          f"{100 * e['within_success']:.1f}% within success; trained {info['total_steps']} steps in all")
    return 0


def _report(args: argparse.Namespace) -> int:
    _threads(args)
    from wag_plan.encoders.loading import load_encoder
    from wag_plan.encoders.report import report
    encoder = load_encoder(args.checkpoint)
    res = report(encoder, args.data, n_frames=args.frames, png=args.png, readout_frames=args.readout_frames)
    if args.ruler_bases:
        from wag_plan.encoders.ruler import ruler_sweeps
        size = getattr(getattr(encoder, "config", None), "image_size", 64)
        res.update(ruler_sweeps(encoder, n_bases=args.ruler_bases, image_size=size, png=args.ruler_png))
    for k, v in res.items():
        print(f"  {k:28s} {v:.4f}" if isinstance(v, float) else f"  {k:28s} {v}")
    if args.json:
        write_json_atomic(args.json, res)
    if args.png and "fg_ari" in res:
        print(f"wrote {args.png}: rows = frames; columns = input, recon, truth, attention argmax, "
              "decoder argmax, decoder alpha of slot 0..3")
    return 0


def _encode(args: argparse.Namespace) -> int:
    _threads(args)
    from wag_plan.encoders.loading import load_encoder
    from wag_plan.encoders.slot_cache import encode_dataset
    from wag_plan.device import resolve_device
    enc = load_encoder(args.checkpoint, device=resolve_device(args.device))
    t = time.monotonic()
    root = encode_dataset(args.data, enc, batch_size=args.batch_size, progress=args.progress)
    meta = json.loads((root / "meta.json").read_text())
    n = sum(meta["rows"].values())
    print(f"slot cache {root} ({n} frames, encoder {meta['encoder_hash']}) ready in {time.monotonic() - t:.1f} s")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("train-encoder", help="train the object-centric slot encoder (or write the state one)")
    p.add_argument("--data", required=False, help="dataset folder (docs/FORMATS.md); not needed for --kind state")
    p.add_argument("--out", required=True, help="checkpoint to write (see --keep)")
    p.add_argument("--keep", choices=("best", "last"), default="best",
                   help="write the best-validation-score weights (default) or the latest ones to --out")
    p.add_argument("--kind", choices=("pose", "supervised", "unsupervised", "state"), default="pose",
                   help="pose (default, the shipped encoder): keypoint slots that hold the objects' poses, "
                        "supervised by the simulator's poses; supervised: Slot Attention supervised by the "
                        "renderer's masks (shipped until 2026-12-24); unsupervised: Slot Attention from "
                        "reconstruction alone; state: tokens from the simulator state (an ablation)")
    p.add_argument("--image-size", type=int, default=64, help="frame size the pose encoder reads (--kind pose "
                   "without --data; with --data it must match the dataset's)")
    p.add_argument("--minutes", type=float,
                   help="wall-clock training budget of the run in total: with --resume, the time the saved "
                        "state already trained counts (0 with --resume --keep last writes the state's latest "
                        "weights without training; with --keep best, OUT already holds the best)")
    p.add_argument("--steps", type=int, help="total number of training steps (--kind pose: the length of its "
                   "cosine schedule, default 12000)")
    p.add_argument("--batch-size", type=int)
    p.add_argument("--val-every", type=int, help="steps between validations (default 250)")
    p.add_argument("--resume", action="store_true", help="continue from OUT.state.pt")
    p.add_argument("--device", choices=("cpu", "cuda", "auto"), default="auto")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.set_defaults(func=_train_checked)

    p = subparsers.add_parser("encoder-report", help="decomposition metrics and a PNG of an encoder")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", help="dataset folder (val split); default: random poses")
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--readout-frames", type=int, default=0,
                   help="also fit a ridge pose readout from the slots on this many train frames (0: off)")
    p.add_argument("--ruler-bases", type=int, default=0,
                   help="also rank slot distance against pose distance over controlled moves from this many "
                        "random base states (the ruler sweeps; 0: off)")
    p.add_argument("--ruler-png", help="with --ruler-bases: a scatter plot of the sweeps")
    p.add_argument("--png")
    p.add_argument("--json")
    p.add_argument("--threads", type=int)
    p.set_defaults(func=_report)

    p = subparsers.add_parser("encode", help="cache the slots of every frame of a dataset")
    p.add_argument("--data", required=True, help="dataset folder; the cache goes to DATA/slots/<encoder hash>/")
    p.add_argument("--checkpoint", required=True, help="encoder.pt (train-encoder's)")
    p.add_argument("--batch-size", type=int, default=512, help="frames a forward pass (default 512)")
    p.add_argument("--device", choices=("cpu", "cuda", "auto"), default="auto")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    p.set_defaults(func=_encode)


def _train_checked(args: argparse.Namespace) -> int:
    if args.kind in ("supervised", "unsupervised") and not args.data:
        raise ValueError(f"--data is required to train a --kind {args.kind} slot encoder")
    return _train(args)
