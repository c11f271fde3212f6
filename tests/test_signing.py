"""MAVLink 2 signing: key files, the accept policy, replay protection across restarts."""

from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import IO

import pytest
import serial
from pymavlink.dialects.v20 import common as pymavlink_common

from groundstation.telemetry import RUNLOG_NAME, read_runlog
from hil.vlink import VirtualNullModem
from protocol.mavlink_codec import MavCodec, VectorSetpoint, mavlink
from protocol.signing import (
    ALLOW_UNSIGNED_LINK_MAINTENANCE,
    KEY_LEN,
    NEW_KEY_COMMAND,
    ReplayState,
    SigningConfig,
    SigningError,
    add_signing_arguments,
    key_from_passphrase,
    load_key,
    signing_key_from_args,
    signing_timestamp,
    state_path_for,
    write_key,
)
from protocol.signing import main as signing_main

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


# ---------------------------------------------------------------- on by default in the commands (DESIGN 5)

_ENV = {**os.environ, "MAVLINK20": "1"}


def _module(*argv: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", *argv]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=_ENV, check=False)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="t")
    add_signing_arguments(p, "test link")
    return p


def test_signing_arguments_require_a_key_or_an_explicit_no_signing() -> None:
    p = _parser()
    assert signing_key_from_args(p.parse_args(["--signing-key", "k.key"])) == Path("k.key")
    assert signing_key_from_args(p.parse_args(["--no-signing"])) is None
    with pytest.raises(SigningError, match="--no-signing") as info:
        signing_key_from_args(p.parse_args([]))
    assert NEW_KEY_COMMAND in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("module", ["firmware_sim.cli", "groundstation.cli"])
def test_both_signing_options_at_once_are_a_usage_error(module: str) -> None:
    parser = importlib.import_module(module).build_parser()
    with pytest.raises(SystemExit) as info:
        parser.parse_args(["--link", "x", "--connect", "x", "--can", "virtual:x", "--signing-key", "k",
                           "--no-signing"])  # fmt: skip
    assert info.value.code == 2


@pytest.mark.parametrize(
    ("prog", "argv"),
    [
        ("oat-firmware", ["firmware_sim.cli", "--link", "/dev/null", "--can", "virtual:refusal"]),
        ("oat-gcs", ["groundstation.cli", "--connect", "/dev/null", "--no-status"]),
    ],
)
def test_commands_refuse_to_start_without_a_key_unless_told(
    prog: str, argv: list[str], tmp_path: Path
) -> None:
    """Neither --signing-key nor --no-signing: exit 2, one line naming both and how to make a key."""
    made = tmp_path / "made"
    extra = ["--params", str(made)] if prog == "oat-firmware" else ["--run-dir", str(made)]
    r = _module(*argv, *extra)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith(f"{prog}: error: ")
    for needle in ("--signing-key FILE", "--no-signing", NEW_KEY_COMMAND):
        assert needle in lines[0]
    assert not made.exists()  # refused before touching anything: no parameter file, no run directory


def test_new_key_command_writes_a_private_key_and_never_overwrites(tmp_path: Path) -> None:
    path = tmp_path / "link.key"
    r = _module("protocol.signing", "new-key", str(path))
    assert r.returncode == 0, r.stderr
    assert stat_mode(path) == 0o600
    key = load_key(path)
    assert len(key) == KEY_LEN
    assert len(path.read_text().strip()) == 2 * KEY_LEN
    again = _module("protocol.signing", "new-key", str(path))
    assert again.returncode == 2
    assert "exists" in again.stderr and "refusing to overwrite" in again.stderr
    assert load_key(path) == key  # untouched
    # fresh random bytes each time (in-process: the same main)
    other = tmp_path / "other.key"
    assert signing_main(["new-key", str(other)]) == 0
    assert load_key(other) != key
    assert signing_main(["new-key", str(tmp_path / "no-such-dir" / "k")]) == 2


def stat_mode(path: Path) -> int:
    """Permission bits of a file."""
    return path.stat().st_mode & 0o777


def _firmware(
    modem: VirtualNullModem, tmp_path: Path, option: list[str], log: IO[bytes]
) -> subprocess.Popen[bytes]:
    """``oat-firmware`` on the modem's B end, a virtual bus of its own, with the signing ``option``."""
    bus = f"virtual:{tmp_path.name}"
    return subprocess.Popen(
        [sys.executable, "-m", "firmware_sim.cli", "--link", modem.path_b, "--can", bus,
         "--params", str(tmp_path / "board.parm"), *option, "-v"],
        stdout=log, stderr=subprocess.STDOUT, env=_ENV,
    )  # fmt: skip


@pytest.mark.integration
@pytest.mark.parametrize("signed", [True, False], ids=["new-key", "no-signing"])
def test_oat_firmware_runs_with_a_new_key_or_unsigned_when_told(signed: bool, tmp_path: Path) -> None:
    """A key from ``new-key`` signs the board's heartbeats; ``--no-signing`` runs unsigned, with a warning."""
    key_path = tmp_path / "link.key"
    assert signing_main(["new-key", str(key_path)]) == 0
    option = ["--signing-key", str(key_path)] if signed else ["--no-signing"]
    right = MavCodec(255, 190, SigningConfig(load_key(key_path)) if signed else None)
    wrong = MavCodec(255, 190, SigningConfig(OTHER_KEY))  # the control: holds another key
    beats: list[mavlink.MAVLink_message] = []
    with VirtualNullModem() as modem, (tmp_path / "fw.log").open("wb") as log:
        proc = _firmware(modem, tmp_path, option, log)
        try:
            with serial.Serial(modem.path_a, timeout=0.1) as port:
                deadline = time.monotonic() + 20.0
                while len(beats) < 2 and time.monotonic() < deadline:
                    data = port.read(4096)
                    beats += [m for m in right.decode(data) if m.get_type() == "HEARTBEAT"]
                    wrong.decode(data)
        finally:
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(20.0)
    text = (tmp_path / "fw.log").read_text(errors="replace")
    assert len(beats) == 2, text
    assert all(m.get_signed() == signed for m in beats)
    assert wrong.stats.packets_in == 0 and wrong.stats.signature_failures >= 2
    assert rc == 0, text
    if signed:
        assert "signed" in text and "UNSIGNED" not in text
    else:
        assert "--no-signing" in text and "UNSIGNED" in text


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.parametrize(
    ("board", "gcs", "reached"),
    [
        ("key", "key", "params"),  # one new-key file on both ends
        ("none", "none", "params"),  # both told --no-signing
        ("key", "other", "nothing"),  # another key: the board's frames fail our check, ours fail its
        ("key", "none", "heartbeat"),  # an unsigned GCS reads the board, but the board ignores it
    ],
)
def test_oat_gcs_commands_oat_firmware_only_with_the_same_key(
    board: str, gcs: str, reached: str, tmp_path: Path
) -> None:
    """Both commands with one ``new-key`` file, or both with --no-signing, talk; a mismatch does not."""
    keys = {"key": tmp_path / "link.key", "other": tmp_path / "other.key"}
    for path in keys.values():
        assert signing_main(["new-key", str(path)]) == 0

    def option(choice: str) -> list[str]:
        return ["--no-signing"] if choice == "none" else ["--signing-key", str(keys[choice])]

    run_dir = tmp_path / "run"
    with VirtualNullModem() as modem, (tmp_path / "fw.log").open("wb") as log:
        proc = _firmware(modem, tmp_path, option(board), log)
        try:
            # no sensors on the bus: a linked GCS reads the board's parameters (a request the
            # board answers only when it accepts it), then gives up waiting for the estimator
            r = _module("groundstation.cli", "--connect", modem.path_a, "--run-dir", str(run_dir),
                        "--no-status", "--heartbeat-timeout", "3", "--ready-timeout", "0.5",
                        *option(gcs))  # fmt: skip
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(20.0)
    assert r.returncode == 2, r.stderr
    events = [e["name"] for e in read_runlog(run_dir / RUNLOG_NAME).of_kind("event")]
    assert ("board_heartbeat" in events) == (reached != "nothing"), (events, r.stderr)
    assert ("params" in events) == (reached == "params"), (events, r.stderr)
    if reached == "nothing":
        assert "no HEARTBEAT" in r.stderr and "same signing key" in r.stderr
    assert ("--no-signing" in r.stderr) == (gcs == "none")
