"""The vehicle-bus contract: IFACE:CHANNEL, DroneCAN messages, reassembly, garbage, lockstep."""

from __future__ import annotations

import argparse
import os
import select
import threading
import uuid
from collections.abc import Iterator
from typing import Any

import can
import dronecan
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.canbus import (
    ACCEPTED_INTERFACES,
    ActuatorCommand,
    BufferedSerialBus,
    CanMessage,
    CanNode,
    CanSpec,
    CanSpecError,
    EscStatus,
    FdSerialBus,
    MagneticField,
    NodeStatus,
    RawImu,
    StaticPressure,
    StaticTemperature,
    add_can_arguments,
    batched,
    bus_from_args,
    encode_frame_data,
    encode_frames,
    lockstep_transfer_id,
    open_bus,
    parse_can_spec,
    serial_frame_bytes,
)
from protocol.vehicle import VehicleDescription


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """Two python-can virtual buses on one fresh channel."""
    channel = f"test-{uuid.uuid4().hex[:8]}"
    a, b = open_bus(f"virtual:{channel}"), open_bus(f"virtual:{channel}")
    yield a, b
    a.shutdown()
    b.shutdown()


def f16(x: float) -> float:
    return float(np.float16(x))


# ---------------------------------------------------------------- IFACE:CHANNEL


@pytest.mark.parametrize(
    ("text", "spec"),
    [
        ("virtual:oat0", CanSpec("virtual", "oat0")),
        ("serial:/dev/pts/5", CanSpec("serial", "/dev/pts/5")),
        ("socketcan:can0", CanSpec("socketcan", "can0")),
    ],
)
def test_parse_can_spec(text: str, spec: CanSpec) -> None:
    assert parse_can_spec(text) == spec
    assert str(spec) == text


@pytest.mark.parametrize("text", ["vcan0", "pcan:PCAN_USBBUS1", "virtual:", ":can0"])
def test_bad_can_spec_names_the_accepted_interfaces(text: str) -> None:
    with pytest.raises(CanSpecError) as err:
        parse_can_spec(text)
    for name in ACCEPTED_INTERFACES:
        assert name in str(err.value)


def test_can_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    add_can_arguments(parser)
    assert parser.parse_args([]).can == CanSpec("virtual", "oat0")
    args = parser.parse_args(["--can", "serial:/dev/pts/9", "--can-baud", "1000000"])
    assert args.can == CanSpec("serial", "/dev/pts/9") and args.can_baud == 1000000
    with pytest.raises(SystemExit):
        parser.parse_args(["--can", "kvaser:0"])
    assert "accepted: virtual, serial, socketcan" in capsys.readouterr().err


def test_bus_from_args_opens_virtual() -> None:
    parser = argparse.ArgumentParser()
    add_can_arguments(parser)
    bus = bus_from_args(parser.parse_args(["--can", "virtual:from-args"]))
    try:
        assert isinstance(bus, can.BusABC)
    finally:
        bus.shutdown()


def test_unopenable_bus_is_a_clear_error() -> None:
    with pytest.raises(CanSpecError, match="cannot open CAN bus serial:/dev/no-such-tty"):
        open_bus("serial:/dev/no-such-tty")


# ---------------------------------------------------------------- messages


def _samples() -> list[CanMessage]:
    return [
        ActuatorCommand(((0, 1500.0), (1, 1100.0), (4, 500.0), (7, 2500.0))),
        RawImu(
            timestamp_usec=123_456_789_012,
            gyro_rad_s=(0.01, -0.2, 3.0),
            accel_m_s2=(0.1, -0.3, 9.81),
            integration_interval_s=0.01,
            gyro_integral_rad=(1e-4, -2e-3, 3e-2),
            accel_integral_m_s=(1e-3, -3e-3, 0.0981),
        ),
        StaticPressure(112_345.67, 4.0),
        StaticTemperature(288.15, 0.25),
        MagneticField((0.21, -0.05, 0.43), sensor_id=2),
        EscStatus(esc_index=3, rpm=-1200, voltage_v=15.9, current_a=2.5, temperature_k=310.0, error_count=7),
        NodeStatus(
            uptime_s=3600,
            health=NodeStatus.HEALTH_WARNING,
            mode=NodeStatus.MODE_OPERATIONAL,
            vendor_status=42,
        ),
    ]


@pytest.mark.parametrize("message", _samples(), ids=lambda m: type(m).__name__)
def test_every_message_round_trips(message: CanMessage, buses: tuple[can.BusABC, can.BusABC]) -> None:
    tx, rx = CanNode(buses[0], 10), CanNode(buses[1], 20)
    tid = tx.send(message)
    got = rx.recv_transfer(1.0)
    assert got is not None
    assert got.source_node_id == 10 and got.transfer_id == tid
    assert type(got.message) is type(message)
    if isinstance(message, StaticPressure):
        assert got.message == StaticPressure(float(np.float32(message.pressure_pa)), message.variance_pa2)
    elif isinstance(message, StaticTemperature):
        assert got.message == StaticTemperature(f16(message.temperature_k), message.variance_k2)
    elif isinstance(message, RawImu):
        assert isinstance(got.message, RawImu)
        assert got.message.timestamp_usec == message.timestamp_usec
        assert got.message.gyro_rad_s == tuple(f16(v) for v in message.gyro_rad_s)
        assert got.message.accel_integral_m_s == tuple(
            float(np.float32(v)) for v in message.accel_integral_m_s
        )
    elif isinstance(message, MagneticField):
        assert got.message == MagneticField(tuple(f16(v) for v in message.field_ga), 2)  # type: ignore[arg-type]
    elif isinstance(message, EscStatus):
        assert got.message == EscStatus(3, -1200, f16(15.9), 2.5, 310.0, 7, 0)
    else:
        assert got.message == message  # exact in float16: 500, 1100, 1500, 2500 us; integers
    assert rx.stats.transfers_in == 1 and rx.stats.dropped == 0
    assert tx.stats.transfers_out == 1 and tx.stats.frames_out == rx.stats.frames_in


def test_actuator_command_uses_the_vehicle_channel_map(
    vehicle: VehicleDescription, buses: tuple[can.BusABC, can.BusABC]
) -> None:
    esc = [vehicle.esc.pwm_from_thrust(f) for f in (2.0, -1.0, 0.0, 4.5)]
    servo = [vehicle.servo.pwm_from_angle(i, a) for i, a in enumerate((0.3, -0.7, 1.2, -1.5))]
    cmd = ActuatorCommand.for_thrusters(vehicle, esc, servo)
    assert {i for i, _ in cmd.pwm_us} == {t.esc_channel for t in vehicle.thrusters} | {
        t.servo_channel for t in vehicle.thrusters
    }
    CanNode(buses[0], vehicle.can_node_ids["board"]).send(cmd)
    got = CanNode(buses[1], vehicle.can_node_ids["actuator"]).recv(1.0)
    assert isinstance(got, ActuatorCommand)
    esc_rx, servo_rx = got.thruster_pwm(vehicle)
    # float16 on the wire: 1 us steps below 2048 us, 2 us above (DSDL saturated float16)
    np.testing.assert_allclose(esc_rx, esc, atol=0.5)
    np.testing.assert_allclose(servo_rx, servo, atol=1.0)
    assert vehicle.esc.pwm_min_us <= min(esc_rx) and max(esc_rx) <= vehicle.esc.pwm_max_us


def test_actuator_command_refuses_bad_values() -> None:
    with pytest.raises(ValueError, match="not finite"):
        ActuatorCommand(((0, float("nan")),))
    with pytest.raises(ValueError, match="at most 15"):
        ActuatorCommand(tuple((i, 1500.0) for i in range(16)))


def test_interleaved_multi_frame_transfers_are_reassembled(buses: tuple[can.BusABC, can.BusABC]) -> None:
    imu_a = RawImu(1000, (0.5, 0.25, 0.125), (1.0, 2.0, 4.0))
    imu_b = RawImu(2000, (-0.5, -0.25, -0.125), (-1.0, -2.0, -4.0))
    fa, fb = encode_frames(imu_a, 30, 1), encode_frames(imu_b, 31, 1)
    assert len(fa) > 1 and len(fa) == len(fb)
    for x, y in zip(fa, fb, strict=True):
        buses[0].send(x)
        buses[0].send(y)
    rx = CanNode(buses[1], 10)
    got = [rx.recv_transfer(1.0) for _ in range(2)]
    assert {(g.source_node_id, g.message) for g in got if g} == {(30, imu_a), (31, imu_b)}


# ---------------------------------------------------------------- garbage


def test_defects_are_dropped_and_counted(buses: tuple[can.BusABC, can.BusABC]) -> None:
    bus, rx = buses[0], CanNode(buses[1], 10, transfer_timeout_s=0.0)
    good = encode_frames(StaticPressure(101_325.0), 31, 0)[0]
    imu = encode_frames(RawImu(5, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81)), 30, 2)
    # a multi-frame transfer with a corrupted byte: transfer CRC mismatch
    corrupt = [can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=True) for f in imu]
    corrupt[2].data[0] ^= 0x55
    for f in corrupt:
        bus.send(f)
    bus.send(imu[3])  # a continuation frame whose transfer never started
    bus.send(can.Message(arbitration_id=0x123, data=b"\x01\xc0", is_extended_id=False))  # 11-bit id
    bus.send(can.Message(arbitration_id=good.arbitration_id, data=b"", is_extended_id=True))  # empty
    # a type dronecan knows and the contract does not: uavcan.equipment.gnss.Fix2
    fix = dronecan.transport.Transfer(
        transfer_id=0, source_node_id=40, payload=dronecan.uavcan.equipment.gnss.Fix2()
    )
    for f in fix.to_frames():
        bus.send(can.Message(arbitration_id=f.message_id, data=bytes(f.bytes), is_extended_id=True))
    # NaN pulse width: decodes, refused by the message contract
    nan_cmd = dronecan.uavcan.equipment.actuator.ArrayCommand(
        commands=[
            dronecan.uavcan.equipment.actuator.Command(
                actuator_id=0, command_type=4, command_value=float("nan")
            )
        ]
    )
    for f in dronecan.transport.Transfer(transfer_id=0, source_node_id=10, payload=nan_cmd).to_frames():
        bus.send(can.Message(arbitration_id=f.message_id, data=bytes(f.bytes), is_extended_id=True))
    bus.send(imu[0])  # started, never finished: expires
    bus.send(good)
    got = rx.recv(1.0)
    assert got == StaticPressure(101_325.0)
    assert rx.recv(0.0) is None  # drains and expires the unfinished one
    s = rx.stats
    assert s.crc_errors == 1
    assert s.orphan_frames == 1
    assert s.bad_frames == 2
    assert s.unknown_types == 1
    assert s.invalid_values == 1
    assert s.incomplete == 1
    assert s.transfers_in == 1


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(0, 2**29 - 1), st.binary(min_size=0, max_size=8), st.booleans()),
        max_size=30,
    )
)
def test_random_frames_never_raise(frames: list[tuple[int, bytes, bool]]) -> None:
    bus_a = can.Bus(interface="virtual", channel="fuzz", receive_own_messages=False)
    bus_b = can.Bus(interface="virtual", channel="fuzz")
    try:
        rx = CanNode(bus_b, 10)
        for arb, data, ext in frames:
            bus_a.send(can.Message(arbitration_id=arb if ext else arb & 0x7FF, data=data, is_extended_id=ext))
        for f in encode_frames(StaticTemperature(300.0), 31, 7):
            bus_a.send(f)
        seen = []
        while (m := rx.recv(0.0)) is not None:
            seen.append(m)
        assert StaticTemperature(300.0) in seen or rx.stats.incomplete + rx.stats.bad_transfers > 0
        s = rx.stats
        assert s.frames_in + s.bad_frames == len(frames) + 1
    finally:
        bus_a.shutdown()
        bus_b.shutdown()


# ---------------------------------------------------------------- lockstep


def test_lockstep_answer_names_the_sample_step(
    buses: tuple[can.BusABC, can.BusABC], vehicle: VehicleDescription
) -> None:
    plant = CanNode(buses[0], vehicle.can_node_ids["imu"])
    board = CanNode(buses[1], vehicle.can_node_ids["board"])
    dt_us = 10_000
    neutral = ActuatorCommand.for_thrusters(vehicle, [1500.0] * 4, [1500.0] * 4)
    for k in range(40, 75):  # across the 5-bit transfer-id wrap
        plant.send(RawImu(k * dt_us, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81)), transfer_id=lockstep_transfer_id(k))
        sample = board.recv_transfer(1.0)
        assert sample is not None and isinstance(sample.message, RawImu)
        assert sample.message.timestamp_usec == k * dt_us and sample.transfer_id == k % 32
        if k == 50:  # a stale answer (to step k - 1) first: the plant must not take it
            board.send(neutral, transfer_id=lockstep_transfer_id(k - 1))
            stale = plant.recv_transfer(1.0)
            assert stale is not None and stale.transfer_id != lockstep_transfer_id(k)
        board.send(neutral, transfer_id=sample.transfer_id)
        answer = plant.recv_transfer(1.0)
        assert answer is not None and isinstance(answer.message, ActuatorCommand)
        assert answer.transfer_id == lockstep_transfer_id(k)
        assert answer.answers(sample)


# ---------------------------------------------------------------- serial over a pty pair


class PtyNullModem:
    """Two pty devices whose masters are copied into each other (a tiny virtual null-modem)."""

    def __init__(self) -> None:
        self.m1, self.s1 = os.openpty()
        self.m2, self.s2 = os.openpty()
        self.paths = (os.ttyname(self.s1), os.ttyname(self.s2))
        self._stop_r, self._stop_w = os.pipe()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        peer = {self.m1: self.m2, self.m2: self.m1}
        while True:
            ready, _, _ = select.select([self.m1, self.m2, self._stop_r], [], [])
            if self._stop_r in ready:
                return
            for fd in ready:
                try:
                    os.write(peer[fd], os.read(fd, 4096))
                except OSError:
                    return

    def close(self) -> None:
        os.write(self._stop_w, b"x")
        self._thread.join(2.0)
        for fd in (self.m1, self.s1, self.m2, self.s2, self._stop_r, self._stop_w):
            os.close(fd)


# ---------------------------------------------------------------- the buffered serial bus


class RawPty:
    """One pty: a bus opens the slave path, the test reads and writes the raw wire on the master."""

    def __init__(self) -> None:
        import tty

        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)

    def read_all(self, timeout_s: float = 0.5) -> bytes:
        out = b""
        while select.select([self.master], [], [], timeout_s)[0]:
            out += os.read(self.master, 65536)
            timeout_s = 0.05
        return out

    def close(self) -> None:
        os.close(self.master)
        os.close(self.slave)


WIRE_CASES = [
    can.Message(arbitration_id=0x1803EB1E, data=bytes(range(8)), is_extended_id=True),
    can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False),
    can.Message(arbitration_id=0x1ABCDEF0, data=b"", is_extended_id=True, is_remote_frame=True),
    can.Message(arbitration_id=0x10, data=b"\xaa\xbb\xaa", is_extended_id=True, is_error_frame=True),
    can.Message(timestamp=12.345, arbitration_id=0x7FF, data=b"\xbb" * 8, is_extended_id=False),
]


def test_buffered_bus_writes_what_stock_python_can_writes() -> None:
    """Byte for byte the stock ``serial`` interface's frames, whichever send path is used."""
    pty = RawPty()
    try:
        stock = can.Bus(interface="serial", channel=pty.path)
        try:
            for m in WIRE_CASES:
                stock.send(m)
            reference = pty.read_all()
        finally:
            stock.shutdown()
        assert reference == b"".join(serial_frame_bytes(m) for m in WIRE_CASES)
        ours = BufferedSerialBus(pty.path)
        try:
            for m in WIRE_CASES:
                ours.send(m)
            assert pty.read_all() == reference
            ours.send_batch(WIRE_CASES)
            assert pty.read_all() == reference
            writes = ours.writes
            with batched(ours):
                for m in WIRE_CASES:
                    ours.send(m)
                assert pty.read_all(0.05) == b"", "a held batch was written early"
            assert pty.read_all() == reference and ours.writes == writes + 1
            imu = RawImu(7, (0.1, 0.2, 0.3), (0.0, 0.0, -9.8))
            can_id, datas = encode_frame_data(imu, 30, 4)
            ours.send_raw(can_id, datas)
            assert pty.read_all() == b"".join(serial_frame_bytes(f) for f in encode_frames(imu, 30, 4))
        finally:
            ours.shutdown()
    finally:
        pty.close()


def test_buffered_bus_and_stock_python_can_interoperate_both_ways() -> None:
    modem = PtyNullModem()
    ours = open_bus(f"serial:{modem.paths[0]}")
    stock = can.Bus(interface="serial", channel=modem.paths[1], timeout=0.05)
    try:
        assert isinstance(ours, BufferedSerialBus)
        ours_node, stock_node = CanNode(ours, 10), CanNode(stock, 30)
        imu = RawImu(42_000, (0.5, -0.5, 0.25), (0.0, 0.0, 9.8125))  # 7 frames
        status = EscStatus(2, rpm=-1200, voltage_v=12.0, current_a=2.5, temperature_k=300.0)
        message: CanMessage
        for message in (imu, status, StaticPressure(101_325.0)):
            stock_node.send(message)
            assert ours_node.recv(2.0) == message
        cmd = ActuatorCommand(tuple((i, 1500.0 + 10 * i) for i in range(8)))
        for message in (cmd, NodeStatus(77, 1, 0, 0, 5)):
            ours_node.send(message)
            got = None
            for _ in range(100):  # the stock bus returns None per idle read
                got = stock_node.recv(0.05)
                if got is not None:
                    break
            assert got == message
        assert ours_node.stats.dropped == 0 and stock_node.stats.dropped == 0
    finally:
        ours.shutdown()
        stock.shutdown()
        modem.close()


def test_buffered_bus_joins_split_frames_and_skips_garbage() -> None:
    """A frame cut across reads waits for its rest; garbage between frames is skipped, bad frames refused."""
    pty = RawPty()
    bus = BufferedSerialBus(pty.path)
    try:
        can_frames = encode_frames(RawImu(5, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0)), 31, 9)
        frames = [serial_frame_bytes(m) for m in can_frames]
        first = frames[0]
        os.write(pty.master, b"\x00\x13garbage" + first[:7])
        assert bus.recv(0.05) is None  # half a frame: nothing yet
        assert not bus.buffered_frame()
        os.write(pty.master, first[7:] + b"\xff\xfe")
        got = bus.recv(1.0)
        assert got is not None and bytes(got.data) == bytes(can_frames[0].data)
        assert bus.garbage_bytes == len(b"\x00\x13garbage")
        bad_dlc = b"\xaa\x00\x00\x00\x00\x09" + bytes(5)
        bad_end = frames[1][:-1] + b"\x00"
        os.write(pty.master, bad_dlc + bad_end + b"".join(frames[1:]))
        refused = 0
        received = []
        for _ in range(200):
            try:
                m = bus.recv(0.2)
            except can.CanOperationError:
                refused += 1
                continue
            if m is None:
                break
            received.append(serial_frame_bytes(m))
        assert refused == bus.bad_frames == 2
        assert received == frames[1:], "a good frame was lost while resynchronising"
        # every byte read was either in a frame returned or counted as skipped
        assert bus.garbage_bytes > len(b"\x00\x13garbage")
    finally:
        bus.shutdown()
        pty.close()


def test_buffered_bus_recv_honours_its_timeout() -> None:
    """Unlike the stock bus (which blocks for its pyserial timeout), recv waits as long as asked."""
    import time

    pty = RawPty()
    bus = BufferedSerialBus(pty.path, timeout=5.0)  # pyserial's timeout plays no part
    try:
        t0 = time.monotonic()
        assert bus.recv(0.05) is None
        assert time.monotonic() - t0 < 1.0
        frame = serial_frame_bytes(can.Message(arbitration_id=0x55, data=b"x", is_extended_id=True))
        threading.Timer(0.05, os.write, args=(pty.master, frame)).start()
        t0 = time.monotonic()
        got = bus.recv(5.0)
        assert got is not None and bytes(got.data) == b"x"
        assert time.monotonic() - t0 < 2.0
        assert bus.wait_readable(0.0) is False
    finally:
        bus.shutdown()
        pty.close()


def test_serial_interface_over_a_pty_pair() -> None:
    modem = PtyNullModem()
    a = open_bus(f"serial:{modem.paths[0]}")
    b = open_bus(f"serial:{modem.paths[1]}")
    try:
        board, plant = CanNode(a, 10), CanNode(b, 30)
        imu = RawImu(42_000, (0.5, -0.5, 0.25), (0.0, 0.0, 9.8125))
        plant.send(imu)  # a multi-frame transfer
        assert board.recv(2.0) == imu
        cmd = ActuatorCommand(tuple((i, 1500.0 + 10 * i) for i in range(8)))
        board.send(cmd)
        assert plant.recv(2.0) == cmd
        assert board.stats.dropped == 0 and plant.stats.dropped == 0
    finally:
        a.shutdown()
        b.shutdown()
        modem.close()


def test_fd_bus_on_a_pty_master_talks_to_stock_python_can_on_the_slave() -> None:
    """``serial:fd:N``: the master of one pty pair against python-can's own ``serial`` on its slave."""
    pty = RawPty()
    os.write(pty.master, b"left over by a previous reader")  # waiting before the bus opens: discarded
    master = os.dup(pty.master)
    ours = open_bus(f"serial:fd:{master}", baudrate=115200)
    stock = can.Bus(interface="serial", channel=pty.path, timeout=0.05)
    try:
        assert isinstance(ours, FdSerialBus) and ours.fileno() == master
        ours_node, stock_node = CanNode(ours, 30), CanNode(stock, 10)
        imu = RawImu(42_000, (0.5, -0.5, 0.25), (0.0, 0.0, 9.8125))  # 7 frames in one write
        with batched(ours):
            ours_node.send(imu, transfer_id=lockstep_transfer_id(3))
            ours_node.send(StaticPressure(101_325.0))
        received = []
        for _ in range(100):  # the stock bus returns None per idle read
            got = stock_node.recv_transfer(0.05)
            if got is not None:
                received.append(got)
            if len(received) == 2:
                break
        assert [r.message for r in received] == [imu, StaticPressure(101_325.0)]
        assert received[0].transfer_id == 3
        cmd = ActuatorCommand(tuple((i, 1500.0 + 10 * i) for i in range(8)))
        stock_node.send(cmd)
        assert ours_node.recv(2.0) == cmd
        assert ours.bytes_received == ours.bytes_read > 0 and ours.garbage_bytes == 0
        assert ours_node.stats.dropped == 0 and stock_node.stats.dropped == 0
    finally:
        stock.shutdown()
        ours.shutdown()
        pty.close()
    with pytest.raises(OSError):
        os.fstat(master)  # the bus closed the descriptor it was handed


def test_fd_bus_refuses_a_bad_descriptor() -> None:
    r, w = os.pipe()
    os.close(r)
    os.close(w)
    with pytest.raises(CanSpecError, match=f"fd:{r}"):
        open_bus(f"serial:fd:{r}")
    with pytest.raises(CanSpecError, match="descriptor number"):
        open_bus("serial:fd:three")


def test_a_write_nobody_reads_is_dropped_after_the_stall_time(monkeypatch: pytest.MonkeyPatch) -> None:
    """The peer's end held open but never read: the sender drops (and counts) instead of blocking."""
    monkeypatch.setattr("protocol.canbus.WRITE_STALL_S", 0.05)
    pty = RawPty()  # the slave stays open and unread
    bus = open_bus(f"serial:fd:{os.dup(pty.master)}")
    try:
        assert isinstance(bus, FdSerialBus)
        frame = can.Message(arbitration_id=0x1803EB1E, data=bytes(8), is_extended_id=True)
        done = threading.Event()

        def flood() -> None:
            for _ in range(20_000):  # 380 kB: far more than a pty buffers
                bus.send(frame)
            done.set()

        threading.Thread(target=flood, daemon=True).start()
        assert done.wait(20.0), "a write to an unread pty blocked"
        assert bus.tx_dropped_bytes > 0
        assert bus.bytes_written + bus.tx_dropped_bytes >= 20_000 * 19 - 19
    finally:
        bus.shutdown()
        pty.close()


def test_serial_line_garbage_is_counted() -> None:
    modem = PtyNullModem()
    bus = open_bus(f"serial:{modem.paths[1]}")
    try:
        node = CanNode(bus, 10)
        os.write(modem.s1, b"\xaa\x00\x00\x00\x00\x09")  # a frame header with DLC 9 (> 8)
        frames = encode_frames(StaticPressure(99_000.0), 31, 0)
        tx = open_bus(f"serial:{modem.paths[0]}")
        try:
            for f in frames:
                tx.send(f)
            got = None
            for _ in range(20):
                got = node.recv(0.1)
                if got is not None:
                    break
            assert got == StaticPressure(99_000.0)
            assert node.stats.bad_frames >= 1
        finally:
            tx.shutdown()
    finally:
        bus.shutdown()
        modem.close()


# ---------------------------------------------------------------- fast path = dronecan, frame for frame


def _reference_frames(message: CanMessage, node: int, tid: int) -> list[tuple[int, bytes]]:
    t = dronecan.transport.Transfer(
        transfer_id=tid, source_node_id=node, payload=message.to_dsdl(), transfer_priority=message.PRIORITY
    )
    return [(f.message_id, bytes(f.bytes)) for f in t.to_frames()]


def _reference_decode(frames: list[can.Message]) -> CanMessage:
    t = dronecan.transport.Transfer()
    t.from_frames([dronecan.transport.Frame(f.arbitration_id, f.data) for f in frames])
    cls: Any = type_by_name[t.payload._type.full_name]
    result: CanMessage = cls.from_dsdl(t.payload)
    return result


type_by_name = {
    "uavcan.equipment.actuator.ArrayCommand": ActuatorCommand,
    "uavcan.equipment.ahrs.RawIMU": RawImu,
    "uavcan.equipment.air_data.StaticPressure": StaticPressure,
    "uavcan.equipment.air_data.StaticTemperature": StaticTemperature,
    "uavcan.equipment.ahrs.MagneticFieldStrength2": MagneticField,
    "uavcan.protocol.NodeStatus": NodeStatus,
    "uavcan.equipment.esc.Status": EscStatus,
}

any_float = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-70000, 70000),
    st.floats(-1e-4, 1e-4),
    st.sampled_from([1500.5, 2049.0, 65519.0, 65520.0, 6.1e-5, 5.96e-8, 3.5e38, -3.5e38]),
)
vec3 = st.tuples(any_float, any_float, any_float)
finite_pwm = st.floats(-1e5, 1e5)


def _same(a: object, b: object) -> bool:
    """Equality where NaN equals NaN (floats, tuples and dataclasses of them)."""
    if isinstance(a, float) and isinstance(b, float):
        return (a != a and b != b) or a == b
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if hasattr(a, "__dataclass_fields__") and type(a) is type(b):
        return all(_same(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__)
    return a == b


messages = st.one_of(
    st.builds(
        lambda pairs: ActuatorCommand(tuple(pairs)),
        st.lists(st.tuples(st.integers(0, 255), finite_pwm), max_size=15),
    ),
    st.builds(
        RawImu,
        st.integers(0, 2**56 - 1),
        vec3,
        vec3,
        any_float,
        vec3,
        vec3,
    ),
    st.builds(StaticPressure, any_float, any_float),
    st.builds(StaticTemperature, any_float, any_float),
    st.builds(MagneticField, vec3, st.integers(0, 255)),
    st.builds(
        NodeStatus, st.integers(0, 2**32 - 1), st.integers(0, 3), st.integers(0, 7), st.integers(0, 7),
        st.integers(0, 2**16 - 1),
    ),
    st.builds(
        EscStatus, st.integers(0, 31), st.integers(-(2**17), 2**17 - 1), any_float, any_float, any_float,
        st.integers(0, 2**32 - 1), st.integers(0, 127),
    ),
)


@settings(max_examples=300, deadline=None)
@given(message=messages, node=st.integers(1, 127), tid=st.integers(0, 31))
def test_fast_serialisation_matches_dronecan_frame_for_frame(
    message: CanMessage, node: int, tid: int
) -> None:
    ours = encode_frames(message, node, tid)
    assert [(f.arbitration_id, bytes(f.data)) for f in ours] == _reference_frames(message, node, tid)
    from protocol.canbus import decode_frames

    assert _same(decode_frames(ours), _reference_decode(ours))
