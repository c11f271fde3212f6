"""The ground station's control loop over the wireless link (``oat-gcs``).

Sequence of a run (:func:`run_gcs`):

1. open the board link (:func:`protocol.links.open_link`) and, if given, the pool
   camera's link; every packet both ways goes to the run's ``.tlog``;
2. wait for the board's HEARTBEAT (a clear timeout message names the link);
3. read the parameters the GCS relies on (water density for depth, the GCS system
   id, the failsafe and stream settings), set those that must change, and check
   the board's echo;
4. wait until the estimator is ready (attitude, surface pressure, a camera fix
   when a camera is configured), then arm (COMMAND_LONG, ACK checked);
5. run the mission at a fixed rate (default: the mission's, 20 Hz): estimate ->
   controller -> allocation -> OAT_VECTOR_SETPOINT stamped with the board time of
   the state it answers; overruns counted; everything logged;
6. at the end, on a stop request (Ctrl-C) or on link loss: neutral setpoint and
   disarm where the link still works; the logs and ``summary.json`` are always written.

Timestamps of the board (``time_boot_ms``) and of the camera (``time_usec``) are
mapped onto the GCS monotonic clock by :class:`ClockMapper`, so the estimator sees
one time base.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from groundstation.config import TUNINGS
from groundstation.control_types import ControlOutput, ReferenceWindow, VehicleState
from groundstation.errors import BoardDisarmedError, GcsError, LinkLostError
from groundstation.estimation import EstimatorConfig, StateEstimator, compile_kernels
from groundstation.metrics import wrap_angle
from groundstation.status import StatusLine, format_status
from groundstation.telemetry import RunCapture, TelemetryError, TlogWriter
from protocol.budget import BITS_PER_BYTE, frame_bytes
from protocol.links import Link, LinkError, SerialLink, open_link
from protocol.mavlink_codec import STATUSTEXT_LEN, MavCodec, MavEndpoint, Message, VectorSetpoint, mavlink
from protocol.signing import SigningConfig, load_key, state_path_for
from protocol.vehicle import VehicleDescription, load_vehicle

__all__ = [
    "EXIT_ERROR",
    "EXIT_INTERRUPTED",
    "EXIT_LINK_LOST",
    "EXIT_OK",
    "GCS_BEATS_PER_TIMEOUT",
    "BoardDisarmedError",
    "ClockMapper",
    "GcsError",
    "GcsLink",
    "GcsOptions",
    "GcsResult",
    "LinkLostError",
    "run_gcs",
]

_log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

EXIT_OK = 0
EXIT_ERROR = 2
EXIT_LINK_LOST = 3
EXIT_INTERRUPTED = 130  # 128 + SIGINT, the shell's convention

#: Our HEARTBEATs per board FS_GCS_TIMEOUT (at most 1 s apart, at least 0.1 s). At exactly one per
#: timeout, jitter alone tripped the board's failsafe; at four (until 2026-12-25) three lost in a row
#: did in about half the cases (the gap is then the timeout plus the send jitter): 2 of 7 12 s helix
#: runs at 30 % uplink frame loss, and about one 10-minute mission in eight at the issue-6 radio's 5 %
#: (a replay of the beats' send times with independent losses and the board's 10 Hz check). At eight,
#: seven in a row (7.8e-10 at 5 %; the same seven runs at 30 % all completed); 4 more 34-byte signed
#: frames a second, 2.4 % of 57600 baud.
GCS_BEATS_PER_TIMEOUT = 8.0

GCS_COMPONENT_ID = mavlink.MAV_COMP_ID_MISSIONPLANNER
BOARD_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1

_SENSOR_TYPES = frozenset(
    {"SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "HIGHRES_IMU", "SCALED_PRESSURE", "SCALED_PRESSURE2"}
)
_FIX_TYPES = frozenset({"ATT_POS_MOCAP", "VISION_POSITION_ESTIMATE"})
_IMU_TYPES = frozenset({"SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "HIGHRES_IMU"})
_PRESSURE_TYPES = frozenset({"SCALED_PRESSURE", "SCALED_PRESSURE2"})
# Order of messages with one stamp into the estimator: the IMU first (it propagates the
# filter to that time, where the others then apply), the fix before the pressure (the
# surface pressure is referenced to the camera's depth when a camera is expected).
_FEED_RANK: dict[str, int] = {**dict.fromkeys(_IMU_TYPES, 0), **dict.fromkeys(_FIX_TYPES, 1),
                              **dict.fromkeys(_PRESSURE_TYPES, 2)}  # fmt: skip


# ---------------------------------------------------------------- options and result


@dataclass(frozen=True)
class GcsOptions:
    """Everything ``oat-gcs`` is told on its command line, validated once."""

    connect: str
    run_dir: Path
    mission: str = "sine"
    controller: str = "ffampc"
    baud: int = 57600
    rate_hz: float | None = None
    duration_s: float | None = None
    camera: str | None = None
    sysid: int = 255
    target_system: int = 1
    signing_key: Path | None = None
    vehicle_path: Path | None = None
    params: Mapping[str, float] = field(default_factory=dict)
    heartbeat_timeout_s: float = 10.0
    ready_timeout_s: float = 10.0
    #: real time: silence of the board's sensor stream (SCALED_IMU, 20+ Hz) that ends a run as link loss
    link_timeout_s: float = 3.0
    #: real time: the board's HEARTBEATs missing this long while its data still arrives end the run
    #: (a board that stops beating is faulted, mavlink.io/en/services/heartbeat.html). The board beats
    #: at 1 Hz, and "on RF telemetry links [components] consider another system to have disconnected
    #: if four or five messages are not received" (same page): 5 s. Until 2026-12-25 the limit was
    #: ``link_timeout_s`` (3 s), so two beats lost in a row on the issue-6 radio (5 % of frames,
    #: 0.25 % a beat) could end a run: 3 of 130 impaired 12 s helix runs did, and 1 of 3 at 30 %
    #: downlink frame loss ("no HEARTBEAT from the board for 3.0 s (limit 3 s)")
    heartbeat_loss_s: float = 5.0
    command_timeout_s: float = 1.0
    #: tries of each start-up parameter read or set and command (one timeout each): a request and
    #: its answer each cross the radio, so on the issue-6 radio (5 % of 64-byte blocks lost, BER
    #: 1e-5) about one try in six or seven fails (0.95^1.7 x 0.995 a ~45-byte frame, squared);
    #: with 3 tries ~4e-3 an operation, one start in ~25 (ten reads and sets), with 5 ~1e-4,
    #: one start in ~1000
    command_retries: int = 5
    status: bool = True
    #: real time: give the controller the state extrapolated to the instant its setpoint takes
    #: effect at the board (sample age + answer time + downlink), with the downlink MEASURED
    #: (TIMESYNC answers of the board, :class:`DownlinkDelay`), and the reference at that
    #: instant too; lockstep ignores it (the setpoint is applied at the tick it answers).
    #: Off by default: no gain measured (helix 12 s, truth RMSE medians clean 0.0190 on / 0.0193
    #: off, five runs each; impaired radio 0.0468 on / 0.0459 off, six runs each;
    #: docs/groundstation.md; measured before the request was stamped with its time on the line,
    #: i.e. with a horizon ~10 ms too long)
    predict: bool = False
    #: TIMESYNC request period (s) while predicting: 41 bytes a second each way (signed), 0.7 % of 57600 baud
    timesync_interval_s: float = 1.0
    #: the prediction horizon's bound (s): beyond it the state is extrapolated this far only
    max_predict_s: float = 0.2
    #: DESIGN section 7: answer every control tick of a board running ``--lockstep``
    lockstep: bool = False
    lockstep_timeout_s: float = 5.0
    #: lockstep with a camera: its rate on plant time, to know which control ticks have a fix
    #: to wait for (the plant's camera runs at 20 Hz, ``PlantNodeConfig.vision_hz``)
    camera_rate_hz: float = 20.0
    #: real time: run each control step when the SCALED_IMU that completes its period arrives
    #: (event-driven); the fixed-rate grid stays as the fallback. False: on the timer only.
    event_driven: bool = True
    #: the numpy estimator and the cone-solver-only allocation (the reference implementations the
    #: fast paths are tested against; benchmarks/gcs.py measures both in one run)
    reference_paths: bool = False
    #: event-driven: a sample arriving while its step waits is answered in the receive thread
    #: itself, at once (no hand-over to the control thread: ~0.1-0.2 ms of the answer time, the
    #: futex wake and the interpreter lock ping-pong); the control thread keeps the timer, the
    #: heartbeat and the checks. False: every step runs in the control thread.
    answer_in_receive_thread: bool = True
    #: tell the controller which periods were slew-limited (``observe_applied(wrench, True)``: the
    #: adaptive law skips the updates spanning them, as ``hil.runner`` does offline). Off by default:
    #: over the wire the servos are slew-limited on 30-90 % of the steps (noisier commands than
    #: offline), the law then learns from little, and in lockstep (20 s depth-orientation, seeds 0-4)
    #: roll/pitch left the paper's 5 % band in 2 of 5 runs with it, 0 of 5 without; helix seed 0
    #: truth RMSE 0.0191 with it, 0.0154 without (docs/groundstation.md)
    skip_slew_limited: bool = False
    #: which controller tuning: "estimated-state" (the controller file's ``[estimated_state]``
    #: overrides: what this process feeds the cascade) or "true-state" (the plain file, the offline
    #: runner's default; docs/controller.md, "Tuning for the estimated state")
    tuning: str = "estimated-state"
    #: real time: a step with no IMU sample since the step before (its SCALED_IMU lost on the radio)
    #: gets the state "extrapolated" one period on from the last two states fed to the controller
    #: (the incremental MPCs then see a one-period increment, not none and a double one on the next
    #: step) or "held" (the estimator's last, as before 2026-12-24). Measured on the impaired helix,
    #: fifteen seeds (benchmarks.link_helix): impaired RMSE median 0.0465 -> 0.0342 (docs/groundstation.md)
    stale_step: str = "extrapolated"

    def __post_init__(self) -> None:
        if self.stale_step not in ("held", "extrapolated"):
            raise GcsError(f"--stale-step must be 'held' or 'extrapolated', got {self.stale_step!r}")
        if self.tuning not in TUNINGS:
            raise GcsError(f"tuning must be one of {', '.join(TUNINGS)}, got {self.tuning!r}")
        for option, sysid in (("--sysid", self.sysid), ("--target-system", self.target_system)):
            if not 1 <= sysid <= 255:
                raise GcsError(f"{option} must be a MAVLink system id in 1..255, got {sysid}")
        if self.rate_hz is not None and not (math.isfinite(self.rate_hz) and 0.5 <= self.rate_hz <= 100.0):
            raise GcsError(f"--rate must be in 0.5..100 Hz, got {self.rate_hz}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0.0):
            raise GcsError(f"--duration must be a finite number of seconds > 0, got {self.duration_s}")
        if not 1 <= self.command_retries <= 100:
            raise GcsError(f"--command-retries must be in 1..100, got {self.command_retries}")
        for name, option in (
            ("heartbeat_timeout_s", "--heartbeat-timeout"),
            ("ready_timeout_s", "--ready-timeout"),
            ("link_timeout_s", "--link-timeout"),
            ("heartbeat_loss_s", "--heartbeat-loss"),
            ("command_timeout_s", "--command-timeout"),
            ("lockstep_timeout_s", "--lockstep-timeout"),
            ("camera_rate_hz", "--camera-rate"),
            ("timesync_interval_s", "timesync_interval_s"),  # (no option: the field's name)
            ("max_predict_s", "max_predict_s"),
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise GcsError(f"{option} must be a finite number > 0, got {value}")


@dataclass(frozen=True)
class GcsResult:
    """How a run ended: the exit code, why, and the summary written to the run directory."""

    exit_code: int
    reason: str
    run_dir: Path
    summary: Mapping[str, Any]


# ---------------------------------------------------------------- clocks


class ClockMapper:
    """Map a remote clock (board boot time, camera time) onto the local monotonic clock.

    The offset ``local - remote`` is tracked as the minimum over recent samples (the
    least-delayed packet is the best estimate), allowed to grow slowly for clock drift
    (``drift_s_per_s``) and reset when the remote clock jumps (a reboot).
    Hand-written because pymavlink's TIMESYNC support lives in mavutil/MAVProxy, not
    in a reusable form, and a min filter over the packets we receive anyway needs no
    extra traffic on a 57600-baud link.
    """

    def __init__(self, drift_s_per_s: float = 1e-4, reboot_back_s: float = 0.5) -> None:
        self._offset: float | None = None
        self._last_local: float | None = None
        self._last_remote: float | None = None
        self._drift = drift_s_per_s
        self._reboot_back_s = reboot_back_s
        self.resets = 0

    def to_local(self, remote_s: float, local_s: float) -> float:
        """The local time of a remote timestamp received at ``local_s``."""
        sample = local_s - remote_s
        if self._offset is None or self._last_local is None or self._last_remote is None:
            self._offset = sample
        elif remote_s < self._last_remote - self._reboot_back_s:
            self._offset = sample  # the remote clock went back: the peer restarted
            self.resets += 1
        else:
            grown = self._offset + self._drift * max(local_s - self._last_local, 0.0)
            self._offset = min(grown, sample)
        self._last_local = local_s
        self._last_remote = remote_s
        return remote_s + self._offset

    def to_remote(self, local_s: float) -> float:
        """The remote time of a local instant (inverse of :meth:`to_local`)."""
        if self._offset is None:
            raise GcsError("no remote timestamp seen yet")
        return local_s - self._offset


def _message_time_s(msg: Any) -> float | None:
    for name, scale in (("time_boot_ms", 1e-3), ("time_usec", 1e-6), ("usec", 1e-6)):
        value = getattr(msg, name, None)
        if value is not None:
            return float(value) * scale
    return None


class DownlinkDelay:
    """When a message the GCS sends now reaches the board, on the board's clock, from TIMESYNC.

    The GCS sends TIMESYNC(tc1=0, ts1=local send time); the board answers with tc1 = its clock
    when it handled the request (firmware_sim.board, ArduPilot's convention). ``tc1 - ts1`` is
    then the board clock's offset PLUS the downlink's delay (radio latency, serialisation,
    queueing, the board's wait): exactly what the GCS needs to know when its setpoint takes
    effect, with no assumption that both directions are equally slow (RTT/2 would assume it).
    Smoothed as the median of the last ``window`` answers. An answer more than ``reset_jump_s``
    off that median is held back: alone it is an outlier (a late answer) and is dropped; two in
    a row that agree with each other (within ``reset_jump_s``) mean the board's clock began again
    (a restart), and the window starts afresh from them. Written here because pymavlink's
    timesync lives in MAVProxy's modules. The defaults are our choices, not sourced figures:
    ``window`` 9 answers (9 s at the 1 s request period: the ClockMapper's 1e-4 drift bound moves
    the median by under 1 ms over it), ``reset_jump_s`` 0.5 s (five times the whole horizon measured on
    the impaired radio, 0.10 s median, docs/groundstation.md; a restarted board's clock jumps by
    its uptime).
    """

    def __init__(self, window: int = 9, reset_jump_s: float = 0.5) -> None:
        if window < 1 or not reset_jump_s > 0.0:
            raise GcsError("DownlinkDelay needs window >= 1 and reset_jump_s > 0")
        self._window = window
        self._reset_jump_s = reset_jump_s
        self._lock = threading.Lock()
        self._offsets: list[float] = []
        self._rtts: list[float] = []
        self._jump: tuple[float, float] | None = None  # an answer off the median, held back
        self.answers = 0
        self.resets = 0
        self.outliers = 0

    def add(self, sent_local_s: float, board_s: float, received_local_s: float) -> None:
        """One TIMESYNC answer: our send time (echoed ts1), the board's tc1, our receive time."""
        offset = board_s - sent_local_s
        rtt = received_local_s - sent_local_s
        if not (math.isfinite(offset) and math.isfinite(rtt)) or rtt < 0.0:
            return  # not one of ours (a foreign ts1) or garbage
        with self._lock:
            self.answers += 1
            if self._offsets and abs(offset - _median(self._offsets)) > self._reset_jump_s:
                jump = self._jump
                if jump is None or abs(offset - jump[0]) > self._reset_jump_s:
                    if jump is not None:
                        self.outliers += 1  # the one held back was alone
                    self._jump = (offset, rtt)
                    return
                # two in a row agree, away from the median: the board's clock began again
                self._offsets = [jump[0]]
                self._rtts = [jump[1]]
                self.resets += 1
            elif self._jump is not None:
                self.outliers += 1  # back to the median: the one held back was a late answer
            self._jump = None
            self._offsets.append(offset)
            self._rtts.append(rtt)
            del self._offsets[: -self._window], self._rtts[: -self._window]

    def board_arrival_s(self, send_local_s: float) -> float | None:
        """Board time at which a TIMESYNC-sized message sent at ``send_local_s`` is handled (or None)."""
        with self._lock:
            return send_local_s + _median(self._offsets) if self._offsets else None

    def rtt_s(self) -> float | None:
        """Median round trip of the recent TIMESYNC exchanges (s), for the logs."""
        with self._lock:
            return _median(self._rtts) if self._rtts else None


def _median(values: Sequence[float]) -> float:
    return float(np.median(values))


#: How long to wait for the ARM command's ACK before repeating it (s): short, see Session.arm.
ARM_ACK_TIMEOUT_S = 0.25


# ---------------------------------------------------------------- the link


class GcsLink:
    """The board link as the GCS uses it: a receive thread, a sender, a ``.tlog``, waits.

    Sensor and camera messages are handed to ``on_sensor(msg, local_t_s)`` with their
    timestamp on the local clock; heartbeats, acks, parameter values and status texts
    are kept for :meth:`wait_for` and friends.
    """

    def __init__(
        self,
        endpoint: MavEndpoint,
        tlog: TlogWriter,
        target_system: int,
        on_sensor: Callable[[Any, float], None],
        *,
        on_text: Callable[[int, str], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        name: str = "board",
        remote_time: bool = False,
    ) -> None:
        self.endpoint = endpoint
        self.remote_time = remote_time
        self.tlog = tlog
        self.target_system = target_system
        self._on_sensor = on_sensor
        self._on_text = on_text
        self._clock = clock
        self.name = name
        self._cond = threading.Condition()
        self.last_heartbeat_s: float | None = None
        self.board_armed: bool | None = None
        self.heartbeats = 0
        self.params: dict[str, float] = {}
        self.acks: dict[int, list[int]] = {}
        self.texts: list[tuple[int, str]] = []
        # long STATUSTEXTs in MAVLink 2 chunks being received: (sender system, component, id) ->
        # (severity, the next chunk_seq expected, the chunks' texts)
        self._text_chunks: dict[tuple[int, int, int], tuple[int, int, list[str]]] = {}
        self.received: dict[str, int] = {}
        self.error: BaseException | None = None
        self.dispatch_errors = 0
        #: ``time.perf_counter()`` when the read that delivered the messages being dispatched
        #: returned (latency measurements: packet arrival -> answering setpoint written)
        self.read_perf_s = 0.0
        #: ``time.perf_counter()`` when that read's bytes were decoded (the codec's share)
        self.decoded_perf_s = 0.0
        #: our HEARTBEAT period (the session sets GCS_BEATS_PER_TIMEOUT per FS_GCS_TIMEOUT); kept here so that
        #: every wait on this link (command ACKs, parameters) keeps beating, not only the loop
        self.heartbeat_interval_s = 1.0 / GCS_BEATS_PER_TIMEOUT  # the default FS_GCS_TIMEOUT's, until read
        self._next_beat_s = -math.inf
        #: TIMESYNC requests (the board's answers measure the downlink, :class:`DownlinkDelay`):
        #: their period in s, None for none (lockstep: nothing on the wall clock may steer it)
        self.timesync_interval_s: float | None = None
        self._next_sync_s = -math.inf
        self.downlink = DownlinkDelay()
        #: the line's rate for the queue model below (bit/s, 10 bits a byte; 0: no serialisation,
        #: a network link): a frame written behind others leaves only when their bytes are out
        self.line_baud = 0
        self._line_free_s = -math.inf  # our clock: when the bytes written so far have left
        self._codec_lock = threading.Lock()
        self.clocks: dict[tuple[int, int], ClockMapper] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"gcs-rx-{name}", daemon=True)

    def start(self) -> None:
        """Start the receive thread."""
        self._thread.start()

    def close(self) -> None:
        """Stop the receive thread (the endpoint is closed by its owner)."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._flush_texts()

    # ------------------------------------------------------------ sending

    def send(self, msg: Message) -> float:
        """Encode, send and log one message; return ``time.perf_counter()`` right after the write."""
        with self._codec_lock:
            frame = self.endpoint.send(msg)
            if self.line_baud > 0:
                start = max(self._clock(), self._line_free_s)
                self._line_free_s = start + self.frame_time_s(len(frame))
        sent = time.perf_counter()
        self.tlog.write(frame, "tx")
        return sent

    def frame_time_s(self, n_bytes: int) -> float:
        """Time ``n_bytes`` take on the line (0 on a network link: no serialisation)."""
        return n_bytes * BITS_PER_BYTE / self.line_baud if self.line_baud > 0 else 0.0

    def line_free_s(self) -> float:
        """When a frame written now starts on the line (our clock): now, or after the queued bytes."""
        with self._codec_lock:
            return max(self._clock(), self._line_free_s)

    def heartbeat(self) -> None:
        """Our HEARTBEAT (MAV_TYPE_GCS) now: the board's failsafe watches for it."""
        self._next_beat_s = self._clock() + self.heartbeat_interval_s
        self._send_heartbeat()

    def _send_heartbeat(self) -> None:
        self.send(
            mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
        )

    def beat_if_due(self) -> None:
        """Send our HEARTBEAT (and a TIMESYNC request, when enabled) when its period has passed.

        The beats keep a grid of ``heartbeat_interval_s`` (the next one is due a period after this
        one was due, not after it went): polled once per control step, a beat due 0.125 s on goes
        0.15 s on, and from ``now`` the lateness would add up every time (6.7 beats a second for 8).
        A caller more than a period late restarts the grid from now."""
        now = self._clock()
        if now >= self._next_beat_s:
            due = self._next_beat_s + self.heartbeat_interval_s
            self._next_beat_s = due if due > now else now + self.heartbeat_interval_s
            self._send_heartbeat()
        if self.timesync_interval_s is not None and now >= self._next_sync_s:
            self._next_sync_s = now + self.timesync_interval_s
            # stamped with the time it starts on the line: it is written right behind the step's
            # setpoint (and a heartbeat), whose bytes go first (review: the setpoint frame was
            # otherwise counted twice, once in the measured delay and once in _setpoint_extra_bytes)
            self.send(mavlink.MAVLink_timesync_message(0, round(self.line_free_s() * 1e9)))

    # ------------------------------------------------------------ receiving

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.endpoint.link.recv(0.05)
                if not data:
                    continue
                read_perf = time.perf_counter()
                # Decoding and encoding share the codec's pymavlink object (signing timestamp,
                # parse state): MavCodec locks encode but not decode, so one lock over both.
                # (protocol.signing.ReplayState, once racy here, is thread-safe itself now.)
                with self._codec_lock:
                    msgs = self.endpoint.codec.decode(data)
                decoded_perf = time.perf_counter()
            except (LinkError, OSError) as err:
                if not self._stop.is_set():
                    _log.error("%s link failed: %s", self.name, err)
                    with self._cond:
                        self.error = err
                        self._cond.notify_all()
                return
            now = self._clock()
            self.read_perf_s = read_perf
            self.decoded_perf_s = decoded_perf
            # the read's packets to the .tlog in one write, before any is acted on
            self.tlog.write_many([msg.get_msgbuf() for msg in msgs], "rx")
            for msg in msgs:
                try:
                    self._dispatch(msg, now)
                except (ValueError, TypeError, AttributeError, ArithmeticError) as err:
                    # a well-framed message with content we cannot use: counted, never fatal
                    self.dispatch_errors += 1
                    _log.warning("%s: %s dropped: %s", self.name, msg.get_type(), err)
                if msg.get_type() in _IMU_TYPES:
                    # let the control step this sample wakes run now, before the rest of this
                    # read (pressure, status) is decoded and fed: without it the step waited
                    # for the GIL until this thread blocked again
                    time.sleep(0)

    def local_time(self, msg: Any, now_s: float) -> float:
        """The message's own timestamp on the local clock (its arrival time when it has none)."""
        remote = _message_time_s(msg)
        if remote is None:
            return now_s
        if self.remote_time:
            return remote  # lockstep: the plant's time is the time base of every stream
        key = (int(msg.get_srcSystem()), int(msg.get_srcComponent()))
        mapper = self.clocks.get(key)
        if mapper is None:
            mapper = self.clocks[key] = ClockMapper()
        return mapper.to_local(remote, now_s)

    def _dispatch(self, msg: Any, now_s: float) -> None:
        kind = msg.get_type()
        self.received[kind] = self.received.get(kind, 0) + 1
        if kind in _SENSOR_TYPES or kind in _FIX_TYPES:
            self._on_sensor(msg, self.local_time(msg, now_s))
            return
        from_board = int(msg.get_srcSystem()) == self.target_system
        with self._cond:
            if kind == "HEARTBEAT" and from_board and msg.type != mavlink.MAV_TYPE_GCS:
                self.last_heartbeat_s = now_s
                self.board_armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                self.heartbeats += 1
            elif kind == "TIMESYNC" and from_board:
                if int(msg.tc1) != 0:  # an answer to one of our requests (the board asks none)
                    self.downlink.add(int(msg.ts1) * 1e-9, int(msg.tc1) * 1e-9, now_s)
                return
            elif kind == "COMMAND_ACK" and from_board:
                self.acks.setdefault(int(msg.command), []).append(int(msg.result))
            elif kind == "PARAM_VALUE" and from_board:
                name = (
                    msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode("ascii", "replace")
                )
                self.params[name.split("\x00", 1)[0]] = float(msg.param_value)
            elif kind == "STATUSTEXT":
                for severity, text in self._statustext(msg):
                    self._report_text(severity, text)
            else:
                return
            self._cond.notify_all()

    def _statustext(self, msg: Any) -> list[tuple[int, str]]:
        """The whole texts a STATUSTEXT completes: itself, or a chunked one once its last chunk is in.

        MAVLink 2 (common.xml): a long text's chunks share a non-zero ``id`` and count up in
        ``chunk_seq`` from 0; the last one is shorter than the 50-byte field (a NUL ends it; our
        board sends an empty chunk after a text that fills its last one). Kept apart by sender and
        id; a chunk_seq of 0 or a gap ends the text pending under that key with what arrived (a
        lost chunk, a text sent again). Caller holds the lock.
        """
        raw = msg.text if isinstance(msg.text, str) else msg.text.decode("ascii", "replace")
        text, ended = raw.split("\x00", 1)[0], "\x00" in raw or len(raw) < STATUSTEXT_LEN
        severity, msg_id = int(msg.severity), int(getattr(msg, "id", 0) or 0)
        if msg_id == 0:
            return [(severity, text)]
        key = (msg.get_srcSystem(), msg.get_srcComponent(), msg_id)
        seq = int(getattr(msg, "chunk_seq", 0) or 0)
        out: list[tuple[int, str]] = []
        pending = self._text_chunks.pop(key, None)
        if pending is not None and (seq == 0 or seq != pending[1]):  # a new text, or chunks lost
            out.append((pending[0], "".join(pending[2]) + " [...]"))
            pending = None
        parts = pending[2] if pending is not None else ([] if seq == 0 else ["[...] "])
        parts.append(text)
        if ended:
            out.append((severity, "".join(parts)))
        else:
            self._text_chunks[key] = (severity, seq + 1, parts)
        return out

    def _flush_texts(self) -> None:
        """Report the chunked texts whose last chunk never came (at close)."""
        with self._cond:
            pending, self._text_chunks = self._text_chunks, {}
            for severity, _, parts in pending.values():
                self._report_text(severity, "".join(parts) + " [...]")

    def _report_text(self, severity: int, text: str) -> None:
        self.texts.append((severity, text))
        _log.info("%s STATUSTEXT %d: %s", self.name, severity, text)
        if self._on_text is not None:
            self._on_text(severity, text)

    # ------------------------------------------------------------ waiting

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Wait until ``predicate()`` (checked under the lock) or ``timeout_s``; raise if the link failed."""
        deadline = time.monotonic() + timeout_s
        while True:
            # keep beating while we wait: an ACK lost on the radio must not starve the board's
            # GCS failsafe (a retry waits a whole timeout)
            self.beat_if_due()
            with self._cond:
                if predicate():
                    return True
                if self.error is not None:
                    raise LinkLostError(f"{self.name} link failed: {self.error}") from self.error
                left = deadline - time.monotonic()
                if left <= 0.0:
                    return False
                self._cond.wait(min(left, 0.05))

    def heartbeat_age_s(self) -> float:
        """Seconds since the board's last HEARTBEAT (inf before the first)."""
        with self._cond:
            last = self.last_heartbeat_s
        return math.inf if last is None else self._clock() - last

    def command(self, command: int, params: Sequence[float], timeout_s: float, retries: int) -> int:
        """COMMAND_LONG with retries (confirmation field counting up); return the ACK result."""
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        for attempt in range(retries):
            with self._cond:
                before = len(self.acks.get(command, []))

            def answered(before: int = before) -> bool:
                return len(self.acks.get(command, [])) > before

            msg = mavlink.MAVLink_command_long_message(
                self.target_system, BOARD_COMPONENT_ID, command, attempt, *p
            )
            self.send(msg)
            if self.wait_for(answered, timeout_s):
                with self._cond:
                    return self.acks[command][-1]
        raise GcsError(f"no COMMAND_ACK for command {command} after {retries} tries of {timeout_s:.1f} s")

    def read_param(self, name: str, timeout_s: float, retries: int) -> float:
        """PARAM_REQUEST_READ by name; the value from PARAM_VALUE."""
        for _ in range(retries):
            with self._cond:
                self.params.pop(name, None)
            self.send(
                mavlink.MAVLink_param_request_read_message(
                    self.target_system, BOARD_COMPONENT_ID, name.encode(), -1
                )
            )
            if self.wait_for(lambda: name in self.params, timeout_s):
                with self._cond:
                    return self.params[name]
        raise GcsError(f"the board did not report parameter {name} ({retries} tries of {timeout_s:.1f} s)")

    def set_param(self, name: str, value: float, timeout_s: float, retries: int) -> float:
        """PARAM_SET and wait for the echo; raise when the board keeps another value."""
        for _ in range(retries):
            with self._cond:
                self.params.pop(name, None)
            self.send(
                mavlink.MAVLink_param_set_message(
                    self.target_system,
                    BOARD_COMPONENT_ID,
                    name.encode(),
                    float(value),
                    mavlink.MAV_PARAM_TYPE_REAL32,
                )
            )
            if self.wait_for(lambda: name in self.params, timeout_s):
                with self._cond:
                    got = self.params[name]
                if math.isclose(got, value, rel_tol=1e-6, abs_tol=1e-6):
                    return got
                reason = next((t for _, t in reversed(self.texts) if name in t), "no reason given")
                raise GcsError(f"the board refused {name} = {value:g} (kept {got:g}): {reason}")
        raise GcsError(f"no PARAM_VALUE echo for {name} ({retries} tries of {timeout_s:.1f} s)")


# ---------------------------------------------------------------- helpers


class _Unwrap:
    """Continuous Euler angles: each new angle is taken within pi of the previous one."""

    def __init__(self) -> None:
        self._prev: list[float] | None = None

    def __call__(self, eta: FloatArray) -> FloatArray:
        e = self._unwrapped(eta)
        self._prev = e
        return np.array(e)

    def near(self, eta: FloatArray) -> FloatArray:
        """``eta`` unwrapped against the last angles given, without becoming the new reference."""
        return np.array(self._unwrapped(eta))

    def _unwrapped(self, eta: FloatArray) -> list[float]:
        # on Python floats: six numpy operations on 3-vectors cost ~25 us, in the answer's path
        e: list[float] = np.asarray(eta, dtype=np.float64).tolist()
        prev = self._prev
        if prev is not None:
            for i in (3, 4, 5):
                e[i] = prev[i] + (e[i] - prev[i] + math.pi) % (2 * math.pi) - math.pi
        return e


def extrapolated(older: VehicleState, newer: VehicleState, dt_s: float) -> VehicleState:
    """``newer`` carried one period ``dt_s`` on along the line through ``older`` (angles wrapped)."""
    d_eta = newer.eta - older.eta
    d_eta[3:] = wrap_angle(d_eta[3:])
    eta = newer.eta + d_eta
    eta[3:] = wrap_angle(eta[3:])
    return VehicleState(t_s=newer.t_s + dt_s, eta=eta, nu=2.0 * newer.nu - older.nu)


class StaleSteps:
    """Real time: the state for a control step that has no IMU sample since the step before.

    The incremental MPCs take the state's increment over the period as their input: a step on the
    estimator's last state again (its SCALED_IMU lost on the radio) shows them an increment of zero,
    and the next step one of two periods. With ``extrapolate`` such a step gets the last two states
    fed to the controller carried one period on instead, for at most ``max_extrapolated`` steps in a
    row (a lost sample or two); a longer silence gets the last state held, as without it (a line
    through two samples is no model of a vehicle for long, and the link checks end such a run).
    """

    def __init__(self, dt_s: float, *, extrapolate: bool, max_extrapolated: int = 2) -> None:
        self.dt_s = dt_s
        self.extrapolate = extrapolate
        self.max_extrapolated = max_extrapolated
        self.stale_steps = 0  # steps with no new sample (counted in either mode)
        self.extrapolated_steps = 0
        self._run = 0  # stale steps in a row
        self._fed: list[tuple[float | None, VehicleState]] = []  # the last two (IMU time, state fed)

    def state_for_step(self, imu_t: float | None, est: VehicleState) -> VehicleState:
        """The state to feed for a step whose newest IMU sample is at ``imu_t`` (``est``: the estimate)."""
        if self._fed and self._fed[-1][0] == imu_t:
            self.stale_steps += 1
            self._run += 1
            if self.extrapolate and len(self._fed) == 2 and self._run <= self.max_extrapolated:
                est = extrapolated(self._fed[0][1], self._fed[1][1], self.dt_s)
                self.extrapolated_steps += 1
        else:
            self._run = 0
        self._fed = [*self._fed[-1:], (imu_t, est)]
        return est


def _full_wrench(wrench: Any, dofs: Sequence[int]) -> FloatArray:
    w = np.asarray(wrench, dtype=np.float64).ravel()
    if w.shape == (6,):
        return w
    out = np.zeros(6)
    out[list(dofs)] = w
    return out


def _percentiles(values: Sequence[float]) -> dict[str, float | int | None]:
    """Median, p99, max and count of ``values`` (None when empty)."""
    if not values:
        return {"median": None, "p99": None, "max": None, "n": 0}
    a = np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "n": int(a.size)}  # fmt: skip


def _solve_time_us(output: ControlOutput) -> float | None:
    parts = [
        float(v) for k, v in output.internals.items() if k.startswith("solve_time_us") and np.ndim(v) == 0
    ]
    return sum(parts) if parts else None


def _scalar_internals(output: ControlOutput) -> dict[str, Any]:
    """Internals worth a column in the run log (scalars, and small vectors as lists)."""
    out: dict[str, Any] = {}
    for key, value in output.internals.items():
        arr = np.asarray(value)
        if arr.ndim == 0 or arr.size <= 36:
            out[key] = value
    return out


def _open_endpoint(spec: str, baud: int, codec: MavCodec, what: str) -> MavEndpoint:
    try:
        link: Link = open_link(spec, baud)
    except (LinkError, OSError) as err:
        raise GcsError(f"cannot open the {what} link {spec!r}: {err}") from err
    return MavEndpoint(link, codec)


# ---------------------------------------------------------------- the run


class _Run:
    """The state of one ``oat-gcs`` run (kept apart from :func:`run_gcs` for clarity)."""

    def __init__(self, options: GcsOptions, stop: threading.Event, clock: Callable[[], float]) -> None:
        from groundstation.allocation import ThrustAllocator
        from groundstation.config import load_controller_config
        from groundstation.controllers import make_controller
        from groundstation.missions import load_mission

        self.options = options
        self.stop = stop
        self.clock = clock
        self.vehicle: VehicleDescription = load_vehicle(options.vehicle_path)
        self.mission = load_mission(options.mission)
        self.rate_hz = options.rate_hz if options.rate_hz is not None else self.mission.control_rate_hz
        self.dt_s = 1.0 / self.rate_hz
        self.duration_s = options.duration_s if options.duration_s is not None else self.mission.duration_s
        base_config = load_controller_config()
        #: whether the run's tuning differs from the plain file (False: true-state asked, or a file
        #: without an [estimated_state] table, which is warned about)
        self.tuning_applied = options.tuning == "estimated-state" and base_config.has_estimated_state
        if options.tuning == "estimated-state" and not base_config.has_estimated_state:
            _log.warning("controller file %s has no [estimated_state] table: the plain tuning runs",
                         base_config.source)  # fmt: skip
        config = base_config.for_tuning(options.tuning)
        self.controller = make_controller(options.controller, self.vehicle, self.mission.dofs, config)
        self.controller_config = config
        if abs(self.controller.dt_s - self.dt_s) > 1e-9:
            _log.warning(
                "controller period %.4f s differs from the loop's %.4f s (mission rate %.1f Hz)",
                self.controller.dt_s,
                self.dt_s,
                self.mission.control_rate_hz,
            )
        fast = not options.reference_paths
        self.allocator = ThrustAllocator(
            self.vehicle,
            self.mission.dofs,
            fast_path=fast,
            turn_weight=config.allocation.turn_weight,
            side_lock=config.allocation.side_lock_for(self.mission.dofs),
        )
        self.capture = RunCapture(options.run_dir, gcs_system_id=options.sysid)
        self.log = self.capture.log
        self.est_lock = threading.Lock()
        # lockstep: the surface pressure is sample 0's (the board holds it until armed, so the
        # GCS sees exactly one pressure sample before the mission starts)
        self.estimator = StateEstimator(
            EstimatorConfig(gravity_m_s2=self.vehicle.gravity_m_s2, require_fix=options.camera is not None,
                            surface_samples=1 if options.lockstep else EstimatorConfig.surface_samples),
            fast=fast,
        )  # fmt: skip
        self.t0_local: float | None = None
        self.board: GcsLink | None = None
        self.camera: GcsLink | None = None
        self._endpoints: list[MavEndpoint] = []
        self.setpoints_sent = 0
        self.overruns = 0
        self.skipped_ticks = 0
        self.armed = False
        self.status = StatusLine(enabled=None if options.status else False)
        self.imu_cond = threading.Condition()
        self.unwrap = _Unwrap()
        self.last_setpoint_usec = 0
        self._last_ok = True
        self._mission_t = 0.0
        self._imu_board_time: dict[float, float] = {}
        self._heartbeats_at_arm = 1 << 62
        # lockstep: sensor messages are held here and fed to the estimator in (time, kind)
        # order up to the tick being answered, whatever order two links delivered them in
        self._ls_buffer: list[tuple[float, int, Any]] = []
        self._rt_pending: list[tuple[float, int, Any]] = []
        self._ls_last_t: dict[str, float] = {}  # newest stamp per message type (resends ignored)
        self.resends_ignored = 0
        # real time, event-driven: IMU arrivals (count, perf_counter of the read)
        self._imu_arrivals = 0
        self._imu_arrival_s = -math.inf  # local clock of the last IMU arrival
        self._imu_arrival_perf: dict[float, tuple[float, float, float, float]] = {}
        self.regrids = 0  # real time: the control grid moved onto the IMU stream's phase
        self._phase_off = 0  # steps in a row whose sample arrived off its slot by > dT/4
        # the step the receive thread may answer on a sample's arrival: (k, earliest, used, window)
        self._pending: tuple[int, float, int, ReferenceWindow] | None = None
        self._inline_busy = False
        self._inline_done = -1  # the last k answered in the receive thread
        self._inline_used = -1  # the arrival count that step used
        self._inline_error: BaseException | None = None
        self.inline_steps = 0
        self._kernels = threading.Thread(target=self._load_kernels, name="gcs-kernels", daemon=True)
        self.timer_ticks = 0  # real-time steps run by the fallback timer (no new sample in time)
        self.latencies_us: list[tuple[float, float, float]] = []  # (rx->tx, controller, allocation)
        self._last_sent_perf = 0.0
        # prediction (real time): a setpoint frame takes longer on the radio than the TIMESYNC
        # request the downlink is measured with (protocol.budget's frame sizes, 8N1 at --baud)
        signed = options.signing_key is not None
        self._setpoint_extra_bytes = frame_bytes("OAT_VECTOR_SETPOINT", signed=signed) - frame_bytes(
            "TIMESYNC", signed=signed
        )
        # tick start -> setpoint written, smoothed (s); 1.5 ms to begin: benchmarks.gcs measures the
        # whole telemetry -> setpoint answer at 1.0-1.2 ms median with FF-AMPC (docs/groundstation.md)
        self._answer_s = 1.5e-3
        self.horizons_s: list[float] = []  # the prediction horizon of each predicted step
        self.unpredicted_steps = 0  # predict on, but no downlink measurement (yet) or no board time
        # real time: steps with no IMU sample since the step before (options.stale_step)
        self._stale = StaleSteps(self.dt_s, extrapolate=options.stale_step == "extrapolated")
        self._prev_state_t: float | None = None  # the previous step's sample time (local clock)
        self.stale_periods = 0  # real time: periods without a fresh sample at one end (a lost sample)

    # ------------------------------------------------------------ plumbing

    def run_time(self, local_s: float) -> float:
        """Run time of a local instant; in lockstep the plant's mission time of the last tick."""
        if self.options.lockstep:
            return self._mission_t
        return local_s - self.t0_local if self.t0_local is not None else 0.0

    def on_sensor(self, msg: Any, t_s: float) -> None:
        kind = msg.get_type()
        is_imu = kind in _IMU_TYPES
        if self.options.lockstep:
            with self.est_lock:
                last = self._ls_last_t.get(kind)
                if last is not None and t_s <= last:
                    self.resends_ignored += 1  # the held or resent sample again: seen once only
                    return
                self._ls_last_t[kind] = t_s
                self._ls_buffer.append((t_s, _FEED_RANK.get(kind, 1), msg))
            with self.imu_cond:
                self.imu_cond.notify_all()
            return
        board = self.board
        arrival = board.read_perf_s if is_imu and board is not None else 0.0
        decoded = board.decoded_perf_s if is_imu and board is not None else 0.0
        with self.est_lock:
            fed = time.perf_counter()
            self._feed_in_order(msg, t_s)
            if is_imu:
                self._imu_arrivals += 1
                self._imu_arrival_s = self.clock()
                # (read returned, decoded, estimator update began, ended): the answer's shares
                self._imu_arrival_perf[t_s] = (arrival, decoded, fed, time.perf_counter())
                while len(self._imu_arrival_perf) > 64:
                    del self._imu_arrival_perf[next(iter(self._imu_arrival_perf))]
        if is_imu:
            claimed = None
            with self.imu_cond:
                p = self._pending
                if p is not None and self._imu_arrivals > p[2] and self._imu_arrival_s >= p[1]:
                    self._pending, self._inline_busy, claimed = None, True, p
                self.imu_cond.notify_all()
            if claimed is not None:
                self._answer_inline(claimed)

    def _answer_inline(self, pending: tuple[int, float, int, ReferenceWindow]) -> None:
        """Receive thread: answer the waiting step ``pending`` now; errors go to the control thread."""
        k, _, _, window = pending
        used = self._imu_arrivals
        try:
            self._answer(k, window, self.clock())
        except BaseException as err:  # handed over: the control thread raises it (run_gcs's handling)
            self._inline_error = err
        finally:
            with self.imu_cond:
                self._inline_used = used
                self._inline_done = k
                self._inline_busy = False
                self.inline_steps += 1
                self.imu_cond.notify_all()

    def _feed_in_order(self, msg: Any, t_s: float) -> None:
        """Real time: a pressure or fix newer than the last IMU sample waits for the IMU sample
        that reaches its time (the board sends SCALED_IMU last in its tick): the estimator
        applies a measurement ahead of its filter time at the filter's time, i.e. early.
        Caller holds ``est_lock``."""
        if msg.get_type() in _IMU_TYPES:
            self._feed(msg, t_s)
            due = sorted((m for m in self._rt_pending if m[0] <= t_s), key=lambda m: (m[0], m[1]))
            self._rt_pending = [m for m in self._rt_pending if m[0] > t_s]
            for t_m, _, m in due:
                self._feed(m, t_m)
            return
        last_imu = self.estimator.time_s  # (state() builds the whole state: ~50 us for one float)
        if last_imu is not None and t_s > last_imu and len(self._rt_pending) < 64:
            self._rt_pending.append((t_s, _FEED_RANK.get(msg.get_type(), 1), msg))
            return
        self._feed(msg, t_s)

    def _feed(self, msg: Any, t_s: float) -> None:
        """One sensor message into the estimator (caller holds ``est_lock``)."""
        self.estimator.handle_message(msg, t_s)
        if msg.get_type() in _IMU_TYPES:
            remote = _message_time_s(msg)
            if remote is not None:
                self._imu_board_time[t_s] = remote  # the state's own (board) time, for its setpoint
                while len(self._imu_board_time) > 64:
                    del self._imu_board_time[next(iter(self._imu_board_time))]

    def _ls_feed(self, upto_s: float) -> int:
        """Lockstep: feed the held messages stamped up to ``upto_s`` in (time, kind) order."""
        with self.est_lock:
            due = sorted((m for m in self._ls_buffer if m[0] <= upto_s + 1e-9), key=lambda m: (m[0], m[1]))
            self._ls_buffer = [m for m in self._ls_buffer if m[0] > upto_s + 1e-9]
            for t_s, _, msg in due:
                self._feed(msg, t_s)
        return len(due)

    def _ls_newest(self, kinds: frozenset[str]) -> float | None:
        """Lockstep: the newest stamp received of any of ``kinds`` (None: none yet)."""
        with self.est_lock:
            times = [t for k, t in self._ls_last_t.items() if k in kinds]
        return max(times) if times else None

    def on_text(self, severity: int, text: str) -> None:
        self.log.event(self.run_time(self.clock()), "statustext", severity=severity, text=text)

    def _load_kernels(self) -> None:
        taken = compile_kernels()
        # the run may have ended meanwhile (no board): its log is closed then, nothing to say
        with contextlib.suppress(TelemetryError):
            self.log.event(0.0, "kernels_ready", wall_s_taken=taken)

    def open(self) -> None:
        # The estimator's numba kernels load (from numba's cache: ~0.5 s; a clean checkout
        # compiles them, tens of seconds once) while the link comes up and the board answers;
        # wait_ready waits for them before its own deadline starts.
        self._kernels.start()
        o = self.options
        signing = None
        if o.signing_key is not None:
            key = load_key(o.signing_key)
            signing = SigningConfig(
                key=key, state_path=state_path_for(o.signing_key, o.sysid, GCS_COMPONENT_ID)
            )
        else:
            # oat-gcs gets here only after an explicit --no-signing (it refuses to start otherwise)
            _log.warning(
                "no signing key (--no-signing): the board link is unsigned (tests only; DESIGN section 5)"
            )
        ep = _open_endpoint(o.connect, o.baud, MavCodec(o.sysid, GCS_COMPONENT_ID, signing), "board")
        self._endpoints.append(ep)
        # the line speed, for a serial line only (a radio, a pty; a network link has none)
        serial_baud = o.baud if isinstance(ep.link, SerialLink) else None
        self.log.event(0.0, "board_link", connect=o.connect, serial_baud=serial_baud)
        self.board = GcsLink(
            ep, self.capture.tlog, o.target_system, self.on_sensor, on_text=self.on_text, clock=self.clock,
            remote_time=o.lockstep,
        )  # fmt: skip
        if o.predict and not o.lockstep:
            self.board.timesync_interval_s = o.timesync_interval_s
            # a serial line (a radio, a pty) serialises at --baud; a network link does not
            self.board.line_baud = serial_baud or 0
        self.board.start()
        if o.camera is not None:
            cam = _open_endpoint(o.camera, o.baud, MavCodec(o.sysid, GCS_COMPONENT_ID + 1), "camera")
            self._endpoints.append(cam)
            self.camera = GcsLink(
                cam,
                self.capture.tlog,
                0,
                self.on_sensor,
                clock=self.clock,
                name="camera",
                remote_time=o.lockstep,
            )
            self.camera.start()

    def close(self) -> None:
        for link in (self.board, self.camera):
            if link is not None:
                link.close()
        for ep in self._endpoints:
            with contextlib.suppress(LinkError, OSError):
                ep.close()
        self.status.close()

    # ------------------------------------------------------------ phases

    def wait_heartbeat(self) -> None:
        assert self.board is not None
        o = self.options
        deadline = time.monotonic() + o.heartbeat_timeout_s
        while time.monotonic() < deadline:
            self.board.heartbeat()  # the board may wait for ours before it talks
            if self.board.wait_for(
                lambda: self.board is not None and self.board.last_heartbeat_s is not None, 1.0
            ):
                self.log.event(0.0, "board_heartbeat", system=o.target_system)
                return
            if self.stop.is_set():
                raise KeyboardInterrupt
        key = ", with the same signing key" if o.signing_key is not None else ""
        raise GcsError(
            f"no HEARTBEAT from system {o.target_system} on {o.connect} within {o.heartbeat_timeout_s:g} s: "
            f"is oat-firmware (or the vehicle) running on the other end, at {o.baud} baud{key}?"
        )

    def check_params(self) -> dict[str, float]:
        """Read what the GCS relies on; set what must change; return the values in force."""
        assert self.board is not None
        o = self.options
        t, n = o.command_timeout_s, o.command_retries
        wanted: dict[str, float] = {}
        values: dict[str, float] = {}
        for name in (
            "WATER_DENSITY",
            "SYSID_MYGCS",
            "FS_GCS_ENABLE",
            "FS_GCS_TIMEOUT",
            "FS_SETPT_TIMEOUT",
            "SR0_RAW_SENS",
        ):
            values[name] = self.board.read_param(name, t, n)
        # how the board decimates its IMU stream (firmware of 2026-12-12 on): a board without them
        # sends the newest sample, as before (a warning and a logged event, not a refusal). All the
        # tries: on a lossy radio one lost reply must not pass a new board for an old one. (100 Hz:
        # the board's INS_RATE_HZ default, firmware_sim.params, not imported across the border.)
        # The same for its pressure stream (firmware of 2026-12-25 on; 50 Hz: BARO_RATE_HZ's default).
        for name, before in (("INS_ACC_MEAN", 0.0), ("INS_RATE_HZ", 100.0), ("SR0_PRESSURE", 10.0),
                             ("BARO_MEAN", 0.0), ("BARO_RATE_HZ", 50.0)):  # fmt: skip
            if name == "BARO_RATE_HZ" and not values["BARO_MEAN"]:
                values[name] = before  # unused without the mean (and a board without BARO_MEAN has neither)
                continue
            try:
                values[name] = self.board.read_param(name, t, n)
            except GcsError:
                _log.warning("the board does not report %s (older firmware?): taken as %g", name, before)
                self.log.event(0.0, "param_missing", param=name, assumed=before)
                values[name] = before
        if int(values["SYSID_MYGCS"]) != o.sysid:
            wanted["SYSID_MYGCS"] = float(o.sysid)
        if values["FS_GCS_ENABLE"] != 1.0:
            wanted["FS_GCS_ENABLE"] = 1.0  # never fly without the GCS failsafe
        min_timeout = max(3.0 * self.dt_s, 0.3)
        if values["FS_SETPT_TIMEOUT"] < min_timeout:
            wanted["FS_SETPT_TIMEOUT"] = min_timeout  # three missed setpoints, not one, trip it
        if values["SR0_RAW_SENS"] <= 0.0:
            wanted["SR0_RAW_SENS"] = 20.0  # no sensor stream, no estimate
        if values["SR0_PRESSURE"] <= 0.0:
            wanted["SR0_PRESSURE"] = 10.0  # no pressure stream, no depth
        wanted.update({k: float(v) for k, v in o.params.items()})
        for name, value in wanted.items():
            values[name] = self.board.set_param(name, value, t, n)
            self.log.event(0.0, "param_set", param=name, value=value)
        self.log.event(0.0, "params", **{k.lower(): v for k, v in values.items()})
        # GCS_BEATS_PER_TIMEOUT heartbeats per failsafe timeout: lost or late heartbeats must not trip it
        self.board.heartbeat_interval_s = min(1.0, max(0.1, values["FS_GCS_TIMEOUT"] / GCS_BEATS_PER_TIMEOUT))
        density = values["WATER_DENSITY"]
        # SCALED_IMU's acceleration as the board makes it: the mean of the INS_RATE_HZ / SR0_RAW_SENS
        # bus samples of its interval (INS_ACC_MEAN); the velocity integration's noise is one
        # sample's over sqrt(that)
        if values["SR0_RAW_SENS"] <= 0.0:
            raise GcsError(f"SR0_RAW_SENS = {values['SR0_RAW_SENS']:g}: the board would send no IMU stream")
        if values["SR0_PRESSURE"] <= 0.0:
            raise GcsError(f"SR0_PRESSURE = {values['SR0_PRESSURE']:g}: the board would send no pressure, "
                           "so no depth")  # fmt: skip
        if values["BARO_MEAN"] and values["SR0_PRESSURE"] < 2.0:
            # a mean is stamped half its period back: below 2 Hz that passes the estimator's 0.5 s
            # history and the clock mapping's 0.5 s restart margin (a review's measurement: 0.8 Hz,
            # 16 clock resets in a run), and the depth comes late
            _log.warning("SR0_PRESSURE = %g Hz with BARO_MEAN: each pressure is a mean stamped %.2f s back; "
                         "2 Hz or more is what the estimator is built for", values["SR0_PRESSURE"],
                         0.5 / values["SR0_PRESSURE"])  # fmt: skip
        mean = bool(values["INS_ACC_MEAN"])
        per_message = max(values["INS_RATE_HZ"] / values["SR0_RAW_SENS"], 1.0) if mean else 1.0
        # SCALED_PRESSURE as the board makes it: the mean of BARO_RATE_HZ / SR0_PRESSURE bus samples
        # (BARO_MEAN), stamped at their mean time: one sample's pressure noise over sqrt(that)
        baro_mean = bool(values["BARO_MEAN"])
        per_pressure = max(values["BARO_RATE_HZ"] / values["SR0_PRESSURE"], 1.0) if baro_mean else 1.0
        with self.est_lock:  # the board's water density and IMU stream; a fresh start for the estimator
            config = dataclasses.replace(
                self.estimator.config, water_density_kg_m3=density, accel_interval_mean=mean,
                accel_mean_of=per_message, accel_interval_s=1.0 / values["SR0_RAW_SENS"],
                pressure_mean_of=per_pressure,
            )  # fmt: skip
            self.estimator = StateEstimator(config, fast=not o.reference_paths)
            self._rt_pending = []
        self.log.event(0.0, "estimator_config", **dataclasses.asdict(config))
        return values

    def wait_ready(self) -> None:
        o = self.options
        # (no deadline: compiling on a clean checkout takes what it takes), beating meanwhile: a
        # fresh clone's 15-20 s of compiling without our HEARTBEAT tripped the board's GCS failsafe
        assert self.board is not None
        while self._kernels.is_alive():
            self._kernels.join(0.05)
            if self.stop.is_set():
                raise KeyboardInterrupt
            self.board.beat_if_due()
        if o.camera is None and any(d in (0, 1) for d in self.mission.dofs):
            _log.warning("mission %s controls x/y but no --camera is given: x, y are dead-reckoned and drift",
                         self.mission.name)  # fmt: skip
        deadline = time.monotonic() + o.ready_timeout_s
        while time.monotonic() < deadline:
            if o.lockstep:
                # the board holds sample 0 until armed: feed it once everything of it is here
                # (IMU, pressure, and the camera's fix), in a fixed order
                t_imu = self._ls_newest(_IMU_TYPES)
                t_p = self._ls_newest(_PRESSURE_TYPES)
                t_fix = self._ls_newest(_FIX_TYPES) if o.camera is not None else t_imu
                if t_imu is not None and t_p is not None and t_fix is not None:
                    self._ls_feed(t_imu)
            with self.est_lock:
                h = self.estimator.health(self.clock())
                ready = self.estimator.initialised and h.surface_pressure_pa is not None
                if o.camera is not None:
                    ready = ready and h.accepted.get("fix", 0) > 0
            if ready:
                return
            if self.stop.is_set():
                raise KeyboardInterrupt
            assert self.board is not None
            self.board.heartbeat()
            time.sleep(0.1)
        with self.est_lock:
            reasons = self.estimator.health(self.clock()).reasons
        raise GcsError(
            f"estimator not ready after {o.ready_timeout_s:g} s: {'; '.join(reasons) or 'no data'}"
        )

    def warm_up(self) -> float:
        """One controller step and allocation before arming (JIT compilation, solver set-up).

        The first call of a numba kernel or an OSQP set-up can take most of a second;
        done in the first control period it would skip ticks. Returns its wall time (s).
        """
        with self.est_lock:
            est = self.estimator.state()
        state = VehicleState(0.0, est.eta, est.nu)
        t0 = time.perf_counter()
        self.controller.reset(state)
        out = self.controller.step(state, self.mission.window(0.0, self.controller.horizon, self.dt_s))
        self.allocator.allocate(_full_wrench(out.wrench, self.mission.dofs), self.dt_s)
        elapsed = time.perf_counter() - t0
        self.allocator.reset()
        self.log.event(0.0, "warm_up", wall_s_taken=elapsed)
        return elapsed

    def arm(self, arm: bool) -> int:
        assert self.board is not None
        o = self.options
        self.board.heartbeat()  # fresh: the board arms only with a live GCS
        timeout_s, retries = o.command_timeout_s, o.command_retries
        if arm:
            # The board's setpoint failsafe (FS_SETPT_TIMEOUT, 1 s by default) runs from the moment
            # it arms: a lost ACK must be retried, and the first setpoint sent, well within it.
            # Arming again when armed is harmless (the board ACKs it again).
            timeout_s = min(timeout_s, ARM_ACK_TIMEOUT_S)
            retries = max(retries, math.ceil(o.command_timeout_s * o.command_retries / timeout_s))
        command = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        return self.board.command(command, [1.0 if arm else 0.0], timeout_s, retries)

    def send_setpoint(self, state_t_s: float, force_n: Sequence[float] | FloatArray,
                      angle_rad: Sequence[float] | FloatArray, neutral: bool = False,
                      time_usec: int | None = None) -> int:  # fmt: skip
        """OAT_VECTOR_SETPOINT stamped with the board time of ``state_t_s`` (or ``time_usec``); its seq."""
        assert self.board is not None
        if time_usec is None:
            with self.est_lock:
                board_t = self._imu_board_time.get(state_t_s)
            if board_t is None:  # not one of the recent IMU samples: map the local time back
                board_clock = self.board.clocks.get((self.options.target_system, BOARD_COMPONENT_ID))
                board_t = board_clock.to_remote(state_t_s) if board_clock is not None else state_t_s
            time_usec = max(round(board_t * 1e6), 0)
        flags = mavlink.OAT_SETPOINT_FLAGS_NEUTRAL if neutral else 0
        if self.options.lockstep:
            flags |= mavlink.OAT_SETPOINT_FLAGS_LOCKSTEP
        sp = VectorSetpoint(
            time_usec=time_usec,
            seq=self.setpoints_sent & 0xFFFFFFFF,  # one more for every setpoint sent, neutral ones too
            force_n=tuple(float(f) for f in force_n),  # type: ignore[arg-type]
            angle_rad=tuple(float(a) for a in angle_rad),  # type: ignore[arg-type]
            target_system=self.options.target_system,
            target_component=0,
            flags=flags,
        )
        self._last_sent_perf = self.board.send(sp.to_message())
        self.setpoints_sent += 1
        self.last_setpoint_usec = time_usec
        return sp.seq

    def control_loop(self) -> str:
        """Run the mission; returns why it ended ("completed")."""
        assert self.board is not None
        o = self.options
        self.unwrap = _Unwrap()
        with self.est_lock:
            first = self.estimator.state()
        self.controller.reset(VehicleState(0.0, self.unwrap(first.eta), first.nu))
        self.allocator.reset()
        n_steps = max(round(self.duration_s / self.dt_s), 1)
        self.t0_local = self.clock()
        self.log.event(0.0, "mission_start", mission=self.mission.name, controller=o.controller,
                       rate_hz=self.rate_hz, duration_s=self.duration_s, dofs=list(self.mission.dofs),
                       lockstep=o.lockstep)  # fmt: skip
        if o.lockstep:
            self._lockstep_loop(n_steps)
        else:
            try:
                self._realtime_loop(n_steps)
            finally:
                self._end_inline()
        return "completed"

    def _beat(self) -> None:
        """Our heartbeat (wall clock, GCS_BEATS_PER_TIMEOUT per FS_GCS_TIMEOUT) and the board's liveness."""
        assert self.board is not None
        self.board.beat_if_due()
        if self.board.error is not None:
            raise LinkLostError(f"board link failed: {self.board.error}")
        age = self.board.heartbeat_age_s()
        o = self.options
        limit = o.lockstep_timeout_s if o.lockstep else max(o.heartbeat_loss_s, o.link_timeout_s)
        if age > limit:
            raise LinkLostError(f"no HEARTBEAT from the board for {age:.1f} s (limit {limit:g} s)")
        # a heartbeat dispatched after the arming ACK reflects the board's state after arming
        # (one link, in order): disarmed then means the board disarmed itself
        if self.board.board_armed is False and self.board.heartbeats > self._heartbeats_at_arm:
            # armed before, disarmed now: a failsafe, a restart of the board, another GCS. The
            # GCS does not re-arm on its own (the board disarmed for a reason): the run ends.
            why = next((t for _, t in reversed(self.board.texts) if "isarm" in t or "ailsafe" in t), "")
            raise BoardDisarmedError(
                f"the board disarmed during the run ({why or 'no reason given; restarted?'})"
            )

    def _wait_first_imu(self, timeout_s: float) -> None:
        """Real time, event-driven: anchor the control grid on the next IMU arrival (its phase)."""
        with self.imu_cond:
            seen = self._imu_arrivals
            self.imu_cond.wait_for(lambda: self._imu_arrivals > seen or self.stop.is_set(), timeout_s)
        self.t0_local = self.clock()

    def _realtime_loop(self, n_steps: int) -> None:
        """Real time: each step runs when the SCALED_IMU completing its period arrives.

        Event-driven (``GcsOptions.event_driven``): step k runs as soon as an IMU sample newer
        than the one step k-1 used has arrived, but not before half a period ahead of its slot
        on the grid ``t0 + k dT`` (``t0``: the first IMU arrival of the mission, so the grid
        has the stream's phase); when no new sample comes by half a period after its slot,
        the timer runs it on the last state (``timer_ticks``). Without event_driven, steps run
        at their slots. Either way, whole missed periods are skipped, the grid kept.
        """
        dt = self.dt_s
        event = self.options.event_driven
        if event:
            self._wait_first_imu(2.0 * dt)
        assert self.t0_local is not None
        k = 0
        used = -1
        while k < n_steps:
            slot = self.t0_local + k * dt
            earliest = slot - 0.5 * dt if event else slot
            latest = slot + 0.5 * dt if event else slot
            # the reference depends on the mission time only: taken now, off the answer's path
            window = self.mission.window(k * dt, self.controller.horizon, dt)
            now = self.clock()
            if earliest > now and self.stop.wait(earliest - now):
                raise KeyboardInterrupt
            if self.stop.is_set():
                raise KeyboardInterrupt
            inline = False
            if event:
                # a sample counts for this step only if it arrived in the step's window: one that
                # came before it belongs to an earlier step. (Counting any newer sample let one
                # long step lock the loop into answering every sample half a period late, 27 ms.)
                arrived, inline = self._wait_for_sample(k, earliest, latest, used, window)
                if self.stop.is_set():
                    raise KeyboardInterrupt
                if inline:
                    used = self._inline_used
                    if self._inline_error is not None:
                        err, self._inline_error = self._inline_error, None
                        raise err
                if not arrived:
                    self.timer_ticks += 1
                else:
                    # the stream's phase moved (clock drift, a restart): follow it once three
                    # samples in a row say so (one late sample must not move the grid)
                    drift = self._imu_arrival_s - slot
                    off = abs(drift) > 0.25 * dt
                    self._phase_off = self._phase_off + 1 if off else 0
                    if self._phase_off >= 3:
                        self.t0_local += drift
                        self.regrids += 1
                        self._phase_off = 0
            if not inline:
                used = self._imu_arrivals
                self._answer(k, window, self.clock())
            # the answer first: our heartbeat and the board's liveness checks after it
            self._beat()
            k += 1
            behind = int((self.clock() - self.t0_local) / self.dt_s - (0.5 if event else 0.0)) - k
            if behind > 0:  # more than a whole period late: skip the missed ticks, keep the grid
                self.skipped_ticks += behind
                k += behind

    def _wait_for_sample(
        self, k: int, earliest: float, latest: float, used: int, window: ReferenceWindow
    ) -> tuple[bool, bool]:
        """Event-driven: wait until ``latest`` for a sample arriving in step ``k``'s window.

        Returns (arrived, answered in the receive thread). A sample already here is answered by
        the caller; one arriving while we wait is answered by the receive thread at once
        (``answer_in_receive_thread``), and this waits until that step is done.
        """

        def ready() -> bool:
            return self._imu_arrivals > used and self._imu_arrival_s >= earliest

        with self.imu_cond:
            if ready():
                return True, False
            if not self.options.answer_in_receive_thread:
                arrived = self.imu_cond.wait_for(
                    lambda: ready() or self.stop.is_set(), max(latest - self.clock(), 0.0)
                )
                return arrived, False
            self._pending = (k, earliest, used, window)
            self.imu_cond.wait_for(
                lambda: self._inline_done >= k or self.stop.is_set(), max(latest - self.clock(), 0.0)
            )
            if self._pending is not None:  # not claimed: no sample in the window (or a stop)
                self._pending = None
                return ready(), False
            # claimed by the receive thread: wait for its answer (a step is milliseconds; the
            # bound only keeps a wedged step from hanging the run)
            if not self.imu_cond.wait_for(lambda: self._inline_done >= k, 10.0):
                raise GcsError(f"control step {k} did not finish in 10 s")
            return True, True

    def _end_inline(self) -> None:
        """No more steps in the receive thread; wait for one in progress (before the safe stop)."""
        with self.imu_cond:
            self._pending = None
            self.imu_cond.wait_for(lambda: not self._inline_busy, 10.0)

    def _answer(self, k: int, window: ReferenceWindow, tick_start: float) -> None:
        """Real time: step ``k`` on the newest estimate (either thread; one at a time)."""
        horizon_s: float | None = None
        predicted: VehicleState | None = None
        with self.est_lock:
            est = self.estimator.state()
            imu_t = self.estimator.time_s
            if self.options.predict:
                horizon_s = self._apply_horizon_s(est.t_s, tick_start + self._answer_s)
                if horizon_s is None:
                    self.unpredicted_steps += 1
                    # a board that never answers TIMESYNC: say so once (5 request periods)
                    if self.unpredicted_steps == round(5 * self.options.timesync_interval_s * self.rate_hz):
                        _log.warning("--predict: no TIMESYNC answer from the board after %d steps: "
                                     "the controller gets the unpredicted state", self.unpredicted_steps)
                else:
                    predicted = self.estimator.predict(est.t_s + horizon_s, self.options.max_predict_s)
                    horizon_s = predicted.t_s - est.t_s  # as bounded by predict
        imu_age = tick_start - imu_t if imu_t is not None else math.inf
        if imu_age > self.options.link_timeout_s:
            raise LinkLostError(f"no sensor data from the board for {imu_age:.1f} s")
        # every step goes through the bookkeeping (so its last two states are consecutive steps'),
        # its state only where the step is not predicted; the run log's estimate record of such a
        # step is the state the controller was given
        fed = self._stale.state_for_step(imu_t, est)
        if predicted is None:
            est = fed
        # the answer first: the health report (for the logs) after the setpoint has gone
        self._step(k, k * self.dt_s, est, None, tick_start, time_usec=None, window=window,
                   predicted=predicted, horizon_s=horizon_s)  # fmt: skip
        if predicted is not None:
            self.horizons_s.append(horizon_s if horizon_s is not None else 0.0)

    def _apply_horizon_s(self, state_t_s: float, send_local_s: float) -> float | None:
        """From the state's sample to its setpoint taking effect at the board (s); None: unknown.

        The sample's own board time (its SCALED_IMU stamp) against the board time at which a
        setpoint written at ``send_local_s`` is handled: the measured downlink
        (:class:`DownlinkDelay`) plus the setpoint's longer frame. Caller holds ``est_lock``.
        """
        board_t = self._imu_board_time.get(state_t_s)
        assert self.board is not None
        # the setpoint starts on the line when it is written, or after bytes still queued there
        arrival = self.board.downlink.board_arrival_s(max(send_local_s, self.board.line_free_s()))
        if board_t is None or arrival is None:
            return None
        return max(arrival + self.board.frame_time_s(self._setpoint_extra_bytes) - board_t, 0.0)

    def _lockstep_loop(self, n_steps: int) -> None:
        """DESIGN section 7: the plant is the clock; answer each control tick of the board.

        The board (``oat-firmware --lockstep``), armed, waits on every control tick
        (multiples of the control period in plant time) for a setpoint flagged LOCKSTEP
        with ``time_usec`` >= that tick. Each new IMU sample (plant time t) is answered
        for the tick ``g = ceil(t / dT)`` if that tick is not answered yet; the setpoint
        carries ``g dT`` (>= the state's own time t, equal when the stream is on the grid).
        """
        assert self.board is not None
        dt = self.dt_s
        answered: int | None = None
        g0: int | None = None
        k = 0
        while k < n_steps:
            # the tick expected next and its reference, taken off the answer's path (the first
            # tick's mission time is 0 whatever its number)
            g_next = answered + 1 if answered is not None else None
            t_next = (g_next - g0) * dt if g_next is not None and g0 is not None else 0.0
            window = self.mission.window(t_next, self.controller.horizon, dt)
            wait_start = self.clock()
            while True:
                if self.stop.is_set():
                    raise KeyboardInterrupt
                self._beat()
                t_imu = self._ls_newest(_IMU_TYPES)
                g = math.ceil(t_imu / dt - 1e-6) if t_imu is not None else None
                if g is not None and (answered is None or g > answered):
                    break
                waited = self.clock() - wait_start
                if waited > self.options.lockstep_timeout_s:
                    raise LinkLostError(f"lockstep: no sensor sample from the board for {waited:.1f} s")
                self._ls_wait_newer(_IMU_TYPES, t_imu)
            assert t_imu is not None and g is not None
            self._ls_wait_fix(t_imu)
            self._ls_feed(t_imu)  # everything stamped up to this sample, in a fixed order
            with self.est_lock:
                est = self.estimator.state()
            if g0 is None:
                g0 = g
            tick_start = self.clock()
            # the reference depends on the mission time only: the one taken before the wait when
            # the tick is the expected one; the health (for the logs) after the setpoint has gone,
            # at the state's time (only this thread feeds the estimator in lockstep: it is unchanged)
            self._step(k, (g - g0) * dt, est, None, tick_start, time_usec=round(g * dt * 1e6),
                       window=window if g_next is None or g == g_next else None,
                       health_t_s=est.t_s)  # fmt: skip
            answered = g
            k += 1

    def _ls_wait_fix(self, t_s: float) -> None:
        """Lockstep with a camera: wait for the fix stamped ``t_s`` when one is due then.

        The plant sends a step's camera fix (UDP) before its IMU sample, so it is almost
        always here already; waiting for it when due (the camera's rate on plant time,
        ``camera_rate_hz``) makes that certain, so two runs feed the estimator the same data.
        """
        o = self.options
        if o.camera is None:
            return
        x = t_s * o.camera_rate_hz
        if abs(x - round(x)) > 1e-6:
            return  # no fix due at this time
        start = self.clock()
        while True:
            t_fix = self._ls_newest(_FIX_TYPES)
            if t_fix is not None and t_fix >= t_s - 1e-9:
                return
            if self.stop.is_set():
                raise KeyboardInterrupt
            waited = self.clock() - start
            if waited > o.lockstep_timeout_s:
                raise LinkLostError(
                    f"lockstep: no camera fix for plant time {t_s:.3f} s for {waited:.1f} s "
                    f"(camera rate {o.camera_rate_hz:g} Hz expected)"
                )
            self._ls_wait_newer(_FIX_TYPES, t_fix)

    def _ls_wait_newer(self, kinds: frozenset[str], seen_s: float | None, timeout_s: float = 0.05) -> None:
        """Lockstep: wait (at most ``timeout_s``) until a message of ``kinds`` newer than ``seen_s``
        arrives, or a stop.

        The test runs under the condition's lock: the receive thread records a message before it
        takes that lock to notify, so an arrival between the caller's look and this wait is seen
        here instead of lost (a lost notification cost a whole ``timeout_s``, 50 ms of wall clock,
        for a sample already in; the run's result is the same either way, only later).
        """

        def arrived() -> bool:
            newest = self._ls_newest(kinds)
            return self.stop.is_set() or (newest is not None and (seen_s is None or newest > seen_s))

        with self.imu_cond:
            self.imu_cond.wait_for(arrived, timeout_s)

    def _step(self, k: int, t: float, est: VehicleState, health: Any | None, tick_start: float,
              time_usec: int | None, window: ReferenceWindow | None = None,
              health_t_s: float | None = None, predicted: VehicleState | None = None,
              horizon_s: float | None = None) -> None:  # fmt: skip
        """One control period: controller, allocation, setpoint, logs, status line.

        ``health`` None: the estimator's health at ``health_t_s`` (None: ``tick_start``) is taken
        after the setpoint is sent; ``window`` None: the mission's reference at ``t`` is taken here.
        ``predicted`` (real time): the state ``horizon_s`` after ``est``, when the setpoint takes
        effect; the controller gets it with the reference ``horizon_s`` after ``t``, the logs keep
        ``est`` and the reference at ``t`` (what the truth is lined up and compared with).
        """
        assert self.board is not None
        step_perf = time.perf_counter()
        self._mission_t = t
        dofs = self.mission.dofs
        if window is None:
            window = self.mission.window(t, self.controller.horizon, self.dt_s)
        if predicted is not None and horizon_s is not None:
            state = VehicleState(t + horizon_s, self.unwrap(predicted.eta), predicted.nu)
            ctrl_window = self.mission.window(t + horizon_s, self.controller.horizon, self.dt_s)
            logged_eta = self.unwrap.near(est.eta)
        else:
            state = VehicleState(t, self.unwrap(est.eta), est.nu)
            ctrl_window = window
            logged_eta = state.eta
        if not self.options.lockstep:
            # a sample one period after the previous step's: fresh at both ends of the period; the
            # same one (the timer's step on the last state) or two periods on (a sample lost): stale
            # (counted for the summary; telling the adaptive law to skip them measured no gain on the
            # impaired helix, docs/groundstation.md)
            prev, self._prev_state_t = self._prev_state_t, est.t_s
            fresh = prev is None or 0.5 * self.dt_s < est.t_s - prev < 1.5 * self.dt_s
            self.stale_periods += int(not fresh)
        c0 = time.perf_counter()
        out = self.controller.step(state, ctrl_window)
        c1 = time.perf_counter()
        cpu1 = time.thread_time()
        alloc = self.allocator.allocate(_full_wrench(out.wrench, dofs), self.dt_s)
        cpu2 = time.thread_time()
        c2 = time.perf_counter()
        seq = self.send_setpoint(est.t_s, alloc.force_n, alloc.angle_rad, time_usec=time_usec)
        sent = self._last_sent_perf
        if not self.options.lockstep:  # the answer's own time, for the next step's horizon
            self._answer_s += 0.1 * ((self.clock() - tick_start) - self._answer_s)
        # the adaptive law learns what was delivered; with skip_slew_limited it skips the periods a
        # servo was slew-limited (as hil/runner.py does: learning across them drove the offline
        # helix's limit cycle; over the wire measured worse, see GcsOptions.skip_slew_limited)
        self.controller.observe_applied(alloc.wrench, alloc.slew_limited and self.options.skip_slew_limited)
        if health is None:
            with self.est_lock:
                health = self.estimator.health(tick_start if health_t_s is None else health_t_s)
        done = self.clock()
        with self.est_lock:
            stamps = self._imu_arrival_perf.get(est.t_s)
        arrival = stamps[0] if stamps is not None else None
        # packet arrival (the read that delivered the state's IMU sample) -> setpoint written;
        # None when this step did not answer a new sample (the timer's fallback, or lockstep)
        rx_to_tx_us = (sent - arrival) * 1e6 if arrival is not None and arrival > 0.0 else None
        # of which before this step began (rx_to_step_us): the read's decoding (decode_us), the
        # estimator's update with that sample and the measurements due with it (estimator_us),
        # and the rest (the other packets of the read, the hand-over to this thread: wake_us)
        shares: dict[str, float | None] = {"rx_to_step_us": None, "decode_us": None, "estimator_us": None,
                                           "wake_us": None, "setpoint_us": None}  # fmt: skip
        if stamps is not None and rx_to_tx_us is not None:
            _, decoded, fed, fed_end = stamps
            shares["rx_to_step_us"] = (step_perf - stamps[0]) * 1e6
            shares["decode_us"] = (decoded - stamps[0]) * 1e6
            shares["estimator_us"] = (fed_end - fed) * 1e6
            shares["wake_us"] = (step_perf - fed_end) * 1e6
            shares["setpoint_us"] = (sent - c2) * 1e6  # building, encoding, writing the setpoint
        if rx_to_tx_us is not None:
            with self.est_lock:
                self._imu_arrival_perf.pop(est.t_s, None)  # answered once
            self.latencies_us.append((rx_to_tx_us, (c1 - c0) * 1e6, (c2 - c1) * 1e6))
        overrun = done - tick_start > self.dt_s
        self.overruns += int(overrun)
        eta_dot = window.eta_dot[0] if window.eta_dot is not None else None
        self.log.reference(t, window.eta[0], eta_dot, dofs)
        data_t = est.t_s if self.options.lockstep else self.run_time(est.t_s)
        extra: dict[str, Any] = {}
        if predicted is not None:
            extra = {"predict_s": horizon_s, "predicted_eta": state.eta}
        self.log.estimate(VehicleState(t, logged_eta, est.nu), data_t_s=data_t, ok=health.ok, nis=health.nis,
                          age_s=health.age_s, innovation=health.innovation,
                          reasons=list(health.reasons) or None, **extra)  # fmt: skip
        if health.ok != self._last_ok:
            self._last_ok = health.ok
            self.log.event(
                t, "estimator_ok" if health.ok else "estimator_degraded", reasons=list(health.reasons)
            )
            if not health.ok:
                _log.warning("estimator degraded at t=%.2f s: %s", t, "; ".join(health.reasons))
        logged = ControlOutput(out.wrench, _scalar_internals(out))
        self.log.control(t, logged, solve_time_us=_solve_time_us(out), step_time_us=(c1 - c0) * 1e6,
                         overrun=overrun, rx_to_tx_us=rx_to_tx_us, **shares)  # fmt: skip
        self.log.allocation(t, alloc.force_n, alloc.angle_rad, solve_time_us=(c2 - c1) * 1e6,
                            cpu_time_us=(cpu2 - cpu1) * 1e6,
                            saturated=alloc.saturated, slew_limited=alloc.slew_limited,
                            wrench=alloc.wrench, seq=seq,
                            time_usec=self.last_setpoint_usec)  # fmt: skip
        if k % max(round(self.rate_hz), 1) == 0:
            self.log_link(t)
        if self.status.due():  # off the terminal (oat-hil up, CI) never: 26-38 us a step in lockstep
            self.status.update(
                format_status(t, state, window.eta[0], dofs=dofs,
                              link={"sp": self.setpoints_sent, "ovr": self.overruns},
                              extra={"lost": self.board.endpoint.codec.stats.lost}),
            )  # fmt: skip

    def log_link(self, t: float) -> None:
        assert self.board is not None
        st = self.board.endpoint.stats
        c = st.codec
        self.log.link(
            t,
            rx_packets=c.packets_in,
            tx_packets=c.packets_out,
            rx_bytes=c.bytes_in,
            tx_bytes=c.bytes_out,
            lost=c.lost,
            crc_errors=c.crc_errors,
            dropped=c.dropped,
            signature_failures=c.signature_failures,
            dispatch_errors=self.board.dispatch_errors,
            heartbeat_age_s=self.board.heartbeat_age_s(),
            overruns=self.overruns,
            skipped_ticks=self.skipped_ticks,
            timer_ticks=self.timer_ticks,
            setpoints_sent=self.setpoints_sent,
            timesync_answers=self.board.downlink.answers,
            timesync_rtt_s=self.board.downlink.rtt_s(),
        )

    def safe_stop(self, link_lost: bool = False) -> list[str]:
        """Neutral and disarm where the link still works; return what could not be done.

        After a link loss, one disarm attempt only: the board's own failsafe
        (FS_GCS_TIMEOUT) neutralises and disarms it if the link is really gone.
        """
        problems: list[str] = []
        if self.board is None or self.board.error is not None:
            return ["board link closed: neutral/disarm not sent (the board's failsafe takes over)"]
        with self.est_lock:
            t_state = self.estimator.state().t_s if self.estimator.initialised else self.clock()
        try:
            for _ in range(3):  # a lost frame must not leave thrusters running
                next_tick = (
                    self.last_setpoint_usec + round(self.dt_s * 1e6) if self.options.lockstep else None
                )
                self.send_setpoint(t_state, [0.0] * 4, list(self.allocator.angle_rad), neutral=True,
                                   time_usec=next_tick)  # fmt: skip
            if self.armed or self.board.board_armed:
                o = self.options
                result = self.board.command(
                    mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                    [0.0],
                    o.command_timeout_s,
                    1 if link_lost else o.command_retries,
                )
                if result != mavlink.MAV_RESULT_ACCEPTED:
                    problems.append(f"disarm answered {result}")
                else:
                    self.armed = False
        except (GcsError, LinkError, OSError) as err:
            problems.append(f"disarm failed: {err} (the board's failsafe takes over)")
        return problems


def _freeze_heap() -> bool:
    """Before the mission: collect, then move every object alive into the collector's permanent
    generation (``gc.freeze``), so that a full collection during the mission scans only what
    the mission allocates. Measured: a full collection of the set-up heap (numpy, scipy, numba,
    pymavlink, the solvers) took 62 ms, i.e. one step answered 62 ms late; the young
    generations stay as they were (0.06 ms / 0.7 ms). ``run_gcs`` unfreezes at the end.
    Returns False when the heap was frozen already (another run in this process).
    """
    if gc.get_freeze_count() > 0:
        return False
    gc.collect()
    gc.freeze()
    return True


def run_gcs(
    options: GcsOptions,
    *,
    stop: threading.Event | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> GcsResult:
    """One ``oat-gcs`` run; returns the exit code and the summary (logs are always written).

    Set ``stop`` (the CLI does on SIGINT) to end the run early: neutral, disarm, exit 130.
    """
    stop = stop if stop is not None else threading.Event()
    frozen = False
    run = _Run(options, stop, clock)
    run.log.event(0.0, "run_start", gcs_system_id=options.sysid, connect=options.connect,
                  mission=options.mission, controller=options.controller)  # fmt: skip
    cc = run.controller_config
    run.log.event(0.0, "controller_config", tuning=options.tuning, applied=run.tuning_applied,
                  source=cc.source, inner=dataclasses.asdict(cc.inner),
                  outer=dataclasses.asdict(cc.outer))  # fmt: skip
    code, reason = EXIT_OK, "completed"
    try:
        run.open()
        run.wait_heartbeat()
        run.check_params()
        run.wait_ready()
        run.warm_up()
        frozen = _freeze_heap()
        result = run.arm(True)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            assert run.board is not None
            why = next((t for _, t in reversed(run.board.texts) if "rm" in t), "no reason given")
            raise GcsError(f"the board refused to arm (result {result}): {why}")
        run.armed = True
        assert run.board is not None
        run._heartbeats_at_arm = run.board.heartbeats
        run.log.event(0.0, "armed")
        reason = run.control_loop()
    except KeyboardInterrupt:
        code, reason = EXIT_INTERRUPTED, "interrupted"
    except LinkLostError as err:
        code, reason = EXIT_LINK_LOST, f"link lost: {err}"
    except GcsError as err:
        code, reason = EXIT_ERROR, str(err)
    except Exception as err:  # a bug: recorded in the logs, re-raised after the safe stop below
        code, reason = EXIT_ERROR, f"internal error: {err!r}"
        raise
    finally:
        if frozen:
            gc.unfreeze()
        problems = run.safe_stop(link_lost=code == EXIT_LINK_LOST) if run.board is not None else []
        t_end = run.run_time(run.clock())
        for p in problems:
            _log.warning("%s", p)
        # Receive threads stopped before run_end: a STATUSTEXT the board sent on disarm was
        # otherwise sometimes logged after it (test_ctrl_c_of_oat_gcs...: seen once in four runs).
        for link in (run.board, run.camera):
            if link is not None:
                link.close()
        run.log.event(t_end, "run_end", exit_code=code, reason=reason, problems=problems,
                      setpoints_sent=run.setpoints_sent, overruns=run.overruns)  # fmt: skip
        if run.board is not None:
            run.log_link(t_end)
        run.close()
        summary = run.capture.close(
            exit_code=code,
            reason=reason,
            setpoints_sent=run.setpoints_sent,
            skipped_ticks=run.skipped_ticks,
            timer_ticks=run.timer_ticks,
            regrids=run.regrids,
            inline_steps=run.inline_steps,
            resends_ignored=run.resends_ignored,
            rx_to_tx_us=_percentiles([x[0] for x in run.latencies_us]),
            predict_s=_percentiles(run.horizons_s),
            unpredicted_steps=run.unpredicted_steps,
            stale_periods=run.stale_periods,
            stale_steps=run._stale.stale_steps,
            extrapolated_steps=run._stale.extrapolated_steps,
            timesync_answers=run.board.downlink.answers if run.board is not None else 0,
            mission=run.mission.name,
            controller=options.controller,
            rate_hz=run.rate_hz,
        )
    if code == EXIT_OK:
        _log.info("run complete: %s", options.run_dir)
    else:
        _log.warning("run ended (%d): %s", code, reason)
    return GcsResult(code, reason, Path(options.run_dir), summary)
