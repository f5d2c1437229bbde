"""Object-centric memory transition, part (b): the memory-driven future predictor (f_pred, Eq. 6).

Past the observed history there are no observations, so the graph is rebuilt
on the memories themselves: G_hat_{t-1} = Gamma_K(H_{t-1}); the same TGNN as
the encoder passes messages on it, and the predictor's own GRU (or residual
update) evolves the memory: H_t = f_pred(G_hat_{t-1}, H_{t-1}).

The action token of frame t - 1 (the block that leads to frame t) joins the
memory nodes as the input-only node, exactly as it does in the encoder; it is
always the given action block, never a prediction.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from wag_plan.model.graph import GraphConstructor
from wag_plan.model.tgnn import MessagePassing, NodeUpdate


class MemoryPredictor(nn.Module):
    """f_pred: rebuilds the graph on the memories at every future step and evolves them."""

    def __init__(self, graph_constructor: GraphConstructor, message_passing: MessagePassing,
                 predictor_update: NodeUpdate) -> None:
        super().__init__()
        self.graph_constructor = graph_constructor
        self.message_passing = message_passing  # shared with the TransitionEncoder (the paper's "same TGNN")
        self.predictor_update = predictor_update  # its own weights, not the encoder's (the paper's own GRU)

    def step(self, memory: Tensor, action_token: Tensor) -> Tensor:
        """memory: (batch, n_memory, dim) H_{t-1}; action_token: (batch, dim) of frame t - 1.
        Returns H_t: (batch, n_memory, dim)."""
        memory = memory.expand(action_token.shape[0], -1, -1)
        nodes = torch.cat([memory, action_token[:, None, :]], dim=1)
        graph = self.graph_constructor(nodes)
        return self.predictor_update(self.message_passing(nodes, graph, memory.shape[1]), memory)

    def forward(self, memory: Tensor, action_tokens: Tensor) -> Tensor:
        """memory: (batch, n_memory, dim) last history memory; action_tokens: (batch, steps, dim),
        token k leads to future frame k. Returns future memories (batch, steps, n_memory, dim)."""
        future = []
        for k in range(action_tokens.shape[1]):
            memory = self.step(memory, action_tokens[:, k])
            future.append(memory)
        return torch.stack(future, dim=1)


class DirectFuturePredictor(nn.Module):
    """Ablation "w/o memory predictor": no memory recursion and no graph past the history.

    Future frame k is read from the last history memory plus a learned step
    embedding and the running sum of the action tokens leading to it:
    H_{t+k} = H_t + e_k + W (a_t + ... + a_{t+k-1}). It covers at most T_p steps;
    longer rollouts slide the history window.
    """

    def __init__(self, dim: int, pred_len: int) -> None:
        super().__init__()
        self.step_embedding = nn.Parameter(torch.zeros(pred_len, dim))
        self.action_mix = nn.Linear(dim, dim)

    def forward(self, memory: Tensor, action_tokens: Tensor) -> Tensor:
        steps = action_tokens.shape[1]
        if steps > self.step_embedding.shape[0]:
            raise ValueError(f"the direct future predictor covers at most {self.step_embedding.shape[0]} steps, "
                             f"asked for {steps}")
        actions_so_far = self.action_mix(action_tokens.cumsum(dim=1))  # (batch, steps, dim)
        return memory[:, None] + self.step_embedding[:steps, None, :] + actions_so_far[:, :, None, :]
