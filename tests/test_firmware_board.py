"""The board in-process: MemoryLink to a GCS codec, an injected clock."""

from __future__ import annotations

import contextlib
import itertools
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np
import pytest

from firmware_sim.board import Board
from firmware_sim.harness import SensorFeeder
from firmware_sim.params import ParamTable, default_param_specs
from protocol.canbus import ActuatorCommand, CanNode, RawImu, StaticPressure
from protocol.links import MemoryLink
from protocol.mavlink_codec import MavCodec, Message, mavlink
from protocol.vehicle import VehicleDescription

GCS_SYSID = 255
GCS_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER


def heartbeat_msg() -> Message:
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)


def command(target: int, cmd: int, *params: float) -> Message:
    p = list(params) + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(target, 1, cmd, 0, *p)


def param_set(target: int, name: str, value: float) -> Message:
    return mavlink.MAVLink_param_set_message(target, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32)


def setpoint(target: int, seq: int, force_n: list[float], angle_rad: list[float]) -> Message:
    return mavlink.MAVLink_oat_vector_setpoint_message(target, 1, seq * 50_000, seq, force_n, angle_rad, 0)


@dataclass
class Gcs:
    """The ground-station end of the link, for driving the board by hand."""

    link: MemoryLink
    codec: MavCodec
    inbox: list[Message] = field(default_factory=list)

    def send(self, msg: Message) -> None:
        self.link.send(self.codec.encode(msg))

    def heartbeat(self) -> None:
        self.send(heartbeat_msg())

    def pump(self) -> list[Message]:
        new: list[Message] = []
        while data := self.link.recv(0.0):
            new += self.codec.decode(data)
        self.inbox += new
        return new

    def of_type(self, name: str) -> list[Message]:
        return [m for m in self.inbox if m.get_type() == name]


_channels = itertools.count()


@dataclass
class Plant:
    """The vehicle side of the bus: sensor nodes that publish, an actuator node that listens."""

    vehicle: VehicleDescription
    bus_out: can.BusABC
    bus_in: can.BusABC
    commands: list[ActuatorCommand] = field(default_factory=list)
    feeding: bool = True

    def __post_init__(self) -> None:
        self.sensors = SensorFeeder(self.bus_out, self.vehicle)
        self.actuator = CanNode(self.bus_in, self.vehicle.can_node_ids["actuator"])

    def publish(self, t_s: float) -> None:
        self.sensors.enabled = self.feeding
        self.sensors.publish()

    def pump(self) -> list[ActuatorCommand]:
        new = []
        while (m := self.actuator.recv(0.0)) is not None:
            if isinstance(m, ActuatorCommand):
                new.append(m)
        self.commands += new
        return new


@pytest.fixture
def rig3(vehicle: VehicleDescription, tmp_path: Path) -> Iterator[tuple[Board, Gcs, Plant]]:
    board_end, gcs_end = MemoryLink.pair(f"fw-test-{next(_channels)}")
    channel = f"fw-test-{next(_channels)}"
    board_bus = can.Bus(interface="virtual", channel=channel)
    plant = Plant(vehicle, *(can.Bus(interface="virtual", channel=channel) for _ in range(2)))
    params = ParamTable.open(default_param_specs(vehicle), tmp_path / "board.parm")
    board = Board(vehicle, params, board_end, CanNode(board_bus, vehicle.can_node_ids["board"]))
    gcs = Gcs(gcs_end, MavCodec(GCS_SYSID, GCS_COMPID))
    yield board, gcs, plant
    for b in (board_bus, plant.bus_out, plant.bus_in):
        b.shutdown()
    board_end.close()
    gcs_end.close()


@pytest.fixture
def rig(rig3: tuple[Board, Gcs, Plant]) -> tuple[Board, Gcs]:
    return rig3[0], rig3[1]


def _run(
    board: Board,
    t0_s: float,
    t1_s: float,
    dt_s: float = 0.01,
    plant: Plant | None = None,
    gcs: Gcs | None = None,
) -> float:
    """Tick the board from t0_s to t1_s; the plant publishes every tick, the GCS beats at 1 Hz."""
    t = t0_s
    while t < t1_s - 1e-12:
        if plant is not None:
            plant.publish(t)
        if gcs is not None and round(t * 100) % 100 == 0:
            gcs.heartbeat()
        board.tick(t)
        t = round(t + dt_s, 9)
    return t


def test_heartbeat_and_default_streams(rig: tuple[Board, Gcs]) -> None:
    board, gcs = rig
    _run(board, 0.0, 2.0)
    gcs.pump()
    hb = gcs.of_type("HEARTBEAT")
    assert len(hb) == 2 and all(m.type == mavlink.MAV_TYPE_SUBMARINE for m in hb)
    assert len(gcs.of_type("SCALED_IMU")) == pytest.approx(2.0 * board.params.get("SR0_RAW_SENS"), abs=1)
    assert len(gcs.of_type("SERVO_OUTPUT_RAW")) == pytest.approx(2.0 * board.params.get("SR0_RC_CHAN"), abs=1)


def test_param_list_count_and_index_are_consistent(rig: tuple[Board, Gcs]) -> None:
    board, gcs = rig
    gcs.send(mavlink.MAVLink_param_request_list_message(board.sysid, 0))
    _run(board, 0.0, 0.5)
    gcs.pump()
    values = gcs.of_type("PARAM_VALUE")
    assert len(values) == board.params.count
    assert {m.param_count for m in values} == {board.params.count}
    assert sorted(m.param_index for m in values) == list(range(board.params.count))
    for m in values:
        assert board.params.name_at(m.param_index) == m.param_id


def test_param_set_accepted_persisted_and_out_of_range_refused(rig: tuple[Board, Gcs]) -> None:
    board, gcs = rig
    gcs.send(param_set(board.sysid, "FS_GCS_TIMEOUT", 2.0))
    gcs.send(param_set(board.sysid, "FS_SENS_TIMEOUT", 99.0))
    _run(board, 0.0, 0.1)
    gcs.pump()
    vals = {m.param_id: m.param_value for m in gcs.of_type("PARAM_VALUE")}
    assert vals["FS_GCS_TIMEOUT"] == 2.0
    assert vals["FS_SENS_TIMEOUT"] == 0.5  # the old value comes back
    texts = [m.text for m in gcs.of_type("STATUSTEXT")]
    assert any("FS_SENS_TIMEOUT" in t and "out of range" in t for t in texts)
    assert board.safety.config.gcs_timeout_s == 2.0
    assert board.params.path is not None and "FS_GCS_TIMEOUT 2.0" in board.params.path.read_text()


def test_message_interval_changes_a_stream_rate(rig: tuple[Board, Gcs]) -> None:
    board, gcs = rig
    interval = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    gcs.send(command(board.sysid, interval, mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 20_000))  # 50 Hz
    gcs.send(command(board.sysid, interval, mavlink.MAVLINK_MSG_ID_SCALED_IMU, -1))  # off
    _run(board, 0.0, 0.02)
    gcs.pump()
    acks = gcs.of_type("COMMAND_ACK")
    assert [a.result for a in acks] == [mavlink.MAV_RESULT_ACCEPTED] * 2
    gcs.inbox.clear()
    _run(board, 0.02, 1.02)
    gcs.pump()
    assert len(gcs.of_type("SERVO_OUTPUT_RAW")) == pytest.approx(50, abs=2)
    assert gcs.of_type("SCALED_IMU") == []


def test_wrong_target_and_wrong_source_are_counted_not_obeyed(rig: tuple[Board, Gcs]) -> None:
    board, gcs = rig
    gcs.send(param_set(board.sysid + 1, "FS_GCS_TIMEOUT", 3.0))
    stranger = MavCodec(42, 1)
    gcs.link.send(stranger.encode(param_set(board.sysid, "FS_GCS_TIMEOUT", 4.0)))
    _run(board, 0.0, 0.05)
    assert board.params.get("FS_GCS_TIMEOUT") == 1.0
    st = board.stats
    assert st.wrong_target == 1 and st.wrong_source == 1


def test_arming_refused_without_sensors_with_a_reason(rig: tuple[Board, Gcs]) -> None:
    board, gcs = rig
    gcs.heartbeat()
    gcs.send(command(board.sysid, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    _run(board, 0.0, 0.05)
    gcs.pump()
    (ack,) = gcs.of_type("COMMAND_ACK")
    assert ack.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and ack.result == mavlink.MAV_RESULT_FAILED
    assert ack.target_system == GCS_SYSID
    assert any(m.text.startswith("Arm refused: IMU") for m in gcs.of_type("STATUSTEXT"))
    assert not board.armed


ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM


def _arm(board: Board, gcs: Gcs, plant: Plant, t_s: float) -> float:
    gcs.send(command(board.sysid, ARM, 1))
    t = _run(board, t_s, t_s + 0.05, plant=plant, gcs=gcs)
    gcs.pump()
    return t


def test_arms_with_samples_and_mixes_a_setpoint_to_the_curve_pwm(
    rig3: tuple[Board, Gcs, Plant], vehicle: VehicleDescription
) -> None:
    board, gcs, plant = rig3
    t = _run(board, 0.0, 0.2, plant=plant, gcs=gcs)
    t = _arm(board, gcs, plant, t)
    (ack,) = gcs.of_type("COMMAND_ACK")
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and board.armed
    force = [2.0, -1.0, 0.5, -3.0]
    angle = [0.3, -0.7, 1.2, 0.0]
    gcs.send(setpoint(board.sysid, 1, force, angle))
    t = _run(board, t, t + 0.3, plant=plant, gcs=gcs)
    plant.pump()
    gcs.pump()
    want_esc = [round(vehicle.esc.pwm_from_thrust(f)) for f in force]
    want_servo = [round(vehicle.servo.pwm_from_angle(i, a)) for i, a in enumerate(angle)]
    esc, servo = plant.commands[-1].thruster_pwm(vehicle)
    assert [round(e) for e in esc] == want_esc
    # float16 on the bus: exact to 1 us below 2048 us, 2 us above (DSDL)
    assert all(abs(s - w) <= (1 if w >= 2048 else 0) for s, w in zip(servo, want_servo, strict=True))
    raw = gcs.of_type("SERVO_OUTPUT_RAW")[-1]
    for th, e, sv in zip(vehicle.thrusters, want_esc, want_servo, strict=True):
        assert getattr(raw, f"servo{th.esc_channel + 1}_raw") == e
        assert getattr(raw, f"servo{th.servo_channel + 1}_raw") == sv
    imu = gcs.of_type("SCALED_IMU")[-1]
    f16 = lambda v: float(np.float16(v))  # noqa: E731 - RawIMU and the mag field are float16 (DSDL)
    assert (imu.xgyro, imu.zacc, imu.xmag) == (
        round(f16(0.01) * 1000), round(f16(-9.81) / 9.80665 * 1000), round(f16(0.2) * 1000)
    )
    assert gcs.of_type("SCALED_PRESSURE")[-1].press_abs == pytest.approx(1113.25)


def test_arm_refused_with_a_reason_when_samples_stop(rig3: tuple[Board, Gcs, Plant]) -> None:
    board, gcs, plant = rig3
    t = _run(board, 0.0, 0.2, plant=plant, gcs=gcs)
    plant.feeding = False
    t = _run(board, t, t + 1.0, plant=plant, gcs=gcs)
    t = _arm(board, gcs, plant, t)
    (ack,) = gcs.of_type("COMMAND_ACK")
    assert ack.result == mavlink.MAV_RESULT_FAILED and not board.armed
    assert any(m.text.startswith("Arm refused: IMU not fresh") for m in gcs.of_type("STATUSTEXT"))


def test_gcs_heartbeat_loss_gives_neutral_and_disarm_within_timeout_plus_a_tick(
    rig3: tuple[Board, Gcs, Plant], vehicle: VehicleDescription
) -> None:
    board, gcs, plant = rig3
    t = _run(board, 0.0, 0.2, plant=plant, gcs=gcs)
    t = _arm(board, gcs, plant, t)
    assert board.armed
    last_hb = max(x / 100 for x in range(0, round(t * 100) + 1) if x % 100 == 0 and x / 100 < t)
    seq = 1
    neutral_at = None
    while t < last_hb + 3.0:
        if round(t * 100) % 5 == 0:  # 20 Hz setpoints keep flowing; only the heartbeats stop
            seq += 1
            gcs.send(setpoint(board.sysid, seq, [3.0] * 4, [0.5] * 4))
        plant.publish(t)
        board.tick(t)
        new = plant.pump()
        neutral = (vehicle.esc.pwm_neutral_us,) * 4
        if neutral_at is None and seq > 3 and new and new[-1].thruster_pwm(vehicle)[0] == neutral:
            neutral_at = t
        t = round(t + 0.01, 9)
    gcs.pump()
    assert neutral_at is not None
    timeout = board.params.get("FS_GCS_TIMEOUT")
    assert timeout < neutral_at - last_hb <= timeout + 0.1 + 0.011
    assert not board.armed
    texts = [m.text for m in gcs.of_type("STATUSTEXT")]
    assert "Failsafe: GCS heartbeat lost" in texts
    assert any(x.startswith("Disarmed by failsafe") for x in texts)
    servo_before = plant.commands[-1].thruster_pwm(vehicle)[1]
    assert servo_before == tuple(float(round(vehicle.servo.pwm_from_angle(i, 0.5))) for i in range(4))  # held


def test_shutdown_sends_neutral(rig3: tuple[Board, Gcs, Plant], vehicle: VehicleDescription) -> None:
    board, gcs, plant = rig3
    t = _run(board, 0.0, 0.2, plant=plant, gcs=gcs)
    t = _arm(board, gcs, plant, t)
    gcs.send(setpoint(board.sysid, 1, [4.0] * 4, [0.0] * 4))
    t = _run(board, t, t + 0.1, plant=plant, gcs=gcs)
    assert plant.pump()[-1].thruster_pwm(vehicle)[0][0] > vehicle.esc.pwm_neutral_us
    board.shutdown(t)
    assert plant.pump()[-1].thruster_pwm(vehicle)[0] == (vehicle.esc.pwm_neutral_us,) * 4
    assert not board.armed


def test_actuator_sender_matches_a_fresh_encode_for_every_transfer_id(vehicle: VehicleDescription) -> None:
    from firmware_sim.board import ActuatorSender
    from firmware_sim.mixer import ActuatorOutputs
    from protocol.canbus import encode_frames

    bus = can.Bus(interface="virtual", channel=f"fw-test-{next(_channels)}")
    try:
        node = CanNode(bus, vehicle.can_node_ids["board"])
        sender = ActuatorSender(node, vehicle)
        outs = [ActuatorOutputs((1500, 1600, 1400, 1550), (500, 1499, 2048, 2500)),
                ActuatorOutputs((1100, 1900, 1500, 1500), (1500, 1500, 1500, 1500))]
        for out in outs:
            msg = ActuatorCommand.for_thrusters(vehicle, out.esc_pwm_us, out.servo_pwm_us)
            for tid in range(40):
                got = [(f.arbitration_id, bytes(f.data)) for f in sender.frames(out, tid)]
                want = [(f.arbitration_id, bytes(f.data)) for f in encode_frames(msg, node.node_id, tid)]
                assert got == want
        assert sender.encodes == 2
    finally:
        bus.shutdown()


def test_sys_status_reports_drop_counters(rig3: tuple[Board, Gcs, Plant]) -> None:
    board, gcs, plant = rig3
    good = gcs.codec.encode(heartbeat_msg())
    for _ in range(20):
        bad = bytearray(good)
        bad[-1] ^= 0xFF  # CRC broken
        gcs.link.send(bytes(bad) + good)
    gcs.send(setpoint(board.sysid, 1, [float("nan")] * 4, [0.0] * 4))
    gcs.send(setpoint(board.sysid + 3, 2, [1.0] * 4, [0.0] * 4))  # wrong target
    orphan = can.Message(arbitration_id=0x1234, data=b"\x01", is_extended_id=True)  # no start of transfer
    plant.bus_out.send(orphan)
    _run(board, 0.0, 1.05, plant=plant)
    gcs.pump()
    st = gcs.of_type("SYS_STATUS")[-1]
    assert st.errors_comm == board.stats.link_dropped >= 22
    assert st.drop_rate_comm > 0
    assert st.errors_count3 == 1  # the NaN setpoint
    assert st.errors_count1 >= 1  # the CAN frame
    sensors = mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    assert st.onboard_control_sensors_health & sensors == sensors
    plant.feeding = False
    _run(board, 1.05, 2.1, plant=plant)
    gcs.pump()
    assert gcs.of_type("SYS_STATUS")[-1].onboard_control_sensors_health & sensors == 0  # stale: unhealthy


def test_timesync_and_request_message(rig: tuple[Board, Gcs]) -> None:
    board, gcs = rig
    gcs.send(mavlink.MAVLink_timesync_message(0, 123_456))
    gcs.send(command(board.sysid, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_SYS_STATUS))
    gcs.send(command(board.sysid, mavlink.MAV_CMD_REQUEST_MESSAGE, 424242))
    board.tick(0.5)
    gcs.pump()
    (ts,) = gcs.of_type("TIMESYNC")
    assert ts.ts1 == 123_456 and ts.tc1 == 500_000_000
    acks = gcs.of_type("COMMAND_ACK")
    assert [a.result for a in acks] == [mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_UNSUPPORTED]
    assert len(gcs.of_type("SYS_STATUS")) >= 1


def test_a_setpoint_goes_to_the_bus_on_arrival_between_ticks(
    rig3: tuple[Board, Gcs, Plant], vehicle: VehicleDescription
) -> None:
    """Real time: ``wait_link`` handles a setpoint at once and sends its PWM, no mixer slot waited for."""
    board, gcs, plant = rig3
    t = _run(board, 0.0, 0.2, plant=plant, gcs=gcs)
    t = _arm(board, gcs, plant, t)
    assert board.armed
    plant.pump()
    force = [1.5, -2.0, 0.5, 3.0]
    gcs.send(setpoint(board.sysid, 1, force, [0.0] * 4))
    assert board.wait_link(0.5, lambda: t + 0.001)  # between two ticks: no tick() runs
    (cmd,) = plant.pump()
    esc, _ = cmd.thruster_pwm(vehicle)
    assert [round(e) for e in esc] == [round(vehicle.esc.pwm_from_thrust(f)) for f in force]
    assert board.setpoint_mixes == 1
    assert not board.wait_link(0.01, lambda: t + 0.002)  # nothing more came: no output either
    assert plant.pump() == []


def _deliver(board: Board, gcs: Gcs, msg: Message, t_s: float) -> None:
    """A setpoint arriving between ticks at board time ``t_s`` (real time: handled at once)."""
    gcs.send(msg)
    assert board.wait_link(0.5, lambda: t_s)


def _esc_pwm(plant: Plant, vehicle: VehicleDescription) -> list[int]:
    """The ESC pulses of the newest actuator command on the bus."""
    esc, _ = plant.pump()[-1].thruster_pwm(vehicle)
    return [round(e) for e in esc]


def _armed_with_two_setpoints(
    board: Board, gcs: Gcs, plant: Plant, first: Message, second: Message, coast_max: int | None = None
) -> float:
    """Arm (after setting SP_COAST_MAX, if given), then ``first`` and ``second`` 50 ms apart; the
    board time of ``second``."""
    t = _run(board, 0.0, 0.2, plant=plant, gcs=gcs)
    if coast_max is not None:
        gcs.send(param_set(board.sysid, "SP_COAST_MAX", coast_max))
        t = _run(board, t, t + 0.02, plant=plant, gcs=gcs)
    t = _arm(board, gcs, plant, t)
    assert board.armed
    plant.pump()
    _deliver(board, gcs, first, t + 0.001)
    _deliver(board, gcs, second, t + 0.051)
    plant.pump()
    return t + 0.051


def test_a_missing_setpoint_is_carried_on_from_the_last_two_once(
    rig3: tuple[Board, Gcs, Plant], vehicle: VehicleDescription
) -> None:
    """Real time: 1.2 periods after the last setpoint, the last two carried one period on (SP_COAST_MAX 1)."""
    board, gcs, plant = rig3
    a1, a2 = [0.1, -0.2, 0.3, 1.5], [0.2, -0.3, 0.3, 1.55]
    t2 = _armed_with_two_setpoints(
        board, gcs, plant,
        setpoint(board.sysid, 1, [1.0, -1.0, 2.0, 0.5], a1),
        setpoint(board.sysid, 2, [1.5, -2.0, 2.0, 0.0], a2),
    )  # fmt: skip
    assert board.next_due_s() <= t2 + 0.06 + 1e-9  # the loop wakes for the stand-in
    board.tick(t2 + 0.059)  # not yet 1.2 periods
    assert board.setpoints_coasted == 0
    plant.pump()
    board.tick(t2 + 0.0601)
    assert board.setpoints_coasted == 1
    want = [2.0, -3.0, 2.0, -0.5]
    assert _esc_pwm(plant, vehicle) == [round(vehicle.esc.pwm_from_thrust(f)) for f in want]
    # the angles too, the front servo's clamped at the tilt limit (1.55 + 0.05 > pi / 2)
    assert board._setpoint_angle == pytest.approx([0.3, -0.4, 0.3, vehicle.angle_max_rad])
    board.tick(t2 + 0.111)  # SP_COAST_MAX = 1: a second missing period holds
    assert board.setpoints_coasted == 1
    # the next setpoint received replaces the stand-in (seq 3 was lost on the radio)
    f4 = [0.5, 0.5, 0.5, 0.5]
    _deliver(board, gcs, setpoint(board.sysid, 4, f4, a2), t2 + 0.149)
    assert _esc_pwm(plant, vehicle) == [round(vehicle.esc.pwm_from_thrust(f)) for f in f4]
    stats = board.stats
    assert stats.setpoints_coasted == 1 and stats.setpoints_accepted == 3


def test_carried_on_for_sp_coast_max_periods_without_touching_the_setpoint_timeout(
    rig3: tuple[Board, Gcs, Plant],
) -> None:
    board, gcs, plant = rig3
    first, second = (setpoint(board.sysid, k, [f] * 4, [0.0] * 4) for k, f in ((1, 1.0), (2, 1.2)))
    t2 = _armed_with_two_setpoints(board, gcs, plant, first, second, coast_max=2)
    last_rx_s = board.safety.last_setpoint_s
    assert board.next_due_s() <= t2 + 0.06 + 1e-9
    board.tick(t2 + 0.0601)
    assert board.setpoints_coasted == 1 and board.next_due_s() <= t2 + 0.11 + 1e-9
    board.tick(t2 + 0.1101)  # the second period
    assert board.setpoints_coasted == 2
    assert board._setpoint_force == pytest.approx([1.6] * 4)
    board.tick(t2 + 0.1601)  # SP_COAST_MAX = 2: the third holds
    assert board.setpoints_coasted == 2
    assert board.safety.last_setpoint_s == last_rx_s  # only a received setpoint resets FS_SETPT_TIMEOUT


def test_a_setpoint_waiting_in_the_link_comes_before_a_stand_in(rig3: tuple[Board, Gcs, Plant]) -> None:
    board, gcs, plant = rig3
    first, second = (setpoint(board.sysid, k, [f] * 4, [0.0] * 4) for k, f in ((1, 1.0), (2, 1.2)))
    t2 = _armed_with_two_setpoints(board, gcs, plant, first, second)
    gcs.send(setpoint(board.sysid, 3, [0.7] * 4, [0.0] * 4))  # arrived, not read yet
    board.tick(t2 + 0.0601)
    assert board.setpoints_coasted == 0
    assert board._setpoint_force == pytest.approx([0.7] * 4)


@pytest.mark.parametrize("case", ["param 0", "neutral", "after neutral", "disarmed", "gap"])
def test_no_setpoint_is_carried_on_when_it_should_not_be(rig3: tuple[Board, Gcs, Plant], case: str) -> None:
    board, gcs, plant = rig3
    second = setpoint(board.sysid, 2 if case != "gap" else 9, [1.5] * 4, [0.0] * 4)  # seq 1 -> 9: no slope
    first = setpoint(board.sysid, 1, [1.0] * 4, [0.0] * 4)
    if case == "neutral":
        second.flags = mavlink.OAT_SETPOINT_FLAGS_NEUTRAL
    if case == "after neutral":  # the first active setpoint after a neutral one has no slope yet
        first.flags = mavlink.OAT_SETPOINT_FLAGS_NEUTRAL
    coast_max = 0 if case == "param 0" else None
    t2 = _armed_with_two_setpoints(board, gcs, plant, first, second, coast_max)
    if case == "disarmed":
        gcs.send(command(board.sysid, ARM, 0))
        assert board.wait_link(0.5, lambda: t2 + 0.001)
        assert not board.armed
    board.tick(t2 + 0.149)
    assert board.setpoints_coasted == 0


def test_scaled_imu_leaves_on_the_arrival_of_its_sample(vehicle: VehicleDescription, tmp_path: Path) -> None:
    """Real time on a serial bus: ``wait_io`` wakes on the sample and sends SCALED_IMU with it at once.

    Only when the stream's slot falls before the next sample (within a 100 Hz period); the
    stream keeps its rate (SR0_RAW_SENS), and the scheduled slot is not sent a second time.
    """
    from hil.vlink import Impairments, VirtualNullModem
    from protocol.canbus import open_bus

    modem = VirtualNullModem(Impairments(baud=0)).start()
    board_bus, plant_bus = open_bus(f"serial:{modem.path_a}"), open_bus(f"serial:{modem.path_b}")
    board_end, gcs_end = MemoryLink.pair(f"fw-test-{next(_channels)}")
    try:
        params = ParamTable.open(default_param_specs(vehicle), tmp_path / "board.parm")
        board = Board(vehicle, params, board_end, CanNode(board_bus, vehicle.can_node_ids["board"]))
        gcs = Gcs(gcs_end, MavCodec(GCS_SYSID, GCS_COMPID))
        feeder = SensorFeeder(plant_bus, vehicle)
        rate_hz = params.get("SR0_RAW_SENS")
        assert rate_hz == 20.0
        params.set("INS_ACC_MEAN", 0)  # the newest sample's acceleration: it tells which sample went
        clock = {"t": 0.0}
        board.tick(0.0)  # anchors every stream's grid at 0
        gcs.pump()
        sent_at: list[float] = []
        # samples 3 ms after every 10 ms tick, 1 s of board time
        for k in range(100):
            t_tick = k * 0.01
            board.tick(t_tick)
            for m in gcs.pump():
                if m.get_type() == "SCALED_IMU":
                    sent_at.append(t_tick)
            clock["t"] = t_tick + 0.003
            feeder.accel_m_s2 = (0.0, 0.0, -9.75 + 0.25 * k)  # each sample tells its own k (25 mG apart)
            feeder.publish([RawImu])
            assert board.wait_io(1.0, lambda: clock["t"])
            while board.wait_io(0.02, lambda: clock["t"]):  # the rest of the sample's frames, if cut
                pass
            for m in gcs.pump():
                if m.get_type() == "SCALED_IMU":
                    sent_at.append(clock["t"])
                    # the sample that just arrived, not an older one: zacc in mG (float16 on the bus)
                    zacc_mg = float(getattr(m, "zacc"))  # noqa: B009 - MAVLink_message has no static fields
                    assert abs(zacc_mg - float(np.float16(-9.75 + 0.25 * k)) / 9.80665 * 1000.0) <= 2
        on_arrival = [t for t in sent_at if round(t * 1000) % 10 == 3]
        assert board.imu_answers == len(on_arrival) >= 18
        # the rate is the stream's: 20 Hz over 1 s, the scheduled slots not sent again
        assert abs(len(sent_at) - rate_hz * 1.0) <= 1
        assert len(on_arrival) >= len(sent_at) - 2  # all but the grid's first slot or so
    finally:
        board_end.close()
        gcs_end.close()
        board_bus.shutdown()
        plant_bus.shutdown()
        modem.stop()


@contextlib.contextmanager
def _imu_bench(vehicle: VehicleDescription, params: ParamTable) -> Iterator[tuple[Board, Gcs, SensorFeeder]]:
    """A board on a virtual bus with a sensor feeder and a GCS end; everything closed on exit."""
    channel = f"imu-bench-{next(_channels)}"
    board_bus = can.Bus(interface="virtual", channel=channel)
    plant_bus = can.Bus(interface="virtual", channel=channel)
    board_end, gcs_end = MemoryLink.pair(f"fw-test-{next(_channels)}")
    try:
        board = Board(vehicle, params, board_end, CanNode(board_bus, vehicle.can_node_ids["board"]))
        yield board, Gcs(gcs_end, MavCodec(GCS_SYSID, GCS_COMPID)), SensorFeeder(plant_bus, vehicle)
    finally:
        board_end.close()
        gcs_end.close()
        board_bus.shutdown()
        plant_bus.shutdown()


@pytest.mark.parametrize("mean", [1, 0])
def test_scaled_imu_acceleration_is_the_mean_of_its_interval(vehicle: VehicleDescription, mean: int) -> None:
    """INS_ACC_MEAN 1 (default): SCALED_IMU's acceleration is the mean of the samples accepted since
    the previous SCALED_IMU, the gyro the newest sample's; 0: both the newest sample's."""
    params = ParamTable(default_param_specs(vehicle))
    assert params.get_int("INS_ACC_MEAN") == 1 and params.get("INS_RATE_HZ") == 100.0
    params.set("INS_ACC_MEAN", mean)
    with _imu_bench(vehicle, params) as (board, gcs, feeder):
        got: list[tuple[int, float, float]] = []
        for k in range(40):  # 100 Hz samples, 0.4 s of board time; SCALED_IMU at 20 Hz
            feeder.accel_m_s2 = (0.0, 0.0, -9.5 - 0.05 * k)  # each sample its own value
            feeder.gyro_rad_s = (0.0, 0.0, 0.01 * k)
            feeder.publish([RawImu])
            board.tick(k * 0.01 + 0.001)
            for m in gcs.pump():  # sent by this tick: sample k is the newest the board has
                if m.get_type() == "SCALED_IMU":
                    got.append((k, float(getattr(m, "zacc")), float(getattr(m, "zgyro"))))  # noqa: B009
        assert len(got) >= 6 and all(b[0] - a[0] == 5 for a, b in itertools.pairwise(got))
        # past the first: every SCALED_IMU covers 5 samples, the newest k; mean of k-4..k, or k alone
        for k, zacc_mg, zgyro_mrad in got[1:]:
            assert zgyro_mrad == pytest.approx(10.0 * k, abs=1.0)  # the gyro: the newest sample's
            ks = range(k - 4, k + 1) if mean else [k]
            want = np.mean([float(np.float16(-9.5 - 0.05 * j)) for j in ks]) / 9.80665 * 1000.0
            assert zacc_mg == pytest.approx(want, abs=1.0), (k, mean)



@pytest.mark.parametrize("mean", [1, 0])
def test_scaled_pressure_is_the_mean_of_its_interval_at_its_mean_time(
    vehicle: VehicleDescription, mean: int
) -> None:
    """BARO_MEAN 1 (default): SCALED_PRESSURE is the mean of the pressure samples accepted since the
    previous one, stamped at the mean of their arrival times; 0: the newest sample, stamped when sent."""
    params = ParamTable(default_param_specs(vehicle))
    assert params.get_int("BARO_MEAN") == 1 and params.get("BARO_RATE_HZ") == 50.0
    assert params.get("SR0_PRESSURE") == 10.0
    params.set("BARO_MEAN", mean)
    with _imu_bench(vehicle, params) as (board, gcs, feeder):
        arrived: list[tuple[float, float]] = []  # (board time, Pa) of each pressure sample
        got: list[tuple[float, int, float]] = []  # (sent at, time_boot_ms, Pa)
        for k in range(60):  # 100 Hz ticks, pressure on every other (50 Hz): 0.6 s; SCALED_PRESSURE at 10 Hz
            t = k * 0.01 + 0.001
            if k % 2 == 0:
                feeder.pressure_pa = 110_000.0 + 100.0 * k  # each sample its own value
                feeder.publish([StaticPressure])
                arrived.append((t, feeder.pressure_pa))
            board.tick(t)
            for m in gcs.pump():
                if m.get_type() == "SCALED_PRESSURE":
                    got.append((t, int(getattr(m, "time_boot_ms")), float(getattr(m, "press_abs")) * 100.0))  # noqa: B009
        assert len(got) >= 5
        for (t_prev, _, _), (t_sent, stamp_ms, pa) in itertools.pairwise(got):
            covered = [(ta, p) for ta, p in arrived if t_prev < ta <= t_sent]
            assert len(covered) == 5  # 50 Hz over a 10 Hz period
            if mean:
                want_pa = float(np.mean([p for _, p in covered]))
                want_ms = int(float(np.mean([ta for ta, _ in covered])) * 1000.0)
            else:
                want_pa, want_ms = covered[-1][1], int(t_sent * 1000.0)
            assert pa == pytest.approx(want_pa, abs=0.5)  # press_abs is a float of hPa
            assert abs(stamp_ms - want_ms) <= 1


@pytest.mark.parametrize("mean", [1, 0])
def test_a_stalled_pressure_sensor_sends_no_mean_of_nothing(vehicle: VehicleDescription, mean: int) -> None:
    """BARO_MEAN 1: a SCALED_PRESSURE period without a new sample sends none (the last sample again, as
    new, would count as a fresh mean at the GCS); 0: the newest sample is sent stamped now, as before."""
    params = ParamTable(default_param_specs(vehicle))
    params.set("BARO_MEAN", mean)
    with _imu_bench(vehicle, params) as (board, gcs, feeder):
        sent_at: list[float] = []
        for k in range(60):  # samples until 0.3 s, then the sensor stalls
            t = k * 0.01 + 0.001
            if k < 30 and k % 2 == 0:
                feeder.publish([StaticPressure])
            board.tick(t)
            sent_at += [t for m in gcs.pump() if m.get_type() == "SCALED_PRESSURE"]
        before, after = [t for t in sent_at if t < 0.31], [t for t in sent_at if t > 0.32]
        assert len(before) >= 2
        assert (after == []) if mean else (len(after) >= 2)


def test_a_new_scaled_pressure_rate_restarts_the_pressure_mean(vehicle: VehicleDescription) -> None:
    """SR0_PRESSURE 0, then 10 by PARAM_SET: the first mean covers the samples since it came back."""
    with _imu_bench(vehicle, ParamTable(default_param_specs(vehicle))) as (board, gcs, feeder):
        got: list[tuple[int, float]] = []
        for k in range(80):
            for at, rate in ((10, 0.0), (40, 10.0)):
                if k == at:
                    real32 = mavlink.MAV_PARAM_TYPE_REAL32
                    gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"SR0_PRESSURE", rate, real32))
            feeder.pressure_pa = 120_000.0 if 10 <= k < 40 else 110_000.0  # 120 kPa while off
            if k % 2 == 0:
                feeder.publish([StaticPressure])
            board.tick(k * 0.01 + 0.001)
            for m in gcs.pump():
                if m.get_type() == "SCALED_PRESSURE":
                    got.append((k, float(getattr(m, "press_abs")) * 100.0))  # noqa: B009
        assert not [k for k, _ in got if 12 <= k < 40]  # off
        after = [pa for k, pa in got if k >= 40]
        assert len(after) >= 3
        assert after == pytest.approx([110_000.0] * len(after), abs=1.0)  # none of the 120 kPa


def test_a_new_scaled_imu_rate_restarts_the_acceleration_mean(vehicle: VehicleDescription) -> None:
    """The stream off and on again (SR0_RAW_SENS 0, then 20 by PARAM_SET): the first mean covers the
    samples since it came back, not the ones while it was off."""
    with _imu_bench(vehicle, ParamTable(default_param_specs(vehicle))) as (board, gcs, feeder):
        got: list[tuple[int, float]] = []
        for k in range(60):
            for at, rate in ((10, 0.0), (30, 20.0)):
                if k == at:
                    real32 = mavlink.MAV_PARAM_TYPE_REAL32
                    gcs.send(mavlink.MAVLink_param_set_message(1, 1, b"SR0_RAW_SENS", rate, real32))
            feeder.accel_m_s2 = (0.0, 0.0, -9.0 if 10 <= k < 30 else -10.0)  # -9 m/s^2 while off
            feeder.publish([RawImu])
            board.tick(k * 0.01 + 0.001)
            for m in gcs.pump():
                if m.get_type() == "SCALED_IMU":
                    got.append((k, float(getattr(m, "zacc"))))  # noqa: B009
        assert not [k for k, _ in got if 11 <= k < 30]  # off
        after = [zacc for k, zacc in got if k >= 30]
        assert len(after) >= 4
        assert after == pytest.approx([-10.0 / 9.80665 * 1000.0] * len(after), abs=2.0)  # none of the -9s
