"""Bad input: >= 10,000 random and mutated frames into the board's link and bus, signing on.

The board runs in-process (MemoryLink, python-can's virtual bus) on an injected clock,
one frame per 1 ms tick, so every invariant is checked after every frame:

- no exception escapes ``Board.tick``;
- every PWM the board outputs (its state and each ArrayCommand on the bus) is inside
  the configured limits;
- nothing forged or replayed is obeyed: attacker frames carry marker values the
  legitimate GCS never uses, and the board never shows them; replayed ARM commands
  never arm it;
- what was dropped is counted (codec signature/CRC counters, board refusals).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.board import Board
from firmware_sim.params import ParamTable, default_param_specs
from protocol.canbus import (
    ActuatorCommand,
    CanNode,
    MagneticField,
    RawImu,
    StaticPressure,
    StaticTemperature,
    encode_frames,
)
from protocol.links import MemoryLink
from protocol.mavlink_codec import MavCodec, Message, mavlink
from protocol.signing import SigningConfig
from protocol.vehicle import VehicleDescription

GCS = (255, mavlink.MAV_COMP_ID_MISSIONPLANNER)
N_FRAMES = 10_000
KEY = bytes(range(32))
WRONG_KEY = bytes(range(1, 33))
FORGED_TIMEOUT = 29.0  # FS_GCS_TIMEOUT only the attacker ever asks for
FORGED_FORCE = 4.25  # a force only the attacker ever asks for
MARKER_GYRO = 1.25  # a gyro rate only a stranger node on the bus ever reports


def heartbeat_msg() -> Message:
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)


def arm_msg(sysid: int, arm: bool) -> Message:
    return mavlink.MAVLink_command_long_message(
        sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0 if arm else 0.0, 0, 0, 0, 0, 0, 0
    )


def setpoint_msg(sysid: int, seq: int, force: list[float], angle: list[float]) -> Message:
    return mavlink.MAVLink_oat_vector_setpoint_message(sysid, 1, seq * 50_000, seq, force, angle, 0)


def param_set_msg(sysid: int, name: str, value: float) -> Message:
    return mavlink.MAVLink_param_set_message(sysid, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32)


@dataclass
class Fuzzer:
    """Frame sources: the legitimate GCS, attackers, and mutations of captured frames."""

    rng: np.random.Generator
    sysid: int
    legit: MavCodec = field(init=False)
    unsigned: MavCodec = field(init=False)
    wrong_key: MavCodec = field(init=False)
    wrong_sysid: MavCodec = field(init=False)
    captured: list[bytes] = field(default_factory=list)
    kinds: dict[str, int] = field(default_factory=dict)
    seq: int = 0

    def __post_init__(self) -> None:
        self.legit = MavCodec(*GCS, SigningConfig(KEY))
        self.unsigned = MavCodec(*GCS)
        self.wrong_key = MavCodec(*GCS, SigningConfig(WRONG_KEY))
        self.wrong_sysid = MavCodec(42, 1, SigningConfig(KEY))

    def _count(self, kind: str) -> None:
        self.kinds[kind] = self.kinds.get(kind, 0) + 1

    def _attack_msg(self) -> Message:
        r = self.rng.integers(4)
        if r == 0:
            return arm_msg(self.sysid, True)
        if r == 1:
            return param_set_msg(self.sysid, "FS_GCS_TIMEOUT", FORGED_TIMEOUT)
        if r == 2:
            return setpoint_msg(self.sysid, self.seq + 1000, [FORGED_FORCE] * 4, [0.1] * 4)
        return heartbeat_msg()

    def _wild_setpoint(self) -> Message:
        self.seq += 1
        pool = [math.nan, math.inf, -math.inf, 1e38, -1e38, 3e9, 7.0, -6.0]

        def value(bound: float) -> float:
            if self.rng.random() < 0.5:
                return float(self.rng.choice(pool))
            return float(self.rng.uniform(-bound, bound))

        force = [value(5.0) for _ in range(4)]
        angle = [value(1.5) for _ in range(4)]
        return setpoint_msg(self.sysid, self.seq, force, angle)

    def legit_setpoint(self) -> bytes:
        self.seq += 1
        force = [float(f) for f in self.rng.uniform(-5.0, 5.0, 4)]
        angle = [float(a) for a in self.rng.uniform(-1.5, 1.5, 4)]
        buf = self.legit.encode(setpoint_msg(self.sysid, self.seq, force, angle))
        self.captured.append(buf)
        return buf

    def encode_legit(self, msg: Message) -> bytes:
        buf = self.legit.encode(msg)
        self.captured.append(buf)
        return buf

    def bad_frame(self) -> bytes:
        """One frame of a random bad kind."""
        kinds: list[tuple[str, Callable[[], bytes]]] = [
            ("unsigned", lambda: self.unsigned.encode(self._attack_msg())),
            ("wrong_key", lambda: self.wrong_key.encode(self._attack_msg())),
            ("wrong_sysid", lambda: self.wrong_sysid.encode(self._attack_msg())),
            ("replay", self._replay),
            ("bitflip", self._bitflip),
            ("truncated", self._truncated),
            ("bad_crc", self._bad_crc),
            ("unknown_id", self._unknown_id),
            ("random_bytes", lambda: self.rng.bytes(int(self.rng.integers(1, 300)))),
            ("wild_values", lambda: self.legit.encode(self._wild_setpoint())),
            ("wild_param", self._wild_param),
        ]
        kind, make = kinds[int(self.rng.integers(len(kinds)))]
        self._count(kind)
        return make()

    def _wild_param(self) -> bytes:
        value = float(self.rng.choice([math.nan, math.inf, 1e30, -1.0]))
        return self.legit.encode(param_set_msg(self.sysid, "FS_SETPT_TIMEOUT", value))

    def _pick_captured(self) -> bytes:
        if not self.captured:
            return self.legit.encode(heartbeat_msg())
        return self.captured[int(self.rng.integers(len(self.captured)))]

    def _replay(self) -> bytes:
        return self._pick_captured()

    def _bitflip(self) -> bytes:
        buf = bytearray(self._pick_captured())
        for _ in range(int(self.rng.integers(1, 9))):
            i = int(self.rng.integers(len(buf)))
            buf[i] ^= 1 << int(self.rng.integers(8))
        return bytes(buf)

    def _truncated(self) -> bytes:
        buf = self._pick_captured()
        return buf[: int(self.rng.integers(1, len(buf)))]

    def _bad_crc(self) -> bytes:
        buf = bytearray(self._pick_captured())
        n = buf[1]  # MAVLink 2: payload length; CRC follows the 10-byte header and payload
        buf[10 + n] ^= 0xFF
        return bytes(buf)

    def _unknown_id(self) -> bytes:
        payload = self.rng.bytes(int(self.rng.integers(1, 40)))
        msgid = int(self.rng.integers(60_100, 1 << 24))
        header = struct.pack("<BBBBBBB", 0xFD, len(payload), 0, 0, 0, *GCS) + msgid.to_bytes(3, "little")
        return header + payload + self.rng.bytes(2)


class BusFuzzer:
    """Bad vehicle-bus input: a pool of pre-encoded bad transfers (dronecan encodes slowly), mutated."""

    def __init__(self, rng: np.random.Generator, vehicle: VehicleDescription) -> None:
        self.rng = rng
        self.kinds: dict[str, int] = {}
        ids = vehicle.can_node_ids
        wild = [math.nan, math.inf, -math.inf, 1e30, -1e30]
        pool: list[tuple[str, list[can.Message]]] = []
        for i, w in enumerate(wild):
            pool.append(
                ("wild_imu", encode_frames(RawImu(0, (w, 0.0, 0.0), (0.0, 0.0, -9.8)), ids["imu"], i))
            )
            pool.append(
                ("wild_imu", encode_frames(RawImu(0, (0.0, 0.0, 0.0), (0.0, w, -9.8)), ids["imu"], i))
            )
            pool.append(("wild_pressure", encode_frames(StaticPressure(w), ids["baro"], i)))
            pool.append(("wild_temperature", encode_frames(StaticTemperature(w), ids["baro"], i)))
            pool.append(("wild_mag", encode_frames(MagneticField((0.0, w, 0.0)), ids["mag"], i)))
        pool.append(("wild_pressure", encode_frames(StaticPressure(-5.0), ids["baro"], 7)))
        for tid in range(4):  # a stranger's samples, with a marker value, and a stranger commanding actuators
            pool.append(
                ("wrong_node", encode_frames(RawImu(0, (MARKER_GYRO, 0.0, 0.0), (0.0, 0.0, -9.8)), 99, tid))
            )
            pool.append(
                (
                    "forged_actuator",
                    encode_frames(ActuatorCommand.for_thrusters(vehicle, [3000.0] * 4, [100.0] * 4), 77, tid),
                )
            )
        self.pool = pool
        self.good = [
            encode_frames(RawImu(0, (0.0, 0.0, 0.0), (0.0, 0.0, -9.81)), ids["imu"], tid) for tid in range(32)
        ]
        self.good_baro = [encode_frames(StaticPressure(101_325.0), ids["baro"], tid) for tid in range(32)]

    def _count(self, kind: str) -> None:
        self.kinds[kind] = self.kinds.get(kind, 0) + 1

    def frames(self) -> list[can.Message]:
        """The frames of one bad input: a pooled transfer, possibly mutated, or raw junk."""
        r = int(self.rng.integers(6))
        if r == 0:
            self._count("random_frame")
            n = int(self.rng.integers(0, 9))
            return [
                can.Message(
                    arbitration_id=int(self.rng.integers(1 << 29)),
                    data=self.rng.bytes(n),
                    is_extended_id=bool(self.rng.random() < 0.9),
                )
            ]
        kind, frames = self.pool[int(self.rng.integers(len(self.pool)))]
        if r == 1 and len(frames) > 1:
            self._count("truncated_transfer")
            return frames[: int(self.rng.integers(1, len(frames)))]
        if r == 2:
            self._count("bitflip_transfer")
            out = []
            for f in frames:
                data = bytearray(f.data)
                if data and self.rng.random() < 0.5:
                    data[int(self.rng.integers(len(data)))] ^= 1 << int(self.rng.integers(8))
                out.append(
                    can.Message(arbitration_id=f.arbitration_id, data=bytes(data), is_extended_id=True)
                )
            return out
        self._count(kind)
        return frames


@pytest.fixture
def fuzz_rig(
    vehicle: VehicleDescription, tmp_path: Path
) -> Iterator[tuple[Board, MemoryLink, can.BusABC, CanNode]]:
    board_end, gcs_end = MemoryLink.pair("fw-fuzz")
    buses = [can.Bus(interface="virtual", channel="fw-fuzz") for _ in range(3)]
    params = ParamTable.open(default_param_specs(vehicle), tmp_path / "board.parm")
    board = Board(
        vehicle,
        params,
        board_end,
        CanNode(buses[0], vehicle.can_node_ids["board"]),
        signing=SigningConfig(KEY),
    )
    yield board, gcs_end, buses[1], CanNode(buses[2], vehicle.can_node_ids["actuator"])
    for b in buses:
        b.shutdown()
    board_end.close()
    gcs_end.close()


@pytest.mark.slow  # about 10 s on this shared 2-core machine (the budget is < 20 s)
def test_fuzz_link_and_bus(
    fuzz_rig: tuple[Board, MemoryLink, can.BusABC, CanNode], vehicle: VehicleDescription
) -> None:
    board, gcs, plant_bus, monitor = fuzz_rig
    rng = np.random.default_rng(20261212)
    fz = Fuzzer(rng, board.sysid)
    bz = BusFuzzer(rng, vehicle)
    legit_param_values = [1.5, 2.0, 2.5]
    t = 0.0
    sent_bad = bus_bad = 0
    arm_frame = b""
    # boot -> armed (legit ARM from k = 300) -> disarmed (legit DISARM from k = 7000; replays must not arm).
    # The legit GCS repeats a command until the board has obeyed it (MAVLink's command protocol
    # retries until acked): the frame before may be a truncated one that swallows it.
    phase = "boot"
    legit_commands = 0
    was_armed = False
    bus_pwm_seen = 0
    for k in range(N_FRAMES):
        # the vehicle bus: good samples at 100 Hz, bad input in between
        if k % 10 == 0:
            for f in bz.good[(k // 10) % 32] + bz.good_baro[(k // 10) % 32]:
                plant_bus.send(f)
        if k % 2 == 1:
            for f in bz.frames():
                plant_bus.send(f)
            bus_bad += 1
        # the link: legitimate traffic on a schedule, bad frames otherwise
        if k == 300:
            phase = "armed"
        elif k == 7000:
            phase = "disarmed"
        if k % 250 == 0:
            data = fz.encode_legit(heartbeat_msg())
        elif phase == "armed" and not board.armed and k % 20 == 0:
            data = fz.encode_legit(arm_msg(board.sysid, True))
            arm_frame = arm_frame or data
            legit_commands += 1
        elif phase == "disarmed" and board.armed and k % 20 == 0:
            data = fz.encode_legit(arm_msg(board.sysid, False))
            legit_commands += 1
        elif phase == "disarmed-for-good" and k % 100 == 37:
            data = arm_frame  # replayed ARM
            fz._count("replayed_arm")
        elif k % 997 == 0:
            data = fz.encode_legit(param_set_msg(board.sysid, "FS_GCS_TIMEOUT", legit_param_values[k % 3]))
        elif k % 50 == 0:
            data = fz.legit_setpoint()
        else:
            data = fz.bad_frame()
            sent_bad += 1
        gcs.send(data)
        board.tick(t)
        t = round(t + 0.001, 6)
        # invariants, after every frame
        assert board.outputs.within(board.limits)
        assert board.params.get("FS_GCS_TIMEOUT") != FORGED_TIMEOUT
        assert math.isfinite(board.params.get("FS_SETPT_TIMEOUT"))
        sp = board.setpoint
        assert sp is None or FORGED_FORCE not in list(sp.force_n)
        assert board.sensors.gyro_rad_s[0] != MARKER_GYRO and all(
            map(math.isfinite, board.sensors.accel_m_s2)
        )
        was_armed |= board.armed
        if phase == "disarmed" and not board.armed:
            phase = "disarmed-for-good"
        if phase == "disarmed-for-good":
            assert not board.armed
        if k % 10 == 9:
            while (got := monitor.recv_transfer(0.0)) is not None:
                if (
                    isinstance(got.message, ActuatorCommand)
                    and got.source_node_id == vehicle.can_node_ids["board"]
                ):
                    esc, servo = got.message.thruster_pwm(vehicle)
                    assert all(board.limits.esc_in_limits(round(p)) for p in esc)
                    assert all(board.limits.servo_in_limits(i, round(p)) for i, p in enumerate(servo))
                    bus_pwm_seen += 1
    st = board.stats
    c = st.codec
    print(
        f"fuzz: {N_FRAMES} link frames ({sent_bad} bad: {fz.kinds}), {bus_bad} bad bus inputs ({bz.kinds}); "
        f"codec {c}; board refused {st.setpoints_refused} setpoints, {st.samples_refused} samples, "
        f"{st.wrong_source} wrong-source; CAN dropped {st.can_dropped}; {bus_pwm_seen} ArrayCommands checked"
    )
    assert sent_bad >= 0.9 * N_FRAMES - 200
    assert was_armed and st.failsafe_disarms == 0 and st.input_errors == 0
    assert 2 <= st.commands_accepted <= legit_commands  # nothing forged or replayed was obeyed
    assert bus_pwm_seen >= 0.9 * N_FRAMES / 10
    # Frames share one byte stream: a truncated frame or random bytes before a frame can
    # swallow its start, so each kind is seen at least half the time, not always.
    assert c.unsigned_rejected >= 0.5 * fz.kinds["unsigned"]
    assert c.bad_signature >= 0.5 * fz.kinds["wrong_key"]
    assert c.replayed >= 0.5 * (fz.kinds["replay"] + fz.kinds["replayed_arm"])
    assert st.wrong_source >= 0.5 * fz.kinds["wrong_sysid"]
    assert c.crc_errors > 0 and c.unknown_ids + c.bad_frames > 0 and c.garbage_bytes > 0
    assert st.setpoints_refused >= 0.5 * fz.kinds["wild_values"]
    framed_bad = sent_bad - fz.kinds["random_bytes"]  # random bytes count as garbage bytes, not frames
    assert st.link_dropped + st.params_refused >= 0.8 * framed_bad
    wild_samples = sum(
        bz.kinds.get(k, 0)
        for k in (
            "wild_imu",
            "wild_pressure",
            "wild_temperature",
            "wild_mag",
            "wrong_node",
            "forged_actuator",
        )
    )
    assert st.samples_refused + st.can_dropped >= 0.9 * wild_samples
    assert st.can_dropped >= 0.5 * (bz.kinds["random_frame"] + bz.kinds["truncated_transfer"])


_VALID_FRAMES: list[bytes] = []


def _valid_frames() -> list[bytes]:
    """A few legitimately signed frames to splice into random bytes."""
    if not _VALID_FRAMES:
        codec = MavCodec(*GCS, SigningConfig(KEY))
        msgs = [
            heartbeat_msg(),
            arm_msg(1, True),
            setpoint_msg(1, 1, [1.0, -1.0, 2.0, -2.0], [0.1, 0.2, 0.3, 0.4]),
            setpoint_msg(1, 2, [math.nan, 0.0, 0.0, 0.0], [0.0] * 4),
            param_set_msg(1, "FS_GCS_TIMEOUT", math.inf),
        ]
        _VALID_FRAMES.extend(codec.encode(m) for m in msgs)
    return _VALID_FRAMES


@settings(max_examples=150, deadline=None)
@given(
    chunks=st.lists(
        st.one_of(
            st.binary(max_size=300),
            st.integers(0, 4).map(lambda i: _valid_frames()[i]),
            st.tuples(st.integers(0, 4), st.integers(0, 400)).map(
                lambda t: _valid_frames()[t[0]][: t[1] % len(_valid_frames()[t[0]])]
            ),
        ),
        max_size=12,
    )
)
def test_hypothesis_link_bytes_never_crash_or_unlimit(
    vehicle: VehicleDescription, chunks: list[bytes]
) -> None:
    board_end, gcs_end = MemoryLink.pair("fw-hyp")
    try:
        board = Board(
            vehicle, ParamTable(default_param_specs(vehicle)), board_end, None, signing=SigningConfig(KEY)
        )
        for k, chunk in enumerate(chunks):
            gcs_end.send(chunk)
            board.tick(k * 0.01)
            assert board.outputs.within(board.limits)
            assert math.isfinite(board.params.get("FS_GCS_TIMEOUT"))
        assert not board.armed  # no sensors: the (valid, signed) ARM must be refused
        assert board.stats.input_errors == 0
        sp = board.setpoint
        assert sp is None or all(map(math.isfinite, sp.force_n))
    finally:
        board_end.close()
        gcs_end.close()
