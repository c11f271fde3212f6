"""Links back to back on every backend, a real pty for SerialLink, and the factory."""

from __future__ import annotations

import gc
import os
import threading
import time
import tty
from collections.abc import Callable, Iterator

import pytest

import protocol.links as links_module
from protocol.links import (
    FdLink,
    Link,
    LinkClosedError,
    LinkError,
    MemoryLink,
    ReopeningLink,
    SerialLink,
    TcpServerLink,
    UdpLink,
    link_schemes,
    open_link,
    register_link_scheme,
)
from protocol.mavlink_codec import MavCodec, MavEndpoint, mavlink

Pair = tuple[Link, Link]


@pytest.fixture
def opened() -> Iterator[list[Link]]:
    """Links a test opens, closed after it."""
    links: list[Link] = []
    yield links
    for link in links:
        link.close()


@pytest.fixture(autouse=True)
def no_half_open_named_links() -> Iterator[None]:
    """Fail a test that leaves a ``memory:NAME`` end waiting (python-can's leaked-channel check)."""
    yield
    gc.collect()
    waiting = dict(links_module._named_memory)
    links_module._named_memory.clear()
    assert not waiting, f"memory links left waiting for a peer: {sorted(waiting)}"


def _memory_pair(opened: list[Link]) -> Pair:
    a, b = MemoryLink.pair("t")
    opened += [a, b]
    return a, b


def _named_memory_pair(opened: list[Link]) -> Pair:
    a, b = open_link("memory:named-test"), open_link("memory:named-test")
    opened += [a, b]
    return a, b


def _tcp_pair(opened: list[Link]) -> Pair:
    server = open_link("tcpin:127.0.0.1:0")
    opened.append(server)
    assert isinstance(server, TcpServerLink)
    client = open_link(f"tcp:127.0.0.1:{server.address[1]}")
    opened.append(client)
    client.send(b"hello")  # the server learns its peer from the first bytes
    assert _recv_exactly(server, 5) == b"hello"
    return client, server


def _udp_pair(opened: list[Link]) -> Pair:
    server = open_link("udpin:127.0.0.1:0")
    opened.append(server)
    assert isinstance(server, UdpLink)
    client = open_link(f"udpout:127.0.0.1:{server.address[1]}")
    opened.append(client)
    client.send(b"hello")
    assert _recv_exactly(server, 5) == b"hello"
    return client, server


PAIRS: dict[str, Callable[[list[Link]], Pair]] = {
    "memory": _memory_pair,
    "memory-named": _named_memory_pair,
    "tcp": _tcp_pair,
    "udp": _udp_pair,
}


def _recv_exactly(link: Link, n: int, timeout_s: float = 2.0) -> bytes:
    deadline = time.monotonic() + timeout_s
    out = b""
    while len(out) < n and time.monotonic() < deadline:
        out += link.recv(0.05)
    return out


@pytest.mark.parametrize("kind", sorted(PAIRS))
def test_back_to_back(kind: str, opened: list[Link]) -> None:
    a, b = PAIRS[kind](opened)
    a0, b0 = a.stats, b.stats
    frames = [bytes([i]) * (i + 1) for i in range(1, 30)]
    for f in frames:
        a.send(f)
    total = sum(map(len, frames))
    assert _recv_exactly(b, total) == b"".join(frames)
    b.send(b"answer")
    assert _recv_exactly(a, 6) == b"answer"
    assert a.stats.bytes_out - a0.bytes_out == total
    assert a.stats.chunks_out - a0.chunks_out == len(frames)
    assert b.stats.bytes_in - b0.bytes_in == total
    assert b.stats.chunks_in >= 1
    assert a.recv(0.0) == b""  # nothing left: a zero timeout returns at once
    t0 = time.monotonic()
    assert b.recv(0.1) == b""
    assert 0.05 <= time.monotonic() - t0 < 2.0  # generous: a loaded machine


@pytest.mark.parametrize("kind", ["memory", "tcp"])
def test_concurrent_sends_never_interleave(kind: str, opened: list[Link]) -> None:
    a, b = PAIRS[kind](opened)
    endpoint = MavEndpoint(a, MavCodec(1, 1))
    chunks0 = a.stats.chunks_out
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, 8, 0, 0, 0, 3)

    def worker() -> None:
        for _ in range(100):
            endpoint.send(hb)

    threads = [threading.Thread(target=worker) for _ in range(4)]
    for t in threads:
        t.start()
    rx = MavCodec(2, 1)
    got = 0
    deadline = time.monotonic() + 5.0
    while got < 400 and time.monotonic() < deadline:
        got += len(rx.decode(b.recv(0.05)))
    for t in threads:
        t.join()
    assert got == 400
    # frames intact, and in sequence-number order on the wire (encode + send under one lock)
    assert rx.stats.crc_errors == 0 and rx.stats.garbage_bytes == 0 and rx.stats.lost == 0
    assert endpoint.stats.codec.packets_out == 400 and endpoint.stats.link.chunks_out - chunks0 == 400


def test_serial_link_on_a_real_pty(opened: list[Link]) -> None:
    master, slave = os.openpty()
    try:
        link = open_link(os.ttyname(slave), 115200)
        opened.append(link)
        assert isinstance(link, SerialLink)
        tx, rx = MavCodec(1, 1), MavCodec(255, 190)
        frames = b"".join(tx.encode(mavlink.MAVLink_heartbeat_message(12, 3, 0, 0, 4, 3)) for _ in range(5))
        link.send(frames)
        got = b""
        while len(got) < len(frames):
            got += os.read(master, 4096)
        assert len(rx.decode(got)) == 5
        os.write(master, b"from the other end")
        assert _recv_exactly(link, 18) == b"from the other end"
        assert link.stats.bytes_out == len(frames) and link.stats.bytes_in == 18
        t0 = time.monotonic()
        assert link.recv(0.1) == b""
        assert 0.05 <= time.monotonic() - t0 < 2.0  # generous: a loaded machine
    finally:
        os.close(master)
    with pytest.raises(LinkClosedError):  # the other end vanished: EIO on the slave
        link.recv(0.5)
    link.close()
    os.close(slave)


def test_fd_link_on_a_pty_master_against_a_serial_link_on_its_slave(opened: list[Link]) -> None:
    """``fd:N`` (the board on an inherited pty master) with the GCS's serial device on the slave."""
    master, slave = os.openpty()
    try:
        gcs = open_link(os.ttyname(slave), 115200)
        opened.append(gcs)
        gcs.send(b"stale: sent before the board opened")  # discarded on open, as pyserial does
        time.sleep(0.05)
        fd = os.dup(master)
        board = open_link(f"fd:{fd}")
        opened.append(board)
        assert isinstance(board, FdLink) and board.fileno() == fd
        tx, rx = MavCodec(1, 1), MavCodec(255, 190)
        frames = b"".join(tx.encode(mavlink.MAVLink_heartbeat_message(12, 3, 0, 0, 4, 3)) for _ in range(5))
        board.send(frames)
        assert len(rx.decode(_recv_exactly(gcs, len(frames)))) == 5
        gcs.send(b"setpoint")
        assert _recv_exactly(board, 8) == b"setpoint"
        assert board.stats.bytes_in == 8 and board.stats.bytes_out == len(frames)
        board.close()
        with pytest.raises(OSError):
            os.fstat(fd)  # the link owned the descriptor
    finally:
        os.close(master)
        os.close(slave)


def test_fd_link_to_a_peer_that_reads_nothing_drops_instead_of_blocking(
    opened: list[Link], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(FdLink, "write_stall_s", 0.05)
    master, slave = os.openpty()  # the slave held open, never read: a GCS that exited
    tty.setraw(slave)  # as hil.vlink.DirectPty makes it (canonical mode discards instead)
    try:
        link = open_link(f"fd:{os.dup(master)}")
        opened.append(link)
        t0 = time.monotonic()
        for _ in range(200):  # 200 kB: far more than the pty buffers
            link.send(b"x" * 1000)
        assert time.monotonic() - t0 < 10.0
        assert link.stats.dropped_out > 0
        assert link.stats.bytes_out + 1000 * link.stats.dropped_out >= 200 * 1000 - 1000
    finally:
        os.close(master)
        os.close(slave)


def test_serial_link_to_a_device_nobody_reads_drops_instead_of_blocking(
    opened: list[Link], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A serial device whose other end never reads (or flow control that holds the line): sends
    give up after write_stall_s and then drop at once, so the sender's loop and its signal handling
    go on (before, oat-firmware on such a pty ignored SIGTERM for minutes)."""
    monkeypatch.setattr(SerialLink, "write_stall_s", 0.05)
    master, slave = os.openpty()
    try:
        link = open_link(os.ttyname(slave))
        opened.append(link)
        t0 = time.monotonic()
        for _ in range(200):
            link.send(b"x" * 1000)
        assert time.monotonic() - t0 < 5.0
        assert link.stats.dropped_out > 100  # once stalled, at once: not 0.05 s a send
        os.set_blocking(master, False)
        while True:  # the peer reads again: writes go through again
            try:
                if not os.read(master, 65536):
                    break
            except BlockingIOError:
                break
        before = link.stats.bytes_out
        link.send(b"y" * 10)
        assert link.stats.bytes_out == before + 10
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.parametrize("spec", ["fd:x", "fd:-1"])
def test_fd_link_bad_numbers_are_clear_errors(spec: str) -> None:
    with pytest.raises(LinkError, match="fd:"):
        open_link(spec)


def test_fd_link_on_a_closed_descriptor_is_a_clear_error() -> None:
    r, w = os.pipe()
    os.close(r)
    os.close(w)
    with pytest.raises(LinkError, match="not an open descriptor"):
        open_link(f"fd:{r}")


def test_serial_link_missing_device_is_a_clear_error() -> None:
    with pytest.raises(LinkError, match="/dev/does-not-exist"):
        open_link("/dev/does-not-exist")


def test_tcp_server_takes_a_new_peer_and_drops_sends_without_one(opened: list[Link]) -> None:
    server = TcpServerLink("127.0.0.1", 0)
    opened.append(server)
    server.send(b"nobody")
    assert server.stats.dropped_out == 1 and server.stats.bytes_out == 0
    port = server.address[1]
    first = open_link(f"tcp:127.0.0.1:{port}")
    opened.append(first)
    first.send(b"1")
    assert _recv_exactly(server, 1) == b"1"
    first.close()
    second = open_link(f"tcp:127.0.0.1:{port}")
    opened.append(second)
    second.send(b"2")
    assert _recv_exactly(server, 1) == b"2"
    server.send(b"back")
    assert _recv_exactly(second, 4) == b"back"


def test_tcp_client_sees_the_peer_close(opened: list[Link]) -> None:
    client, server = _tcp_pair(opened)
    server.close()
    with pytest.raises(LinkClosedError):
        for _ in range(20):
            client.recv(0.1)


def test_udpin_without_a_peer_drops_and_counts(opened: list[Link]) -> None:
    link = open_link("udpin:127.0.0.1:0")
    opened.append(link)
    link.send(b"x")
    assert link.stats.dropped_out == 1


def test_closed_link_refuses_and_context_manager_closes() -> None:
    with MemoryLink.pair()[0] as a:
        assert not a.closed
    assert a.closed
    with pytest.raises(LinkClosedError):
        a.send(b"x")
    with pytest.raises(LinkClosedError):
        a.recv(0.0)
    a.close()  # idempotent


def test_never_closed_link_warns() -> None:
    a, b = MemoryLink.pair("leak")
    b.close()
    with pytest.warns(ResourceWarning, match="never closed") as caught:
        del a
        gc.collect()
    assert any("leak" in str(w.message) for w in caught), [str(w.message) for w in caught]


def test_named_memory_third_open_gets_a_fresh_pair(opened: list[Link]) -> None:
    a, b = open_link("memory:x3"), open_link("memory:x3")
    c = open_link("memory:x3")
    opened += [a, b, c]
    a.send(b"to b")
    assert _recv_exactly(b, 4) == b"to b"
    assert c.recv(0.0) == b""


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("bogus:1.2.3.4:5", "unknown link scheme 'bogus'.*tcp:.*udpin:"),
        ("tcp:localhost", "port 'localhost' is not a number|expected tcp:HOST:PORT"),
        ("udpin:127.0.0.1:70000", "out of range"),
        ("memory:", "needs a name"),
    ],
)
def test_bad_specs_are_clear_errors(spec: str, match: str) -> None:
    with pytest.raises(LinkError, match=match):
        open_link(spec)


def test_registry_takes_new_schemes(opened: list[Link]) -> None:
    made: list[tuple[str, int]] = []

    def opener(rest: str, baud: int) -> Link:
        made.append((rest, baud))
        a, b = MemoryLink.pair(rest)
        b.close()
        return a

    register_link_scheme("testscheme", opener)
    link = open_link("testscheme:abc", 9600)
    opened.append(link)
    assert made == [("abc", 9600)]
    assert "testscheme" in link_schemes()


def test_mavutil_reads_our_frames_from_a_pty(opened: list[Link]) -> None:
    """A plain pymavlink ``mavutil`` serial connection on one end, our codec on the other."""
    from pymavlink import mavutil

    master, slave = os.openpty()
    conn = mavutil.mavlink_connection(os.ttyname(slave), baud=57600)
    try:
        codec = MavCodec(1, 1)
        hb = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, 4, 3
        )
        for _ in range(3):
            os.write(master, codec.encode(hb))
        msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=2.0)
        assert msg is not None and msg.type == mavlink.MAV_TYPE_SUBMARINE
        assert conn.WIRE_PROTOCOL_VERSION == "2.0"
    finally:
        conn.close()
        os.close(master)
        os.close(slave)


# ---------------------------------------------------------------- fileno: select on a link


def _readable(fd: int, timeout_s: float) -> bool:
    import select

    ready, _, _ = select.select([fd], [], [], timeout_s)
    return bool(ready)


def _pty_pair(opened: list[Link]) -> Pair:
    master, slave = os.openpty()
    import tty

    tty.setraw(slave)
    path = os.ttyname(slave)
    link = SerialLink(path, 115200)
    opened.append(link)

    class _Master(Link):  # the other end of the pty, as a Link, for this test only
        def _send_internal(self, data: bytes) -> bool:
            os.write(master, data)
            return True

        def _recv_internal(self, timeout_s: float | None) -> bytes:
            return os.read(master, 4096) if _readable(master, timeout_s or 0.0) else b""

        def _close_internal(self) -> None:
            os.close(master)
            os.close(slave)

    end = _Master("pty-master")
    opened.append(end)
    return end, link


@pytest.mark.parametrize("kind", [*sorted(PAIRS), "serial"])
def test_fileno_is_readable_exactly_when_recv_has_input(kind: str, opened: list[Link]) -> None:
    """select() on ``fileno()`` says when ``recv`` would find bytes, on every link that has one."""
    sender, receiver = _pty_pair(opened) if kind == "serial" else PAIRS[kind](opened)
    fd = receiver.fileno()
    assert isinstance(fd, int) and fd >= 0
    assert not _readable(fd, 0.05), "readable before anything was sent"
    sender.send(b"ping")
    assert _readable(fd, 2.0), "not readable after a send"
    assert _recv_exactly(receiver, 4) == b"ping"
    assert not _readable(fd, 0.05), "still readable after everything was received"
    # a wait on the descriptor ends when the bytes come, not at its timeout
    threading.Timer(0.05, sender.send, args=(b"late",)).start()
    t0 = time.monotonic()
    assert _readable(fd, 5.0)
    assert time.monotonic() - t0 < 2.0
    assert _recv_exactly(receiver, 4) == b"late"


def test_tcp_server_fileno_covers_accept_and_a_replaced_peer(opened: list[Link]) -> None:
    """tcpin: one descriptor (epoll) wakes for a new connection and for the current peer's bytes."""
    server = open_link("tcpin:127.0.0.1:0")
    opened.append(server)
    assert isinstance(server, TcpServerLink)
    fd = server.fileno()
    assert fd is not None
    first = open_link(f"tcp:127.0.0.1:{server.address[1]}")
    opened.append(first)
    assert _readable(fd, 2.0)  # the pending connection
    server.recv(0.1)  # accepts it
    second = open_link(f"tcp:127.0.0.1:{server.address[1]}")
    opened.append(second)
    second.send(b"new")
    assert _recv_exactly(server, 3) == b"new"  # the second peer replaced the first
    assert not _readable(fd, 0.05)
    second.send(b"more")
    assert _readable(fd, 2.0)
    assert _recv_exactly(server, 4) == b"more"


def test_fileno_of_a_closed_link_is_refused() -> None:
    a, b = MemoryLink.pair("closed-fileno")
    a.close()
    b.close()
    with pytest.raises(LinkClosedError):
        a.fileno()


# ---------------------------------------------------------------- a device that goes away


def _pty_link() -> tuple[int, int, Link]:
    """A pty pair and a SerialLink on its slave path (master, slave, link)."""
    master, slave = os.openpty()
    tty.setraw(master)
    return master, slave, open_link(os.ttyname(slave))


def test_a_hung_up_serial_device_reads_and_writes_as_closed() -> None:
    master, slave, link = _pty_link()
    try:
        os.close(slave)  # only the link holds the slave now
        os.close(master)  # the other end goes away: the slave reads EOF/EIO, writes EIO
        with pytest.raises(LinkClosedError, match="peer gone"):
            link.recv(0.1)
        with pytest.raises(LinkClosedError, match="peer gone"):
            link.send(b"x")
    finally:
        link.close()


def test_a_reopening_link_idles_while_its_device_is_gone_and_comes_back(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """The other end of the pty closes: one warning, reads wait out their timeout (no busy loop on
    the hung-up descriptor), writes are dropped and counted, no descriptor to select on; the opener
    is tried every retry_s and the link carries bytes again once it opens."""
    master, slave, first = _pty_link()
    os.close(slave)
    fresh: list[tuple[int, int, Link]] = []
    attempts: list[float] = []
    now = [100.0]

    def opener() -> Link:
        attempts.append(now[0])
        if len(attempts) < 3:
            raise LinkError("no such device")
        fresh.append(_pty_link())
        return fresh[-1][2]

    slept: list[float] = []
    link = ReopeningLink(opener, first, retry_s=1.0, clock=lambda: now[0], sleep=slept.append)
    try:
        os.write(master, b"hello")
        assert link.recv(1.0) == b"hello" and link.up and link.fileno() is not None
        os.close(master)
        with caplog.at_level("WARNING", logger="protocol.links"):
            for _ in range(50):
                assert link.recv(0.02) == b""
                link.send(b"x" * 10)
        lost = [r for r in caplog.records if "link lost" in r.getMessage()]
        assert len(lost) == 1 and link.losses == 1 and not link.up
        assert link.fileno() is None
        assert len(slept) == 49 and all(s == 0.02 for s in slept)  # each read waited its timeout
        assert attempts == [] and link.stats.dropped_out == 50  # within retry_s: no reopen tried yet
        assert link.stats.bytes_in == 5
        now[0] += 1.0
        assert link.recv(0.5) == b"" and attempts == [101.0]  # tried once, failed (quietly)
        link.recv(0.5)
        assert attempts == [101.0]
        now[0] += 1.0
        link.send(b"y")
        now[0] += 1.0
        assert link.recv(0.0) == b"" and len(attempts) == 3 and link.up and link.reopens == 1
        m2 = fresh[0][0]
        os.write(m2, b"again")
        assert link.recv(1.0) == b"again"
        link.send(b"out")
        assert os.read(m2, 100) == b"out"
        assert link.stats.bytes_in == 10 and link.stats.bytes_out == 3
    finally:
        link.close()
        link.close()  # idempotent
        for m, s_, _ in fresh:
            os.close(m)
            os.close(s_)
    assert link.closed
    with pytest.raises(LinkClosedError):
        link.recv(0.0)
    with pytest.raises(ValueError, match="retry_s"):
        ReopeningLink(opener, retry_s=0.0)
    with pytest.raises(ValueError, match="a link or an opener"):
        ReopeningLink(None)


@pytest.mark.parametrize(
    ("spec", "reopens"),
    [("/dev/ttyUSB0", True), ("/dev/serial/by-id/usb-radio", True), ("/dev/pts/7", False), ("fd:5", False),
     ("tcp:127.0.0.1:5760", False), ("udpin:0.0.0.0:14550", False), ("memory:x", False)],
)  # fmt: skip
def test_only_a_serial_device_that_can_come_back_is_reopened(spec: str, reopens: bool) -> None:
    """A USB radio's path is opened again; a pty never comes back (its number goes to the next pty:
    another run's), an inherited descriptor's number is reused, and a network connect would block."""
    assert (links_module.reopener_for(spec) is not None) == reopens


def test_a_link_with_no_opener_stays_down_after_its_device_goes() -> None:
    master, slave, first = _pty_link()
    os.close(slave)
    link = ReopeningLink(None, first, sleep=lambda s: None)
    try:
        os.close(master)
        assert link.recv(0.0) == b"" and not link.up
        for _ in range(3):
            assert link.recv(0.0) == b""
        assert not link.up and link.reopens == 0
    finally:
        link.close()
