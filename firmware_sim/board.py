"""The board: the GCS link, the vehicle bus, parameters, safety, mixer and telemetry wired together.

Drivable in-process with an injected clock: :meth:`Board.tick` takes ``now_s`` (seconds
since boot) and runs whatever the scheduler says is due. The tasks, in the order
they run within a tick:

=================  =========  ====================================================
task               rate       does
=================  =========  ====================================================
``can_in``         100 Hz     drain the vehicle bus: IMU, pressure, temperature, mag
``gcs_in``         100 Hz     drain the GCS link: heartbeats, commands, params, setpoints
``mixer``          100 Hz     setpoint -> PWM, ArrayCommand on the bus
``failsafe``       10 Hz      GCS / setpoint / sensor timeouts -> neutral and disarm
``heartbeat``      1 Hz       HEARTBEAT on the link, NodeStatus on the bus
``params_out``     100 Hz     PARAM_VALUE replies, a few per tick (list requests)
stream tasks       SR0_*      SCALED_IMU, SCALED_PRESSURE, SYS_STATUS, SERVO_OUTPUT_RAW
=================  =========  ====================================================

Every input is checked before it changes anything; what is refused is counted
(:class:`BoardStats`) and, when a person should know, announced by STATUSTEXT
(rate-limited, so garbage cannot flood the link).
"""

from __future__ import annotations

import logging
import math
import select
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import can

from firmware_sim.errors import FirmwareError, LockstepTimeoutError, ParamError
from firmware_sim.mixer import ActuatorOutputs, OutputLimits, mix, neutral_outputs
from firmware_sim.params import ParamTable
from firmware_sim.safety import Failsafe, SafetyConfig, SafetyMonitor
from firmware_sim.scheduler import Scheduler, SchedulerStats
from firmware_sim.telemetry import (
    STREAMS,
    command_ack,
    heartbeat,
    param_value,
    scaled_imu,
    scaled_pressure,
    servo_output_raw,
    statustext,
    sys_status,
)
from protocol.canbus import (
    LOCKSTEP_TRANSFER_ID_MODULO,
    ActuatorCommand,
    CanNode,
    MagneticField,
    NodeStatus,
    RawImu,
    Received,
    StaticPressure,
    StaticTemperature,
    encode_frame_data,
)
from protocol.mavlink_codec import CodecStats, MavCodec, Message, mavlink
from protocol.signing import SigningConfig
from protocol.units import STANDARD_GRAVITY_M_S2
from protocol.vehicle import VehicleDescription

__all__ = ["ActuatorSender", "Board", "BoardStats", "ByteLink", "LockstepConfig", "SensorState"]

logger = logging.getLogger(__name__)

COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
LOOP_RATE_HZ = 100.0
FAILSAFE_RATE_HZ = 10.0
HEARTBEAT_RATE_HZ = 1.0
MAX_STREAM_RATE_HZ = 50.0  # the fastest stream MAV_CMD_SET_MESSAGE_INTERVAL may ask for
PARAMS_PER_TICK = 8  # PARAM_VALUEs sent per 100 Hz tick while answering a list request
MAX_LINK_CHUNKS_PER_TICK = 64  # bounds one tick's work on a flooded link
MAX_CAN_TRANSFERS_PER_TICK = 256
STATUSTEXT_MIN_INTERVAL_S = 1.0  # per kind of complaint
SETPOINT_TOLERANCE = 1.01  # a setpoint 1 % beyond a limit is clamped; more is refused
# Real time: a setpoint that has not come 1.2 periods after the last one is taken as lost on the
# radio, and the last two are carried one period on (SP_COAST_MAX periods at most); the 0.2
# period is the margin for the arrival jitter (GCS answer time, telemetry queued on the radio).
COAST_AFTER_PERIODS = 1.2
COAST_PERIOD_MAX_S = 0.2  # two setpoints further apart than this give no slope to carry on
# Streams the GCS does not time its control step by start 2-3 ticks into their grid, so they
# do not land on the tick where every stream and the heartbeat fire together (the board
# tick's p99 was that tick: benchmarks/protocol.py). SCALED_IMU and SCALED_PRESSURE stay
# aligned (lockstep: the pressure arrives with every other SCALED_IMU).
STREAM_PHASE_S = {"SYS_STATUS": 0.02, "SERVO_OUTPUT_RAW": 0.03}

# Plausibility bounds of samples from the bus: a sensor reporting beyond the full scale
# of a typical part is broken, not extreme. MPU-9250 datasheet (InvenSense PS-MPU-9250A-01):
# accelerometer +-16 g, gyroscope +-2000 deg/s, magnetometer (AK8963) +-4800 uT = 48 gauss.
ACCEL_MAX_M_S2 = 16.0 * STANDARD_GRAVITY_M_S2
GYRO_MAX_RAD_S = math.radians(2000.0)
MAG_MAX_GAUSS = 48.0
# Bar30 (Blue Robotics, MS5837-30BA) reads 0..30 bar; 300 kPa headroom above that.
PRESSURE_MAX_PA = 3.3e6
TEMPERATURE_RANGE_K = (173.15, 423.15)  # -100 .. 150 C


class ByteLink(Protocol):
    """What the board needs of a link (``protocol.links.Link`` has this shape)."""

    def send(self, data: bytes) -> None: ...

    def recv(self, timeout_s: float | None = None) -> bytes: ...

    def fileno(self) -> int | None: ...


class ActuatorSender:
    """Sends the ArrayCommand of the board's outputs, re-using the encoding of repeated pulses.

    Why not ``CanNode.send`` every tick: dronecan's pure-Python DSDL serialisation costs
    about 1.5 ms per 8-channel ArrayCommand on this machine, and the pulses only change
    when a setpoint arrives (20 Hz) while the bus wants them at 100 Hz. So each distinct
    command is encoded once by :func:`protocol.canbus.encode_frames`; a repeat only gets
    the new transfer id written into each frame's tail byte (DroneCAN transport: the low
    5 bits; the transfer CRC covers the payload only). Tests check it against a fresh encode.
    """

    def __init__(self, node: CanNode, vehicle: VehicleDescription) -> None:
        self.node = node
        self.vehicle = vehicle
        self._key: tuple[tuple[int, ...], tuple[int, ...]] | None = None
        self._can_id = 0
        self._datas: list[bytes] = []
        self._tid = 0
        self.transfers_out = 0
        self.encodes = 0

    def frame_data(self, outputs: ActuatorOutputs, transfer_id: int) -> tuple[int, list[bytes]]:
        """CAN id and frame data of the ArrayCommand carrying ``outputs`` with ``transfer_id``."""
        key = (outputs.esc_pwm_us, outputs.servo_pwm_us)
        tid = transfer_id % LOCKSTEP_TRANSFER_ID_MODULO
        if key != self._key:
            msg = ActuatorCommand.for_thrusters(self.vehicle, outputs.esc_pwm_us, outputs.servo_pwm_us)
            self._can_id, self._datas = encode_frame_data(msg, self.node.node_id, 0)
            self._key = key
            self.encodes += 1
        return self._can_id, [d[:-1] + bytes(((d[-1] & 0xE0) | tid,)) for d in self._datas]

    def frames(self, outputs: ActuatorOutputs, transfer_id: int) -> list[can.Message]:
        """The frames of the ArrayCommand carrying ``outputs`` with ``transfer_id``."""
        can_id, datas = self.frame_data(outputs, transfer_id)
        return [can.Message(arbitration_id=can_id, data=d, is_extended_id=True) for d in datas]

    def send(self, outputs: ActuatorOutputs, transfer_id: int | None = None) -> int:
        """Send ``outputs`` (next transfer id unless given); return the transfer id used."""
        tid = self._tid if transfer_id is None else transfer_id % LOCKSTEP_TRANSFER_ID_MODULO
        self._tid = (tid + 1) % LOCKSTEP_TRANSFER_ID_MODULO
        self.node.send_frame_data(*self.frame_data(outputs, tid))  # one write on a serial bus
        self.transfers_out += 1
        return tid


@dataclass(frozen=True)
class LockstepConfig:
    """Lockstep (DESIGN section 7): control rate on plant time, wall-clock timeout for silent peers."""

    control_rate_hz: float = 20.0  # the GCS loop rate (DESIGN section 4)
    timeout_s: float = 5.0
    poll_s: float = 0.05  # longest single wait, so a stop request is seen
    #: determinism (DESIGN section 7): the first sample is not answered until the GCS has
    #: armed the board, so plant time stands still while the GCS starts; meanwhile the board
    #: serves heartbeats, parameters, the held sample's telemetry and arming on the wall clock
    hold_until_armed: bool = True
    hold_stream_hz: float = 5.0  # held-sample SCALED_PRESSURE + SCALED_IMU while holding (wall clock)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.control_rate_hz) and self.control_rate_hz > 0.0):
            raise FirmwareError(f"lockstep control rate must be > 0 Hz, got {self.control_rate_hz}")
        if not (math.isfinite(self.timeout_s) and self.timeout_s > 0.0):
            raise FirmwareError(f"lockstep timeout must be > 0 s, got {self.timeout_s}")

    def is_control_tick(self, t_s: float) -> bool:
        """Whether plant time ``t_s`` is on the control grid (multiples of 1 / control_rate_hz)."""
        x = t_s * self.control_rate_hz
        return abs(x - round(x)) < 1e-6


@dataclass
class SensorState:
    """The latest valid sample of each sensor, in SI units, and when it arrived (board time)."""

    accel_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mag_gauss: tuple[float, float, float] = (0.0, 0.0, 0.0)
    pressure_pa: float = 0.0
    temperature_k: float = 293.15
    imu_t_s: float | None = None
    pressure_t_s: float | None = None
    mag_t_s: float | None = None
    #: sum and count of the accelerations accepted since the last SCALED_IMU (INS_ACC_MEAN)
    accel_sum_m_s2: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    accel_count: int = 0
    #: lockstep: the newest plant time (us) in that sum; a resent sample is not counted twice
    accel_last_usec: int = -1

    #: sum, sample-time sum and count of the pressures accepted since the last SCALED_PRESSURE (BARO_MEAN)
    pressure_sum_pa: float = 0.0
    pressure_t_sum_s: float = 0.0
    pressure_count: int = 0
    #: lockstep: this step's pressure (Pa), summed at the step's time when the IMU sample closing the
    #: step is a new one, dropped when it is a resend (the plant resends the whole step: counted once)
    pressure_pending: float | None = None

    def add_pressure(self, pressure_pa: float, t_s: float) -> None:
        self.pressure_sum_pa += pressure_pa
        self.pressure_t_sum_s += t_s
        self.pressure_count += 1

    def restart_pressure_mean(self) -> None:
        """The next SCALED_PRESSURE's mean starts from here."""
        self.pressure_sum_pa = 0.0
        self.pressure_t_sum_s = 0.0
        self.pressure_count = 0

    def restart_accel_mean(self) -> None:
        """The next SCALED_IMU's acceleration mean starts from here."""
        self.accel_sum_m_s2 = [0.0, 0.0, 0.0]
        self.accel_count = 0


@dataclass(frozen=True)
class BoardStats:
    """What the board received, refused and did (all counters since boot)."""

    codec: CodecStats
    scheduler: SchedulerStats
    can_transfers_in: int
    can_dropped: int
    samples_refused: int
    wrong_source: int
    wrong_target: int
    setpoints_accepted: int
    setpoints_refused: int
    commands_accepted: int
    commands_refused: int
    params_set: int
    params_refused: int
    pwm_clamps: int
    failsafe_disarms: int
    input_errors: int
    setpoints_coasted: int = 0

    @property
    def link_dropped(self) -> int:
        """Frames from the link dropped by the codec or refused by the board's checks."""
        return self.codec.dropped + self.wrong_source + self.wrong_target + self.setpoints_refused


@dataclass
class _Counters:
    can_transfers_in: int = 0
    samples_refused: int = 0
    wrong_source: int = 0
    wrong_target: int = 0
    setpoints_accepted: int = 0
    setpoints_refused: int = 0
    commands_accepted: int = 0
    commands_refused: int = 0
    params_set: int = 0
    params_refused: int = 0
    pwm_clamps: int = 0
    input_errors: int = 0
    last_text_s: dict[str, float] = field(default_factory=dict)


def _finite(values: Any) -> bool:
    try:
        return all(math.isfinite(float(v)) for v in values)
    except (TypeError, ValueError):
        return False


class Board:
    """The simulated onboard controller; call :meth:`tick` with the board clock.

    ``link`` carries MAVLink to the GCS, ``can`` is the board's DroneCAN node on the
    vehicle bus (None: no bus, for link-only tests). ``sysid`` overrides SYSID_THISMAV
    (which otherwise applies at construction, i.e. at boot).
    """

    def __init__(
        self,
        vehicle: VehicleDescription,
        params: ParamTable,
        link: ByteLink,
        can: CanNode | None,
        *,
        signing: SigningConfig | None = None,
        sysid: int | None = None,
        unix_clock: Callable[[], float] | None = None,
        lockstep: LockstepConfig | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.params = params
        self.link = link
        self.can = can
        self._actuators = ActuatorSender(can, vehicle) if can is not None else None
        self.sysid = int(sysid if sysid is not None else params.get_int("SYSID_THISMAV"))
        kwargs: dict[str, Any] = {} if unix_clock is None else {"clock": unix_clock}
        self.codec = MavCodec(self.sysid, COMPONENT_ID, signing, **kwargs)
        self.signed = signing is not None
        self.sensors = SensorState()
        self.safety = SafetyMonitor(SafetyConfig.from_params(params))
        self.limits = OutputLimits.from_params(vehicle, params)
        self._servo_map = self.limits.servo_map(vehicle)
        self.outputs: ActuatorOutputs = neutral_outputs(vehicle, self.limits)
        self.setpoint: Any = None  # the last accepted VectorSetpoint-like message fields
        self._setpoint_force: tuple[float, ...] | None = None
        self._setpoint_angle: tuple[float, ...] | None = None
        self._setpoint_neutral = False
        self._last_seq: int | None = None
        # the last setpoint received (seq, time_usec, force, angle), for carrying it on
        self._last_rx: tuple[int, int, tuple[float, ...], tuple[float, ...]] | None = None
        self._coast_step: tuple[tuple[float, ...], tuple[float, ...]] = ((), ())
        self._coast_period_s = 0.0
        self._coast_due_s: float | None = None
        self._coasted = 0  # periods carried on since the last setpoint received
        self.setpoints_coasted = 0
        self._mixed_key: tuple[Any, ...] | None = None
        self._mixed_outputs: ActuatorOutputs | None = None
        self._param_queue: deque[int] = deque()
        self._n = _Counters()
        self._now_s = 0.0
        self.sched = Scheduler(LOOP_RATE_HZ)
        self.sched.add("can_in", LOOP_RATE_HZ, self._task_can_in)
        self.sched.add("gcs_in", LOOP_RATE_HZ, self._task_gcs_in)
        self.sched.add("mixer", LOOP_RATE_HZ, self._task_mixer)
        self.sched.add("failsafe", FAILSAFE_RATE_HZ, self._task_failsafe)
        self.sched.add("heartbeat", HEARTBEAT_RATE_HZ, self._task_heartbeat)
        self.sched.add("params_out", LOOP_RATE_HZ, self._task_params_out)
        self._stream_builders: dict[str, Callable[[float], list[Message]]] = {
            "SCALED_IMU": self._build_scaled_imu,
            "SCALED_PRESSURE": self._build_scaled_pressure,
            "SYS_STATUS": self._build_sys_status,
            "SERVO_OUTPUT_RAW": self._build_servo_output_raw,
        }
        # Lockstep: SCALED_IMU last within a tick (as the plant sends RawIMU last), so a GCS that
        # runs its control step on SCALED_IMU has this tick's SCALED_PRESSURE already (the same
        # data at every run). Real time: SCALED_IMU first, so it does not queue on the radio
        # behind the pressure (about 7 ms at 57600 baud) on its way to the control step.
        imu_last = lockstep is not None
        streams = sorted(STREAMS, key=lambda sp: (sp.name == "SCALED_IMU") == imu_last)  # stable sort
        for spec in streams:
            self.sched.add(spec.name, params.get(spec.rate_param), self._stream_task(spec.name),
                           STREAM_PHASE_S.get(spec.name, 0.0))  # fmt: skip
        self._holding = False  # lockstep: serving the GCS on the wall clock, the first sample held
        self._ever_armed = False
        self._last_sample_usec: int | None = None  # lockstep: the newest IMU sample answered
        self.samples_resent_ignored = 0
        self.setpoint_mixes = 0  # real time: outputs sent at once on an accepted setpoint
        self._link_hold: bytearray | None = None  # lockstep: link output held within a step
        self._imu_samples = 0  # IMU samples accepted from the bus
        self.imu_answers = 0  # real time: SCALED_IMU sent on the arrival of its sample (wait_io)
        self.lockstep = lockstep
        if lockstep is not None:
            self.sched.set_rate("mixer", 0.0)  # in lockstep the mixer answers each plant sample instead

    # ================================================================ driving

    def tick(self, now_s: float) -> int:
        """Run every task due at ``now_s`` (board time, s); return how many ran."""
        self._now_s = now_s
        self._coast_if_due(now_s)
        return self.sched.tick(now_s)

    def wait_link(self, timeout_s: float, clock: Callable[[], float]) -> bool:
        """Real time, between ticks: wait up to ``timeout_s`` for GCS input and handle it at once.

        An accepted setpoint is mixed and sent on the bus right away (``setpoint_mixes``)
        instead of at the next 100 Hz mixer slot: the setpoint -> PWM wait (5 ms on average)
        leaves the control loop's latency. ``clock`` gives board time. True when input came.
        """
        try:
            data = self.link.recv(max(timeout_s, 0.0))
        except OSError as err:
            logger.warning("link receive failed: %s", err)
            return False
        if not data:
            return False
        now_s = clock()
        self._now_s = now_s
        before = self._n.setpoints_accepted
        for msg in self.codec.decode(data):
            self._safe_handle(msg, now_s)
        if self._n.setpoints_accepted != before and self.lockstep is None:
            self._task_mixer(now_s)
            self.setpoint_mixes += 1
        return True

    def wait_io(self, timeout_s: float, clock: Callable[[], float]) -> bool:
        """Real time, between ticks: wait up to ``timeout_s`` on the GCS link and the bus together.

        Link input is handled as :meth:`wait_link` handles it (a setpoint goes to the bus at
        once). Bus input is taken at once too, and a new IMU sample is put on the link right
        away as SCALED_IMU when that stream's slot falls before the next sample is expected
        (``imu_answers``): the sample no longer waits for the 100 Hz ``can_in`` slot and the
        stream's grid (about 7 ms at 57600 baud, benchmarks/fil.py). Where the link or the
        bus has no descriptor it falls back to :meth:`wait_link`. True when input came.
        """
        link_fd = _link_fileno(self.link)
        bus_fd = self.can.fileno() if self.can is not None else None
        if link_fd is None or bus_fd is None or self.lockstep is not None:
            return self.wait_link(timeout_s, clock)
        assert self.can is not None
        if self.can.buffered():
            ready = [bus_fd]
        else:
            try:
                ready, _, _ = select.select([link_fd, bus_fd], [], [], max(timeout_s, 0.0))
            except (OSError, ValueError) as err:
                logger.warning("select on link and bus failed: %s", err)
                return False
        if not ready:
            return False
        if link_fd in ready:
            self.wait_link(0.0, clock)
        if bus_fd in ready:
            now_s = clock()
            self._now_s = now_s
            imu_before = self._imu_samples
            self._task_can_in(now_s)
            if self._imu_samples != imu_before:
                # the stream's slot is taken now if it would come before the next sample
                if self.sched.run_if_due("SCALED_IMU", now_s, lead_s=1.0 / LOOP_RATE_HZ):
                    self.imu_answers += 1
        return True

    def next_due_s(self) -> float:
        """Board time at which the next task (or a missing setpoint's stand-in) is due."""
        due = self.sched.next_due_s()
        return due if self._coast_due_s is None else min(due, self._coast_due_s)

    def shutdown(self, now_s: float) -> None:
        """Neutral outputs on the bus and a last STATUSTEXT; disarm. For SIGINT/SIGTERM."""
        self._now_s = now_s
        self.safety.request_disarm(now_s)
        self.outputs = neutral_outputs(self.vehicle, self.limits, self.outputs)
        for _ in range(3):  # a lost frame on the bus must not leave a thruster running
            self._send_outputs()
        self._text(mavlink.MAV_SEVERITY_NOTICE, "Board stopping: outputs neutral, disarmed")
        self.codec.persist()

    @property
    def holding(self) -> bool:
        """Lockstep: whether the first sample is held (plant time standing still) until the GCS arms."""
        return self._holding

    @property
    def armed(self) -> bool:
        """Whether the board drives the thrusters."""
        return self.safety.armed

    @property
    def stats(self) -> BoardStats:
        """A snapshot of every counter."""
        n = self._n
        can_dropped = self.can.stats.dropped if self.can is not None else 0
        return BoardStats(
            codec=self.codec.stats,
            scheduler=self.sched.stats,
            can_transfers_in=n.can_transfers_in,
            can_dropped=can_dropped,
            samples_refused=n.samples_refused,
            wrong_source=n.wrong_source,
            wrong_target=n.wrong_target,
            setpoints_accepted=n.setpoints_accepted,
            setpoints_refused=n.setpoints_refused,
            commands_accepted=n.commands_accepted,
            commands_refused=n.commands_refused,
            params_set=n.params_set,
            params_refused=n.params_refused,
            pwm_clamps=n.pwm_clamps,
            failsafe_disarms=self.safety.failsafe_disarms,
            input_errors=n.input_errors,
            setpoints_coasted=self.setpoints_coasted,
        )

    # ================================================================ lockstep

    def lockstep_step(
        self,
        wall_clock: Callable[[], float] = time.monotonic,
        should_stop: Callable[[], bool] = lambda: False,
    ) -> float | None:
        """One lockstep step (DESIGN section 7); return its plant time, None if stopped.

        Waits for the plant's RawIMU of step k (the transfer that closes the step), runs
        the tasks due at that plant time (telemetry included), and on a control tick
        while armed waits for the GCS setpoint answering it (``time_usec`` >= the sample
        time, flag LOCKSTEP). Then it mixes and answers step k with one ArrayCommand with
        the sample's transfer id. A peer silent for ``timeout_s`` of wall time raises
        :class:`LockstepTimeoutError` naming it.
        """
        cfg = self.lockstep
        if cfg is None or self.can is None or self._actuators is None:
            raise FirmwareError("lockstep_step needs a board with lockstep=LockstepConfig(...) and a bus")
        sample = self._wait_for_sample(cfg, wall_clock, should_stop)
        if sample is None:
            return None
        assert isinstance(sample.message, RawImu)
        now_s = sample.message.timestamp_usec / 1e6
        self._last_sample_usec = sample.message.timestamp_usec
        if cfg.hold_until_armed and not self._ever_armed:
            if not self._hold_until_armed(cfg, now_s, wall_clock, should_stop):
                return None
        # The tick's link output goes in one write; on a step without a control wait, after the
        # plant's answer (the plant waits for that, the GCS only reads the stamps).
        self._link_hold = bytearray()
        try:
            self.tick(now_s)  # can_in drains what came with the sample, gcs_in, failsafe, streams
            if self.safety.armed and cfg.is_control_tick(now_s):
                self._flush_link()
                if not self._wait_for_setpoint(cfg, sample.message.timestamp_usec, wall_clock, should_stop):
                    return None
            self._task_mixer_compute()
            try:
                self._actuators.send(self.outputs, transfer_id=sample.transfer_id)
            except (OSError, can.CanError) as err:
                logger.warning("CAN send failed: %s", err)
        finally:
            self._flush_link()
        return now_s

    def _flush_link(self) -> None:
        """Write the held link output (one write) and stop holding."""
        held, self._link_hold = self._link_hold, None
        if held:
            try:
                self.link.send(bytes(held))
            except OSError as err:  # a vanished peer must not stop the board
                logger.warning("link send failed: %s", err)

    def _wait_for_sample(
        self, cfg: LockstepConfig, wall_clock: Callable[[], float], should_stop: Callable[[], bool]
    ) -> Received | None:
        assert self.can is not None
        start = wall_clock()
        imu_node = self.vehicle.can_node_ids["imu"]
        while True:
            if should_stop():
                return None
            waited = wall_clock() - start
            if waited > cfg.timeout_s:
                raise LockstepTimeoutError("plant", waited, "IMU sample (RawIMU) on the vehicle bus")
            try:
                got = self.can.recv_transfer(min(cfg.poll_s, max(0.0, cfg.timeout_s - waited)))
            except (OSError, can.CanError) as err:
                logger.warning("CAN receive failed: %s", err)
                continue
            if got is None:
                continue
            self._n.can_transfers_in += 1
            accepted = self._safe_accept(got, self._now_s)
            if not accepted:
                self._n.samples_refused += 1
            elif isinstance(got.message, RawImu) and got.source_node_id == imu_node:
                last = self._last_sample_usec
                if last is not None and got.message.timestamp_usec <= last:
                    # the plant's resend of a sample already answered (it resends while it
                    # waits): answering it twice would answer a step the plant has left
                    self.samples_resent_ignored += 1
                    continue
                # The board's clock is the plant's. Samples between two steps were stamped with
                # the previous step's time (never newer than they are); the IMU gets its own.
                self.sensors.imu_t_s = got.message.timestamp_usec / 1e6
                self.safety.note_imu(self.sensors.imu_t_s)
                return got

    def _hold_until_armed(
        self,
        cfg: LockstepConfig,
        hold_t_s: float,
        wall_clock: Callable[[], float],
        should_stop: Callable[[], bool],
    ) -> bool:
        """Hold the first sample (plant time stands still) until the GCS arms; False if stopped.

        Serves the GCS on a wall clock started at the held sample's plant time: link input,
        heartbeat (1 Hz), parameter replies and the held sample's SCALED_PRESSURE +
        SCALED_IMU (``hold_stream_hz``, stamped with the held plant time, so a GCS that
        ignores repeated stamps sees each once). The plant resends the held sample while it
        waits; each arrival counts as a fresh sensor for the arming check. Once armed, the
        safety monitor's times move onto plant time (the held sample's) and the board goes on
        in lockstep. No GCS ever arming is not an error here: the plant's start timeout
        (``oat-hil plant --lockstep-start-timeout``) and the launcher watch for that.
        """
        assert self.can is not None
        self._holding = True
        w0 = wall_clock()

        def svc() -> float:
            return hold_t_s + (wall_clock() - w0)

        self._now_s = hold_t_s
        # the held sample arrived now (its pressure and field came with it, just before)
        for t_name in ("imu_t_s", "pressure_t_s", "mag_t_s"):
            if getattr(self.sensors, t_name) is not None:
                setattr(self.sensors, t_name, hold_t_s)
        if self.sensors.pressure_t_s is not None:
            self.safety.note_pressure(hold_t_s)
        self.safety.note_imu(hold_t_s)
        next_beat = next_stream = hold_t_s
        stream_period = 1.0 / cfg.hold_stream_hz if cfg.hold_stream_hz > 0.0 else math.inf
        logger.info("lockstep: holding the first sample (t = %.3f s) until the GCS arms", hold_t_s)
        try:
            while not self.safety.armed:
                if should_stop():
                    return False
                now = svc()
                self._now_s = now
                # the bus: the plant's resends of the held step (pressure, field, IMU)
                for _ in range(MAX_CAN_TRANSFERS_PER_TICK):
                    if not self._bus_readable():
                        break
                    try:
                        got = self.can.recv_transfer(0.0)
                    except (OSError, can.CanError) as err:
                        logger.warning("CAN receive failed: %s", err)
                        break
                    if got is None:
                        break
                    self._n.can_transfers_in += 1
                    held = round(hold_t_s * 1e6)
                    if isinstance(got.message, RawImu) and got.message.timestamp_usec != held:
                        self._n.samples_refused += 1  # not the held step: the plant cannot be elsewhere
                        continue
                    if not self._safe_accept(got, now):
                        self._n.samples_refused += 1
                    elif isinstance(got.message, RawImu):
                        self.samples_resent_ignored += 1
                if now >= next_beat:
                    active = bool(self.safety.conditions(now) - {Failsafe.SETPOINT_STALE})
                    self._send(heartbeat(False, active, False))
                    next_beat = now + 1.0 / HEARTBEAT_RATE_HZ
                if now >= next_stream:
                    sample = self._build_newest_scaled_pressure(hold_t_s) + self._build_scaled_imu(hold_t_s)
                    self._send(sample)
                    next_stream = now + stream_period
                self._task_params_out(now)
                try:
                    data = self.link.recv(min(cfg.poll_s, 0.01))
                except OSError as err:
                    logger.warning("link receive failed: %s", err)
                    data = b""
                for msg in self.codec.decode(data) if data else ():
                    self._safe_handle(msg, svc())
        finally:
            self._holding = False
        # Armed: from here on the board runs on plant time, from the held sample.
        sf = self.safety
        sf.armed_at_s = hold_t_s
        sf.last_gcs_heartbeat_s = hold_t_s
        sf.last_imu_s = hold_t_s
        if sf.last_pressure_s is not None:
            sf.last_pressure_s = hold_t_s
        sf.last_setpoint_s = None
        for t_name in ("imu_t_s", "pressure_t_s", "mag_t_s"):
            if getattr(self.sensors, t_name) is not None:
                setattr(self.sensors, t_name, hold_t_s)
        self._n.last_text_s.clear()  # STATUSTEXT rate limits were on the wall clock
        self._now_s = hold_t_s
        logger.info("lockstep: armed after %.2f s of wall clock; plant time runs", wall_clock() - w0)
        return True

    def _wait_for_setpoint(
        self,
        cfg: LockstepConfig,
        time_usec: int,
        wall_clock: Callable[[], float],
        should_stop: Callable[[], bool],
    ) -> bool:
        start = wall_clock()
        while True:
            sp = self.setpoint
            if (
                sp is not None
                and int(sp.flags) & mavlink.OAT_SETPOINT_FLAGS_LOCKSTEP
                and int(sp.time_usec) >= time_usec
            ):
                return True
            if not self.safety.armed:
                return True  # disarmed while waiting (a disarm command): neutral needs no setpoint
            if should_stop():
                return False
            waited = wall_clock() - start
            if waited > cfg.timeout_s:
                raise LockstepTimeoutError("GCS", waited, f"setpoint answering t = {time_usec} us")
            try:
                data = self.link.recv(min(cfg.poll_s, max(0.0, cfg.timeout_s - waited)))
            except OSError as err:
                logger.warning("link receive failed: %s", err)
                continue
            for msg in self.codec.decode(data) if data else ():
                self._safe_handle(msg, self._now_s)

    # ================================================================ output helpers

    def _send(self, msgs: Message | Sequence[Message]) -> None:
        items = msgs if isinstance(msgs, Sequence) else [msgs]
        if not items:
            return  # (a stream with nothing new this period: BARO_MEAN without a sample)
        data = b"".join(self.codec.encode(m) for m in items)
        if self._link_hold is not None:
            self._link_hold += data
            return
        try:
            self.link.send(data)
        except OSError as err:  # a vanished peer must not stop the board
            logger.warning("link send failed: %s", err)

    def _text(self, severity: int, text: str, kind: str | None = None) -> None:
        """STATUSTEXT now; with ``kind``, at most one per STATUSTEXT_MIN_INTERVAL_S of that kind."""
        if kind is not None:
            last = self._n.last_text_s.get(kind)
            if last is not None and self._now_s - last < STATUSTEXT_MIN_INTERVAL_S:
                return
            self._n.last_text_s[kind] = self._now_s
        logger.info("STATUSTEXT %d: %s", severity, text)
        self._send(statustext(severity, text))

    def _send_outputs(self) -> None:
        if self._actuators is None:
            return
        try:
            self._actuators.send(self.outputs)
        except (OSError, can.CanError) as err:
            logger.warning("CAN send failed: %s", err)

    # ================================================================ tasks

    def _task_can_in(self, now_s: float) -> None:
        if self.can is None:
            return
        for _ in range(MAX_CAN_TRANSFERS_PER_TICK):
            if not self._bus_readable():
                return
            try:
                got = self.can.recv_transfer(0.0)
            except (OSError, can.CanError) as err:
                logger.warning("CAN receive failed: %s", err)
                return
            if got is None:
                return
            self._n.can_transfers_in += 1
            if not self._safe_accept(got, now_s):
                self._n.samples_refused += 1

    def _bus_readable(self) -> bool:
        """Whether a bus read would find data; True when the bus cannot tell (virtual).

        Why: python-can's stock serial bus ignores ``recv(0)`` and blocks for its pyserial
        timeout on an idle line; a bus of another kind may too.
        """
        if self.can is None:
            return False
        try:
            ready = self.can.wait_readable(0.0)
        except (OSError, ValueError):
            return True
        return True if ready is None else ready

    # Input handling must never stop the board: a message that trips a bug in a handler is
    # counted (``input_errors``) and logged with its traceback, and the board keeps running.
    _INPUT_BUGS = (ValueError, TypeError, AttributeError, KeyError, IndexError, OverflowError)

    def _safe_accept(self, got: Received, now_s: float) -> bool:
        try:
            return self._accept_sample(got, now_s)
        except self._INPUT_BUGS:
            self._n.input_errors += 1
            logger.exception("bus sample %r could not be handled", got)
            return False

    def _safe_handle(self, msg: Any, now_s: float) -> None:
        try:
            self._handle(msg, now_s)
        except self._INPUT_BUGS:
            self._n.input_errors += 1
            logger.exception("link message %s could not be handled", msg.get_type())

    def _accept_sample(self, got: Received, now_s: float) -> bool:
        """Take a sample from the bus if it comes from its sensor's node and is plausible."""
        msg = got.message
        node = got.source_node_id
        ids = self.vehicle.can_node_ids
        s = self.sensors
        if isinstance(msg, RawImu):
            if node != ids["imu"] or not (_finite(msg.accel_m_s2) and _finite(msg.gyro_rad_s)):
                return False
            if max(map(abs, msg.accel_m_s2)) > ACCEL_MAX_M_S2:
                return False
            if max(map(abs, msg.gyro_rad_s)) > GYRO_MAX_RAD_S:
                return False
            s.accel_m_s2 = msg.accel_m_s2
            s.gyro_rad_s = msg.gyro_rad_s
            # Lockstep: the plant resends the step it waits on after a wall-clock timeout; its
            # copies must not weigh in the mean (the run would depend on the wall clock). Real
            # time: every arrival is a new sample (the plant stamps plant time, never resends).
            if self.lockstep is None or msg.timestamp_usec > s.accel_last_usec:
                s.accel_last_usec = msg.timestamp_usec
                if s.pressure_pending is not None:  # lockstep: the step's pressure, once, at the step's
                    # plant time (the board's clock still reads the step before while it takes the step in)
                    s.add_pressure(s.pressure_pending, msg.timestamp_usec * 1e-6)
                acc = s.accel_sum_m_s2
                a = msg.accel_m_s2
                acc[0] += a[0]
                acc[1] += a[1]
                acc[2] += a[2]
                s.accel_count += 1
            s.pressure_pending = None
            s.imu_t_s = now_s
            self._imu_samples += 1
            self.safety.note_imu(now_s)
            return True
        if isinstance(msg, StaticPressure):
            p = msg.pressure_pa
            if node != ids["baro"] or not (math.isfinite(p) and 0.0 <= p <= PRESSURE_MAX_PA):
                return False
            s.pressure_pa = p
            s.pressure_t_s = now_s
            if self.lockstep is None:
                s.add_pressure(p, now_s)
            else:
                s.pressure_pending = p
            self.safety.note_pressure(now_s)
            return True
        if isinstance(msg, StaticTemperature):
            t = msg.temperature_k
            lo, hi = TEMPERATURE_RANGE_K
            if node != ids["baro"] or not (math.isfinite(t) and lo <= t <= hi):
                return False
            s.temperature_k = t
            return True
        if isinstance(msg, MagneticField):
            f = msg.field_ga
            if node != ids["mag"] or not (_finite(f) and max(map(abs, f)) <= MAG_MAX_GAUSS):
                return False
            s.mag_gauss = f
            s.mag_t_s = now_s
            return True
        if isinstance(msg, ActuatorCommand):
            return False  # only this board commands the actuators: another commander is refused
        return True  # ESC status, node status: other bus traffic, not refused

    def _task_gcs_in(self, now_s: float) -> None:
        for _ in range(MAX_LINK_CHUNKS_PER_TICK):
            try:
                data = self.link.recv(0.0)
            except OSError as err:
                logger.warning("link receive failed: %s", err)
                return
            if not data:
                return
            for msg in self.codec.decode(data):
                self._safe_handle(msg, now_s)

    def _task_mixer(self, now_s: float) -> None:
        self._task_mixer_compute()
        self._send_outputs()

    def _task_mixer_compute(self) -> None:
        if self.safety.armed and self._setpoint_force is not None and not self._setpoint_neutral:
            assert self._setpoint_angle is not None
            # mix is pure: re-run it only when the setpoint or the limits changed (20 Hz, not 100 Hz)
            key = (self._setpoint_force, self._setpoint_angle, self.limits)
            if key != self._mixed_key or self.outputs != self._mixed_outputs:
                res = mix(
                    self.vehicle,
                    self.limits,
                    self._setpoint_force,
                    self._setpoint_angle,
                    self.outputs,
                    self._servo_map,
                )
                self._n.pwm_clamps += res.clamped
                self.outputs = self._mixed_outputs = res.outputs
                self._mixed_key = key
        else:
            self.outputs = neutral_outputs(self.vehicle, self.limits, self.outputs)

    def _task_failsafe(self, now_s: float) -> None:
        for ev in self.safety.check(now_s):
            sev = mavlink.MAV_SEVERITY_CRITICAL if ev.raised else mavlink.MAV_SEVERITY_INFO
            self._text(sev, ev.text)
            if ev.disarmed:
                self._go_neutral()
            if ev.failsafe is Failsafe.GCS_LOST and ev.raised:
                self._last_seq = None  # a GCS that comes back may restart its sequence

    def _task_heartbeat(self, now_s: float) -> None:
        active = bool(self.safety.active - {Failsafe.SETPOINT_STALE})
        self._send(heartbeat(self.safety.armed, active, self.safety.armed))
        if self.can is not None:
            health = NodeStatus.HEALTH_WARNING if active else NodeStatus.HEALTH_OK
            try:
                self.can.send(NodeStatus(int(now_s), health, NodeStatus.MODE_OPERATIONAL))
            except (OSError, can.CanError) as err:
                logger.warning("CAN send failed: %s", err)

    def _task_params_out(self, now_s: float) -> None:
        for _ in range(PARAMS_PER_TICK):
            if not self._param_queue:
                return
            self._send_param(self._param_queue.popleft())

    def _stream_task(self, name: str) -> Callable[[float], None]:
        def run(now_s: float) -> None:
            self._send(self._stream_builders[name](now_s))

        return run

    def _go_neutral(self) -> None:
        self.outputs = neutral_outputs(self.vehicle, self.limits, self.outputs)
        self._send_outputs()

    # ================================================================ telemetry

    def _build_scaled_imu(self, now_s: float) -> list[Message]:
        s = self.sensors
        accel = s.accel_m_s2
        n = s.accel_count
        if n > 1 and "INS_ACC_MEAN" in self.params and self.params.get_int("INS_ACC_MEAN"):
            acc = s.accel_sum_m_s2
            accel = (acc[0] / n, acc[1] / n, acc[2] / n)
        s.restart_accel_mean()  # (none in between, e.g. while holding: the newest next time)
        return [scaled_imu(int(now_s * 1000.0), accel, s.gyro_rad_s, s.mag_gauss)]

    def _build_scaled_pressure(self, now_s: float) -> list[Message]:
        """SCALED_PRESSURE: with BARO_MEAN the mean of the period's samples at their mean time, and
        nothing when the period had none (a stalled sensor's last sample, sent again as new, would
        count as a fresh mean of several at the GCS); without, the newest sample stamped now."""
        s = self.sensors
        n = s.pressure_count
        if "BARO_MEAN" in self.params and self.params.get_int("BARO_MEAN"):
            if n == 0:
                return []
            # the mean, at the mean of its samples' times (for a steady climb, the depth then);
            # rounded, not truncated, and never stamped after the send's own stamp
            pressure_pa, t_s = s.pressure_sum_pa / n, s.pressure_t_sum_s / n
            s.restart_pressure_mean()
            stamp_ms = min(round(t_s * 1000.0), int(now_s * 1000.0))
            return [scaled_pressure(stamp_ms, pressure_pa, s.temperature_k)]
        return self._build_newest_scaled_pressure(now_s)

    def _build_newest_scaled_pressure(self, t_s: float) -> list[Message]:
        """The newest pressure sample stamped ``t_s`` (and no mean over it): without BARO_MEAN, and in
        lockstep while the first sample is held (that sample, at its time, every time)."""
        s = self.sensors
        s.restart_pressure_mean()
        return [scaled_pressure(int(t_s * 1000.0), s.pressure_pa, s.temperature_k)]

    def _build_sys_status(self, now_s: float) -> list[Message]:
        # the counters it needs, not the whole ``stats`` snapshot (per-task tuples and all)
        n = self._n
        codec = self.codec.stats
        can_dropped = self.can.stats.dropped if self.can is not None else 0
        timeout = self.safety.config.sensor_timeout_s

        def fresh(t: float | None) -> bool:
            return t is not None and now_s - t <= timeout

        healthy = {
            "gyro": fresh(self.sensors.imu_t_s),
            "accel": fresh(self.sensors.imu_t_s),
            "mag": fresh(self.sensors.mag_t_s),
            "pressure": fresh(self.sensors.pressure_t_s),
            "motors": self.can is not None,
        }
        dropped = codec.dropped + n.wrong_source + n.wrong_target + n.setpoints_refused  # link_dropped
        total = dropped + codec.packets_in
        drop_rate = dropped / total if total else 0.0
        return [
            sys_status(
                healthy,
                self.sched.load,
                drop_rate,
                dropped,
                [can_dropped + n.samples_refused, self.sched.overruns, n.setpoints_refused, n.pwm_clamps],
            )
        ]

    def _build_servo_output_raw(self, now_s: float) -> list[Message]:
        return [servo_output_raw(int(now_s * 1e6), self.outputs.by_channel(self.vehicle))]

    # ================================================================ link input

    def _from_gcs(self, msg: Any) -> bool:
        if not self.params.get_int("SYSID_ENFORCE"):
            return True
        return int(msg.get_srcSystem()) == self.params.get_int("SYSID_MYGCS")

    def _for_me(self, msg: Any, broadcast_ok: bool) -> bool:
        ts = int(getattr(msg, "target_system", self.sysid))
        tc = int(getattr(msg, "target_component", 0))
        sys_ok = ts == self.sysid or (broadcast_ok and ts == 0)
        return sys_ok and tc in (0, COMPONENT_ID)

    def _handle(self, msg: Any, now_s: float) -> None:
        mtype = msg.get_type()
        if mtype == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS and self._from_gcs(msg):
                self.safety.note_gcs_heartbeat(now_s)
            return
        handler = self._handlers.get(mtype)
        if handler is None:
            return  # a message we have no use for; not an error
        if not self._from_gcs(msg):
            self._n.wrong_source += 1
            return
        broadcast_ok = mtype in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "TIMESYNC")
        if mtype != "TIMESYNC" and not self._for_me(msg, broadcast_ok):
            self._n.wrong_target += 1
            return
        handler(self, msg, now_s)

    # ---------------------------------------------------------------- setpoints

    def _on_setpoint(self, msg: Any, now_s: float) -> None:
        force = list(msg.force_n)
        angle = list(msg.angle_rad)
        n = len(self.vehicle.thrusters)
        reason = None
        if len(force) != n or len(angle) != n or not (_finite(force) and _finite(angle)):
            reason = "non-finite value"
        elif max(abs(f) for f in force) > self.vehicle.force_max_n * SETPOINT_TOLERANCE:
            reason = f"force beyond {self.vehicle.force_max_n:g} N"
        elif max(abs(a) for a in angle) > self.vehicle.angle_max_rad * SETPOINT_TOLERANCE:
            reason = f"angle beyond {self.vehicle.angle_max_rad:.3f} rad"
        else:
            seq = int(msg.seq)
            if self._last_seq is not None and not 1 <= (seq - self._last_seq) & 0xFFFFFFFF <= 0x7FFFFFFF:
                reason = "old or repeated seq"  # modular: newer means ahead by less than half the space
        if reason is not None:
            self._n.setpoints_refused += 1
            self._text(mavlink.MAV_SEVERITY_WARNING, f"Setpoint refused: {reason}", kind="setpoint")
            return
        self._last_seq = int(msg.seq)
        self._setpoint_force = tuple(float(f) for f in force)
        self._setpoint_angle = tuple(float(a) for a in angle)
        self._setpoint_neutral = bool(int(msg.flags) & mavlink.OAT_SETPOINT_FLAGS_NEUTRAL)
        self._plan_coast(int(msg.seq), int(msg.time_usec), now_s)
        self.setpoint = msg
        self._n.setpoints_accepted += 1
        self.safety.note_setpoint(now_s)
        if self.lockstep is not None and self._from_gcs(msg):
            # lockstep: the GCS's heartbeats run on its wall clock, the board on plant time; a
            # setpoint answering a plant step is the better proof that the GCS is alive
            self.safety.note_gcs_heartbeat(now_s)

    def _plan_coast(self, seq: int, time_usec: int, now_s: float) -> None:
        """After a received setpoint: when to stand in for the next one, and with what slope.

        Real time only (lockstep answers every plant sample, and nothing on the wall clock may
        steer it). The slope is the change from the last setpoint received per period, the
        period the difference of their ``time_usec`` (the board times of the samples they
        answer) per sequence step; none after a neutral setpoint, a restart or a long gap.
        """
        force, angle = self._setpoint_force, self._setpoint_angle
        assert force is not None and angle is not None
        # a neutral setpoint's values are no start for a slope: the next one starts afresh
        last = self._last_rx
        self._last_rx = None if self._setpoint_neutral else (seq, time_usec, force, angle)
        self._coasted = 0
        self._coast_due_s = None
        if self.lockstep is not None or self._setpoint_neutral or last is None:
            return
        if self.params.get_int("SP_COAST_MAX") <= 0:
            return
        dseq = (seq - last[0]) & 0xFFFFFFFF
        period_s = (time_usec - last[1]) * 1e-6 / dseq if 1 <= dseq <= 4 else 0.0
        if not 0.0 < period_s <= COAST_PERIOD_MAX_S:
            return
        self._coast_step = (
            tuple((f - f0) / dseq for f, f0 in zip(force, last[2], strict=True)),
            tuple((a - a0) / dseq for a, a0 in zip(angle, last[3], strict=True)),
        )
        self._coast_period_s = period_s
        self._coast_due_s = now_s + COAST_AFTER_PERIODS * period_s

    def _coast_if_due(self, now_s: float) -> None:
        """A setpoint missing at its time: carry the last ones on by a period, and mix at once.

        The GCS's allocator plans each step from the angles it commanded last; a setpoint lost on
        the radio leaves the servos a period behind that belief (docs/firmware.md, "A missing
        setpoint"). Bounded by the vehicle's force and tilt limits; the setpoint timeout
        (FS_SETPT_TIMEOUT) is not touched: only a received setpoint resets it.
        """
        due = self._coast_due_s
        if due is None or now_s < due:
            return
        self._task_gcs_in(now_s)  # a setpoint already in the link's buffer comes first
        if self._coast_due_s != due:
            return  # it came (and planned afresh)
        force, angle = self._setpoint_force, self._setpoint_angle
        if not self.safety.armed or force is None or angle is None or self._setpoint_neutral:
            self._coast_due_s = None
            return
        f_max, a_max = self.vehicle.force_max_n, self.vehicle.angle_max_rad
        df, da = self._coast_step
        self._setpoint_force = tuple(min(max(f + d, -f_max), f_max) for f, d in zip(force, df, strict=True))
        self._setpoint_angle = tuple(min(max(a + d, -a_max), a_max) for a, d in zip(angle, da, strict=True))
        self._coasted += 1
        self.setpoints_coasted += 1
        more = self._coasted < self.params.get_int("SP_COAST_MAX")
        self._coast_due_s = due + self._coast_period_s if more else None
        self._task_mixer(now_s)

    # ---------------------------------------------------------------- commands

    def _ack(self, msg: Any, result: int) -> None:
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self._n.commands_accepted += 1
        else:
            self._n.commands_refused += 1
        self._send(command_ack(int(msg.command), result, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_command_long(self, msg: Any, now_s: float) -> None:
        cmd = int(msg.command)
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            self._cmd_arm_disarm(msg, now_s)
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._cmd_message_interval(msg, now_s)
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            self._cmd_request_message(msg, now_s)
        else:
            self._ack(msg, mavlink.MAV_RESULT_UNSUPPORTED)

    def _cmd_arm_disarm(self, msg: Any, now_s: float) -> None:
        p1 = float(msg.param1)
        if p1 == 1.0:
            res = self.safety.request_arm(now_s)
            if res.accepted:
                self._ever_armed = True
                self._last_seq = None  # a new session: the GCS may restart its setpoint sequence
                self._setpoint_force = self._setpoint_angle = None
                self._last_rx = None
                self._coast_due_s = None
                self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)
                self._text(mavlink.MAV_SEVERITY_INFO, "Armed")
            else:
                self._ack(msg, mavlink.MAV_RESULT_FAILED)
                self._text(mavlink.MAV_SEVERITY_WARNING, f"Arm refused: {res.reason}")
        elif p1 == 0.0:
            was_armed = self.safety.armed
            self.safety.request_disarm(now_s)
            self._go_neutral()
            self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)
            if was_armed:
                self._text(mavlink.MAV_SEVERITY_INFO, "Disarmed")
        else:
            self._ack(msg, mavlink.MAV_RESULT_DENIED)
            self._text(mavlink.MAV_SEVERITY_WARNING, "ARM_DISARM: param1 must be 0 or 1", kind="arm-param")

    def _stream_name(self, msg_id: float) -> str | None:
        for spec in STREAMS:
            if float(spec.msg_id) == msg_id:
                return spec.name
        return None

    def _cmd_message_interval(self, msg: Any, now_s: float) -> None:
        name = self._stream_name(float(msg.param1))
        interval_us = float(msg.param2)
        if name is None:
            self._ack(msg, mavlink.MAV_RESULT_UNSUPPORTED)
            return
        if not math.isfinite(interval_us):
            self._ack(msg, mavlink.MAV_RESULT_DENIED)
            return
        if interval_us == -1.0:
            rate = 0.0
        elif interval_us == 0.0:
            spec = next(s for s in STREAMS if s.name == name)
            rate = self.params.get(spec.rate_param)
        elif interval_us > 0.0:
            rate = 1e6 / interval_us
        else:
            self._ack(msg, mavlink.MAV_RESULT_DENIED)
            return
        if rate > MAX_STREAM_RATE_HZ:
            self._ack(msg, mavlink.MAV_RESULT_DENIED)
            self._text(mavlink.MAV_SEVERITY_WARNING, f"{name}: {rate:g} Hz > {MAX_STREAM_RATE_HZ:g} Hz")
            return
        self.sched.set_rate(name, rate, None if self._holding else now_s)  # holding: anchor on plant time
        self._stream_rate_changed(name)
        self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)

    def _cmd_request_message(self, msg: Any, now_s: float) -> None:
        name = self._stream_name(float(msg.param1))
        if name is None:
            self._ack(msg, mavlink.MAV_RESULT_UNSUPPORTED)
            return
        self._ack(msg, mavlink.MAV_RESULT_ACCEPTED)
        self._send(self._stream_builders[name](now_s))

    def _on_timesync(self, msg: Any, now_s: float) -> None:
        if int(msg.tc1) == 0:
            self._send(mavlink.MAVLink_timesync_message(int(now_s * 1e9), int(msg.ts1)))

    # ---------------------------------------------------------------- parameters

    def _send_param(self, index: int) -> None:
        name = self.params.name_at(index)
        spec = self.params.spec(name)
        self._send(param_value(name, self.params.get(name), spec.kind == "int", self.params.count, index))

    def _on_param_request_list(self, msg: Any, now_s: float) -> None:
        self._param_queue = deque(range(self.params.count))

    def _on_param_request_read(self, msg: Any, now_s: float) -> None:
        index = int(msg.param_index)
        try:
            if index < 0:
                index = self.params.index(_param_id(msg.param_id))
            self.params.name_at(index)  # raises for an index out of range
            self._send_param(index)
        except ParamError as err:
            self._text(mavlink.MAV_SEVERITY_WARNING, f"PARAM_REQUEST_READ: {err}", kind="param-read")

    def _on_param_set(self, msg: Any, now_s: float) -> None:
        name = _param_id(msg.param_id)
        if name not in self.params:
            self._n.params_refused += 1
            self._text(mavlink.MAV_SEVERITY_WARNING, f"PARAM_SET: unknown {name!r}", kind="param-unknown")
            return
        value = float(msg.param_value)
        try:
            self.params.set(name, value)
        except ParamError as err:
            self._n.params_refused += 1
            self._send_param(self.params.index(name))  # the old value, so the GCS sees the refusal
            self._text(mavlink.MAV_SEVERITY_WARNING, f"PARAM_SET refused: {err.name} {err.reason}")
            return
        except OSError as err:  # the value is set, but could not be persisted
            logger.error("could not save parameters: %s", err)
            self._text(mavlink.MAV_SEVERITY_ERROR, "PARAM_SET: could not save to file", kind="param-save")
        self._n.params_set += 1
        self._apply_params(name, now_s)
        self._send_param(self.params.index(name))

    def _stream_rate_changed(self, name: str) -> None:
        """A new SCALED_IMU or SCALED_PRESSURE rate: its next mean starts now (not over a stream off)."""
        if name == "SCALED_IMU":
            self.sensors.restart_accel_mean()
        elif name == "SCALED_PRESSURE":
            self.sensors.restart_pressure_mean()

    def _apply_params(self, changed: str, now_s: float) -> None:
        self.safety.config = SafetyConfig.from_params(self.params)
        self.limits = OutputLimits.from_params(self.vehicle, self.params)
        self._servo_map = self.limits.servo_map(self.vehicle)
        for spec in STREAMS:
            if spec.rate_param == changed:
                self.sched.set_rate(spec.name, self.params.get(changed), None if self._holding else now_s)
                self._stream_rate_changed(spec.name)
        if changed == "SYSID_THISMAV":
            self._text(mavlink.MAV_SEVERITY_NOTICE, "SYSID_THISMAV applies at the next start")

    _handlers: ClassVar[dict[str, Callable[[Board, Any, float], None]]] = {
        "OAT_VECTOR_SETPOINT": _on_setpoint,
        "COMMAND_LONG": _on_command_long,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "TIMESYNC": _on_timesync,
    }


def _link_fileno(link: ByteLink) -> int | None:
    """The link's descriptor for ``select``, None when it has none (or no ``fileno`` at all)."""
    fileno = getattr(link, "fileno", None)
    if fileno is None:
        return None
    try:
        fd = fileno()
    except (NotImplementedError, OSError, ValueError):
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None


def _param_id(raw: Any) -> str:
    if isinstance(raw, bytes | bytearray):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]
