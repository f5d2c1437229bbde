"""The planner's cost over its iterations, averaged over a seed's episodes.

Every plan call of a sampling planner returns ``Plan.history`` (per iteration
and problem: the best sample's cost and the mean elite cost). ``CostTrace``
keeps, per plan index of the episode (0 = from the start, 1 = the replan),
the mean over the batch's problems of each iteration's values, so
``results.json`` shows whether the search was still improving when its
iterations ran out. ``wag-plan lab plot-costs`` (wag_plan.lab.cost_trace) draws them.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class CostTrace:
    """Collects ``{plan_index: {"best": [...], "elite_mean": [...]}}`` (mean over problems per iteration)."""

    def __init__(self) -> None:
        self._traces: dict[int, dict[str, list[float]]] = {}

    def record(self, plan_index: int, history: Any) -> None:
        """history: a ``planners.CostHistory`` (best, elite_mean: (T, P) tensors)."""
        entry = {}
        for name in ("best", "elite_mean"):
            values = np.asarray(getattr(history, name).detach().cpu().double())
            finite = np.where(np.isfinite(values), values, np.nan)
            entry[name] = [round(float(v), 6) for v in np.nanmean(finite, axis=1)]
        self._traces[int(plan_index)] = entry

    def pop(self) -> dict[str, dict[str, list[float]]]:
        """The traces so far (JSON keys are strings), and a fresh start for the next seed."""
        out = {str(k): v for k, v in sorted(self._traces.items())}
        self._traces = {}
        return out
