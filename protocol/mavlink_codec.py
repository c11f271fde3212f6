"""A thin codec over the generated ``MAVLink`` class: bytes in, messages out, with counters.

The generated class (``protocol.generated.oat``, mavgen output of ``protocol/dialect/oat.xml``)
does the packing, CRC, parsing and signing. :class:`MavCodec` adds what a link needs
and pymavlink leaves to ``mavutil``: robust parsing that never raises on garbage,
per-source sequence-gap (lost packet) counting, a classification of every dropped
frame, the signing accept policy of :mod:`protocol.signing`, and a lock around
sending (``MAVLink.send`` is not thread-safe, DESIGN section 12). It never touches
a port: feed it bytes from any :class:`protocol.links.Link`.

``mavutil`` is not imported here; the generated module is always MAVLink 2 (mavgen
``--wire-protocol=2.0``), so the ``MAVLINK20`` environment variable does not matter to it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from protocol.generated import oat as mavlink
from protocol.links import Link, LinkStats
from protocol.signing import (
    SIGNING_EPOCH_UNIX_S,
    TIMESTAMP_UNITS_PER_S,
    ReplayState,
    SignatureChecker,
    SigningConfig,
    Verdict,
    signing_timestamp,
)

__all__ = [
    "STATUSTEXT_LEN",
    "CodecStats",
    "EndpointStats",
    "MavCodec",
    "MavEndpoint",
    "Message",
    "VectorSetpoint",
    "mavlink",
]

Message = mavlink.MAVLink_message

#: STATUSTEXT.text is char[50] (common.xml); a longer text goes in chunks (id, chunk_seq)
STATUSTEXT_LEN = 50

_BAD_DATA = mavlink.MAVLINK_MSG_ID_BAD_DATA
_UNKNOWN = mavlink.MAVLINK_MSG_ID_UNKNOWN


@dataclass(frozen=True)
class CodecStats:
    """A snapshot of a codec's counters (everything dropped is counted in exactly one field)."""

    packets_out: int = 0
    bytes_out: int = 0
    packets_in: int = 0
    bytes_in: int = 0
    lost: int = 0
    crc_errors: int = 0
    garbage_bytes: int = 0
    bad_frames: int = 0
    unknown_ids: int = 0
    unsigned_rejected: int = 0
    bad_signature: int = 0
    replayed: int = 0
    accepted_unsigned: int = 0
    lost_by_source: dict[tuple[int, int], int] = field(default_factory=dict)

    @property
    def signature_failures(self) -> int:
        """Frames refused by the signing policy (unsigned, wrong key, replayed)."""
        return self.unsigned_rejected + self.bad_signature + self.replayed

    @property
    def dropped(self) -> int:
        """Frames (not garbage bytes) received and not returned."""
        return self.crc_errors + self.bad_frames + self.unknown_ids + self.signature_failures


class _Sink:
    """The byte sink the generated class writes to (it needs only ``write()``)."""

    __slots__ = ("chunks",)

    def __init__(self) -> None:
        self.chunks: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.chunks.append(data)


class _CodecMAVLink(mavlink.MAVLink):
    """The generated class with the signature check replaced by :class:`SignatureChecker`.

    Why: pymavlink records a stream's timestamp before verifying the HMAC (a forged
    future timestamp would block the real sender) and keeps replay state in memory only.
    """

    def __init__(self, file: _Sink, srcsystem: int, srccomponent: int) -> None:
        super().__init__(file, srcsystem, srccomponent)
        self.checker: SignatureChecker | None = None
        self.pending_verdict: Verdict | None = None

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        if self.checker is None:  # a key set on .mav by hand, without a SigningConfig
            return False
        verdict, timestamp = self.checker.check(msgbuf, srcSystem, srcComponent, self.signing.timestamp)
        if verdict is Verdict.ACCEPT:
            # as pymavlink: our next outgoing timestamp is at least the newest one accepted
            if timestamp > self.signing.timestamp:
                self.signing.timestamp = timestamp
            return True
        self.pending_verdict = verdict
        return False


class MavCodec:
    """MAVLink 2 encode/decode for one endpoint (``srcsystem``, ``srccomponent``), optionally signed.

    ``encode`` is thread-safe; ``decode`` is meant for one receiving thread.
    """

    def __init__(
        self,
        srcsystem: int,
        srccomponent: int,
        signing: SigningConfig | None = None,
        *,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if not (0 <= srcsystem <= 255 and 0 <= srccomponent <= 255):
            raise ValueError(f"srcsystem and srccomponent must be in 0..255, got {srcsystem}, {srccomponent}")
        self._sink = _Sink()
        self.mav = _CodecMAVLink(self._sink, srcsystem, srccomponent)
        self.mav.robust_parsing = True
        self.signing = signing
        self._clock = clock
        self._lock = threading.Lock()
        self._last_seq: dict[int, int] = {}
        self._lost: dict[int, int] = {}
        self._packets_out = self._bytes_out = self._packets_in = self._bytes_in = 0
        self._crc = self._garbage = self._bad = self._unknown = 0
        self._unsigned = self._badsig = self._replay = self._accepted_unsigned = 0
        self._state: ReplayState | None = None
        self._reserved_ts = 0
        if signing is not None:
            self._state = ReplayState.open(signing.state_path, signing.persist_interval_s)
            checker = SignatureChecker(signing, self._state, self._now_ts)
            self.mav.checker = checker
            s = self.mav.signing
            s.secret_key = signing.key
            s.link_id = signing.link_id
            s.sign_outgoing = signing.sign_outgoing
            s.timestamp = checker.start_timestamp()
            s.allow_unsigned_callback = self._allow_unsigned

    # ------------------------------------------------------------ sending

    def _now_ts(self) -> int:
        return signing_timestamp(self._clock())

    def encode(self, msg: Message) -> bytes:
        """Pack ``msg`` with our ids and next sequence number (signed if configured)."""
        with self._lock:
            mav = self.mav
            if self._state is not None:
                # the outgoing timestamp follows the clock (signing spec), never going back
                now = int((self._clock() - SIGNING_EPOCH_UNIX_S) * TIMESTAMP_UNITS_PER_S)
                if mav.signing.timestamp < now:
                    mav.signing.timestamp = now
                if mav.signing.timestamp >= self._reserved_ts:
                    self._reserved_ts = self._state.reserve_outgoing(mav.signing.timestamp)
            # msg.pack + seq increment is what MAVLink.send does before writing to its file
            buf: bytes = msg.pack(mav)
            mav.seq = (mav.seq + 1) & 0xFF
            self._packets_out += 1
            self._bytes_out += len(buf)
            return buf

    def drain(self) -> bytes:
        """Bytes written by the generated ``*_send`` helpers (``codec.mav.heartbeat_send(...)``)."""
        with self._lock:
            chunks = self._sink.chunks
            buf = b"".join(chunks)
            self._packets_out += len(chunks)
            self._bytes_out += len(buf)
            chunks.clear()
            if self._state is not None and self.mav.signing.timestamp >= self._reserved_ts:
                self._reserved_ts = self._state.reserve_outgoing(self.mav.signing.timestamp)
            return buf

    # ------------------------------------------------------------ receiving

    def _allow_unsigned(self, mav: mavlink.MAVLink, msg_id: int) -> bool:
        verdict = self.mav.pending_verdict
        self.mav.pending_verdict = None
        if self.signing is not None and msg_id in self.signing.allow_unsigned:
            self._accepted_unsigned += 1
            return True
        if verdict is Verdict.BAD_SIGNATURE:
            self._badsig += 1
        elif verdict is Verdict.REPLAY:
            self._replay += 1
        else:
            self._unsigned += 1
        return False

    def decode(self, data: bytes | bytearray) -> list[Message]:
        """Parse a chunk of received bytes; return the accepted messages (never raises on bad bytes)."""
        self._bytes_in += len(data)
        mav = self.mav
        out: list[Message] = []
        last = self._last_seq
        try:
            # parse_buffer's loop, written out so that a damaged frame can be rescanned
            m = mav.parse_char(data)
            while m is not None:
                h = m._header
                if h.msgId < 0:
                    if self._drop(m):
                        self._rescan(m)
                else:
                    key = h.srcSystem << 8 | h.srcComponent
                    prev = last.get(key)
                    if prev is not None:
                        gap = (h.seq - prev - 1) & 0xFF
                        if gap and gap != 0xFF:  # 0xFF: a duplicate of the previous frame, not 255 lost
                            self._lost[key] = self._lost.get(key, 0) + gap
                    last[key] = h.seq
                    out.append(m)
                m = mav.parse_char(b"")
        except mavlink.MAVError:  # robust_parsing turns these into BAD_DATA; kept as a backstop
            self._bad += 1
        self._packets_in += len(out)
        return out

    def _rescan(self, m: Message) -> None:
        """Put a refused frame's bytes after its start marker back in front of the parser.

        Why: pymavlink consumes the whole length a damaged header announced, so a good
        frame behind a corrupted length byte would be swallowed with it. Rescanning from
        the byte after the marker finds it again; each rescan drops at least one byte.
        """
        mav = self.mav
        mav.buf = bytearray(m.get_msgbuf()[1:]) + mav.buf[mav.buf_index :]
        mav.buf_index = 0

    def _drop(self, m: Message) -> bool:
        """Count a dropped frame; True when its bytes should be rescanned."""
        if m._header.msgId == _UNKNOWN:
            self._unknown += 1
            return False
        reason = str(getattr(m, "reason", ""))
        if reason == "Bad prefix":
            self._garbage += len(m.get_msgbuf())
            return False
        if reason.startswith("invalid MAVLink CRC"):
            self._crc += 1
            return True
        if reason == "Invalid signature":
            return False  # counted by _allow_unsigned; the frame itself was intact
        self._bad += 1
        return True

    # ------------------------------------------------------------ state

    @property
    def stats(self) -> CodecStats:
        """A frozen snapshot of the counters."""
        lost = {(k >> 8, k & 0xFF): v for k, v in self._lost.items()}
        return CodecStats(
            packets_out=self._packets_out,
            bytes_out=self._bytes_out,
            packets_in=self._packets_in,
            bytes_in=self._bytes_in,
            lost=sum(lost.values()),
            crc_errors=self._crc,
            garbage_bytes=self._garbage,
            bad_frames=self._bad,
            unknown_ids=self._unknown,
            unsigned_rejected=self._unsigned,
            bad_signature=self._badsig,
            replayed=self._replay,
            accepted_unsigned=self._accepted_unsigned,
            lost_by_source=lost,
        )

    def persist(self) -> None:
        """Write the signing replay state now (call before exit; a no-op without signing)."""
        if self._state is not None:
            self._state.persist()

    def close(self) -> None:
        """Flush persistent state; the codec stays usable."""
        self.persist()


@dataclass(frozen=True)
class EndpointStats:
    """Per-link statistics: the link's bytes and chunks, the codec's packets, gaps, CRC and signatures."""

    link: LinkStats
    codec: CodecStats


class MavEndpoint:
    """A codec bound to a link: messages in and out, one lock over encode + send.

    The lock keeps sequence numbers in wire order when several threads send (encode
    and send apart would let two threads swap frames, which the peer counts as loss).
    """

    def __init__(self, link: Link, codec: MavCodec) -> None:
        self.link = link
        self.codec = codec
        self._lock = threading.Lock()

    def send(self, msg: Message) -> bytes:
        """Encode and send ``msg``; return the frame sent (for a .tlog)."""
        with self._lock:
            frame = self.codec.encode(msg)
            self.link.send(frame)
        return frame

    def recv(self, timeout_s: float | None = None) -> list[Message]:
        """Wait up to ``timeout_s`` for a chunk and return the messages it completed."""
        return self.codec.decode(self.link.recv(timeout_s))

    @property
    def stats(self) -> EndpointStats:
        """Link and codec counters together."""
        return EndpointStats(self.link.stats, self.codec.stats)

    def close(self) -> None:
        """Flush signing state and close the link."""
        self.codec.close()
        self.link.close()

    def __enter__(self) -> MavEndpoint:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class VectorSetpoint:
    """The per-thruster vector setpoint (OAT_VECTOR_SETPOINT) as a value."""

    time_usec: int
    seq: int
    force_n: tuple[float, float, float, float]
    angle_rad: tuple[float, float, float, float]
    target_system: int = 1
    target_component: int = 0
    flags: int = 0

    def __post_init__(self) -> None:
        if len(self.force_n) != 4 or len(self.angle_rad) != 4:
            raise ValueError("force_n and angle_rad need 4 values each (one per thruster)")
        object.__setattr__(self, "force_n", tuple(float(f) for f in self.force_n))
        object.__setattr__(self, "angle_rad", tuple(float(a) for a in self.angle_rad))

    def to_message(self) -> mavlink.MAVLink_oat_vector_setpoint_message:
        """The generated message object, ready for :meth:`MavCodec.encode`."""
        return mavlink.MAVLink_oat_vector_setpoint_message(
            self.target_system,
            self.target_component,
            self.time_usec,
            self.seq,
            list(self.force_n),
            list(self.angle_rad),
            self.flags,
        )

    @classmethod
    def from_message(cls, msg: Message) -> VectorSetpoint:
        """Convert a decoded OAT_VECTOR_SETPOINT."""
        if not isinstance(msg, mavlink.MAVLink_oat_vector_setpoint_message):
            raise ValueError(f"expected OAT_VECTOR_SETPOINT, got {msg.get_type()}")
        return cls(
            time_usec=int(msg.time_usec),
            seq=int(msg.seq),
            force_n=_four(msg.force_n),
            angle_rad=_four(msg.angle_rad),
            target_system=int(msg.target_system),
            target_component=int(msg.target_component),
            flags=int(msg.flags),
        )


def _four(values: Sequence[float]) -> tuple[float, float, float, float]:
    a, b, c, d = (float(v) for v in values)
    return (a, b, c, d)
