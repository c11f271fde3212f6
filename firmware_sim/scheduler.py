"""A fixed-rate cooperative scheduler in the style of ArduPilot's AP_Scheduler.

Tasks run at their own rate on an injected clock: :meth:`Scheduler.tick` is given
``now_s`` and runs every task whose slot has come, in declaration order (so input
tasks declared first feed the ones after them in the same tick). Slots stay on
their grid ``t0 + k / rate``: a late task runs once, never in a burst, and the
whole slots it missed are counted. A tick whose work takes longer than the base
loop period (measured on a separate ``perf_clock``, wall time by default) is an
overrun; both counts are reported in :class:`SchedulerStats`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from firmware_sim.errors import SchedulerError

__all__ = ["Scheduler", "SchedulerStats", "TaskStats"]

TaskFn = Callable[[float], None]


@dataclass(frozen=True)
class TaskStats:
    """Counters of one task."""

    name: str
    rate_hz: float
    runs: int
    missed_slots: int
    max_run_s: float


@dataclass(frozen=True)
class SchedulerStats:
    """Counters of the whole scheduler."""

    ticks: int
    overruns: int
    missed_slots: int
    load: float
    max_tick_s: float
    tasks: tuple[TaskStats, ...]


_EPS_S = 1e-9  # clock comparisons tolerate float rounding of the slot grid (1 ns)


class _Task:
    __slots__ = (
        "anchor_s", "fn", "generation", "max_run_s", "missed_slots", "name", "period_s", "phase_s", "rate_hz",
        "runs", "slot",
    )

    def __init__(self, name: str, rate_hz: float, fn: TaskFn, phase_s: float = 0.0) -> None:
        self.name = name
        self.fn = fn
        self.phase_s = phase_s
        self.rate_hz = 0.0
        self.period_s = math.inf
        self.anchor_s = math.inf  # slot k is due at anchor_s + k * period_s (no accumulated rounding)
        self.slot = 0
        self.runs = 0
        self.missed_slots = 0
        self.max_run_s = 0.0
        self.generation = 0
        self.set_rate(rate_hz, None)

    @property
    def next_due_s(self) -> float:
        if self.anchor_s in (math.inf, -math.inf):
            return self.anchor_s
        return self.anchor_s + self.slot * self.period_s

    def set_rate(self, rate_hz: float, now_s: float | None) -> None:
        if not math.isfinite(rate_hz) or rate_hz < 0.0:
            raise SchedulerError(f"task {self.name!r}: rate must be a finite number >= 0 Hz, got {rate_hz!r}")
        self.generation += 1
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / rate_hz if rate_hz > 0.0 else math.inf
        self.slot = 0
        if rate_hz == 0.0:
            self.anchor_s = math.inf
        elif now_s is not None:
            self.anchor_s = now_s  # a (re)enabled stream starts now, then keeps its new grid
        else:
            self.anchor_s = -math.inf  # the next tick runs it and anchors the grid


class Scheduler:
    """Run named tasks at fixed rates on an injected clock.

    ``loop_rate_hz`` is the base loop (the fastest task's rate, 100 Hz on this board): a
    tick that takes longer than its period counts as an overrun.
    """

    def __init__(
        self, loop_rate_hz: float = 100.0, perf_clock: Callable[[], float] = time.perf_counter
    ) -> None:
        if not math.isfinite(loop_rate_hz) or loop_rate_hz <= 0.0:
            raise SchedulerError(f"loop rate must be > 0 Hz, got {loop_rate_hz!r}")
        self.loop_period_s = 1.0 / loop_rate_hz
        self._perf = perf_clock
        self._tasks: dict[str, _Task] = {}
        self._ticks = 0
        self._overruns = 0
        self._busy_s = 0.0
        self._max_tick_s = 0.0
        self._first_s: float | None = None
        self._last_s: float | None = None

    def add(self, name: str, rate_hz: float, fn: TaskFn, phase_s: float = 0.0) -> None:
        """Declare a task; ``rate_hz`` 0 declares it disabled.

        ``phase_s``: its grid starts that long after the tick that first finds it enabled
        (ArduPilot spreads its slow tasks the same way), so slow tasks do not all land on
        one tick; a rate set later with a time anchors at that time, without the phase.
        """
        if not name or name in self._tasks:
            raise SchedulerError(f"task name {name!r} is empty or already used")
        if not (math.isfinite(phase_s) and phase_s >= 0.0):
            raise SchedulerError(f"task {name!r}: phase must be a finite number >= 0 s, got {phase_s!r}")
        self._tasks[name] = _Task(name, rate_hz, fn, phase_s)

    def set_rate(self, name: str, rate_hz: float, now_s: float | None = None) -> None:
        """Change a task's rate (0 disables it); it next runs at ``now_s`` (or the next tick)."""
        task = self._task(name)
        if rate_hz == task.rate_hz:
            return
        task.set_rate(rate_hz, now_s)

    def rate_hz(self, name: str) -> float:
        """A task's current rate."""
        return self._task(name).rate_hz

    def _task(self, name: str) -> _Task:
        try:
            return self._tasks[name]
        except KeyError:
            raise SchedulerError(f"no task named {name!r}") from None

    def next_due_s(self) -> float:
        """The earliest time any task is due (``inf`` when all are disabled)."""
        return min((t.next_due_s for t in self._tasks.values()), default=math.inf)

    def run_if_due(self, name: str, now_s: float, lead_s: float = 0.0) -> bool:
        """Run one task now if its slot falls before ``now_s + lead_s``; the slot is then used.

        For work triggered by an event (a sensor sample arriving) that a fixed-rate task
        would otherwise do at its next slot: the rate stays the task's, the wait goes.
        """
        task = self._task(name)
        due_s = task.next_due_s
        if due_s == math.inf or now_s + lead_s < due_s - _EPS_S:
            return False
        if due_s == -math.inf:
            if task.phase_s > 0.0:
                return False  # its grid is anchored by the next tick
            task.anchor_s = due_s = now_s
        late_slots = max(0, int((now_s - due_s) / task.period_s + _EPS_S))
        task.missed_slots += late_slots
        generation = task.generation
        t0 = self._perf()
        task.fn(now_s)
        task.max_run_s = max(task.max_run_s, self._perf() - t0)
        task.runs += 1
        if task.generation == generation:
            task.slot += late_slots + 1
        return True

    def tick(self, now_s: float) -> int:
        """Run the tasks due at ``now_s``; return how many ran."""
        if self._first_s is None:
            self._first_s = now_s
        self._last_s = now_s
        start = self._perf()
        ran = 0
        for task in self._tasks.values():
            due_s = task.next_due_s
            if now_s < due_s - _EPS_S:
                continue
            if due_s == -math.inf:
                task.anchor_s = due_s = now_s + task.phase_s
                if task.phase_s > 0.0:
                    continue
            late_slots = max(0, int((now_s - due_s) / task.period_s + _EPS_S))
            task.missed_slots += late_slots
            generation = task.generation
            t0 = self._perf()
            task.fn(now_s)
            run_s = self._perf() - t0
            task.max_run_s = max(task.max_run_s, run_s)
            task.runs += 1
            ran += 1
            # A task that changed its own rate while running keeps the slot set_rate gave it.
            if task.generation == generation:
                task.slot += late_slots + 1
            elif task.next_due_s <= now_s + _EPS_S:
                task.anchor_s = now_s
                task.slot = 1
        elapsed = self._perf() - start
        self._ticks += 1
        self._busy_s += elapsed
        self._max_tick_s = max(self._max_tick_s, elapsed)
        if elapsed > self.loop_period_s:
            self._overruns += 1
        return ran

    @property
    def overruns(self) -> int:
        """Ticks that took longer than the base loop period."""
        return self._overruns

    @property
    def load(self) -> float:
        """Busy time over elapsed clock time (``stats.load`` without building the snapshot)."""
        if self._first_s is None or self._last_s is None or self._last_s <= self._first_s:
            return 0.0
        return self._busy_s / (self._last_s - self._first_s)

    @property
    def stats(self) -> SchedulerStats:
        """A snapshot of the counters; ``load`` is busy time over elapsed clock time (0..1+)."""
        span = 0.0
        if self._first_s is not None and self._last_s is not None:
            span = self._last_s - self._first_s
        load = self._busy_s / span if span > 0.0 else 0.0
        return SchedulerStats(
            ticks=self._ticks,
            overruns=self._overruns,
            missed_slots=sum(t.missed_slots for t in self._tasks.values()),
            load=load,
            max_tick_s=self._max_tick_s,
            tasks=tuple(
                TaskStats(t.name, t.rate_hz, t.runs, t.missed_slots, t.max_run_s)
                for t in self._tasks.values()
            ),
        )
