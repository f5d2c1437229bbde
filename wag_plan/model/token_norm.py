"""How WaG's layers normalise a token before their first matmul: per-token LayerNorm or nothing.

A LayerNorm over one token's features divides by their spread, so it keeps the token's direction
and drops its norm. The slots arrive already standardised by the dataset's statistics
(``NormStats.normalize_slots``: per-feature mean removed, one global std), so on metric tokens
(the state and pose encoders' slots, linear in an object's pose) the norm left after the mean is
removed is how far the object stands from its mean pose: a per-token LayerNorm then keeps only
the bearing of the agent from the centre of the data, not its distance.
"""

from __future__ import annotations

from typing import Literal

from torch import nn

TokenNorm = Literal["layer", "none"]
TOKEN_NORMS: tuple[str, ...] = ("layer", "none")


def build_token_norm(kind: str, dim: int) -> nn.Module:
    """``"layer"``: ``nn.LayerNorm(dim)`` (the paper's blocks); ``"none"``: the identity."""
    if kind == "layer":
        return nn.LayerNorm(dim)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown token norm {kind!r}; expected one of {TOKEN_NORMS}")
