"""Training objectives of the slot encoder.

supervised:   reconstruction + cross-entropy between each slot's attention / alpha
              mask and its object's ground-truth mask under the fixed assignment
              slot 0 background (+ walls), 1 goal zone, 2 block, 3 agent. Small
              objects get larger class weights (the agent is ~12 of 4096 pixels).
unsupervised: reconstruction only, foreground pixels (not near-white) weighted up so
              the tiny agent and the block matter against the white background.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from wag_plan.encoders.slot_attention import patchify


@dataclass(frozen=True)
class LossConfig:
    class_weights: tuple[float, float, float, float] = (1.0, 2.0, 4.0, 16.0)  # bg, goal, block, agent
    attn_weight: float = 0.5       # CE on the attention masks (32 x 32 grid)
    alpha_weight: float = 0.5      # CE on the decoder alpha masks (64 x 64)
    recon_weight: float = 1.0
    position_weight: float = 1.0   # slot centre head vs the (detached) attention centroid
    fg_weight: float = 10.0        # unsupervised: weight of non-white pixels in the MSE
    fg_threshold: float = 0.9      # a pixel is foreground if some channel is below this (in [-1, 1])


def _soft_targets(masks: torch.Tensor, n_slots: int, grid: int) -> torch.Tensor:
    """(B, H, W) ids -> (B, S, grid, grid) object fractions per attention cell (area average)."""
    one_hot = F.one_hot(masks.long(), n_slots).permute(0, 3, 1, 2).float()
    return F.adaptive_avg_pool2d(one_hot, grid)


def decoded_targets(x: torch.Tensor, masks: torch.Tensor | None, patch: int,
                    cells: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The pixels a ``model(x, cells)`` pass decoded: x (B, 3, M, p*p), masks (B, M, p*p)."""
    xp = patchify(x, patch)
    mp = patchify(masks[:, None], patch)[:, 0] if masks is not None else None
    if cells is not None:
        xp = xp[:, :, cells]
        mp = mp[:, cells] if mp is not None else None
    return xp, mp


def supervised_loss(out: dict[str, torch.Tensor], x: torch.Tensor, masks: torch.Tensor,
                    cfg: LossConfig, patch: int = 2, cells: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """out: ``model(x, cells)``; x (B, 3, H, W) in [-1, 1]; masks (B, H, W) object ids."""
    n_slots = out["alpha_logits"].shape[1]
    w = torch.tensor(cfg.class_weights, device=x.device)
    grid = out["attn_logits"].shape[-1]
    target = _soft_targets(masks, n_slots, grid)
    x, masks = decoded_targets(x, masks, patch, cells)
    logp = out["attn_logits"].log_softmax(dim=1)
    cell_w = (target * w[None, :, None, None]).sum(1)
    attn_ce = -(target * logp).sum(1).mul(cell_w).sum() / cell_w.sum()
    alpha_ce = F.cross_entropy(out["alpha_logits"], masks.long(), weight=w)
    pix_w = w[masks.long()]
    recon = ((out["recon"] - x) ** 2).mean(1).mul(pix_w).sum() / pix_w.sum()
    pos = position_loss(out)
    total = (cfg.recon_weight * recon + cfg.attn_weight * attn_ce + cfg.alpha_weight * alpha_ce
             + cfg.position_weight * pos)
    return {"loss": total, "recon": recon.detach(), "attn_ce": attn_ce.detach(), "alpha_ce": alpha_ce.detach(),
            "pos": pos.detach()}


def position_loss(out: dict[str, torch.Tensor]) -> torch.Tensor:
    """MSE (in units of the image side, x10 to be on the scale of the other terms) between each
    slot's predicted centre and the centroid of its attention, which is computed from the image."""
    return 10.0 * ((out["positions"] - out["centroids"].detach()) ** 2).mean()


def unsupervised_loss(out: dict[str, torch.Tensor], x: torch.Tensor, cfg: LossConfig, patch: int = 2,
                      cells: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    x, _ = decoded_targets(x, None, patch, cells)
    fg = (x < cfg.fg_threshold).any(1).float()
    pix_w = 1.0 + (cfg.fg_weight - 1.0) * fg
    recon = ((out["recon"] - x) ** 2).mean(1).mul(pix_w).sum() / pix_w.sum()
    pos = position_loss(out)
    return {"loss": cfg.recon_weight * recon + cfg.position_weight * pos, "recon": recon.detach(),
            "pos": pos.detach()}
