"""Crash-safe file writes and checked checkpoint loads.

Every file the pipeline produces is written to a temporary sibling, flushed to
disk, and then renamed over the target (the folder flushed after), so an
interrupted job, or a machine that loses power, leaves either the old file or
the new one, never a half-written one.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np


def require_free_space(folder: str | os.PathLike, needed_bytes: int, what: str) -> None:
    """Refuse to start writing ``what`` into ``folder`` unless its disk has ``needed_bytes`` free.

    Checked up front because a memory-mapped array on a full disk does not fail cleanly: the
    process dies on the page it cannot write. Raises OSError(ENOSPC) naming the sizes.
    """
    probe = Path(folder)
    while not probe.exists():  # the folder may not exist yet: ask its nearest existing parent
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if free < needed_bytes:
        raise OSError(errno.ENOSPC, f"not enough disk space for {what}: it needs {needed_bytes / 1e9:.2f} GB, "
                                    f"{probe} has {free / 1e9:.2f} GB free; free space (or choose another "
                                    "folder, or a smaller job) and run the command again")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _temp_sibling(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    # mkstemp makes the file private (0600) and the rename keeps that mode; give it the mode a
    # plain open() would (0666 less the umask), so outputs stay readable on a shared machine.
    os.fchmod(fd, 0o666 & ~_umask())
    os.close(fd)
    return Path(tmp)


def _commit(tmp: Path, path: Path) -> None:
    """Flush ``tmp`` to disk, rename it over ``path``, then flush the folder's entry for it."""
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    try:
        folder = os.open(path.parent, os.O_RDONLY)
    except OSError:  # a platform that cannot open folders (Windows): the rename is still atomic
        return
    try:
        os.fsync(folder)
    except OSError:
        pass
    finally:
        os.close(folder)


@contextmanager
def _replacing(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary sibling of ``path`` to write; on a clean exit it replaces ``path``
    (``_commit``); on any exit it is removed, so an error leaves no temp file behind."""
    target = Path(path)
    tmp = _temp_sibling(target)
    try:
        yield tmp
        _commit(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    with _replacing(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def save_npy_atomic(path: str | os.PathLike, array: np.ndarray) -> None:
    """Save one array as ``.npy`` atomically (loadable with ``mmap_mode``)."""
    with _replacing(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, array)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (an encoded image, say)."""
    with _replacing(path) as tmp:
        tmp.write_bytes(data)


def copy_file_atomic(src: str | os.PathLike, path: str | os.PathLike) -> None:
    """Copy ``src`` to ``path`` atomically (a checkpoint file assembled into a checkpoint folder)."""
    with _replacing(path) as tmp:
        shutil.copyfile(src, tmp)


def write_png_atomic(path: str | os.PathLike, image_bgr: np.ndarray) -> None:
    """Encode an OpenCV (BGR or grey) image as PNG and write it atomically."""
    import cv2

    ok, encoded = cv2.imencode(".png", image_bgr)
    if not ok:
        raise ValueError(f"OpenCV could not encode the image for {path} (shape {image_bgr.shape})")
    write_bytes_atomic(path, encoded.tobytes())


def save_npz_atomic(path: str | os.PathLike, arrays: dict[str, np.ndarray], compressed: bool = False) -> None:
    """``np.savez`` (or ``savez_compressed``) of ``arrays`` to ``path`` atomically."""
    with _replacing(path) as tmp:
        with open(tmp, "wb") as f:
            (np.savez_compressed if compressed else np.savez)(f, **arrays)


def save_torch_atomic(path: str | os.PathLike, obj: dict[str, Any]) -> None:
    """``torch.save`` to a temp file, then rename. ``obj`` must hold only tensors,
    plain Python containers, strings and numbers so it loads with ``weights_only``."""
    import torch  # here, not at the top: dataset workers write files without loading torch

    with _replacing(path) as tmp:
        torch.save(obj, tmp)


def load_torch_checked(path: str | os.PathLike, kind: str) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_torch_atomic` with ``weights_only=True``.

    ``kind`` is the value the checkpoint's ``"kind"`` entry must have (for
    example ``"slot_encoder"``); a missing file, an unreadable one or one of
    another kind raises a ``ValueError`` / ``FileNotFoundError`` that names it.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # corrupt or foreign file
        raise ValueError(f"cannot read checkpoint {path}: {err}") from err
    if not isinstance(obj, dict) or obj.get("kind") != kind:
        found = obj.get("kind") if isinstance(obj, dict) else type(obj).__name__
        raise ValueError(f"{path} is a {found!r} checkpoint, expected {kind!r}")
    return obj


def check_config_matches(path: str | os.PathLike, saved: dict[str, Any], requested: dict[str, Any]) -> None:
    """Refuse a checkpoint whose saved config differs from the requested one, showing both."""
    if saved != requested:
        diff = {k: (saved.get(k), requested.get(k)) for k in sorted(set(saved) | set(requested))
                if saved.get(k) != requested.get(k)}
        raise ValueError(
            f"checkpoint {path} was trained with a different config.\n"
            f"  saved:     {saved}\n  requested: {requested}\n  differing (saved, requested): {diff}"
        )
