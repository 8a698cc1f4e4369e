"""tools/bench_ab's pure parts: the ABBA order, the summary and the sides it refuses (the runs
themselves: tests/e2e/test_bench_smoke.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tools.bench_ab import SideError, order, prepare, summarize


def test_pairs_alternate_abba() -> None:
    assert [order(i) for i in range(4)] == [("before", "after"), ("after", "before"),
                                            ("before", "after"), ("after", "before")]


def test_summary_is_the_ratio_of_the_medians_and_each_pair_s() -> None:
    s = summarize([0.06, 0.08, 0.07], [0.03, 0.06, 0.07])
    assert s["before_share"] == pytest.approx(0.07)
    assert s["after_share"] == pytest.approx(0.06)
    assert s["ratio"] == pytest.approx(0.06 / 0.07)
    assert s["pair_ratios"] == pytest.approx([0.5, 0.75, 1.0])
    assert s["pair_ratio_median"] == pytest.approx(0.75)


@pytest.mark.parametrize("before, after", [([], []), ([0.05], [0.05, 0.04]), ([0.0], [0.1])])
def test_summary_refuses_what_was_not_measured(before: list[float], after: list[float]) -> None:
    with pytest.raises(ValueError):
        summarize(before, after)


def test_a_directory_without_the_loop_rig_is_refused(tmp_path: Path) -> None:
    with pytest.raises(SideError, match="no tools/bench_loop_runs.py"):
        prepare("before", str(tmp_path), tmp_path / "work", build=False)


def test_neither_a_directory_nor_a_commit_is_refused(tmp_path: Path) -> None:
    with pytest.raises(SideError, match="neither a directory nor a commit|git is not"):
        prepare("before", "no-such-commit-0123456789", tmp_path, build=False)
