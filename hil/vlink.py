"""A virtual null-modem: two linked pty devices with a paced, impaired relay between them.

``VirtualNullModem`` opens two pseudo-terminals, puts their slave sides in raw mode
and relays bytes master A <-> master B from one background thread (a selector loop),
the way ``socat pty,raw pty,raw`` does, plus what socat does not do:

- baud-rate pacing: on each direction a byte is released no earlier than
  ``10 / baud`` s after the previous one (8N1 framing: start + 8 data + stop bits);
- latency: a fixed delay plus a seeded jitter, uniform in ``[0, jitter_s]`` and drawn
  per chunk the relay reads; order is always kept (a byte never overtakes another);
- loss: independent loss of ``loss_block_bytes``-byte blocks of the stream with
  probability ``loss`` (default blocks of one byte: per-byte loss, see below), or, with
  ``loss_unit = "mavlink"``, of whole MAVLink frames;
- bit errors: independent bit flips with probability ``ber`` per bit.

Loss granularity (a decision, documented in docs/hil.md): the loss and flip patterns
are drawn against *stream positions* (byte ``k`` of a direction, bit ``8k + j``), never
against how the relay happened to chunk its reads. A seed therefore gives the same
damage to the same byte stream on every run, which lockstep reproducibility
(DESIGN section 7) needs. ``loss_block_bytes = 1`` (the default) loses single bytes:
a MAVLink packet of L bytes then fails its CRC with probability 1 - (1 - P)^L.
Set ``loss_block_bytes`` to a radio's air-frame size (e.g. 64) to lose contiguous
runs as a SiK radio does when a frame is lost. ``loss_unit = "mavlink"`` loses whole
MAVLink frames instead, each with probability ``loss``: a SiK radio with MAVLink framing
on (its ``MAVLINK`` parameter, "usually enabled": discuss.px4.io/t/20162) aligns its
air packets to MAVLink frames, so a lost air packet takes whole frames, never parts of
two. The frame boundaries come from the sender's bytes (before any bit error), so the
damage is still a function of the seed and the stream alone. Lost bytes still use wire time.

Buffers. Paced (``baud > 0``), as on a real UART: a direction holds at most
``buffer_bytes`` not yet released; beyond that the relay stops reading the sender,
whose ``write()`` then blocks once the kernel's pty buffer is full (transmit
back-pressure). Bytes released while the receiver does not read wait in the
receiver's kernel pty buffer and then in ours; past ``buffer_bytes`` the oldest are
discarded and counted as ``bytes_overrun`` (a receive overrun, no flow control), so a
sender never blocks forever on an absent reader. Unpaced (``baud == 0``), the relay
behaves like socat: nothing is ever discarded for want of room, a slow or absent
reader back-pressures the sender instead.

The relay itself holds both slave sides open, so clients may open, close and reopen
the devices at will (no EIO/hangup on the masters).
"""

from __future__ import annotations

import errno
import logging
import math
import numbers
import os
import selectors
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

import numpy as np
from numpy.typing import NDArray

from hil.errors import VlinkConfigError, VlinkError

__all__ = [
    "DirectPty",
    "DirectionStats",
    "Impairments",
    "VirtualNullModem",
    "VlinkConfigError",
    "VlinkError",
    "byte_time_s",
]

_log = logging.getLogger(__name__)

# 8N1 framing: 1 start + 8 data + 1 stop bit per byte (the UART convention the issue states).
BITS_PER_BYTE = 10
_READ_CHUNK = 4096
_GAP_BATCH = 256
#: ``Impairments.loss_unit``: blocks of ``loss_block_bytes`` stream bytes, or whole MAVLink frames
LOSS_UNITS = ("block", "mavlink")
_MAVLINK2_STX = 0xFD
_MAVLINK1_STX = 0xFE


# Errors live here because hil/ has no errors module yet (none is owned by anyone);
# they subclass the project root as the standards ask.
def byte_time_s(baud: int) -> float:
    """Wire time of one byte at ``baud`` (8N1), 0.0 for ``baud == 0`` (no pacing)."""
    return BITS_PER_BYTE / baud if baud > 0 else 0.0


@dataclass(frozen=True)
class Impairments:
    """What the virtual wire does to bytes: pacing, latency, jitter, loss, bit errors."""

    baud: int = 0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    ber: float = 0.0
    loss_block_bytes: int = 1
    loss_unit: str = "block"
    buffer_bytes: int = 4096
    stall_s: float = 1.0

    def __post_init__(self) -> None:
        if isinstance(self.baud, bool) or not isinstance(self.baud, int) or self.baud < 0:
            raise VlinkConfigError(f"baud must be an integer >= 0 (0: no pacing), got {self.baud!r}")
        for name in ("latency_s", "jitter_s"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0.0:
                raise VlinkConfigError(f"{name} must be finite and >= 0, got {v!r}")
        for name in ("loss", "ber"):
            v = getattr(self, name)
            if not math.isfinite(v) or not 0.0 <= v <= 1.0:
                raise VlinkConfigError(f"{name} must be a probability in [0, 1], got {v!r}")
        if self.loss_block_bytes < 1:
            raise VlinkConfigError(f"loss_block_bytes must be >= 1, got {self.loss_block_bytes}")
        if self.loss_unit not in LOSS_UNITS:
            units = ", ".join(LOSS_UNITS)
            raise VlinkConfigError(f"loss_unit must be one of {units}, got {self.loss_unit!r}")
        if self.loss_unit == "mavlink" and self.loss_block_bytes != 1:
            raise VlinkConfigError(
                f"loss_block_bytes ({self.loss_block_bytes}) applies to loss_unit 'block' only: "
                "'mavlink' loses whole frames"
            )
        if self.buffer_bytes < 1:
            raise VlinkConfigError(f"buffer_bytes must be >= 1, got {self.buffer_bytes}")
        if not (math.isfinite(self.stall_s) and self.stall_s > 0.0):
            raise VlinkConfigError(f"stall_s must be finite and > 0, got {self.stall_s}")

    @property
    def byte_time_s(self) -> float:
        """Wire time of one byte, 0.0 without pacing."""
        return byte_time_s(self.baud)


@dataclass(frozen=True)
class DirectionStats:
    """Counters of one direction of the relay (``a_to_b`` or ``b_to_a``)."""

    bytes_in: int
    bytes_relayed: int
    bytes_dropped: int
    bits_flipped: int
    bytes_overrun: int
    bytes_pending: int


class _EventStream:
    """Indices of independent Bernoulli(p) events on the integer line, as geometric gaps.

    Gaps are drawn in fixed batches so the event positions depend only on the seed,
    not on how the caller splits its queries (numpy has no such skip sampler).
    """

    def __init__(self, rng: np.random.Generator, p: float) -> None:
        self._rng = rng
        self._p = p
        self._buf: NDArray[np.int64] = np.empty(0, dtype=np.int64)
        self._i = 0
        self._next: int | None = self._gap() - 1 if p > 0.0 else None

    def _gap(self) -> int:
        if self._i >= self._buf.size:
            self._buf = self._rng.geometric(self._p, size=_GAP_BATCH).astype(np.int64)
            self._i = 0
        g = int(self._buf[self._i])
        self._i += 1
        return g

    def take_until(self, end: int) -> NDArray[np.int64]:
        """Event indices below ``end`` not returned before, in increasing order."""
        out: list[int] = []
        while self._next is not None and self._next < end:
            out.append(self._next)
            self._next += self._gap()
        return np.array(out, dtype=np.int64)


class _MavlinkFrames:
    """Which loss unit each byte of a stream is in: a whole MAVLink frame, or one stray byte.

    Written here rather than with pymavlink's parser: only a frame's length is needed
    (magic, ``len`` and, for MAVLink 2, the signed flag), chunk by chunk, without checking
    CRCs or knowing the dialect, as a radio's framer does. A frame is ``12 + len`` bytes
    (MAVLink 2: 10 header + payload + 2 CRC), ``+ 13`` signed (incompat flag 0x01), or
    ``8 + len`` (MAVLink 1); mavlink.io/en/guide/serialization.html. A byte outside a frame
    is a unit by itself.
    """

    def __init__(self) -> None:
        self._unit = -1
        self._left = 0  # bytes of the current frame still to come, once its length is known
        self._head = bytearray()  # the current frame's header while its length is not known

    def units(self, data: bytes) -> NDArray[np.int64]:
        """The unit index of each byte of ``data`` (the stream's next bytes)."""
        n = len(data)
        out = np.empty(n, dtype=np.int64)
        i = 0
        while i < n:
            if self._left:
                k = min(self._left, n - i)
                out[i : i + k] = self._unit
                self._left -= k
                i += k
                continue
            b = data[i]
            if not self._head:
                self._unit += 1
            out[i] = self._unit
            i += 1
            if self._head or b in (_MAVLINK2_STX, _MAVLINK1_STX):
                self._head.append(b)
                self._frame_length()
        return out

    def _frame_length(self) -> None:
        h = self._head
        if h[0] == _MAVLINK2_STX and len(h) >= 3:
            total = 12 + h[1] + (13 if h[2] & 0x01 else 0)
        elif h[0] == _MAVLINK1_STX and len(h) >= 2:
            total = 8 + h[1]
        else:
            return
        self._left = total - len(h)
        self._head = bytearray()


class _Direction:
    """One direction of the relay: its queue, impairment streams and counters."""

    def __init__(
        self, name: str, src_fd: int, dst_fd: int, imp: Impairments, seed: np.random.SeedSequence
    ) -> None:
        self.name = name
        self.src_fd = src_fd
        self.dst_fd = dst_fd
        self.imp = imp
        loss_seed, ber_seed, jitter_seed = seed.spawn(3)
        self._loss = _EventStream(np.random.default_rng(loss_seed), imp.loss)
        self._ber = _EventStream(np.random.default_rng(ber_seed), imp.ber)
        self._jitter_rng = np.random.default_rng(jitter_seed)
        self._tb = imp.byte_time_s
        self._wire_free_t = -math.inf
        self._last_release_t = -math.inf
        self._stream_pos = 0
        self._last_lost_unit = -1
        self._frames = _MavlinkFrames() if imp.loss_unit == "mavlink" else None
        self.queue: deque[tuple[bytes, NDArray[np.float64]]] = deque()
        self.queued_bytes = 0
        self.out_buf = bytearray()
        self.bytes_in = 0
        self.bytes_relayed = 0
        self.bytes_dropped = 0
        self.bits_flipped = 0
        self.bytes_overrun = 0
        self._last_drain_s = time.monotonic()
        # A clean, unpaced wire (the lockstep bus and radio): bytes go straight to the receive
        # buffer, without the per-chunk numpy work of the impaired path (about 40 us a chunk,
        # several chunks per lockstep step: benchmarks/fil.py).
        self.clean = (
            self._tb == 0.0 and imp.latency_s == 0.0 and imp.jitter_s == 0.0 and imp.loss == 0.0
            and imp.ber == 0.0
        )  # fmt: skip

    def stalled(self, now_s: float) -> bool:
        """Unpaced only: the receive buffer is full and the receiver has read nothing for ``stall_s``."""
        return (
            self._tb == 0.0
            and len(self.out_buf) >= self.imp.buffer_bytes
            and now_s - self._last_drain_s > self.imp.stall_s
        )

    def stall_deadline_s(self) -> float | None:
        """When a full, unpaced receive buffer will count as stalled; None if it is not full."""
        if self._tb > 0.0 or len(self.out_buf) < self.imp.buffer_bytes:
            return None
        return self._last_drain_s + self.imp.stall_s

    def can_read(self, now_s: float) -> bool:
        """Whether the relay may read the sender now (else back-pressure on the sender)."""
        return self.room(now_s) > 0

    def room(self, now_s: float) -> int:
        """How many bytes the relay can take from the sender now.

        Paced, only the transmit buffer counts (a receiver that does not read overruns,
        as a UART without flow control does); unpaced, the receive buffer counts too,
        so a slow reader slows the sender down, as with socat -- until the receiver has
        read nothing for ``stall_s``: an absent reader must not block the sender forever.
        """
        counts_rx = self._tb == 0.0 and not self.stalled(now_s)
        used = self.queued_bytes + (len(self.out_buf) if counts_rx else 0)
        return max(self.imp.buffer_bytes - used, 0)

    def accept(self, data: bytes, t_read_s: float) -> None:
        """Put bytes read from the sender on the virtual wire (impairments applied here)."""
        n = len(data)
        if n == 0:
            return
        self.bytes_in += n
        if self.clean and not self.queue:
            self._stream_pos += n
            self.out_buf += data
            return
        steps = np.arange(1, n + 1, dtype=np.float64)
        if self._tb > 0.0:
            tx_start = max(t_read_s, self._wire_free_t)
            tx_end = tx_start + self._tb * steps
            self._wire_free_t = float(tx_end[-1])
        else:
            tx_end = np.full(n, t_read_s)
        delay_s = self.imp.latency_s
        if self.imp.jitter_s > 0.0:
            delay_s += float(self._jitter_rng.uniform(0.0, self.imp.jitter_s))
        # Order kept: never earlier than the previous byte (plus a byte time when paced).
        release = np.maximum(tx_end + delay_s, self._last_release_t + self._tb * steps)
        self._last_release_t = float(release[-1])

        arr = np.frombuffer(data, dtype=np.uint8).copy()
        pos0 = self._stream_pos
        self._stream_pos += n
        flips = self._ber.take_until(8 * (pos0 + n)) - 8 * pos0
        if flips.size:
            np.bitwise_xor.at(arr, flips // 8, (1 << (flips % 8)).astype(np.uint8))
        keep = np.ones(n, dtype=bool)
        if self.imp.loss > 0.0:
            if self._frames is not None:  # from the sender's bytes, before the bit errors
                unit = self._frames.units(data)
            else:
                unit = (pos0 + np.arange(n)) // self.imp.loss_block_bytes
            first_unit, last_unit = int(unit[0]), int(unit[-1])
            lost = self._loss.take_until(last_unit + 1)
            if self._last_lost_unit == first_unit:  # a unit lost in the previous chunk goes on here
                lost = np.concatenate([[first_unit], lost])
            if lost.size:
                self._last_lost_unit = int(lost[-1])
                keep = ~np.isin(unit, lost)
        n_kept = int(keep.sum())
        self.bytes_dropped += n - n_kept
        if flips.size:
            self.bits_flipped += int(keep[flips // 8].sum())
        if n_kept:
            self.queue.append((arr[keep].tobytes(), release[keep]))
        self.queued_bytes += n_kept

    def release(self, now_s: float) -> None:
        """Move the bytes due by ``now_s`` from the wire to the receive buffer."""
        while self.queue:
            data, times = self.queue[0]
            k = int(np.searchsorted(times, now_s, side="right"))
            if k == 0:
                break
            self.out_buf += data[:k]
            self.queued_bytes -= k
            if k == len(data):
                self.queue.popleft()
            else:
                self.queue[0] = (data[k:], times[k:])
                break
        excess = len(self.out_buf) - self.imp.buffer_bytes
        if excess > 0 and (self._tb > 0.0 or self.stalled(now_s)):
            del self.out_buf[:excess]
            self.bytes_overrun += excess

    def next_release_s(self) -> float | None:
        """Time the next queued byte is due, None when the wire is empty."""
        return float(self.queue[0][1][0]) if self.queue else None

    def flush(self) -> bool:
        """Write the receive buffer to the receiver; True when bytes are left (it is full)."""
        while self.out_buf:
            try:
                n = os.write(self.dst_fd, self.out_buf)
            except BlockingIOError:
                return True
            except OSError as err:
                if err.errno == errno.EIO:
                    return True
                raise
            self.bytes_relayed += n
            del self.out_buf[:n]
            self._last_drain_s = time.monotonic()
        self._last_drain_s = time.monotonic()
        return False

    def stats(self) -> DirectionStats:
        """A snapshot of the counters."""
        return DirectionStats(
            bytes_in=self.bytes_in,
            bytes_relayed=self.bytes_relayed,
            bytes_dropped=self.bytes_dropped,
            bits_flipped=self.bits_flipped,
            bytes_overrun=self.bytes_overrun,
            bytes_pending=self.queued_bytes + len(self.out_buf),
        )


class VirtualNullModem:
    """Two linked pty devices with a paced, impaired relay between them.

    Use as a context manager or call :meth:`start` / :meth:`stop`; programs open
    :attr:`path_a` and :attr:`path_b` (or the optional symlinks) as serial ports.
    """

    def __init__(
        self,
        impairments: Impairments | None = None,
        *,
        seed: int | None = None,
        link_a: str | Path | None = None,
        link_b: str | Path | None = None,
        impairments_b_to_a: Impairments | None = None,
    ) -> None:
        self.impairments = impairments if impairments is not None else Impairments()
        self.impairments_b_to_a = impairments_b_to_a if impairments_b_to_a is not None else self.impairments
        self.seed = seed
        self.link_a = Path(link_a) if link_a is not None else None
        self.link_b = Path(link_b) if link_b is not None else None
        self._fds: list[int] = []
        self._dirs: tuple[_Direction, _Direction] | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._wake_w = -1
        self._error: BaseException | None = None
        self._links_made: list[Path] = []
        self.path_a = ""
        self.path_b = ""
        # numpy's SeedSequence takes integers >= 0 only: refused here, before any pty is opened
        if seed is not None and (
            isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0
        ):
            raise VlinkConfigError(f"seed must be an integer >= 0 (or None), got {seed!r}")

    # ------------------------------------------------------------ lifecycle

    def start(self) -> VirtualNullModem:
        """Open the two ptys, make the optional symlinks and start the relay thread."""
        if self._thread is not None:
            raise VlinkError("the virtual null-modem is already running")
        try:
            master_a, slave_a = os.openpty()
            self._fds += [master_a, slave_a]
            master_b, slave_b = os.openpty()
            self._fds += [master_b, slave_b]
            wake_r, wake_w = os.pipe()
            self._fds += [wake_r, wake_w]
            for fd in (slave_a, slave_b):
                tty.setraw(fd)
            for fd in (master_a, master_b, wake_r, wake_w):
                os.set_blocking(fd, False)
            self.path_a = os.ttyname(slave_a)
            self.path_b = os.ttyname(slave_b)
            for link, target in ((self.link_a, self.path_a), (self.link_b, self.path_b)):
                if link is not None:
                    self._make_link(link, target)
        except OSError as err:
            self._close_all()
            raise VlinkError(f"cannot set up the virtual null-modem: {err}") from err
        except VlinkError:
            self._close_all()
            raise
        ss = np.random.SeedSequence(self.seed)
        seed_ab, seed_ba = ss.spawn(2)
        self._dirs = (
            _Direction("a_to_b", master_a, master_b, self.impairments, seed_ab),
            _Direction("b_to_a", master_b, master_a, self.impairments_b_to_a, seed_ba),
        )
        self._wake_w = wake_w
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._run, args=(wake_r,), name=f"vlink {self.path_a}<->{self.path_b}", daemon=True
        )
        self._thread.start()
        _log.info("virtual null-modem %s <-> %s (%s)", self.path_a, self.path_b, self.impairments)
        return self

    def stop(self) -> None:
        """Stop the relay, close every fd and remove the symlinks (idempotent)."""
        thread = self._thread
        if thread is not None:
            self._stop.set()
            try:
                os.write(self._wake_w, b"\0")
            except OSError:
                pass
            thread.join(timeout=5.0)
            if thread.is_alive():  # pragma: no cover - would be a relay bug
                _log.error("vlink relay thread did not stop within 5 s")
            self._thread = None
        self._close_all()

    def __enter__(self) -> VirtualNullModem:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    def __del__(self) -> None:
        if self._fds:
            _log.warning("VirtualNullModem %s <-> %s was never stopped", self.path_a, self.path_b)

    # ------------------------------------------------------------ queries

    @property
    def running(self) -> bool:
        """Whether the relay thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def paths(self) -> tuple[str, str]:
        """The two device paths as clients should open them (symlinks when made)."""
        a = str(self.link_a) if self.link_a is not None else self.path_a
        b = str(self.link_b) if self.link_b is not None else self.path_b
        return a, b

    def stats(self) -> dict[str, DirectionStats]:
        """Per-direction counters: ``{"a_to_b": ..., "b_to_a": ...}``."""
        if self._dirs is None:
            raise VlinkError("the virtual null-modem was never started")
        with self._lock:
            return {d.name: d.stats() for d in self._dirs}

    def wait_idle(self, timeout_s: float = 5.0) -> bool:
        """Wait until nothing is pending in either direction; False on timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(s.bytes_pending == 0 for s in self.stats().values()):
                return True
            time.sleep(0.002)
        return False

    def check(self) -> None:
        """Raise :class:`VlinkError` if the relay thread died on an error."""
        if self._error is not None:
            raise VlinkError(f"vlink relay failed: {self._error}") from self._error

    # ------------------------------------------------------------ internals

    def _make_link(self, link: Path, target: str) -> None:
        if link.is_symlink():
            link.unlink()
        elif link.exists():
            raise VlinkError(f"{link} exists and is not a symlink: refusing to replace it")
        link.symlink_to(target)
        self._links_made.append(link)

    def _close_all(self) -> None:
        for link in self._links_made:
            try:
                if link.is_symlink() and os.readlink(link) in (self.path_a, self.path_b):
                    link.unlink()
            except OSError as err:
                _log.warning("cannot remove symlink %s: %s", link, err)
        self._links_made.clear()
        for fd in self._fds:
            try:
                os.close(fd)
            except OSError:
                pass
        self._fds.clear()

    def _run(self, wake_r: int) -> None:
        if self._dirs is None:
            raise VlinkError("relay started without its directions")
        dirs = self._dirs
        by_src = {d.src_fd: d for d in dirs}
        sel = selectors.DefaultSelector()
        registered: dict[int, int] = {}

        def want(fd: int, events: int) -> None:
            old = registered.get(fd, 0)
            if events == old:
                return
            if old and events:
                sel.modify(fd, events)
            elif events:
                sel.register(fd, events)
            else:
                sel.unregister(fd)
            if events:
                registered[fd] = events
            else:
                registered.pop(fd, None)

        try:
            sel.register(wake_r, selectors.EVENT_READ)
            while not self._stop.is_set():
                now = time.monotonic()
                blocked: dict[int, bool] = {}
                with self._lock:
                    for d in dirs:
                        d.release(now)
                        blocked[d.dst_fd] = d.flush()
                for fd in by_src:
                    ev = selectors.EVENT_READ if by_src[fd].can_read(now) else 0
                    if blocked.get(fd):
                        ev |= selectors.EVENT_WRITE
                    want(fd, ev)
                due = [t for t in (d.next_release_s() for d in dirs) if t is not None]
                # A full unpaced receive buffer is re-examined when it would count as stalled.
                due += [t for t in (d.stall_deadline_s() for d in dirs) if t is not None and t > now]
                timeout = max(min(due) - time.monotonic(), 0.0) if due else None
                for key, mask in sel.select(timeout):
                    fd = key.fd
                    if fd == wake_r:
                        try:
                            os.read(wake_r, 64)
                        except BlockingIOError:
                            pass
                        continue
                    if mask & selectors.EVENT_READ and fd in by_src:
                        d = by_src[fd]
                        room = d.room(time.monotonic())
                        if room == 0:
                            continue
                        try:
                            data = os.read(fd, min(_READ_CHUNK, room))
                        except BlockingIOError:
                            continue
                        except OSError as err:
                            if err.errno == errno.EIO:  # no slave open: cannot happen, we hold both
                                continue
                            raise
                        with self._lock:
                            d.accept(data, time.monotonic())
                            if d.clean:  # nothing to wait for: deliver now, before the loop's bookkeeping
                                d.flush()
        except Exception as err:  # recorded for check() and logged, not swallowed
            self._error = err
            _log.exception("vlink relay thread failed")
        finally:
            sel.close()


class DirectPty:
    """One pty pair without a relay: the master descriptor for a child to inherit, the slave path.

    The clean, unpaced links of :mod:`hil.launcher` (the vehicle bus always, the radio in
    lockstep without impairments): one process works on :attr:`master_fd` (handed down with
    ``pass_fds``: ``serial:fd:N`` on the bus, ``fd:N`` for a link), the other opens
    :attr:`path` as a serial device. Why: a relay reads every write and writes it again, two
    wake-ups and about 0.15 ms of CPU per lockstep step (benchmarks/fil.py), for a wire that
    does nothing to the bytes. The owner keeps both ends open, so either client may exit and
    be started again (no hangup on the other end); what is written while nobody reads waits
    in the kernel's pty buffer (a few KB), then the writer's bus drops it
    (``protocol.canbus.WRITE_STALL_S``).
    """

    def __init__(self) -> None:
        self.master_fd = -1
        self.slave_fd = -1
        self.path = ""

    def start(self) -> DirectPty:
        """Open the pair (slave in raw mode)."""
        if self.master_fd >= 0:
            raise VlinkError("the pty pair is already open")
        try:
            self.master_fd, self.slave_fd = os.openpty()
            tty.setraw(self.slave_fd)
            os.set_blocking(self.master_fd, False)
            self.path = os.ttyname(self.slave_fd)
        except OSError as err:
            self.stop()
            raise VlinkError(f"cannot open a pty pair: {err}") from err
        _log.info("direct pty pair: master fd %d, slave %s", self.master_fd, self.path)
        return self

    @property
    def running(self) -> bool:
        """Whether the pair is open."""
        return self.master_fd >= 0

    def stop(self) -> None:
        """Close both ends (idempotent)."""
        for fd in (self.master_fd, self.slave_fd):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.master_fd = self.slave_fd = -1

    def __enter__(self) -> DirectPty:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()
