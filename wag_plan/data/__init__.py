"""PushT datasets: the collector, the on-disk format (docs/FORMATS.md), window sampling and statistics."""

from wag_plan.data.format import PushTDataset, Split, open_split
from wag_plan.data.sampler import WindowSampler

__all__ = ["PushTDataset", "Split", "WindowSampler", "open_split"]
