"""MAVLink 2 message signing: keys, the accept policy and replay state across restarts.

The signature itself is pymavlink's (the generated ``MAVLink`` class signs outgoing
frames and calls back for unsigned ones). Two things are added here, and why:

- the HMAC is checked *before* the replay timestamp is recorded; pymavlink 2.4.50
  records the stream timestamp first, so one forged frame carrying a far-future
  timestamp would lock the real sender out until that time;
- the last timestamp of every stream and our own outgoing timestamp are persisted
  to a small state file, so a restart of either side neither accepts old frames
  again nor sends timestamps the peer has already seen (pymavlink keeps both in
  memory only).

Numbers from the MAVLink 2 signing specification (mavlink.io/en/guide/message_signing.html):
32-byte secret key, 13-byte signature block (link id, 48-bit timestamp, 48-bit
truncated SHA-256), timestamp in 10 us units since 2015-01-01 00:00:00 UTC, a new
stream accepted only if its timestamp is less than one minute behind ours.
"""

from __future__ import annotations

import argparse
import contextlib
import enum
import hashlib
import hmac
import json
import logging
import os
import secrets
import stat
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from protocol.errors import SigningError

__all__ = [
    "ALLOW_UNSIGNED_LINK_MAINTENANCE",
    "KEY_LEN",
    "NEW_KEY_COMMAND",
    "OUTGOING_LEASE",
    "SIGNATURE_LEN",
    "SIGNING_EPOCH_UNIX_S",
    "TIMESTAMP_UNITS_PER_S",
    "ReplayState",
    "SignatureChecker",
    "SigningConfig",
    "SigningError",
    "Verdict",
    "add_signing_arguments",
    "key_from_passphrase",
    "load_key",
    "main",
    "signing_key_from_args",
    "signing_timestamp",
    "state_path_for",
    "write_key",
]

logger = logging.getLogger(__name__)

KEY_LEN = 32  # bytes, MAVLink 2 signing spec
SIGNATURE_LEN = 13  # bytes: link id (1) + timestamp (6) + signature (6), MAVLink 2 signing spec
SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01T00:00:00Z, MAVLink 2 signing spec
TIMESTAMP_UNITS_PER_S = 100_000  # 10 us units, MAVLink 2 signing spec
NEW_STREAM_WINDOW = 60 * TIMESTAMP_UNITS_PER_S  # one minute, MAVLink 2 signing spec
TIMESTAMP_MAX = (1 << 48) - 1  # 48-bit field, MAVLink 2 signing spec
OUTGOING_LEASE = 10 * TIMESTAMP_UNITS_PER_S  # ours: 10 s of timestamps reserved per state-file write

# HEARTBEAT (0) and RADIO_STATUS (109), ids from common.xml: what a SiK radio or a
# not-yet-keyed peer may send unsigned; the signing spec suggests allowing RADIO_STATUS.
ALLOW_UNSIGNED_LINK_MAINTENANCE: frozenset[int] = frozenset({0, 109})

_STATE_VERSION = 1


def signing_timestamp(unix_s: float | None = None) -> int:
    """The MAVLink 2 signing timestamp (10 us units since 2015-01-01 UTC) of a Unix time."""
    t = time.time() if unix_s is None else unix_s
    return max(0, int((t - SIGNING_EPOCH_UNIX_S) * TIMESTAMP_UNITS_PER_S))


def key_from_passphrase(passphrase: str) -> bytes:
    """A 32-byte key from a passphrase, as MAVProxy's ``signing setup`` and QGC derive it (SHA-256)."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def load_key(path: str | Path) -> bytes:
    """Read a 32-byte key: raw 32 bytes or 64 hex digits; refuse files others can read."""
    p = Path(path)
    try:
        st = p.stat()
        data = p.read_bytes()
    except OSError as err:
        raise SigningError(f"{p}: cannot read signing key: {err.strerror}") from err
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SigningError(
            f"{p}: signing key is accessible by group/others (mode {stat.S_IMODE(st.st_mode):o}); "
            f"run: chmod 600 {p}"
        )
    if len(data) == KEY_LEN:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError) as err:
            raise SigningError(f"{p}: signing key of 64 characters is not hexadecimal") from err
    raise SigningError(
        f"{p}: signing key must be {KEY_LEN} raw bytes or {2 * KEY_LEN} hex digits, got {len(data)} bytes"
    )


def write_key(path: str | Path, key: bytes | None = None, *, overwrite: bool = False) -> bytes:
    """Create a key file (64 hex digits, mode 600) from ``key`` or fresh random bytes; return the key."""
    k = secrets.token_bytes(KEY_LEN) if key is None else key
    if len(k) != KEY_LEN:
        raise SigningError(f"signing key must be {KEY_LEN} bytes, got {len(k)}")
    p = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o600)
    except FileExistsError as err:
        raise SigningError(f"{p}: exists; pass overwrite=True to replace the key") from err
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(k.hex() + "\n")
    os.chmod(p, 0o600)
    return k


#: How a user makes a key (this module's ``main``); named in the refusal of a CLI without one.
NEW_KEY_COMMAND = "python -m protocol.signing new-key FILE"


def add_signing_arguments(parser: argparse.ArgumentParser, link: str) -> None:
    """Add ``--signing-key FILE`` / ``--no-signing`` to a CLI; one of them is required at run time.

    Not argparse's ``required=True`` on the group: its message would not say how to make a key.
    """
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "--signing-key", type=Path, default=None, metavar="FILE",
        help=f"MAVLink 2 signing key of the {link} (32 raw bytes or 64 hex digits, mode 600; make one with "
             f"'{NEW_KEY_COMMAND}'); required unless --no-signing (DESIGN section 5)",
    )  # fmt: skip
    group.add_argument(
        "--no-signing", action="store_true",
        help=f"run the {link} unsigned (tests only): the board then obeys anyone on the radio",
    )  # fmt: skip


def signing_key_from_args(args: argparse.Namespace) -> Path | None:
    """The key file given on the command line; None only after an explicit ``--no-signing``.

    Raises :class:`SigningError` (one line: both options and how to make a key) when neither was given.
    """
    if args.signing_key is not None:
        return Path(args.signing_key)
    if args.no_signing:
        return None
    raise SigningError(
        f"the link is signed by default (DESIGN section 5) and no --signing-key FILE was given: make a key "
        f"with '{NEW_KEY_COMMAND}' and pass the same file to oat-firmware and oat-gcs, or pass --no-signing "
        f"to run unsigned (tests only)"
    )


def state_path_for(key_path: str | Path, srcsystem: int, srccomponent: int) -> Path:
    """Default replay-state file of one MAVLink endpoint, next to its key (one file per endpoint)."""
    p = Path(key_path)
    return p.with_name(f"{p.name}.state-{srcsystem}-{srccomponent}.json")


@dataclass(frozen=True)
class SigningConfig:
    """How one endpoint signs and what it accepts.

    ``allow_unsigned`` holds message ids accepted without a valid signature (e.g.
    :data:`ALLOW_UNSIGNED_LINK_MAINTENANCE`); every other unsigned, wrongly signed
    or replayed frame is refused. ``state_path`` persists replay state across
    restarts (None: memory only, for tests).
    """

    key: bytes
    link_id: int = 0
    allow_unsigned: frozenset[int] = frozenset()
    state_path: Path | None = None
    sign_outgoing: bool = True
    persist_interval_s: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.key, bytes | bytearray) or len(self.key) != KEY_LEN:
            raise SigningError(f"signing key must be {KEY_LEN} bytes, got {len(self.key)}")
        if not 0 <= self.link_id <= 255:
            raise SigningError(f"link_id must be in 0..255, got {self.link_id}")
        if self.persist_interval_s < 0.0:
            raise SigningError(f"persist_interval_s must be >= 0, got {self.persist_interval_s}")
        object.__setattr__(self, "key", bytes(self.key))
        object.__setattr__(self, "allow_unsigned", frozenset(self.allow_unsigned))
        if self.state_path is not None:
            object.__setattr__(self, "state_path", Path(self.state_path))


StreamKey = tuple[int, int, int]  # (sysid, compid, link_id)


@dataclass
class ReplayState:
    """Last accepted timestamp per (sysid, compid, link_id) and our last outgoing one, persisted.

    Written atomically (temporary file + rename) at most every ``persist_interval_s``
    and on :meth:`persist`; a crash loses at most that interval of stream updates.
    Thread-safe: a GCS decodes in its receive thread while it encodes in another, and both
    update and persist this state; one lock serialises them, and each write goes through
    its own uniquely named temporary file (two writers sharing one ``.tmp`` name raced:
    one renamed the other's half-written file, or found it gone).
    """

    path: Path | None = None
    persist_interval_s: float = 1.0
    clock: Callable[[], float] = time.monotonic
    streams: dict[StreamKey, int] = field(default_factory=dict)
    outgoing: int = 0
    _last_persist_s: float = field(default=float("-inf"), repr=False)
    _dirty: bool = field(default=False, repr=False)
    _lock: threading.RLock = field(default_factory=threading.RLock, repr=False, compare=False)

    @classmethod
    def open(
        cls,
        path: Path | None,
        persist_interval_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> ReplayState:
        """Load the state file at ``path`` if it exists (a corrupt file is an error, not a reset)."""
        state = cls(path=path, persist_interval_s=persist_interval_s, clock=clock)
        if path is None or not path.exists():
            return state
        try:
            raw = json.loads(path.read_text(encoding="utf-8"))
            if raw.get("version") != _STATE_VERSION:
                raise ValueError(f"version {raw.get('version')!r}")
            state.outgoing = _check_ts(raw["outgoing"])
            for sysid, compid, link_id, ts in raw["streams"]:
                state.streams[(int(sysid), int(compid), int(link_id))] = _check_ts(ts)
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise SigningError(
                f"{path}: signing replay state unreadable ({err}); remove it only if you accept "
                "that frames from before the restart could be replayed"
            ) from err
        return state

    def accept(self, key: StreamKey, timestamp: int) -> None:
        """Record an accepted frame's timestamp."""
        with self._lock:
            self.streams[key] = timestamp
            self._dirty = True
            self._maybe_persist()

    def reserve_outgoing(self, timestamp: int) -> int:
        """Persist a lease of outgoing timestamps above ``timestamp``; return the lease's end.

        Why a lease: writing the file for every signed frame would cost more than the
        signing; after a crash the sender restarts above the lease, so above every
        timestamp it sent, while the file is written only once per ``OUTGOING_LEASE``.
        """
        with self._lock:
            self.outgoing = min(timestamp + OUTGOING_LEASE, TIMESTAMP_MAX)
            self._dirty = True
            self.persist()
            return self.outgoing

    def _maybe_persist(self) -> None:
        if self.path is not None and self.clock() - self._last_persist_s >= self.persist_interval_s:
            self.persist()

    def persist(self) -> None:
        """Write the state file now (no-op without a path or without changes); thread-safe."""
        with self._lock:
            if self.path is None or not self._dirty:
                return
            doc = {
                "version": _STATE_VERSION,
                "outgoing": self.outgoing,
                "streams": [[s, c, li, ts] for (s, c, li), ts in sorted(self.streams.items())],
            }
            # A unique temporary name in the same folder (rename is atomic only within one
            # file system): no other writer, thread or process, can touch it.
            fd, tmp_name = tempfile.mkstemp(prefix=self.path.name + ".", suffix=".tmp", dir=self.path.parent)
            try:
                with os.fdopen(fd, "w", encoding="utf-8") as f:
                    f.write(json.dumps(doc))
                os.replace(tmp_name, self.path)
            except BaseException:
                with contextlib.suppress(OSError):
                    os.unlink(tmp_name)
                raise
            self._last_persist_s = self.clock()
            self._dirty = False


def _check_ts(value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= TIMESTAMP_MAX:
        raise ValueError(f"bad timestamp {value!r}")
    return value


class Verdict(enum.Enum):
    """Outcome of checking one signed frame."""

    ACCEPT = "accept"
    BAD_SIGNATURE = "bad_signature"
    REPLAY = "replay"


class SignatureChecker:
    """The accept policy for signed frames: HMAC first, then a strictly newer timestamp per stream."""

    def __init__(self, config: SigningConfig, state: ReplayState, now_ts: Callable[[], int]) -> None:
        self._key = config.key
        self._state = state
        self._now_ts = now_ts

    def start_timestamp(self) -> int:
        """First outgoing timestamp: above the persisted ones and above the current time."""
        seen = max(self._state.streams.values(), default=0)
        return max(self._now_ts(), self._state.outgoing + 1, seen + 1)

    def check(self, msgbuf: bytes | bytearray, sysid: int, compid: int, own_ts: int) -> tuple[Verdict, int]:
        """Check a whole signed frame; return the verdict and the frame's timestamp."""
        link_id = msgbuf[-13]
        timestamp = int.from_bytes(msgbuf[-12:-6], "little")
        digest = hashlib.sha256(self._key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            return Verdict.BAD_SIGNATURE, timestamp
        key = (sysid, compid, link_id)
        last = self._state.streams.get(key)
        if last is not None:
            if timestamp <= last:
                return Verdict.REPLAY, timestamp
        elif timestamp + NEW_STREAM_WINDOW < own_ts:
            return Verdict.REPLAY, timestamp
        self._state.accept(key, timestamp)
        return Verdict.ACCEPT, timestamp


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m protocol.signing new-key FILE``: write a fresh random key (64 hex digits, mode 600)."""
    parser = argparse.ArgumentParser(prog="python -m protocol.signing", description="MAVLink 2 signing keys")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    new_key = commands.add_parser(
        "new-key", help="write a fresh random 32-byte key to FILE (mode 600); never overwrites one"
    )
    new_key.add_argument("file", type=Path, metavar="FILE")
    args = parser.parse_args(argv)
    path: Path = args.file
    # print (not logging) below: this function is the command-line tool, its messages are its output.
    try:
        write_key(path)
    except SigningError as err:
        if isinstance(err.__cause__, FileExistsError):
            err = SigningError(
                f"{path}: exists; refusing to overwrite a signing key (every peer holding it would be "
                "locked out); remove the file first to replace it"
            )
        print(f"{parser.prog}: error: {err}", file=sys.stderr)  # noqa: T201
        return 2
    except OSError as err:
        print(f"{parser.prog}: error: {path}: cannot create the key: {err.strerror}", file=sys.stderr)  # noqa: T201
        return 2
    print(  # noqa: T201
        f"wrote a new {KEY_LEN}-byte signing key to {path} (mode 600); give the same file to oat-firmware "
        "and oat-gcs with --signing-key",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
