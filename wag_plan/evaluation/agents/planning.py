"""Building the optimisers of the ``planners`` package from the evaluation's settings."""

from __future__ import annotations

import dataclasses
from typing import Any

from wag_plan.evaluation.config import PlannerConfig

# --planner name -> class name in the planners package.
_PLANNER_CLASSES = {"cem": "CEM", "mppi": "MPPI", "icem": "ICEM", "shooting": "RandomShooting",
                    "cem-policy": "CEM", "icem-policy": "ICEM"}


def make_planner(name: str, config: PlannerConfig, seed: int = 0) -> Any:
    """A ``planners`` optimiser with ``optimize(cost_fn, init_mean, problem_ids=...)``.

    CEM and iCEM take the whole budget; MPPI has no elites (it weights every
    sample) and random shooting has neither elites nor iterations beyond one
    round of ``num_samples * iterations`` samples, so the same compute is spent.
    """
    if name not in _PLANNER_CLASSES:
        raise ValueError(f"unknown planner {name!r}; choose one of {sorted(_PLANNER_CLASSES)} "
                         "(or 'random' / 'noop', which need no model)")
    try:
        import planners
    except ImportError as err:  # pragma: no cover - the package is part of this repository
        raise ValueError(f"the planners package is not importable: {err}") from err
    cls = getattr(planners, _PLANNER_CLASSES[name], None)
    if cls is None:
        raise ValueError(f"planners has no {_PLANNER_CLASSES[name]} (yet)")
    c = config
    if name in ("cem", "icem", "cem-policy", "icem-policy"):
        return cls(num_samples=c.num_samples, num_elites=c.num_elites, iterations=c.iterations,
                   init_std=c.init_std, seed=seed)
    if name == "mppi":
        return cls(num_samples=c.num_samples, iterations=c.iterations, init_std=c.init_std,
                   temperature=c.mppi_temperature, seed=seed)
    return cls(num_samples=c.num_samples * c.iterations, init_std=c.init_std, seed=seed)


def bounded(planner: Any, bounds: Any) -> Any:
    """A fresh ``planners`` optimiser that searches inside ``bounds`` (a ``planners.ActionBounds``).

    The agents bound every search to the env's action space (in their z-scored units), so that
    the candidates a model scores are the actions the env executes (it clips the rest). A planner
    with bounds of its own keeps them; anything else (a test stub) is returned as it is. The planner
    is rebuilt from its settings, so it must not have planned yet (its seed starts it afresh).
    """
    if not dataclasses.is_dataclass(planner) or isinstance(planner, type):
        return planner
    if "bounds" not in {f.name for f in dataclasses.fields(planner)}:
        return planner
    return planner if planner.bounds is not None else dataclasses.replace(planner, bounds=bounds)
