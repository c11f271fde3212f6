"""MAVLink 2 signing: key files, the accept policy, replay protection across restarts."""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as pymavlink_common

from protocol.mavlink_codec import MavCodec, VectorSetpoint, mavlink
from protocol.signing import (
    ALLOW_UNSIGNED_LINK_MAINTENANCE,
    KEY_LEN,
    ReplayState,
    SigningConfig,
    SigningError,
    key_from_passphrase,
    load_key,
    signing_timestamp,
    state_path_for,
    write_key,
)

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


def _hb() -> mavlink.MAVLink_heartbeat_message:
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)


def _sp(seq: int = 1) -> mavlink.MAVLink_oat_vector_setpoint_message:
    return VectorSetpoint(1000 * seq, seq, (1.0, 2.0, 3.0, 4.0), (0.0, 0.1, 0.2, 0.3)).to_message()


def _cfg(key: bytes = KEY, **kw: object) -> SigningConfig:
    return SigningConfig(key, **kw)  # type: ignore[arg-type]


# ---------------------------------------------------------------- keys


def test_write_and_load_key(tmp_path: Path) -> None:
    path = tmp_path / "oat.key"
    key = write_key(path)
    assert len(key) == KEY_LEN
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert load_key(path) == key
    with pytest.raises(SigningError, match="exists"):
        write_key(path)
    assert write_key(path, KEY, overwrite=True) == KEY and load_key(path) == KEY


def test_load_raw_32_bytes(tmp_path: Path) -> None:
    path = tmp_path / "raw.key"
    path.write_bytes(OTHER_KEY)
    path.chmod(0o600)
    assert load_key(path) == OTHER_KEY


@pytest.mark.parametrize(("content", "match"), [(b"abc", "got 3 bytes"), (b"z" * 64, "not hexadecimal")])
def test_load_key_refuses_bad_content(tmp_path: Path, content: bytes, match: str) -> None:
    path = tmp_path / "bad.key"
    path.write_bytes(content)
    path.chmod(0o600)
    with pytest.raises(SigningError, match=match):
        load_key(path)


def test_load_key_refuses_readable_by_others(tmp_path: Path) -> None:
    path = tmp_path / "open.key"
    write_key(path)
    path.chmod(0o644)
    with pytest.raises(SigningError, match="chmod 600"):
        load_key(path)


def test_load_key_missing_file(tmp_path: Path) -> None:
    with pytest.raises(SigningError, match="cannot read"):
        load_key(tmp_path / "none.key")


def test_config_validates() -> None:
    with pytest.raises(SigningError, match="32 bytes"):
        SigningConfig(b"short")
    with pytest.raises(SigningError, match="link_id"):
        SigningConfig(KEY, link_id=256)


def test_passphrase_key_is_mavproxy_compatible() -> None:
    assert key_from_passphrase("oat-auv") == hashlib.sha256(b"oat-auv").digest()


def test_timestamp_units() -> None:
    # 10 us units since 2015-01-01T00:00:00Z (MAVLink 2 signing spec)
    assert signing_timestamp(1_420_070_400.0) == 0
    assert signing_timestamp(1_420_070_401.5) == 150_000


# ---------------------------------------------------------------- accept policy


def test_signed_round_trip() -> None:
    gcs, board = MavCodec(255, 190, _cfg(link_id=3)), MavCodec(1, 1, _cfg())
    frame = gcs.encode(_sp())
    assert frame[2] & 0x01  # incompat flag: signed
    assert frame[-13] == 3  # link id
    assert len(frame) == len(MavCodec(255, 190).encode(_sp())) + 13
    (msg,) = board.decode(frame)
    assert msg._signed and msg.seq == 1
    assert board.stats.signature_failures == 0


def test_unsigned_is_refused_unless_allowed() -> None:
    board = MavCodec(1, 1, _cfg(allow_unsigned=ALLOW_UNSIGNED_LINK_MAINTENANCE))
    plain = MavCodec(255, 190)
    assert board.decode(plain.encode(_sp())) == []
    (hb,) = board.decode(plain.encode(_hb()))
    assert hb.get_type() == "HEARTBEAT" and not hb._signed
    s = board.stats
    assert s.unsigned_rejected == 1 and s.accepted_unsigned == 1 and s.packets_in == 1


def test_wrong_key_is_refused() -> None:
    board = MavCodec(1, 1, _cfg())
    forger = MavCodec(255, 190, _cfg(OTHER_KEY))
    assert board.decode(forger.encode(_sp()) + forger.encode(_hb())) == []
    assert board.stats.bad_signature == 2


def test_replayed_and_older_frames_are_refused() -> None:
    gcs, board = MavCodec(255, 190, _cfg()), MavCodec(1, 1, _cfg())
    first, second = gcs.encode(_sp(1)), gcs.encode(_sp(2))
    assert len(board.decode(second)) == 1
    assert board.decode(second) == []  # the same frame again
    assert board.decode(first) == []  # an older one
    assert board.stats.replayed == 2
    assert len(board.decode(gcs.encode(_sp(3)))) == 1


def test_a_forged_future_timestamp_does_not_lock_out_the_real_sender() -> None:
    board, gcs = MavCodec(1, 1, _cfg()), MavCodec(255, 190, _cfg())
    forged = bytearray(gcs.encode(_sp(1)))
    future = signing_timestamp() + 10**9
    forged[-12:-6] = future.to_bytes(6, "little")  # timestamp changed, signature now wrong
    assert board.decode(bytes(forged)) == []
    assert board.stats.bad_signature == 1
    # pymavlink alone records the forged timestamp before checking the HMAC; we do not
    assert len(board.decode(gcs.encode(_sp(2)))) == 1


def test_control_bare_pymavlink_is_locked_out_by_one_forged_frame() -> None:
    """Why signing.py replaces check_signature: the same forgery against bare pymavlink 2.4.50."""
    tx_sink = _Sink()
    tx = pymavlink_common.MAVLink(tx_sink, 255, 190)
    tx.signing.secret_key, tx.signing.sign_outgoing = KEY, True
    tx.signing.timestamp = signing_timestamp()
    rx = pymavlink_common.MAVLink(_Sink(), 1, 1)
    rx.signing.secret_key, rx.signing.timestamp = KEY, signing_timestamp()
    rx.robust_parsing = True
    tx.heartbeat_send(6, 8, 0, 0, 0)
    forged = bytearray(tx_sink.data)
    forged[-12:-6] = (signing_timestamp() + 10**9).to_bytes(6, "little")
    tx_sink.data = b""
    rx.parse_buffer(bytes(forged))
    tx.heartbeat_send(6, 8, 0, 0, 0)
    (genuine,) = rx.parse_buffer(tx_sink.data)
    assert genuine.get_type() == "BAD_DATA"  # the real sender's next frame is refused


def test_old_capture_from_a_new_stream_is_refused() -> None:
    """A stream never seen, more than one minute behind our time: the spec's new-stream rule."""
    t_capture = time.time() - 3600.0
    attacker_capture = MavCodec(255, 190, _cfg(), clock=lambda: t_capture).encode(_sp())
    board = MavCodec(1, 1, _cfg())
    assert board.decode(attacker_capture) == []
    assert board.stats.replayed == 1


# ---------------------------------------------------------------- restarts


def test_receiver_restart_keeps_refusing_replays(tmp_path: Path) -> None:
    state = tmp_path / "board.state.json"
    gcs = MavCodec(255, 190, _cfg())
    captured = [gcs.encode(_sp(i)) for i in range(5)]
    board = MavCodec(1, 1, _cfg(state_path=state))
    assert sum(len(board.decode(f)) for f in captured) == 5
    board.close()  # persists
    doc = json.loads(state.read_text())
    assert doc["streams"][0][:3] == [255, 190, 0]

    restarted = MavCodec(1, 1, _cfg(state_path=state))
    assert restarted.decode(b"".join(captured)) == []
    assert restarted.stats.replayed == 5
    # control: without the state file, a restarted receiver would accept the capture
    assert len(MavCodec(1, 1, _cfg()).decode(b"".join(captured))) == 5


def test_sender_restart_starts_above_persisted_timestamps(tmp_path: Path) -> None:
    state = tmp_path / "gcs.state.json"
    now = time.time()
    board = MavCodec(1, 1, _cfg())
    gcs = MavCodec(255, 190, _cfg(state_path=state), clock=lambda: now)
    for i in range(3):
        assert len(board.decode(gcs.encode(_sp(i)))) == 1
    gcs.close()
    # the sender restarts with its clock 10 s behind (no RTC, NTP not yet synced)
    behind = now - 10.0
    restarted = MavCodec(255, 190, _cfg(state_path=state), clock=lambda: behind)
    assert len(board.decode(restarted.encode(_sp(9)))) == 1
    # control: without its state it would send timestamps the board has already passed
    amnesiac = MavCodec(255, 190, _cfg(), clock=lambda: behind)
    assert board.decode(amnesiac.encode(_sp(10))) == []


def test_corrupt_state_file_is_an_error_not_a_silent_reset(tmp_path: Path) -> None:
    state = tmp_path / "s.json"
    state.write_text("{not json")
    with pytest.raises(SigningError, match="replay state unreadable"):
        MavCodec(1, 1, _cfg(state_path=state))


def test_state_is_persisted_at_most_every_interval(tmp_path: Path) -> None:
    t = [0.0]
    st = ReplayState(path=tmp_path / "r.json", persist_interval_s=1.0, clock=lambda: t[0])
    st.accept((1, 1, 0), 10)
    assert json.loads(st.path.read_text())["streams"] == [[1, 1, 0, 10]]  # type: ignore[union-attr]
    t[0] = 0.5
    st.accept((1, 1, 0), 20)
    assert json.loads(st.path.read_text())["streams"] == [[1, 1, 0, 10]]  # type: ignore[union-attr]
    t[0] = 1.5
    st.accept((1, 1, 0), 30)
    assert json.loads(st.path.read_text())["streams"] == [[1, 1, 0, 30]]  # type: ignore[union-attr]


def test_state_path_for_is_per_endpoint(tmp_path: Path) -> None:
    key = tmp_path / "oat.key"
    assert state_path_for(key, 1, 1) != state_path_for(key, 255, 190)
    assert state_path_for(key, 1, 1).parent == tmp_path


# ---------------------------------------------------------------- interoperability


class _Sink:
    def __init__(self) -> None:
        self.data = b""

    def write(self, b: bytes) -> None:
        self.data += b


def test_interoperates_with_pymavlink_signing() -> None:
    """Frames we sign verify in bare pymavlink (common dialect) and the other way round."""
    sink = _Sink()
    pm = pymavlink_common.MAVLink(sink, 255, 190)
    pm.signing.secret_key = KEY
    pm.signing.sign_outgoing = True
    pm.signing.timestamp = signing_timestamp()
    pm.heartbeat_send(pymavlink_common.MAV_TYPE_GCS, pymavlink_common.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    ours = MavCodec(1, 1, _cfg())
    (hb,) = ours.decode(sink.data)
    assert hb._signed and hb.get_type() == "HEARTBEAT"

    pm_rx = pymavlink_common.MAVLink(_Sink(), 2, 1)
    pm_rx.signing.secret_key = KEY
    pm_rx.signing.timestamp = signing_timestamp()
    (msg,) = pm_rx.parse_buffer(MavCodec(1, 1, _cfg()).encode(_hb()))
    assert msg._signed and pm_rx.signing.goodsig_count == 1


def test_outgoing_timestamps_are_leased_not_written_per_frame(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    writes = []
    real_persist = ReplayState.persist

    def counting(self: ReplayState) -> None:
        writes.append(self.outgoing)
        real_persist(self)

    monkeypatch.setattr(ReplayState, "persist", counting)
    state = tmp_path / "gcs.json"
    gcs = MavCodec(255, 190, _cfg(state_path=state))
    frames = [gcs.encode(_hb()) for _ in range(1000)]
    last_ts = int.from_bytes(frames[-1][-12:-6], "little")
    assert len(writes) == 1  # one lease covers the whole burst
    assert json.loads(state.read_text())["outgoing"] > last_ts  # the file is ahead of every frame sent


def test_replay_state_persist_is_thread_safe(tmp_path: Path) -> None:
    """Two threads (a GCS's receive and send threads) updating and persisting one state file."""
    import threading

    path = tmp_path / "replay.json"
    state = ReplayState(path=path, persist_interval_s=0.0)  # every update writes the file
    errors: list[BaseException] = []
    start = threading.Barrier(2)

    def worker(sysid: int) -> None:
        try:
            start.wait()
            for ts in range(1, 301):
                state.accept((sysid, 1, 0), ts)
                state.reserve_outgoing(ts * 10)
        except BaseException as err:  # the test reports whatever killed a thread
            errors.append(err)

    threads = [threading.Thread(target=worker, args=(s,)) for s in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    loaded = ReplayState.open(path)
    assert loaded.streams == {(1, 1, 0): 300, (2, 1, 0): 300}
    assert loaded.outgoing >= 3000
    assert [p.name for p in tmp_path.iterdir()] == ["replay.json"]  # no temporary file left behind
