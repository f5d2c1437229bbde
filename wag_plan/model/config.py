"""Frozen configurations of the latent predictors (WaG, C-JEPA, the MLP baseline), with the paper's PushT defaults.

One dataclass a predictor. Each is flat (no nesting) so that a checkpoint can
store it as a plain dict and :func:`wag_plan.atomic_io.check_config_matches`
can show which field differs. The CLI maps its flags onto these fields; no
default lives anywhere else.

Paper defaults (World-as-Graph, PushT table): T_h = 3, T_p = 3, K = 2, M = 1,
frameskip 5, D = 128, proprio / action embedding dim 128.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal, Union

GraphKind = Literal["knn", "uniform-iid", "uniform-subset", "none"]
MaskingKind = Literal["centrality", "temporal", "random", "none"]
MaskScope = Literal["batch", "instance"]
BeyondHorizon = Literal["memory", "slide"]
AttentionKind = Literal["full", "causal"]
ActionEdges = Literal["graph", "all"]
MessageKind = Literal["node", "edge", "typed"]
MemoryUpdate = Literal["gru", "residual"]
Activation = Literal["gelu", "relu"]

GRAPH_KINDS: tuple[str, ...] = ("knn", "uniform-iid", "uniform-subset", "none")
MASKING_KINDS: tuple[str, ...] = ("centrality", "temporal", "random", "none")
MASK_SCOPES: tuple[str, ...] = ("batch", "instance")
BEYOND_HORIZON: tuple[str, ...] = ("memory", "slide")
ATTENTION_KINDS: tuple[str, ...] = ("full", "causal")
ACTION_EDGES: tuple[str, ...] = ("graph", "all")
MESSAGE_KINDS: tuple[str, ...] = ("node", "edge", "typed")
MEMORY_UPDATES: tuple[str, ...] = ("gru", "residual")
ACTIVATIONS: tuple[str, ...] = ("gelu", "relu")

# WagConfig fields that choose how the graph is built, not what weights the model has:
# `train --init-from` may change them (e.g. fine-tune a K = 2 predictor with K = 5).
GRAPH_FIELDS: tuple[str, ...] = ("graph", "k_neighbours", "action_edges")

# Width of the paper's MLPs. WaG's default is 128 so that one planning call
# (300 candidates x 5 steps, ~2.7 GFLOP at 128 against ~31 at 2048) fits in
# 30 ms on 2 CPU cores; see benchmarks/predictor.py for both widths.
PAPER_MLP_WIDTH = 2048


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")


def _check_positive(**values: float) -> None:
    for name, value in values.items():
        if value <= 0:
            raise ValueError(f"{name} must be > 0, got {value}")


@dataclass(frozen=True)
class WagConfig:
    """World-as-Graph predictor over 6 tokens a step: 4 slots, proprio, action.

    The switches select the paper's ablations:
      graph: "knn" (the latent dynamic graph), "uniform-iid" (K neighbours drawn
        independently, duplicates and self loops allowed), "uniform-subset" (K
        distinct neighbours, no self loop), "none" (no graph: every node mixes
        all others with equal weight).
      masking: "centrality" (in-degree over the history), "temporal" (neighbour
        set changes), "random", "none".
      mask_scope: "batch" (WaG_B, one mask for the whole batch) or "instance" (WaG_I).
      tgnn: learned message passing; off = a parameter-free neighbour mean.
      messages: what the TGNN averages over a node's neighbours: "node" (their
        features, then one nonlinearity: the paper's O(NKD + ND^2) layer) or
        "edge" (not in the paper: a nonlinear message of receiver and sender, as
        interaction networks compute, see tgnn.EdgeMlpGnn) or "typed" (not in the paper: each
        token's own sender and receiver weights, see tgnn.TypedGnn).
      memory_update: how a memory node takes in what the TGNN gives it: "gru" (the paper's
        per-node GRU) or "residual" (not in the paper: the node's token plus a learned change,
        see tgnn.ResidualNodeUpdate).
      memory_predictor: memory-driven future predictor; off = a direct readout
        of every future frame from the last history memory.
      beyond_horizon: how a rollout longer than T_p goes on: "memory" keeps
        recursing the memory predictor (the paper's inference), "slide" re-encodes
        the last T_h predicted frames as a new history.
    """

    n_slots: int = 4
    slot_dim: int = 128
    proprio_dim: int = 4
    frameskip: int = 5
    history_len: int = 3  # T_h
    pred_len: int = 3  # T_p
    graph: GraphKind = "knn"
    k_neighbours: int = 2  # K
    masking: MaskingKind = "centrality"
    mask_scope: MaskScope = "batch"
    mask_budget: int = 1  # M
    tgnn: bool = True
    memory_predictor: bool = True
    mlp_width: int = 128  # paper: 2048; see PAPER_MLP_WIDTH
    proprio_head_width: int = 128
    lambda_mask: float = 1.0
    lambda_futu: float = 1.0
    proprio_loss_weight: float = 1.0
    beyond_horizon: BeyondHorizon = "memory"
    # "graph": the action token reaches a node only if the latent graph picks it (the paper);
    # "all": plus a fixed action -> every node edge (see graph.ActionToAllGraph for why).
    action_edges: ActionEdges = "graph"
    messages: MessageKind = "node"
    memory_update: MemoryUpdate = "gru"

    def __post_init__(self) -> None:
        _check_choice("graph", self.graph, GRAPH_KINDS)
        _check_choice("messages", self.messages, MESSAGE_KINDS)
        _check_choice("memory_update", self.memory_update, MEMORY_UPDATES)
        _check_choice("masking", self.masking, MASKING_KINDS)
        _check_choice("mask_scope", self.mask_scope, MASK_SCOPES)
        _check_choice("beyond_horizon", self.beyond_horizon, BEYOND_HORIZON)
        _check_choice("action_edges", self.action_edges, ACTION_EDGES)
        _check_positive(n_slots=self.n_slots, slot_dim=self.slot_dim, proprio_dim=self.proprio_dim,
                        frameskip=self.frameskip, pred_len=self.pred_len,
                        mlp_width=self.mlp_width, proprio_head_width=self.proprio_head_width)
        if self.history_len < 2:
            raise ValueError(f"history_len must be >= 2 (the first frame only initialises the memory), "
                             f"got {self.history_len}")
        if not 1 <= self.k_neighbours < self.n_tokens:
            raise ValueError(f"k_neighbours must be in [1, {self.n_tokens - 1}] for {self.n_tokens} tokens, "
                             f"got {self.k_neighbours}")
        if not 1 <= self.mask_budget < self.n_slots:
            raise ValueError(f"mask_budget must be in [1, {self.n_slots - 1}], got {self.mask_budget}")
        if self.graph == "none" and self.masking in ("centrality", "temporal"):
            raise ValueError(f"masking={self.masking!r} scores nodes on the latent graph, but graph='none' "
                             "has none; use masking='random' or 'none' for the w/o-graph ablation")
        if self.messages != "node" and not self.tgnn:
            raise ValueError(f"messages={self.messages!r} chooses the TGNN's messages, but tgnn=False ablates the TGNN; "
                             f"drop one of --messages {self.messages} and --no-tgnn")
        if min(self.lambda_mask, self.lambda_futu, self.proprio_loss_weight) < 0:
            raise ValueError("loss weights must be >= 0")

    @property
    def n_tokens(self) -> int:
        """Tokens a step: the slots, then proprio, then action."""
        return self.n_slots + 2

    @property
    def action_dim(self) -> int:
        """One action block: ``frameskip`` relative (x, y) env actions, step-major."""
        return 2 * self.frameskip

    def to_dict(self) -> dict[str, Any]:
        return {"predictor": "wag", **dataclasses.asdict(self)}


@dataclass(frozen=True)
class CJepaConfig:
    """C-JEPA predictor: a full-attention Transformer over all T x 6 tokens.

    Future frames enter as mask tokens (slots and proprio) beside their given
    action tokens; one of the 4 slots is masked at random in every history
    frame but the first.
      attention: "full" (bidirectional, as C-JEPA: no observation leaks, since the
        future frames carry none, but a frame's prediction may read the action
        blocks taken after it) or "causal" (frame-causal: a frame's state tokens
        see earlier frames and their own frame's state tokens; an action token
        is seen only by its own frame's action token and by later frames).
    """

    n_slots: int = 4
    slot_dim: int = 128
    proprio_dim: int = 4
    frameskip: int = 5
    history_len: int = 3
    pred_len: int = 3
    depth: int = 6
    n_heads: int = 16
    mlp_width: int = PAPER_MLP_WIDTH
    dropout: float = 0.1
    attention: AttentionKind = "full"
    mask_budget: int = 1
    lambda_mask: float = 1.0
    lambda_futu: float = 1.0
    proprio_loss_weight: float = 1.0

    def __post_init__(self) -> None:
        _check_choice("attention", self.attention, ATTENTION_KINDS)
        _check_positive(n_slots=self.n_slots, slot_dim=self.slot_dim, proprio_dim=self.proprio_dim,
                        frameskip=self.frameskip, pred_len=self.pred_len,
                        depth=self.depth, n_heads=self.n_heads, mlp_width=self.mlp_width)
        if self.history_len < 2:
            raise ValueError(f"history_len must be >= 2, got {self.history_len}")
        if self.slot_dim % self.n_heads:
            raise ValueError(f"slot_dim {self.slot_dim} is not divisible by n_heads {self.n_heads}")
        if not 0 <= self.mask_budget < self.n_slots:
            raise ValueError(f"mask_budget must be in [0, {self.n_slots - 1}], got {self.mask_budget}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")

    @property
    def n_tokens(self) -> int:
        return self.n_slots + 2

    @property
    def action_dim(self) -> int:
        return 2 * self.frameskip

    def to_dict(self) -> dict[str, Any]:
        return {"predictor": "cjepa", **dataclasses.asdict(self)}


@dataclass(frozen=True)
class MlpConfig:
    """The plain residual MLP baseline: per action block, the last frame's tokens (slots flattened,
    proprio) and the block -> the change of those tokens; rolled out block by block on its own
    predictions. Not in the paper: the baseline any graph model must beat (issue 32's probe:
    3 x 512 GELU, predicting one block from the current state).

    history_len: frames of the window before the first predicted one; only the last is read (1 =
      the probe's single-state input; more only shortens the windows).
    width / hidden_layers / activation: the MLP.
    """

    n_slots: int = 4
    slot_dim: int = 128
    proprio_dim: int = 4
    frameskip: int = 5
    history_len: int = 1
    pred_len: int = 1  # T_p: blocks of the multi-step training loss, each from the model's own prediction
    width: int = 512
    hidden_layers: int = 3
    activation: Activation = "gelu"
    proprio_loss_weight: float = 1.0

    def __post_init__(self) -> None:
        _check_choice("activation", self.activation, ACTIVATIONS)
        _check_positive(n_slots=self.n_slots, slot_dim=self.slot_dim, proprio_dim=self.proprio_dim,
                        frameskip=self.frameskip, history_len=self.history_len, pred_len=self.pred_len,
                        width=self.width, hidden_layers=self.hidden_layers)
        if self.proprio_loss_weight < 0:
            raise ValueError(f"proprio_loss_weight must be >= 0, got {self.proprio_loss_weight}")

    @property
    def action_dim(self) -> int:
        return 2 * self.frameskip

    def to_dict(self) -> dict[str, Any]:
        return {"predictor": "mlp", **dataclasses.asdict(self)}


PredictorConfig = Union[WagConfig, CJepaConfig, MlpConfig]
_CONFIG_CLASSES: dict[str, type] = {"wag": WagConfig, "cjepa": CJepaConfig, "mlp": MlpConfig}


def config_from_dict(data: dict[str, Any]) -> PredictorConfig:
    """Inverse of ``to_dict``: the ``"predictor"`` entry picks the class."""
    data = dict(data)
    kind = data.pop("predictor", None)
    if kind not in _CONFIG_CLASSES:
        raise ValueError(f"unknown predictor kind {kind!r}; expected one of {tuple(_CONFIG_CLASSES)}")
    cls = _CONFIG_CLASSES[kind]
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown {kind} config fields {unknown}")
    return cls(**data)
