"""Candidate action sequences from per-problem random streams.

Each function returns a ``DrawSamples`` closure, ``(mean (P, H, A), std (P, H, A),
n) -> samples (P, n, H, A)`` inside the bounds, for one ``optimize`` call.
"""

from __future__ import annotations

from torch import Tensor

from planners.bounds import ResolvedBounds
from planners.colored_noise import colored_standard_normal
from planners.population_search import DrawSamples
from planners.random_streams import ProblemStreams


def gaussian_draws(streams: ProblemStreams, bounds: ResolvedBounds, *, beta: float = 0.0) -> DrawSamples:
    """Diagonal Gaussian around the mean; white noise when beta == 0, else coloured."""

    def draw(mean: Tensor, std: Tensor, n: int) -> Tensor:
        _, horizon, action_dim = mean.shape
        noise = colored_standard_normal(streams, n, horizon, action_dim, beta, mean.dtype)
        return bounds.gaussian_samples(mean, std, noise)

    return draw


def uniform_draws(streams: ProblemStreams, bounds: ResolvedBounds) -> DrawSamples:
    """Uniform over the (finite) box; ignores mean and std."""

    def draw(mean: Tensor, std: Tensor, n: int) -> Tensor:
        _, horizon, action_dim = mean.shape
        return bounds.uniform_samples(streams.uniform((n, horizon, action_dim), mean.dtype))

    return draw
