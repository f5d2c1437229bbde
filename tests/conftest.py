"""Fixtures shared by the test modules.

The test fixtures' modules (tests/helpers_*.py) import as top-level modules: tests/ has no
__init__.py, so pytest's default (prepend) import mode puts tests/ on sys.path; nothing in
wag_plan imports them.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch

from helpers_scripted_push import ScriptedPushConfig, write_scripted_dataset


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """Tiny models run fastest on one thread, and on a shared machine two threads thrash."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A tiny scripted-push dataset (1 train, 2 val episodes of 50 steps) for the evaluation tests;
    a module defining its own ``dataset`` uses that instead."""
    return write_scripted_dataset(tmp_path_factory.mktemp("data"),
                                  ScriptedPushConfig(n_train_episodes=1, n_val_episodes=2, episode_length=50))
