"""The World-as-Graph predictor: every paper component, assembled (Algorithm 1).

Training step on a window of T_h history + T_p future frames:
  1. tokens of the history frames, (batch, T_h, 6, dim);
  2. G_t = Gamma_K(S_t) for every history frame, on the unmasked tokens (Alg. 1, line 3);
  3. the masker picks M slots from the graphs; they become the mask token in
     history frames 1 .. T_h - 1 (frame 0 stays visible);
  4. H_t0 = S_t0, then H_t = MemGRU(TGNN(G_t^dagger), H_{t-1}) (or the residual node update);
  5. g_mask reads the masked slots back from H_t  -> L_mask;
  6. the memory predictor rolls H forward T_p steps on graphs rebuilt from the
     memories, with the given action tokens; g_proj / the proprio head read
     out the future slots and proprio                 -> L_futu.
At inference nothing is masked and step 5 is skipped.
"""

from __future__ import annotations

import torch
from torch import Tensor

from wag_plan.model.config import WagConfig
from wag_plan.model.graph import build_graph_constructor
from wag_plan.model.heads import MaskedStateHead, ProjectionHead, ProprioHead
from wag_plan.model.masking import SINGLE_PROCESS, BatchShard, MaskToken, build_masker
from wag_plan.model.memory_predictor import DirectFuturePredictor, MemoryPredictor
from wag_plan.model.rollout import (LatentPredictor, LossParts, WindowBatch, check_window, future_loss,
                                    masked_state_loss)
from wag_plan.model.tgnn import NodeUpdate, TransitionEncoder, build_message_passing, build_node_update
from wag_plan.model.tokens import FrameTokenizer


# Checkpoints written before the memory update was a choice named the GRUs after themselves.
_RENAMED = {"encoder.memory_gru.": "encoder.memory_update.",
            "future_predictor.predictor_gru.": "future_predictor.predictor_update."}


def _rename_gru_keys(state_dict: dict, prefix: str, *_: object) -> None:
    for key in [k for k in state_dict if k.startswith(prefix)]:
        for old, new in _RENAMED.items():
            if key.startswith(prefix + old):
                state_dict[prefix + new + key[len(prefix + old):]] = state_dict.pop(key)


class WagPredictor(LatentPredictor):
    """World-as-Graph latent predictor over [slot_0 .. slot_3, proprio, action] tokens."""

    def __init__(self, config: WagConfig) -> None:
        super().__init__()
        c = self.config = config
        dim = c.slot_dim
        self.n_memory = c.n_slots + 1  # slots + proprio; the action token keeps no memory
        self.tokenizer = FrameTokenizer(c.n_slots, dim, c.proprio_dim, c.action_dim)
        self.graph_constructor = build_graph_constructor(c.graph, c.k_neighbours, c.action_edges)
        self.masker = build_masker(c.masking, c.n_slots, c.mask_budget, c.mask_scope)
        self.mask_token = MaskToken(dim)
        message_passing = build_message_passing(c.tgnn, dim, c.mlp_width, c.messages, c.n_tokens)
        def node_update() -> NodeUpdate:
            return build_node_update(c.memory_update, message_passing.out_dim, dim, c.mlp_width)
        self.encoder = TransitionEncoder(message_passing, node_update(), self.n_memory)
        if c.memory_predictor:
            self.future_predictor: MemoryPredictor | DirectFuturePredictor = MemoryPredictor(
                self.graph_constructor, message_passing, node_update())
        else:
            self.future_predictor = DirectFuturePredictor(dim, c.pred_len)
        self.masked_state_head = MaskedStateHead(dim, c.mlp_width)
        self.projection_head = ProjectionHead(dim, c.mlp_width)
        self.proprio_head = ProprioHead(dim, c.proprio_head_width, c.proprio_dim)
        self._register_load_state_dict_pre_hook(_rename_gru_keys)

    @property
    def max_chunk(self) -> int | None:
        # The paper recurses Eq. 6 up to any horizon; the direct read-out ablation only knows T_p steps.
        if self.config.memory_predictor and self.config.beyond_horizon == "memory":
            return None
        return self.config.pred_len

    @property
    def future_loss_is_rollout_loss(self) -> bool:
        # Unmasked history and deterministic graphs: forward's T_p future frames are then the rollout's
        # (one chunk of T_p either way; the same memories, up to float rounding of batch shapes).
        return self.config.masking == "none" and self.config.graph in ("knn", "none")

    def read_out(self, memories: Tensor) -> tuple[Tensor, Tensor]:
        """memories: (batch, steps, n_memory, dim) -> slots (batch, steps, n_slots, dim), proprio (batch, steps, 4)."""
        n_slots = self.config.n_slots
        return self.projection_head(memories[..., :n_slots, :]), self.proprio_head(memories[..., n_slots, :])

    def _future(self, last_memory: Tensor, next_actions: Tensor, final_only: bool = False) -> tuple[Tensor, Tensor]:
        """next_actions: (batch, steps, 10), block k leads to future frame k."""
        memories = self.future_predictor(last_memory, self.tokenizer.action_encoder(next_actions))
        return self.read_out(memories[:, -1:] if final_only else memories)

    def predict_chunk(self, history_slots: Tensor, history_proprio: Tensor, history_actions: Tensor,
                      next_actions: Tensor, final_only: bool = False) -> tuple[Tensor, Tensor]:
        history_len = self.config.history_len
        frames = []
        for t in range(history_len):
            # Frames before the last keep the history's batch (1 when shared); the last
            # frame's action token is candidate block 0, so it has the candidates' batch.
            action = history_actions[:, t] if t < history_len - 1 else next_actions[:, 0]
            frames.append(self.tokenizer(history_slots[:, t], history_proprio[:, t], action))
        memories = self.encoder(frames, [self.graph_constructor(frame) for frame in frames[1:]])
        return self._future(memories[-1], next_actions, final_only)

    def forward(self, window: WindowBatch, shard: BatchShard = SINGLE_PROCESS) -> LossParts:
        """Training losses of a window batch (Algorithm 1, one iteration)."""
        c = self.config
        check_window(c, window)
        history_len = c.history_len
        tokens = self.tokenizer(window.slots[:, :history_len], window.proprio[:, :history_len],
                                window.actions[:, :history_len])  # (batch, T_h, 6, dim)
        # Edges come from the unmasked tokens; the masked slots' features are then hidden (Alg. 1).
        history_graphs = self.graph_constructor(tokens)
        slot_mask = self.masker.select(history_graphs, shard)  # (batch, n_slots)
        visible = self.mask_token.apply_to_history(tokens, slot_mask)
        memories = self.encoder([visible[:, t] for t in range(history_len)],
                                [history_graphs.at(t) for t in range(1, history_len)], slot_mask)
        recovered = self.masked_state_head(torch.stack(memories[1:], dim=1)[:, :, : c.n_slots])
        loss_mask = masked_state_loss(recovered, window.slots[:, 1:history_len], slot_mask)
        pred_slots, pred_proprio = self._future(memories[-1], window.actions[:, history_len - 1:])
        loss_futu = future_loss(pred_slots, pred_proprio, window.slots[:, history_len:],
                                window.proprio[:, history_len:], c.proprio_loss_weight)
        return LossParts(c.lambda_mask * loss_mask + c.lambda_futu * loss_futu, loss_mask, loss_futu)
