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


def test_a_phase_moves_a_task_off_the_tick_where_the_others_fire() -> None:
    sched = Scheduler(100.0, perf_clock=FakePerf())
    runs: dict[str, list[float]] = {"hb": [], "status": []}
    sched.add("hb", 1.0, runs["hb"].append)
    sched.add("status", 10.0, runs["status"].append, phase_s=0.02)
    for k in range(100):
        sched.tick(round(k * 0.01, 9))
    assert runs["hb"] == [0.0]
    assert runs["status"] == pytest.approx([0.02 + 0.1 * i for i in range(10)])
    assert sched.stats.missed_slots == 0
    with pytest.raises(SchedulerError):
        sched.add("bad", 1.0, runs["hb"].append, phase_s=-1.0)


def test_run_if_due_takes_the_slot_early_and_keeps_the_rate() -> None:
    """An event (a sample arriving 3 ms after each tick) runs a 20 Hz task when its slot is near."""
    sched = Scheduler(100.0, perf_clock=FakePerf())
    runs: list[float] = []
    sched.add("imu", 20.0, runs.append)
    early = 0
    for k in range(100):
        sched.tick(round(k * 0.01, 9))
        t_event = round(k * 0.01 + 0.003, 9)
        if sched.run_if_due("imu", t_event, lead_s=0.01):
            early += 1
    # slots 0, 0.05, ..., 1.00 (the last taken by the event at 0.993): the rate, no slot twice
    assert len(runs) == 21
    assert early == 20  # every slot but the first (the first tick anchors the grid and runs it)
    assert all(round(t * 1000) % 50 == 43 for t in runs[1:])  # 7 ms before each slot
    assert not sched.run_if_due("imu", 0.9931, lead_s=0.0)  # not due, no lead: nothing runs
