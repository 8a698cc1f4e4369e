"""tools/bench_loop_probes.median_parts: the split runs' per-part medians (the runs
themselves are real-time: `python -m tools.bench --only loop`)."""

from __future__ import annotations

from tools.bench_loop_probes import median_parts


def test_per_part_medians_count_a_missing_part_as_zero() -> None:
    runs = [{"control": 30.0, "fence": 0.8}, {"control": 10.0}, {"control": 20.0, "fence": 0.4}]
    assert median_parts(runs) == {"control": 20.0, "fence": 0.4}
    assert list(median_parts(runs)) == ["control", "fence"]  # first-seen order, as printed
