"""Link budget of MAVLink 2 streams on a serial radio: a pure function of names and rates.

Frame sizes come from the generated dialect (payload = the full packed size, an upper
bound: MAVLink 2 truncates trailing zero bytes). Framing numbers from the MAVLink 2
serialisation spec (mavlink.io/en/guide/serialization.html): 10-byte header, 2-byte
CRC, 13-byte signature when signed. A UART byte is 10 bits (8N1: start, 8 data, stop).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from protocol.generated import oat as mavlink

__all__ = ["BITS_PER_BYTE", "LinkBudget", "frame_bytes", "link_budget"]

HEADER_BYTES = 10  # MAVLink 2 header (STX, len, incompat, compat, seq, sysid, compid, msgid x3)
CRC_BYTES = 2
SIGNATURE_BYTES = 13  # link id 1 + timestamp 6 + signature 6 (MAVLink 2 signing spec)
BITS_PER_BYTE = 10  # 8N1 UART framing

_BY_NAME = {cls.msgname: cls for cls in mavlink.mavlink_map.values()}


def frame_bytes(message: str, *, signed: bool = True) -> int:
    """Largest MAVLink 2 frame of ``message`` (a name such as ``"HEARTBEAT"``) in bytes."""
    cls = _BY_NAME.get(message)
    if cls is None:
        raise ValueError(f"unknown MAVLink message {message!r} (not in the oat dialect or common.xml)")
    return HEADER_BYTES + cls.unpacker.size + CRC_BYTES + (SIGNATURE_BYTES if signed else 0)


@dataclass(frozen=True)
class LinkBudget:
    """Bytes per second of a set of streams and their share of a serial line."""

    bytes_per_s: float
    capacity_bytes_per_s: float
    per_stream_bytes_per_s: dict[str, float] = field(default_factory=dict)

    @property
    def fraction(self) -> float:
        """Share of the line's capacity used (0.7 = 70 %)."""
        return self.bytes_per_s / self.capacity_bytes_per_s


def link_budget(streams: Mapping[str, float], baud: int = 57600, *, signed: bool = True) -> LinkBudget:
    """Budget of ``streams`` (message name -> rate in Hz, both directions summed) on ``baud``."""
    if baud <= 0:
        raise ValueError(f"baud must be > 0, got {baud}")
    per: dict[str, float] = {}
    for name, rate_hz in streams.items():
        if rate_hz < 0:
            raise ValueError(f"{name}: rate must be >= 0 Hz, got {rate_hz}")
        per[name] = frame_bytes(name, signed=signed) * float(rate_hz)
    return LinkBudget(sum(per.values()), baud / BITS_PER_BYTE, per)
