"""Relation-aware object masking (the paper's pi_mask) and its ablations.

Only the object slots are candidates for masking (never the proprio or action
token). A masker scores every slot from the history's graphs, picks the Top-M
(ties to the lower slot index), and the chosen slots are replaced by a learnable
mask token in every history frame but the first, which stays fully visible to
initialise the memory (H_t0 = S_t0).

Scopes: "instance" picks a mask per sample (WaG_I); "batch" sums the scores over
the whole batch and picks one mask for all samples (WaG_B). Under data-parallel
training the batch-summed scores are all-reduced across processes, and random
draws are made for the whole global batch, so every process picks what a single
process would.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from wag_plan.model.graph import Graph, top_k_stable


@dataclass(frozen=True)
class BatchShard:
    """Where this process's samples sit in the global batch, and the step's random source.

    generator: draws for random masking (None: torch's global generator).
    offset: index of this process's first sample in the global batch.
    global_batch: samples in the global batch (None: this process holds it all).
    all_reduce: sums a tensor over processes in place (None: one process).
    """

    generator: torch.Generator | None = None
    offset: int = 0
    global_batch: int | None = None
    all_reduce: Callable[[Tensor], None] | None = None


SINGLE_PROCESS = BatchShard()


def centrality_scores(membership: Tensor) -> Tensor:
    """Relational centrality c_i = sum over history steps and nodes j != i of [i in N_t^j] (Eq. 2).

    membership: (batch, time, n_nodes, n_nodes) bool, [b, t, j, i] = (i in N_t^j).
    Returns (batch, n_nodes) float: each node's in-degree summed over the history.
    """
    n_nodes = membership.shape[-1]
    off_diagonal = ~torch.eye(n_nodes, dtype=torch.bool, device=membership.device)
    return (membership & off_diagonal).sum(dim=(1, 2)).to(torch.float32)


def temporal_dynamics_scores(membership: Tensor) -> Tensor:
    """Temporal dynamics d_i = sum over consecutive history steps of the neighbours of i at t-1 that
    are not its neighbours at t (Eq. 3: K - |N_t^i & N_{t-1}^i| for a K-NN graph).

    Counting the actual neighbour set, not K, keeps the score right for constructors whose sets
    are not K distinct nodes: the action edge of ``ActionToAllGraph`` (K + 1 neighbours) and
    repeated draws of ``UniformIidGraph``. With K in their place, a slot whose stable set held
    the action token scored 1 higher than one whose stable set did not.
    The first history step has no predecessor, so the sum runs over the T_h - 1 transitions
    inside the history.
    membership: (batch, time, n_nodes, n_nodes) bool. Returns (batch, n_nodes) float.
    """
    before = membership[:, :-1]
    kept = (membership[:, 1:] & before).sum(dim=-1)  # (batch, time - 1, n_nodes)
    return (before.sum(dim=-1) - kept).sum(dim=1).to(torch.float32)


def top_m_mask(scores: Tensor, budget: int) -> Tensor:
    """Boolean mask of the ``budget`` largest scores of each row, ties to the lower index.
    scores: (rows, n_slots) -> (rows, n_slots) bool."""
    chosen = top_k_stable(scores, budget)
    return torch.zeros(scores.shape, dtype=torch.bool, device=scores.device).scatter(-1, chosen, True)


class SlotMasker:
    """Base: picks ``budget`` of the ``n_slots`` object slots to hide over the history."""

    def __init__(self, n_slots: int, budget: int, scope: str) -> None:
        self.n_slots = n_slots
        self.budget = budget
        self.scope = scope

    def select(self, history_graphs: Graph, shard: BatchShard = SINGLE_PROCESS) -> Tensor:
        """history_graphs: graphs of the T_h history steps, (batch, time, n_nodes, K) neighbours.
        Returns (batch, n_slots) bool: True = slot masked in history frames 1 .. T_h - 1."""
        raise NotImplementedError


class GraphScoredMasker(SlotMasker):
    """Base of the relation-aware maskers: Top-M of a per-slot score read off the graphs."""

    def scores(self, membership: Tensor) -> Tensor:
        """membership: (batch, time, n_nodes, n_nodes) bool -> (batch, n_slots) float."""
        raise NotImplementedError

    def select(self, history_graphs: Graph, shard: BatchShard = SINGLE_PROCESS) -> Tensor:
        scores = self.scores(history_graphs.membership())[:, : self.n_slots]
        batch = scores.shape[0]
        if self.scope == "batch":
            scores = scores.sum(dim=0, keepdim=True)
            if shard.all_reduce is not None:
                shard.all_reduce(scores)
        return top_m_mask(scores, self.budget).expand(batch, -1)


class CentralityMasker(GraphScoredMasker):
    """Masks the slots that other nodes most often pick as a neighbour."""

    def scores(self, membership: Tensor) -> Tensor:
        return centrality_scores(membership)


class TemporalDynamicsMasker(GraphScoredMasker):
    """Masks the slots whose neighbour sets change most from step to step."""

    def scores(self, membership: Tensor) -> Tensor:
        return temporal_dynamics_scores(membership)


class RandomMasker(SlotMasker):
    """Masks uniformly random slots (C-JEPA's policy; the "random" ablation).

    The draws cover the global batch and each process keeps its own rows, so a
    data-parallel run masks the same slots as a single process would.
    """

    def draw(self, batch: int, device: torch.device, shard: BatchShard = SINGLE_PROCESS) -> Tensor:
        """(batch, n_slots) bool, without needing a graph (C-JEPA builds none)."""
        rows = 1 if self.scope == "batch" else (shard.global_batch or batch)
        draws = torch.rand(rows, self.n_slots, generator=shard.generator)
        if self.scope == "instance":
            draws = draws[shard.offset: shard.offset + batch]
        return top_m_mask(draws, self.budget).to(device).expand(batch, -1)

    def select(self, history_graphs: Graph, shard: BatchShard = SINGLE_PROCESS) -> Tensor:
        return self.draw(history_graphs.neighbours.shape[0], history_graphs.neighbours.device, shard)


class NoMasker(SlotMasker):
    """Ablation "w/o masking": every slot stays visible; the masked-state loss is zero."""

    def select(self, history_graphs: Graph, shard: BatchShard = SINGLE_PROCESS) -> Tensor:
        batch = history_graphs.neighbours.shape[0]
        return torch.zeros(batch, self.n_slots, dtype=torch.bool, device=history_graphs.neighbours.device)


def build_masker(kind: str, n_slots: int, budget: int, scope: str) -> SlotMasker:
    """The masker named by ``WagConfig.masking``."""
    if kind == "centrality":
        return CentralityMasker(n_slots, budget, scope)
    if kind == "temporal":
        return TemporalDynamicsMasker(n_slots, budget, scope)
    if kind == "random":
        return RandomMasker(n_slots, budget, scope)
    if kind == "none":
        return NoMasker(n_slots, budget, scope)
    raise ValueError(f"unknown masking kind {kind!r}")


class MaskToken(nn.Module):
    """The learnable token that replaces a masked slot."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.token = nn.Parameter(torch.randn(dim) * 0.02)

    def apply_to_history(self, tokens: Tensor, slot_mask: Tensor) -> Tensor:
        """Hide the masked slots in every history frame but the first.

        tokens: (batch, time, n_tokens, dim); slot_mask: (batch, n_slots) bool.
        Returns a new (batch, time, n_tokens, dim) tensor.
        """
        batch, time, n_tokens, _ = tokens.shape
        hide = torch.zeros(batch, time, n_tokens, dtype=torch.bool, device=tokens.device)
        hide[:, 1:, : slot_mask.shape[1]] = slot_mask[:, None, :]
        return torch.where(hide[..., None], self.token.to(tokens.dtype), tokens)
