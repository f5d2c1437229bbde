"""The C-JEPA baseline predictor under the same interface as WaG.

A full-attention Transformer over all T x 6 tokens of a window (T = T_h + the
frames to predict). Every token gets a learned time embedding (its frame) and
a token-type embedding (slot k, proprio or action: without it the 4 future
mask tokens of a frame would be indistinguishable, as our slots keep a fixed
order). Future frames enter as the mask token in their slot and proprio
places, beside their given action tokens; the last frame has no following
action block, so its action place is a mask token too. One of the 4 slots,
drawn at random per sample, is masked in every history frame but the first.

Attention is full (bidirectional) by default, as in C-JEPA: the future frames
carry no observation, so nothing leaks, though a frame's prediction may read
the action blocks taken after it. ``attention="causal"`` restricts it frame by
frame (see ``frame_causal_mask``).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from wag_plan.model.config import CJepaConfig
from wag_plan.model.masking import SINGLE_PROCESS, BatchShard, MaskToken, RandomMasker
from wag_plan.model.rollout import (LatentPredictor, LossParts, WindowBatch, check_window, future_loss,
                                    masked_state_loss)
from wag_plan.model.tokens import FrameTokenizer, action_index


def frame_causal_mask(n_frames: int, n_tokens: int, action_token: int, device: torch.device) -> Tensor:
    """Boolean attention mask, True = may NOT attend, over (frame, token) flattened frame-major.

    A query sees every token of earlier frames; within its own frame, the state
    tokens (slots, proprio) are seen by all, while the action token (the block
    taken FROM this frame, which cannot shape the frame itself) is seen only by
    itself. (n_frames * n_tokens, n_frames * n_tokens).
    """
    frame = torch.arange(n_frames, device=device).repeat_interleave(n_tokens)
    kind = torch.arange(n_tokens, device=device).repeat(n_frames)
    earlier = frame[None, :] < frame[:, None]
    same = frame[None, :] == frame[:, None]
    key_is_state = kind[None, :] != action_token
    query_is_action = kind[:, None] == action_token
    allowed = earlier | (same & (key_is_state | query_is_action))
    return ~allowed


class CJepaPredictor(LatentPredictor):
    """C-JEPA: masked-slot + future prediction with one Transformer over the whole window."""

    def __init__(self, config: CJepaConfig) -> None:
        super().__init__()
        c = self.config = config
        dim = c.slot_dim
        self.tokenizer = FrameTokenizer(c.n_slots, dim, c.proprio_dim, c.action_dim)
        self.mask_token = MaskToken(dim)
        self.masker = RandomMasker(c.n_slots, c.mask_budget, "instance") if c.mask_budget > 0 else None
        self.time_embedding = nn.Parameter(torch.randn(c.history_len + c.pred_len, dim) * 0.02)
        self.token_type_embedding = nn.Parameter(torch.randn(c.n_tokens, dim) * 0.02)
        layer = nn.TransformerEncoderLayer(dim, c.n_heads, c.mlp_width, c.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, c.depth, enable_nested_tensor=False)
        self.final_norm = nn.LayerNorm(dim)
        self.slot_head = nn.Linear(dim, dim)
        self.proprio_head = nn.Linear(dim, c.proprio_dim)

    def _attend(self, history_tokens: Tensor, next_actions: Tensor) -> Tensor:
        """history_tokens: (batch, T_h, 6, dim); next_actions: (batch, steps, 10), block 0 already in
        the last history frame. Returns the output tokens (batch, T_h + steps, 6, dim)."""
        c = self.config
        batch, steps = next_actions.shape[:2]
        n_slots, dim = c.n_slots, c.slot_dim
        hidden = self.mask_token.token.expand(batch, steps, n_slots + 1, dim)  # future slots + proprio
        following = self.tokenizer.action_encoder(next_actions[:, 1:])  # actions taken from future frames
        following = torch.cat([following, self.mask_token.token.expand(batch, 1, dim)], dim=1)
        future_tokens = torch.cat([hidden, following[:, :, None, :]], dim=2)
        tokens = torch.cat([history_tokens.expand(batch, -1, -1, -1), future_tokens], dim=1)
        frames = tokens.shape[1]
        tokens = tokens + self.time_embedding[:frames, None, :] + self.token_type_embedding
        mask = None
        if c.attention == "causal":
            mask = frame_causal_mask(frames, c.n_tokens, action_index(c.n_slots), tokens.device)
        out = self.transformer(tokens.reshape(batch, frames * c.n_tokens, dim), mask=mask)
        return self.final_norm(out).view(batch, frames, c.n_tokens, dim)

    def _read_future(self, out: Tensor) -> tuple[Tensor, Tensor]:
        future = out[:, self.config.history_len:]
        n_slots = self.config.n_slots
        return self.slot_head(future[:, :, :n_slots]), self.proprio_head(future[:, :, n_slots])

    def predict_chunk(self, history_slots: Tensor, history_proprio: Tensor, history_actions: Tensor,
                      next_actions: Tensor, final_only: bool = False) -> tuple[Tensor, Tensor]:
        batch = next_actions.shape[0]
        actions = torch.cat([history_actions.expand(batch, -1, -1), next_actions[:, :1]], dim=1)
        tokens = self.tokenizer(history_slots, history_proprio, actions)
        slots, proprio = self._read_future(self._attend(tokens, next_actions))
        # Every future frame attends to every other, so all are computed and read out; C-JEPA saves nothing.
        return (slots[:, -1:], proprio[:, -1:]) if final_only else (slots, proprio)

    def forward(self, window: WindowBatch, shard: BatchShard = SINGLE_PROCESS) -> LossParts:
        c = self.config
        check_window(c, window)
        history_len = c.history_len
        batch = window.slots.shape[0]
        tokens = self.tokenizer(window.slots[:, :history_len], window.proprio[:, :history_len],
                                window.actions[:, :history_len])
        if self.masker is None:
            slot_mask = torch.zeros(batch, c.n_slots, dtype=torch.bool, device=tokens.device)
        else:
            slot_mask = self.masker.draw(batch, tokens.device, shard)
        out = self._attend(self.mask_token.apply_to_history(tokens, slot_mask), window.actions[:, history_len - 1:])
        recovered = self.slot_head(out[:, 1:history_len, : c.n_slots])
        loss_mask = masked_state_loss(recovered, window.slots[:, 1:history_len], slot_mask)
        pred_slots, pred_proprio = self._read_future(out)
        loss_futu = future_loss(pred_slots, pred_proprio, window.slots[:, history_len:],
                                window.proprio[:, history_len:], c.proprio_loss_weight)
        return LossParts(c.lambda_mask * loss_mask + c.lambda_futu * loss_futu, loss_mask, loss_futu)
