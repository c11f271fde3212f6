"""The board in-process: MemoryLink to a GCS codec, an injected clock."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from firmware_sim.board import Board
from firmware_sim.params import ParamTable, default_param_specs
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


@pytest.fixture
def rig(vehicle: VehicleDescription, tmp_path: Path) -> Iterator[tuple[Board, Gcs]]:
    board_end, gcs_end = MemoryLink.pair("fw-test")
    params = ParamTable.open(default_param_specs(vehicle), tmp_path / "board.parm")
    board = Board(vehicle, params, board_end, None)
    gcs = Gcs(gcs_end, MavCodec(GCS_SYSID, GCS_COMPID))
    yield board, gcs
    board_end.close()
    gcs_end.close()


def _run(board: Board, t0_s: float, t1_s: float, dt_s: float = 0.01) -> float:
    t = t0_s
    while t < t1_s - 1e-12:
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
