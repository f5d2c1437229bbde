"""Slot Attention autoencoder for 64 x 64 PushT frames: 4 slots of 128, fixed slot order.

    frame (B, 3, 64, 64)
      -> CNN (one stride-2 conv: a 32 x 32 feature grid keeps the ~10-pixel agent)
      -> + learned position embedding -> LayerNorm + MLP     (B, N = 1024, feat_dim)
      -> Slot Attention with learned per-slot initial queries (no sampling noise:
         slot k starts from the same query in every image, so it binds the same
         object and the order is fixed; BO-QSA straight-through + implicit gradient)
      -> slots (B, 4, 128)
    decoder: spatial broadcast of each slot on a 32 x 32 grid, pixel-wise MLP, each
    cell emits a 2 x 2 patch of RGB + alpha logits (pixel shuffle) -> per-slot alpha
    masks at full 64 x 64 resolution, softmax over slots, alpha-composited recon.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from wag_plan.encoders.protocol import hash_config_and_weights

SLOT_KIND = "slot_encoder"
OBJECTIVES = ("supervised", "unsupervised")


@dataclass(frozen=True)
class SlotEncoderConfig:
    objective: str = "supervised"   # how the slots were taught to bind objects (see training.py)
    image_size: int = 64
    n_slots: int = 4
    slot_dim: int = 128
    cnn_channels: int = 64
    feature_stride: int = 2         # 64 / 2 = 32 x 32 attention grid
    feat_dim: int = 64              # per-location feature size fed to attention
    n_iters: int = 3
    mlp_hidden: int = 256           # slot update MLP
    decoder_hidden: int = 64
    decoder_patch: int = 2          # each decoder cell emits patch x patch pixels
    decoder_freqs: int = 5          # Fourier frequencies of the slot-relative cell coordinates
    full_res_attention: bool = False  # attend over 64 x 64 (context upsampled + per-pixel colour): ~3x slower
    implicit_grad: bool = True      # detach slots before the last iteration (stable training)
    bo_qsa: bool = True             # straight-through gradient to the learned queries

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.image_size % self.feature_stride or self.image_size % self.decoder_patch:
            raise ValueError("image_size must be divisible by feature_stride and decoder_patch")

    @property
    def grid(self) -> int:
        return self.image_size // self.feature_stride

    @property
    def attn_grid(self) -> int:
        return self.image_size if self.full_res_attention else self.grid

    @property
    def decoder_grid(self) -> int:
        return self.image_size // self.decoder_patch


def _coord_grid(size: int) -> torch.Tensor:
    """(size*size, 4) pixel-centre coordinates x, y, 1-x, 1-y in [0, 1], row-major."""
    c = (torch.arange(size, dtype=torch.float32) + 0.5) / size
    yy, xx = torch.meshgrid(c, c, indexing="ij")
    g = torch.stack([xx, yy], dim=-1).reshape(-1, 2)
    return torch.cat([g, 1.0 - g], dim=-1)


def pixels_to_tensor(pixels: np.ndarray | torch.Tensor, device: torch.device | str = "cpu") -> torch.Tensor:
    """uint8 frames (B, H, W, 3) -> float (B, 3, H, W) in [-1, 1] (white background -> 1)."""
    if torch.is_tensor(pixels):
        x = pixels
    else:
        frames = np.ascontiguousarray(pixels)
        # A read-only array (a memory-mapped dataset) must not back a tensor that may be written in place.
        x = torch.as_tensor(frames if frames.flags.writeable else frames.copy())
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"pixels must be (B, H, W, 3) uint8, got {tuple(x.shape)}")
    x = x.to(device=device, non_blocking=True).permute(0, 3, 1, 2).float()
    return x.mul_(2.0 / 255.0).sub_(1.0)


def patchify(t: torch.Tensor, p: int) -> torch.Tensor:
    """(B, C, H, W) -> (B, C, (H/p)*(W/p), p*p): non-overlapping p x p patches, row-major."""
    b, c, h, w = t.shape
    return t.reshape(b, c, h // p, p, w // p, p).permute(0, 1, 2, 4, 3, 5).reshape(b, c, -1, p * p)


def unpatchify(t: torch.Tensor, p: int) -> torch.Tensor:
    """Inverse of :func:`patchify` for square images: (B, C, G*G, p*p) -> (B, C, G*p, G*p)."""
    b, c, n, _ = t.shape
    g = int(round(n ** 0.5))
    return t.reshape(b, c, g, g, p, p).permute(0, 1, 2, 4, 3, 5).reshape(b, c, g * p, g * p)


class SlotAttention(nn.Module):
    """Iterative attention where slots compete for input locations (softmax over slots)."""

    def __init__(self, n_slots: int, slot_dim: int, feat_dim: int, n_iters: int, mlp_hidden: int,
                 implicit_grad: bool, bo_qsa: bool) -> None:
        super().__init__()
        self.n_iters, self.implicit_grad, self.bo_qsa = n_iters, implicit_grad, bo_qsa
        self.scale = slot_dim ** -0.5
        # Learned initial queries: slot k always starts here, which fixes the slot order.
        self.queries = nn.Parameter(torch.randn(n_slots, slot_dim) * slot_dim ** -0.5)
        self.norm_inputs = nn.LayerNorm(feat_dim)
        self.norm_slots = nn.LayerNorm(slot_dim)
        self.norm_mlp = nn.LayerNorm(slot_dim)
        self.to_q = nn.Linear(slot_dim, slot_dim, bias=False)
        self.to_k = nn.Linear(feat_dim, slot_dim, bias=False)
        self.to_v = nn.Linear(feat_dim, slot_dim, bias=False)
        self.gru = nn.GRUCell(slot_dim, slot_dim)
        self.mlp = nn.Sequential(nn.Linear(slot_dim, mlp_hidden), nn.ReLU(), nn.Linear(mlp_hidden, slot_dim))

    def _step(self, slots: torch.Tensor, inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, s, d = slots.shape
        q = self.to_q(self.norm_slots(slots))
        # Keys and values are linear (no bias) in the inputs, so project the 4 queries into the
        # input space and the 4 weighted means out of it instead of projecting all N locations:
        # q (X Wk)^T = (q Wk) X^T and w (X Wv) = (w X) Wv. Same result, N / S times fewer FLOPs.
        q_in = q @ self.to_k.weight                                         # (B, S, feat_dim)
        logits = torch.einsum("bsf,bnf->bsn", q_in, inputs) * self.scale    # (B, S, N)
        attn = logits.softmax(dim=1) + 1e-8                                 # compete over slots
        weights = attn / attn.sum(dim=-1, keepdim=True)                     # weighted mean over locations
        updates = self.to_v(torch.einsum("bsn,bnf->bsf", weights, inputs))  # (B, S, D)
        slots = self.gru(updates.reshape(-1, d), slots.reshape(-1, d)).reshape(b, s, d)
        slots = slots + self.mlp(self.norm_mlp(slots))
        return slots, logits

    def forward(self, inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """inputs (B, N, feat_dim) -> slots (B, S, slot_dim), attention logits (B, S, N) of the last iteration."""
        inputs = self.norm_inputs(inputs)
        init = self.queries.unsqueeze(0).expand(inputs.shape[0], -1, -1)
        slots = init
        for _ in range(self.n_iters - 1):
            slots, _ = self._step(slots, inputs)
        if self.implicit_grad and self.training:
            # Gradient through the last iteration only (implicit differentiation) ...
            slots = slots.detach()
            if self.bo_qsa:
                # ... and straight through to the queries, so they still learn (BO-QSA).
                slots = slots + init - init.detach()
        return self._step(slots, inputs)


class SlotAutoencoder(nn.Module):
    """Slot Attention encoder + spatial-broadcast decoder. Implements :class:`ObjectEncoder`."""

    kind = SLOT_KIND

    def __init__(self, config: SlotEncoderConfig = SlotEncoderConfig()) -> None:
        super().__init__()
        self.config = c = config
        self.n_slots, self.slot_dim = c.n_slots, c.slot_dim
        ch = c.cnn_channels
        # The first conv downsamples at once (kernel 2 * stride, overlapping): a full-resolution
        # conv on 3 input channels costs more CPU time than the rest of the encoder.
        st = c.feature_stride
        k0 = 2 * st if st > 1 else 5
        layers: list[nn.Module] = [nn.Conv2d(3, ch, k0, stride=st, padding=(k0 - st) // 2 if st > 1 else 2),
                                   nn.ReLU(inplace=True)]
        layers += [nn.Conv2d(ch, ch, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(ch, ch, 3, padding=1)]
        # channels_last: ~2x faster convs on CPU, and the (B, H, W, C) view is free.
        self.cnn = nn.Sequential(*layers).to(memory_format=torch.channels_last)
        self.register_buffer("enc_coords", _coord_grid(c.grid), persistent=False)
        self.enc_pos = nn.Linear(4, ch)
        self.enc_mlp = nn.Sequential(nn.ReLU(), nn.Linear(ch, c.feat_dim), nn.ReLU(),
                                     nn.Linear(c.feat_dim, c.feat_dim))
        if c.full_res_attention:
            # The agent is ~12 pixels: on a 32 x 32 grid it covers 3 cells and its mask is coarse.
            # Upsampling the context features and adding a cheap full-resolution colour term lets
            # the slots compete for single pixels at little cost (attention is O(N S), not O(N^2)).
            self.pixel_net = nn.Sequential(nn.Conv2d(3, 32, 3, padding=1), nn.ReLU(inplace=True),
                                           nn.Conv2d(32, c.feat_dim, 1)).to(memory_format=torch.channels_last)
        self.register_buffer("attn_coords", _coord_grid(c.attn_grid)[:, :2], persistent=False)
        self.slot_attention = SlotAttention(c.n_slots, c.slot_dim, c.feat_dim, c.n_iters, c.mlp_hidden,
                                            c.implicit_grad, c.bo_qsa)
        # Decoder. Each slot predicts its object's centre (trained to match the attention centroid,
        # so it is known without the image); cells are described relative to it (Fourier features),
        # which leaves the decoder only the object's shape to learn, not where it is. A learned
        # per-cell embedding covers the static, image-sized background; FiLM by the slot lets the
        # slot rotate / select the shape.
        h, p = c.decoder_hidden, c.decoder_patch
        self.register_buffer("dec_coords", _coord_grid(c.decoder_grid)[:, :2], persistent=False)
        self.register_buffer("dec_freqs", (2.0 ** torch.arange(c.decoder_freqs)) * math.pi, persistent=False)
        self.pos_head = nn.Linear(c.slot_dim, 2)
        self.dec_rel = nn.Linear(2 + 4 * c.decoder_freqs, h)
        self.dec_pos = nn.Parameter(torch.randn(c.decoder_grid ** 2, h) * 0.1)
        self.dec_gamma = nn.Linear(c.slot_dim, h)
        self.dec_slot = nn.Linear(c.slot_dim, h)
        self.dec_mlp = nn.Sequential(nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(),
                                     nn.Linear(h, 4 * p * p))

    # --- tensors in, tensors out ------------------------------------------------------------
    def features(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, 3, H, W) in [-1, 1] -> (B, N = attn_grid**2, feat_dim)."""
        x = x.contiguous(memory_format=torch.channels_last)
        f = self.cnn(x)
        b, _, g, _ = f.shape
        f = f.permute(0, 2, 3, 1).reshape(b, g * g, -1)                 # (B, N, C), row-major grid
        f = self.enc_mlp(f + self.enc_pos(self.enc_coords))
        if not self.config.full_res_attention:
            return f
        f = f.reshape(b, g, g, -1).permute(0, 3, 1, 2)
        up = F.interpolate(f, scale_factor=self.config.feature_stride, mode="bilinear", align_corners=False)
        up = up + self.pixel_net(x)
        return up.permute(0, 2, 3, 1).reshape(b, -1, up.shape[1])

    def encode_tensor(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, 3, H, W) in [-1, 1] -> slots (B, S, D), attention logits (B, S, attn_grid, attn_grid)."""
        slots, logits = self.slot_attention(self.features(x))
        g = self.config.attn_grid
        return slots, logits.reshape(x.shape[0], self.n_slots, g, g)

    def slot_positions(self, slots: torch.Tensor) -> torch.Tensor:
        """(B, S, D) -> (B, S, 2) predicted object centre x, y in [0, 1] image coordinates."""
        return self.pos_head(slots)

    def decode_cells(self, slots: torch.Tensor, cells: torch.Tensor | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """Decode only decoder cells ``cells`` (M,) (all cells if None), as flat pixel patches.

        Returns per-slot RGB (B, S, 3, M, p*p) in [-1, 1] and alpha logits (B, S, M, p*p); pixel
        (i, j) of cell (gy, gx) is entry i*p + j (see :func:`patchify`). The decoder is pixel-wise,
        so training on a random subset of cells is exact for those cells and several times cheaper.
        """
        b, s, _ = slots.shape
        p = self.config.decoder_patch
        pos = self.dec_pos if cells is None else self.dec_pos[cells]           # (M, h)
        coords = self.dec_coords if cells is None else self.dec_coords[cells]  # (M, 2)
        rel = coords - self.slot_positions(slots).unsqueeze(2)                 # (B, S, M, 2)
        ang = rel.unsqueeze(-1) * self.dec_freqs                               # (B, S, M, 2, F)
        phi = torch.cat([rel, ang.sin().flatten(-2), ang.cos().flatten(-2)], dim=-1)
        film = 1.0 + self.dec_gamma(slots).unsqueeze(2)
        hid = (self.dec_rel(phi) + pos) * film + self.dec_slot(slots).unsqueeze(2)
        out = self.dec_mlp(hid)                                                # (B, S, M, 4 p p)
        out = out.reshape(b, s, out.shape[2], 4, p * p)
        return torch.tanh(out[:, :, :, :3]).permute(0, 1, 3, 2, 4), out[:, :, :, 3]

    def decode_logits(self, slots: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """slots (B, S, D) -> per-slot RGB (B, S, 3, H, W) in [-1, 1] and alpha logits (B, S, H, W)."""
        b, s, _ = slots.shape
        rgb, alpha = self.decode_cells(slots)
        p, g = self.config.decoder_patch, self.config.decoder_grid
        return unpatchify(rgb.reshape(b * s, 3, g * g, p * p), p).reshape(b, s, 3, g * p, g * p), \
            unpatchify(alpha.reshape(b * s, 1, g * g, p * p), p).reshape(b, s, g * p, g * p)

    def decode(self, slots: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """slots (B, S, D) -> recon (B, 3, H, W) in [-1, 1], masks (B, S, H, W) summing to 1 over S."""
        rgb, alpha_logits = self.decode_logits(slots)
        masks = alpha_logits.softmax(dim=1)
        return (rgb * masks.unsqueeze(2)).sum(dim=1), masks

    def forward(self, x: torch.Tensor, cells: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Training pass. With ``cells``, recon / masks cover only those decoder cells (flat patches)."""
        slots, attn_logits = self.encode_tensor(x)
        rgb, alpha_logits = self.decode_cells(slots, cells)                 # (B,S,3,M,pp), (B,S,M,pp)
        masks = alpha_logits.softmax(dim=1)
        recon = (rgb * masks.unsqueeze(2)).sum(dim=1)                       # (B, 3, M, pp)
        return {"slots": slots, "attn_logits": attn_logits, "alpha_logits": alpha_logits,
                "masks": masks, "recon": recon, "positions": self.slot_positions(slots),
                "centroids": self.attention_centroids(attn_logits)}

    def attention_centroids(self, attn_logits: torch.Tensor) -> torch.Tensor:
        """(B, S, g, g) attention logits -> (B, S, 2) attention-weighted mean location, x, y in [0, 1]."""
        w = attn_logits.flatten(2).softmax(dim=1) + 1e-8
        w = w / w.sum(-1, keepdim=True)
        return w @ self.attn_coords

    # --- ObjectEncoder ------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self.slot_attention.queries.device

    @torch.no_grad()  # not inference_mode: callers may feed the slots to autograd code (decode, world model)
    def encode(self, pixels: np.ndarray | torch.Tensor | None = None,
               state: np.ndarray | torch.Tensor | None = None) -> torch.Tensor:
        """pixels (B, 64, 64, 3) uint8 -> slots (B, 4, 128) float32; ``state`` is ignored."""
        if pixels is None:
            raise ValueError("the slot encoder needs `pixels` (B, H, W, 3) uint8")
        was_training = self.training
        self.eval()
        x = pixels_to_tensor(pixels, self.device)
        if x.shape[-1] != self.config.image_size or x.shape[-2] != self.config.image_size:
            raise ValueError(f"expected {self.config.image_size} px frames, got {tuple(x.shape[-2:])}")
        slots, _ = self.encode_tensor(x)
        self.train(was_training)
        return slots.float()

    def encoder_hash(self) -> str:
        sd = {k: v for k, v in self.state_dict().items()}
        return hash_config_and_weights(self.kind, asdict(self.config), sd)

    def checkpoint(self, info: dict[str, Any] | None = None) -> dict[str, Any]:
        return {"kind": self.kind, "config": asdict(self.config),
                "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
                "info": dict(info or {})}

    @classmethod
    def from_checkpoint(cls, ckpt: dict[str, Any]) -> "SlotAutoencoder":
        model = cls(SlotEncoderConfig(**ckpt["config"]))
        model.load_state_dict(ckpt["state_dict"])
        return model.eval()


def n_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def weights_megabytes(model: nn.Module) -> float:
    return sum(t.numel() * t.element_size() for t in model.state_dict().values()) / 2 ** 20


