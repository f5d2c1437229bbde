"""The per-seed result files: resume only what the same configuration wrote, refuse the rest clearly."""

from __future__ import annotations

from pathlib import Path

import pytest

from wag_plan.evaluation.store import ResultStore

CONFIG = {"model": "wag", "planner": "cem"}


def test_a_finished_seed_is_resumed_by_the_same_configuration_only(tmp_path: Path) -> None:
    ResultStore(tmp_path, CONFIG).save_seed(0, {"seed": 0, "successes": 3})
    assert ResultStore(tmp_path, CONFIG).load_seed(0) == {"seed": 0, "successes": 3}
    assert ResultStore(tmp_path, CONFIG).load_seed(1) is None
    assert ResultStore(tmp_path, CONFIG, resume=False).load_seed(0) is None
    with pytest.raises(ValueError, match=r"another configuration \(differs in \['planner'\]\)"):
        ResultStore(tmp_path, {**CONFIG, "planner": "mppi"}).load_seed(0)


@pytest.mark.parametrize("content, message", [("{not json", "unreadable partial result"),
                                              ("[1, 2]", "is not a seed result"),
                                              ('{"fingerprint": "x"}', "is not a seed result")])
def test_a_damaged_seed_file_is_refused_with_what_to_do(tmp_path: Path, content: str, message: str) -> None:
    store = ResultStore(tmp_path, CONFIG)
    store.seed_path(0).parent.mkdir(parents=True)
    store.seed_path(0).write_text(content)
    with pytest.raises(ValueError, match=message) as err:
        store.load_seed(0)
    assert "--no-resume" in str(err.value)
