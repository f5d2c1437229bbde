"""Validating and normalising the per-call inputs of ``optimize``."""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import torch
from torch import Tensor

from planners.protocol import ProblemIds


@dataclass(frozen=True)
class PlanningProblem:
    """Checked inputs of one ``optimize`` call, on init_mean's device and dtype.

    init_mean:   (P, H, A)
    init_std:    (P, H, A), every entry finite and > 0
    proposals:   (P, M, H, A) or None
    problem_ids: P distinct ints, one per problem (they pick the random streams)
    """

    init_mean: Tensor
    init_std: Tensor
    proposals: Tensor | None
    problem_ids: tuple[int, ...]

    @property
    def n_problems(self) -> int:
        return self.init_mean.shape[0]

    @property
    def horizon(self) -> int:
        return self.init_mean.shape[1]

    @property
    def action_dim(self) -> int:
        return self.init_mean.shape[2]


def _check_init_mean(init_mean: Tensor) -> None:
    if not isinstance(init_mean, Tensor):
        raise ValueError(f"init_mean must be a torch.Tensor, got {type(init_mean).__name__}")
    if init_mean.dim() != 3:
        raise ValueError(
            "init_mean must have shape (n_problems, horizon, action_dim), "
            f"got {init_mean.dim()}-d shape {tuple(init_mean.shape)}"
        )
    n_problems, horizon, action_dim = init_mean.shape
    for name, size in (("n_problems", n_problems), ("horizon", horizon), ("action_dim", action_dim)):
        if size == 0:
            raise ValueError(f"init_mean has {name} == 0 (shape {tuple(init_mean.shape)}); nothing to plan")
    if not init_mean.is_floating_point():
        raise ValueError(f"init_mean must be a floating-point tensor, got dtype {init_mean.dtype}")
    if not bool(torch.isfinite(init_mean).all()):
        raise ValueError("init_mean contains non-finite values")


def _resolve_std(init_std: Tensor | float, like: Tensor) -> Tensor:
    shape = tuple(like.shape)
    if isinstance(init_std, Tensor):
        try:
            std = torch.broadcast_to(init_std.to(device=like.device, dtype=like.dtype), shape)
        except RuntimeError as err:
            raise ValueError(
                f"init_std of shape {tuple(init_std.shape)} does not broadcast to "
                f"(n_problems, horizon, action_dim) = {shape}"
            ) from err
    elif isinstance(init_std, (int, float)) and not isinstance(init_std, bool):
        std = torch.full(shape, float(init_std), device=like.device, dtype=like.dtype)
    else:
        raise ValueError(f"init_std must be a float or a tensor, got {type(init_std).__name__}")
    if not bool((torch.isfinite(std) & (std > 0)).all()):
        raise ValueError("init_std must be finite and > 0 everywhere")
    # Detached: the search runs without autograd (its in-place sampling would refuse a graph).
    return std.detach().clone()


def _resolve_proposals(proposals: Tensor, like: Tensor) -> Tensor:
    if not isinstance(proposals, Tensor):
        raise ValueError(f"proposals must be a torch.Tensor, got {type(proposals).__name__}")
    n_problems, horizon, action_dim = like.shape
    if proposals.dim() != 4 or (proposals.shape[0], *proposals.shape[2:]) != (n_problems, horizon, action_dim):
        raise ValueError(
            "proposals must have shape (n_problems, n_proposals, horizon, action_dim) = "
            f"({n_problems}, M, {horizon}, {action_dim}), got {tuple(proposals.shape)}"
        )
    proposals = proposals.detach().to(device=like.device, dtype=like.dtype)  # e.g. a policy's output
    if not bool(torch.isfinite(proposals).all()):
        raise ValueError("proposals contain non-finite values")
    return proposals


def resolve_problem_ids(problem_ids: ProblemIds | None, n_problems: int) -> tuple[int, ...]:
    """The ids of ``n_problems`` problems (default 0..P-1): distinct ints, one per problem; each
    picks its problem's random stream."""
    if problem_ids is None:
        return tuple(range(n_problems))
    if isinstance(problem_ids, Tensor):
        if problem_ids.dim() != 1 or problem_ids.is_floating_point() or problem_ids.is_complex() \
                or problem_ids.dtype == torch.bool:
            raise ValueError(
                f"problem_ids must be a 1-d integer tensor, got dtype {problem_ids.dtype} "
                f"shape {tuple(problem_ids.shape)}"
            )
        ids = tuple(int(i) for i in problem_ids.tolist())
    else:
        ids = tuple(problem_ids)
        if not all(isinstance(i, numbers.Integral) and not isinstance(i, bool) for i in ids):
            raise ValueError(f"problem_ids must be ints, got {problem_ids!r}")
        ids = tuple(int(i) for i in ids)  # numpy integers too
    if len(ids) != n_problems:
        raise ValueError(f"problem_ids has {len(ids)} entries for {n_problems} problems")
    if len(set(ids)) != len(ids):
        # Equal ids would give identical noise, silently correlating the problems.
        raise ValueError(f"problem_ids must be distinct, got {list(ids)}")
    return ids


def prepare_problem(
    init_mean: Tensor,
    *,
    init_std: Tensor | float | None,
    default_std: float,
    proposals: Tensor | None,
    problem_ids: ProblemIds | None,
) -> PlanningProblem:
    """Check every ``optimize`` input and move them to init_mean's device/dtype.

    Raises ``ValueError`` for wrong shapes, empty dimensions, non-finite values,
    non-positive std, and duplicate or miscounted problem ids.
    """
    _check_init_mean(init_mean)
    std = _resolve_std(default_std if init_std is None else init_std, init_mean)
    resolved_proposals = None
    if proposals is not None:
        resolved_proposals = _resolve_proposals(proposals, init_mean)
        if resolved_proposals.shape[1] == 0:
            resolved_proposals = None
    ids = resolve_problem_ids(problem_ids, init_mean.shape[0])
    return PlanningProblem(init_mean.detach().clone(), std, resolved_proposals, ids)
