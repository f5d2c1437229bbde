"""``--device auto|cpu|cuda|cuda:N`` -> a ``torch.device``, and ``--threads``: where and how a command computes."""

from __future__ import annotations

import torch


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """"auto" = cuda when available, else cpu. A bare "cuda" becomes the GPU of DDP rank
    ``local_rank`` (modulo the GPUs present). Unknown names or cuda without a GPU are a
    ValueError saying what to pass instead."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise ValueError(f"unknown device {name!r}: use auto, cpu, cuda or cuda:N ({err})") from err
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {name}: no CUDA device is available (use --device cpu or auto)")
        if device.index is None:
            device = torch.device("cuda", local_rank % torch.cuda.device_count())
    return device


def apply_threads(threads: int | None) -> None:
    """``--threads N``: torch's intra-op CPU threads for this process (None = leave torch's own)."""
    if threads is None:
        return
    if threads < 1:
        raise ValueError(f"--threads must be >= 1, got {threads}")
    torch.set_num_threads(int(threads))
