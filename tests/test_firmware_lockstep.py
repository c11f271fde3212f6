"""Lockstep (DESIGN section 7): the board answers each plant sample, waits for the GCS on control ticks."""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from firmware_sim.board import Board, LockstepConfig
from firmware_sim.errors import LockstepTimeoutError
from firmware_sim.params import ParamTable, default_param_specs
from protocol.canbus import ActuatorCommand, CanNode, RawImu, StaticPressure, lockstep_transfer_id
from protocol.links import MemoryLink
from protocol.mavlink_codec import MavCodec, mavlink
from protocol.vehicle import VehicleDescription

_n = itertools.count()
STEP_US = 10_000  # the plant publishes IMU at 100 Hz


class LockstepRig:
    def __init__(
        self, vehicle: VehicleDescription, tmp_path: Path, timeout_s: float = 0.3, hold: bool = False
    ) -> None:
        self.vehicle = vehicle
        self.board_end, self.gcs_end = MemoryLink.pair(f"ls-{next(_n)}")
        channel = f"ls-{next(_n)}"
        self.buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
        ids = vehicle.can_node_ids
        params = ParamTable(default_param_specs(vehicle))
        self.board = Board(vehicle, params, self.board_end, CanNode(self.buses[0], ids["board"]),
                           lockstep=LockstepConfig(20.0, timeout_s, 0.01, hold_until_armed=hold))
        self.imu = CanNode(self.buses[1], ids["imu"])
        self.baro = CanNode(self.buses[1], ids["baro"])
        self.actuator = CanNode(self.buses[2], ids["actuator"])
        self.gcs = MavCodec(255, 190)
        self.k = 0

    def publish_step(self) -> tuple[int, int]:
        """The plant's samples of step k (RawIMU last); returns (k, time_usec)."""
        k, t_us = self.k, self.k * STEP_US
        tid = lockstep_transfer_id(k)
        self.baro.send(StaticPressure(101_325.0), transfer_id=tid)
        self.imu.send(RawImu(t_us, (0.0, 0.0, 0.0), (0.0, 0.0, -9.81)), transfer_id=tid)
        self.k += 1
        return k, t_us

    def resend(self) -> None:
        """The plant's resend of the last step (same values, same transfer id)."""
        k = self.k - 1
        tid = lockstep_transfer_id(k)
        self.baro.send(StaticPressure(101_325.0))
        self.imu.send(RawImu(k * STEP_US, (0.0, 0.0, 0.0), (0.0, 0.0, -9.81)), transfer_id=tid)

    def commands(self) -> list[tuple[ActuatorCommand, int]]:
        """Every ActuatorCommand on the bus so far (may be none)."""
        out = []
        while (got := self.actuator.recv_transfer(0.0)) is not None:
            if isinstance(got.message, ActuatorCommand):
                out.append((got.message, got.transfer_id))
        return out

    def gcs_messages(self) -> list[mavlink.MAVLink_message]:
        out: list[mavlink.MAVLink_message] = []
        while data := self.gcs_end.recv(0.0):
            out += self.gcs.decode(data)
        return out

    def answer(self) -> tuple[ActuatorCommand, int]:
        """The board's one ActuatorCommand of this step (the plant's own samples are skipped)."""
        cmds = []
        while (got := self.actuator.recv_transfer(0.0)) is not None:
            if isinstance(got.message, ActuatorCommand):
                cmds.append(got)
        assert len(cmds) == 1, f"one command per step, got {len(cmds)}"
        return cmds[0].message, cmds[0].transfer_id  # type: ignore[return-value]

    def gcs_send(self, msg: mavlink.MAVLink_message) -> None:
        self.gcs_end.send(self.gcs.encode(msg))

    def close(self) -> None:
        for b in self.buses:
            b.shutdown()
        self.board_end.close()
        self.gcs_end.close()


@pytest.fixture
def rig(vehicle: VehicleDescription, tmp_path: Path) -> Iterator[LockstepRig]:
    r = LockstepRig(vehicle, tmp_path)
    yield r
    r.close()


def _setpoint(t_us: int, seq: int, force: float) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_oat_vector_setpoint_message(
        1, 1, t_us, seq, [force] * 4, [0.0] * 4, mavlink.OAT_SETPOINT_FLAGS_LOCKSTEP)


def test_each_sample_is_answered_with_its_transfer_id_on_plant_time(rig: LockstepRig) -> None:
    for _ in range(40):  # across the 5-bit transfer-id wrap
        k, t_us = rig.publish_step()
        assert rig.board.lockstep_step() == pytest.approx(t_us / 1e6)
        cmd, tid = rig.answer()
        assert tid == lockstep_transfer_id(k)
        assert cmd.thruster_pwm(rig.vehicle)[0] == (rig.vehicle.esc.pwm_neutral_us,) * 4  # disarmed


def test_armed_control_ticks_wait_for_the_answering_setpoint(
    rig: LockstepRig, vehicle: VehicleDescription
) -> None:
    rig.gcs_send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, 8, 0, 0, 0, 3))
    for _ in range(3):
        rig.publish_step()
        rig.board.lockstep_step()
        rig.answer()
    rig.gcs_send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                      1, 0, 0, 0, 0, 0, 0))
    rig.publish_step()
    rig.board.lockstep_step()
    rig.answer()
    assert rig.board.armed
    seq = 0
    for _ in range(20):
        k, t_us = rig.publish_step()
        if t_us % 50_000 == 0:  # control tick at 20 Hz: the GCS answers this sample's time
            seq += 1
            rig.gcs_send(_setpoint(t_us, seq, 1.0 + 0.1 * seq))
        rig.board.lockstep_step()
        cmd, tid = rig.answer()
        assert tid == lockstep_transfer_id(k)
        if t_us % 50_000 == 0:
            want = round(vehicle.esc.pwm_from_thrust(1.0 + 0.1 * seq))
            assert cmd.thruster_pwm(vehicle)[0] == (float(want),) * 4
    assert rig.board.armed


def test_silent_gcs_on_a_control_tick_is_a_clear_timeout_error(rig: LockstepRig) -> None:
    rig.gcs_send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, 8, 0, 0, 0, 3))
    rig.publish_step()
    rig.board.lockstep_step()
    rig.gcs_send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                      1, 0, 0, 0, 0, 0, 0))
    while True:
        _, t_us = rig.publish_step()
        if t_us % 50_000 == 0 and rig.board.armed:
            break
        rig.board.lockstep_step()
    t0 = time.monotonic()
    with pytest.raises(LockstepTimeoutError, match="GCS"):
        rig.board.lockstep_step()
    assert 0.3 <= time.monotonic() - t0 < 2.0  # the configured wall-clock timeout, not a hang


def test_silent_plant_is_a_clear_timeout_error(rig: LockstepRig) -> None:
    t0 = time.monotonic()
    with pytest.raises(LockstepTimeoutError, match="plant"):
        rig.board.lockstep_step()
    assert time.monotonic() - t0 < 2.0


def test_a_resent_sample_is_not_answered_twice(rig: LockstepRig) -> None:
    k, t_us = rig.publish_step()
    assert rig.board.lockstep_step() == pytest.approx(t_us / 1e6)
    assert [tid for _, tid in rig.commands()] == [lockstep_transfer_id(k)]
    rig.resend()  # the plant resent step k before our answer reached it
    k2, t2_us = rig.publish_step()
    assert rig.board.lockstep_step() == pytest.approx(t2_us / 1e6)  # step k + 1, not k again
    assert [tid for _, tid in rig.commands()] == [lockstep_transfer_id(k2)]
    assert rig.board.samples_resent_ignored == 1


def test_the_first_sample_is_held_until_the_gcs_arms(
    vehicle: VehicleDescription, tmp_path: Path
) -> None:
    """Deterministic start: plant time stands still while the GCS starts; heartbeat, params, arming served."""
    import threading

    rig = LockstepRig(vehicle, tmp_path, timeout_s=5.0, hold=True)
    try:
        rig.publish_step()  # step 0
        result: dict[str, object] = {}
        worker = threading.Thread(target=lambda: result.setdefault("t", rig.board.lockstep_step()))
        worker.start()
        hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, 8, 0, 0, 0, 3)
        seen: list[mavlink.MAVLink_message] = []
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            rig.gcs_send(hb)
            rig.resend()  # the waiting plant resends step 0 (its sensors stay fresh by these)
            rig.gcs_send(mavlink.MAVLink_param_request_read_message(1, 1, b"FS_GCS_TIMEOUT", -1))
            time.sleep(0.2)
            seen += rig.gcs_messages()
        assert rig.commands() == [], "step 0 must not be answered before the board is armed"
        kinds = [m.get_type() for m in seen]
        assert "HEARTBEAT" in kinds and "PARAM_VALUE" in kinds
        imus = [m for m in seen if m.get_type() == "SCALED_IMU"]
        assert len(imus) >= 3 and {m.time_boot_ms for m in imus} == {0}  # the held sample, repeated
        assert kinds.index("SCALED_PRESSURE") < kinds.index("SCALED_IMU")
        rig.gcs_send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                          1, 0, 0, 0, 0, 0, 0))
        deadline = time.monotonic() + 2.0
        while not rig.board.armed and time.monotonic() < deadline:
            time.sleep(0.01)
        assert rig.board.armed
        assert rig.commands() == []  # armed: step 0 is a control tick, it waits for the GCS
        rig.gcs_send(_setpoint(0, 1, 2.0))
        worker.join(5.0)
        assert result["t"] == 0.0
        (cmd, tid), = rig.commands()
        assert tid == lockstep_transfer_id(0)
        assert cmd.thruster_pwm(vehicle)[0] == (float(round(vehicle.esc.pwm_from_thrust(2.0))),) * 4
        # from here on plant time: step 1 (not a control tick) is answered at once, armed
        rig.publish_step()
        assert rig.board.lockstep_step() == pytest.approx(0.01)
        assert rig.board.armed and len(rig.commands()) == 1
    finally:
        rig.close()


def _scaled_imu_with(
    vehicle: VehicleDescription, tmp_path: Path, resend_at: int | None
) -> list[tuple[int, int]]:
    """(time_boot_ms, zacc) of every SCALED_IMU over 11 lockstep steps, each sample its own acceleration;
    with ``resend_at``, the plant's resend of that step arrives before the next step."""
    rig = LockstepRig(vehicle, tmp_path)
    try:
        for k in range(11):
            tid = lockstep_transfer_id(k)
            sample = RawImu(k * STEP_US, (0.0, 0.0, 0.0), (0.0, 0.0, -9.0 - 0.1 * k))
            rig.baro.send(StaticPressure(101_325.0), transfer_id=tid)
            rig.imu.send(sample, transfer_id=tid)
            rig.board.lockstep_step()
            if k == resend_at:  # the plant resends while it waits (a stall of its wall-clock timeout)
                rig.imu.send(sample, transfer_id=tid)
        return [(m.time_boot_ms, m.zacc) for m in rig.gcs_messages() if m.get_type() == "SCALED_IMU"]
    finally:
        rig.close()


def _scaled_pressure_with(
    vehicle: VehicleDescription, tmp_path: Path, resend_at: int | None
) -> list[tuple[int, float]]:
    """(time_boot_ms, press_abs) of every SCALED_PRESSURE over 21 lockstep steps, a pressure sample on
    every other step (50 Hz), each its own value; with ``resend_at``, the plant's resend of that whole
    step (pressure, then IMU) arrives before the next step."""
    rig = LockstepRig(vehicle, tmp_path)
    try:
        for k in range(21):
            tid = lockstep_transfer_id(k)
            sample = RawImu(k * STEP_US, (0.0, 0.0, 0.0), (0.0, 0.0, -9.81))
            pressure = StaticPressure(101_325.0 + 1000.0 * k) if k % 2 == 0 else None
            if pressure is not None:
                rig.baro.send(pressure, transfer_id=tid)
            rig.imu.send(sample, transfer_id=tid)
            rig.board.lockstep_step()
            if k == resend_at:  # the plant resends while it waits (a stall of its wall-clock timeout)
                if pressure is not None:
                    rig.baro.send(pressure, transfer_id=tid)
                rig.imu.send(sample, transfer_id=tid)
        msgs = rig.gcs_messages()
        return [(m.time_boot_ms, m.press_abs) for m in msgs if m.get_type() == "SCALED_PRESSURE"]
    finally:
        rig.close()


def test_a_resent_pressure_does_not_weigh_in_the_scaled_pressure_mean(
    vehicle: VehicleDescription, tmp_path: Path
) -> None:
    """BARO_MEAN averages each step's pressure once: a run with a resend sends what one without does."""
    plain = _scaled_pressure_with(vehicle, tmp_path, None)
    assert len(plain) >= 2
    # the means move with the samples (not the newest held), so a double count would show
    assert len({p for _, p in plain}) == len(plain)
    assert _scaled_pressure_with(vehicle, tmp_path, 12) == plain
    # each at its samples' mean plant time: sample k (every other step) is 101325 + 1000 k Pa at k x 10 ms
    for stamp_ms, press_hpa in plain:
        mean_k = (press_hpa * 100.0 - 101_325.0) / 1000.0
        assert stamp_ms == pytest.approx(mean_k * STEP_US / 1000.0, abs=0.5), (stamp_ms, mean_k)


def test_a_resent_sample_does_not_weigh_in_the_scaled_imu_mean(
    vehicle: VehicleDescription, tmp_path: Path
) -> None:
    """INS_ACC_MEAN averages each sample once: a run with a resend sends the SCALED_IMU of one without."""
    plain = _scaled_imu_with(vehicle, tmp_path, None)
    assert len(plain) >= 2
    assert _scaled_imu_with(vehicle, tmp_path, 7) == plain
