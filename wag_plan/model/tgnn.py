"""Object-centric memory transition, part (a): temporal GNN + per-node memory (f_enc, Eq. 4).

Each memory node is updated by the paper's GRU or, with ``memory_update="residual"``, by its token
plus a learned change (``ResidualNodeUpdate``).

Nodes of a step are its 6 tokens. The slots and the proprio token are
*memory nodes*: each keeps a memory h^i, initialised from the first history
frame (H_t0 = S_t0) and updated every later step. The action token is an
*input-only* node: it sends messages to its graph neighbours but keeps no
memory, because it is given (observed or a planner's candidate), never
predicted. Memory nodes come first, so receivers are nodes ``0 .. n_memory - 1``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from wag_plan.model.graph import Graph


class _LearnedMessagePassing(nn.Module):
    """out_i = GELU(W_self LN(x_i) + m_i) for the first n_receivers nodes (dim -> width, fed to the
    node update), where m_i, what node i hears from its neighbours, is the subclass's ``_heard``.
    The node update's input layer (the GRU's input gates, or ``ResidualNodeUpdate.input_weight``) is
    the second layer of this MLP, so the TGNN ends in its hidden width
    rather than projecting back to dim first (one matmul fewer per node and step, which the
    planning latency budget needs). Subclasses create ``self_weight`` (dim -> width) themselves,
    where their weights were always drawn in that order, so a seed gives the weights it gave; a
    subclass whose W_self is not one matrix overrides ``_own``."""

    self_weight: nn.Linear

    def __init__(self, dim: int, width: int) -> None:
        super().__init__()
        self.out_dim = width
        self.norm = nn.LayerNorm(dim)

    def _own(self, normed: Tensor, n_receivers: int) -> Tensor:
        """W_self LN(x_i) + b: normed (batch, n_nodes, dim) -> (batch, n_receivers, width)."""
        return self.self_weight(normed[..., :n_receivers, :])

    def _heard(self, normed: Tensor, graph: Graph, n_receivers: int) -> Tensor:
        """normed: LN(nodes), (batch, n_nodes, dim) -> (batch, n_receivers, width)."""
        raise NotImplementedError

    def messages(self, nodes: Tensor, graph: Graph, n_receivers: int) -> Tensor:
        """What the first n_receivers nodes hear: (batch, n_nodes, dim) -> (batch, n_receivers, width)."""
        return self._heard(self.norm(nodes), graph, n_receivers)

    def forward(self, nodes: Tensor, graph: Graph, n_receivers: int) -> Tensor:
        """nodes: (batch, n_nodes, dim) -> (batch, n_receivers, width) for the first n_receivers nodes."""
        normed = self.norm(nodes)
        return F.gelu(self._own(normed, n_receivers) + self._heard(normed, graph, n_receivers))


class TemporalGnn(_LearnedMessagePassing):
    """One round of learned message passing on a step's graph (TGNN_theta_g), GraphSAGE-style.

    a_i = (1/|N(i)|) sum_{j in N(i)} w_ij LN(x_j)   (cosine-weighted neighbour mean)
    out_i = GELU(W_self LN(x_i) + W_nbr a_i + b)
    """

    def __init__(self, dim: int, width: int) -> None:
        super().__init__(dim, width)
        self.self_weight = nn.Linear(dim, width)
        self.neighbour_weight = nn.Linear(dim, width, bias=False)

    def _heard(self, normed: Tensor, graph: Graph, n_receivers: int) -> Tensor:
        adjacency = graph.adjacency()[..., :n_receivers, :]  # (batch, n_receivers, n_nodes)
        return self.neighbour_weight(adjacency @ normed / graph.n_neighbours)


class EdgeMlpGnn(_LearnedMessagePassing):
    """Message passing whose messages are a nonlinear function of both endpoints (not in the paper).

    e_ij = ReLU(W_recv LN(x_i) + W_send LN(x_j) + b)    (an edge MLP's hidden layer on [x_i, x_j])
    a_i = (1/|N(i)|) sum_{j in N(i)} w_ij e_ij
    out_i = GELU(W_self LN(x_i) + W_msg a_i)
    TemporalGnn averages its neighbours' features *before* any nonlinearity, so
    what a node hears cannot depend on how it stands relative to the sender
    (the block's motion depends on where the agent touches it). Splitting the
    edge layer into a receiver and a sender matmul costs one node-level matmul
    each, not one per edge; only the ReLU runs per edge (GELU's erf there cost
    more than the matmuls on a CPU).
    """

    def __init__(self, dim: int, width: int) -> None:
        super().__init__(dim, width)
        self.receiver_weight = nn.Linear(dim, width)
        self.sender_weight = nn.Linear(dim, width, bias=False)
        self.self_weight = nn.Linear(dim, width)
        self.message_weight = nn.Linear(width, width, bias=False)

    def _heard(self, normed: Tensor, graph: Graph, n_receivers: int) -> Tensor:
        receivers = self.receiver_weight(normed[..., :n_receivers, :])  # (batch, n_receivers, width)
        senders = self.sender_weight(normed)  # (batch, n_nodes, width)
        neighbours = graph.neighbours[..., :n_receivers, :]  # (batch, n_receivers, k)
        batch, _, k = neighbours.shape
        listed = torch.gather(senders, 1, neighbours.reshape(batch, -1, 1).expand(-1, -1, senders.shape[-1]))
        edges = F.relu(receivers[..., None, :] + listed.view(batch, n_receivers, k, -1))  # (batch, n_recv, k, width)
        weighted = (graph.weights[..., :n_receivers, :, None] * edges).sum(dim=-2)
        return self.message_weight(weighted / graph.n_neighbours)


class TypedGnn(_LearnedMessagePassing):
    """Message passing whose weights depend on which token sends and which receives (not in the paper).

    a_i = (1/|N(i)|) sum_{j in N(i)} w_ij W_j LN(x_j)      (W_j: sender j's own matrix)
    out_i = GELU(W_self,i LN(x_i) + a_i)                    (W_self,i: receiver i's own matrix)
    The tokens of a step come in a fixed order (background, goal zone, block, agent, proprio,
    action), so a token's index is its type, as a relation is in R-GCN. TemporalGnn applies one
    W_nbr to the neighbours' mean: what the block hears of the agent's position and of the
    action is summed into the same features before any nonlinearity, and one W_self serves every
    node, so it cannot tell the block from the agent when their tokens share feature columns
    (the pose tokens do). Here, with every node a neighbour, out_i is the first layer of an MLP
    over the concatenated tokens, the MLP baseline's form; the graph chooses which of its inputs
    each node reads. As cheap as TemporalGnn: one (dim x width) matmul per node.
    """

    def __init__(self, dim: int, width: int, n_nodes: int) -> None:
        super().__init__(dim, width)
        bound = dim ** -0.5  # nn.Linear's default init, per matrix
        self.self_weights = nn.Parameter(torch.empty(n_nodes, dim, width).uniform_(-bound, bound))
        self.self_bias = nn.Parameter(torch.empty(n_nodes, width).uniform_(-bound, bound))
        self.sender_weights = nn.Parameter(torch.empty(n_nodes, dim, width).uniform_(-bound, bound))

    def _heard(self, normed: Tensor, graph: Graph, n_receivers: int) -> Tensor:
        sent = torch.einsum("...nd,ndw->...nw", normed, self.sender_weights)  # what each token says, (batch, n_nodes, width)
        adjacency = graph.adjacency()[..., :n_receivers, :]
        return adjacency @ sent / graph.n_neighbours

    def _own(self, normed: Tensor, n_receivers: int) -> Tensor:
        own = torch.einsum("...nd,ndw->...nw", normed[..., :n_receivers, :], self.self_weights[:n_receivers])
        return own + self.self_bias[:n_receivers]


class NeighbourMean(nn.Module):
    """Ablation "w/o TGNN": no learned message passing, only the parameter-free
    cosine-weighted neighbour mean added to a node's own features, so the
    graph still carries the action to the objects. (batch, n_nodes, dim) -> (batch, n_receivers, dim)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.out_dim = dim

    def forward(self, nodes: Tensor, graph: Graph, n_receivers: int) -> Tensor:
        adjacency = graph.adjacency()[..., :n_receivers, :]
        return nodes[..., :n_receivers, :] + adjacency @ nodes / graph.n_neighbours


MessagePassing = TemporalGnn | EdgeMlpGnn | TypedGnn | NeighbourMean


def build_message_passing(tgnn: bool, dim: int, width: int, messages: str, n_nodes: int) -> MessagePassing:
    """The TGNN (node-feature messages, per-edge ones with ``messages="edge"``, per-token weights with
    ``"typed"`` for ``n_nodes`` tokens a step), or its ablation."""
    if not tgnn:
        return NeighbourMean(dim)
    if messages == "edge":
        return EdgeMlpGnn(dim, width)
    if messages == "typed":
        return TypedGnn(dim, width, n_nodes)
    return TemporalGnn(dim, width)


class NodeGru(nn.Module):
    """A GRU cell applied to every memory node independently, with shared weights.

    r = sigmoid(W_r x + U_r h), z = sigmoid(W_z x + U_z h), n = tanh(W_n x + r * (U_n h)),
    h' = (1 - z) * n + z * h (the standard GRU; initialised like ``nn.GRUCell``).
    inputs: (batch, n_memory, input_dim); memory: (batch or 1, n_memory, dim) -> (batch, n_memory, dim).
    Written out rather than ``nn.GRUCell`` so that a memory of batch 1 (the
    history all of a planner's candidates share) has its half of the gates
    computed once and broadcast, instead of being copied per candidate.
    """

    def __init__(self, input_dim: int, dim: int) -> None:
        super().__init__()
        self.input_gates = nn.Linear(input_dim, 3 * dim)
        self.hidden_gates = nn.Linear(dim, 3 * dim)
        bound = dim ** -0.5
        for parameter in self.parameters():
            nn.init.uniform_(parameter, -bound, bound)

    def forward(self, inputs: Tensor, memory: Tensor, anchor: Tensor | None = None) -> Tensor:
        """``anchor`` is unused: the GRU gates between the memory and its own candidate."""
        in_r, in_z, in_n = self.input_gates(inputs).chunk(3, dim=-1)
        h_r, h_z, h_n = self.hidden_gates(memory).chunk(3, dim=-1)
        reset = torch.sigmoid(in_r + h_r)
        update = torch.sigmoid(in_z + h_z)
        candidate = torch.tanh(in_n + reset * h_n)
        return candidate + update * (memory - candidate)


class ResidualNodeUpdate(nn.Module):
    """A memory node's next state as a token plus a learned change (not in the paper).

    h' = anchor + W_out GELU(W_in u + W_mem LN(h)),   W_out initialised to zero
    u: what the TGNN gives the node (batch, n_memory, input_dim); h: its memory (batch or 1,
    n_memory, dim); anchor: the token the change is added to (batch or 1, n_memory, dim): the
    memory itself past the history, the observed token inside it. -> (batch, n_memory, dim).

    Why: a GRU's next state is a convex mix of its memory and a tanh candidate in [-1, 1], so
    a memory entry beyond +-1 can only shrink towards that range; on the state tokens one entry
    in ten of the block and agent lies beyond it (up to 6.5). To move the block by a few pixels
    the GRU's candidate must rebuild the memory to that precision. Here, as in the MLP
    baseline, the change is what is learned and an untrained node copies its anchor.
    """

    def __init__(self, input_dim: int, dim: int, width: int) -> None:
        super().__init__()
        self.input_weight = nn.Linear(input_dim, width)
        self.memory_norm = nn.LayerNorm(dim)
        self.memory_weight = nn.Linear(dim, width, bias=False)
        self.change = nn.Linear(width, dim)
        nn.init.zeros_(self.change.weight)
        nn.init.zeros_(self.change.bias)

    def forward(self, inputs: Tensor, memory: Tensor, anchor: Tensor | None = None) -> Tensor:
        # Two matmuls added rather than one on the concatenation, so that a memory of batch 1 (a
        # planner's shared history) is transformed once and broadcast over the candidates.
        hidden = F.gelu(self.input_weight(inputs) + self.memory_weight(self.memory_norm(memory)))
        return (memory if anchor is None else anchor) + self.change(hidden)


NodeUpdate = NodeGru | ResidualNodeUpdate


def build_node_update(kind: str, input_dim: int, dim: int, width: int) -> NodeUpdate:
    """How memory nodes take in the TGNN's output: the paper's GRU or the residual update."""
    if kind == "gru":
        return NodeGru(input_dim, dim)
    if kind == "residual":
        return ResidualNodeUpdate(input_dim, dim, width)
    raise ValueError(f"unknown memory update {kind!r}")


class TransitionEncoder(nn.Module):
    """f_enc: H_t = MemGRU(TGNN(G_t^dagger), H_{t-1}) over the observed history (Eq. 4), or with
    ``memory_update="residual"`` H_t = S_t + change(TGNN(G_t^dagger), H_{t-1}), where a masked
    slot's S_t is its memory H_{t-1} (the mask token says nothing of where the object is)."""

    def __init__(self, message_passing: MessagePassing, memory_update: NodeUpdate, n_memory: int) -> None:
        super().__init__()
        self.message_passing = message_passing
        self.memory_update = memory_update
        self.n_memory = n_memory

    def initial_memory(self, first_frame: Tensor) -> Tensor:
        """H_t0 = S_t0: the first history frame's memory nodes. (batch, n_tokens, dim) -> (batch, n_memory, dim)."""
        return first_frame[:, : self.n_memory]

    def step(self, memory: Tensor, frame: Tensor, graph: Graph, hidden: Tensor | None = None) -> Tensor:
        """memory: (batch, n_memory, dim); frame: (batch, n_tokens, dim), masked slots already
        replaced; graph: the frame's graph; hidden: (batch, n_slots) bool, the masked slots, or None.
        Returns the next memory (batch, n_memory, dim)."""
        # A residual update adds its change to the observed tokens: inside the history the memory
        # follows the observations, and what it learns is what they do not show (e.g. velocity).
        anchor = frame[:, : self.n_memory]
        if hidden is not None:
            keep = torch.cat([hidden, hidden.new_zeros(hidden.shape[0], self.n_memory - hidden.shape[1])], dim=1)
            anchor = torch.where(keep[..., None], memory, anchor)
        return self.memory_update(self.message_passing(frame, graph, self.n_memory), memory, anchor)

    def forward(self, frames: Sequence[Tensor], graphs: Sequence[Graph], hidden: Tensor | None = None) -> list[Tensor]:
        """frames: T_h tensors (batch_t, n_tokens, dim); graphs: the T_h - 1 graphs of frames[1:]
        (H_t0 = S_t0 reads no graph, so the first frame's is never built); hidden: (batch, n_slots)
        bool, the slots masked in frames[1:], or None. Returns the memories H_t0 .. H_t, each
        (batch, n_memory, dim)."""
        if len(graphs) != len(frames) - 1:
            raise ValueError(f"expected the graphs of frames[1:] ({len(frames) - 1}), got {len(graphs)}")
        memories = [self.initial_memory(frames[0])]
        for frame, graph in zip(frames[1:], graphs):
            memories.append(self.step(memories[-1], frame, graph, hidden))
        return memories
