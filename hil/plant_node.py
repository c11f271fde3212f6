"""The plant as the vehicle on the bus: PWM in, sensor samples out, in real time or in lockstep.

:class:`PlantNode` wraps a :class:`hil.plant.Plant` (stepped at 1 kHz) and the sensor
models of :mod:`hil.sensors` behind the vehicle bus contract of :mod:`protocol.canbus`:

- in: ``ArrayCommand`` PWM from the board node (channels from the vehicle description;
  a command may address a subset of channels, the others keep their last value);
- out: ``RawIMU`` 100 Hz, ``StaticPressure`` + ``StaticTemperature`` 50 Hz,
  ``MagneticFieldStrength2`` 50 Hz, ``esc.Status`` 10 Hz (one per ESC), ``NodeStatus``
  1 Hz from each of the plant's nodes (actuator, imu, baro, mag ids of the vehicle
  description), and pool-camera fixes (``VISION_POSITION_ESTIMATE``) 20 Hz over a
  :mod:`protocol.links` link (``udpout:127.0.0.1:PORT``) to the ground station;
- a truth log (JSON lines, one per IMU sample) for the harness to measure against.

Every sample is stamped with plant time (``RawImu.timestamp_usec``, the fix's ``usec``).
When several streams are due at one step, the IMU goes last: a board that runs its
control tick on the IMU sample has that step's pressure and field already.

Real time (``lockstep=False``): the plant time follows the wall clock from the start;
commands take effect at the plant step their arrival time falls in; a publication
later than one plant step behind its wall time counts as late (``late_events``,
``max_lateness_s``); the physics never skips steps. When the board's commands stop for
``command_timeout_s`` (0.5 s) the ESCs go neutral (``command_timeouts``), servos hold.
More than ``max_backlog_s`` (0.25 s) behind (a stalled process), the plant integrates up to
the wall clock without publishing the missed samples (``skipped_events``): no burst of
stale samples on the bus.

Lockstep (DESIGN section 7, the convention of :mod:`protocol.canbus` / docs/protocol.md):
the IMU sample of lockstep step k (plant time ``k / imu_rate_hz``) goes out with transfer
id ``k mod 32``; the plant does not integrate past it until an ``ArrayCommand`` from the
board with the same transfer id has arrived, then holds that command for the next IMU
period (on a serial bus the next step is computed while it waits, and sent at once when the
answer leaves the held PWM unchanged: :meth:`PlantNode.step_lockstep`; nothing of it leaves
the plant before the answer, and undone it leaves no trace). Commands that do not answer k
(another transfer id) still update the held PWM
but do not release the step (``unanswering_commands``). While it waits, the plant sends
the same IMU sample again every ``lockstep_resend_s`` (0.5 s; ``samples_resent``), so a
board that opened its port after the sample went out (pyserial flushes input on open)
still gets it: process start order does not matter. No answer within
``lockstep_timeout_s`` (5 s; ``lockstep_start_timeout_s``, 30 s, for the very first answer,
while the board process may still be starting) of wall clock raises
:class:`LockstepTimeoutError` naming the silent board node.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import can
import numpy as np
import orjson

from hil.errors import LockstepTimeoutError, PlantNodeConfigError, PlantNodeError
from hil.plant import Plant, PlantConfig, PlantState
from hil.sensors import SensorConfig, SensorSuite
from protocol.canbus import (
    ActuatorCommand,
    BufferedSerialBus,
    CanMessage,
    CanNode,
    CanNodeStats,
    EscStatus,
    MagneticField,
    NodeStatus,
    RawImu,
    Received,
    StaticPressure,
    StaticTemperature,
    batched,
    lockstep_transfer_id,
)
from protocol.links import Link
from protocol.vehicle import VehicleDescription

__all__ = [
    "LockstepTimeoutError",
    "PlantNode",
    "PlantNodeConfig",
    "PlantNodeError",
    "PlantNodeStats",
]

_log = logging.getLogger(__name__)

# The supply the ESC curve of the vehicle description was measured at ([T200] in
# protocol/data/oat_auv.toml: Blue Robotics T200 chart at 12 V); reported in esc.Status.
ESC_SUPPLY_V = 12.0
TRUTH_FLUSH_S = 0.1  # lockstep: longest wall time a truth record waits in the file buffer


@dataclass(frozen=True)
class PlantNodeConfig:
    """Rates, mode and timeouts of the plant node (rates in Hz of plant time)."""

    lockstep: bool = True
    step_hz: float = 1000.0
    imu_hz: float = 100.0
    pressure_hz: float = 50.0
    mag_hz: float = 50.0
    esc_status_hz: float = 10.0
    node_status_hz: float = 1.0
    vision_hz: float = 20.0
    lockstep_timeout_s: float = 5.0  # the board's own lockstep timeout default (firmware_sim)
    # The wait for the very first answer: the board process may still be starting (imports,
    # port opening); None: the same as lockstep_timeout_s.
    lockstep_start_timeout_s: float | None = 30.0
    # Resend an unanswered step this often: a board that holds the first sample until the GCS
    # arms judges sensor freshness (FS_SENS_TIMEOUT, 0.5 s) by these arrivals, so well below it.
    lockstep_resend_s: float = 0.2
    # Real time only: ESCs go neutral when the board's commands stop for this long, as an ESC
    # stops when its pulses stop (ours, not from a datasheet; 0: hold the last command forever).
    command_timeout_s: float = 0.5
    # Real time only: behind the wall clock by more than this (a stalled process), catch up
    # without publishing the missed samples (``skipped_events``) rather than in a burst.
    max_backlog_s: float = 0.25
    camera_system_id: int = 1
    camera_component_id: int = 197  # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY (MAVLink common.xml)
    # Lockstep on a serial bus: compute the next step (physics, samples, frames) while the board
    # works on this one, and keep it if the board's answer leaves the held PWM as it was (see
    # PlantNode.step_lockstep); what goes out is the same to the bit either way.
    speculate: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.step_hz) and self.step_hz > 0.0):
            raise PlantNodeConfigError(f"step_hz must be > 0, got {self.step_hz}")
        for name in ("imu_hz", "pressure_hz", "mag_hz", "esc_status_hz", "node_status_hz", "vision_hz"):
            rate = getattr(self, name)
            if rate == 0.0:
                continue
            period = self.step_hz / rate
            if not (rate > 0.0 and abs(period - round(period)) < 1e-9 and round(period) >= 1):
                raise PlantNodeConfigError(
                    f"{name} = {rate} must divide step_hz = {self.step_hz} (or be 0: off)"
                )
        if self.imu_hz <= 0.0:
            raise PlantNodeConfigError("imu_hz must be > 0: the IMU sample is the lockstep step")
        if not self.lockstep_timeout_s > 0.0:
            raise PlantNodeConfigError(f"lockstep_timeout_s must be > 0, got {self.lockstep_timeout_s}")
        start = self.lockstep_start_timeout_s
        if start is not None and not (math.isfinite(start) and start > 0.0):
            raise PlantNodeConfigError(f"lockstep_start_timeout_s must be > 0 or None, got {start}")
        if not (math.isfinite(self.max_backlog_s) and self.max_backlog_s > 0.0):
            raise PlantNodeConfigError(f"max_backlog_s must be > 0, got {self.max_backlog_s}")
        if not (math.isfinite(self.command_timeout_s) and self.command_timeout_s >= 0.0):
            raise PlantNodeConfigError(
                f"command_timeout_s must be >= 0 (0: off), got {self.command_timeout_s}"
            )
        if not (math.isfinite(self.lockstep_resend_s) and self.lockstep_resend_s >= 0.0):
            raise PlantNodeConfigError(
                f"lockstep_resend_s must be >= 0 (0: off), got {self.lockstep_resend_s}"
            )

    @property
    def dt_s(self) -> float:
        """The plant step."""
        return 1.0 / self.step_hz

    def period_steps(self, rate_hz: float) -> int:
        """Plant steps between two publications at ``rate_hz`` (0: never)."""
        return 0 if rate_hz == 0.0 else round(self.step_hz / rate_hz)


@dataclass(frozen=True)
class PlantNodeStats:
    """What the plant node did and what it dropped."""

    plant_steps: int
    plant_time_s: float
    lockstep_steps: int
    published: dict[str, int]
    samples_resent: int
    command_timeouts: int
    skipped_events: int
    transfers_sent: int
    commands_applied: int
    unanswering_commands: int
    foreign_commands: int
    other_messages: int
    send_errors: int
    late_events: int
    max_lateness_s: float
    pwm_clamped: int
    pwm_nan: int
    bus: CanNodeStats = field(default_factory=CanNodeStats)
    # lockstep steps computed ahead while the board answered, kept (the answer held the PWM) and undone
    speculation: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class _Undo:
    """What a step computed ahead changed, as it was before (:meth:`PlantNode._undo`)."""

    plant: tuple[Any, ...]
    sensors: tuple[Any, ...]
    tx: dict[str, tuple[dict[int, int], int, int]]
    n: int
    # what the step computed ahead added to the publication and send-error counts (the receive
    # counters move on while the answer is awaited: only these are taken back)
    published: dict[str, int]
    send_errors: int
    last_imu: RawImu | None
    step_sends: list[tuple[str, CanMessage]]
    step_fix: Any


@dataclass(frozen=True)
class _Ahead:
    """A lockstep step computed while the board answered the one before (:meth:`PlantNode._speculate`)."""

    undo: _Undo
    esc_pwm_us: tuple[float, ...]  # the PWM it was computed on
    servo_pwm_us: tuple[float, ...]
    frames: bytes  # its bus frames, unwritten
    k: int | None  # its IMU sample's lockstep step
    state: PlantState
    fix: Any  # its camera fix, unsent
    last_imu: RawImu | None
    step_sends: list[tuple[str, CanMessage]]


class PlantNode:
    """The plant on the vehicle bus; drive it with :meth:`run` (or :meth:`step_lockstep` in tests)."""

    def __init__(
        self,
        vehicle: VehicleDescription,
        bus: can.BusABC,
        config: PlantNodeConfig | None = None,
        *,
        plant_config: PlantConfig | None = None,
        initial: PlantState | None = None,
        sensors: SensorSuite | None = None,
        seed: int | None = None,
        vision: Link | None = None,
        truth_log: IO[str] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.vehicle = vehicle
        self.config = config if config is not None else PlantNodeConfig()
        pc = plant_config if plant_config is not None else PlantConfig(dt_s=self.config.dt_s)
        if abs(pc.dt_s - self.config.dt_s) > 1e-12:
            raise PlantNodeConfigError(f"plant dt_s {pc.dt_s} differs from 1/step_hz = {self.config.dt_s}")
        self.plant = Plant(vehicle, pc, initial)
        # Load the compiled plant kernel now (numba; a fraction of a second on first use), on a
        # throwaway copy, so that real time does not start behind the wall clock.
        neutral_us = [float(vehicle.esc.pwm_neutral_us)] * len(vehicle.thrusters)
        Plant(vehicle, pc, initial).step(neutral_us, neutral_us, 1)
        self.sensors = (
            sensors if sensors is not None else SensorSuite(SensorConfig.for_vehicle(vehicle), seed)
        )
        self._vision = vision
        self._codec: Any = None
        self._truth = truth_log
        self._clock = clock
        ids = vehicle.can_node_ids
        self.board_node_id = int(ids["board"])
        self._rx = CanNode(bus, int(ids["actuator"]))
        self._nodes = {
            "actuator": self._rx,
            "imu": CanNode(bus, int(ids["imu"])),
            "baro": CanNode(bus, int(ids["baro"])),
            "mag": CanNode(bus, int(ids["mag"])),
        }
        self._esc_index = {t.esc_channel: i for i, t in enumerate(vehicle.thrusters)}
        self._servo_index = {t.servo_channel: i for i, t in enumerate(vehicle.thrusters)}
        self._esc_pwm_us = np.full(len(vehicle.thrusters), float(vehicle.esc.pwm_neutral_us))
        self._servo_pwm_us = np.array(
            [vehicle.servo.pwm_from_angle(i, float(a)) for i, a in enumerate(self.plant.state.angle_rad)]
        )
        c = self.config
        self._periods = {
            "imu": c.period_steps(c.imu_hz),
            "pressure": c.period_steps(c.pressure_hz),
            "mag": c.period_steps(c.mag_hz),
            "esc_status": c.period_steps(c.esc_status_hz),
            "node_status": c.period_steps(c.node_status_hz),
            "vision": c.period_steps(c.vision_hz) if vision is not None else 0,
        }
        self._n = 0  # plant steps done
        self._event_grid = math.gcd(*(p for p in self._periods.values() if p))
        self._published = dict.fromkeys(self._periods, 0)
        self._c = {
            "commands_applied": 0,
            "unanswering_commands": 0,
            "foreign_commands": 0,
            "other_messages": 0,
            "send_errors": 0,
            "late_events": 0,
            "samples_resent": 0,
            "command_timeouts": 0,
            "skipped_events": 0,
        }
        self._last_command_s: float | None = None  # wall clock of the last board command
        self._max_late_s = 0.0
        self._t0_wall_s: float | None = None
        self._stop: threading.Event | None = None
        self._bus = bus
        self._last_imu: RawImu | None = None
        self._step_sends: list[tuple[str, CanMessage]] = []
        self._step_fix: Any = None
        self._answered_once = False
        self._truth_flushed_s = -math.inf
        self._pending_k: int | None = None  # a published IMU sample whose answer is still awaited
        self._ahead: _Ahead | None = None
        self._speculation_counts = {"speculated": 0, "kept": 0, "undone": 0}
        if vision is not None:
            from protocol.mavlink_codec import MavCodec

            self._codec = MavCodec(c.camera_system_id, c.camera_component_id)

    # ------------------------------------------------------------ queries

    @property
    def lockstep_step(self) -> int:
        """Index k of the next IMU sample (the lockstep step)."""
        imu = self._periods["imu"]
        return -(-self._n // imu)

    def stats(self) -> PlantNodeStats:
        """A snapshot of the counters."""
        return PlantNodeStats(
            plant_steps=self._n,
            plant_time_s=self.plant.t_s,
            lockstep_steps=self._n // self._periods["imu"],
            published=dict(self._published),
            max_lateness_s=self._max_late_s,
            pwm_clamped=self.plant.pwm_clamped,
            pwm_nan=self.plant.pwm_nan,
            bus=self._rx.stats,
            transfers_sent=sum(node.stats.transfers_out for node in self._nodes.values()),
            speculation=dict(self._speculation_counts),
            **self._c,
        )

    # ------------------------------------------------------------ running

    def run(self, duration_s: float | None = None, stop: threading.Event | None = None) -> PlantNodeStats:
        """Run until ``duration_s`` of plant time has passed or ``stop`` is set."""
        n_end = None if duration_s is None else round(duration_s * self.config.step_hz)
        self._stop = stop
        while (n_end is None or self._n < n_end) and not (stop is not None and stop.is_set()):
            if self.config.lockstep:
                self.step_lockstep(n_end)
            else:
                self._step_realtime(n_end, stop)
        return self.stats()

    def step_lockstep(self, n_end: int | None = None) -> None:
        """Publish what is due; after an IMU sample wait for its answer; integrate to the next event.

        On a serial bus (``config.speculate``) the next step is computed while the board works on
        this one: the physics on the PWM held now, the next event's samples, frames and truth
        record, kept off the wire. Between control ticks the board's answer repeats the command
        it answered last, so the held PWM stays as it was and that work is exactly what the
        plant would compute after the answer: it goes out at once (the chain's wait for the plant
        becomes the wait for the board alone). When the answer changes the PWM (a control tick, a
        fail-safe), or anything else arrives that does, the work is undone (plant, noise streams,
        transfer ids, counters back to where they were) and the step is computed as without it.
        What is published and logged never depends on it: nothing leaves the plant before the
        answer to the step before it, and the values are the same to the bit.
        """
        if self._pending_k is None:
            k_imu = self._publish_due()
            if k_imu is None:
                self._advance_to(self._lockstep_target(n_end))
                return
            self._pending_k = k_imu
        k = self._pending_k
        self._ahead = self._speculate(n_end)
        try:
            answered = self._wait_answer(k)
        except BaseException:  # a timeout, a bus error, an interrupt: the node stays at step k
            self._undo()
            raise
        if not answered:
            self._undo()
            return  # stopped while waiting: never integrate past an unanswered sample
        self._pending_k = None
        ahead = self._ahead
        if ahead is not None:
            stopping = self._stop is not None and self._stop.is_set()
            if not stopping and ahead.esc_pwm_us == tuple(self._esc_pwm_us.tolist()) and (
                ahead.servo_pwm_us == tuple(self._servo_pwm_us.tolist())
            ):
                self._ahead = None
                self._pending_k = self._keep(ahead)
                return
            # (a stop that came with the answer: integrate and stop before publishing, as without it)
            self._undo()
        self._advance_to(self._lockstep_target(n_end))

    def _lockstep_target(self, n_end: int | None) -> int:
        target = self._next_event_step()
        return target if n_end is None else min(target, n_end)

    def _speculate(self, n_end: int | None) -> _Ahead | None:
        """The next lockstep step computed on the PWM held now, nothing sent (None: not possible here)."""
        bus = self._bus
        if not (self.config.speculate and isinstance(bus, BufferedSerialBus)):
            return None
        target = self._lockstep_target(n_end)
        n_imu = self._periods["imu"]
        if (n_end is not None and target >= n_end) or target % n_imu:
            return None  # the run ends there, or no IMU sample is due: nothing to get ahead of
        plant, sensors = self.plant.snapshot(), self.sensors.snapshot()
        tx = {name: node.tx_state() for name, node in self._nodes.items()}
        n, published, send_errors = self._n, dict(self._published), self._c["send_errors"]
        last_imu, step_sends, step_fix = self._last_imu, self._step_sends, self._step_fix
        esc, servo = tuple(self._esc_pwm_us.tolist()), tuple(self._servo_pwm_us.tolist())
        self._advance_to(target)
        with bus.capture() as frames:
            k, state = self._publish_due_unbatched()  # its camera fix drawn, not sent
        undo = _Undo(
            plant=plant, sensors=sensors, tx=tx, n=n,
            published={name: self._published[name] - count for name, count in published.items()},
            send_errors=self._c["send_errors"] - send_errors,
            last_imu=last_imu, step_sends=step_sends, step_fix=step_fix,
        )  # fmt: skip
        ahead = _Ahead(
            undo=undo, esc_pwm_us=esc, servo_pwm_us=servo, frames=bytes(frames), k=k, state=state,
            fix=self._step_fix, last_imu=self._last_imu, step_sends=self._step_sends,
        )  # fmt: skip
        # while the answer is awaited, a resend repeats the step that was published
        self._last_imu, self._step_sends, self._step_fix = last_imu, step_sends, step_fix
        self._speculation_counts["speculated"] += 1
        return ahead

    def _keep(self, ahead: _Ahead) -> int | None:
        """Send the step computed ahead as :meth:`_publish_due` would have: the fix, then the bus
        frames in one write, then the truth record."""
        self._last_imu, self._step_sends, self._step_fix = ahead.last_imu, ahead.step_sends, ahead.fix
        if ahead.fix is not None:
            self._send_fix(ahead.fix)
        bus = self._bus
        assert isinstance(bus, BufferedSerialBus)
        bus.write_bytes(ahead.frames)  # a failing write raises, as the batched write does
        if ahead.k is not None:
            self._log_truth(ahead.k, ahead.state)
        self._speculation_counts["kept"] += 1
        return ahead.k

    def _undo(self) -> None:
        """Forget the step computed ahead, if any: everything back to before it."""
        ahead, self._ahead = self._ahead, None
        if ahead is None:
            return
        u = ahead.undo
        self.plant.restore(u.plant)
        self.sensors.restore(u.sensors)
        for name, node in self._nodes.items():
            node.restore_tx(u.tx[name])
        self._n = u.n
        for name, added in u.published.items():
            self._published[name] -= added
        self._c["send_errors"] -= u.send_errors
        self._last_imu, self._step_sends, self._step_fix = u.last_imu, u.step_sends, u.step_fix
        self._speculation_counts["undone"] += 1

    def _wait_answer(self, k: int) -> bool:
        """Wait for the board's answer to step k; False if stopped first."""
        tid = lockstep_transfer_id(k)
        cfg = self.config
        first = not self._answered_once
        timeout_s = cfg.lockstep_timeout_s
        if first and cfg.lockstep_start_timeout_s is not None:
            timeout_s = cfg.lockstep_start_timeout_s
        t_start = self._clock()
        deadline = t_start + timeout_s
        resend_s = self.config.lockstep_resend_s
        next_resend = t_start + resend_s if resend_s > 0.0 else math.inf
        while self._stop is None or not self._stop.is_set():
            now = self._clock()
            if now >= next_resend and self._last_imu is not None:
                # The whole step again (same values; the IMU last, with the same transfer id):
                # one sent before the board opened its port is lost to it (pyserial flushes
                # input on open), and a board holding the first sample until the GCS arms
                # judges the sensors' freshness by these arrivals.
                self._resend_step(tid)
                self._c["samples_resent"] += 1
                next_resend = now + resend_s
            left = deadline - now
            if left <= 0.0:
                what = f"ArrayCommand answering lockstep step {k} (transfer id {tid})"
                hint = "is it running?"
                if first:
                    what = f"first {what}"
                    hint = ("has it started, on this bus, with --lockstep? (a lockstep board holds the first "
                            "sample until a GCS has armed it: is the GCS running?)")
                raise LockstepTimeoutError(
                    f"board (CAN node {self.board_node_id})", self._clock() - t_start, what, hint
                )
            # Short waits so a stop request is seen within 50 ms.
            got = self._recv(min(left, 0.05, max(next_resend - now, 0.0)))
            if got is not None and self._handle(got, answer_tid=tid):
                self._answered_once = True
                return True
        return False

    def _resend_step(self, tid: int) -> None:
        """Send the last lockstep step's publications again, unchanged (no new noise drawn)."""
        # A resend takes the streams' next transfer ids, which the frames of a step computed
        # ahead already carry: that step is forgotten first (and computed again after the answer).
        self._undo()
        with batched(self._bus):
            self._resend_step_unbatched(tid)

    def _resend_step_unbatched(self, tid: int) -> None:
        for node, message in self._step_sends:
            self._send(node, message)
        if self._step_fix is not None:
            self._send_fix(self._step_fix)
        assert self._last_imu is not None
        self._send("imu", self._last_imu, transfer_id=tid)

    def _step_realtime(self, n_end: int | None, stop: threading.Event | None) -> None:
        dt_s = self.config.dt_s
        if self._t0_wall_s is None:
            self._t0_wall_s = self._clock() - self._n * dt_s
        t0 = self._t0_wall_s
        self._check_command_timeout()
        n_wall = math.floor((self._clock() - t0) / dt_s)
        if (n_wall - self._n) * dt_s > self.config.max_backlog_s:
            # Stalled: integrate every step (the physics never skips), publish nothing stale.
            self._c["late_events"] += 1
            self._max_late_s = max(self._max_late_s, (n_wall - self._n) * dt_s)
            n_to = n_wall - n_wall % self._event_grid
            if n_end is not None:
                n_to = min(n_to, n_end)
            self._c["skipped_events"] += -(-(n_to - self._n) // self._event_grid)
            _log.warning("plant node %.3f s behind the wall clock: catching up", (n_wall - self._n) * dt_s)
            self._advance_to(n_to)
            return
        self._publish_due()
        target = self._next_event_step()
        if n_end is not None:
            target = min(target, n_end)
        due_wall_s = t0 + target * dt_s
        while not (stop is not None and stop.is_set()):
            left = due_wall_s - self._clock()
            if left <= 0.0:
                break
            # Short waits so a stop request is seen within 50 ms.
            got = self._recv(min(left, 0.05))
            if got is None:
                continue
            # The command acts from the plant step its arrival falls in.
            n_now = min(max(math.floor((self._clock() - t0) / dt_s), self._n), target)
            self._advance_to(n_now)
            self._handle(got, answer_tid=None)
        self._advance_to(target)
        late_s = self._clock() - due_wall_s
        if late_s > dt_s:
            self._c["late_events"] += 1
        self._max_late_s = max(self._max_late_s, late_s)

    # ------------------------------------------------------------ internals

    def _check_command_timeout(self) -> None:
        timeout_s = self.config.command_timeout_s
        last = self._last_command_s
        if timeout_s > 0.0 and last is not None and self._clock() - last > timeout_s:
            self._esc_pwm_us[:] = float(self.vehicle.esc.pwm_neutral_us)
            self._c["command_timeouts"] += 1
            self._last_command_s = None  # counted once per silence
            _log.warning("plant node: no command from the board for %.2f s: ESCs neutral", timeout_s)

    def _recv(self, timeout_s: float) -> Received | None:
        """The next transfer within about ``timeout_s``.

        python-can's stock serial bus ignores ``recv``'s timeout and blocks for its pyserial
        timeout per read when the line is idle, which made real-time publications
        late; where the bus can tell (serial, socketcan) wait until it is readable
        (frames already buffered count) and only then read.
        """
        ready = self._rx.wait_readable(max(timeout_s, 0.0))
        if ready is None:
            return self._rx.recv_transfer(timeout_s)
        return self._rx.recv_transfer(0.0) if ready else None

    def _handle(self, got: Received, answer_tid: int | None) -> bool:
        """Apply a received transfer; True when it is the lockstep answer awaited."""
        msg = got.message
        if not isinstance(msg, ActuatorCommand):
            self._c["other_messages"] += 1
            return False
        if got.source_node_id != self.board_node_id:
            self._c["foreign_commands"] += 1
            return False
        for channel, pwm_us in msg.pwm_us:
            if channel in self._esc_index:
                self._esc_pwm_us[self._esc_index[channel]] = pwm_us
            elif channel in self._servo_index:
                self._servo_pwm_us[self._servo_index[channel]] = pwm_us
        self._c["commands_applied"] += 1
        self._last_command_s = self._clock()
        if answer_tid is None:
            return False
        if got.transfer_id == answer_tid:
            return True
        self._c["unanswering_commands"] += 1
        return False

    def _advance_to(self, n_target: int) -> None:
        if n_target > self._n:
            self.plant.step(self._esc_pwm_us, self._servo_pwm_us, n_target - self._n)
            self._n = n_target

    def _next_event_step(self) -> int:
        n = self._n
        return min(n + p - n % p for p in self._periods.values() if p)

    def _due(self, name: str) -> bool:
        p = self._periods[name]
        return p > 0 and self._n % p == 0

    def _send(self, node: str, message: CanMessage, transfer_id: int | None = None) -> None:
        try:
            self._nodes[node].send(message, transfer_id=transfer_id)
        except (can.CanError, OSError, ValueError) as err:
            self._c["send_errors"] += 1
            _log.warning("plant node: cannot send %s: %s", type(message).__name__, err)

    def _publish_due(self) -> int | None:
        """Publish every stream due at the current step; the lockstep step k if the IMU went out.

        The step's transfers leave in one write on a serial bus (:func:`protocol.canbus.batched`).
        """
        with batched(self._bus):
            k, state = self._publish_due_unbatched()
            if self._step_fix is not None:  # the fix before the bus write, as a kept step sends it
                self._send_fix(self._step_fix)
        if k is not None:  # after the write: the board answers while the truth is logged
            self._log_truth(k, state)
        return k

    def _publish_due_unbatched(self) -> tuple[int | None, PlantState]:
        n = self._n
        t_s = self.plant.t_s
        state = self.plant.state
        sends: list[tuple[str, CanMessage]] = []  # this step's samples, for lockstep resends
        self._step_fix = None
        if self._due("node_status"):
            uptime_s = int(t_s)
            for node in self._nodes:
                self._send(node, NodeStatus(uptime_s=uptime_s))
            self._published["node_status"] += 1
        if self._due("esc_status"):
            for i in range(len(self.vehicle.thrusters)):
                self._send("actuator", self._esc_status(i, state))
            self._published["esc_status"] += 1
        if self._due("pressure"):
            pressure_pa, temperature_k = self._pressure(state)
            sends += [("baro", StaticPressure(pressure_pa=pressure_pa)),
                      ("baro", StaticTemperature(temperature_k=temperature_k))]  # fmt: skip
            self._send(*sends[-2])
            self._send(*sends[-1])
            self._published["pressure"] += 1
        if self._due("mag"):
            sends.append(("mag", MagneticField(field_ga=self._mag(state))))
            self._send(*sends[-1])
            self._published["mag"] += 1
        if self._due("vision"):
            self._draw_fix(state)
            self._published["vision"] += 1
        if not self._due("imu"):
            return None, state
        self._step_sends = sends
        k = n // self._periods["imu"]
        gyro, accel = self._imu(state)
        self._last_imu = RawImu(timestamp_usec=round(t_s * 1e6), gyro_rad_s=gyro, accel_m_s2=accel)
        self._send("imu", self._last_imu, transfer_id=lockstep_transfer_id(k))
        self._published["imu"] += 1
        return k, state

    # ------------------------------------------------------------ samples

    def _esc_status(self, i: int, state: PlantState) -> EscStatus:
        """What an ESC reports: load from the thrust reached; rpm and current are not modelled (0)."""
        thrust = self.vehicle.esc.thrust_n
        peak_n = float(thrust[-1]) if state.thrust_n[i] >= 0.0 else -float(thrust[0])
        load = abs(float(state.thrust_n[i])) / peak_n if peak_n > 0.0 else 0.0
        return EscStatus(
            esc_index=i,
            voltage_v=ESC_SUPPLY_V,
            temperature_k=self.sensors.config.water_temperature_k,
            power_rating_pct=min(round(100.0 * load), 100),
        )

    def _pressure(self, state: PlantState) -> tuple[float, float]:
        sample = self.sensors.pressure(state)
        return sample.pressure_pa, sample.temperature_k

    def _mag(self, state: PlantState) -> tuple[float, float, float]:
        return self.sensors.mag_values(state)

    def _imu(self, state: PlantState) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        return self.sensors.imu_values(state, self.plant.body_acceleration())

    def _draw_fix(self, state: PlantState) -> None:
        """The step's camera fix (sent by the caller: :meth:`_publish_due`, or :meth:`_keep`)."""
        if self._vision is None or self._codec is None:
            return
        self._step_fix = self.sensors.vision(state)

    def _send_fix(self, fix: Any) -> None:
        if self._vision is None or self._codec is None:
            return
        x, y, z = (float(v) for v in fix.position_m)
        # The camera sees position and yaw only: roll and pitch unknown (NaN), and the
        # covariance unknown (NaN first element, as the MAVLink message definition asks).
        msg = self._codec.mav.vision_position_estimate_encode(
            round(fix.t_s * 1e6), x, y, z, math.nan, math.nan, fix.yaw_rad, [math.nan] + [0.0] * 20
        )
        try:
            self._vision.send(self._codec.encode(msg))
        except OSError as err:
            self._c["send_errors"] += 1
            _log.warning("plant node: cannot send a camera fix: %s", err)

    def _log_truth(self, k: int, state: PlantState) -> None:
        if self._truth is None:
            return
        record: dict[str, Any] = {
            "k": k,
            "t_s": state.t_s,
            "position_m": state.position_m.tolist(),
            "quaternion": state.quaternion.tolist(),
            "euler_rad": state.euler_rad.tolist(),
            "nu": state.nu.tolist(),
            "thrust_n": state.thrust_n.tolist(),
            "angle_rad": state.angle_rad.tolist(),
            "esc_pwm_us": self._esc_pwm_us.tolist(),
            "servo_pwm_us": self._servo_pwm_us.tolist(),
        }
        if not self.config.lockstep and self._t0_wall_s is not None:
            record["wall_s"] = self._clock() - self._t0_wall_s
        # orjson (C) rather than json: the same values in 1.7 us instead of 32 us of the plant's
        # step (docs/groundstation.md, "The run log's serialiser"); a non-finite value is written as
        # null, which read_truth's float arrays take back as NaN.
        line = orjson.dumps(record, default=_numpy_value, option=orjson.OPT_APPEND_NEWLINE)
        self._truth.write(line.decode("ascii"))
        # Real time: every record on disk at once (a harness reads the log live). Lockstep: at
        # most TRUTH_FLUSH_S of wall clock behind (a write per step cost the plant ~30 us of a
        # ~1 ms step, benchmarks/fil.py); the file is complete when the node stops.
        now = self._clock()
        if not self.config.lockstep or now - self._truth_flushed_s >= TRUTH_FLUSH_S:
            self._truth.flush()
            self._truth_flushed_s = now


def _numpy_value(value: Any) -> Any:
    """orjson's hook for a numpy scalar or array in a truth record (json took a float64 as a float)."""
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    raise TypeError(f"a truth record cannot hold a {type(value).__name__}")


def open_truth_log(path: Path) -> IO[str]:
    """Open the truth log for writing (JSON lines; :class:`PlantNode` decides when to flush)."""
    return path.open("w", encoding="utf-8")
