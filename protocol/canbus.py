"""The vehicle-bus contract (DESIGN section 6): DroneCAN messages over python-can.

Messages are frozen dataclasses with units in their names; each maps to one DSDL
type of the ``dronecan`` package, which does the serialisation and the multi-frame
transfers (``Transfer(...).to_frames()`` / ``from_frames()``). The bus I/O is
python-can's, done here: the ``dronecan`` python-can driver of 1.0.27 is broken
(DESIGN section 12). :class:`CanNode` sends messages and reassembles received
transfers, dropping and counting garbage.

Lockstep (DESIGN section 7), see docs/protocol.md: the plant publishes the sample of
step k with ``RawImu.timestamp_usec`` = the step's simulated time and transfer id
``k mod 32``; the board answers with the ArrayCommand transfer carrying the *same
transfer id* as the RawImu transfer it answers (:meth:`Received.answers`).

``IFACE:CHANNEL`` (``virtual:oat0``, ``serial:/dev/pts/5``, ``socketcan:can0``) is parsed
by :func:`parse_can_spec`, shared by every command through :func:`add_can_arguments`;
``serial:fd:N`` is the serial wire format on a descriptor N inherited from the parent
process (the master of a pty pair whose slave the peer opens by path: no relay).
"""

from __future__ import annotations

import argparse
import binascii
import contextlib
import fcntl
import logging
import math
import os
import select
import struct
import termios
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, cast

import can
import dronecan
from can.interfaces.serial.serial_can import SerialBus
from dronecan import uavcan

from protocol.errors import CanMessageError, CanSpecError
from protocol.links import parse_descriptor
from protocol.vehicle import VehicleDescription

__all__ = [
    "ACCEPTED_INTERFACES",
    "LOCKSTEP_TRANSFER_ID_MODULO",
    "ActuatorCommand",
    "BufferedSerialBus",
    "CanMessage",
    "CanNode",
    "CanNodeStats",
    "CanSpec",
    "CanSpecError",
    "EscStatus",
    "FdSerialBus",
    "MagneticField",
    "NodeStatus",
    "RawImu",
    "Received",
    "StaticPressure",
    "StaticTemperature",
    "add_can_arguments",
    "batched",
    "bus_from_args",
    "bus_wait_readable",
    "decode_frames",
    "encode_frame_data",
    "encode_frames",
    "lockstep_transfer_id",
    "open_bus",
    "parse_can_spec",
    "serial_frame_bytes",
]

logger = logging.getLogger(__name__)

ACCEPTED_INTERFACES = ("virtual", "serial", "socketcan")
FD_CHANNEL_PREFIX = "fd:"  # serial:fd:N, the serial wire format on an inherited descriptor N
# A write blocked this long (the peer's end open but nobody reading it: a board started before the
# plant, the pty's ~16 KB full) drops the rest, as a CAN controller with nobody on the bus does not
# block its application. Short: a real-time board blocked for 1 s stalled its whole loop (the GCS
# saw the IMU stale and the board failed safe). A live lockstep peer reads every step (< 1 KB).
WRITE_STALL_S = 0.02
LOCKSTEP_TRANSFER_ID_MODULO = 32  # DroneCAN transfer ids are 5 bits (DroneCAN spec, tail byte)
COMMAND_TYPE_PWM = 4  # uavcan.equipment.actuator.Command.COMMAND_TYPE_PWM (DSDL)
_MAX_ARRAY_COMMANDS = 15  # uavcan.equipment.actuator.ArrayCommand: Command[<=15] (DSDL)

# Transfer priorities as libcanard names them (0 highest .. 31 lowest): HIGH 8, MEDIUM 16, LOW 24.
PRIORITY_HIGH, PRIORITY_MEDIUM, PRIORITY_LOW = 8, 16, 24


# ---------------------------------------------------------------- IFACE:CHANNEL


@dataclass(frozen=True)
class CanSpec:
    """A python-can interface name and channel."""

    interface: str
    channel: str

    def __str__(self) -> str:
        return f"{self.interface}:{self.channel}"


def parse_can_spec(text: str) -> CanSpec:
    """Parse ``IFACE:CHANNEL`` (``virtual:oat0``, ``serial:/dev/pts/5``, ``socketcan:can0``)."""
    interface, sep, channel = text.partition(":")
    if not sep or not channel:
        raise CanSpecError(
            f"{text!r}: expected IFACE:CHANNEL with IFACE one of {', '.join(ACCEPTED_INTERFACES)} "
            "(e.g. virtual:oat0, serial:/dev/pts/5, socketcan:can0)"
        )
    if interface not in ACCEPTED_INTERFACES:
        raise CanSpecError(
            f"{text!r}: unknown CAN interface {interface!r}; accepted: {', '.join(ACCEPTED_INTERFACES)}"
        )
    return CanSpec(interface, channel)


def _descriptor(channel: str) -> int:
    return parse_descriptor(channel[len(FD_CHANNEL_PREFIX) :], f"serial:{channel}", CanSpecError)


def open_bus(spec: CanSpec | str, **kwargs: Any) -> can.BusABC:
    """Open a python-can bus (``interface=``, never the deprecated ``bustype=``).

    ``serial`` opens a :class:`BufferedSerialBus`: python-can's serial interface with its
    wire format unchanged (a stock ``can.Bus(interface="serial")`` at the other end
    interoperates), read in chunks and written in batches. ``serial:fd:N`` opens an
    :class:`FdSerialBus` on descriptor N, inherited from the parent (a pty master).
    """
    s = parse_can_spec(spec) if isinstance(spec, str) else spec
    kw = dict(kwargs)
    try:
        if s.interface == "serial" and s.channel.startswith(FD_CHANNEL_PREFIX):
            return FdSerialBus(_descriptor(s.channel), **kw)
        if s.interface == "serial":
            return BufferedSerialBus(s.channel, **kw)
        return can.Bus(interface=s.interface, channel=s.channel, **kw)
    except (can.CanError, OSError, ValueError, ImportError) as err:
        raise CanSpecError(f"cannot open CAN bus {s}: {err}") from err


# ---------------------------------------------------------------- serial line

# python-can's serial interface frame (python-can docs, "CAN over Serial"): 0xAA, uint32 LE
# timestamp (ms), DLC, uint32 LE arbitration id (bit 31: extended, 30: remote, 29: error),
# DLC data bytes, 0xBB.
_SER_START, _SER_END = 0xAA, 0xBB
_SER_HEADER = 10  # start byte + timestamp + DLC + id
_CAN_EFF_FLAG, _CAN_RTR_FLAG, _CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
_CAN_ID_MASK_EXT, _CAN_ID_MASK_STD = 0x1FFFFFFF, 0x7FF
_SER_READ_SIZE = 65536
_SER_HEAD = struct.Struct("<IBI")  # timestamp, DLC, id word (after the start byte)
_SER_EXT_HEAD = struct.Struct("<BIBI")  # start byte, timestamp, DLC, id word


def serial_frame_bytes(msg: can.Message) -> bytes:
    """The bytes python-can's ``SerialBus.send`` writes for ``msg`` (same layout, same checks)."""
    try:
        stamp = struct.pack("<I", int(msg.timestamp * 1000))
    except struct.error:
        raise ValueError(f"Timestamp is out of range: {msg.timestamp}") from None
    if msg.is_extended_id:
        arb = (msg.arbitration_id & _CAN_ID_MASK_EXT) | _CAN_EFF_FLAG
    else:
        arb = msg.arbitration_id & _CAN_ID_MASK_STD
    if msg.is_error_frame:
        arb |= _CAN_ERR_FLAG
    if msg.is_remote_frame:
        arb |= _CAN_RTR_FLAG
    return b"\xaa" + stamp + bytes((msg.dlc,)) + struct.pack("<I", arb) + bytes(msg.data) + b"\xbb"


class BufferedSerialBus(SerialBus):
    """python-can's ``serial`` interface, same wire format, read in chunks and written in batches.

    Why a subclass: the stock ``SerialBus`` reads one frame with six ``read()`` calls (each a
    select and a read in pyserial), ignores ``recv``'s timeout (it blocks for its pyserial
    timeout on an idle line), and writes every frame with its own ``write()``. A 7-frame RawIMU
    transfer then costs 42 reads on one side and 7 writes on the other, which made the lockstep
    split system 2.2x real time (benchmarks/fil.py; py-spy put most of each step in those calls).
    Here a read takes everything the tty holds into a buffer and frames are cut from it
    (a frame split across reads waits for its rest, garbage before a start byte is skipped and
    counted, a frame with a bad DLC or end byte raises :class:`can.CanOperationError` after the
    start byte is dropped, so the next frame is found); ``recv`` honours its timeout with
    ``select``; :meth:`send_batch` and :func:`batched` write many frames in one ``write()``.
    tests/test_canbus.py runs it against a stock ``can.Bus(interface="serial")`` both ways.
    """

    def __init__(self, channel: str, baudrate: int = 115200, timeout: float = 0.1, **kwargs: Any) -> None:
        super().__init__(channel, baudrate=baudrate, timeout=timeout, **kwargs)
        self._init_buffers()

    def _init_buffers(self) -> None:
        self._rx = bytearray()
        self._tx = bytearray()
        self._hold = 0
        try:
            self._fd: int | None = int(self._ser.fileno())
        except (OSError, AttributeError, ValueError):  # a pyserial URL without a descriptor
            self._fd = None
        self.garbage_bytes = 0  # bytes skipped outside any frame
        self.bad_frames = 0  # frames refused for their DLC or end byte
        self.writes = 0
        self.bytes_written = 0
        self.bytes_read = 0
        self.tx_dropped_bytes = 0  # written to a peer that read nothing for WRITE_STALL_S: dropped
        self._tx_stalled = False
        try:
            self._fd_nonblocking = self._fd is not None and not os.get_blocking(self._fd)
        except OSError:
            self._fd_nonblocking = False

    # ------------------------------------------------------------ receive

    @property
    def bytes_received(self) -> int:
        """Bytes that reached this end: read from the device so far plus those waiting in the tty."""
        return self.bytes_read + int(self._ser.in_waiting)

    def buffered_frame(self) -> bool:
        """Whether a whole frame (or bytes that will be refused) is already buffered."""
        rx = self._rx
        if not rx:
            return False
        if rx[0] != _SER_START:
            return True  # garbage to skip: a recv() would make progress without reading
        if len(rx) < _SER_HEADER:
            return False
        dlc = rx[5]
        return dlc > 8 or len(rx) >= _SER_HEADER + dlc + 1

    def wait_readable(self, timeout_s: float | None) -> bool:
        """Wait up to ``timeout_s`` until :meth:`recv` would find a frame or bytes to read."""
        if self.buffered_frame():
            return True
        if self._fd is None:
            return True
        ready, _, _ = select.select([self._fd], [], [], timeout_s)
        return bool(ready)

    def _parse(self) -> can.Message | None:
        raw = self._parse_raw()
        if raw is None:
            return None
        arb, dlc, data, stamp_ms = raw
        extended = bool(arb & _CAN_EFF_FLAG)
        return can.Message(
            timestamp=stamp_ms / 1000,
            arbitration_id=arb & (_CAN_ID_MASK_EXT if extended else _CAN_ID_MASK_STD),
            dlc=dlc,
            data=data,
            is_extended_id=extended,
            is_error_frame=bool(arb & _CAN_ERR_FLAG),
            is_remote_frame=bool(arb & _CAN_RTR_FLAG),
        )

    def recv_raw(self, timeout_s: float | None) -> tuple[int, int, bytes, int] | None:
        """The next frame as (id word with python-can's flag bits, DLC, data, timestamp ms), or None.

        :meth:`recv` without a ``can.Message`` per frame (for :class:`CanNode`; no filters).
        """
        raw = self._parse_raw()
        if raw is not None:
            return raw
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            if self._read_available(left):
                raw = self._parse_raw()
                if raw is not None:
                    return raw
            if deadline is not None and (left == 0.0 or time.monotonic() >= deadline):
                return None

    def _parse_raw(self) -> tuple[int, int, bytes, int] | None:
        rx = self._rx
        while rx:
            if rx[0] != _SER_START:
                start = rx.find(b"\xaa")
                skip = len(rx) if start < 0 else start
                self.garbage_bytes += skip
                del rx[:skip]
                continue
            if len(rx) < _SER_HEADER:
                return None
            dlc = rx[5]
            if dlc > 8:
                del rx[:1]
                self.bad_frames += 1
                raise can.CanOperationError("received DLC may not exceed 8 bytes")
            end = _SER_HEADER + dlc
            if len(rx) <= end:
                return None
            if rx[end] != _SER_END:
                del rx[:1]
                self.bad_frames += 1
                raise can.CanOperationError(f"invalid delimiter byte while reading message: {rx[end - 1]}")
            stamp, _, arb = _SER_HEAD.unpack_from(rx, 1)
            data = bytes(rx[_SER_HEADER:end])
            del rx[: end + 1]
            return arb, dlc, data, stamp
        return None

    def _read_available(self, timeout_s: float | None) -> bool:
        """Append what the device holds (waiting up to ``timeout_s``); False if nothing came."""
        if self._fd is None:  # no descriptor: pyserial's own blocking read
            data = self._ser.read(self._ser.in_waiting or 1)
        else:
            # a zero timeout on a non-blocking descriptor: read at once (a select first would only
            # repeat what the caller's wait_readable just asked, one system call per lockstep step)
            if not (timeout_s == 0.0 and self._fd_nonblocking):
                ready, _, _ = select.select([self._fd], [], [], timeout_s)
                if not ready:
                    return False
            try:
                data = os.read(self._fd, _SER_READ_SIZE)
            except BlockingIOError:
                return False
            except OSError as err:
                raise can.CanOperationError(f"could not read from serial: {err}") from err
            if not data:
                raise can.CanOperationError("could not read from serial: device closed")
        self._rx += data
        self.bytes_read += len(data)
        return bool(data)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._parse()
        if msg is not None:
            return msg, False
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            if self._read_available(left):
                msg = self._parse()
                if msg is not None:
                    return msg, False
            if left is not None and left <= 0.0:
                return None, False
            if deadline is not None and time.monotonic() >= deadline:
                return None, False

    # ------------------------------------------------------------ send

    def _write(self, data: bytes | bytearray) -> None:
        """Write all of ``data``: straight to the descriptor, waiting only when the tty is full.

        Why not ``self._ser.write``: pyserial follows every write with a ``select`` for
        writability (its infinite write timeout), a second system call per batch; the
        lockstep profile had the plant's and the board's writes at the top of their time.
        """
        fd = self._fd
        if fd is None or not self._ser.is_open:
            self._write_pyserial(data)
            return
        view = memoryview(data)
        stalled_since: float | None = None
        while view:
            try:
                n = os.write(fd, view)
            except BlockingIOError:  # the tty's buffer is full: wait until it drains
                now = time.monotonic()
                if stalled_since is None:
                    stalled_since = now
                if self._tx_stalled or now - stalled_since >= WRITE_STALL_S:
                    # Nobody reads the other end (a peer stopped, its end held open by a parent):
                    # drop the rest, as a UART without flow control would, rather than block forever;
                    # until a write goes through again, without waiting.
                    if not self._tx_stalled:
                        logger.warning("serial bus: the peer reads nothing (buffer full for %.2f s): "
                                       "dropping output until it does", WRITE_STALL_S)  # fmt: skip
                    self._tx_stalled = True
                    self.tx_dropped_bytes += len(view)
                    return
                select.select([], [fd], [], WRITE_STALL_S)
                continue
            except OSError as err:
                raise can.CanOperationError(f"could not write to serial: {err}") from err
            stalled_since = None
            self._tx_stalled = False
            view = view[n:]
        self.writes += 1
        self.bytes_written += len(data)

    def _write_pyserial(self, data: bytes | bytearray) -> None:
        import serial  # pyserial: python-can's dependency for this interface

        try:
            self._ser.write(data)
        except serial.PortNotOpenError as error:
            raise can.CanOperationError("writing to closed port") from error
        except serial.SerialTimeoutException as error:
            raise can.CanTimeoutError() from error
        self.writes += 1
        self.bytes_written += len(data)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send one frame (held until the end of a :func:`batched` block if inside one)."""
        frame = serial_frame_bytes(msg)
        if self._hold:
            self._tx += frame
        else:
            self._write(frame)

    def send_raw(self, can_id: int, datas: Sequence[bytes]) -> None:
        """Send extended data frames with one id (timestamp 0, as an unstamped ``can.Message``)."""
        word = (can_id & _CAN_ID_MASK_EXT) | _CAN_EFF_FLAG
        pack = _SER_EXT_HEAD.pack
        data = b"".join(pack(_SER_START, 0, len(d), word) + d + b"\xbb" for d in datas)
        if self._hold:
            self._tx += data
        elif data:
            self._write(data)

    def send_batch(self, msgs: Sequence[can.Message]) -> None:
        """Send frames in one ``write()`` (or add them to the held batch)."""
        data = b"".join(serial_frame_bytes(m) for m in msgs)
        if self._hold:
            self._tx += data
        elif data:
            self._write(data)

    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        """Hold every frame sent inside the block and write them together at its end."""
        self._hold += 1
        try:
            yield
        finally:
            self._hold -= 1
            if not self._hold and self._tx:
                data = bytes(self._tx)
                self._tx.clear()
                self._write(data)

    @contextlib.contextmanager
    def capture(self) -> Iterator[bytearray]:
        """Keep the wire bytes of every frame sent inside the block, unwritten, in the buffer yielded.

        For work done ahead of time (the lockstep plant's next step, computed while the board
        answers this one): :meth:`write_bytes` writes them later, or they are dropped.
        """
        out = bytearray()
        start = len(self._tx)
        self._hold += 1
        try:
            yield out
        finally:
            self._hold -= 1
            out += self._tx[start:]
            del self._tx[start:]

    def write_bytes(self, data: bytes | bytearray) -> None:
        """Write wire bytes made by :meth:`capture` (held if inside a :func:`batched` block)."""
        if self._hold:
            self._tx += data
        elif data:
            self._write(data)


class _DescriptorPort:
    """The members of a pyserial ``Serial`` that :class:`BufferedSerialBus` uses, on a bare descriptor."""

    def __init__(self, fd: int) -> None:
        os.fstat(fd)  # OSError (EBADF) when the descriptor is not open in this process
        os.set_blocking(fd, False)
        self._fd = fd
        self.is_open = True

    def fileno(self) -> int:
        """The descriptor."""
        return self._fd

    @property
    def in_waiting(self) -> int:
        """Bytes the kernel holds for reading (FIONREAD, as pyserial asks it)."""
        if not self.is_open:
            return 0
        raw = fcntl.ioctl(self._fd, termios.FIONREAD, b"\0\0\0\0")
        return int(struct.unpack("I", raw)[0])

    def close(self) -> None:
        """Close the descriptor (idempotent)."""
        if self.is_open:
            self.is_open = False
            os.close(self._fd)


class FdSerialBus(BufferedSerialBus):
    """:class:`BufferedSerialBus` on a descriptor already open, e.g. a pty master handed down by a parent.

    ``open_bus("serial:fd:N")``. Why: a pty pair used directly (one process on the master it
    inherited, the other on the slave path through python-can's ``serial`` interface) is a
    real serial line without a relay in the middle; the relay (:mod:`hil.vlink`) cost two
    wake-ups and ~0.15 ms of CPU per lockstep step (benchmarks/fil.py). Same wire format,
    same reads and batched writes; the bus owns (and closes) the descriptor. Input already
    waiting when the bus opens is discarded, as pyserial's ``open`` discards it on the other end.
    """

    def __init__(self, fd: int, **kwargs: Any) -> None:
        kwargs.pop("baudrate", None)  # no line speed on a bare descriptor
        kwargs.pop("timeout", None)
        self._ser = _DescriptorPort(fd)
        self.channel_info = f"python-can serial wire format on descriptor {fd}"
        self._can_protocol = can.CanProtocol.CAN_20
        can.BusABC.__init__(self, f"fd:{fd}", **kwargs)
        self._init_buffers()
        with contextlib.suppress(BlockingIOError):
            while os.read(fd, _SER_READ_SIZE):
                pass

    def shutdown(self) -> None:
        """Close the descriptor."""
        can.BusABC.shutdown(self)
        self._ser.close()


def batched(bus: can.BusABC) -> contextlib.AbstractContextManager[None]:
    """A block whose frames go out in one write on a :class:`BufferedSerialBus` (else as sent)."""
    if isinstance(bus, BufferedSerialBus):
        return bus.hold()
    return contextlib.nullcontext()


def bus_wait_readable(bus: can.BusABC, timeout_s: float | None) -> bool | None:
    """Whether ``bus`` has input within ``timeout_s``; None when it cannot tell (virtual bus)."""
    if isinstance(bus, BufferedSerialBus):
        return bus.wait_readable(timeout_s)
    try:
        fd = bus.fileno()
    except (NotImplementedError, AttributeError, OSError, ValueError, can.CanError):
        return None
    if not isinstance(fd, int) or fd < 0:
        return None
    ready, _, _ = select.select([fd], [], [], timeout_s)
    return bool(ready)


def _spec_arg(text: str) -> CanSpec:
    try:
        return parse_can_spec(text)
    except CanSpecError as err:  # argparse would replace a ValueError's text by a generic one
        raise argparse.ArgumentTypeError(str(err)) from err


def add_can_arguments(parser: argparse.ArgumentParser, default: str | None = "virtual:oat0") -> None:
    """Add ``--can IFACE:CHANNEL`` and ``--can-baud`` (serial line speed) to a command's parser."""
    parser.add_argument(
        "--can",
        type=_spec_arg,
        default=None if default is None else parse_can_spec(default),
        required=default is None,
        metavar="IFACE:CHANNEL",
        help=f"vehicle bus, IFACE one of {', '.join(ACCEPTED_INTERFACES)} "
        + ("(required)" if default is None else f"(default: {default})"),
    )
    parser.add_argument(
        "--can-baud",
        type=int,
        default=115200,
        metavar="N",
        help="serial line speed for the serial interface (default: 115200)",
    )


def bus_from_args(args: argparse.Namespace) -> can.BusABC:
    """Open the bus named by :func:`add_can_arguments`' options."""
    spec: CanSpec = args.can
    return open_bus(spec, baudrate=args.can_baud) if spec.interface == "serial" else open_bus(spec)


# ---------------------------------------------------------------- messages

Vec3 = tuple[float, float, float]


def _vec3(values: Sequence[float], what: str) -> Vec3:
    if len(values) != 3:
        raise CanMessageError(f"{what}: expected 3 values, got {len(values)}")
    x, y, z = (float(v) for v in values)
    return (x, y, z)


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class CanMessage(Protocol):
    """What every vehicle-bus message dataclass provides."""

    DSDL: ClassVar[Any]
    PRIORITY: ClassVar[int]

    def to_dsdl(self) -> Any: ...


@dataclass(frozen=True)
class ActuatorCommand:
    """``uavcan.equipment.actuator.ArrayCommand`` with COMMAND_TYPE_PWM: (actuator id, pulse width us).

    Pulse widths travel as float16 (DSDL): exact to 1 us in 1024..2047 us, to 2 us above.
    """

    pwm_us: tuple[tuple[int, float], ...]

    DSDL: ClassVar[Any] = uavcan.equipment.actuator.ArrayCommand
    PRIORITY: ClassVar[int] = PRIORITY_HIGH

    def __post_init__(self) -> None:
        pairs = tuple((int(i), float(v)) for i, v in self.pwm_us)
        if len(pairs) > _MAX_ARRAY_COMMANDS:
            raise CanMessageError(f"at most {_MAX_ARRAY_COMMANDS} commands, got {len(pairs)}")
        for i, v in pairs:
            if not 0 <= i <= 255:
                raise CanMessageError(f"actuator id {i} out of 0..255")
            if not math.isfinite(v):
                raise CanMessageError(f"actuator {i}: pulse width {v} is not finite")
        object.__setattr__(self, "pwm_us", pairs)

    @classmethod
    def for_thrusters(
        cls, vehicle: VehicleDescription, esc_pwm_us: Sequence[float], servo_pwm_us: Sequence[float]
    ) -> ActuatorCommand:
        """One command for every ESC and servo, on the vehicle description's channels."""
        n = len(vehicle.thrusters)
        if len(esc_pwm_us) != n or len(servo_pwm_us) != n:
            raise CanMessageError(f"expected {n} ESC and {n} servo pulse widths")
        pairs = [(t.esc_channel, float(p)) for t, p in zip(vehicle.thrusters, esc_pwm_us, strict=True)]
        pairs += [(t.servo_channel, float(p)) for t, p in zip(vehicle.thrusters, servo_pwm_us, strict=True)]
        return cls(tuple(pairs))

    def channel(self, actuator_id: int) -> float | None:
        """The pulse width commanded on one channel, or None if absent."""
        for i, v in self.pwm_us:
            if i == actuator_id:
                return v
        return None

    def thruster_pwm(self, vehicle: VehicleDescription) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(ESC, servo) pulse widths in thruster order; raises if a channel is missing."""
        table = dict(self.pwm_us)
        try:
            esc = tuple(table[t.esc_channel] for t in vehicle.thrusters)
            servo = tuple(table[t.servo_channel] for t in vehicle.thrusters)
        except KeyError as err:
            raise CanMessageError(f"actuator command lacks channel {err.args[0]}") from err
        return esc, servo

    def to_dsdl(self) -> Any:
        cmd = uavcan.equipment.actuator.Command
        return self.DSDL(
            commands=[
                cmd(actuator_id=i, command_type=COMMAND_TYPE_PWM, command_value=v) for i, v in self.pwm_us
            ]
        )

    @classmethod
    def from_dsdl(cls, obj: Any) -> ActuatorCommand:
        if any(c.command_type != COMMAND_TYPE_PWM for c in obj.commands):
            raise CanMessageError("only COMMAND_TYPE_PWM actuator commands are supported")
        return cls(tuple((int(c.actuator_id), float(c.command_value)) for c in obj.commands))


@dataclass(frozen=True)
class RawImu:
    """``uavcan.equipment.ahrs.RawIMU``: the latest rates (float16) and integrals (float32).

    ``timestamp_usec`` is the sample's time; in lockstep, the plant step's simulated time.
    """

    timestamp_usec: int
    gyro_rad_s: Vec3
    accel_m_s2: Vec3
    integration_interval_s: float = 0.0
    gyro_integral_rad: Vec3 = (0.0, 0.0, 0.0)
    accel_integral_m_s: Vec3 = (0.0, 0.0, 0.0)

    DSDL: ClassVar[Any] = uavcan.equipment.ahrs.RawIMU
    PRIORITY: ClassVar[int] = PRIORITY_MEDIUM

    def __post_init__(self) -> None:
        if not 0 <= self.timestamp_usec < 1 << 56:  # uavcan.Timestamp: uint56
            raise CanMessageError(f"timestamp_usec {self.timestamp_usec} out of uint56")
        for name in ("gyro_rad_s", "accel_m_s2", "gyro_integral_rad", "accel_integral_m_s"):
            object.__setattr__(self, name, _vec3(getattr(self, name), name))

    def to_dsdl(self) -> Any:
        obj = self.DSDL()
        obj.timestamp.usec = self.timestamp_usec
        obj.integration_interval = self.integration_interval_s
        obj.rate_gyro_latest = list(self.gyro_rad_s)
        obj.accelerometer_latest = list(self.accel_m_s2)
        obj.rate_gyro_integral = list(self.gyro_integral_rad)
        obj.accelerometer_integral = list(self.accel_integral_m_s)
        return obj

    @classmethod
    def from_dsdl(cls, obj: Any) -> RawImu:
        return cls(
            timestamp_usec=int(obj.timestamp.usec),
            gyro_rad_s=_vec3(list(obj.rate_gyro_latest), "rate_gyro_latest"),
            accel_m_s2=_vec3(list(obj.accelerometer_latest), "accelerometer_latest"),
            integration_interval_s=float(obj.integration_interval),
            gyro_integral_rad=_vec3(list(obj.rate_gyro_integral), "rate_gyro_integral"),
            accel_integral_m_s=_vec3(list(obj.accelerometer_integral), "accelerometer_integral"),
        )


@dataclass(frozen=True)
class StaticPressure:
    """``uavcan.equipment.air_data.StaticPressure`` (float32 Pa: depth from it in water)."""

    pressure_pa: float
    variance_pa2: float = 0.0

    DSDL: ClassVar[Any] = uavcan.equipment.air_data.StaticPressure
    PRIORITY: ClassVar[int] = PRIORITY_MEDIUM

    def to_dsdl(self) -> Any:
        return self.DSDL(static_pressure=self.pressure_pa, static_pressure_variance=self.variance_pa2)

    @classmethod
    def from_dsdl(cls, obj: Any) -> StaticPressure:
        return cls(float(obj.static_pressure), float(obj.static_pressure_variance))


@dataclass(frozen=True)
class StaticTemperature:
    """``uavcan.equipment.air_data.StaticTemperature`` (float16 K: about 0.1 K resolution at 290 K)."""

    temperature_k: float
    variance_k2: float = 0.0

    DSDL: ClassVar[Any] = uavcan.equipment.air_data.StaticTemperature
    PRIORITY: ClassVar[int] = PRIORITY_MEDIUM

    def to_dsdl(self) -> Any:
        return self.DSDL(static_temperature=self.temperature_k, static_temperature_variance=self.variance_k2)

    @classmethod
    def from_dsdl(cls, obj: Any) -> StaticTemperature:
        return cls(float(obj.static_temperature), float(obj.static_temperature_variance))


@dataclass(frozen=True)
class MagneticField:
    """``uavcan.equipment.ahrs.MagneticFieldStrength2``: body-frame field in gauss (float16)."""

    field_ga: Vec3
    sensor_id: int = 0

    DSDL: ClassVar[Any] = uavcan.equipment.ahrs.MagneticFieldStrength2
    PRIORITY: ClassVar[int] = PRIORITY_MEDIUM

    def __post_init__(self) -> None:
        object.__setattr__(self, "field_ga", _vec3(self.field_ga, "field_ga"))

    def to_dsdl(self) -> Any:
        return self.DSDL(sensor_id=self.sensor_id, magnetic_field_ga=list(self.field_ga))

    @classmethod
    def from_dsdl(cls, obj: Any) -> MagneticField:
        return cls(_vec3(list(obj.magnetic_field_ga), "magnetic_field_ga"), int(obj.sensor_id))


@dataclass(frozen=True)
class EscStatus:
    """``uavcan.equipment.esc.Status`` of one ESC."""

    esc_index: int
    rpm: int = 0
    voltage_v: float = 0.0
    current_a: float = 0.0
    temperature_k: float = 0.0
    error_count: int = 0
    power_rating_pct: int = 0

    DSDL: ClassVar[Any] = uavcan.equipment.esc.Status
    PRIORITY: ClassVar[int] = PRIORITY_MEDIUM

    def to_dsdl(self) -> Any:
        return self.DSDL(
            error_count=self.error_count,
            voltage=self.voltage_v,
            current=self.current_a,
            temperature=self.temperature_k,
            rpm=self.rpm,
            power_rating_pct=self.power_rating_pct,
            esc_index=self.esc_index,
        )

    @classmethod
    def from_dsdl(cls, obj: Any) -> EscStatus:
        return cls(
            esc_index=int(obj.esc_index),
            rpm=int(obj.rpm),
            voltage_v=float(obj.voltage),
            current_a=float(obj.current),
            temperature_k=float(obj.temperature),
            error_count=int(obj.error_count),
            power_rating_pct=int(obj.power_rating_pct),
        )


@dataclass(frozen=True)
class NodeStatus:
    """``uavcan.protocol.NodeStatus``, every node's 1 Hz heartbeat."""

    uptime_s: int
    health: int = 0
    mode: int = 0
    sub_mode: int = 0
    vendor_status: int = 0

    DSDL: ClassVar[Any] = uavcan.protocol.NodeStatus
    PRIORITY: ClassVar[int] = PRIORITY_LOW

    HEALTH_OK: ClassVar[int] = 0  # uavcan.protocol.NodeStatus constants (DSDL)
    HEALTH_WARNING: ClassVar[int] = 1
    HEALTH_ERROR: ClassVar[int] = 2
    HEALTH_CRITICAL: ClassVar[int] = 3
    MODE_OPERATIONAL: ClassVar[int] = 0
    MODE_INITIALIZATION: ClassVar[int] = 1

    def to_dsdl(self) -> Any:
        return self.DSDL(
            uptime_sec=self.uptime_s,
            health=self.health,
            mode=self.mode,
            sub_mode=self.sub_mode,
            vendor_specific_status_code=self.vendor_status,
        )

    @classmethod
    def from_dsdl(cls, obj: Any) -> NodeStatus:
        return cls(
            int(obj.uptime_sec), int(obj.health), int(obj.mode), int(obj.sub_mode),
            int(obj.vendor_specific_status_code),
        )  # fmt: skip


_MESSAGE_TYPES: tuple[type, ...] = (
    ActuatorCommand,
    RawImu,
    StaticPressure,
    StaticTemperature,
    MagneticField,
    EscStatus,
    NodeStatus,
)


def _dtid(message_type: type) -> int:
    return int(dronecan.get_dronecan_data_type(message_type.DSDL()).default_dtid)  # type: ignore[attr-defined]


_BY_DTID: Mapping[int, Any] = {_dtid(t): t for t in _MESSAGE_TYPES}
_DTID_OF: Mapping[type, int] = {t: d for d, t in _BY_DTID.items()}


def lockstep_transfer_id(step: int) -> int:
    """The transfer id of every transfer belonging to lockstep step ``step``."""
    return step % LOCKSTEP_TRANSFER_ID_MODULO


# ---------------------------------------------------------------- frames


# ---------------------------------------------------------------- fast serialisation
#
# Why hand-written: dronecan's pure-Python DSDL costs 0.5 to 0.8 ms per ArrayCommand or
# RawIMU transfer on this machine (benchmarks/protocol.py), more than the board's whole
# 1 ms budget per 100 Hz tick. The five types that flow at 50-100 Hz have byte-aligned
# layouts (little-endian fields, tail-array optimisation on the last array, DroneCAN /
# UAVCAN v0 serialisation), so struct does them; float16 rounding copies libuavcan's
# (as dronecan does). tests/test_canbus.py checks every frame against dronecan's for
# random values. EscStatus and NodeStatus have bit fields (UAVCAN v0 packs bits MSB first; a
# field longer than 8 bits goes as little-endian bytes, its last partial byte's bits last); at
# 10 Hz (four ESCs) and 1 Hz (four nodes) dronecan's decoding of them still cost the board more
# than every fast type together in the lockstep profile (py-spy, benchmarks/fil.py), so they
# are done here too, checked against dronecan the same way.

_F16_MAX = 65504.0  # saturated float16 range (DSDL)
_F32_MAX = 3.4028234663852886e38  # saturated float32 range (DSDL)
_U32 = struct.Struct("<I")
_F32 = struct.Struct("<f")


def _f16_bits(x: float) -> int:
    """float16 bits of ``x`` as libuavcan / dronecan make them (saturating; NaN -> 0x7FFF with its sign)."""
    if x != x:  # NaN keeps its sign bit
        return 0xFFFF if math.copysign(1.0, x) < 0.0 else 0x7FFF
    if x > _F16_MAX:
        x = _F16_MAX
    elif x < -_F16_MAX:
        x = -_F16_MAX
    u = _U32.unpack(_F32.pack(x))[0]
    sign = u & 0x80000000
    u ^= sign
    u &= 0xFFFFF000
    if u >= 0x38800000:
        # |x| >= 2**-14 (an f16 normal): the float32 product below is exact, a shift of the
        # exponent by 112, so done on the bits (two struct calls fewer; the plant packs ~10 a step).
        u = u - 0x38000000 + 0x1000
        if u > 0x0F800000:
            u = 0x0F800000
        return ((u >> 13) & 0xFFFF) | (sign >> 16)
    f = _F32.unpack(_U32.pack(u))[0] * 1.925929944387236e-34  # magic: float32 with bits 15 << 23 (2**-112)
    u = _U32.unpack(_F32.pack(f))[0] + 0x1000
    if u > 0x0F800000:  # f16 infinity: 31 << 23
        u = 0x0F800000
    return ((u >> 13) & 0xFFFF) | (sign >> 16)


_F16_FROM_BITS = struct.Struct("<e")


def _f16(bits: int) -> float:
    return float(_F16_FROM_BITS.unpack(_U16.pack(bits))[0])


_U16 = struct.Struct("<H")


def _f32_sat(x: float) -> float:
    if x > _F32_MAX:
        return _F32_MAX
    if x < -_F32_MAX:
        return -_F32_MAX
    return x


_CMD = struct.Struct("<BBH")
_IMU = struct.Struct("<f3H3f3H3f")  # after the 7-byte uint56 timestamp
_PRESSURE = struct.Struct("<fH")
_TEMPERATURE = struct.Struct("<HH")
_MAG = struct.Struct("<B3H")
_NODE_STATUS = struct.Struct("<IBH")
_ESC_STATUS = struct.Struct("<I3HH")  # error_count, voltage, current, temperature, rpm's low 16 bits


def _sat_uint(v: int, bits: int) -> int:
    return min(max(int(v), 0), (1 << bits) - 1)


def _sat_int(v: int, bits: int) -> int:
    lim = 1 << (bits - 1)
    return min(max(int(v), -lim), lim - 1)


def _pack_node_status(m: NodeStatus) -> bytes:
    bits = _sat_uint(m.health, 2) << 6 | _sat_uint(m.mode, 3) << 3 | _sat_uint(m.sub_mode, 3)
    return _NODE_STATUS.pack(_sat_uint(m.uptime_s, 32), bits, _sat_uint(m.vendor_status, 16))


def _unpack_node_status(p: bytes) -> NodeStatus:
    uptime, bits, vendor = _NODE_STATUS.unpack(p)
    return NodeStatus(uptime, bits >> 6, (bits >> 3) & 7, bits & 7, vendor)


def _pack_esc_status(m: EscStatus) -> bytes:
    rpm = _sat_int(m.rpm, 18) & 0x3FFFF
    tail = (rpm >> 16) << 14 | _sat_uint(m.power_rating_pct, 7) << 7 | _sat_uint(m.esc_index, 5) << 2
    return _ESC_STATUS.pack(
        _sat_uint(m.error_count, 32), _f16_bits(m.voltage_v), _f16_bits(m.current_a),
        _f16_bits(m.temperature_k), rpm & 0xFFFF,
    ) + tail.to_bytes(2, "big")  # fmt: skip


def _unpack_esc_status(p: bytes) -> EscStatus:
    if len(p) != _ESC_STATUS.size + 2:
        raise ValueError(f"esc.Status payload of {len(p)} bytes")
    errors, volt, amp, temp, rpm_lo = _ESC_STATUS.unpack_from(p)
    tail = int.from_bytes(p[_ESC_STATUS.size :], "big")
    rpm = (tail >> 14) << 16 | rpm_lo
    if rpm & 0x20000:
        rpm -= 0x40000
    return EscStatus(
        esc_index=(tail >> 2) & 0x1F, rpm=rpm, voltage_v=_f16(volt), current_a=_f16(amp),
        temperature_k=_f16(temp), error_count=errors, power_rating_pct=(tail >> 7) & 0x7F,
    )  # fmt: skip


def _pack_actuator(m: ActuatorCommand) -> bytes:
    return b"".join(_CMD.pack(i, COMMAND_TYPE_PWM, _f16_bits(v)) for i, v in m.pwm_us)


def _unpack_actuator(p: bytes) -> ActuatorCommand:
    if len(p) % _CMD.size:
        raise ValueError(f"ArrayCommand payload of {len(p)} bytes")
    pairs = []
    for actuator_id, kind, bits in _CMD.iter_unpack(p):
        if kind != COMMAND_TYPE_PWM:
            raise CanMessageError("only COMMAND_TYPE_PWM actuator commands are supported")
        pairs.append((actuator_id, _f16(bits)))
    return ActuatorCommand(tuple(pairs))


def _pack_imu(m: RawImu) -> bytes:
    g, a = m.gyro_rad_s, m.accel_m_s2
    gi, ai = m.gyro_integral_rad, m.accel_integral_m_s
    return m.timestamp_usec.to_bytes(7, "little") + _IMU.pack(
        _f32_sat(m.integration_interval_s),
        _f16_bits(g[0]), _f16_bits(g[1]), _f16_bits(g[2]),
        _f32_sat(gi[0]), _f32_sat(gi[1]), _f32_sat(gi[2]),
        _f16_bits(a[0]), _f16_bits(a[1]), _f16_bits(a[2]),
        _f32_sat(ai[0]), _f32_sat(ai[1]), _f32_sat(ai[2]),
    )  # fmt: skip


def _unpack_imu(p: bytes) -> RawImu:
    if len(p) < 7 + _IMU.size or (len(p) - 7 - _IMU.size) % 2:  # + float16 covariance[<=36], ignored
        raise ValueError(f"RawIMU payload of {len(p)} bytes")
    dt, g0, g1, g2, gi0, gi1, gi2, a0, a1, a2, ai0, ai1, ai2 = _IMU.unpack_from(p, 7)
    return RawImu(
        timestamp_usec=int.from_bytes(p[:7], "little"),
        gyro_rad_s=(_f16(g0), _f16(g1), _f16(g2)),
        accel_m_s2=(_f16(a0), _f16(a1), _f16(a2)),
        integration_interval_s=dt,
        gyro_integral_rad=(gi0, gi1, gi2),
        accel_integral_m_s=(ai0, ai1, ai2),
    )


def _pack_pressure(m: StaticPressure) -> bytes:
    return _PRESSURE.pack(_f32_sat(m.pressure_pa), _f16_bits(m.variance_pa2))


def _unpack_pressure(p: bytes) -> StaticPressure:
    pressure, var = _PRESSURE.unpack(p)
    return StaticPressure(pressure, _f16(var))


def _pack_temperature(m: StaticTemperature) -> bytes:
    return _TEMPERATURE.pack(_f16_bits(m.temperature_k), _f16_bits(m.variance_k2))


def _unpack_temperature(p: bytes) -> StaticTemperature:
    t, var = _TEMPERATURE.unpack(p)
    return StaticTemperature(_f16(t), _f16(var))


def _pack_mag(m: MagneticField) -> bytes:
    f = m.field_ga
    return _MAG.pack(m.sensor_id, _f16_bits(f[0]), _f16_bits(f[1]), _f16_bits(f[2]))


def _unpack_mag(p: bytes) -> MagneticField:
    if len(p) < _MAG.size or (len(p) - _MAG.size) % 2:  # + float16 covariance[<=9], ignored
        raise ValueError(f"MagneticFieldStrength2 payload of {len(p)} bytes")
    sensor, x, y, z = _MAG.unpack_from(p)
    return MagneticField((_f16(x), _f16(y), _f16(z)), sensor)


@dataclass(frozen=True)
class _Fast:
    dtid: int
    base_crc: int
    pack: Callable[[Any], bytes]
    unpack: Callable[[bytes], Any]


def _fast(message_type: type, pack: Callable[[Any], bytes], unpack: Callable[[bytes], Any]) -> _Fast:
    dt = dronecan.get_dronecan_data_type(message_type.DSDL())  # type: ignore[attr-defined]
    return _Fast(int(dt.default_dtid), int(dt.base_crc), pack, unpack)


_FAST: Mapping[type, _Fast] = {
    ActuatorCommand: _fast(ActuatorCommand, _pack_actuator, _unpack_actuator),
    RawImu: _fast(RawImu, _pack_imu, _unpack_imu),
    StaticPressure: _fast(StaticPressure, _pack_pressure, _unpack_pressure),
    StaticTemperature: _fast(StaticTemperature, _pack_temperature, _unpack_temperature),
    MagneticField: _fast(MagneticField, _pack_mag, _unpack_mag),
    NodeStatus: _fast(NodeStatus, _pack_node_status, _unpack_node_status),
    EscStatus: _fast(EscStatus, _pack_esc_status, _unpack_esc_status),
}
_FAST_BY_DTID: Mapping[int, _Fast] = {f.dtid: f for f in _FAST.values()}


class _TransferDefect(Exception):
    """A reassembled transfer that breaks the framing rules (``kind``: crc or tail)."""

    def __init__(self, kind: str, text: str) -> None:
        super().__init__(text)
        self.kind = kind


def _split(payload: bytes, base_crc: int, transfer_id: int) -> list[bytes]:
    """Frame data of a classic-CAN transfer: 7 payload bytes + a tail byte per frame."""
    tid = transfer_id & 0x1F
    if len(payload) <= 7:
        return [payload + bytes((0xC0 | tid,))]
    crc = binascii.crc_hqx(payload, base_crc)  # CRC-16-CCITT seeded with the type's CRC (DroneCAN)
    data = bytes((crc & 0xFF, crc >> 8)) + payload
    out = []
    toggle = 0
    n = len(data)
    for start in range(0, n, 7):
        tail = (0x80 if start == 0 else 0) | (0x40 if start + 7 >= n else 0) | toggle | tid
        out.append(data[start : start + 7] + bytes((tail,)))
        toggle ^= 0x20
    return out


def _join(datas: Sequence[bytes | bytearray], base_crc: int) -> bytes:
    """Payload of a transfer's frame data, with the checks of dronecan's ``from_frames``."""
    tid = datas[0][-1] & 0x1F
    last = len(datas) - 1
    toggle = 0
    for i, d in enumerate(datas):
        tail = d[-1]
        if (tail & 0x1F) != tid:
            raise _TransferDefect("tail", "transfer id changes within the transfer")
        if bool(tail & 0x80) != (i == 0) or bool(tail & 0x40) != (i == last) or (tail & 0x20) != toggle:
            raise _TransferDefect("tail", f"start/end/toggle bits wrong on frame {i}")
        toggle ^= 0x20
    payload = b"".join(bytes(d[:-1]) for d in datas)
    if last == 0:
        return payload
    if binascii.crc_hqx(payload[2:], base_crc) != payload[0] | payload[1] << 8:
        raise _TransferDefect("crc", "transfer CRC mismatch")
    return payload[2:]


def encode_frame_data(
    message: CanMessage, source_node_id: int, transfer_id: int, priority: int | None = None
) -> tuple[int, list[bytes]]:
    """The 29-bit CAN id and the data of each frame of one transfer (no python-can objects)."""
    prio = message.PRIORITY if priority is None else priority
    fast = _FAST.get(type(message))
    if fast is None:
        transfer = dronecan.transport.Transfer(
            transfer_id=transfer_id % LOCKSTEP_TRANSFER_ID_MODULO,
            source_node_id=source_node_id,
            payload=message.to_dsdl(),
            transfer_priority=prio,
        )
        frames = transfer.to_frames()
        return int(frames[0].message_id), [bytes(f.bytes) for f in frames]
    can_id = (prio & 0x1F) << 24 | fast.dtid << 8 | (source_node_id & 0x7F)  # message frame (DroneCAN)
    return can_id, _split(fast.pack(message), fast.base_crc, transfer_id)


def encode_frames(
    message: CanMessage, source_node_id: int, transfer_id: int, priority: int | None = None
) -> list[can.Message]:
    """The CAN frames of one transfer (python-can messages, 29-bit ids)."""
    can_id, datas = encode_frame_data(message, source_node_id, transfer_id, priority)
    return [can.Message(arbitration_id=can_id, data=d, is_extended_id=True) for d in datas]


def decode_frames(frames: Sequence[can.Message]) -> CanMessage:
    """Decode the complete frames of one transfer (raises on any defect: see :class:`CanNode`)."""
    arb = frames[0].arbitration_id
    fast = _FAST_BY_DTID.get((arb >> 8) & 0xFFFF) if arb & 0x7F and not arb & 0x80 else None
    if fast is not None:
        try:
            payload = _join([f.data for f in frames], fast.base_crc)
        except _TransferDefect as err:
            raise CanMessageError(str(err)) from err
        result: CanMessage = fast.unpack(payload)
        return result
    transfer = dronecan.transport.Transfer()
    transfer.from_frames([dronecan.transport.Frame(f.arbitration_id, f.data) for f in frames])
    cls = _BY_DTID.get(transfer.data_type_id)
    if cls is None:
        raise CanMessageError(f"data type id {transfer.data_type_id} is not part of the vehicle-bus contract")
    result = cls.from_dsdl(transfer.payload)
    return result


# ---------------------------------------------------------------- node


@dataclass(frozen=True)
class Received:
    """A decoded transfer with its transport facts."""

    message: CanMessage
    source_node_id: int
    transfer_id: int
    priority: int
    timestamp_s: float

    def answers(self, sample: Received) -> bool:
        """Whether this transfer answers ``sample`` under the lockstep convention (same transfer id)."""
        return self.transfer_id == sample.transfer_id


#: What a frame read returns when the bus had no frame before the deadline.
_NO_FRAME = object()


@dataclass(frozen=True)
class CanNodeStats:
    """A node's counters; every dropped frame or transfer is counted in one field."""

    frames_in: int = 0
    frames_out: int = 0
    transfers_in: int = 0
    transfers_out: int = 0
    bad_frames: int = 0  # error/remote/standard-id/empty frames, driver read errors
    orphan_frames: int = 0  # continuation frames of a transfer whose start was never seen
    crc_errors: int = 0  # multi-frame transfer CRC mismatch
    bad_transfers: int = 0  # toggle/tail defects, payloads that do not unpack
    unknown_types: int = 0  # data type ids outside the contract (or unknown to dronecan)
    invalid_values: int = 0  # decoded, but outside the message contract (non-finite PWM, ...)
    incomplete: int = 0  # transfers started and never finished within the timeout
    services_ignored: int = 0

    @property
    def dropped(self) -> int:
        """Everything received and not returned."""
        return (
            self.bad_frames + self.orphan_frames + self.crc_errors + self.bad_transfers + self.unknown_types
            + self.invalid_values + self.incomplete + self.services_ignored
        )  # fmt: skip


class CanNode:
    """One DroneCAN node on a python-can bus: send messages, receive reassembled transfers.

    Not thread-safe: one thread sends and receives (or lock around it).
    """

    def __init__(
        self,
        bus: can.BusABC,
        node_id: int,
        *,
        transfer_timeout_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"DroneCAN node id must be in 1..127, got {node_id}")
        self.bus = bus
        self.node_id = node_id
        self._timeout_s = transfer_timeout_s
        self._clock = clock
        # Reassembly by hand, keyed as dronecan's TransferManager keys it (CAN id, transfer id):
        # its Frame objects and manager cost about a third of the board's tick
        # (benchmarks/protocol.py profile); the rules (a start restarts, orphans dropped,
        # stale partial transfers expire) are the same.
        self._active: dict[tuple[int, int], list[bytes]] = {}
        self._active_t: dict[tuple[int, int], float] = {}
        self._next_tid: dict[int, int] = {}
        self._last_decoded: dict[int, tuple[bytes, CanMessage]] = {}  # CAN id -> last payload, message
        self._fd = self._bus_fileno(bus)  # asked once: the virtual bus raises for it every time
        self._c = dict.fromkeys(CanNodeStats.__dataclass_fields__, 0)

    @property
    def stats(self) -> CanNodeStats:
        """A frozen snapshot of the counters."""
        return CanNodeStats(**self._c)

    def send(
        self, message: CanMessage, *, transfer_id: int | None = None, priority: int | None = None
    ) -> int:
        """Send one message; return its transfer id (the next one of its data type unless given)."""
        dtid = _DTID_OF[type(message)]
        tid = (
            self._next_tid.get(dtid, 0) if transfer_id is None else transfer_id % LOCKSTEP_TRANSFER_ID_MODULO
        )
        self._next_tid[dtid] = (tid + 1) % LOCKSTEP_TRANSFER_ID_MODULO
        can_id, datas = encode_frame_data(message, self.node_id, tid, priority)
        self.send_frame_data(can_id, datas)
        self._c["transfers_out"] += 1
        return tid

    def tx_state(self) -> tuple[dict[int, int], int, int]:
        """What sending changes here (next transfer ids, transfers and frames out), for :meth:`restore_tx`."""
        c = self._c
        return dict(self._next_tid), c["transfers_out"], c["frames_out"]

    def restore_tx(self, state: tuple[dict[int, int], int, int]) -> None:
        """Undo the sends since :meth:`tx_state` (their frames were captured, never written)."""
        next_tid, transfers_out, frames_out = state
        self._next_tid = dict(next_tid)
        self._c["transfers_out"] = transfers_out
        self._c["frames_out"] = frames_out

    def send_frame_data(self, can_id: int, datas: Sequence[bytes]) -> None:
        """Send the frames of one transfer given as its CAN id and frame data (one write on serial)."""
        bus = self.bus
        if isinstance(bus, BufferedSerialBus):
            bus.send_raw(can_id, datas)
        else:
            for d in datas:
                bus.send(can.Message(arbitration_id=can_id, data=d, is_extended_id=True))
        self._c["frames_out"] += len(datas)

    def send_frames(self, frames: Sequence[can.Message]) -> None:
        """Send the frames of one transfer already encoded, in one write where the bus batches."""
        bus = self.bus
        if isinstance(bus, BufferedSerialBus):
            bus.send_batch(frames)
        else:
            for f in frames:
                bus.send(f)
        self._c["frames_out"] += len(frames)

    def fileno(self) -> int | None:
        """The bus's file descriptor for ``select`` (serial, socketcan), None for the virtual bus."""
        return self._fd

    @staticmethod
    def _bus_fileno(bus: can.BusABC) -> int | None:
        try:
            fd = bus.fileno()
        except (NotImplementedError, AttributeError, OSError, ValueError, can.CanError):
            return None
        return fd if isinstance(fd, int) and fd >= 0 else None

    def buffered(self) -> bool:
        """Whether frames already read from the device wait in the bus's buffer (select cannot see them)."""
        bus = self.bus
        return isinstance(bus, BufferedSerialBus) and bus.buffered_frame()

    def wait_readable(self, timeout_s: float | None) -> bool | None:
        """Whether input arrives within ``timeout_s``; None when the bus cannot tell (virtual)."""
        bus = self.bus
        if isinstance(bus, BufferedSerialBus):
            return bus.wait_readable(timeout_s)
        if self._fd is None:
            return None
        ready, _, _ = select.select([self._fd], [], [], timeout_s)
        return bool(ready)

    def recv(self, timeout_s: float | None = None) -> CanMessage | None:
        """The next decoded message within ``timeout_s`` (None: wait forever), or None."""
        got = self.recv_transfer(timeout_s)
        return None if got is None else got.message

    def recv_transfer(self, timeout_s: float | None = None) -> Received | None:
        """Like :meth:`recv`, with the source node, transfer id and priority."""
        deadline = None if timeout_s is None else self._clock() + timeout_s
        self._expire()
        # On the buffered serial bus frames are taken without ``can.Message`` objects.
        read_one = self._read_raw if isinstance(self.bus, BufferedSerialBus) else self._read_message
        while True:
            left = None if deadline is None else max(0.0, deadline - self._clock())
            try:
                got = read_one(left)
            except (can.CanError, ValueError, struct.error) as err:  # serial-line garbage
                logger.debug("bus read error: %s", err)
                self._c["bad_frames"] += 1
                if deadline is not None and self._clock() >= deadline:
                    return None
                continue
            if got is _NO_FRAME:
                self._expire()
                return None
            if isinstance(got, Received):
                return got
            # an unfinished transfer: read on until the deadline (a zero timeout drains the queue)

    def _read_message(self, timeout_s: float | None) -> Received | object | None:
        """One frame through python-can: a finished transfer, None (unfinished / bad), or _NO_FRAME."""
        frame = self.bus.recv(timeout_s)
        return _NO_FRAME if frame is None else self._feed(frame)

    def _read_raw(self, timeout_s: float | None) -> Received | object | None:
        """:meth:`_read_message` on a :class:`BufferedSerialBus`, from its raw frame tuple."""
        raw = cast(BufferedSerialBus, self.bus).recv_raw(timeout_s)
        if raw is None:
            return _NO_FRAME
        word, _, data, stamp_ms = raw
        if word & (_CAN_ERR_FLAG | _CAN_RTR_FLAG) or not word & _CAN_EFF_FLAG or not data:
            self._c["bad_frames"] += 1
            return None
        return self._feed_data(word & _CAN_ID_MASK_EXT, data, stamp_ms / 1000)

    def _expire(self) -> None:
        # Partial transfers silent for longer than the transfer timeout are dropped (counted).
        stamps = self._active_t
        if not stamps:
            return
        now = time.monotonic()
        for key, t in list(stamps.items()):
            if now - t > self._timeout_s:
                del stamps[key]
                self._active.pop(key, None)
                self._c["incomplete"] += 1

    def _feed(self, msg: can.Message) -> Received | None:
        if msg.is_error_frame or msg.is_remote_frame or not msg.is_extended_id or not msg.data:
            self._c["bad_frames"] += 1
            return None
        return self._feed_data(msg.arbitration_id, bytes(msg.data), float(msg.timestamp))

    def _feed_data(self, arb: int, data: bytes, timestamp_s: float) -> Received | None:
        """Take one extended data frame; the transfer once its last frame is in."""
        c = self._c
        c["frames_in"] += 1
        tail = data[-1]
        key = (arb, tail & 0x1F)  # dronecan's transfer key
        active = self._active
        if tail & 0x80:  # start of transfer
            if key in active:  # a new start abandons the unfinished transfer
                c["incomplete"] += 1
                del active[key]
                del self._active_t[key]
            if tail & 0x40:  # single-frame transfer
                frames = [data]
            else:
                active[key] = [data]
                self._active_t[key] = time.monotonic()
                return None
        else:
            parts = active.get(key)
            if parts is None:
                c["orphan_frames"] += 1
                return None
            parts.append(data)
            if not tail & 0x40:
                self._active_t[key] = time.monotonic()
                return None
            frames = parts
            del active[key]
            del self._active_t[key]
        if arb & 0x80:  # service frame (DroneCAN CAN id bit 7): not used on our bus
            c["services_ignored"] += 1
            return None
        fast = _FAST_BY_DTID.get((arb >> 8) & 0xFFFF) if arb & 0x7F else None  # not anonymous
        if fast is not None:
            return self._feed_fast(fast, frames, arb, timestamp_s)
        transfer = dronecan.transport.Transfer()
        try:
            transfer.from_frames([dronecan.transport.Frame(arb, d, ts_real=timestamp_s) for d in frames])
        except dronecan.transport.TransferError as err:
            text = str(err)
            if text.startswith("CRC mismatch"):
                c["crc_errors"] += 1
            elif text.startswith("Unrecognised"):
                c["unknown_types"] += 1
            else:
                c["bad_transfers"] += 1
            return None
        except (
            ValueError,
            IndexError,
            KeyError,
            struct.error,
            OverflowError,
        ):  # payload bits that do not unpack
            c["bad_transfers"] += 1
            return None
        cls = _BY_DTID.get(transfer.data_type_id)
        if cls is None:
            c["unknown_types"] += 1
            return None
        try:
            message = cls.from_dsdl(transfer.payload)
        except (CanMessageError, ValueError):
            c["invalid_values"] += 1
            return None
        c["transfers_in"] += 1
        return Received(
            message=message,
            source_node_id=int(transfer.source_node_id),
            transfer_id=int(transfer.transfer_id),
            priority=int(transfer.transfer_priority),
            timestamp_s=timestamp_s,
        )

    def _feed_fast(self, fast: _Fast, frames: list[bytes], arb: int, timestamp_s: float) -> Received | None:
        c = self._c
        try:
            payload = _join(frames, fast.base_crc)
        except _TransferDefect as err:
            c["crc_errors" if err.kind == "crc" else "bad_transfers"] += 1
            return None
        last = self._last_decoded.get(arb)
        if last is not None and last[0] == payload:
            # The same payload from the same sender as last time (a held actuator command, every
            # lockstep step between two control ticks): the same frozen message, not decoded again.
            message = last[1]
        else:
            try:
                message = fast.unpack(payload)
            except CanMessageError:
                c["invalid_values"] += 1
                return None
            except (ValueError, struct.error):
                c["bad_transfers"] += 1
                return None
            self._last_decoded[arb] = (payload, message)
        c["transfers_in"] += 1
        return Received(
            message=message,
            source_node_id=arb & 0x7F,
            transfer_id=frames[0][-1] & 0x1F,
            priority=(arb >> 24) & 0x1F,
            timestamp_s=timestamp_s,
        )
