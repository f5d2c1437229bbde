"""Latent dynamic graph constructors (the paper's Gamma_K^sim) and their ablations.

A graph gives every node i a list of neighbours N(i); messages flow from each
neighbour j to i, weighted by w_ij = cos(x_i, x_j). The graph is built over all
tokens of a step (4 slots, proprio, action): the paper appends the proprio and
action tokens to the object slots as graph nodes, and only through edges can
the action token reach the objects.

Neighbour selection is not differentiable (it is an index); the cosine edge
weights are, so a planner can still take gradients through the rollout.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

_COS_EPS = 1e-8


def cosine_similarity_matrix(nodes: Tensor) -> Tensor:
    """nodes: (..., n_nodes, dim) -> (..., n_nodes, n_nodes) pairwise cosine similarity."""
    unit = F.normalize(nodes, dim=-1, eps=_COS_EPS)
    return unit @ unit.transpose(-1, -2)


def _eye_like(n_nodes: int, device: torch.device) -> Tensor:
    return torch.eye(n_nodes, dtype=torch.bool, device=device)


def top_k_stable(scores: Tensor, k: int) -> Tensor:
    """Indices of the k largest entries of the last axis; ties go to the lower index.

    A stable descending sort keeps equal entries in index order, which
    ``torch.topk`` does not promise. scores: (..., n) -> (..., k) int64.
    """
    return torch.sort(scores, dim=-1, descending=True, stable=True).indices[..., :k]


@dataclass(frozen=True)
class Graph:
    """Directed neighbour lists of one or more steps.

    neighbours: (..., n_nodes, n_neighbours) int64, j = neighbours[..., i, k] sends to i.
    weights: (..., n_nodes, n_neighbours) edge weights w_ij.
    """

    neighbours: Tensor
    weights: Tensor

    @property
    def n_nodes(self) -> int:
        return self.neighbours.shape[-2]

    @property
    def n_neighbours(self) -> int:
        return self.neighbours.shape[-1]

    def at(self, step: int) -> Graph:
        """The graph of one step from a (batch, time, ...) graph."""
        return Graph(self.neighbours[:, step], self.weights[:, step])

    def adjacency(self) -> Tensor:
        """Dense weights A[..., i, j] = sum of w_ij over the times j is listed in N(i).
        (..., n_nodes, n_nodes); differentiable in the weights."""
        shape = (*self.neighbours.shape[:-1], self.n_nodes)
        zeros = torch.zeros(shape, dtype=self.weights.dtype, device=self.weights.device)
        return zeros.scatter_add(-1, self.neighbours, self.weights)

    def membership(self) -> Tensor:
        """member[..., i, j] = (j in N(i)), duplicates counted once. (..., n_nodes, n_nodes) bool."""
        shape = (*self.neighbours.shape[:-1], self.n_nodes)
        ones = torch.ones(self.neighbours.shape, dtype=torch.int32, device=self.neighbours.device)
        counts = torch.zeros(shape, dtype=torch.int32, device=self.neighbours.device)
        return counts.scatter_add(-1, self.neighbours, ones) > 0


class KnnGraph:
    """The paper's constructor: each node's K most cosine-similar other nodes (Eq. 1).

    Ties in similarity go to the lower node index, so the graph is a
    deterministic function of the node features.
    """

    def __init__(self, k: int) -> None:
        self.k = k

    def __call__(self, nodes: Tensor) -> Graph:
        """nodes: (..., n_nodes, dim) -> Graph with (..., n_nodes, k) neighbours."""
        n_nodes = nodes.shape[-2]
        cos = cosine_similarity_matrix(nodes)
        selectable = cos.detach().masked_fill(_eye_like(n_nodes, nodes.device), float("-inf"))
        neighbours = top_k_stable(selectable, self.k)
        return Graph(neighbours, cos.gather(-1, neighbours))


class UniformIidGraph:
    """Ablation: K neighbours drawn independently and uniformly from all nodes
    (duplicates and self loops allowed); cosine edge weights."""

    def __init__(self, k: int) -> None:
        self.k = k

    def __call__(self, nodes: Tensor) -> Graph:
        n_nodes = nodes.shape[-2]
        neighbours = torch.randint(0, n_nodes, (*nodes.shape[:-1], self.k), device=nodes.device)
        return Graph(neighbours, cosine_similarity_matrix(nodes).gather(-1, neighbours))


class UniformSubsetGraph:
    """Ablation: K distinct neighbours drawn uniformly among the other nodes
    (no self loop); cosine edge weights."""

    def __init__(self, k: int) -> None:
        self.k = k

    def __call__(self, nodes: Tensor) -> Graph:
        n_nodes = nodes.shape[-2]
        # Random scores, self excluded, then the top k: a uniform k-subset of the others.
        draws = torch.rand(*nodes.shape[:-1], n_nodes, device=nodes.device)
        draws = draws.masked_fill(_eye_like(n_nodes, nodes.device), -1.0)
        neighbours = top_k_stable(draws, self.k)
        return Graph(neighbours, cosine_similarity_matrix(nodes).gather(-1, neighbours))


class CompleteGraph:
    """Ablation "w/o graph": no latent structure, every node mixes all other nodes
    with equal weight 1. (Cutting all edges instead would leave the action token
    unable to reach the object slots, so the ablation could not plan at all.)"""

    def __call__(self, nodes: Tensor) -> Graph:
        n_nodes = nodes.shape[-2]
        others = torch.arange(n_nodes, device=nodes.device).expand(n_nodes, n_nodes)
        others = others[~_eye_like(n_nodes, nodes.device)].view(n_nodes, n_nodes - 1)
        neighbours = others.expand(*nodes.shape[:-2], n_nodes, n_nodes - 1)
        return Graph(neighbours, torch.ones(neighbours.shape, dtype=nodes.dtype, device=nodes.device))


class ActionToAllGraph:
    """Another constructor's graph plus one fixed edge from the action token (the LAST node) to
    every node, with weight 1.

    Why: with K = 2 cosine neighbours among the 6 nodes of a step, a trained WaG's slots may never pick the
    action token, and then no action reaches the objects (measured on our PushT checkpoint: the
    predicted slots did not change at all with the candidate actions). The latent edges among
    the other nodes are untouched. Not for graphs over slots alone (no action node there).
    """

    def __init__(self, base: KnnGraph | UniformIidGraph | UniformSubsetGraph | CompleteGraph) -> None:
        self.base = base

    def __call__(self, nodes: Tensor) -> Graph:
        graph = self.base(nodes)
        action = torch.full((*graph.neighbours.shape[:-1], 1), nodes.shape[-2] - 1, dtype=graph.neighbours.dtype,
                            device=nodes.device)
        ones = torch.ones(action.shape, dtype=graph.weights.dtype, device=nodes.device)
        return Graph(torch.cat([graph.neighbours, action], -1), torch.cat([graph.weights, ones], -1))


GraphConstructor = KnnGraph | UniformIidGraph | UniformSubsetGraph | CompleteGraph | ActionToAllGraph


def build_graph_constructor(kind: str, k: int, action_edges: str = "graph") -> GraphConstructor:
    """The constructor named by ``WagConfig.graph`` (and ``WagConfig.action_edges``)."""
    if kind == "knn":
        base: GraphConstructor = KnnGraph(k)
    elif kind == "uniform-iid":
        base = UniformIidGraph(k)
    elif kind == "uniform-subset":
        base = UniformSubsetGraph(k)
    elif kind == "none":
        base = CompleteGraph()
    else:
        raise ValueError(f"unknown graph kind {kind!r}")
    if action_edges == "graph":
        return base
    if action_edges == "all":
        return ActionToAllGraph(base)
    raise ValueError(f"unknown action_edges {action_edges!r}")
