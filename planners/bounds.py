"""Box bounds on actions and the two ways of sampling inside them.

``mode="clip"`` draws from the unbounded Gaussian and clamps (mass piles up on
the faces of the box, as in the reference CEM). ``mode="truncate"`` draws from
the Gaussian truncated to the box: each standard-normal draw ``z`` is mapped
through the normal CDF to a uniform and then through the inverse CDF of the
truncated distribution. For white noise that is exact truncated-normal
sampling; for coloured noise (iCEM) it keeps the temporal correlation of ``z``
while giving each entry a truncated-normal marginal. The inverse CDF is
evaluated in float64 (so not on devices without float64, e.g. MPS).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from planners.settings_checks import check_choice

BoundMode = Literal["clip", "truncate"]

_SQRT2 = math.sqrt(2.0)
_INV_SQRT2 = 1.0 / _SQRT2


@dataclass(frozen=True, eq=False)
class ActionBounds:
    """Elementwise bounds ``low <= action <= high``.

    low, high: floats, or tensors broadcastable to (P, H, A), (H, A) or (A,)
    (moved to each call's device/dtype). ``low < high`` everywhere.
    mode:      "clip" or "truncate" (see module docstring).
    """

    low: float | Tensor
    high: float | Tensor
    mode: BoundMode = "clip"

    def __post_init__(self) -> None:
        check_choice("bounds.mode", self.mode, ("clip", "truncate"))
        for name in ("low", "high"):
            value = getattr(self, name)
            if not isinstance(value, (Tensor, int, float)) or isinstance(value, bool):
                # A list or array: held as a tensor, the form the planners broadcast.
                object.__setattr__(self, name, torch.as_tensor(value, dtype=torch.float64))
        low = torch.as_tensor(self.low, dtype=torch.float64)
        high = torch.as_tensor(self.high, dtype=torch.float64)
        if low.is_complex() or high.is_complex() or torch.isnan(low).any() or torch.isnan(high).any():
            raise ValueError("bounds must be real numbers, not nan")
        try:
            ok = bool((low < high).all())
        except RuntimeError as err:
            raise ValueError(
                f"bounds low {tuple(low.shape)} and high {tuple(high.shape)} do not broadcast together"
            ) from err
        if not ok:
            raise ValueError("bounds need low < high everywhere")

    def resolve(self, like: Tensor) -> ResolvedBounds:
        """Bounds on ``like``'s device/dtype, broadcast to ``like (P, H, A)``."""
        low, high = self.low, self.high
        if isinstance(low, Tensor) != isinstance(high, Tensor):
            # torch.clamp takes two floats or two tensors, not one of each.
            low, high = torch.as_tensor(low), torch.as_tensor(high)
        return ResolvedBounds(_as_bound(low, like), _as_bound(high, like), self.mode)


def _as_bound(value: float | Tensor, like: Tensor) -> float | Tensor:
    if not isinstance(value, Tensor):
        return float(value)
    try:
        return torch.broadcast_to(value.to(device=like.device, dtype=like.dtype), like.shape)
    except RuntimeError as err:
        raise ValueError(
            f"bounds of shape {tuple(value.shape)} do not broadcast to "
            f"(n_problems, horizon, action_dim) = {tuple(like.shape)}"
        ) from err


def _per_sample(bound: float | Tensor) -> float | Tensor:
    # (P, H, A) -> (P, 1, H, A) so that it broadcasts over the sample dimension.
    return bound.unsqueeze(1) if isinstance(bound, Tensor) else bound


@dataclass(frozen=True, eq=False)
class ResolvedBounds:
    """Bounds ready for one call. ``low``/``high`` are floats or (P, H, A) tensors;
    both ``None`` means unbounded."""

    low: float | Tensor | None
    high: float | Tensor | None
    mode: BoundMode = "clip"

    @staticmethod
    def unbounded() -> ResolvedBounds:
        return ResolvedBounds(None, None)

    @property
    def is_bounded(self) -> bool:
        return self.low is not None

    def clamp(self, actions: Tensor) -> Tensor:
        """Clamp ``actions (P, H, A)`` into the box (identity when unbounded)."""
        if not self.is_bounded:
            return actions
        return torch.clamp(actions, self.low, self.high)

    def clamp_samples(self, samples: Tensor) -> Tensor:
        """Clamp ``samples (P, N, H, A)`` into the box (identity when unbounded)."""
        if not self.is_bounded:
            return samples
        return torch.clamp(samples, _per_sample(self.low), _per_sample(self.high))

    def gaussian_samples(self, mean: Tensor, std: Tensor, noise: Tensor) -> Tensor:
        """Turn standard-normal ``noise (P, N, H, A)`` into samples inside the box.

        mean, std: (P, H, A). Returns (P, N, H, A); may reuse ``noise``'s storage.
        """
        mean4, std4 = mean.unsqueeze(1), std.unsqueeze(1)
        if not self.is_bounded or self.mode == "clip":
            # Written over the noise buffer (private to this call and large): one
            # fused pass instead of an allocation or two in-place passes.
            samples = torch.addcmul(mean4, std4, noise, out=noise)
            if self.is_bounded:
                samples.clamp_(_per_sample(self.low), _per_sample(self.high))
            return samples
        return self._truncated(mean4, std4, noise)

    def _truncated(self, mean: Tensor, std: Tensor, noise: Tensor) -> Tensor:
        low, high = _per_sample(self.low), _per_sample(self.high)
        sigma = std.clamp_min(torch.finfo(std.dtype).tiny)
        # Interval edges in standard units; small (P, 1, H, A) tensors, so float64 is cheap.
        a = ((low - mean) / sigma).double()
        b = ((high - mean) / sigma).double()
        # Work in whichever tail is closer to the mean's side, where the normal
        # CDF keeps relative precision (Phi(+9) rounds to 1, Phi(-9) does not).
        flip = 1.0 - 2.0 * ((a + b) > 0).double()  # -1 where the interval lies above the mean
        lower = torch.where(flip < 0, -b, a)
        upper = torch.where(flip < 0, -a, b)
        # Phi(x) = erfc(-x / sqrt 2) / 2 keeps its relative precision deep in the lower tail
        # (torch's ndtr returns 0 below about -8.5 in float64; erfc is good to about -37).
        cdf_lower = _lower_tail_cdf(lower)
        span = _lower_tail_cdf(upper) - cdf_lower
        # On the big tensors use erfc/erfinv: torch's ndtr/ndtri are several times slower on CPU.
        unit = 0.5 * torch.erfc(noise.mul_(flip.to(noise.dtype)) * -_INV_SQRT2)
        cdf = (unit.double() * span).add_(cdf_lower)
        standard = torch.erfinv(cdf * 2.0 - 1.0).mul_(_SQRT2)
        # Below about 1e-16, 2 cdf - 1 rounds to -1 and erfinv loses every digit: ndtri there.
        tail = cdf < 1e-8
        if bool(tail.any()):
            standard[tail] = torch.special.ndtri(cdf[tail])
        standard.mul_(flip)
        samples = torch.addcmul(mean, sigma, standard.to(mean.dtype))
        degenerate = ~(span > 0)
        if bool(degenerate.any()):
            # Interval so far out in the tail that its probability underflows: the
            # truncated normal then concentrates on the face nearest the mean.
            nearest = torch.clamp(mean, low, high)
            samples = torch.where(degenerate, nearest, samples)
        # Rounding can land a hair outside (and erfinv(+-1) is +-inf): clamp.
        return torch.clamp(samples, low, high)

    def uniform_samples(self, unit: Tensor) -> Tensor:
        """Map ``unit (P, N, H, A)`` in [0, 1) uniformly onto the box; needs finite bounds."""
        low, high = _per_sample(self.low), _per_sample(self.high)
        return torch.clamp(unit.mul_(high - low).add_(low), low, high)


def _lower_tail_cdf(x: Tensor) -> Tensor:
    """The standard normal CDF, precise in its lower tail. x: float64, any shape."""
    return 0.5 * torch.erfc(x * -_INV_SQRT2)


def resolve_bounds(bounds: ActionBounds | None, like: Tensor) -> ResolvedBounds:
    """``bounds`` for a call whose init_mean is ``like (P, H, A)``."""
    return ResolvedBounds.unbounded() if bounds is None else bounds.resolve(like)


def coerce_bounds(bounds: ActionBounds | tuple[float | Tensor, float | Tensor] | None) -> ActionBounds | None:
    """Accept ``(low, high)`` as shorthand for ``ActionBounds(low, high)``."""
    if bounds is None or isinstance(bounds, ActionBounds):
        return bounds
    if isinstance(bounds, tuple) and len(bounds) == 2:
        return ActionBounds(*bounds)
    raise ValueError(f"bounds must be ActionBounds, a (low, high) tuple or None, got {bounds!r}")
