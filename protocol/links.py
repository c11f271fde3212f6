"""Byte links under one interface: serial (pyserial), TCP, UDP and in-memory pairs.

Shaped after python-can's ``BusABC`` (STYLE.md 1): :class:`Link` owns the public
``send``/``recv``/``close``, the statistics, the send lock, the context manager and
the warning for a link never closed; a backend implements ``_send_internal``,
``_recv_internal`` and ``_close_internal``. :func:`open_link` is one factory over a
scheme registry (pymavlink's connection-string spelling)::

    /dev/ttyUSB0, /dev/pts/7   serial device (pyserial; a pty path is a serial device)
    fd:N                       a descriptor inherited from the parent (a pty master), used as is
    tcp:HOST:PORT              TCP client
    tcpin:HOST:PORT            TCP server, one peer at a time (a new peer replaces the old)
    udpin:HOST:PORT            UDP, bound; replies go to the last sender
    udpout:HOST:PORT           UDP, sending to HOST:PORT
    memory:NAME                one end of a named in-process pair (first open: end A, second: end B)

A link moves raw chunks; framing, sequence gaps, CRC and signature counters are the
codec's (:class:`protocol.mavlink_codec.MavCodec`).

:meth:`Link.fileno` (python-can's ``BusABC.fileno`` shape) gives a descriptor that
``select``/``selectors`` report readable when :meth:`Link.recv` would find input, so a
program can wait on a link and a CAN bus together: the device for serial, the socket
for tcp/udp, an epoll descriptor over the listening socket and the current peer for
tcpin (Linux; elsewhere None), an eventfd (a pipe where there is none) for the memory
pair. None means the link has no such descriptor: poll ``recv`` with a timeout.
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
import errno
import logging
import math
import os
import queue
import select
import selectors
import socket
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType

import serial

from protocol.errors import LinkClosedError, LinkError, OatError

__all__ = [
    "FdLink",
    "Link",
    "LinkClosedError",
    "LinkError",
    "LinkStats",
    "MemoryLink",
    "ReopeningLink",
    "SerialLink",
    "TcpLink",
    "TcpServerLink",
    "UdpLink",
    "link_schemes",
    "open_link",
    "register_link_scheme",
    "reopener_for",
]

logger = logging.getLogger(__name__)

_RECV_SIZE = 65536  # bytes per read: the largest UDP datagram
#: write errors that mean the device went away rather than a bad write: EIO (a pty whose master
#: closed, a tty hung up), ENXIO / ENODEV (the device was removed)
_HANGUP_ERRNOS = frozenset({errno.EIO, errno.ENXIO, errno.ENODEV})


@dataclass(frozen=True)
class LinkStats:
    """Bytes and chunks moved by a link; ``dropped_out`` counts sends with no peer to reach."""

    bytes_in: int = 0
    bytes_out: int = 0
    chunks_in: int = 0
    chunks_out: int = 0
    dropped_out: int = 0


class Link(abc.ABC):
    """A bidirectional byte link. ``send`` is thread-safe; ``recv`` is for one reader."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._closed = False
        self._send_lock = threading.Lock()
        self._bytes_in = self._bytes_out = self._chunks_in = self._chunks_out = self._dropped_out = 0

    # ------------------------------------------------------------ public API

    def send(self, data: bytes) -> None:
        """Send all of ``data``; raises :class:`LinkError` if the link failed or was closed."""
        if self._closed:
            raise LinkClosedError(f"{self.name}: link is closed")
        with self._send_lock:
            if self._send_internal(data):
                self._bytes_out += len(data)
                self._chunks_out += 1
            else:
                self._dropped_out += 1

    def recv(self, timeout_s: float | None = None) -> bytes:
        """The next chunk of received bytes, or ``b""`` after ``timeout_s`` (None: wait forever)."""
        if self._closed:
            raise LinkClosedError(f"{self.name}: link is closed")
        if timeout_s is not None and timeout_s < 0.0:
            raise ValueError(f"timeout_s must be >= 0 or None, got {timeout_s}")
        data = self._recv_internal(timeout_s)
        if data:
            self._bytes_in += len(data)
            self._chunks_in += 1
        return data

    def close(self) -> None:
        """Release the device or sockets (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._close_internal()

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    def fileno(self) -> int | None:
        """A descriptor readable when :meth:`recv` would find input (for ``select``), or None."""
        if self._closed:
            raise LinkClosedError(f"{self.name}: link is closed")
        return self._fileno_internal()

    def _fileno_internal(self) -> int | None:
        """The backend's descriptor; None when it has none (the default)."""
        return None

    @property
    def stats(self) -> LinkStats:
        """A frozen snapshot of the counters."""
        return LinkStats(
            self._bytes_in, self._bytes_out, self._chunks_in, self._chunks_out, self._dropped_out
        )

    def __enter__(self) -> Link:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:
        if not getattr(self, "_closed", True):
            warnings.warn(
                f"{type(self).__name__} {self.name!r} was never closed", ResourceWarning, stacklevel=2
            )
            try:
                self.close()
            except OSError:  # the interpreter may be shutting down
                pass

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"

    # ------------------------------------------------------------ backends

    @abc.abstractmethod
    def _send_internal(self, data: bytes) -> bool:
        """Write all of ``data``; return False if it was dropped for lack of a peer."""

    @abc.abstractmethod
    def _recv_internal(self, timeout_s: float | None) -> bytes:
        """Wait up to ``timeout_s`` for bytes; return what arrived (``b""`` on timeout)."""

    @abc.abstractmethod
    def _close_internal(self) -> None:
        """Release the backend's resources."""


# ---------------------------------------------------------------- serial


class SerialLink(Link):
    """A serial device through pyserial (a pty slave path such as ``/dev/pts/7`` works)."""

    def __init__(self, path: str, baud: int = 57600) -> None:
        super().__init__(path)
        self.baud = baud
        try:
            # exclusive: two processes reading one tty would split its bytes between them
            self._port = serial.Serial(path, baudrate=baud, timeout=0, exclusive=True)
        except (serial.SerialException, ValueError) as err:
            self._closed = True
            raise LinkError(f"{path}: cannot open serial device at {baud} baud: {err}") from err
        self._fd = int(self._port.fileno())
        os.set_blocking(self._fd, False)
        self._stalled = False  # the last write found no room for write_stall_s (warned once)

    # Reads and writes go to the descriptor pyserial opened (non-blocking), with one select
    # when there is nothing to read or no room to write. Why not ``Serial.read``/``write``:
    # pyserial reads a chunk as select + read(1) + an in_waiting ioctl + read, and follows every
    # write with a select (its infinite write timeout); for a 60-byte chunk that was 30-40 us
    # against 11 us here, on each of the GCS's and the board's link reads.

    #: a write that makes no progress for this long is dropped, and later ones at once until one
    #: goes through again (counted in dropped_out): the peer does not read, or flow control holds
    #: the line. A board must not stop its loop, nor a process its signals, on a full output
    #: buffer (seen: oat-firmware on a pty nobody read ignored SIGTERM for minutes).
    write_stall_s = 2.0
    #: say so (once a stall) in the log: a serial device that takes nothing is worth a warning
    warn_on_stall = True

    def _send_internal(self, data: bytes) -> bool:
        view = memoryview(data)
        stalled_since: float | None = None
        try:
            while view:
                try:
                    n = os.write(self._fd, view)
                except BlockingIOError:  # the tty's buffer is full: wait until it drains
                    now = time.monotonic()
                    stalled_since = now if stalled_since is None else stalled_since
                    if self._stalled or now - stalled_since >= self.write_stall_s:
                        if not self._stalled and self.warn_on_stall:
                            logger.warning("%s: no room to write for %g s: output dropped until the "
                                           "peer reads again", self.name, self.write_stall_s)  # fmt: skip
                        self._stalled = True
                        return False
                    select.select([], [self._fd], [], self.write_stall_s)
                    continue
                stalled_since = None
                self._stalled = False
                view = view[n:]
        except OSError as err:
            if err.errno in _HANGUP_ERRNOS:  # gone: a pty's other end closed, a USB radio unplugged
                raise LinkClosedError(f"{self.name}: write failed (peer gone?): {err}") from err
            raise LinkError(f"{self.name}: write failed: {err}") from err
        return True

    def _recv_internal(self, timeout_s: float | None) -> bytes:
        try:
            ready, _, _ = select.select([self._fd], [], [], timeout_s)
            if not ready:
                return b""
            data = os.read(self._fd, _RECV_SIZE)
        except BlockingIOError:
            return b""
        except (OSError, ValueError) as err:
            raise LinkClosedError(f"{self.name}: read failed (peer gone?): {err}") from err
        if not data:  # readable with nothing to read: the device hung up
            raise LinkClosedError(f"{self.name}: read failed (peer gone?): device returned no data")
        return data

    def _fileno_internal(self) -> int | None:
        return int(self._port.fileno())

    def _close_internal(self) -> None:
        self._port.close()


class FdLink(SerialLink):
    """A descriptor already open, inherited from the parent: the master end of a pty pair whose
    slave the peer opens as a serial device (``hil.vlink.DirectPty``: a clean link with no relay).

    Reads and writes as :class:`SerialLink`'s; there is no line speed to set. Input already
    waiting when the link opens is discarded, as pyserial's ``open`` discards it (a board
    restarted on the same pair must not act on what its predecessor left unread). The link
    owns the descriptor and closes it.
    """

    #: a peer reading nothing this long (its end held open by the parent after it exited) makes
    #: the rest of the chunk dropped, as a radio drops what nobody receives
    write_stall_s = 0.02
    #: a harness's pty end whose peer exited is routine (oat-hil up's clean links): dropped quietly
    warn_on_stall = False

    def __init__(self, fd: int) -> None:
        # not SerialLink.__init__: that opens a device by path through pyserial
        Link.__init__(self, f"fd:{fd}")
        self.baud = 0
        try:
            os.fstat(fd)
            os.set_blocking(fd, False)
        except OSError as err:
            self._closed = True
            raise LinkError(f"fd:{fd}: not an open descriptor: {err}") from err
        self._fd = fd
        self._stalled = False
        try:
            while os.read(fd, _RECV_SIZE):
                pass
        except (BlockingIOError, OSError):
            pass

    def _fileno_internal(self) -> int | None:
        return self._fd

    def _close_internal(self) -> None:
        try:
            os.close(self._fd)
        except OSError:
            pass


def parse_descriptor(text: str, spec: str, error: type[OatError]) -> int:
    """The inherited descriptor number ``N`` of an ``...fd:N`` spec; ``error(message)`` if it is not one."""
    try:
        fd = int(text)
    except ValueError:
        raise error(f"{spec}: expected a descriptor number after 'fd:'") from None
    if fd < 0:
        raise error(f"{spec}: descriptor must be >= 0")
    return fd


def _open_fd(rest: str, baud: int) -> Link:
    return FdLink(parse_descriptor(rest, f"fd:{rest}", LinkError))


# ---------------------------------------------------------------- sockets


def _host_port(rest: str, scheme: str) -> tuple[str, int]:
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise LinkError(f"{scheme}:{rest}: expected {scheme}:HOST:PORT")
    try:
        port = int(port_text)
    except ValueError:
        raise LinkError(f"{scheme}:{rest}: port {port_text!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise LinkError(f"{scheme}:{rest}: port {port} out of range 0..65535")
    return host, port


class _Readable:
    """Waits for a socket to be readable with one ``poll`` object, registered once.

    A ``selectors.DefaultSelector`` built, registered and closed per receive cost 11 us against
    0.8 us (measured), on every camera fix and TCP read. Where ``select.poll`` does not exist
    (Windows) the selector per call stays. One reader at a time, as for every :class:`Link`.
    """

    def __init__(self, sock: socket.socket) -> None:
        self._sock = sock
        self._poll: select.poll | None = None
        if hasattr(select, "poll"):
            self._poll = select.poll()
            self._poll.register(sock, select.POLLIN)

    def wait(self, timeout_s: float | None) -> bool:
        """Whether the socket is readable (or in error: the read then says which) within ``timeout_s``."""
        if self._poll is None:  # pragma: no cover - not on Linux
            with selectors.DefaultSelector() as sel:
                sel.register(self._sock, selectors.EVENT_READ)
                return bool(sel.select(timeout_s))
        timeout_ms = -1 if timeout_s is None else max(0, math.ceil(timeout_s * 1000.0))
        return bool(self._poll.poll(timeout_ms))


class TcpLink(Link):
    """A TCP client (``tcp:HOST:PORT``); the peer closing the connection closes the link."""

    def __init__(self, host: str, port: int, connect_timeout_s: float = 5.0) -> None:
        super().__init__(f"tcp:{host}:{port}")
        try:
            self._sock = socket.create_connection((host, port), timeout=connect_timeout_s)
        except OSError as err:
            self._closed = True
            raise LinkError(f"{self.name}: cannot connect: {err}") from err
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # small frames, latency first
        self._sock.settimeout(None)
        self._readable = _Readable(self._sock)

    def _send_internal(self, data: bytes) -> bool:
        try:
            self._sock.sendall(data)
        except OSError as err:
            raise LinkClosedError(f"{self.name}: send failed: {err}") from err
        return True

    def _recv_internal(self, timeout_s: float | None) -> bytes:
        try:
            if not self._readable.wait(timeout_s):
                return b""
            data = self._sock.recv(_RECV_SIZE)
        except OSError as err:
            raise LinkClosedError(f"{self.name}: receive failed: {err}") from err
        if not data:
            raise LinkClosedError(f"{self.name}: closed by peer")
        return data

    def _fileno_internal(self) -> int | None:
        return self._sock.fileno()

    def _close_internal(self) -> None:
        self._sock.close()


class TcpServerLink(Link):
    """A TCP server (``tcpin:HOST:PORT``) talking to one peer at a time; sends with no peer are dropped."""

    def __init__(self, host: str, port: int) -> None:
        super().__init__(f"tcpin:{host}:{port}")
        try:
            self._server = socket.create_server((host, port), reuse_port=False)
        except OSError as err:
            self._closed = True
            raise LinkError(f"{self.name}: cannot listen: {err}") from err
        self._peer: socket.socket | None = None
        self._peer_lock = threading.Lock()
        # fileno(): an epoll descriptor is itself readable while a registered socket is, so
        # one descriptor covers the listening socket and whichever peer is current (Linux).
        self._epoll: select.epoll | None = None
        if hasattr(select, "epoll"):
            self._epoll = select.epoll()
            self._epoll.register(self._server.fileno(), select.EPOLLIN)

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port), useful with port 0."""
        host, port = self._server.getsockname()[:2]
        return str(host), int(port)

    def _set_peer(self, sock: socket.socket | None) -> None:
        """Replace the current peer (closing the old one); the caller holds ``_peer_lock``."""
        old = self._peer
        if old is not None:
            if self._epoll is not None:
                try:
                    self._epoll.unregister(old.fileno())
                except (OSError, ValueError):
                    pass
            old.close()
        self._peer = sock
        if sock is not None and self._epoll is not None:
            self._epoll.register(sock.fileno(), select.EPOLLIN)

    def _accept(self) -> None:
        sock, addr = self._server.accept()
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._peer_lock:
            self._set_peer(sock)
        logger.info("%s: peer %s connected", self.name, addr)

    def _fileno_internal(self) -> int | None:
        return None if self._epoll is None else self._epoll.fileno()

    def _send_internal(self, data: bytes) -> bool:
        with self._peer_lock:
            peer = self._peer
            if peer is None:
                return False
            try:
                peer.sendall(data)
            except OSError as err:
                logger.info("%s: peer lost on send: %s", self.name, err)
                self._set_peer(None)
                return False
        return True

    def _recv_internal(self, timeout_s: float | None) -> bytes:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            with selectors.DefaultSelector() as sel:
                sel.register(self._server, selectors.EVENT_READ, "server")
                peer = self._peer
                if peer is not None:
                    sel.register(peer, selectors.EVENT_READ, "peer")
                events = sel.select(left)
            for key, _ in events:
                if key.data == "server":
                    self._accept()
                elif peer is not None:
                    try:
                        data = peer.recv(_RECV_SIZE)
                    except OSError:
                        data = b""
                    if data:
                        return data
                    with self._peer_lock:
                        if self._peer is peer:
                            self._set_peer(None)
                    logger.info("%s: peer disconnected", self.name)
            if deadline is not None and time.monotonic() >= deadline:
                return b""

    def _close_internal(self) -> None:
        with self._peer_lock:
            self._set_peer(None)
        if self._epoll is not None:
            self._epoll.close()
        self._server.close()


class UdpLink(Link):
    """UDP: ``udpin`` binds and answers the last sender, ``udpout`` sends to a fixed address."""

    def __init__(self, host: str, port: int, *, listen: bool) -> None:
        super().__init__(f"{'udpin' if listen else 'udpout'}:{host}:{port}")
        try:
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            if listen:
                self._sock.bind((host, port))
                self._peer: tuple[str, int] | None = None
            else:
                self._sock.bind(("", 0))
                self._peer = (socket.gethostbyname(host), port)
        except OSError as err:
            self._closed = True
            raise LinkError(f"{self.name}: cannot open: {err}") from err
        self._listen = listen
        self._readable = _Readable(self._sock)

    @property
    def address(self) -> tuple[str, int]:
        """The bound local (host, port)."""
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    def _send_internal(self, data: bytes) -> bool:
        peer = self._peer
        if peer is None:
            return False
        try:
            self._sock.sendto(data, peer)
        except ConnectionRefusedError:  # ICMP port unreachable from an earlier datagram: nobody listens
            return False
        except OSError as err:
            raise LinkError(f"{self.name}: send failed: {err}") from err
        return True

    def _recv_internal(self, timeout_s: float | None) -> bytes:
        try:
            if not self._readable.wait(timeout_s):
                return b""
            data, addr = self._sock.recvfrom(_RECV_SIZE)
        except ConnectionRefusedError:
            return b""
        except OSError as err:
            raise LinkError(f"{self.name}: receive failed: {err}") from err
        if self._listen:
            self._peer = (addr[0], addr[1])
        return data

    def _fileno_internal(self) -> int | None:
        return self._sock.fileno()

    def _close_internal(self) -> None:
        self._sock.close()


# ---------------------------------------------------------------- memory


class _Signal:
    """A readiness descriptor for one direction of a memory pair: an eventfd (a pipe elsewhere).

    Both ends hold the same object; ``closed`` (under the lock) keeps a sender from writing
    to a descriptor number the system may already have given to another file.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.closed = False
        if hasattr(os, "eventfd"):
            self._r = self._w = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        else:  # pragma: no cover - not Linux
            self._r, self._w = os.pipe()
            os.set_blocking(self._r, False)
            os.set_blocking(self._w, False)

    def fileno(self) -> int:
        return self._r

    def set(self) -> None:
        with self._lock:
            if self.closed:
                return
            try:
                if self._r == self._w:
                    os.eventfd_write(self._w, 1)
                else:  # pragma: no cover - not Linux
                    os.write(self._w, b"\0")
            except BlockingIOError:  # already signalled to the brim: readable anyway
                pass

    def clear(self) -> None:
        with self._lock:
            if self.closed:
                return
            try:
                if self._r == self._w:
                    os.eventfd_read(self._r)
                else:  # pragma: no cover - not Linux
                    while os.read(self._r, 4096):
                        pass
            except BlockingIOError:
                pass

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            os.close(self._r)
            if self._w != self._r:  # pragma: no cover - not Linux
                os.close(self._w)


class MemoryLink(Link):
    """One end of an in-process pair (tests): what one end sends, the other receives, in order.

    :meth:`fileno` is an eventfd set by the peer's sends and cleared by this end's receives.
    """

    def __init__(
        self,
        name: str,
        inbox: queue.SimpleQueue[bytes],
        outbox: queue.SimpleQueue[bytes],
        signals: tuple[_Signal, _Signal] | None = None,
    ) -> None:
        super().__init__(name)
        self._inbox = inbox
        self._outbox = outbox
        self._in_signal, self._out_signal = signals if signals is not None else (_Signal(), _Signal())
        self._on_close: Callable[[], None] | None = None

    @classmethod
    def pair(cls, name: str = "memory") -> tuple[MemoryLink, MemoryLink]:
        """Two connected ends ``NAME/a`` and ``NAME/b``."""
        a_to_b: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        b_to_a: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        to_a, to_b = _Signal(), _Signal()
        return (
            cls(f"{name}/a", b_to_a, a_to_b, (to_a, to_b)),
            cls(f"{name}/b", a_to_b, b_to_a, (to_b, to_a)),
        )

    def _send_internal(self, data: bytes) -> bool:
        self._outbox.put(bytes(data))
        self._out_signal.set()  # after the put: a reader woken by it finds the data
        return True

    def _recv_internal(self, timeout_s: float | None) -> bytes:
        try:
            first = self._inbox.get(timeout=timeout_s) if timeout_s != 0.0 else self._inbox.get_nowait()
        except queue.Empty:
            return b""
        chunks = [first]
        while True:  # hand over everything already queued in one chunk, as a serial read would
            try:
                chunks.append(self._inbox.get_nowait())
            except queue.Empty:
                break
        # Clear, then look again: a send whose put we missed either sets the signal after this
        # clear, or its data is seen here and the signal set again. No lost wake-up.
        self._in_signal.clear()
        if not self._inbox.empty():
            self._in_signal.set()
        return chunks[0] if len(chunks) == 1 else b"".join(chunks)

    def _fileno_internal(self) -> int | None:
        return self._in_signal.fileno()

    def _close_internal(self) -> None:
        self._in_signal.close()
        if self._on_close is not None:
            self._on_close()


_named_memory: dict[str, MemoryLink] = {}  # NAME -> end B, waiting for its second opener
_named_lock = threading.Lock()


def _open_memory(rest: str, baud: int) -> Link:
    if not rest:
        raise LinkError("memory:NAME needs a name")
    with _named_lock:
        waiting = _named_memory.pop(rest, None)
        if waiting is not None:
            return waiting
        a, b = MemoryLink.pair(f"memory:{rest}")
        _named_memory[rest] = b

        def forget() -> None:  # end A closed before B was opened: the name is free again
            with _named_lock:
                if _named_memory.get(rest) is b:
                    del _named_memory[rest]
                    b.close()

        a._on_close = forget
        return a


# ---------------------------------------------------------------- factory

LinkOpener = Callable[[str, int], Link]

_SCHEMES: dict[str, LinkOpener] = {
    "tcp": lambda rest, baud: TcpLink(*_host_port(rest, "tcp")),
    "tcpin": lambda rest, baud: TcpServerLink(*_host_port(rest, "tcpin")),
    "udpin": lambda rest, baud: UdpLink(*_host_port(rest, "udpin"), listen=True),
    "udpout": lambda rest, baud: UdpLink(*_host_port(rest, "udpout"), listen=False),
    "memory": _open_memory,
    "fd": _open_fd,
    "serial": lambda rest, baud: SerialLink(rest, baud),
}


def register_link_scheme(scheme: str, opener: LinkOpener) -> None:
    """Add a ``scheme:`` to :func:`open_link` (an opener gets the text after the colon and the baud)."""
    _SCHEMES[scheme] = opener


def link_schemes() -> tuple[str, ...]:
    """The registered schemes, for help texts."""
    return tuple(sorted(_SCHEMES))


def open_link(spec: str, baud: int = 57600) -> Link:
    """Open a link from a device path or a ``scheme:...`` string (see the module docstring)."""
    scheme, sep, rest = spec.partition(":")
    opener = _SCHEMES.get(scheme) if sep else None
    if opener is not None:
        return opener(rest, baud)
    if sep and "/" not in scheme and "\\" not in scheme:
        raise LinkError(
            f"{spec!r}: unknown link scheme {scheme!r}; expected a device path or one of "
            + ", ".join(f"{s}:" for s in link_schemes())
        )
    return SerialLink(spec, baud)


# ---------------------------------------------------------------- a device that comes and goes


def reopener_for(spec: str, baud: int = 57600) -> Callable[[], Link] | None:
    """An opener :class:`ReopeningLink` may call again for ``spec``: a serial device path, else None.

    Not a pty (``/dev/pts/N``): a pty whose other end closed never comes back, and its number goes to
    the next pty opened on the machine (another run's: reopening it would split that run's bytes).
    Not ``fd:N`` (the descriptor is closed with the link; the number is reused). Not the network
    schemes: their connect can block the loop for seconds.
    """
    scheme, sep, _ = spec.partition(":")
    if (sep and scheme in _SCHEMES) or spec.startswith("/dev/pts/"):
        return None
    return lambda: open_link(spec, baud)


def _sum_stats(*parts: LinkStats) -> LinkStats:
    return LinkStats(*(sum(getattr(p, f.name) for p in parts) for f in dataclasses.fields(LinkStats)))


class ReopeningLink:
    """A link that outlives its device: a serial radio unplugged and plugged in again, a pty whose
    other end closed (the launcher of a HIL run gone).

    A read or a write that finds the device gone (:class:`LinkClosedError`) closes it and logs one
    warning; from then on a read waits out its timeout and returns nothing (a hung-up descriptor is
    readable at once, forever: a loop around it would spin and log without end), a write is dropped
    (``dropped_out``), :meth:`fileno` is None, and every ``retry_s`` ``opener()`` is tried again
    (quietly: one info line when it succeeds); with no opener the link stays down. ``recv``/``send``/
    ``fileno``/``stats``/``close`` as a :class:`Link`'s, so a board loop keeps running on it, failsafe
    included, whatever the radio does. Unlike a :class:`Link` it is for one thread (the board's loop):
    the opener runs inside ``recv``/``send``, so it must be quick (a serial device's open is; a TCP
    connect is not: see :func:`reopener_for`).
    """

    def __init__(
        self,
        opener: Callable[[], Link] | None,
        link: Link | None = None,
        *,
        retry_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not (retry_s > 0.0 and retry_s < float("inf")):
            raise ValueError(f"retry_s must be > 0, got {retry_s}")
        if link is None:
            if opener is None:
                raise ValueError("a ReopeningLink needs a link or an opener")
            link = opener()
        self._opener = opener
        self._link: Link | None = link
        self.name = self._link.name
        self.retry_s = retry_s
        self._clock = clock
        self._sleep = sleep
        self._next_try_s = 0.0
        self._closed = False
        self._dropped_while_down = 0
        self._past = LinkStats()  # the counters of the devices closed so far
        #: times the device was lost, and opened again
        self.losses = 0
        self.reopens = 0

    @property
    def up(self) -> bool:
        """Whether a device is open."""
        return self._link is not None

    def _lost(self, err: OSError) -> None:
        assert self._link is not None
        self.losses += 1
        again = f"reopening every {self.retry_s:g} s" if self._opener is not None else "not reopened"
        logger.warning("%s: link lost (%s): reads idle and writes are dropped; %s", self.name, err, again)
        self._retire()
        self._next_try_s = self._clock() + self.retry_s

    def _retire(self) -> None:
        assert self._link is not None
        st = self._link.stats
        p = self._past
        self._past = _sum_stats(p, st)
        with contextlib.suppress(OSError):
            self._link.close()
        self._link = None

    def _try_reopen(self) -> bool:
        now = self._clock()
        if self._opener is None or now < self._next_try_s:
            return False
        self._next_try_s = now + self.retry_s
        try:
            self._link = self._opener()
        except (OSError, OatError) as err:
            logger.debug("%s: reopen failed: %s", self.name, err)
            return False
        self.reopens += 1
        logger.info("%s: link open again", self.name)
        return True

    def _check_open(self) -> None:
        if self._closed:
            raise LinkClosedError(f"{self.name}: link is closed")

    def recv(self, timeout_s: float | None = None) -> bytes:
        """As :meth:`Link.recv`; while the device is gone, ``b""`` after ``timeout_s`` (None: ``retry_s``)."""
        self._check_open()
        if self._link is None and not self._try_reopen():
            wait = self.retry_s if timeout_s is None else timeout_s  # (never 0 for "wait forever": no spin)
            if wait > 0.0:
                self._sleep(wait)
            return b""
        assert self._link is not None
        try:
            return self._link.recv(timeout_s)
        except LinkClosedError as err:
            self._lost(err)
            return b""

    def send(self, data: bytes) -> None:
        """As :meth:`Link.send`; while the device is gone the bytes are dropped (``dropped_out``)."""
        self._check_open()
        if self._link is None and not self._try_reopen():
            self._dropped_while_down += 1
            return
        assert self._link is not None
        try:
            self._link.send(data)
        except LinkClosedError as err:
            self._dropped_while_down += 1
            self._lost(err)

    def fileno(self) -> int | None:
        """The device's descriptor; None while it is gone (poll :meth:`recv` with a timeout then)."""
        self._check_open()
        return None if self._link is None else self._link.fileno()

    @property
    def stats(self) -> LinkStats:
        """The counters over every device opened (a send while none was: ``dropped_out``)."""
        now = self._link.stats if self._link is not None else LinkStats()
        return _sum_stats(self._past, now, LinkStats(dropped_out=self._dropped_while_down))

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    def close(self) -> None:
        """Close the device (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._link is not None:
            self._retire()
