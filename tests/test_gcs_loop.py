"""oat-gcs against the real simulated board (firmware_sim.Board) on a bench: in-process, wall clock.

The board runs in a thread on a MemoryLink to the GCS and a python-can virtual bus to
a "bench" that publishes the sensors of a vehicle held still at 0.5 m depth (DroneCAN
RawImu, StaticPressure, StaticTemperature, MagneticField) and collects the actuator
commands. No mocks: the board's parameters, arming, failsafe and setpoint checks are
the firmware's own.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from firmware_sim.board import Board, LockstepConfig
from firmware_sim.params import ParamTable, default_param_specs
from groundstation.loop import (
    EXIT_ERROR,
    EXIT_INTERRUPTED,
    EXIT_LINK_LOST,
    EXIT_OK,
    ClockMapper,
    DownlinkDelay,
    GcsOptions,
    run_gcs,
)
from groundstation.telemetry import RUNLOG_NAME, TLOG_NAME, build_summary, read_runlog, read_tlog
from hil.vlink import Impairments, VirtualNullModem
from protocol.budget import frame_bytes
from protocol.canbus import ActuatorCommand, CanNode, MagneticField, RawImu, StaticPressure, StaticTemperature
from protocol.links import open_link
from protocol.signing import SigningConfig, write_key
from protocol.vehicle import VehicleDescription

G = 9.80665
P_SURFACE = 101_325.0
RHO = 997.0  # the board's WATER_DENSITY default

_names = itertools.count()


@dataclass
class Bench:
    """The board on a thread, a bench publishing still-vehicle sensors, and what came back."""

    board: Board
    link_name: str
    stop: threading.Event = field(default_factory=threading.Event)
    feeding: threading.Event = field(default_factory=threading.Event)
    ticking: threading.Event = field(default_factory=threading.Event)
    commands: list[ActuatorCommand] = field(default_factory=list)
    armed_seen: bool = False
    error: BaseException | None = None


@pytest.fixture
def bench(vehicle: VehicleDescription, tmp_path: Path) -> Iterator[Bench]:
    with running_bench(vehicle, tmp_path) as b:
        yield b


@contextlib.contextmanager
def running_bench(
    vehicle: VehicleDescription,
    tmp_path: Path,
    board_link_spec: str | None = None,
    lockstep: bool = False,
    signing: SigningConfig | None = None,
    without_params: tuple[str, ...] = (),
) -> Iterator[Bench]:
    """Start the board and the bench; stop and release everything on exit.

    The board's link is ``board_link_spec`` (e.g. a pty path), by default one end of a
    named MemoryLink whose other end the GCS opens as ``memory:NAME``. With ``lockstep``
    the bench is the clock: it publishes plant step k (10 ms) and the board answers it
    with ``Board.lockstep_step``, waiting for the GCS on control ticks while armed.
    """
    name = f"gcs-test-{next(_names)}"
    board_link = open_link(board_link_spec or f"memory:{name}")
    channel = f"gcs-bus-{next(_names)}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
    specs = [p for p in default_param_specs(vehicle) if p.name not in without_params]  # an older board
    params = ParamTable.open(specs, tmp_path / "board.parm")
    config = LockstepConfig(20.0, timeout_s=5.0) if lockstep else None
    node = CanNode(buses[0], vehicle.can_node_ids["board"])
    board = Board(vehicle, params, board_link, node, lockstep=config, signing=signing)
    b = Bench(board, name)
    b.feeding.set()
    b.ticking.set()
    ids = vehicle.can_node_ids
    imu, baro, mag = (CanNode(buses[1], ids[k]) for k in ("imu", "baro", "mag"))
    actuator = CanNode(buses[2], ids["actuator"])
    rng = np.random.default_rng(0)
    depth = 0.5

    last_step: list[tuple[CanNode, Any]] = []

    def publish(t_s: float) -> None:
        gyro = tuple(rng.normal(0.0, 1e-3, 3))
        acc = tuple(np.array([0.0, 0.0, -G]) + rng.normal(0.0, 0.02, 3))
        last_step[:] = [
            (baro, StaticPressure(P_SURFACE + RHO * G * depth + rng.normal(0.0, 20.0))),
            (baro, StaticTemperature(290.0)),
            (mag, MagneticField((0.2, 0.0, 0.45))),
            (imu, RawImu(round(t_s * 1e6), gyro, acc)),  # last: it closes the step
        ]
        for node_, msg in last_step:
            node_.send(msg)

    def resend_while_held() -> None:
        # the plant resends the step it waits on (hil.plant_node): the board holds step 0 until armed
        while not b.stop.wait(0.2):
            if board.holding:
                for node_, msg in list(last_step):
                    node_.send(msg)

    def drain() -> None:
        while (m := actuator.recv(0.0)) is not None:
            if isinstance(m, ActuatorCommand):
                b.commands.append(m)

    def run() -> None:
        t0 = time.monotonic()
        step = 0
        try:
            while not b.stop.is_set():
                if lockstep:
                    publish(step * 0.01)
                    step += 1
                    if board.lockstep_step(should_stop=b.stop.is_set) is None:
                        return
                    b.armed_seen |= board.armed
                    drain()
                    time.sleep(0.001)  # the plant's own work; lets the GCS threads run
                    continue
                now = time.monotonic() - t0
                if b.feeding.is_set():
                    publish(now)
                if b.ticking.is_set():
                    board.tick(now)
                    b.armed_seen |= board.armed
                drain()
                time.sleep(0.005)
        except Exception as err:  # the test asserts on it: a lockstep timeout must not pass silently
            b.error = err

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    resender = threading.Thread(target=resend_while_held, daemon=True)
    if lockstep:
        resender.start()
    try:
        yield b
    finally:
        b.stop.set()
        thread.join(timeout=5)
        if resender.is_alive():
            resender.join(timeout=5)
        for bus in buses:
            bus.shutdown()
        board_link.close()


def options(bench: Bench, tmp_path: Path, **changes: object) -> GcsOptions:
    base: dict[str, object] = {
        "connect": f"memory:{bench.link_name}",
        "run_dir": tmp_path / "run",
        "mission": "depth-orientation",
        "controller": "pid",
        "duration_s": 1.5,
        "heartbeat_timeout_s": 5.0,
        "ready_timeout_s": 5.0,
        "link_timeout_s": 1.5,
        "status": False,
    }
    base.update(changes)
    return GcsOptions(**base)  # type: ignore[arg-type]


@pytest.mark.integration
def test_a_run_arms_sends_setpoints_disarms_and_logs(bench: Bench, tmp_path: Path) -> None:
    result = run_gcs(
        options(bench, tmp_path, params={"FS_SETPT_TIMEOUT": 0.8, "WATER_DENSITY": 1000.0}, predict=False)
    )
    assert result.exit_code == EXIT_OK, result.reason
    board = bench.board
    stats = board.stats
    n_ticks = round(1.5 * 20)
    # every control tick sent one setpoint; the board accepted them (plus the neutral ones at the end)
    assert result.summary["setpoints_sent"] >= n_ticks
    assert stats.setpoints_accepted >= n_ticks - result.summary["skipped_ticks"]
    assert stats.setpoints_refused == 0
    assert bench.armed_seen and not board.armed  # armed for the run, disarmed after
    assert board.params.get("FS_SETPT_TIMEOUT") == pytest.approx(0.8)
    # logs: a .tlog both ways, a run log of every tick, a summary
    s = result.summary
    assert s["messages"]["tx"]["OAT_VECTOR_SETPOINT"] == s["setpoints_sent"]
    assert s["messages"]["tx"]["COMMAND_LONG"] >= 2 and s["messages"]["rx"]["COMMAND_ACK"] >= 2
    assert s["messages"]["rx"]["SCALED_IMU"] > 20 and s["messages"]["rx"]["HEARTBEAT"] >= 1
    assert s["records"]["control"] >= n_ticks - s["skipped_ticks"]
    assert s["rmse"]["z"] is not None and s["exit_code"] == 0
    # the estimator uses the board's water density, and stays healthy without a camera it was not given
    events = read_runlog(result.run_dir / RUNLOG_NAME).of_kind("event")
    config = next(e for e in events if e["name"] == "estimator_config")
    assert config["water_density_kg_m3"] == 1000.0 and not config["require_fix"]
    # the board's SCALED_IMU acceleration is the mean of 100 / 20 samples (INS_ACC_MEAN, INS_RATE_HZ)
    assert config["accel_interval_mean"] is True
    assert config["accel_mean_of"] == pytest.approx(5.0) and config["accel_noise_m_s2"] == pytest.approx(0.03)
    # and its SCALED_PRESSURE the mean of 50 / 10 (BARO_MEAN, BARO_RATE_HZ, SR0_PRESSURE)
    assert config["pressure_mean_of"] == pytest.approx(5.0)
    assert not [e for e in events if e["name"] == "estimator_degraded"]
    # the cascade runs the controller file's estimated-state tuning (the state it gets is estimated)
    tuning = next(e for e in events if e["name"] == "controller_config")
    assert tuning["tuning"] == "estimated-state" and tuning["applied"] is True
    assert tuning["source"].endswith("[estimated_state]")
    assert tuning["inner"]["thrust_lag"] == "command" and tuning["inner"]["r2"] == 0.5
    # heartbeats eight per FS_GCS_TIMEOUT (1 s): the board's failsafe never tripped during the run
    assert s["messages"]["tx"]["HEARTBEAT"] >= 1.5 * 8
    ours = [r.wall_s for r in read_tlog(result.run_dir / TLOG_NAME).records
            if r.name == "HEARTBEAT" and r.info.sysid == 255]  # fmt: skip
    # eight a second on average over the mission's last ones (sent at the control steps: 0.1 / 0.15 s)
    gaps = np.diff(ours[-9:])
    assert float(np.mean(gaps)) == pytest.approx(1.0 / 8, abs=0.01), gaps
    assert float(np.max(gaps)) <= 1.0 / 8 + 0.06, gaps
    armed_at = next(i for i, e in enumerate(events) if e["name"] == "armed")
    texts = [e.get("text", "") for e in events[armed_at:] if e["name"] == "statustext"]
    assert not [t for t in texts if "ailsafe" in t], texts
    # the estimate is of a still vehicle at the surface pressure taken at start
    est = read_runlog(result.run_dir / RUNLOG_NAME).of_kind("estimate")
    assert abs(est[-1]["eta"][2]) < 0.02 and abs(est[-1]["eta"][3]) < math.radians(2.0)
    # setpoints carry the board time of the state they answer: increasing, close to the board clock
    from protocol.mavlink_codec import mavlink

    parser: Any = mavlink.MAVLink(None)  # parse_buffer: messages of any type
    stamps = [
        m.time_usec
        for r in read_tlog(result.run_dir / TLOG_NAME).records
        if r.name == "OAT_VECTOR_SETPOINT"
        for m in (parser.parse_buffer(r.raw) or [])
        if not m.flags
    ]
    assert stamps == sorted(stamps) and stamps[-1] > 0
    assert abs(stamps[-1] * 1e-6 - board._now_s) < 1.0
    # ... exactly: each is the time_boot_ms of a SCALED_IMU the board sent
    imu_usec = {
        m.time_boot_ms * 1000
        for r in read_tlog(result.run_dir / TLOG_NAME).records
        if r.name == "SCALED_IMU"
        for m in (parser.parse_buffer(r.raw) or [])
    }
    assert set(stamps) <= imu_usec


@pytest.mark.integration
def test_signed_link_runs_and_a_wrong_key_is_refused(vehicle: VehicleDescription, tmp_path: Path) -> None:
    key = write_key(tmp_path / "link.key")
    write_key(tmp_path / "wrong.key")
    with running_bench(vehicle, tmp_path, signing=SigningConfig(key=key)) as b:
        wrong = run_gcs(options(b, tmp_path, run_dir=tmp_path / "wrong", signing_key=tmp_path / "wrong.key",
                                heartbeat_timeout_s=1.5))  # fmt: skip
        assert wrong.exit_code == EXIT_ERROR and "signing key" in wrong.reason
        assert not b.armed_seen
        assert b.board.stats.codec.bad_signature > 0  # our frames, refused by the board
    with running_bench(vehicle, tmp_path, signing=SigningConfig(key=key)) as b:
        good = run_gcs(options(b, tmp_path, signing_key=tmp_path / "link.key", duration_s=1.0))
        assert good.exit_code == EXIT_OK, good.reason
        assert b.armed_seen and b.board.stats.setpoints_accepted >= 15
    assert good.summary["messages"]["rx"]["COMMAND_ACK"] >= 2
    signed = [r.info.signed for r in read_tlog(good.run_dir / TLOG_NAME).records]
    assert signed and all(signed)


@pytest.mark.integration
def test_no_heartbeat_is_a_clear_error(tmp_path: Path) -> None:
    name = f"gcs-silent-{next(_names)}"
    peer = open_link(f"memory:{name}")
    try:
        opts = GcsOptions(
            connect=f"memory:{name}", run_dir=tmp_path / "run", heartbeat_timeout_s=1.0, status=False
        )
        t0 = time.monotonic()
        result = run_gcs(opts)
    finally:
        peer.close()
    assert result.exit_code == EXIT_ERROR
    assert "no HEARTBEAT from system 1" in result.reason and "within 1 s" in result.reason
    assert time.monotonic() - t0 < 5.0
    assert (tmp_path / "run" / "summary.json").exists()
    assert read_runlog(tmp_path / "run" / RUNLOG_NAME).of_kind("event")[-1]["name"] == "run_end"


@pytest.mark.integration
def test_link_loss_mid_run_ends_with_logs(bench: Bench, tmp_path: Path) -> None:
    def silence() -> None:
        time.sleep(0.5)
        while not bench.armed_seen:
            time.sleep(0.05)
        time.sleep(0.3)
        bench.ticking.clear()  # the board stops answering (power loss, radio out of range)

    threading.Thread(target=silence, daemon=True).start()
    result = run_gcs(options(bench, tmp_path, duration_s=20.0))
    assert result.exit_code == EXIT_LINK_LOST, result.reason
    assert "link lost" in result.reason
    events = [r["name"] for r in read_runlog(result.run_dir / RUNLOG_NAME).of_kind("event")]
    assert events[-1] == "run_end" and "armed" in events
    assert result.summary["records"]["control"] > 0


def _drop_board_heartbeats(bench: Bench, after_armed_s: float, for_s: float) -> threading.Event:
    """From ``after_armed_s`` into the mission, the board's HEARTBEATs vanish for ``for_s`` (all else flows).

    The radio losing them, or a board whose heartbeat stopped (``for_s`` inf). Set when they resume.
    """
    board = bench.board
    send = board._send
    window: list[float] = []  # [start, end] on the monotonic clock, once armed
    resumed = threading.Event()

    def send_without_heartbeats(msgs: Any) -> None:
        items = msgs if isinstance(msgs, Sequence) else [msgs]
        if window and window[0] <= time.monotonic() < window[1]:
            items = [m for m in items if m.get_type() != "HEARTBEAT"]
        elif window and not resumed.is_set() and time.monotonic() >= window[1]:
            resumed.set()
        if items:
            send(items)

    def arm_window() -> None:
        while not bench.armed_seen:
            time.sleep(0.01)
        start = time.monotonic() + after_armed_s
        window[:] = [start, start + for_s]

    board._send = send_without_heartbeats  # type: ignore[method-assign]
    threading.Thread(target=arm_window, daemon=True).start()
    return resumed


@pytest.mark.integration
def test_lost_board_heartbeats_do_not_end_a_run_while_its_data_flows(bench: Bench, tmp_path: Path) -> None:
    """One or two beats lost in a row on the radio (a 2-3 s gap): the sensor stream shows the link is up."""
    resumed = _drop_board_heartbeats(bench, after_armed_s=0.3, for_s=1.6)
    result = run_gcs(options(bench, tmp_path, duration_s=4.5, link_timeout_s=1.5, heartbeat_loss_s=3.5))
    assert resumed.is_set()  # the gap was inside the mission
    assert result.exit_code == 0, result.reason
    assert result.reason == "completed"


@pytest.mark.integration
def test_a_board_whose_heartbeat_stops_ends_the_run_after_the_heartbeat_loss_limit(
    bench: Bench, tmp_path: Path
) -> None:
    """Data without heartbeats is a faulted board (mavlink.io): link lost after --heartbeat-loss."""
    _drop_board_heartbeats(bench, after_armed_s=0.3, for_s=math.inf)
    t0 = time.monotonic()
    result = run_gcs(options(bench, tmp_path, duration_s=20.0, link_timeout_s=1.0, heartbeat_loss_s=2.5))
    assert result.exit_code == EXIT_LINK_LOST, result.reason
    assert "no HEARTBEAT from the board" in result.reason and "limit 2.5 s" in result.reason
    assert time.monotonic() - t0 < 15.0  # long before the mission's end


@pytest.mark.integration
def test_a_board_that_disarms_itself_ends_the_run_with_its_reason(bench: Bench, tmp_path: Path) -> None:
    def sensors_fail() -> None:
        while not bench.armed_seen:
            time.sleep(0.02)
        time.sleep(0.4)
        bench.feeding.clear()  # the bus goes quiet: the board's sensor failsafe disarms it

    threading.Thread(target=sensors_fail, daemon=True).start()
    t0 = time.monotonic()
    result = run_gcs(options(bench, tmp_path, duration_s=20.0, link_timeout_s=6.0))
    assert result.exit_code == EXIT_ERROR, result.reason
    assert "board disarmed during the run" in result.reason
    assert "ailsafe" in result.reason or "isarm" in result.reason  # the board's own STATUSTEXT
    assert time.monotonic() - t0 < 15.0  # long before the 20 s mission or any link timeout


@pytest.mark.integration
def test_stop_request_commands_neutral_and_disarms(bench: Bench, tmp_path: Path) -> None:
    stop = threading.Event()

    def press_ctrl_c() -> None:
        while not bench.armed_seen:
            time.sleep(0.02)
        time.sleep(0.4)
        stop.set()

    threading.Thread(target=press_ctrl_c, daemon=True).start()
    result = run_gcs(options(bench, tmp_path, duration_s=20.0), stop=stop)
    assert result.exit_code == EXIT_INTERRUPTED
    time.sleep(0.1)
    assert not bench.board.armed
    assert bench.board.stats.setpoints_accepted > 0
    assert result.summary["messages"]["tx"]["COMMAND_LONG"] >= 2  # arm, then disarm


def _gcs_process_argv(connect: str, run_dir: Path) -> list[str]:
    """``oat-gcs`` as a process: 60 s of depth-orientation with PID against the (unsigned) bench board."""
    return [sys.executable, "-m", "groundstation.cli", "--connect", connect,
            "--mission", "depth-orientation", "--controller", "pid", "--duration", "60",
            "--run-dir", str(run_dir), "--no-status", "--no-signing"]  # fmt: skip


@pytest.mark.integration
@pytest.mark.slow
def test_kill_9_of_oat_gcs_mid_run_leaves_readable_logs_and_the_board_fails_safe(
    vehicle: VehicleDescription, tmp_path: Path
) -> None:
    """The real process over a real serial device (a pty null-modem), killed without warning."""
    run_dir = tmp_path / "run"
    with (
        VirtualNullModem(Impairments(baud=57600)) as modem,
        running_bench(vehicle, tmp_path, modem.path_a) as b,
    ):
        cmd = _gcs_process_argv(modem.path_b, run_dir)
        stderr = (tmp_path / "gcs.stderr").open("wb")
        proc = subprocess.Popen(
            cmd, stdout=subprocess.DEVNULL, stderr=stderr, env={**os.environ, "MAVLINK20": "1"}
        )
        try:
            deadline = time.monotonic() + 40.0
            while time.monotonic() < deadline and proc.poll() is None:
                log = run_dir / RUNLOG_NAME
                if log.exists() and len(read_runlog(log).of_kind("control")) >= 20:
                    break
                time.sleep(0.1)
            assert proc.poll() is None, (tmp_path / "gcs.stderr").read_text()
            assert b.board.armed
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
            killed_at = time.monotonic()
            while b.board.armed and time.monotonic() - killed_at < 5.0:
                time.sleep(0.05)
            # the board's failsafe (FS_GCS_TIMEOUT 1 s, or the setpoint timeout) disarmed it
            assert not b.board.armed
            assert time.monotonic() - killed_at < 3.0
        finally:
            if proc.poll() is None:
                proc.kill()
            stderr.close()
    assert proc.returncode == -signal.SIGKILL
    tlog = read_tlog(run_dir / TLOG_NAME)
    runlog = read_runlog(run_dir / RUNLOG_NAME)
    assert runlog.corrupt == 0 and len(runlog.of_kind("control")) >= 20
    names = {r.name for r in tlog.records}
    assert {"HEARTBEAT", "SCALED_IMU", "OAT_VECTOR_SETPOINT", "COMMAND_ACK"} <= names
    assert all(r.info.length == len(r.raw) for r in tlog.records)
    times = [r.wall_s for r in tlog.records]
    assert times == sorted(times)
    assert not (run_dir / "summary.json").exists()  # never reached: rebuilt from the files instead
    summary = build_summary(run_dir)
    assert summary["messages"]["tx"]["OAT_VECTOR_SETPOINT"] >= 20


@pytest.mark.integration
def test_lockstep_answers_every_control_tick_once(vehicle: VehicleDescription, tmp_path: Path) -> None:
    with running_bench(vehicle, tmp_path, lockstep=True) as b:
        # predict asked for: lockstep ignores it (the setpoint is applied at the tick it answers)
        result = run_gcs(options(b, tmp_path, lockstep=True, duration_s=1.5, predict=True))
        time.sleep(0.1)
        assert b.error is None, b.error
        assert not b.board.armed
    assert result.exit_code == EXIT_OK, result.reason
    allocation = read_runlog(result.run_dir / RUNLOG_NAME).of_kind("allocation")
    stamps = [r["time_usec"] for r in allocation]
    assert len(stamps) == 30
    # one setpoint per control tick of the plant's clock, none missed, none twice
    assert all(s % 50_000 == 0 for s in stamps)
    assert [b_ - a for a, b_ in itertools.pairwise(stamps)] == [50_000] * 29
    times = [r["t_s"] for r in allocation]
    assert times == pytest.approx([0.05 * k for k in range(30)])
    from protocol.mavlink_codec import mavlink

    parser: Any = mavlink.MAVLink(None)  # parse_buffer: messages of any type
    flags = [
        m.flags
        for r in read_tlog(result.run_dir / TLOG_NAME).records
        if r.name == "OAT_VECTOR_SETPOINT"
        for m in (parser.parse_buffer(r.raw) or [])
    ]
    assert flags and all(f & mavlink.OAT_SETPOINT_FLAGS_LOCKSTEP for f in flags)
    # the board held sample 0 until armed and repeated its telemetry meanwhile: seen once only,
    # and the first tick answered is plant time 0 (the mission starts where the plant stands)
    assert result.summary["resends_ignored"] > 0
    assert stamps[0] == 0
    # nothing on the wall clock steers a lockstep run: no TIMESYNC requests, no prediction
    assert "TIMESYNC" not in result.summary["messages"]["tx"]
    assert result.summary["predict_s"]["n"] == 0


@pytest.mark.integration
def test_lockstep_tracks_the_missions_reference_at_each_ticks_time(
    vehicle: VehicleDescription, tmp_path: Path
) -> None:
    """Lockstep takes the reference window before the wait (for the tick it expects next): every
    step's logged reference is the mission's at that step's own time (sway-pitch moves from t=0)."""
    from groundstation.controllers import make_controller
    from groundstation.missions import load_mission

    with running_bench(vehicle, tmp_path, lockstep=True) as b:
        result = run_gcs(options(b, tmp_path, lockstep=True, duration_s=1.5, mission="sway-pitch"))
        time.sleep(0.1)
        assert b.error is None, b.error
    assert result.exit_code == EXIT_OK, result.reason
    mission = load_mission("sway-pitch")
    horizon = make_controller("pid", vehicle, mission.dofs).horizon
    refs = read_runlog(result.run_dir / RUNLOG_NAME).of_kind("reference")
    assert len(refs) == 30
    for r in refs:
        want = mission.window(r["t_s"], horizon, 0.05)
        np.testing.assert_allclose(r["eta"], want.eta[0], atol=1e-12)
    assert len({round(r["eta"][1], 9) for r in refs}) > 20  # the reference moves: a shifted window shows


@pytest.mark.integration
@pytest.mark.parametrize("in_receive_thread", [True, False])
def test_realtime_steps_are_driven_by_the_imu_stream(
    bench: Bench, tmp_path: Path, in_receive_thread: bool
) -> None:
    """Event-driven: each control step answers a new SCALED_IMU, its arrival -> departure time logged
    (answered in the receive thread on arrival, or handed to the control thread)."""
    result = run_gcs(options(bench, tmp_path, duration_s=2.0, answer_in_receive_thread=in_receive_thread))
    assert result.exit_code == EXIT_OK, result.reason
    inline = result.summary["inline_steps"]
    assert (inline >= 30) if in_receive_thread else (inline == 0)
    controls = read_runlog(result.run_dir / RUNLOG_NAME).of_kind("control")
    answered = [r["rx_to_tx_us"] for r in controls if r.get("rx_to_tx_us") is not None]
    assert len(controls) >= 38
    # a step on the timer (no new sample) has no arrival to measure from; allow a few under load
    assert len(answered) >= len(controls) - 3 and result.summary["timer_ticks"] <= 3
    assert all(a > 0.0 for a in answered)
    stamps = [r["time_usec"] for r in read_runlog(result.run_dir / RUNLOG_NAME).of_kind("allocation")]
    assert len(set(stamps)) >= len(stamps) - 3  # each answers its own IMU sample
    assert result.summary["rx_to_tx_us"]["n"] == len(answered)


@pytest.mark.integration
def test_the_timer_keeps_the_control_rate_when_the_stream_stops(bench: Bench, tmp_path: Path) -> None:
    """The fallback: with the board silent mid-run, steps go on at the control rate until link loss."""

    def silence_board() -> None:
        deadline = time.monotonic() + 20.0
        while not bench.armed_seen and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(1.0)  # into the mission
        bench.ticking.clear()  # no SCALED_IMU, no heartbeat

    threading.Thread(target=silence_board, daemon=True).start()
    result = run_gcs(options(bench, tmp_path, duration_s=5.0, link_timeout_s=1.0))
    bench.ticking.set()
    assert result.exit_code == EXIT_LINK_LOST, result.reason
    assert result.summary["timer_ticks"] >= 10  # about 1 s of 20 Hz steps without a sample
    # each of those steps has no new sample: counted as stale; the first two of the silence get the
    # last two states carried on (--stale-step extrapolated), the rest the last state held
    # the last timer tick is the one that finds the sensor stream 1 s old and ends the run: no step
    stepped = result.summary["timer_ticks"] - 1
    assert result.summary["stale_steps"] >= stepped
    assert result.summary["extrapolated_steps"] >= 1
    assert result.summary["stale_periods"] >= stepped - 2


@pytest.mark.integration
@pytest.mark.slow
def test_ctrl_c_of_oat_gcs_commands_neutral_disarms_and_exits_130(
    vehicle: VehicleDescription, tmp_path: Path
) -> None:
    """SIGINT to the real process: it disarms the board itself (no failsafe needed) and writes everything."""
    run_dir = tmp_path / "run"
    with (
        VirtualNullModem(Impairments(baud=57600)) as modem,
        running_bench(vehicle, tmp_path, modem.path_a) as b,
    ):
        cmd = _gcs_process_argv(modem.path_b, run_dir)
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                env={**os.environ, "MAVLINK20": "1"})  # fmt: skip
        try:
            deadline = time.monotonic() + 40.0
            while time.monotonic() < deadline and proc.poll() is None:
                log = run_dir / RUNLOG_NAME
                if log.exists() and len(read_runlog(log).of_kind("control")) >= 10:
                    break
                time.sleep(0.1)
            assert proc.poll() is None and b.board.armed
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert not b.board.armed
    assert proc.returncode == EXIT_INTERRUPTED, err
    assert "interrupted" in err
    events = read_runlog(run_dir / RUNLOG_NAME).of_kind("event")
    assert events[-1]["name"] == "run_end" and events[-1]["exit_code"] == EXIT_INTERRUPTED
    # the GCS disarmed the board by command (ACKed), not left it to the failsafe
    from protocol.mavlink_codec import mavlink

    parser: Any = mavlink.MAVLink(None)  # parse_buffer: messages of any type
    msgs = [m for r in read_tlog(run_dir / TLOG_NAME).records for m in (parser.parse_buffer(r.raw) or [])]
    disarm = [i for i, m in enumerate(msgs) if m.get_type() == "COMMAND_LONG" and m.param1 == 0.0]
    assert disarm
    acks = [m for m in msgs[disarm[0] :] if m.get_type() == "COMMAND_ACK"]
    assert acks and acks[0].result == mavlink.MAV_RESULT_ACCEPTED
    neutral = [
        m
        for m in msgs
        if m.get_type() == "OAT_VECTOR_SETPOINT" and m.flags & mavlink.OAT_SETPOINT_FLAGS_NEUTRAL
    ]
    assert len(neutral) == 3
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["exit_code"] == EXIT_INTERRUPTED and summary["messages"]["tx"]["COMMAND_LONG"] >= 2


def test_clock_mapper_takes_the_least_delayed_packet_and_survives_a_reboot() -> None:
    m = ClockMapper(drift_s_per_s=0.0)
    rng = np.random.default_rng(1)
    offset = 1000.0
    for k in range(200):
        remote = 0.05 * k
        delay = 0.002 + rng.exponential(0.01)
        m.to_local(remote, remote + offset + delay)
    assert m.to_local(10.0, 10.0 + offset + 0.05) == pytest.approx(10.0 + offset, abs=0.004)
    assert m.to_remote(10.0 + offset) == pytest.approx(10.0, abs=0.004)
    m.to_local(0.0, 2000.0)  # the peer rebooted: its clock restarts at 0
    assert m.resets == 1
    assert m.to_local(0.1, 2000.1) == pytest.approx(2000.1)


def test_downlink_delay_is_the_median_board_offset_and_restarts_with_the_board() -> None:
    d = DownlinkDelay(window=5)
    assert d.board_arrival_s(1.0) is None and d.rtt_s() is None
    offset = 500.0  # board clock minus ours, plus the downlink
    for k, extra in enumerate([0.030, 0.031, 0.090, 0.029, 0.030]):  # one answer held up 60 ms
        d.add(10.0 + k, 10.0 + k + offset + extra, 10.0 + k + 2 * extra)
    assert d.board_arrival_s(20.0) == pytest.approx(20.0 + offset + 0.030)  # the median, not the mean
    assert d.rtt_s() == pytest.approx(0.060)
    d.add(16.0, 16.0 + offset + 0.03, 15.95)  # garbage: answered before it was sent (a foreign ts1)
    assert d.answers == 5
    d.add(20.0, 20.0 + offset + 0.7, 20.8)  # one answer held up 0.7 s: held back, not a restart
    assert d.resets == 0 and d.board_arrival_s(21.0) == pytest.approx(21.0 + offset + 0.030)
    d.add(21.0, 21.0 + offset + 0.030, 21.06)  # back at the median: the held one was an outlier
    assert d.outliers == 1 and d.board_arrival_s(22.0) == pytest.approx(22.0 + offset + 0.030)
    d.add(22.0, 0.2, 22.06)  # the board restarted: its clock began again (held back: alone so far)
    assert d.resets == 0 and d.board_arrival_s(23.0) == pytest.approx(23.0 + offset + 0.030)
    d.add(23.0, 1.2, 23.06)  # a second answer agreeing with it: the window starts afresh from both
    assert d.resets == 1 and d.board_arrival_s(24.0) == pytest.approx(24.0 + 0.2 - 22.0)


@pytest.mark.integration
def test_the_gcs_predicts_to_when_its_setpoint_takes_effect_measured_by_timesync(
    vehicle: VehicleDescription, tmp_path: Path
) -> None:
    """30 ms each way on a paced radio: the measured horizon covers both ways and the frames;
    the controller is given the predicted state, the logs keep the estimate and the reference at t."""
    latency_s, baud = 0.030, 57600
    with (
        VirtualNullModem(Impairments(baud=baud, latency_s=latency_s)) as modem,
        running_bench(vehicle, tmp_path, modem.path_a),
    ):
        result = run_gcs(GcsOptions(connect=modem.path_b, run_dir=tmp_path / "run",
                                    mission="depth-orientation", controller="pid", duration_s=2.0,
                                    heartbeat_timeout_s=5.0,
                                    ready_timeout_s=5.0, link_timeout_s=1.5, status=False,
                                    predict=True, timesync_interval_s=0.25))  # fmt: skip
    assert result.exit_code == EXIT_OK, result.reason
    s = result.summary
    assert s["timesync_answers"] >= 4 and s["messages"]["tx"]["TIMESYNC"] >= s["timesync_answers"]
    # sample -> setpoint handled at the board: both latencies at least, plus the IMU frame and the
    # setpoint frame (unsigned here) at 57600 baud; the answer itself is ~ms, and the IMU frame
    # queues behind the board's other streams on the uplink (measured: 11 ms above the floor). The
    # upper margin catches the setpoint frame counted twice (+10 ms more: 21 ms above the floor
    # before the request was stamped with its time on the line; review)
    frames_b = frame_bytes("SCALED_IMU", signed=False) + frame_bytes("OAT_VECTOR_SETPOINT", signed=False)
    floor_s = 2 * latency_s + frames_b * 10 / baud
    assert floor_s - 0.002 < s["predict_s"]["median"] < floor_s + 0.017, (floor_s, s["predict_s"])
    assert s["unpredicted_steps"] <= 2  # only before the first TIMESYNC answer, if at all
    assert s["stale_periods"] <= 2  # a paced clean radio loses no sample (one late may count)
    runlog = read_runlog(result.run_dir / RUNLOG_NAME)
    est = [r for r in runlog.of_kind("estimate") if r.get("predict_s") is not None]
    assert len(est) >= 30
    for r in est:
        assert r["predicted_eta"] != r["eta"]  # the controller's state is not the logged estimate
    refs = runlog.of_kind("reference")
    assert [r["t_s"] for r in refs] == pytest.approx([0.05 * k for k in range(len(refs))], abs=1e-9)


def test_waiting_for_an_ack_keeps_the_heartbeat_going(tmp_path: Path) -> None:
    """A lost COMMAND_ACK makes the GCS wait a whole timeout: its heartbeats must not stop meanwhile.

    (Found in the lossy-radio helix: the board's 1 s GCS failsafe fired during an arming retry.)
    """
    from groundstation.loop import GcsLink
    from groundstation.telemetry import TlogWriter
    from protocol.links import MemoryLink
    from protocol.mavlink_codec import MavCodec, MavEndpoint, mavlink

    gcs_end, board_end = MemoryLink.pair(f"hb-wait-{os.getpid()}")
    endpoint = MavEndpoint(gcs_end, MavCodec(255, 190))
    link = GcsLink(endpoint, TlogWriter(tmp_path / "t.tlog"), 1, lambda m, t: None)
    link.heartbeat_interval_s = 0.1
    link.start()
    board = MavCodec(1, 1)
    try:
        t0 = time.monotonic()
        with pytest.raises(Exception, match="COMMAND_ACK"):  # nobody answers: every try times out
            link.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1.0], timeout_s=0.3, retries=2)
        waited = time.monotonic() - t0
        beats: list[float] = []
        while data := board_end.recv(0.05):
            beats += [time.monotonic() for m in board.decode(data) if m.get_type() == "HEARTBEAT"]
        assert waited >= 0.6
        assert len(beats) >= 5, f"{len(beats)} heartbeats in {waited:.2f} s of waiting"
    finally:
        link.close()
        gcs_end.close()
        board_end.close()


@pytest.mark.integration
def test_the_gcs_keeps_beating_while_its_kernels_compile(
    bench: Bench, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A fresh clone compiles the numba kernels for 15-20 s before arming; oat-gcs waited for them
    without a HEARTBEAT and the board's GCS failsafe tripped ("Failsafe: GCS heartbeat lost")."""
    import groundstation.loop as loop

    def slow_compile() -> float:
        time.sleep(2.5)  # FS_GCS_TIMEOUT is 1 s (the board's default)
        return 2.5

    monkeypatch.setattr(loop, "compile_kernels", slow_compile)
    result = run_gcs(options(bench, tmp_path, duration_s=1.0, predict=False))
    assert result.exit_code == EXIT_OK, result.reason
    events = read_runlog(result.run_dir / RUNLOG_NAME).of_kind("event")
    assert any(e["name"] == "kernels_ready" and e["wall_s_taken"] == 2.5 for e in events)
    texts = [e["text"] for e in events if e["name"] == "statustext"]
    # (the bench's board may report the GCS lost before our first HEARTBEAT: after it clears, never)
    cleared = next((i for i, t in enumerate(texts) if t == "Failsafe cleared: GCS heartbeat lost"), -1)
    assert "Failsafe: GCS heartbeat lost" not in texts[cleared + 1 :], texts


def test_a_long_statustext_in_chunks_is_put_back_together(tmp_path: Path) -> None:
    """The board splits a text over 50 characters into MAVLink 2 chunks (firmware_sim.telemetry.
    statustext); the GCS reports the whole text once, not its first 50 characters."""
    from firmware_sim.telemetry import statustext
    from groundstation.loop import GcsLink
    from groundstation.telemetry import TlogWriter
    from protocol.links import MemoryLink
    from protocol.mavlink_codec import MavCodec, MavEndpoint

    gcs_end, board_end = MemoryLink.pair(f"text-chunks-{os.getpid()}")
    seen: list[tuple[int, str]] = []
    link = GcsLink(MavEndpoint(gcs_end, MavCodec(255, 190)), TlogWriter(tmp_path / "t.tlog"), 1,
                   lambda m, t: None, on_text=lambda sev, text: seen.append((sev, text)))  # fmt: skip
    link.start()
    board, other = MavCodec(1, 1), MavCodec(1, 2)  # the board and another component of it
    long_text = "PARAM_SET refused: WATER_DENSITY value nan is not finite (must be 900..1100 kg/m^3)"
    exactly_100 = "x" * 100  # its last chunk fills the field: the board sends an empty one after it
    again = statustext(4, long_text)  # the same text (and id) again, its second chunk lost
    mine, theirs = statustext(4, "a" * 60), statustext(6, "b" * 70)  # interleaved, same id or not
    frames = [board.encode(m) for t in (long_text, "short one", exactly_100) for m in statustext(4, t)]
    frames += [board.encode(again[0])]
    frames += [board.encode(mine[0]), other.encode(theirs[0]), board.encode(mine[1]), other.encode(theirs[1])]
    frames += [board.encode(m) for m in statustext(4, long_text)]
    frames += [board.encode(statustext(2, "c" * 80)[0])]  # its last chunk never comes
    expected = [(4, long_text), (4, "short one"), (4, exactly_100), (4, "a" * 60), (6, "b" * 70),
                (4, long_text[:50] + " [...]"), (4, long_text)]  # fmt: skip
    try:
        for frame in frames:
            board_end.send(frame)
        deadline = time.monotonic() + 5.0
        while len(seen) < len(expected) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert seen == expected
    finally:
        link.close()
        gcs_end.close()
        board_end.close()
    assert seen[-1] == (2, "c" * 50 + " [...]")  # reported at close, marked incomplete
    assert link.texts == seen


@pytest.mark.integration
def test_one_late_sample_does_not_lock_the_steps_half_a_period_late(
    bench: Bench, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A sample held up 30 ms (then the next on time) must not leave every later step answering
    the previous period's sample at the window's start (the old wake rule: ~27 ms late each)."""
    import groundstation.loop as loop

    original = loop._Run.on_sensor
    seen = {"imu": 0}

    def one_late(self: Any, msg: Any, t_s: float) -> None:
        if msg.get_type() == "SCALED_IMU" and self.t0_local is not None:
            seen["imu"] += 1
            if seen["imu"] == 10:
                time.sleep(0.03)  # the receive thread held up: this sample and the next arrive together
        original(self, msg, t_s)

    monkeypatch.setattr(loop._Run, "on_sensor", one_late)
    result = run_gcs(options(bench, tmp_path, duration_s=3.0))
    assert result.exit_code == EXIT_OK, result.reason
    controls = read_runlog(result.run_dir / RUNLOG_NAME).of_kind("control")
    waits = [r["rx_to_step_us"] for r in controls if r.get("rx_to_step_us") is not None]
    assert seen["imu"] > 20 and len(waits) >= 40
    # a step answering its own period's sample starts on its arrival; half a period (25 ms) late
    # means it answered the sample before. The bound is a quarter period, far from both: only
    # the held-up sample itself (and at most one stall of a busy machine) may exceed it.
    late = [round(w / 1e3, 1) for w in waits if w > 0.25 * 0.05 * 1e6]
    assert len(late) <= 2, late


@pytest.mark.integration
def test_an_error_in_a_step_answered_by_the_receive_thread_ends_the_run(
    bench: Bench, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The receive thread answers most steps: an error there must end the run as one in the control
    thread does (exit code, reason, neutral + disarm, logs), not vanish into the receive loop."""
    import groundstation.controllers as controllers
    from groundstation.errors import GcsError

    make = controllers.make_controller
    calls = {"n": 0}

    def failing(*args: Any, **kwargs: Any) -> Any:
        ctrl = make(*args, **kwargs)
        step = ctrl.step

        def step_then_fail(*a: Any, **k: Any) -> Any:
            calls["n"] += 1
            if calls["n"] == 12:  # the warm-up is call 1: mission step 10
                raise GcsError("controller failed on purpose")
            return step(*a, **k)

        ctrl.step = step_then_fail  # type: ignore[method-assign]
        return ctrl

    monkeypatch.setattr(controllers, "make_controller", failing)
    result = run_gcs(options(bench, tmp_path, duration_s=3.0))
    assert result.exit_code == EXIT_ERROR and "controller failed on purpose" in result.reason
    assert result.summary["inline_steps"] >= 5  # the failing step was (most likely) one of those
    events = [e["name"] for e in read_runlog(result.run_dir / RUNLOG_NAME).of_kind("event")]
    assert events[-1] == "run_end"
    assert not bench.board.armed  # the safe stop disarmed it


@pytest.mark.integration
@pytest.mark.parametrize("skip", [True, False])
def test_the_controller_is_told_which_periods_were_slew_limited(
    vehicle: VehicleDescription, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, skip: bool
) -> None:
    """``observe_applied(wrench, slew_limited)`` (CascadeMPC's adaptive law skips slew-limited periods):
    with ``skip_slew_limited`` the loop passes the allocation's flag with every delivered wrench, as the
    offline runner; by default it passes False (measured worse over the wire: GcsOptions). The flag is
    logged in every allocation record either way.
    """
    import groundstation.controllers as controllers

    seen: list[tuple[np.ndarray, bool]] = []
    make = controllers.make_controller

    def recording(*args: Any, **kwargs: Any) -> Any:
        ctrl = make(*args, **kwargs)
        inner = ctrl.observe_applied

        def observe(wrench: Any, slew_limited: bool = False) -> None:
            seen.append((np.array(wrench, dtype=np.float64), bool(slew_limited)))
            inner(wrench, slew_limited)

        ctrl.observe_applied = observe  # type: ignore[method-assign]
        return ctrl

    monkeypatch.setattr(controllers, "make_controller", recording)
    with running_bench(vehicle, tmp_path, lockstep=True) as b:
        opts = options(b, tmp_path, lockstep=True, duration_s=1.5, controller="ffampc", mission="sway-pitch",
                       skip_slew_limited=skip)  # fmt: skip
        result = run_gcs(opts)
        time.sleep(0.1)
        assert b.error is None, b.error
    assert result.exit_code == EXIT_OK, result.reason
    allocation = read_runlog(result.run_dir / RUNLOG_NAME).of_kind("allocation")
    assert len(seen) == len(allocation) == 30
    flags = [r["slew_limited"] for r in allocation]
    # the servos start at 0 rad and must tilt for sway and pitch: the first periods are slew-limited
    assert any(flags) and not all(flags)
    assert [s for _, s in seen] == (flags if skip else [False] * len(flags))
    for (wrench, _), r in zip(seen, allocation, strict=True):
        np.testing.assert_allclose(wrench, r["wrench"])


def test_lockstep_wait_sees_a_sample_recorded_before_it_began(tmp_path: Path) -> None:
    """A sample the receive thread recorded between the control thread's look and its wait is seen
    at once. The wait used to begin with a bare ``Condition.wait``: the notification had gone, so it
    slept its whole timeout (50 ms per step on a loaded machine; here the timeout is 10 s)."""
    from pymavlink.dialects.v20 import common as mavlink

    from groundstation.loop import _IMU_TYPES, _Run

    options = GcsOptions(
        connect="unused", run_dir=tmp_path / "gcs", mission="depth-orientation", lockstep=True
    )
    run = _Run(options, threading.Event(), time.monotonic)
    try:
        seen = run._ls_newest(_IMU_TYPES)  # the control thread's look: nothing yet
        assert seen is None
        msg = mavlink.MAVLink_scaled_imu_message(50, 0, 0, -1000, 0, 0, 0, 0, 0, 0)
        run.on_sensor(msg, 0.05)  # the receive thread: recorded and notified before the wait starts
        start = time.monotonic()
        run._ls_wait_newer(_IMU_TYPES, seen, timeout_s=10.0)
        assert time.monotonic() - start < 5.0
        # and with nothing newer it does wait (until its timeout)
        start = time.monotonic()
        run._ls_wait_newer(_IMU_TYPES, 0.05, timeout_s=0.2)
        assert time.monotonic() - start >= 0.19
    finally:
        run.capture.close()


@pytest.mark.parametrize(
    ("without", "estimator"),
    [
        # an older board (no INS_ACC_MEAN / INS_RATE_HZ): SCALED_IMU taken as the newest sample
        ({"INS_ACC_MEAN": 0.0, "INS_RATE_HZ": 100.0}, {"accel_interval_mean": False, "accel_mean_of": 1.0}),
        # a board from before BARO_MEAN: SCALED_PRESSURE taken as the newest sample, the IMU mean kept
        # (its BARO_RATE_HZ is not asked for: of no use without the mean, and no wait for a reply)
        ({"BARO_MEAN": 0.0}, {"pressure_mean_of": 1.0, "accel_mean_of": 5.0}),
    ],
    ids=["imu", "pressure"],
)
def test_a_board_without_the_decimation_parameters_is_taken_as_sending_point_samples(
    vehicle: VehicleDescription, tmp_path: Path, without: dict[str, float], estimator: dict[str, object]
) -> None:
    """A warning and a logged event for each parameter missing, not a refusal; the estimator takes the
    stream as the newest sample with one sample's noise."""
    gone = (*without, "BARO_RATE_HZ") if "BARO_MEAN" in without else tuple(without)
    with running_bench(vehicle, tmp_path, without_params=gone) as bench:
        result = run_gcs(options(bench, tmp_path, command_timeout_s=0.3, predict=False))
    assert result.exit_code == EXIT_OK, result.reason
    events = read_runlog(result.run_dir / RUNLOG_NAME).of_kind("event")
    missing = {e["param"]: e["assumed"] for e in events if e["name"] == "param_missing"}
    assert missing == without
    config = next(e for e in events if e["name"] == "estimator_config")
    assert {k: config[k] for k in estimator} == estimator


@pytest.mark.parametrize("stream", ["SR0_RAW_SENS", "SR0_PRESSURE"])
def test_a_sensor_stream_switched_off_by_param_is_refused_with_its_name(
    bench: Bench, tmp_path: Path, stream: str
) -> None:
    result = run_gcs(options(bench, tmp_path, params={stream: 0.0}, predict=False))
    assert result.exit_code != EXIT_OK
    assert stream in result.reason, result.reason


def test_an_unknown_controller_tuning_is_refused(tmp_path: Path) -> None:
    from groundstation.errors import GcsError

    with pytest.raises(GcsError, match="tuning must be one of estimated-state, true-state"):
        GcsOptions(connect="/dev/null", run_dir=tmp_path, tuning="estimated")


def test_a_step_without_a_new_sample_gets_the_last_two_states_carried_on_for_two_steps_at_most() -> None:
    from groundstation.control_types import VehicleState
    from groundstation.loop import StaleSteps

    def st(t: float, x: float, yaw: float, u: float) -> VehicleState:
        eta = np.array([x, 0.0, 1.0, 0.0, 0.0, yaw])
        return VehicleState(t_s=t, eta=eta, nu=np.array([u, 0.0, 0.0, 0.0, 0.0, 0.5]))

    s = StaleSteps(0.05, extrapolate=True)
    a, b = st(0.00, 0.0, 3.10, 0.10), st(0.05, 0.01, 3.13, 0.12)
    assert s.state_for_step(0.00, a) is a and s.state_for_step(0.05, b) is b  # fresh: as given
    c = s.state_for_step(0.05, b)  # no sample since the step before: one period on
    assert c.t_s == pytest.approx(0.10)
    assert c.eta[0] == pytest.approx(0.02) and c.nu[0] == pytest.approx(0.14)
    assert c.eta[5] == pytest.approx(3.16 - 2.0 * math.pi)  # through +-pi, wrapped
    d = s.state_for_step(0.05, b)  # again: on from (b, c)
    assert d.eta[0] == pytest.approx(0.03) and d.nu[0] == pytest.approx(0.16)
    assert s.state_for_step(0.05, b) is b  # a third in a row: held
    assert (s.stale_steps, s.extrapolated_steps) == (3, 2)
    e = st(0.20, 0.04, 3.0, 0.2)
    assert s.state_for_step(0.20, e) is e  # a sample again: as given, the run of stale steps over
    assert s.state_for_step(0.20, e).eta[0] == pytest.approx(0.04 + 0.03)  # on from (b held, e)

    held = StaleSteps(0.05, extrapolate=False)
    held.state_for_step(0.0, a)
    held.state_for_step(0.05, b)
    assert held.state_for_step(0.05, b) is b and (held.stale_steps, held.extrapolated_steps) == (1, 0)


def test_an_unknown_stale_step_mode_is_refused(tmp_path: Path) -> None:
    from groundstation.errors import GcsError

    with pytest.raises(GcsError, match="--stale-step must be 'held' or 'extrapolated'"):
        GcsOptions(connect="/dev/null", run_dir=tmp_path, stale_step="predicted")
