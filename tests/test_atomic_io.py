"""Atomic writes leave either the old file or the new one, with the mode a plain write would give."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from wag_plan.atomic_io import save_npy_atomic, write_bytes_atomic, write_json_atomic


@pytest.mark.parametrize("write", [lambda p: write_json_atomic(p, {"a": 1}), lambda p: write_bytes_atomic(p, b"x"),
                                   lambda p: save_npy_atomic(p, np.zeros(3))])
def test_atomic_files_get_the_umask_mode_not_mkstemps_private_one(tmp_path: Path, write) -> None:
    old = os.umask(0o022)
    try:
        target = tmp_path / "out.bin"
        write(target)
        plain = tmp_path / "plain.bin"
        plain.write_bytes(b"y")
    finally:
        os.umask(old)
    assert target.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777 == 0o644
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp file left


def test_a_failed_write_keeps_the_old_file(tmp_path: Path) -> None:
    target = tmp_path / "r.json"
    write_json_atomic(target, {"v": 1})
    with pytest.raises(TypeError):
        write_json_atomic(target, {"v": object()})  # not JSON-serialisable: fails mid-write
    assert target.read_text().strip().startswith("{") and '"v": 1' in target.read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]


def test_a_copy_lands_whole_or_not_at_all(tmp_path: Path) -> None:
    from wag_plan.atomic_io import copy_file_atomic

    source, target = tmp_path / "src.pt", tmp_path / "ckpt" / "wag.pt"
    source.write_bytes(b"new weights")
    copy_file_atomic(source, target)
    assert target.read_bytes() == b"new weights"
    with pytest.raises(FileNotFoundError):
        copy_file_atomic(tmp_path / "missing.pt", target)
    assert target.read_bytes() == b"new weights"  # the failed copy left the old file
    assert [p.name for p in target.parent.iterdir()] == ["wag.pt"]  # and no temp file
