"""The adapter from an object encoder + a latent predictor checkpoint to a :class:`LatentWorldModel`.

Checkpoint directory layout read by :func:`load_latent_model`::

    CHECKPOINT/
      encoder.pt     an ``ObjectEncoder`` checkpoint (``slot_encoder`` or ``state_encoder``)
      wag.pt         the WaG predictor  (``kind="predictor"``, config.predictor = "wag")
      cjepa.pt       the C-JEPA predictor (config.predictor = "cjepa"), for ``--model cjepa``
      mlp.pt         the MLP baseline predictor (config.predictor = "mlp"), for ``--model mlp``
      episodes.npz   the evaluation episodes (``wag-plan export-episodes``)
      proposal.pt    optional: the proposal policy (``wag-plan train-proposal``) for
                     ``--planner policy | cem-policy``

The predictor must have been trained on the slots of exactly this encoder
(its ``encoder_hash``), or planning would compare latents from two spaces.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from wag_plan.evaluation.config import ProposalQueryConfig, ProtocolConfig
from wag_plan.evaluation.protocol import LatentState
from wag_plan.evaluation.world_model.costs import as_tensor

ENCODER_FILE = "encoder.pt"
BUNDLE_FILE = "episodes.npz"
PREDICTOR_FILES = {"wag": "wag.pt", "cjepa": "cjepa.pt", "mlp": "mlp.pt"}
PROPOSAL_FILE = "proposal.pt"
STATE_ENCODER_KIND = "state_encoder"


class EncoderPredictorModel:
    """:class:`~wag_plan.evaluation.protocol.LatentWorldModel` over an encoder and a predictor.

    encoder:   an ``ObjectEncoder`` (``encode(pixels=(B,H,W,3) uint8, state=(B,7)) -> (B, 4, D)``).
    predictor: a ``LatentPredictor`` (``rollout(...) -> Rollout(slots, proprio, ...)``), eval mode.
    stats:     a ``NormStats``-like object (normalize/denormalize actions (…, 2 f), proprio (…, 4)
               and slots (…, S, D)). Latent states hold slots in the predictor's normalised space.
    """

    def __init__(self, encoder: Any, predictor: Any, stats: Any, device: torch.device,
                 encode_chunk: int = 512) -> None:
        cfg = predictor.config
        self.encoder, self.predictor, self.stats = encoder, predictor, stats
        self.device = device
        self.history_len = int(cfg.history_len)
        self.frameskip = int(cfg.frameskip)
        self.action_dim = int(cfg.action_dim)
        self.observes_state = getattr(encoder, "kind", None) == STATE_ENCODER_KIND
        self.encode_chunk = int(encode_chunk)
        if int(getattr(encoder, "n_slots", cfg.n_slots)) != cfg.n_slots or \
                int(getattr(encoder, "slot_dim", cfg.slot_dim)) != cfg.slot_dim:
            raise ValueError(f"encoder gives {encoder.n_slots} x {encoder.slot_dim} slots, the predictor "
                             f"expects {cfg.n_slots} x {cfg.slot_dim}")

    @property
    def slot_cost_scale(self) -> float:
        """The factor that turns the MSE of normalised slots into the squared distance of the raw
        slots, for an encoder whose raw slot distance is a pose metric (``metric_slots``), else 1.

        Why: the normalised MSE averages over every slot dimension and divides by the data's spread,
        which leaves the pose term small beside the z-scored proprio's, whose velocity (which the
        success criterion ignores) then dominates the cost: with the pose encoder the protocol's
        weights rank an episode's states against the state cost at Spearman 0.67, the pose metric
        at 0.98 (README, Object encoder).
        """
        if not getattr(self.encoder, "metric_slots", False):
            return 1.0
        cfg = self.predictor.config
        return float(cfg.n_slots * cfg.slot_dim * self.stats.slot_std ** 2)

    # --- observations -> latents -------------------------------------------------------------
    def encode(self, pixels: np.ndarray, proprio: np.ndarray, state: np.ndarray | None = None) -> LatentState:
        """pixels (B, T, H, W, 3) uint8, proprio (B, T, 4), state (B, T, 7) | None -> slots (B, T, S, D)."""
        b, t = pixels.shape[:2]
        flat_pixels = pixels.reshape(b * t, *pixels.shape[2:])
        flat_state = None if state is None else state.reshape(b * t, -1)
        if self.observes_state and flat_state is None:
            raise ValueError("the state encoder needs observation states")
        slots = []
        for r0 in range(0, b * t, self.encode_chunk):
            r1 = min(r0 + self.encode_chunk, b * t)
            s = self.encoder.encode(pixels=flat_pixels[r0:r1],
                                    state=None if flat_state is None else flat_state[r0:r1])
            slots.append(s.to(self.device, torch.float32))
        slot_t = self.stats.normalize_slots(torch.cat(slots).reshape(b, t, *slots[0].shape[1:]))
        proprio_z = self.stats.normalize_proprio(as_tensor(proprio, self.device))
        return LatentState(slot_t, proprio_z)

    # --- actions ----------------------------------------------------------------------------
    def normalize_actions(self, blocks: np.ndarray) -> Tensor:
        """(..., f, 2) raw relative actions -> (..., 2 f) z-scored tokens."""
        flat = np.asarray(blocks, dtype=np.float32).reshape(*blocks.shape[:-2], self.action_dim)
        return self.stats.normalize_actions(as_tensor(flat, self.device))

    def denormalize_actions(self, tokens: Tensor) -> np.ndarray:
        """(..., 2 f) z-scored tokens -> (..., f, 2) raw relative actions (float64)."""
        raw = self.stats.denormalize_actions(tokens.to(torch.float64)).cpu().numpy()
        return raw.reshape(*raw.shape[:-1], self.frameskip, 2)

    # --- dynamics ---------------------------------------------------------------------------
    def rollout(self, history: LatentState, history_actions: Tensor, candidates: Tensor,
                final_only: bool = False) -> LatentState:
        out = self.predictor.rollout(history.slots, history.proprio, history_actions, candidates,
                                     final_only=final_only)
        return LatentState(out.slots, out.proprio)

    # --- for videos ---------------------------------------------------------------------------
    @property
    def can_decode(self) -> bool:
        return callable(getattr(self.encoder, "decode", None))

    def decode(self, slots: Tensor) -> tuple[Tensor, Tensor]:
        """(B, S, D) normalised slots -> recon (B, 3, H, W) in [-1, 1], masks (B, S, H, W)."""
        return self.encoder.decode(self.stats.denormalize_slots(slots.to(self.device)))

    def slot_graph(self, slots: Tensor) -> Tensor:
        """Neighbour lists (B, S, K) of the latent KNN graph over the slots of one step.

        The predictor's own graph constructor when it has one, else a cosine KNN with K = 2.
        """
        constructor = getattr(self.predictor, "graph_constructor", None)
        if constructor is None or getattr(constructor, "k", None) is None:
            from wag_plan.model.graph import KnnGraph
            constructor = KnnGraph(2)
        return constructor(slots).neighbours


def _require(path: Path, what: str) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint incomplete: {path} ({what}) is missing; a checkpoint directory "
                                f"holds {ENCODER_FILE}, {' / '.join(PREDICTOR_FILES.values())} and {BUNDLE_FILE}")
    return path


def load_latent_model(checkpoint_dir: str | os.PathLike, model: str, device: torch.device,
                      encode_chunk: int = 512) -> EncoderPredictorModel:
    """Encoder + ``model`` predictor from ``checkpoint_dir``, checked to belong together."""
    from wag_plan.encoders import load_encoder

    if model not in PREDICTOR_FILES:
        raise ValueError(f"unknown model {model!r}; latent models are {sorted(PREDICTOR_FILES)}")
    root = Path(checkpoint_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"checkpoint directory not found: {root}")
    encoder = load_encoder(_require(root / ENCODER_FILE, "the object encoder"), device=device)
    loaded = load_predictor_for(_require(root / PREDICTOR_FILES[model], f"the {model} predictor"), model, encoder,
                                device)
    return EncoderPredictorModel(encoder, loaded.predictor, loaded.stats, device, encode_chunk)


def load_predictor_for(path: Path, model: str, encoder: Any, device: torch.device) -> Any:
    """The ``model`` ("wag" | "cjepa" | "mlp") predictor at ``path`` (a ``LoadedPredictor``), refused unless
    it is of that kind and was trained on the slots of ``encoder`` (their layout first, then their hash)."""
    from wag_plan.model import load_predictor

    layout = (int(encoder.n_slots), int(encoder.slot_dim)) if hasattr(encoder, "slot_dim") else None
    loaded = load_predictor(path, device=device, token_layout=layout)
    kind = loaded.raw.get("config", {}).get("predictor")
    if kind != model:
        raise ValueError(f"{path} holds a {kind!r} predictor, expected {model!r}")
    if loaded.encoder_hash != encoder.encoder_hash():
        raise ValueError(f"mismatched checkpoint: {path} was trained on the slots of encoder {loaded.encoder_hash}, "
                         f"but the checkpoint's {ENCODER_FILE} is encoder {encoder.encoder_hash()}; its latents "
                         "would be another space's: encode the dataset with this encoder (`wag-plan encode --data "
                         "DATA --checkpoint ENCODER`) and train the predictor on that cache (`wag-plan train "
                         "--data DATA --slots-hash HASH`), or put the encoder it was trained with beside it")
    return loaded


class PolicyProposal:
    """The proposal policy as the agent's ``proposal``: latents in, z-scored action blocks out.

    Its slot and proprio statistics must be the predictor's, or it would read the
    planner's latents in another scale; both are computed the same way from the
    same slot cache, so a mismatch means files from two runs.

    A horizon-conditioned policy is told the blocks left to the goal: the protocol's
    goal offset minus the steps already executed, in blocks (at least 1, at most the
    horizon); once that time has passed, ``query.late_blocks``. The planner knows the
    offset as it knows its horizon: it is the protocol, not the simulator.
    """

    def __init__(self, policy: Any, protocol: ProtocolConfig,
                 query: ProposalQueryConfig = ProposalQueryConfig()) -> None:
        c = policy.config
        if (c.horizon, c.action_dim) != (protocol.horizon, protocol.action_dim):
            raise ValueError(f"the proposal policy proposes {c.horizon} blocks of {c.action_dim}, the planner "
                             f"needs {protocol.horizon} of {protocol.action_dim}")
        if not 1 <= query.late_blocks <= c.horizon:
            raise ValueError(f"late_blocks must lie in 1..{c.horizon}, got {query.late_blocks}")
        self.policy, self.protocol, self.query = policy, protocol, query

    def blocks_to_goal(self, steps_done: np.ndarray) -> np.ndarray:
        """(n,) env steps executed -> (n,) int64 blocks in which the goal is due (see class doc)."""
        p = self.protocol
        left = p.goal_offset - np.asarray(steps_done, dtype=np.int64)
        blocks = np.clip(-(-left // p.frameskip), 1, p.horizon)
        return np.where(left > 0, blocks, self.query.late_blocks).astype(np.int64)

    def __call__(self, current: LatentState, goal: LatentState, steps_done: np.ndarray) -> Tensor:
        blocks = None
        if self.policy.config.horizon_conditioned:
            blocks = torch.as_tensor(self.blocks_to_goal(steps_done), device=current.slots.device)
        return self.policy(current.slots, current.proprio, goal.slots, goal.proprio, blocks)


def load_proposal_for(checkpoint_dir: str | os.PathLike, model: EncoderPredictorModel, protocol: ProtocolConfig,
                      device: torch.device, query: ProposalQueryConfig = ProposalQueryConfig()) -> PolicyProposal:
    """``CHECKPOINT/proposal.pt``, checked against the encoder and the predictor's statistics."""
    from wag_plan.proposal import load_proposal

    path = Path(checkpoint_dir) / PROPOSAL_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: --planner policy / cem-policy need the proposal policy "
                                f"(train it with `wag-plan train-proposal --data DIR --out RUN` and copy "
                                f"RUN/best.pt to {path})")
    loaded = load_proposal(path, device=device)
    if loaded.encoder_hash != model.encoder.encoder_hash():
        raise ValueError(f"mismatched checkpoint: {PROPOSAL_FILE} was trained on the slots of encoder "
                         f"{loaded.encoder_hash}, but {ENCODER_FILE} is encoder {model.encoder.encoder_hash()}")
    ours, theirs = loaded.stats, model.stats
    if not (np.allclose(ours.slot_mean, theirs.slot_mean, atol=1e-6) and
            np.isclose(ours.slot_std, theirs.slot_std) and
            np.allclose(ours.proprio_mean, theirs.proprio_mean) and np.allclose(ours.proprio_std, theirs.proprio_std)):
        raise ValueError(f"mismatched checkpoint: {PROPOSAL_FILE} normalises latents differently from the "
                         "predictor (trained on another dataset or slot cache)")
    return PolicyProposal(loaded.policy, protocol, query)
