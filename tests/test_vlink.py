"""The virtual null-modem: integrity, pacing, impairments, real clients on both ends, no leaks."""

from __future__ import annotations

import gc
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.vlink import DirectPty, Impairments, VirtualNullModem, VlinkConfigError, VlinkError, byte_time_s


def _open_fds() -> set[str]:
    return set(os.listdir("/proc/self/fd"))


@pytest.fixture
def no_leaks() -> Iterator[None]:
    """Fail the test if it leaves fds or threads behind."""
    fds, threads = _open_fds(), set(threading.enumerate())
    yield
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline and set(threading.enumerate()) - threads:
        time.sleep(0.01)
    assert set(threading.enumerate()) - threads == set()
    assert _open_fds() - fds == set()


def _read_exactly(port: serial.Serial, n: int, timeout_s: float = 10.0) -> bytes:
    buf = bytearray()
    deadline = time.monotonic() + timeout_s
    while len(buf) < n and time.monotonic() < deadline:
        buf += port.read(n - len(buf))
    return bytes(buf)


def _drain(port: serial.Serial) -> bytes:
    buf = bytearray()
    while True:
        chunk = port.read(max(port.in_waiting, 1))
        if not chunk:
            return bytes(buf)
        buf += chunk


def _ports(modem: VirtualNullModem, timeout_s: float = 0.2) -> tuple[serial.Serial, serial.Serial]:
    a, b = modem.paths
    return serial.Serial(a, timeout=timeout_s), serial.Serial(b, timeout=timeout_s)


def test_full_speed_both_directions_intact_and_in_order(no_leaks: None) -> None:
    rng = np.random.default_rng(7)
    payload_ab = rng.integers(0, 256, 200_000, dtype=np.uint8).tobytes()
    payload_ba = rng.integers(0, 256, 150_000, dtype=np.uint8).tobytes()
    with VirtualNullModem(Impairments(baud=0)) as modem:
        pa, pb = _ports(modem)
        got: dict[str, bytes] = {}
        readers = [
            threading.Thread(target=lambda: got.__setitem__("b", _read_exactly(pb, len(payload_ab)))),
            threading.Thread(target=lambda: got.__setitem__("a", _read_exactly(pa, len(payload_ba)))),
        ]
        for t in readers:
            t.start()
        writer = threading.Thread(target=lambda: pb.write(payload_ba))
        writer.start()
        pa.write(payload_ab)
        writer.join()
        for t in readers:
            t.join()
        stats = modem.stats()
        pa.close()
        pb.close()
    assert got["b"] == payload_ab
    assert got["a"] == payload_ba
    assert stats["a_to_b"].bytes_relayed == len(payload_ab)
    assert stats["b_to_a"].bytes_relayed == len(payload_ba)
    assert stats["a_to_b"].bytes_dropped == stats["a_to_b"].bits_flipped == 0


@pytest.mark.parametrize("baud", [19200, 115200])
def test_pacing_takes_at_least_n_byte_times(baud: int, no_leaks: None) -> None:
    n = 2000 if baud > 50000 else 600
    payload = bytes(range(256)) * (n // 256) + bytes(range(n % 256))
    with VirtualNullModem(Impairments(baud=baud)) as modem:
        pa, pb = _ports(modem)
        t0 = time.monotonic()
        pa.write(payload)
        got = _read_exactly(pb, n)
        elapsed_s = time.monotonic() - t0
        pa.close()
        pb.close()
    assert got == payload
    # Lower bound only: the machine is shared, so no tight upper bound.
    assert elapsed_s >= n * byte_time_s(baud)
    assert elapsed_s < 20 * n * byte_time_s(baud) + 1.0


def test_pacing_spaces_every_byte(no_leaks: None) -> None:
    baud = 9600
    with VirtualNullModem(Impairments(baud=baud)) as modem:
        pa, pb = _ports(modem)
        t_write = time.monotonic()
        pa.write(b"x" * 40)
        arrivals = []
        for _ in range(40):
            assert pb.read(1) == b"x"
            arrivals.append(time.monotonic())
        pa.close()
        pb.close()
    # Byte j cannot be seen before (j + 1) byte times after the write (seen = after release).
    tb = byte_time_s(baud)
    assert all(t - t_write >= (j + 1) * tb for j, t in enumerate(arrivals))


def test_latency_delays_every_byte(no_leaks: None) -> None:
    latency_s = 0.05
    with VirtualNullModem(Impairments(latency_s=latency_s, jitter_s=0.02), seed=3) as modem:
        pa, pb = _ports(modem, timeout_s=1.0)
        delays = []
        for i in range(5):
            t0 = time.monotonic()
            pa.write(bytes([i]) * 10)
            assert _read_exactly(pb, 10) == bytes([i]) * 10
            delays.append(time.monotonic() - t0)
        pa.close()
        pb.close()
    assert min(delays) >= latency_s


def test_jitter_never_reorders(no_leaks: None) -> None:
    with VirtualNullModem(Impairments(latency_s=0.002, jitter_s=0.01), seed=5) as modem:
        pa, pb = _ports(modem)
        sent = bytearray()
        for i in range(200):
            chunk = i.to_bytes(2, "big")
            sent += chunk
            pa.write(chunk)
            time.sleep(0.0005)
        got = _read_exactly(pb, len(sent))
        pa.close()
        pb.close()
    assert got == bytes(sent)


def _send_through(imp: Impairments, seed: int, payload: bytes, chunk: int) -> tuple[bytes, dict]:
    with VirtualNullModem(imp, seed=seed) as modem:
        pa, pb = _ports(modem, timeout_s=0.05)
        got = bytearray()
        done = threading.Event()

        def reader() -> None:
            while not done.is_set():
                got.extend(pb.read(4096))
            got.extend(_drain(pb))

        t = threading.Thread(target=reader)
        t.start()
        for i in range(0, len(payload), chunk):
            pa.write(payload[i : i + chunk])
        # Every sent byte is in the relay once bytes_in reaches the total.
        deadline = time.monotonic() + 10.0
        while modem.stats()["a_to_b"].bytes_in < len(payload) and time.monotonic() < deadline:
            time.sleep(0.005)
        idle = modem.wait_idle(10.0)
        done.set()
        t.join()
        stats = modem.stats()
        pa.close()
        pb.close()
    assert idle
    return bytes(got), stats


def test_loss_rate_matches_setting(no_leaks: None) -> None:
    n, p = 40_000, 0.1
    payload = bytes(n)
    got, stats = _send_through(Impairments(loss=p), 11, payload, 4000)
    s = stats["a_to_b"]
    assert s.bytes_in == n
    assert s.bytes_dropped == n - len(got)
    assert s.bytes_relayed == len(got)
    sigma = math.sqrt(n * p * (1 - p))
    assert abs(s.bytes_dropped - n * p) < 5 * sigma
    assert stats["b_to_a"].bytes_dropped == 0


def test_loss_blocks_drop_whole_aligned_blocks(no_leaks: None) -> None:
    block, n_blocks, p = 16, 2000, 0.2
    # Each block carries its own index, so a received block must be a whole, intact block.
    payload = b"".join(i.to_bytes(2, "big") * (block // 2) for i in range(n_blocks))
    got, stats = _send_through(Impairments(loss=p, loss_block_bytes=block), 12, payload, 1000)
    assert stats["a_to_b"].bytes_dropped % block == 0
    assert len(got) % block == 0
    idx = [int.from_bytes(got[k : k + 2], "big") for k in range(0, len(got), block)]
    assert idx == sorted(set(idx))
    for j, i in enumerate(idx):
        assert got[j * block : (j + 1) * block] == i.to_bytes(2, "big") * (block // 2)
    lost = n_blocks - len(idx)
    sigma = math.sqrt(n_blocks * p * (1 - p))
    assert abs(lost - n_blocks * p) < 5 * sigma


def _mavlink_units(n_frames: int, seed: int) -> list[bytes]:
    """Distinct frames of the three kinds (MAVLink 2 unsigned and signed, MAVLink 1), with stray bytes."""
    from protocol.mavlink_codec import MavCodec, VectorSetpoint, mavlink

    rng = np.random.default_rng(seed)
    plain = MavCodec(1, 1)
    signed = mavlink.MAVLink(None, 2, 1)
    signed.signing.secret_key = bytes(range(32))
    signed.signing.sign_outgoing = True
    signed.signing.timestamp = 1
    units: list[bytes] = []
    for i in range(n_frames):
        kind = i % 4
        if kind == 0:
            setpoint = VectorSetpoint(i, i, (1.0, 2.0, 3.0, 4.0), (0.0, 0.1, 0.2, 0.3))
            units.append(plain.encode(setpoint.to_message()))
        elif kind == 1:
            units.append(bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, i % 256, 4, 3).pack(signed)))
            signed.seq = (signed.seq + 1) & 0xFF
        elif kind == 2:  # MAVLink 1: magic, len, seq, sys, comp, msgid, payload, CRC (not checked here)
            payload = i.to_bytes(4, "little") + bytes(int(rng.integers(0, 20)))
            units.append(bytes([0xFE, len(payload), i % 256, 3, 1, 0]) + payload + b"\x00\x00")
        else:  # a stray byte between frames (line noise): a unit by itself
            units.append(bytes([int(rng.integers(0, 0xFD))]))
    return units


def _kept_units(got: bytes, units: list[bytes]) -> list[int]:
    """Indices of the ``units`` whose concatenation in order is ``got``; fails if there is none.

    Greedy is exact here: the units are distinct, a frame starts with 0xFD / 0xFE and a stray
    byte (below 0xFD) is always followed by a frame.
    """
    kept, pos = [], 0
    for i, u in enumerate(units):
        if got.startswith(u, pos):
            kept.append(i)
            pos += len(u)
    assert pos == len(got), f"bytes {pos}.. of the received stream are not a whole unit"
    return kept


def test_mavlink_loss_unit_drops_whole_frames(no_leaks: None) -> None:
    """loss_unit "mavlink": what arrives is whole frames in order, never a part; the rate is P per unit."""
    p = 0.2
    units = _mavlink_units(3000, 5)
    payload = b"".join(units)
    got, stats = _send_through(Impairments(loss=p, loss_unit="mavlink"), 14, payload, 700)
    kept = _kept_units(got, units)
    lost = len(units) - len(kept)
    assert stats["a_to_b"].bytes_dropped == len(payload) - len(got)
    sigma = math.sqrt(len(units) * p * (1 - p))
    assert abs(lost - len(units) * p) < 5 * sigma, lost
    # each kind lost with the next unit kept: no length rule runs into the next unit
    # (a frame measured too long would take its neighbour's first bytes with it)
    kept_set = set(kept)
    for kind in range(4):
        assert any(i not in kept_set and i + 1 in kept_set for i in range(kind, len(units) - 1, 4)), kind


@given(
    n_frames=st.integers(1, 60),
    cuts=st.lists(st.integers(0, 3000), max_size=30),
    loss=st.sampled_from([0.1, 0.5, 1.0]),
    ber=st.sampled_from([0.0, 0.01]),
    seed=st.integers(0, 2**32 - 1),
)
@settings(max_examples=100, deadline=None)
def test_mavlink_loss_depends_on_the_stream_not_on_chunking(
    n_frames: int, cuts: list[int], loss: float, ber: float, seed: int
) -> None:
    units = _mavlink_units(n_frames, seed % 1000)
    payload = b"".join(units)
    imp = Impairments(loss=loss, ber=ber, loss_unit="mavlink", buffer_bytes=1 << 20)
    whole = _damage(imp, seed, payload, [])
    assert _damage(imp, seed, payload, cuts) == whole
    out, dropped, _ = whole
    assert len(out) + dropped == len(payload)
    if loss == 1.0:
        assert out == b""
    if ber == 0.0:
        _kept_units(out, units)


def test_bit_error_rate_matches_setting(no_leaks: None) -> None:
    n, q = 20_000, 0.01
    got, stats = _send_through(Impairments(ber=q), 13, bytes(n), 2500)
    assert len(got) == n
    ones = int(np.unpackbits(np.frombuffer(got, dtype=np.uint8)).sum())
    assert ones == stats["a_to_b"].bits_flipped
    bits = 8 * n
    assert abs(ones - bits * q) < 5 * math.sqrt(bits * q * (1 - q))


def test_seed_fixes_the_damage_whatever_the_chunking(no_leaks: None) -> None:
    payload = np.random.default_rng(1).integers(0, 256, 6000, dtype=np.uint8).tobytes()
    imp = Impairments(loss=0.05, ber=0.002)
    one, _ = _send_through(imp, 21, payload, 6000)
    many, _ = _send_through(imp, 21, payload, 37)
    other, _ = _send_through(imp, 22, payload, 6000)
    assert one == many
    assert one != other
    assert one != payload


def test_paced_absent_reader_overruns_instead_of_blocking_the_sender(no_leaks: None) -> None:
    total = 100_000  # more than the kernel's pty buffer plus ours
    with VirtualNullModem(Impairments(baud=2_000_000, buffer_bytes=4096)) as modem:
        pa = serial.Serial(modem.paths[0], timeout=0.2, write_timeout=10.0)
        pa.write(bytes(total))  # raises SerialTimeoutException if the sender were blocked
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            s = modem.stats()["a_to_b"]
            if s.bytes_in == total and s.bytes_pending <= 4096:  # only the receive buffer is left
                break
            time.sleep(0.01)
        pa.close()
    assert s.bytes_in == total
    assert s.bytes_overrun > 0
    assert s.bytes_relayed + s.bytes_overrun + s.bytes_pending == total


def test_unpaced_absent_reader_back_pressures_and_loses_nothing(no_leaks: None) -> None:
    total = 300_000
    payload = np.random.default_rng(3).integers(0, 256, total, dtype=np.uint8).tobytes()
    with VirtualNullModem(Impairments(baud=0, buffer_bytes=4096, stall_s=5.0)) as modem:
        # B is open but not read (pyserial flushes the input buffer when it opens a port).
        pb = serial.Serial(modem.paths[1], timeout=0.2)
        pa = serial.Serial(modem.paths[0], timeout=0.2, write_timeout=0.5)
        with pytest.raises(serial.SerialTimeoutException):
            pa.write(payload)  # nobody reads B: the sender must block, not lose bytes
        accepted = modem.stats()["a_to_b"].bytes_in
        assert 0 < accepted < total
        got = _read_exactly(pb, accepted, timeout_s=5.0)
        s = modem.stats()["a_to_b"]
        pa.close()
        pb.close()
    assert s.bytes_overrun == 0
    assert got == payload[: len(got)]
    assert len(got) == accepted


def test_unpaced_reader_that_never_reads_stops_blocking_the_sender(no_leaks: None) -> None:
    total = 300_000
    stall_s = 0.2
    with VirtualNullModem(Impairments(baud=0, stall_s=stall_s)) as modem:
        pb = serial.Serial(modem.paths[1], timeout=0.2)  # open, never read: a dead peer
        pa = serial.Serial(modem.paths[0], timeout=0.2, write_timeout=10.0)
        t0 = time.monotonic()
        pa.write(bytes(total))  # raises SerialTimeoutException if the sender stayed blocked
        elapsed_s = time.monotonic() - t0
        deadline = time.monotonic() + 5.0
        while modem.stats()["a_to_b"].bytes_in < total and time.monotonic() < deadline:
            time.sleep(0.01)
        s = modem.stats()["a_to_b"]
        pa.close()
        pb.close()
    assert elapsed_s >= stall_s  # it did wait for the reader first
    assert s.bytes_in == total and s.bytes_overrun > 0
    assert s.bytes_relayed + s.bytes_overrun + s.bytes_pending == total


def test_pyserial_request_response_both_ends(no_leaks: None) -> None:
    with VirtualNullModem(Impairments(baud=115200)) as modem:
        a_path, b_path = modem.paths

        ready = threading.Event()

        def responder() -> None:
            with serial.Serial(b_path, baudrate=115200, timeout=2.0) as port:
                ready.set()  # pyserial flushes the input when it opens: talk only once B is open
                for _ in range(10):
                    line = port.readline()
                    port.write(b"ack " + line)

        t = threading.Thread(target=responder)
        t.start()
        assert ready.wait(5.0)
        with serial.Serial(a_path, baudrate=115200, timeout=2.0) as port:
            answers = []
            for i in range(10):
                port.write(f"ping {i}\n".encode())
                answers.append(port.readline())
        t.join()
    assert answers == [f"ack ping {i}\n".encode() for i in range(10)]


def test_python_can_serial_interface_on_both_ends(no_leaks: None) -> None:
    with VirtualNullModem(Impairments(baud=115200)) as modem:
        a_path, b_path = modem.paths
        with (
            can.Bus(interface="serial", channel=a_path) as bus_a,
            can.Bus(interface="serial", channel=b_path) as bus_b,
        ):
            sent = [
                can.Message(arbitration_id=0x1000 + i, data=bytes([i] * (i % 9)), is_extended_id=True)
                for i in range(20)
            ]
            for msg in sent:
                bus_a.send(msg)
            got: list[can.Message] = []
            deadline = time.monotonic() + 10.0
            while len(got) < len(sent) and time.monotonic() < deadline:
                rx = bus_b.recv(timeout=0.5)
                if rx is not None:
                    got.append(rx)
            bus_b.send(can.Message(arbitration_id=0x42, data=b"back", is_extended_id=False))
            reply = bus_a.recv(timeout=2.0)
    assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in got] == [
        (m.arbitration_id, bytes(m.data), True) for m in sent
    ]
    assert reply is not None and reply.arbitration_id == 0x42 and bytes(reply.data) == b"back"


def test_clients_may_close_and_reopen(no_leaks: None) -> None:
    with VirtualNullModem() as modem:
        for i in range(3):
            pa, pb = _ports(modem)
            pa.write(bytes([i]) * 3)
            assert _read_exactly(pb, 3) == bytes([i]) * 3
            pa.close()
            pb.close()
        assert modem.running


def test_direct_pty_carries_python_can_between_its_master_and_a_reopened_slave(no_leaks: None) -> None:
    """DirectPty: a bus on the (inherited) master, python-can's serial interface on the slave path,
    the slave's client closing and coming back (the pair stays open: no hangup)."""
    from protocol.canbus import CanNode, RawImu, open_bus

    with DirectPty() as pair:
        assert pair.running and pair.path.startswith("/dev/")
        plant = open_bus(f"serial:fd:{os.dup(pair.master_fd)}")
        try:
            plant_node = CanNode(plant, 30)
            for i in range(2):  # the board's process, started twice
                board = can.Bus(interface="serial", channel=pair.path, timeout=0.05)
                try:
                    board_node = CanNode(board, 10)
                    imu = RawImu(1000 * (i + 1), (0.5, -0.5, 0.25), (0.0, 0.0, 9.8125))
                    plant_node.send(imu)
                    got = None
                    for _ in range(100):
                        got = board_node.recv(0.05)
                        if got is not None:
                            break
                    assert got == imu
                finally:
                    board.shutdown()
        finally:
            plant.shutdown()
    assert not pair.running
    pair.stop()  # idempotent


def test_symlinks_made_and_removed(tmp_path: Path, no_leaks: None) -> None:
    link_a, link_b = tmp_path / "ttyA", tmp_path / "ttyB"
    with VirtualNullModem(link_a=link_a, link_b=link_b) as modem:
        assert os.readlink(link_a) == modem.path_a
        assert os.readlink(link_b) == modem.path_b
        assert modem.paths == (str(link_a), str(link_b))
        pa, pb = _ports(modem)
        pa.write(b"via link")
        assert _read_exactly(pb, 8) == b"via link"
        pa.close()
        pb.close()
    assert not link_a.exists() and not link_a.is_symlink()
    assert not link_b.is_symlink()


def test_refuses_to_replace_a_regular_file(tmp_path: Path, no_leaks: None) -> None:
    victim = tmp_path / "precious"
    victim.write_text("keep me")
    with pytest.raises(VlinkError, match="not a symlink"):
        VirtualNullModem(link_a=victim).start()
    assert victim.read_text() == "keep me"


def test_stop_is_idempotent_and_discards_what_is_in_flight(no_leaks: None) -> None:
    modem = VirtualNullModem(Impairments(baud=9600, latency_s=0.5)).start()
    pa = serial.Serial(modem.paths[0], timeout=0.1)
    pa.write(b"pending forever")
    deadline = time.monotonic() + 2.0
    while modem.stats()["a_to_b"].bytes_in < 15 and time.monotonic() < deadline:
        time.sleep(0.005)
    pa.close()
    modem.stop()
    modem.stop()
    assert not modem.running
    s = modem.stats()["a_to_b"]
    assert s.bytes_in == 15 and s.bytes_relayed == 0 and s.bytes_pending == 15


@pytest.mark.parametrize(
    "kwargs",
    [
        {"baud": -1},
        {"latency_s": -0.1},
        {"jitter_s": math.nan},
        {"loss": 1.5},
        {"ber": -0.01},
        {"loss_block_bytes": 0},
        {"loss_unit": "packet"},
        {"loss_unit": "mavlink", "loss_block_bytes": 64},
    ],
)
def test_bad_impairments_are_refused(kwargs: dict) -> None:
    with pytest.raises(VlinkConfigError):
        Impairments(**kwargs)


@pytest.mark.parametrize("seed", [-1, 1.5, "7", True])
def test_bad_seed_is_refused_before_any_pty_is_opened(seed: object) -> None:
    """numpy refuses negative seeds only in start(), after the ptys were open (they leaked)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", ResourceWarning)  # a half-built modem must not warn on GC
        with pytest.raises(VlinkConfigError, match="seed"):
            VirtualNullModem(seed=seed)  # type: ignore[arg-type]
        gc.collect()
    assert VirtualNullModem(seed=np.int64(3)).seed == 3  # type: ignore[arg-type]  # numpy integers are integers


def test_cli_prints_paths_writes_file_relays_and_reports_on_sigterm(tmp_path: Path) -> None:
    paths_file = tmp_path / "paths.json"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "vlink",
            "--baud",
            "0",
            "--seed",
            "1",
            "--json",
            "--paths-file",
            str(paths_file),
            "--link-a",
            str(tmp_path / "a"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 10.0
        while not paths_file.exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        info = json.loads(paths_file.read_text())
        assert info["a"] == str(tmp_path / "a")
        with serial.Serial(info["a"], timeout=1.0) as pa, serial.Serial(info["b"], timeout=1.0) as pb:
            pa.write(b"0123456789")
            assert _read_exactly(pb, 10) == b"0123456789"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    first, last = out.strip().splitlines()[0], out.strip().splitlines()[-1]
    assert json.loads(first)["b"] == info["b"]
    stats = json.loads(last)["stats"]
    assert stats["a_to_b"]["bytes_relayed"] == 10
    assert not paths_file.exists()
    assert not (tmp_path / "a").is_symlink()


def _damage(imp: Impairments, seed: int, payload: bytes, cuts: list[int]) -> tuple[bytes, int, int]:
    """The relay's impairment stage alone (no ptys): bytes out, bytes dropped, bits flipped."""
    from hil.vlink import _Direction

    d = _Direction("a_to_b", -1, -1, imp, np.random.SeedSequence(seed))
    bounds = [0, *sorted(c for c in cuts if 0 < c < len(payload)), len(payload)]
    for lo, hi in itertools.pairwise(bounds):
        d.accept(payload[lo:hi], 0.0)
    d.release(math.inf)
    return bytes(d.out_buf), d.bytes_dropped, d.bits_flipped


@given(
    payload=st.binary(min_size=1, max_size=600),
    cuts=st.lists(st.integers(0, 600), max_size=20),
    block=st.integers(1, 40),
    loss=st.sampled_from([0.0, 0.1, 0.5, 1.0]),
    ber=st.sampled_from([0.0, 0.01, 0.5]),
    seed=st.integers(0, 2**32 - 1),
)
@settings(max_examples=150, deadline=None)
def test_damage_depends_on_stream_position_not_on_chunking(
    payload: bytes, cuts: list[int], block: int, loss: float, ber: float, seed: int
) -> None:
    imp = Impairments(loss=loss, ber=ber, loss_block_bytes=block, buffer_bytes=1 << 20)
    whole = _damage(imp, seed, payload, [])
    assert _damage(imp, seed, payload, cuts) == whole
    out, dropped, flipped = whole
    assert len(out) + dropped == len(payload)
    assert dropped % block in (0, len(payload) % block)  # whole blocks (the last may be short)
    if loss == 1.0:
        assert out == b""
    if loss == 0.0 and ber == 0.0:
        assert out == payload
    if loss == 0.0:
        diff = np.unpackbits(np.frombuffer(out, np.uint8) ^ np.frombuffer(payload, np.uint8)).sum()
        assert diff == flipped
