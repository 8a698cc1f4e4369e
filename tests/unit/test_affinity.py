"""--cpus: the cpulist parser, the pinning call and the demo's argv (the real processes that
take the option: tests/e2e/test_affinity_processes.py)."""

from __future__ import annotations

import os

import pytest

from vfo_rt.cli.demo import DemoConfig, load_mission, pin_cpu, service_argv, sim_argv
from vfo_rt.io import affinity

needs_affinity = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"),
                                    reason="no sched_setaffinity on this OS")


def test_cpu_lists_parse_like_taskset():
    assert affinity.parse_cpu_list("3") == {3}
    assert affinity.parse_cpu_list("0,2") == {0, 2}
    assert affinity.parse_cpu_list("0-3, 6") == {0, 1, 2, 3, 6}
    for bad in ("", "a", "3-1", "-1", "1,,2", "0-x"):
        with pytest.raises(ValueError, match="--cpus"):
            affinity.parse_cpu_list(bad)


def test_format_is_the_inverse():
    for cpus in ({0}, {0, 1, 2, 5}, {1, 3}, {4, 5, 6, 7}):
        text = affinity.format_cpus(cpus)
        assert affinity.parse_cpu_list(text) == cpus
    assert affinity.format_cpus({0, 1, 2, 5}) == "0-2,5"


@needs_affinity
def test_a_cpu_outside_the_allowed_set_is_refused_with_the_ones_that_exist():
    allowed = affinity.allowed_cpus()
    assert allowed
    n = os.cpu_count() or 1
    with pytest.raises(ValueError, match=f"has CPUs {affinity.format_cpus(set(range(n)))}"):
        affinity.pin_process(frozenset({n + 63}))
    assert affinity.allowed_cpus() == allowed  # unchanged


def test_demo_pins_both_children_in_lockstep_only(tmp_path):
    m = load_mission("simA")
    lock = DemoConfig(lockstep=True, out_dir=tmp_path)
    cpu = affinity.lockstep_cpu()
    assert pin_cpu(lock) == cpu
    pin = [] if cpu is None else [f"--cpus={cpu}"]
    for argv in (sim_argv(lock, m), service_argv(lock, 5760, 14550)):
        assert [a for a in argv if a.startswith("--cpus")] == pin
    for cfg in (DemoConfig(lockstep=True, pin_lockstep=False, out_dir=tmp_path),
                DemoConfig(speedup=10.0, out_dir=tmp_path), DemoConfig(out_dir=tmp_path)):
        assert pin_cpu(cfg) is None
        for argv in (sim_argv(cfg, m), service_argv(cfg, 5760, 14550)):
            assert not any(a.startswith("--cpus") for a in argv)
