"""Where the planners' random numbers come from.

Each planner owns one CPU ``torch.Generator`` (its *master*), seeded at
construction. Every ``optimize`` call draws exactly one integer from it and
derives from that integer, and from each problem's id, a private generator per
problem on the problems' device. Consequences:

* same seed, same calls -> the same numbers, bit for bit (per device type);
* a problem's noise depends only on (master state, its id), never on its
  position or on which other problems share the batch, so solving it alone
  (with the same ``problem_ids``) reproduces its in-batch result;
* the master advances once per call whatever the batch size, so dropping
  finished problems from later calls leaves the others' streams unchanged.

The master lives on the CPU because it only ever produces integer seeds; the
per-problem generators live wherever ``init_mean`` lives.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

_MASK64 = (1 << 64) - 1


def _splitmix64(value: int) -> int:
    # A strong 64-bit mixer: nearby inputs (ids 0, 1, 2, ...) give unrelated seeds.
    z = (value + 0x9E3779B97F4A7C15) & _MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return z ^ (z >> 31)


def problem_seed(call_seed: int, problem_id: int) -> int:
    """Seed of one problem's generator; in ``[0, 2**64)``.

    The CPU generator (mt19937) keeps only the low 32 bits of a seed, so the
    high half is folded into the low half rather than wasted.
    """
    mixed = _splitmix64(call_seed ^ _splitmix64(problem_id & _MASK64))
    return mixed ^ (mixed >> 32)


class ProblemStreams:
    """One generator per problem; draws fill ``(P, *sample_shape)`` tensors.

    Torch has no sampler that takes several generators, so each draw issues one
    call per problem (all arithmetic around it stays batched). This is the
    price of exact batch independence: about 2-5 us per problem and draw.
    """

    def __init__(self, seeds: Sequence[int], device: torch.device) -> None:
        self._generators = [torch.Generator(device=device).manual_seed(s) for s in seeds]
        self.device = torch.device(device)

    @property
    def n_problems(self) -> int:
        return len(self._generators)

    def standard_normal(self, sample_shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
        """N(0, 1) noise of shape ``(P, *sample_shape)``."""
        out = torch.empty((self.n_problems, *sample_shape), dtype=dtype, device=self.device)
        for row, generator in zip(out, self._generators):
            row.normal_(generator=generator)
        return out

    def uniform(self, sample_shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
        """U[0, 1) noise of shape ``(P, *sample_shape)``."""
        out = torch.empty((self.n_problems, *sample_shape), dtype=dtype, device=self.device)
        for row, generator in zip(out, self._generators):
            row.uniform_(generator=generator)
        return out


class PlannerRandomness:
    """A planner's master generator and the per-call streams derived from it."""

    def __init__(self, seed: int) -> None:
        self.generator = torch.Generator(device="cpu")
        self.manual_seed(seed)

    def manual_seed(self, seed: int) -> None:
        self.generator.manual_seed(seed)

    def streams(self, problem_ids: Sequence[int], device: torch.device) -> ProblemStreams:
        """Advance the master by one draw and return this call's per-problem streams."""
        call_seed = int(torch.randint(0, 2**63 - 1, (1,), generator=self.generator).item())
        return ProblemStreams([problem_seed(call_seed, pid) for pid in problem_ids], device)


@dataclass(frozen=True, kw_only=True, eq=False)
class SeededPlanner:
    """Base of every planner: an initial ``seed`` and the random state built from it.

    Planners are frozen dataclasses (their settings never change after
    validation); only the generator state advances. ``seed`` records the seed
    given at construction; :meth:`manual_seed` resets the state to another one.
    Equality is identity, since two planners with equal settings can be in
    different random states.
    """

    seed: int = 0
    _randomness: PlannerRandomness = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed <= _MASK64:
            raise ValueError(f"seed must be an int in [0, 2**64), got {self.seed!r}")
        object.__setattr__(self, "_randomness", PlannerRandomness(self.seed))

    @property
    def generator(self) -> torch.Generator:
        """The master CPU generator (advanced once per ``optimize`` call)."""
        return self._randomness.generator

    def manual_seed(self, seed: int) -> None:
        """Reset the random state as if the planner had been built with ``seed``."""
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= _MASK64:
            raise ValueError(f"seed must be an int in [0, 2**64), got {seed!r}")
        self._randomness.manual_seed(seed)
