"""The Diffusion Policy / LeRobot zarr importer on a tiny zarr made here."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from envs import PushTEnv
from wag_plan.data.format import PushTDataset
from wag_plan.data.zarr_import import import_zarr

zarr = pytest.importorskip("zarr")


def _record(start: list[float], steps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """States (T, 5) recorded before each step and absolute actions (T, 2) of a wandering agent."""
    rng = np.random.default_rng(seed)
    env = PushTEnv(obs_type="state", action_mode="absolute")
    env.reset(options={"state": np.array(start, dtype=np.float64)})
    states, actions = [], []
    for _ in range(steps):
        s = env.get_state()
        states.append([s[0], s[1], s[2], s[3], s[4]])
        # Aim at the block with noise so that some steps push it.
        a = s[2:4] + rng.normal(0, 30, 2)
        actions.append(a)
        env.step(a)
    return np.array(states), np.array(actions)


def _write_zarr(path: Path, episodes: list[tuple[np.ndarray, np.ndarray]]) -> None:
    kwargs = {"zarr_format": 2} if int(zarr.__version__.split(".")[0]) >= 3 else {}
    root = zarr.open_group(str(path), mode="w", **kwargs)
    states = np.concatenate([e[0] for e in episodes]).astype(np.float32)
    actions = np.concatenate([e[1] for e in episodes]).astype(np.float32)
    ends = np.cumsum([len(e[0]) for e in episodes]).astype(np.int64)
    for key, arr in (("data/state", states), ("data/action", actions), ("meta/episode_ends", ends)):
        if hasattr(root, "create_array"):  # zarr >= 3
            root.create_array(key, shape=arr.shape, dtype=arr.dtype)[:] = arr
        else:
            root.create_dataset(key, data=arr)


def test_import_zarr_resimulates_into_our_format(tmp_path: Path) -> None:
    episodes = [_record([100, 120, 200, 200, 0.5], 15, 0), _record([400, 380, 300, 300, -1.0], 12, 1),
                _record([250, 100, 256, 300, 2.0], 10, 2)]
    src = tmp_path / "tiny.zarr"
    _write_zarr(src, episodes)
    out = tmp_path / "ds"
    meta = import_zarr(src, out, render_size=16, val_episodes=1, progress=False)
    ds = PushTDataset(out, render_size=16)
    train, val = ds["train"], ds["val"]
    assert train.episode_ends.tolist() == [15, 27] and val.episode_ends.tolist() == [10]
    # The zarr holds float32 copies of states from our own world, so the replay stays within float32 rounding.
    assert meta["import"]["max_state_deviation"] < 1e-3
    np.testing.assert_allclose(train.state[:15, :4], episodes[0][0][:, :4], atol=1e-3)
    np.testing.assert_allclose(val.action_abs, episodes[2][1].astype(np.float32))
    assert train.contacts is not None and train.pixels.shape == (27, 16, 16, 3)
    assert PushTEnv(render_size=16).render_state(train.sim_state[3]).tobytes() == train.pixels[3].tobytes()


def test_import_zarr_bad_input(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="zarr store not found"):
        import_zarr(tmp_path / "none.zarr", tmp_path / "out", progress=False)
    src = tmp_path / "bad.zarr"
    states, actions = _record([100, 120, 200, 200, 0.5], 5, 0)
    _write_zarr(src, [(states, actions)])
    root = zarr.open_group(str(src), mode="a")
    root["meta/episode_ends"][:] = np.array([4])
    with pytest.raises(ValueError, match="episode_ends"):
        import_zarr(src, tmp_path / "out", progress=False)
