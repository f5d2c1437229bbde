"""`wag-plan train`: train a WaG, C-JEPA or MLP predictor on a dataset's cached slots.

Flags map onto the frozen configs (``WagConfig`` / ``CJepaConfig`` / ``MlpConfig`` and
``TrainConfig``); a model flag left out keeps the dataclass default, so the
defaults live in one place. Data-parallel: ``torchrun --nproc_per_node N -m
wag_plan.cli train ...`` (``--batch-size`` is then the global batch).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import Any

from wag_plan.model.config import (ACTION_EDGES, ATTENTION_KINDS, BEYOND_HORIZON, GRAPH_KINDS, MASK_SCOPES, MASKING_KINDS,
                                   MEMORY_UPDATES, MESSAGE_KINDS, CJepaConfig, MlpConfig, PredictorConfig, WagConfig)
from wag_plan.training.config import LR_SCHEDULES, PRECISIONS, TrainConfig
from wag_plan.training.loop import TrainOptions, train

# flag destination -> config field, per predictor
_SHARED_MODEL_FLAGS = {"history_len": "history_len", "pred_len": "pred_len", "frameskip": "frameskip",
                       "mlp_width": "mlp_width", "mask_budget": "mask_budget", "lambda_mask": "lambda_mask",
                       "lambda_futu": "lambda_futu", "proprio_loss_weight": "proprio_loss_weight"}
_WAG_FLAGS = {**_SHARED_MODEL_FLAGS, "graph": "graph", "k": "k_neighbours", "masking": "masking",
              "mask_scope": "mask_scope", "beyond_horizon": "beyond_horizon",
              "action_edges": "action_edges", "messages": "messages",
              "memory_update": "memory_update"}
_CJEPA_FLAGS = {**_SHARED_MODEL_FLAGS, "depth": "depth", "heads": "n_heads", "dropout": "dropout",
                "attention": "attention"}
# The MLP has no masking and one loss: the masked-state flags do not apply to it.
_MLP_FLAGS = {"history_len": "history_len", "pred_len": "pred_len", "frameskip": "frameskip", "mlp_width": "width",
              "mlp_layers": "hidden_layers", "proprio_loss_weight": "proprio_loss_weight"}
_PREDICTORS: dict[str, tuple[dict[str, str], type]] = {
    "wag": (_WAG_FLAGS, WagConfig), "cjepa": (_CJEPA_FLAGS, CJepaConfig), "mlp": (_MLP_FLAGS, MlpConfig)}
_TRAIN_FLAGS = ("epochs", "batch_size", "lr_predictor", "lr_proprio", "lr_action", "weight_decay", "grad_clip",
                "seed", "lr_schedule", "lr_final", "precision", "epoch_batches")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("train", help="train the latent predictor (WaG, C-JEPA or the MLP) on cached slots",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="dataset directory (docs/FORMATS.md)")
    p.add_argument("--slots-hash", default="auto", help="slot cache DIR/slots/HASH; auto = the single one there")
    p.add_argument("--predictor", choices=tuple(_PREDICTORS), default="wag",
                   help="wag (default), cjepa, or mlp: the residual MLP baseline over the last frame's tokens")
    p.add_argument("--out", type=Path, default=None,
                   help="run directory (default runs/<predictor>); best.pt is the epoch of the lowest val_loss, "
                        "the training objective with its masking (the planner's unmasked rollout loss is "
                        "val_rollout in the log; the two agree with --masking none --lambda-mask 0, reproduce's defaults)")
    p.add_argument("--device", default="auto", choices=("cpu", "cuda", "auto"))
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last.pt")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="stop after this much training wall time in total (with --resume, the epochs of "
                        "earlier calls count): the running epoch ends early, is validated and "
                        "checkpointed; --resume then goes on with the next epoch")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's own, one per core); give fewer when another job "
                        "shares the cores: oversubscribed threads ran epochs 4-8x slower here")
    p.add_argument("--no-progress", action="store_true", help="no progress bar or per-epoch lines")
    p.add_argument("--extra-data", type=Path, nargs="+", default=(), metavar="DIR",
                   help="further datasets whose train windows join every epoch: the planner's own executed episodes "
                        "(`wag-plan evaluate --record DIR`, encoded with --data's encoder; one per round of data "
                        "aggregation); their val splits are logged together as val_extra_rollout, while best.pt is "
                        "still chosen on --data's val split")
    p.add_argument("--extra-repeat", type=int, nargs="+", default=[1], metavar="N",
                   help="each --extra-data window appears this many times per epoch: one count for all, or one "
                        "per --extra-data directory, in its order (default 1)")
    p.add_argument("--max-episodes", type=int, default=None, metavar="N",
                   help="train on the first N episodes of --data's train split only, for data-volume curves "
                        "(validation and normalisation statistics still use the whole dataset)")
    p.add_argument("--config-from", type=Path, default=None, metavar="PRED.pt",
                   help="start from this predictor checkpoint's model config instead of the defaults (model "
                        "flags given as well override it), e.g. to fine-tune it with --init-from without "
                        "repeating the flags it was trained with")
    p.add_argument("--init-from", type=Path, default=None,
                   help="start from this predictor checkpoint's weights (same model config, slots and "
                        "normalisation; for WaG the graph's settings --graph, --k, --action-edges may differ, "
                        "they hold no weights), e.g. to fine-tune the shipped wag.pt on --extra-data")

    t = p.add_argument_group("training (TrainConfig)")
    defaults = TrainConfig()
    t.add_argument("--epochs", type=int, default=defaults.epochs)
    t.add_argument("--batch-size", type=int, default=defaults.batch_size, help="global batch")
    t.add_argument("--epoch-batches", type=int, default=defaults.epoch_batches, metavar="N",
                   help="an epoch is at most N global batches, the first of its shuffled ones (default: all): "
                        "runs on datasets of different sizes then train the same steps on the same schedule")
    t.add_argument("--lr-predictor", type=float, default=defaults.lr_predictor)
    t.add_argument("--lr-proprio", type=float, default=defaults.lr_proprio)
    t.add_argument("--lr-action", type=float, default=defaults.lr_action)
    t.add_argument("--weight-decay", type=float, default=defaults.weight_decay)
    t.add_argument("--grad-clip", type=float, default=defaults.grad_clip)
    t.add_argument("--seed", type=int, default=defaults.seed)
    t.add_argument("--lr-schedule", choices=LR_SCHEDULES, default=defaults.lr_schedule,
                   help="constant (the paper) or cosine: every rate falls along a half cosine to --lr-final "
                        "x its base at the end of --epochs")
    t.add_argument("--lr-final", type=float, default=defaults.lr_final,
                   help="cosine only: the last step's rate as a fraction of the base rate")
    t.add_argument("--precision", choices=PRECISIONS, default=defaults.precision,
                   help="bfloat16: forward and backward under bfloat16 autocast, weights and validation in "
                        "float32; faster on GPUs and on CPUs with AVX512-BF16 or AMX, slower on others")

    m = p.add_argument_group("model (WagConfig / CJepaConfig / MlpConfig; left out = the config default)")
    m.add_argument("--history-len", type=int, help="T_h")
    m.add_argument("--pred-len", type=int, help="T_p")
    m.add_argument("--frameskip", type=int)
    m.add_argument("--mlp-width", type=int, help="hidden width of the predictor's MLPs (mlp: of the MLP itself)")
    m.add_argument("--mlp-layers", type=int, help="mlp only: hidden layers")
    m.add_argument("--mask-budget", type=int, help="M")
    m.add_argument("--lambda-mask", type=float)
    m.add_argument("--lambda-futu", type=float)
    m.add_argument("--proprio-loss-weight", type=float)
    m.add_argument("--graph", choices=GRAPH_KINDS, help="wag only")
    m.add_argument("--k", type=int, help="wag only: K neighbours")
    m.add_argument("--masking", choices=MASKING_KINDS, help="wag only")
    m.add_argument("--mask-scope", choices=MASK_SCOPES, help="wag only")
    m.add_argument("--beyond-horizon", choices=BEYOND_HORIZON, help="wag only: rollout past T_p")
    m.add_argument("--action-edges", choices=ACTION_EDGES,
                   help="wag only: graph = the action reaches nodes only through the latent graph (paper); "
                        "all = plus an action -> every node edge")
    m.add_argument("--messages", choices=MESSAGE_KINDS,
                   help="wag only: node = the TGNN averages its neighbours' features (paper); edge = a "
                        "nonlinear message of receiver and sender on every edge (interaction networks); typed = "
                        "each token's own sender and receiver weights (the encoders' slots come in a fixed order)")
    m.add_argument("--memory-update", choices=MEMORY_UPDATES,
                   help="wag only: gru = each memory node's GRU (paper); residual = the node's token plus a "
                        "learned change (zero at the start: an untrained node copies its token)")
    m.add_argument("--no-tgnn", action="store_true", help="wag only: ablate the temporal GNN")
    m.add_argument("--no-memory-predictor", action="store_true", help="wag only: ablate the memory predictor")
    m.add_argument("--depth", type=int, help="cjepa only")
    m.add_argument("--heads", type=int, help="cjepa only")
    m.add_argument("--dropout", type=float, help="cjepa only")
    m.add_argument("--attention", choices=ATTENTION_KINDS, help="cjepa only: full (C-JEPA) or frame-causal")
    p.set_defaults(func=run)


def model_config_from_args(args: argparse.Namespace) -> PredictorConfig:
    """The predictor config the flags ask for; a flag of another predictor is an error naming it."""
    own, cls = _PREDICTORS[args.predictor]
    every = {dest: field for flags, _ in _PREDICTORS.values() for dest, field in flags.items()}
    foreign = [f"--{dest.replace('_', '-')}" for dest in every if dest not in own and getattr(args, dest) is not None]
    if args.predictor != "wag":
        foreign += [flag for flag, on in (("--no-tgnn", args.no_tgnn),
                                          ("--no-memory-predictor", args.no_memory_predictor)) if on]
    if foreign:
        raise ValueError(f"{', '.join(foreign)} do not apply to --predictor {args.predictor}")
    fields: dict[str, Any] = {field: getattr(args, dest) for dest, field in own.items()
                              if getattr(args, dest) is not None}
    if args.predictor == "wag":
        # Store-true flags: given, they switch the part off; left out, the base config decides.
        fields.update({name: False for name, off in (("tgnn", args.no_tgnn),
                                                     ("memory_predictor", args.no_memory_predictor)) if off})
    if getattr(args, "config_from", None) is None:
        return cls(**fields)
    base = _saved_config(args.config_from)
    if not isinstance(base, cls):
        raise ValueError(f"--config-from {args.config_from} holds a {base.to_dict()['predictor']} predictor's "
                         f"config, not --predictor {args.predictor}'s")
    return replace(base, **fields)


def _saved_config(path: Path) -> PredictorConfig:
    from wag_plan.atomic_io import load_torch_checked
    from wag_plan.model.checkpoint import PREDICTOR_KIND
    from wag_plan.model.config import config_from_dict

    return config_from_dict(load_torch_checked(path, PREDICTOR_KIND)["config"])


def train_config_from_args(args: argparse.Namespace) -> TrainConfig:
    return TrainConfig(**{name: getattr(args, name) for name in _TRAIN_FLAGS})


def run(args: argparse.Namespace) -> int:
    from wag_plan.device import apply_threads

    apply_threads(args.threads)
    model_cfg = model_config_from_args(args)
    options = TrainOptions(data_dir=args.data, out_dir=args.out or Path("runs") / args.predictor, model=model_cfg,
                           train=train_config_from_args(args), slots_hash=args.slots_hash, device=args.device,
                           resume=args.resume, max_minutes=args.max_minutes, progress=not args.no_progress,
                           extra_data=tuple(args.extra_data), init_from=args.init_from,
                           extra_repeat=args.extra_repeat[0] if len(args.extra_repeat) == 1 else tuple(args.extra_repeat),
                           max_episodes=args.max_episodes)
    summary = train(options)
    if summary.main_process and summary.history:
        last = summary.history[-1]
        stop = " (stopped early by --max-minutes)" if summary.stopped_early else ""
        print(f"wag-plan train: {args.predictor} predictor, {summary.epochs_done}/{options.train.epochs} epochs "
              f"in {summary.seconds / 60:.1f} min{stop}; last val {last['val_loss']:.5f}, best val "
              f"{summary.best_val_loss:.5f} at epoch {summary.best_epoch} -> {options.out_dir / 'best.pt'}")
    return 0

