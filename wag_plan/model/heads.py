"""Read-out heads from memory states to predicted states.

* ``MaskedStateHead`` (g_mask, Eq. 5): memory -> the masked slot's latent, history frames only.
* ``ProjectionHead`` (g_proj, Eq. 6): memory -> a future slot latent.
* ``ProprioHead``: the proprio node's memory -> future proprio, raw and z-scored.

Why the proprio target is the raw z-scored proprio (4 numbers) and not its
token: the token is the output of the proprio encoder, which trains with the
same loss, so a token target could shrink to a constant and make its loss
vanish (a collapsing target). The z-scored proprio is fixed data, unit scale,
and is what the planner's goal offers, so the cost can compare like with like.
"""

from __future__ import annotations

from torch import Tensor, nn


class ResidualMlp(nn.Module):
    """x + MLP(LN(x)): starts near the identity, i.e. near "the memory is the state"."""

    def __init__(self, dim: int, width: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, width), nn.GELU(), nn.Linear(width, dim))

    def forward(self, x: Tensor) -> Tensor:
        return x + self.mlp(self.norm(x))


class MaskedStateHead(ResidualMlp):
    """g_mask: slot memories (..., n_slots, dim) -> predicted slot latents (..., n_slots, dim)."""


class ProjectionHead(ResidualMlp):
    """g_proj: future slot memories (..., n_slots, dim) -> predicted slot latents (..., n_slots, dim)."""


class ProprioHead(nn.Module):
    """Proprio memory (..., dim) -> predicted z-scored proprio (..., proprio_dim)."""

    def __init__(self, dim: int, width: int, proprio_dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, width), nn.GELU(), nn.Linear(width, proprio_dim))

    def forward(self, memory: Tensor) -> Tensor:
        return self.mlp(memory)
