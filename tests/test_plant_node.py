"""The plant on the vehicle bus: rates, lockstep, determinism, timeouts, bad input, camera fixes."""

from __future__ import annotations

import dataclasses
import io
import itertools
import json
import math
import os
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator

import can
import numpy as np
import orjson
import pytest

from hil.plant import Plant, PlantConfig
from hil.plant_node import (
    LockstepTimeoutError,
    PlantNode,
    PlantNodeConfig,
    PlantNodeConfigError,
    _numpy_value,
)
from hil.vlink import DirectPty, Impairments, VirtualNullModem
from protocol.canbus import (
    ActuatorCommand,
    BufferedSerialBus,
    CanNode,
    EscStatus,
    MagneticField,
    NodeStatus,
    RawImu,
    Received,
    StaticPressure,
    StaticTemperature,
    open_bus,
)
from protocol.links import UdpLink
from protocol.mavlink_codec import MavCodec
from protocol.vehicle import VehicleDescription

CommandFor = Callable[[int], ActuatorCommand | None]


class Board:
    """A test peer on a real bus: records every transfer and answers each RawImu (same transfer id)."""

    def __init__(
        self, bus: can.BusABC, node_id: int, command_for: CommandFor | None, delay_s: float = 0.0
    ) -> None:
        self.node = CanNode(bus, node_id)
        self.command_for = command_for
        self.delay_s = delay_s
        self.received: list[Received] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Board:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def of(self, kind: type) -> list[Received]:
        return [r for r in self.received if isinstance(r.message, kind)]

    def _run(self) -> None:
        while True:
            got = self.node.recv_transfer(0.05)
            if got is None:
                if self._stop.is_set():
                    return  # stopped and drained: nothing came for 50 ms
                continue
            self.received.append(got)
            if isinstance(got.message, RawImu) and self.command_for is not None:
                k = round(got.message.timestamp_usec / 10_000)
                command = self.command_for(k)
                if command is None:  # this board has stopped answering
                    continue
                if self.delay_s:
                    time.sleep(self.delay_s)
                self.node.send(command, transfer_id=got.transfer_id)


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """Two ends of a fresh python-can virtual bus."""
    channel = f"plant-{uuid.uuid4().hex[:8]}"
    a = open_bus(f"virtual:{channel}")
    b = open_bus(f"virtual:{channel}")
    yield a, b
    a.shutdown()
    b.shutdown()


def _command(vehicle: VehicleDescription, k: int) -> ActuatorCommand:
    """A command that changes every step (integers: exact through the float16 of ArrayCommand)."""
    esc = [1550 + (k * 7 + 40 * i) % 300 for i in range(4)]
    servo = [1300 + (k * 11 + 90 * i) % 400 for i in range(4)]
    return ActuatorCommand.for_thrusters(vehicle, esc, servo)


def test_lockstep_publishes_every_stream_at_its_rate(vehicle: VehicleDescription, buses) -> None:
    plant_bus, board_bus = buses
    node = PlantNode(vehicle, plant_bus, PlantNodeConfig(lockstep=True), seed=1)
    with Board(board_bus, vehicle.can_node_ids["board"], lambda k: _command(vehicle, k)) as board:
        stats = node.run(1.0)
    assert stats.plant_steps == 1000 and stats.lockstep_steps == 100
    imu = board.of(RawImu)
    assert [r.message.timestamp_usec for r in imu] == [10_000 * k for k in range(100)]
    assert [r.transfer_id for r in imu] == [k % 32 for k in range(100)]
    assert all(r.source_node_id == vehicle.can_node_ids["imu"] for r in imu)
    assert len(board.of(StaticPressure)) == len(board.of(StaticTemperature)) == 50
    assert len(board.of(MagneticField)) == 50
    esc = board.of(EscStatus)
    assert len(esc) == 10 * 4 and {r.message.esc_index for r in esc} == {0, 1, 2, 3}
    status = board.of(NodeStatus)
    assert sorted(r.source_node_id for r in status) == sorted(
        vehicle.can_node_ids[n] for n in ("actuator", "imu", "baro", "mag")
    )
    assert stats.commands_applied == 100 and stats.unanswering_commands == 0
    # At rest and level the accelerometer reads about -g on z (specific force).
    az = np.array([r.message.accel_m_s2[2] for r in imu[:5]])
    assert np.all(np.abs(az + vehicle.gravity_m_s2) < 0.2)


def test_lockstep_equals_the_offline_plant_bit_for_bit(vehicle: VehicleDescription, buses) -> None:
    plant_bus, board_bus = buses
    log = io.StringIO()
    node = PlantNode(vehicle, plant_bus, PlantNodeConfig(lockstep=True), seed=2, truth_log=log)
    with Board(board_bus, vehicle.can_node_ids["board"], lambda k: _command(vehicle, k)):
        node.run(0.5)
    offline = Plant(vehicle, PlantConfig(dt_s=0.001, seed=2))
    for k in range(50):
        esc, servo = _command(vehicle, k).thruster_pwm(vehicle)
        offline.step(esc, servo, 10)
    assert np.array_equal(node.plant.state.position_m, offline.state.position_m)
    assert np.array_equal(node.plant.state.nu, offline.state.nu)
    assert np.any(offline.state.nu != 0.0)
    records = [json.loads(line) for line in log.getvalue().splitlines()]
    assert [r["k"] for r in records] == list(range(50))
    assert records[3]["t_s"] == pytest.approx(0.03)
    # The PWM logged at sample k is the command held over the period that ended there.
    assert records[3]["esc_pwm_us"] == list(_command(vehicle, 2).thruster_pwm(vehicle)[0])


def test_truth_records_take_numpy_values_and_refuse_other_objects() -> None:
    # The truth log is written by orjson, which takes no numpy value itself; json took a float64 as
    # a float, so a numpy time or array in a record must still be written, as plain numbers.
    record = {"k": np.int64(3), "t_s": np.float64(0.03), "nu": np.array([0.5, math.nan], dtype=np.float32)}
    line = orjson.dumps(record, default=_numpy_value)
    assert json.loads(line) == {"k": 3, "t_s": 0.03, "nu": [0.5, None]}
    with pytest.raises(TypeError, match="set"):  # orjson.JSONEncodeError names the type
        orjson.dumps({"x": {1, 2}}, default=_numpy_value)


def _lockstep_run(vehicle: VehicleDescription, seed: int) -> tuple[str, list[tuple]]:
    channel = f"det-{uuid.uuid4().hex[:8]}"
    plant_bus, board_bus = open_bus(f"virtual:{channel}"), open_bus(f"virtual:{channel}")
    log = io.StringIO()
    try:
        node = PlantNode(vehicle, plant_bus, PlantNodeConfig(lockstep=True), seed=seed, truth_log=log)
        with Board(board_bus, vehicle.can_node_ids["board"], lambda k: _command(vehicle, k)) as board:
            node.run(0.3)
        samples = [
            (type(r.message).__name__, r.source_node_id, r.transfer_id, r.message) for r in board.received
        ]
    finally:
        plant_bus.shutdown()
        board_bus.shutdown()
    return log.getvalue(), samples


def test_same_seed_same_run(vehicle: VehicleDescription) -> None:
    log_a, samples_a = _lockstep_run(vehicle, 7)
    log_b, samples_b = _lockstep_run(vehicle, 7)
    _, samples_c = _lockstep_run(vehicle, 8)
    assert log_a == log_b
    assert samples_a == samples_b
    imu_a = [s for s in samples_a if s[0] == "RawImu"]
    imu_c = [s for s in samples_c if s[0] == "RawImu"]
    assert len(imu_a) == len(imu_c) == 30
    assert imu_a != imu_c  # the noise follows the seed


def test_silent_board_is_a_clear_error_not_a_hang(vehicle: VehicleDescription, buses) -> None:
    plant_bus, _ = buses
    config = PlantNodeConfig(lockstep=True, lockstep_timeout_s=0.3, lockstep_start_timeout_s=None)
    node = PlantNode(vehicle, plant_bus, config)
    t0 = time.monotonic()
    with pytest.raises(LockstepTimeoutError, match=r"step 0 .*board \(CAN node 10\)") as info:
        node.run(1.0)
    elapsed_s = time.monotonic() - t0
    assert 0.3 <= elapsed_s < 2.0
    assert info.value.waited_s >= 0.3
    assert node.stats().plant_steps == 0  # never integrated past the unanswered sample


def test_the_first_answer_may_take_the_start_timeout(vehicle: VehicleDescription, buses) -> None:
    plant_bus, board_bus = buses
    config = PlantNodeConfig(lockstep=True, lockstep_timeout_s=0.2, lockstep_start_timeout_s=5.0)
    node = PlantNode(vehicle, plant_bus, config)
    slow_start = Board(board_bus, vehicle.can_node_ids["board"], lambda k: _command(vehicle, k), delay_s=0.0)
    timer = threading.Timer(0.5, slow_start.__enter__)  # the board comes up 0.5 s late
    timer.start()
    t0 = time.monotonic()
    try:
        stats = node.run(0.1)
    finally:
        timer.join()
        slow_start.__exit__()
    assert time.monotonic() - t0 >= 0.5  # longer than lockstep_timeout_s, and no error
    assert stats.lockstep_steps == 10


def test_board_that_stops_answering_mid_run(vehicle: VehicleDescription, buses) -> None:
    plant_bus, board_bus = buses
    node = PlantNode(vehicle, plant_bus, PlantNodeConfig(lockstep=True, lockstep_timeout_s=0.3))

    def command_for(k: int) -> ActuatorCommand | None:
        return _command(vehicle, k) if k < 20 else None

    with Board(board_bus, vehicle.can_node_ids["board"], command_for):
        with pytest.raises(LockstepTimeoutError, match="step 20"):
            node.run(1.0)
    assert node.stats().plant_steps == 200


def test_a_command_that_does_not_answer_does_not_release_the_step(vehicle: VehicleDescription, buses) -> None:
    plant_bus, board_bus = buses
    node = PlantNode(vehicle, plant_bus, PlantNodeConfig(lockstep=True, lockstep_timeout_s=3.0))
    board = CanNode(board_bus, vehicle.can_node_ids["board"])
    result: dict[str, float] = {}

    def step() -> None:
        t0 = time.monotonic()
        node.step_lockstep()
        result["elapsed_s"] = time.monotonic() - t0

    t = threading.Thread(target=step)
    t.start()
    time.sleep(0.05)
    board.send(_command(vehicle, 0), transfer_id=5)  # not the answer to step 0 (transfer id 0)
    time.sleep(0.25)
    assert t.is_alive() and node.stats().plant_steps == 0
    board.send(_command(vehicle, 0), transfer_id=0)
    t.join(5.0)
    assert result["elapsed_s"] >= 0.3
    s = node.stats()
    assert s.plant_steps == 10 and s.unanswering_commands == 1 and s.commands_applied == 2


def test_a_sample_sent_before_the_board_listened_is_sent_again(vehicle: VehicleDescription) -> None:
    channel = f"late-{uuid.uuid4().hex[:8]}"
    plant_bus = open_bus(f"virtual:{channel}")
    node = PlantNode(
        vehicle, plant_bus, PlantNodeConfig(lockstep=True, lockstep_timeout_s=5.0, lockstep_resend_s=0.2)
    )
    result: dict[str, object] = {}
    t = threading.Thread(target=lambda: result.setdefault("stats", node.run(0.1)))
    t.start()
    time.sleep(0.3)  # step 0's sample went out to nobody (a virtual bus keeps nothing for late joiners)
    board_bus = open_bus(f"virtual:{channel}")
    try:
        with Board(board_bus, vehicle.can_node_ids["board"], lambda k: _command(vehicle, k)) as board:
            t.join(10.0)
    finally:
        plant_bus.shutdown()
        board_bus.shutdown()
    stats = result["stats"]
    assert stats.lockstep_steps == 10 and stats.samples_resent >= 1
    first = board.of(RawImu)[0].message
    assert first.timestamp_usec == 0  # the resent sample is step 0's
    # the whole step is resent, the IMU last, with the values of the original (no new noise):
    # a board holding step 0 until the GCS arms needs its pressure and field too
    kinds = [type(r.message) for r in board.received]
    assert kinds.index(StaticPressure) < kinds.index(MagneticField) < kinds.index(RawImu)


def test_resends_repeat_the_step_unchanged(vehicle: VehicleDescription) -> None:
    """Every resend of an unanswered step carries the same samples as the original (same noise)."""
    channel = f"rs-{uuid.uuid4().hex[:8]}"
    plant_bus = open_bus(f"virtual:{channel}")
    board_bus = open_bus(f"virtual:{channel}")
    config = PlantNodeConfig(lockstep=True, lockstep_timeout_s=0.65, lockstep_start_timeout_s=None,
                             lockstep_resend_s=0.2)  # fmt: skip
    node = PlantNode(vehicle, plant_bus, config, seed=4)
    peer = CanNode(board_bus, vehicle.can_node_ids["board"])
    try:
        with pytest.raises(LockstepTimeoutError):
            node.run(1.0)  # nobody answers: step 0 is sent, then resent about three times
        got = []
        while (r := peer.recv_transfer(0.0)) is not None:
            got.append(r.message)
    finally:
        plant_bus.shutdown()
        board_bus.shutdown()
    imus = [m for m in got if isinstance(m, RawImu)]
    pressures = [m for m in got if isinstance(m, StaticPressure)]
    fields = [m for m in got if isinstance(m, MagneticField)]
    assert len(imus) >= 3 and node.stats().samples_resent == len(imus) - 1
    assert len(pressures) == len(imus) and len(fields) == len(imus)
    assert len(set(imus)) == 1 and len(set(pressures)) == 1 and len(set(fields)) == 1
    assert node.stats().plant_steps == 0  # never integrated past the unanswered step


def test_foreign_commands_and_garbage_are_counted_and_ignored(vehicle: VehicleDescription, buses) -> None:
    plant_bus, board_bus = buses
    node = PlantNode(vehicle, plant_bus, PlantNodeConfig(lockstep=True), seed=3)
    intruder = CanNode(board_bus, 99)
    rng = np.random.default_rng(4)
    full = ActuatorCommand.for_thrusters(vehicle, [1900] * 4, [2500] * 4)
    for _ in range(3):
        intruder.send(full)
    for _ in range(200):
        board_bus.send(
            can.Message(
                arbitration_id=int(rng.integers(0, 1 << 29)),
                data=rng.integers(0, 256, int(rng.integers(0, 9)), dtype=np.uint8).tobytes(),
                is_extended_id=bool(rng.integers(0, 2)),
            )
        )
    neutral = ActuatorCommand.for_thrusters(vehicle, [1500] * 4, [1500] * 4)
    with Board(board_bus, vehicle.can_node_ids["board"], lambda k: neutral):
        stats = node.run(0.2)
    assert stats.foreign_commands == 3
    assert stats.bus.dropped > 0
    assert stats.lockstep_steps == 20
    assert np.all(node.plant.state.thrust_n == 0.0)  # the intruder's full thrust was never applied


def test_realtime_follows_the_wall_clock_and_applies_commands(vehicle: VehicleDescription, buses) -> None:
    plant_bus, board_bus = buses
    node = PlantNode(vehicle, plant_bus, PlantNodeConfig(lockstep=False, command_timeout_s=0.0), seed=5)
    board = CanNode(board_bus, vehicle.can_node_ids["board"])
    forward = ActuatorCommand.for_thrusters(vehicle, [1800] * 4, [1500] * 4)
    received: list[Received] = []
    done = threading.Event()

    def peer() -> None:
        sent = False
        while not done.is_set():
            got = board.recv_transfer(0.02)
            if got is not None:
                received.append(got)
            if not sent and len(received) > 10:
                board.send(forward)  # asynchronously, as a real-time board does
                sent = True

    t = threading.Thread(target=peer)
    t.start()
    t0 = time.monotonic()
    stats = node.run(0.6)
    elapsed_s = time.monotonic() - t0
    done.set()
    t.join()
    assert elapsed_s >= 0.6 - 0.011  # the first samples go out at t = 0
    assert stats.lockstep_steps == 60
    assert stats.published["imu"] + stats.skipped_events == 60  # a stall on a busy machine skips
    assert stats.commands_applied == 1
    assert np.all(node.plant.state.thrust_n > 0.0)
    assert math.isfinite(stats.max_lateness_s)  # lateness is measured (a stall would show here)
    assert sum(isinstance(r.message, RawImu) for r in received) >= stats.published["imu"] - 3


def test_realtime_escs_go_neutral_when_the_board_falls_silent(vehicle: VehicleDescription, buses) -> None:
    plant_bus, board_bus = buses
    node = PlantNode(vehicle, plant_bus, PlantNodeConfig(lockstep=False, command_timeout_s=0.2), seed=5)
    board = CanNode(board_bus, vehicle.can_node_ids["board"])
    board.send(ActuatorCommand.for_thrusters(vehicle, [1800] * 4, [2000] * 4))  # then silence
    stats = node.run(0.6)
    assert stats.commands_applied == 1 and stats.command_timeouts == 1
    # ESC lag 0.05 s: 0.3 s after going neutral the thrust is gone; the servos held their angle.
    assert np.all(np.abs(node.plant.state.thrust_n) < 0.01)
    assert np.all(node.plant.state.angle_rad > 0.5)


def test_out_of_range_pwm_is_clamped_and_counted(vehicle: VehicleDescription, buses) -> None:
    plant_bus, board_bus = buses
    node = PlantNode(vehicle, plant_bus, PlantNodeConfig(lockstep=True), seed=5)
    wild = ActuatorCommand.for_thrusters(vehicle, [3000, 0, 1900, 1100], [9000, 10, 1500, 1500])
    with Board(board_bus, vehicle.can_node_ids["board"], lambda k: wild):
        stats = node.run(0.3)
    assert stats.pwm_clamped > 0
    f = node.plant.state.thrust_n
    assert np.all(f <= vehicle.esc.thrust_n[-1] + 1e-9) and np.all(f >= vehicle.esc.thrust_n[0] - 1e-9)
    assert np.all(np.abs(node.plant.state.angle_rad) <= vehicle.angle_max_rad + 1e-9)


def test_realtime_catches_up_after_a_stall_without_a_burst(vehicle: VehicleDescription, buses) -> None:
    plant_bus, _ = buses
    t_start = time.monotonic()

    def clock() -> float:  # the wall clock, jumping 0.3 s ahead 0.1 s in (a stalled process)
        now = time.monotonic()
        return now + (0.3 if now - t_start > 0.1 else 0.0)

    node = PlantNode(vehicle, plant_bus, PlantNodeConfig(lockstep=False), clock=clock)
    stats = node.run(0.6)
    assert stats.plant_steps == 600  # every physics step integrated
    assert stats.skipped_events >= 25  # about 0.3 s of 10 ms events not published
    assert stats.published["imu"] + stats.skipped_events == 60
    assert stats.late_events >= 1 and stats.max_lateness_s >= 0.25


def test_camera_fixes_over_udp_at_20_hz(vehicle: VehicleDescription, buses) -> None:
    plant_bus, board_bus = buses
    gcs = UdpLink("127.0.0.1", 0, listen=True)
    host, port = gcs.address
    from protocol.links import open_link

    vision = open_link(f"udpout:{host}:{port}")
    log = io.StringIO()
    node = PlantNode(vehicle, plant_bus, PlantNodeConfig(lockstep=True), seed=6, vision=vision, truth_log=log)
    forward = ActuatorCommand.for_thrusters(vehicle, [1750] * 4, [2000, 2000, 1500, 1500])
    with Board(board_bus, vehicle.can_node_ids["board"], lambda k: forward):
        node.run(1.0)
    codec = MavCodec(255, 190)
    msgs = []
    while True:
        data = gcs.recv(0.2)
        if not data:
            break
        msgs += [m for m in codec.decode(data) if m.get_type() == "VISION_POSITION_ESTIMATE"]
    vision.close()
    gcs.close()
    assert len(msgs) == 20
    assert [m.usec for m in msgs] == [50_000 * i for i in range(20)]
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in msgs} == {(1, 197)}
    truth = {round(r["t_s"] * 1000): r for r in map(json.loads, log.getvalue().splitlines())}
    err = np.array([np.subtract([m.x, m.y, m.z], truth[round(m.usec / 1000)]["position_m"]) for m in msgs])
    assert np.all(np.abs(err) < 5 * 0.005)  # 5 sigma of the camera's 5 mm
    assert np.std(err) > 0.0  # noisy, not the truth copied
    assert truth[950]["position_m"][0] > truth[0]["position_m"][0]  # it moved, and the fixes followed
    assert msgs[-1].x > msgs[0].x


def test_over_a_serial_can_line_through_the_virtual_null_modem(vehicle: VehicleDescription) -> None:
    with VirtualNullModem(Impairments(baud=0)) as modem:
        plant_bus = open_bus(f"serial:{modem.path_a}")
        board_bus = open_bus(f"serial:{modem.path_b}")
        try:
            node = PlantNode(
                vehicle, plant_bus, PlantNodeConfig(lockstep=True, lockstep_timeout_s=2.0), seed=9
            )
            with Board(board_bus, vehicle.can_node_ids["board"], lambda k: _command(vehicle, k)) as board:
                stats = node.run(0.2)
        finally:
            plant_bus.shutdown()
            board_bus.shutdown()
    assert stats.lockstep_steps == 20 and stats.commands_applied == 20
    assert len(board.of(RawImu)) == 20
    # every step's publications (RawIMU's 7 frames, and pressure, temperature, field, ESC and
    # node status when due) left in one write; a resend would add writes, none was needed here
    assert stats.samples_resent == 0
    assert isinstance(plant_bus, BufferedSerialBus)
    assert plant_bus.writes == stats.published["imu"]


def test_survives_bit_errors_on_the_serial_can_line(vehicle: VehicleDescription) -> None:
    # Board -> plant direction corrupted (1e-3 per bit: about one frame in seven is hit).
    clean, noisy = Impairments(baud=0), Impairments(baud=0, ber=1e-3)
    with VirtualNullModem(clean, impairments_b_to_a=noisy, seed=4) as modem:
        plant_bus = open_bus(f"serial:{modem.path_a}")
        board_bus = open_bus(f"serial:{modem.path_b}")
        try:
            node = PlantNode(vehicle, plant_bus, PlantNodeConfig(lockstep=False, command_timeout_s=0.0))
            board = CanNode(board_bus, vehicle.can_node_ids["board"])
            done = threading.Event()

            def commander() -> None:
                while not done.is_set():
                    board.send(ActuatorCommand.for_thrusters(vehicle, [1700] * 4, [1500] * 4))
                    time.sleep(0.005)

            t = threading.Thread(target=commander)
            t.start()
            try:
                stats = node.run(1.0)
            finally:
                done.set()
                t.join()
            flipped = modem.stats()["b_to_a"].bits_flipped
        finally:
            plant_bus.shutdown()
            board_bus.shutdown()
    assert flipped > 0
    assert stats.plant_steps == 1000  # it kept running
    assert stats.commands_applied > 20
    assert stats.bus.dropped + stats.foreign_commands + stats.other_messages > 0  # damage seen and counted
    f = node.plant.state.thrust_n
    assert np.all(f <= vehicle.esc.thrust_n[-1] + 1e-9) and np.all(f >= vehicle.esc.thrust_n[0] - 1e-9)


def test_rates_must_divide_the_step_rate() -> None:
    with pytest.raises(PlantNodeConfigError, match="imu_hz"):
        PlantNodeConfig(imu_hz=300.0)
    with pytest.raises(PlantNodeConfigError, match="lockstep_timeout_s"):
        PlantNodeConfig(lockstep_timeout_s=0.0)


def test_mission_sets_start_pose_and_disturbance(vehicle: VehicleDescription) -> None:
    from hil.cmd_plant import scenario_from_mission

    config, initial, duration_s = scenario_from_mission("depth-orientation", vehicle, 3)
    assert initial.position_m[2] == pytest.approx(1.25)
    assert initial.euler_rad[2] == pytest.approx(-math.pi / 2)
    assert duration_s == pytest.approx(40.0)
    assert any(a > 0.0 for a in config.waves.amplitude)


@pytest.mark.integration
@pytest.mark.slow
def test_cli_names_the_silent_board(tmp_path) -> None:
    with VirtualNullModem() as modem:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        proc = subprocess.run(
            [sys.executable, "-m", "hil.cli", "plant", "--can", f"serial:{modem.path_a}", "--lockstep",
             "--lockstep-timeout", "60", "--lockstep-start-timeout", "0.5",
             "--log", str(tmp_path / "truth.jsonl")],
            capture_output=True, text=True, timeout=60, env=env,
        )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert "first ArrayCommand answering lockstep step 0" in proc.stderr
    assert "board (CAN node 10)" in proc.stderr and "has it started" in proc.stderr
    lines = (tmp_path / "truth.jsonl").read_text().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["k"] == 0


@pytest.mark.integration
@pytest.mark.slow
def test_lockstep_against_the_real_firmware_process(tmp_path) -> None:
    """oat-firmware --lockstep answers every sample of oat-hil plant --lockstep (two OS processes)."""
    with VirtualNullModem() as can_link, VirtualNullModem() as radio:
        firmware = subprocess.Popen(
            ["oat-firmware", "--link", radio.path_b, "--can", f"serial:{can_link.path_b}", "--lockstep",
             "--params", str(tmp_path / "board.parm"), "--lockstep-timeout", "20", "--lockstep-no-hold",
             "--no-signing"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            plant = subprocess.run(
                [sys.executable, "-m", "hil.cli", "plant", "--can", f"serial:{can_link.path_a}", "--lockstep",
                 "--duration", "1", "--lockstep-timeout", "20", "--json", "--log", str(tmp_path / "t.jsonl")],
                capture_output=True, text=True, timeout=60,
            )  # fmt: skip
        finally:
            firmware.terminate()
            firmware.communicate(timeout=10)
    assert plant.returncode == 0, plant.stderr
    stats = json.loads(plant.stdout.strip().splitlines()[-1])
    assert stats["lockstep_steps"] == 100
    assert stats["commands_applied"] >= 100 and stats["foreign_commands"] == 0
    truth = [json.loads(line) for line in (tmp_path / "t.jsonl").read_text().splitlines()]
    assert len(truth) == 100
    # Disarmed board: neutral ESCs throughout, so the vehicle stays put.
    assert all(r["esc_pwm_us"] == [1500.0] * 4 for r in truth[1:])
    assert max(abs(x) for x in truth[-1]["position_m"]) < 1e-6


@pytest.mark.integration
@pytest.mark.slow
def test_cli_sigterm_while_waiting_stops_without_integrating(tmp_path) -> None:
    with VirtualNullModem() as modem:
        proc = subprocess.Popen(
            [sys.executable, "-m", "hil.cli", "plant", "--can", f"serial:{modem.path_a}", "--lockstep",
             "--lockstep-timeout", "60", "--json"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            assert proc.stdout is not None
            assert proc.stdout.readline().startswith("plant: ")  # running, waiting for the board
            time.sleep(0.3)
            t0 = time.monotonic()
            proc.terminate()
            out, err = proc.communicate(timeout=10)
            stop_s = time.monotonic() - t0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode == 0, err
    assert stop_s < 2.0
    stats = json.loads(out.strip().splitlines()[-1])
    assert stats["plant_steps"] == 0 and stats["published"]["imu"] == 1


# ------------------------------------------------------------ the next step computed ahead


def _serial_lockstep(
    vehicle: VehicleDescription,
    speculate: bool,
    command_for: CommandFor,
    duration_s: float = 0.5,
    camera: bool = True,
    resend_s: float = 0.2,
    delay_s: float = 0.0,
) -> dict[str, object]:
    """A lockstep run over a real pty pair (the bus ``oat-hil up`` makes): what left the plant."""
    from protocol.links import open_link

    pair = DirectPty().start()
    gcs = UdpLink("127.0.0.1", 0, listen=True) if camera else None
    vision = open_link(f"udpout:{gcs.address[0]}:{gcs.address[1]}") if gcs is not None else None
    plant_bus = open_bus(f"serial:fd:{pair.master_fd}")
    board_bus = open_bus(f"serial:{pair.path}")
    log = io.StringIO()
    config = PlantNodeConfig(lockstep=True, speculate=speculate, lockstep_resend_s=resend_s)
    try:
        node = PlantNode(vehicle, plant_bus, config, seed=11, vision=vision, truth_log=log)
        with Board(board_bus, vehicle.can_node_ids["board"], command_for, delay_s=delay_s) as board:
            stats = node.run(duration_s)
        fixes: list[tuple] = []
        codec = MavCodec(255, 190)
        while gcs is not None and (data := gcs.recv(0.2)):
            fixes += [(m.usec, m.x, m.y, m.z, m.yaw) for m in codec.decode(data)
                      if m.get_type() == "VISION_POSITION_ESTIMATE"]  # fmt: skip
    finally:
        plant_bus.shutdown()
        board_bus.shutdown()
        pair.stop()
        for link in (vision, gcs):
            if link is not None:
                link.close()
    return {
        "truth": log.getvalue(),
        "bus": [
            (type(r.message).__name__, r.source_node_id, r.transfer_id, r.message) for r in board.received
        ],
        "fixes": fixes,
        "state": (node.plant.state.position_m.tolist(), node.plant.state.nu.tolist()),
        "stats": {k: v for k, v in dataclasses.asdict(stats).items() if k != "speculation"},
        "speculation": stats.speculation,
    }


def test_the_step_computed_ahead_changes_nothing_that_leaves_the_plant(vehicle: VehicleDescription) -> None:
    # A board holding its command for five steps, then changing it (a control tick at 20 Hz): the
    # steps in between are kept, the ticks undone; everything sent and logged is the same to the bit.
    # The ticks fall on steps with a camera fix and ESC status; at some only the servos change,
    # at others the ESC pulses are out of range (clamped and counted); over 1.1 s the node status
    # goes out too.
    def command_for(k: int) -> ActuatorCommand:
        tick = (k + 1) // 5
        held = _command(vehicle, tick if tick % 3 else tick - 1)  # every third tick: the ESCs as before
        esc, servo = held.thruster_pwm(vehicle)
        if tick % 3 == 0:
            servo = tuple(v + 13 for v in servo)
        if tick % 4 == 1:
            esc = (2150.0, *esc[1:])  # above the ESC's range
        return ActuatorCommand.for_thrusters(vehicle, list(esc), list(servo))

    ahead = _serial_lockstep(vehicle, True, command_for, duration_s=1.1)
    plain = _serial_lockstep(vehicle, False, command_for, duration_s=1.1)
    assert plain["speculation"] == {"speculated": 0, "kept": 0, "undone": 0}
    spec = ahead["speculation"]
    assert spec["kept"] >= 80 and spec["undone"] >= 20  # both paths taken
    assert spec["speculated"] == spec["kept"] + spec["undone"]
    assert len(ahead["fixes"]) == 22  # 20 Hz over 1.1 s
    assert ahead["stats"]["pwm_clamped"] > 0 and ahead["stats"]["published"]["node_status"] == 2
    for key in ("truth", "bus", "fixes", "state", "stats"):
        assert ahead[key] == plain[key], key


def test_a_board_that_stops_answering_leaves_no_step_computed_ahead(vehicle: VehicleDescription) -> None:
    # Resends off, so nothing else undoes the step computed ahead: the timeout must.
    def command_for(k: int) -> ActuatorCommand | None:
        return _command(vehicle, 0) if k < 20 else None

    pair = DirectPty().start()
    plant_bus = open_bus(f"serial:fd:{pair.master_fd}")
    board_bus = open_bus(f"serial:{pair.path}")
    config = PlantNodeConfig(lockstep=True, lockstep_timeout_s=0.3, lockstep_resend_s=0.0)
    try:
        node = PlantNode(vehicle, plant_bus, config, seed=2)
        board = Board(board_bus, vehicle.can_node_ids["board"], command_for)
        with board, pytest.raises(LockstepTimeoutError):
            node.run(1.0)
    finally:
        plant_bus.shutdown()
        board_bus.shutdown()
        pair.stop()
    s = node.stats()
    assert s.speculation["undone"] >= 1
    assert s.plant_steps == 200 and s.published["imu"] == 21  # step 20 published, never integrated past
    per_publication = {"imu": 1, "pressure": 2, "mag": 1, "esc_status": 4, "node_status": 4}  # transfers each
    assert s.transfers_sent == sum(s.published[name] * n for name, n in per_publication.items())


def test_a_resend_while_a_step_is_computed_ahead_undoes_it_first(vehicle: VehicleDescription) -> None:
    # The board answers every step late (0.12 s, past the 0.05 s resend period): each wait resends
    # the published step, which takes transfer ids before the step computed ahead would have.
    def answers_once() -> CommandFor:
        seen: set[int] = set()

        def command_for(k: int) -> ActuatorCommand | None:
            if k in seen:
                return None  # a resend of a step already answered (or being answered)
            seen.add(k)
            return _command(vehicle, 0)  # held: every step computed ahead would be kept

        return command_for

    kw: dict[str, object] = {"duration_s": 0.05, "camera": False, "resend_s": 0.05, "delay_s": 0.12}
    ahead = _serial_lockstep(vehicle, True, answers_once(), **kw)  # type: ignore[arg-type]
    plain = _serial_lockstep(vehicle, False, answers_once(), **kw)  # type: ignore[arg-type]
    assert ahead["stats"]["samples_resent"] >= 5
    assert ahead["speculation"]["undone"] >= 3
    # resend timing is wall clock: compare what does not depend on how many resends there were
    assert ahead["truth"] == plain["truth"] and ahead["state"] == plain["state"]
    first = [m for name, _, _, m in ahead["bus"] if name == "RawImu"]
    assert sorted(set(m.timestamp_usec for m in first)) == [10_000 * k for k in range(5)]
    # each stream's transfer ids arrive one after the other, resends included (a step computed
    # ahead and kept after a resend would arrive with the id before the resend's)
    for kind in ("StaticPressure", "MagneticField", "NodeStatus", "EscStatus"):
        for node_id in {src for name, src, _, _ in ahead["bus"] if name == kind}:
            ids = [tid for name, src, tid, _ in ahead["bus"] if name == kind and src == node_id]
            assert all(b == (a + 1) % 32 for a, b in itertools.pairwise(ids)), (kind, ids)
