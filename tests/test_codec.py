"""MavCodec: round trips, sequence gaps, and garbage that never raises."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.mavlink_codec import MavCodec, VectorSetpoint, mavlink

finite32 = st.floats(allow_nan=False, allow_infinity=False, width=32)


def _heartbeat() -> mavlink.MAVLink_heartbeat_message:
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
    )


def _setpoint(seq: int = 7) -> VectorSetpoint:
    return VectorSetpoint(
        time_usec=1_234_567_890_123,
        seq=seq,
        force_n=(1.5, -2.25, 4.0, -5.0),
        angle_rad=(0.5, -0.25, 1.5, -1.5),
        target_system=1,
        target_component=1,
        flags=mavlink.OAT_SETPOINT_FLAGS_LOCKSTEP,
    )


def test_setpoint_round_trip() -> None:
    gcs, board = MavCodec(255, 190), MavCodec(1, 1)
    frame = gcs.encode(_setpoint().to_message())
    assert frame[0] == 0xFD  # MAVLink 2 marker
    (msg,) = board.decode(frame)
    assert msg.get_type() == "OAT_VECTOR_SETPOINT"
    assert msg.get_srcSystem() == 255 and msg.get_srcComponent() == 190
    assert VectorSetpoint.from_message(msg) == _setpoint()
    assert gcs.stats.packets_out == 1 and gcs.stats.bytes_out == len(frame)
    assert board.stats.packets_in == 1 and board.stats.dropped == 0


@settings(max_examples=200, deadline=None)
@given(
    force=st.tuples(finite32, finite32, finite32, finite32),
    angle=st.tuples(finite32, finite32, finite32, finite32),
    t_us=st.integers(0, 2**64 - 1),
    seq=st.integers(0, 2**32 - 1),
)
def test_setpoint_round_trip_any_value(
    force: tuple[float, float, float, float],
    angle: tuple[float, float, float, float],
    t_us: int,
    seq: int,
) -> None:
    sp = VectorSetpoint(t_us, seq, force, angle)
    (msg,) = MavCodec(1, 1).decode(MavCodec(2, 1).encode(sp.to_message()))
    back = VectorSetpoint.from_message(msg)
    assert back.time_usec == t_us and back.seq == seq
    np.testing.assert_array_equal(np.float32(back.force_n), np.float32(force))
    np.testing.assert_array_equal(np.float32(back.angle_rad), np.float32(angle))


def test_setpoint_needs_four_thrusters() -> None:
    with pytest.raises(ValueError, match="4 values"):
        VectorSetpoint(0, 0, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 0.0))  # type: ignore[arg-type]


def test_sequence_numbers_wrap_and_gaps_are_counted_per_source() -> None:
    a, b, rx = MavCodec(1, 1), MavCodec(2, 1), MavCodec(255, 190)
    frames_a = [a.encode(_heartbeat()) for _ in range(300)]
    frames_b = [b.encode(_heartbeat()) for _ in range(10)]
    assert [f[4] for f in frames_a[254:258]] == [254, 255, 0, 1]  # seq byte wraps at 256
    dropped_a = {3, 4, 5, 255, 256}  # across the wrap
    kept = [f for i, f in enumerate(frames_a) if i not in dropped_a] + frames_b[:2] + frames_b[5:]
    got = rx.decode(b"".join(kept))
    assert len(got) == len(kept)
    s = rx.stats
    assert s.lost_by_source == {(1, 1): 5, (2, 1): 3}
    assert s.lost == 8


def test_duplicate_frame_is_not_255_lost() -> None:
    tx, rx = MavCodec(1, 1), MavCodec(2, 1)
    f = tx.encode(_heartbeat())
    assert len(rx.decode(f + f)) == 2
    assert rx.stats.lost == 0


def test_messages_split_across_chunks_are_reassembled() -> None:
    tx, rx = MavCodec(1, 1), MavCodec(2, 1)
    data = b"".join(tx.encode(_setpoint(i).to_message()) for i in range(20))
    got = []
    for i in range(0, len(data), 7):
        got += rx.decode(data[i : i + 7])
    assert [m.seq for m in got] == list(range(20))


def test_garbage_crc_and_unknown_ids_are_counted_not_raised() -> None:
    tx, rx = MavCodec(1, 1), MavCodec(2, 1)
    good = tx.encode(_heartbeat())
    bad_crc = bytearray(tx.encode(_heartbeat()))
    bad_crc[-1] ^= 0xFF
    unknown = bytearray(tx.encode(_heartbeat()))
    unknown[7:10] = (60_999).to_bytes(3, "little")  # an id in no dialect we know
    junk = bytes(range(1, 200))  # no 0xFD/0xFE marker: pure garbage
    stream = junk + bytes(bad_crc) + good + bytes(unknown) + good
    got = rx.decode(stream)
    assert len(got) == 2
    s = rx.stats
    # the refused frame's bytes after its marker are rescanned and, holding no frame, are garbage too
    assert s.garbage_bytes == len(junk) + len(bad_crc) - 1
    assert s.crc_errors == 1
    assert s.unknown_ids == 1
    assert s.packets_in == 2 and s.bytes_in == len(stream)


def test_a_good_frame_behind_a_corrupted_length_byte_is_recovered() -> None:
    tx, rx = MavCodec(1, 1), MavCodec(2, 1)
    damaged = bytearray(tx.encode(_setpoint(1).to_message()))
    damaged[1] = 200  # announces 200 payload bytes: the parser swallows what follows
    good = [tx.encode(_setpoint(i).to_message()) for i in range(2, 6)]
    got = rx.decode(bytes(damaged) + b"".join(good) + bytes(300))
    assert [m.seq for m in got] == [2, 3, 4, 5]
    assert rx.stats.crc_errors == 1


def test_every_single_bit_flip_of_a_setpoint_is_refused() -> None:
    frame = MavCodec(255, 190).encode(_setpoint().to_message())
    for bit in range(8 * len(frame)):
        flipped = bytearray(frame)
        flipped[bit // 8] ^= 1 << (bit % 8)
        rx = MavCodec(1, 1)
        assert rx.decode(bytes(flipped)) == [], f"bit {bit} flipped was accepted"


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=8))
def test_random_bytes_never_raise(chunks: list[bytes]) -> None:
    rx = MavCodec(1, 1)
    for c in chunks:
        for m in rx.decode(c):
            assert m._header.msgId >= 0
    # after any garbage, a run of good frames is decoded again
    tx = MavCodec(3, 1)
    good = b"".join(tx.encode(_heartbeat()) for _ in range(3))
    got = rx.decode(bytes(300) + good + good)  # zeros flush a partial frame the garbage left pending
    assert sum(m.get_srcSystem() == 3 for m in got) >= 3


@settings(max_examples=300, deadline=None)
@given(cut=st.integers(0, 56), flip=st.integers(0, 56 * 8 - 1), junk=st.binary(max_size=20))
def test_mutated_frames_never_raise(cut: int, flip: int, junk: bytes) -> None:
    tx = MavCodec(255, 190)
    frame = bytearray(tx.encode(_setpoint().to_message()))
    frame[flip // 8 % len(frame)] ^= 1 << (flip % 8)
    rx = MavCodec(1, 1)
    out = rx.decode(junk + bytes(frame[:cut]) + junk + bytes(frame) + bytes(300))
    # a corrupted setpoint is never accepted with changed values
    for m in out:
        if m.get_type() == "OAT_VECTOR_SETPOINT":
            assert VectorSetpoint.from_message(m) == _setpoint()
    assert rx.stats.packets_in == len(out)


def test_encode_is_thread_safe() -> None:
    tx, rx = MavCodec(1, 1), MavCodec(2, 1)
    out: list[bytes] = []
    lock = threading.Lock()

    def worker() -> None:
        for _ in range(200):
            f = tx.encode(_heartbeat())
            with lock:
                out.append(f)

    threads = [threading.Thread(target=worker) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    seqs = sorted(f[4] for f in out)
    assert seqs == sorted(i % 256 for i in range(800))  # each sequence number used exactly once
    assert len(rx.decode(b"".join(out))) == 800


def test_send_helpers_write_to_the_internal_sink() -> None:
    tx, rx = MavCodec(1, 1), MavCodec(2, 1)
    tx.mav.heartbeat_send(mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, 0)
    data = tx.drain()
    (msg,) = rx.decode(data)
    assert msg.type == mavlink.MAV_TYPE_SUBMARINE
    assert tx.drain() == b""
    assert tx.stats.packets_out == 1


# ---------------------------------------------------------------- link budget


def test_budget_frame_sizes_match_encoded_frames() -> None:
    from protocol.budget import frame_bytes
    from protocol.signing import SigningConfig

    full = VectorSetpoint(2**63, 2**31, (1.0, 2.0, 3.0, 4.0), (1.0, 2.0, 3.0, 4.0), 9, 9, 3).to_message()
    hb = mavlink.MAVLink_heartbeat_message(12, 3, 1, 1, 4, 3)  # no trailing zero byte
    for msg in (full, hb):
        plain = MavCodec(1, 1).encode(msg)
        signed = MavCodec(1, 1, SigningConfig(bytes(32))).encode(msg)
        assert frame_bytes(msg.get_type(), signed=False) == len(plain)
        assert frame_bytes(msg.get_type(), signed=True) == len(signed)


def test_link_budget_figure() -> None:
    from protocol.budget import link_budget

    b = link_budget({"HEARTBEAT": 1.0, "OAT_VECTOR_SETPOINT": 20.0}, baud=57600, signed=True)
    assert b.capacity_bytes_per_s == 5760.0  # 10 bits a byte
    assert b.bytes_per_s == 34 + 20 * 72
    assert b.fraction == pytest.approx((34 + 1440) / 5760)
    assert link_budget({"HEARTBEAT": 1.0}, signed=False).bytes_per_s == 21
    with pytest.raises(ValueError, match="unknown MAVLink message"):
        link_budget({"NOT_A_MESSAGE": 1.0})


# ---------------------------------------------------------------- interoperability


def test_frames_interoperate_with_bare_pymavlink_common() -> None:
    """Our frames parse in pymavlink's own common dialect and theirs in our codec."""
    from pymavlink.dialects.v20 import common

    class Sink:
        data = b""

        def write(self, b: bytes) -> None:
            self.data += b

    theirs = common.MAVLink(Sink(), 1, 1)
    (hb,) = theirs.parse_buffer(MavCodec(7, 1).encode(_heartbeat()))
    assert hb.get_type() == "HEARTBEAT" and hb.get_srcSystem() == 7
    # our setpoint is unknown to common: pymavlink reports it as such, it does not fail
    (unknown,) = theirs.parse_buffer(MavCodec(7, 1).encode(_setpoint().to_message()))
    assert unknown.get_type() == "UNKNOWN_52900"
    sink = Sink()
    tx = common.MAVLink(sink, 9, 1)
    tx.servo_output_raw_send(1, 0, 1500, 1600, 1400, 1500, 1500, 1500, 1500, 1500)
    (msg,) = MavCodec(1, 1).decode(sink.data)
    assert msg.get_type() == "SERVO_OUTPUT_RAW" and msg.servo2_raw == 1600
