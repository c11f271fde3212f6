"""The fixed-rate scheduler on an injected clock."""

from __future__ import annotations

import pytest

from firmware_sim.errors import SchedulerError
from firmware_sim.scheduler import Scheduler


class FakePerf:
    """A perf counter the test advances by hand (each call returns the current value)."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_tasks_run_at_their_rates_over_a_simulated_second() -> None:
    sched = Scheduler(100.0, perf_clock=FakePerf())
    runs: dict[str, list[float]] = {"fast": [], "hb": [], "fs": []}
    sched.add("fast", 100.0, runs["fast"].append)
    sched.add("hb", 1.0, runs["hb"].append)
    sched.add("fs", 10.0, runs["fs"].append)
    for k in range(1000):  # 1 kHz ticking for 1 s
        sched.tick(k * 0.001)
    assert len(runs["fast"]) == 100
    assert len(runs["fs"]) == 10
    assert len(runs["hb"]) == 1
    assert sched.stats.missed_slots == 0
    assert runs["fs"][1] - runs["fs"][0] == pytest.approx(0.1)


def test_late_ticks_count_missed_slots_and_do_not_burst() -> None:
    sched = Scheduler(100.0, perf_clock=FakePerf())
    calls: list[float] = []
    sched.add("t", 100.0, calls.append)
    sched.tick(0.0)
    sched.tick(0.055)  # slots 0.01 .. 0.05 due: one run serves 0.05, 0.01 .. 0.04 are missed
    assert calls == [0.0, 0.055]
    assert sched.stats.missed_slots == 4
    sched.tick(0.0555)
    assert len(calls) == 2  # the grid stays at 0.06
    sched.tick(0.06)
    assert len(calls) == 3


def test_overrun_is_a_tick_longer_than_the_loop_period() -> None:
    perf = FakePerf()
    sched = Scheduler(100.0, perf_clock=perf)

    def slow(now_s: float) -> None:
        perf.t += 0.02  # 20 ms of "work"

    sched.add("slow", 10.0, slow)
    sched.tick(0.0)
    sched.tick(0.1)
    assert sched.stats.overruns == 2
    assert sched.stats.max_tick_s == pytest.approx(0.02)


def test_rate_change_and_disable() -> None:
    sched = Scheduler(100.0, perf_clock=FakePerf())
    calls: list[float] = []
    sched.add("s", 10.0, calls.append)
    sched.tick(0.0)
    sched.set_rate("s", 0.0)
    for k in range(1, 20):
        sched.tick(k * 0.05)
    assert calls == [0.0]
    sched.set_rate("s", 20.0, now_s=1.0)
    for k in range(0, 21):
        sched.tick(1.0 + k * 0.01)
    assert len(calls) == 1 + 5  # 1.00, 1.05, ..., 1.20
    with pytest.raises(SchedulerError):
        sched.set_rate("s", -1.0)
    with pytest.raises(SchedulerError):
        sched.add("s", 1.0, calls.append)
