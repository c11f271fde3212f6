"""Telemetry capture: the ``.tlog`` of every packet, the structured run log and the summary.

A run directory holds three files:

- ``telemetry.tlog``: for each MAVLink packet, both directions interleaved in time
  order, an 8-byte big-endian uint64 of microseconds since the Unix epoch, then the
  raw packet bytes (the format QGroundControl writes and pymavlink's ``mavlogdump``
  reads);
- ``run.jsonl``: one JSON object a line, each with ``kind`` (one of
  :data:`RECORD_KINDS`), ``t_s`` (run time) and ``wall_s`` (Unix time), holding what
  no packet carries: references, estimates, controller internals, solve times,
  link statistics, events;
- ``summary.json``: RMSE per DOF and total, message counts per type both ways,
  link statistics, solve-time median/p99, durations (:func:`build_summary`).

Crash safety (DESIGN section 8): every record goes to the kernel in a single
``os.write`` on an ``O_APPEND`` descriptor, without user-space buffering, so a
``kill -9`` loses at most the record being written; the readers skip a torn last
record. ``fsync=True`` also survives power loss, at a cost per record.
"""

from __future__ import annotations

import json
import logging
import math
import os
import struct
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, is_dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import numpy as np
import orjson

from groundstation.control_types import DOF_NAMES, ControlOutput, VehicleState
from groundstation.errors import TelemetryError

__all__ = [
    "RECORD_KINDS",
    "RUNLOG_NAME",
    "SUMMARY_NAME",
    "TLOG_NAME",
    "RunCapture",
    "RunLog",
    "RunLogContents",
    "TelemetryError",
    "TlogContents",
    "TlogRecord",
    "TlogWriter",
    "as_number",
    "build_summary",
    "field_names",
    "flatten",
    "frame_info",
    "gcs_system_id_of",
    "group_by_kind",
    "iter_messages",
    "load_summary",
    "message_name",
    "read_runlog",
    "read_tlog",
    "tracking_errors",
    "vector_series",
    "write_summary",
]

_log = logging.getLogger(__name__)

TLOG_NAME = "telemetry.tlog"
RUNLOG_NAME = "run.jsonl"
SUMMARY_NAME = "summary.json"

#: The kinds of run-log record (the issue's list); anything else is refused.
RECORD_KINDS: tuple[str, ...] = ("reference", "estimate", "control", "allocation", "link", "event")

Direction = Literal["rx", "tx"]

#: Conventional MAVLink system id of a ground station (QGroundControl, MAVProxy use 255).
DEFAULT_GCS_SYSTEM_ID = 255

_MAGIC_V2 = 0xFD
_MAGIC_V1 = 0xFE
_TS = struct.Struct(">Q")
#: the longest MAVLink 2 frame: 10-byte header, 255-byte payload, 2-byte CRC, 13-byte signature
_MAX_FRAME_BYTES = 10 + 255 + 2 + 13


# ---------------------------------------------------------------- MAVLink framing


@dataclass(frozen=True)
class FrameInfo:
    """Header fields of one raw MAVLink frame."""

    length: int
    msg_id: int
    sysid: int
    compid: int
    seq: int
    signed: bool


def frame_info(raw: bytes | bytearray | memoryview, offset: int = 0) -> FrameInfo | None:
    """The header of the MAVLink 1/2 frame starting at ``offset``; None if not a frame start.

    Frame sizes from the MAVLink serialisation spec: v2 = 10-byte header + payload
    + 2 CRC (+ 13 signature when incompat flag 0x01 is set); v1 = 6 + payload + 2.
    """
    if len(raw) - offset < 8:
        return None
    magic = raw[offset]
    plen = raw[offset + 1]
    if magic == _MAGIC_V2:
        if len(raw) - offset < 10:
            return None
        signed = bool(raw[offset + 2] & 0x01)
        total = 12 + plen + (13 if signed else 0)
        msg_id = raw[offset + 7] | (raw[offset + 8] << 8) | (raw[offset + 9] << 16)
        return FrameInfo(total, msg_id, raw[offset + 5], raw[offset + 6], raw[offset + 4], signed)
    if magic == _MAGIC_V1:
        return FrameInfo(8 + plen, raw[offset + 5], raw[offset + 3], raw[offset + 4], raw[offset + 2], False)
    return None


_NAMES: dict[int, str] | None = None


def message_name(msg_id: int) -> str:
    """The message name of an id in the project dialect (``MSG_<id>`` when unknown)."""
    global _NAMES  # a lazily built, read-only lookup table: importing the dialect is slow
    if _NAMES is None:
        try:
            from protocol.generated import oat as dialect
        except ImportError:  # the generated dialect missing: fall back to common.xml
            from pymavlink.dialects.v20 import common as dialect  # type: ignore[no-redef]
        _NAMES = {k: v.msgname for k, v in dialect.mavlink_map.items()}
    return _NAMES.get(msg_id, f"MSG_{msg_id}")


# ---------------------------------------------------------------- low-level appender


class _Appender:
    """One ``O_APPEND`` file written a whole record per ``os.write``, under a lock."""

    def __init__(self, path: str | Path, fsync: bool) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        except OSError as err:
            raise TelemetryError(f"cannot open {self.path} for writing: {err.strerror}") from err
        self._fsync = fsync
        self.lock = threading.Lock()

    def append(self, data: bytes) -> None:
        """Write ``data`` (caller holds :attr:`lock`); loops over the rare partial write."""
        if self._fd is None:
            raise TelemetryError(f"{self.path} is closed")
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        if self._fsync:
            os.fsync(self._fd)

    def close(self) -> None:
        with self.lock:
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None

    @property
    def closed(self) -> bool:
        return self._fd is None


# ---------------------------------------------------------------- .tlog


class TlogWriter:
    """Append MAVLink packets, both directions, to a ``.tlog`` (timestamp + raw bytes each).

    Thread-safe: the receive and send paths may call :meth:`write` concurrently;
    timestamps are taken under the lock and never go backwards, so the file stays in
    time order. Counts packets and bytes per direction and message type.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        clock: Callable[[], float] = time.time,
        fsync: bool = False,
    ) -> None:
        self._out = _Appender(path, fsync)
        self._clock = clock
        self._last_us = 0
        self.counts: dict[str, Counter[str]] = {"rx": Counter(), "tx": Counter()}
        self.bytes: dict[str, int] = {"rx": 0, "tx": 0}

    @property
    def path(self) -> Path:
        """Where the log goes."""
        return self._out.path

    def write(self, raw: bytes | bytearray, direction: Direction, wall_s: float | None = None) -> None:
        """Record one raw packet seen going ``direction`` ("rx" or "tx") at ``wall_s`` (Unix s)."""
        if direction not in ("rx", "tx"):
            raise TelemetryError(f"direction must be 'rx' or 'tx', got {direction!r}")
        data = bytes(raw)
        info = frame_info(data)
        name = message_name(info.msg_id) if info is not None else "NOT_MAVLINK"
        with self._out.lock:
            t = self._clock() if wall_s is None else wall_s
            t_us = max(round(t * 1e6), self._last_us)  # never backwards: time order holds
            self._last_us = t_us
            self._out.append(_TS.pack(t_us) + data)
            self.counts[direction][name] += 1
            self.bytes[direction] += len(data)

    def write_many(
        self, raws: Sequence[bytes | bytearray], direction: Direction, wall_s: float | None = None
    ) -> None:
        """Record packets seen together (one read) with one timestamp, in one ``os.write``.

        The same records as :meth:`write` for each in turn; one system call instead of one a
        packet (the receive path of ``oat-gcs``: a read often carries several). A ``kill -9``
        still leaves whole records: the kernel gets the batch in one write.
        """
        if direction not in ("rx", "tx"):
            raise TelemetryError(f"direction must be 'rx' or 'tx', got {direction!r}")
        if not raws:
            return
        datas = [bytes(r) for r in raws]
        names = []
        for data in datas:
            info = frame_info(data)
            names.append(message_name(info.msg_id) if info is not None else "NOT_MAVLINK")
        with self._out.lock:
            t = self._clock() if wall_s is None else wall_s
            t_us = max(round(t * 1e6), self._last_us)
            self._last_us = t_us
            stamp = _TS.pack(t_us)
            self._out.append(b"".join(stamp + d for d in datas))
            counts = self.counts[direction]
            for name in names:
                counts[name] += 1
            self.bytes[direction] += sum(len(d) for d in datas)

    def write_message(self, msg: Any, direction: Direction, wall_s: float | None = None) -> None:
        """Record a packed pymavlink message (its ``get_msgbuf()``)."""
        self.write(msg.get_msgbuf(), direction, wall_s)

    def close(self) -> None:
        """Close the file (further writes raise)."""
        self._out.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


@dataclass(frozen=True)
class TlogRecord:
    """One packet from a ``.tlog``: Unix time (s), the raw bytes and its header."""

    wall_s: float
    raw: bytes
    info: FrameInfo

    @property
    def name(self) -> str:
        """The message name (project dialect)."""
        return message_name(self.info.msg_id)


@dataclass(frozen=True)
class TlogContents:
    """What :func:`read_tlog` found: whole records, and the bytes of a torn or bad tail."""

    records: list[TlogRecord]
    torn_bytes: int


def read_tlog(path: str | Path) -> TlogContents:
    """Read every whole record of a ``.tlog``; a torn or unparseable tail is counted, not raised.

    A file with not one record in more bytes than one torn record can have is no ``.tlog``:
    :class:`TelemetryError`.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise TelemetryError(f"cannot read {path}: {err.strerror}") from err
    records: list[TlogRecord] = []
    pos = 0
    while pos + _TS.size < len(data):
        (t_us,) = _TS.unpack_from(data, pos)
        info = frame_info(data, pos + _TS.size)
        if info is None:
            break
        end = pos + _TS.size + info.length
        if end > len(data):
            break
        records.append(TlogRecord(t_us * 1e-6, data[pos + _TS.size : end], info))
        pos = end
    torn = len(data) - pos
    if not records and torn > _TS.size + _MAX_FRAME_BYTES:
        # more than one torn record could be, and not one whole: not a .tlog at all
        raise TelemetryError(f"{path}: not a MAVLink .tlog (no timestamped frame in its {torn} bytes)")
    if torn:
        _log.warning("%s: %d trailing bytes are not a whole record (torn write?)", path, torn)
    return TlogContents(records, torn)


# ---------------------------------------------------------------- run log


def _jsonable(value: Any) -> Any:
    """Plain JSON values: arrays to lists, numpy scalars to Python, NaN/inf to null."""
    t = type(value)
    if t is float:  # the exact built-ins first: most of a record's values, ~3x cheaper than the chain
        return value if math.isfinite(value) else None
    if value is None or t is str or t is int:
        return value
    if isinstance(value, float | np.floating):
        x = float(value)
        return x if math.isfinite(x) else None
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "f" and bool(np.isfinite(value).all()):
            # the common case, at C speed: the control record's arrays went element by element
            # through this function, 0.13 ms of the GCS's work per control step (lockstep profile)
            return value.tolist()
        return [_jsonable(v) for v in value.tolist()]
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if is_dataclass(value) and not isinstance(value, type):
        return _jsonable(asdict(value))
    if value is None or isinstance(value, str):
        return value
    raise TelemetryError(f"cannot log a value of type {type(value).__name__}")


def _orjson_default(value: Any) -> Any:
    """orjson's hook for the values it is not asked to take itself: as :func:`_jsonable` gives them.

    Numeric numpy arrays and scalars as ``tolist`` / ``item`` (Python floats: a float32 as its
    exact double, as ``float(x)`` does; orjson writes a non-finite float as null, as ``_jsonable``
    does); a dataclass as ``asdict`` (orjson's own dataclass support leaves out ``_``-prefixed
    fields). Anything else (another numpy kind, a datetime, a Mapping that is not a dict, a set, a
    path) raises, and :meth:`RunLog.record` takes the general path, which refuses what it cannot log.
    (orjson itself writes an Enum as its value and a UUID as text, which ``_jsonable`` refuses.)
    """
    if isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
        return value.tolist()
    if isinstance(value, np.number | np.bool_):
        return value.item()
    if is_dataclass(value) and not isinstance(value, type):
        return asdict(value)
    raise TypeError(f"{type(value).__name__} is left to the general path")


# Not OPT_SERIALIZE_NUMPY: orjson would write a float32 as its shortest float32 text (0.1), not as
# the double it is (0.10000000149011612), which is what _jsonable and every reader of the log take.
_ORJSON_OPTIONS = (
    orjson.OPT_APPEND_NEWLINE | orjson.OPT_PASSTHROUGH_DATACLASS | orjson.OPT_PASSTHROUGH_DATETIME
)


class RunLog:
    """The structured run log: JSON lines, one record a line, each handed to the kernel at once.

    Use :meth:`record` or the per-kind helpers; every record carries ``kind``,
    ``t_s`` (run time, s) and ``wall_s`` (Unix time). Thread-safe.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        clock: Callable[[], float] = time.time,
        fsync: bool = False,
    ) -> None:
        self._out = _Appender(path, fsync)
        self._clock = clock
        self.counts: Counter[str] = Counter()

    @property
    def path(self) -> Path:
        """Where the log goes."""
        return self._out.path

    def record(self, kind: str, t_s: float, **fields: Any) -> None:
        """Append one record of ``kind`` at run time ``t_s``."""
        if kind not in RECORD_KINDS:
            raise TelemetryError(f"record kind must be one of {', '.join(RECORD_KINDS)}, got {kind!r}")
        body = {"kind": kind, "t_s": float(t_s), "wall_s": self._clock()}
        for key, value in fields.items():
            if key in body:
                raise TelemetryError(f"field {key!r} is reserved")
            body[key] = value
        # orjson (a maintained C serialiser) rather than json: four records a control step took
        # 50-54 us each through _jsonable and json.dumps, 2.4 us this way (the records of a lockstep
        # run replayed, parsed back equal; docs/groundstation.md, "The run log's serialiser").
        # orjson.JSONEncodeError is a TypeError.
        try:
            line = orjson.dumps(body, default=_orjson_default, option=_ORJSON_OPTIONS)
        except TypeError:
            plain = {key: _jsonable(value) for key, value in body.items()}
            line = (json.dumps(plain, separators=(",", ":"), allow_nan=False) + "\n").encode("utf-8")
        with self._out.lock:
            self._out.append(line)
            self.counts[kind] += 1

    def reference(
        self,
        t_s: float,
        eta: Sequence[float] | np.ndarray,
        eta_dot: Sequence[float] | np.ndarray | None = None,
        dofs: Sequence[int] | None = None,
    ) -> None:
        """The reference pose [x y z roll pitch yaw] the controller is asked to track at ``t_s``."""
        self.record("reference", t_s, eta=eta, eta_dot=eta_dot, dofs=list(dofs) if dofs is not None else None)

    def estimate(self, state: VehicleState, *, source: str = "estimator", **fields: Any) -> None:
        """A state estimate (or, with ``source="perfect"``, the state given to the controller)."""
        self.record("estimate", state.t_s, eta=state.eta, nu=state.nu, source=source, **fields)

    def control(
        self, t_s: float, output: ControlOutput, *, solve_time_us: float | None = None, **fields: Any
    ) -> None:
        """The controller's wrench and its internals (solve times in us, Theta-tilde norm, ...).

        Explicit arguments win over internals of the same name (``solve_time_us`` given
        here is kept; an internal ``solve_time_us`` is then logged as ``internal_solve_time_us``).
        """
        body: dict[str, Any] = {}
        explicit = {"wrench", "solve_time_us", "kind", "t_s", "wall_s", *fields}
        for key, value in output.internals.items():
            body[f"internal_{key}" if key in explicit else key] = value
        body.update(fields)
        body["wrench"] = output.wrench
        if solve_time_us is None and "solve_time_us" in output.internals:
            solve_time_us = float(output.internals["solve_time_us"])
        body["solve_time_us"] = solve_time_us
        self.record("control", t_s, **body)

    def allocation(
        self,
        t_s: float,
        force_n: Sequence[float] | np.ndarray,
        angle_rad: Sequence[float] | np.ndarray,
        *,
        solve_time_us: float | None = None,
        **fields: Any,
    ) -> None:
        """Per-thruster force (N) and angle (rad) sent, with the allocation's solve time."""
        self.record(
            "allocation", t_s, force_n=force_n, angle_rad=angle_rad, solve_time_us=solve_time_us, **fields
        )

    def link(self, t_s: float, **stats: Any) -> None:
        """Link statistics (packets, bytes, lost, dropped, round-trip time ...)."""
        self.record("link", t_s, **stats)

    def event(self, t_s: float, name: str, **fields: Any) -> None:
        """Something that happened once: run start/end, arm, disarm, failsafe, an error."""
        self.record("event", t_s, name=name, **fields)

    def close(self) -> None:
        """Close the file (further records raise)."""
        self._out.close()

    def __enter__(self) -> RunLog:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


@dataclass(frozen=True)
class RunLogContents:
    """What :func:`read_runlog` found: the records, a torn last line, corrupt lines skipped."""

    records: list[dict[str, Any]]
    torn: bool
    corrupt: int

    def of_kind(self, kind: str) -> list[dict[str, Any]]:
        """The records of one kind, in file order."""
        return [r for r in self.records if r.get("kind") == kind]


def read_runlog(path: str | Path) -> RunLogContents:
    """Read a run log; the torn last line of a crash is skipped, corrupt lines are counted."""
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise TelemetryError(f"cannot read {path}: {err.strerror}") from err
    lines = data.split(b"\n")
    tail = lines.pop()  # b"" when the file ends with a newline, else a torn record
    records: list[dict[str, Any]] = []
    corrupt = 0
    for line in lines:
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            corrupt += 1
            continue
        if not isinstance(rec, dict) or rec.get("kind") not in RECORD_KINDS or "t_s" not in rec:
            corrupt += 1
            continue
        records.append(rec)
    if corrupt:
        _log.warning("%s: %d corrupt lines skipped", path, corrupt)
    return RunLogContents(records, torn=bool(tail.strip()), corrupt=corrupt)


# ---------------------------------------------------------------- capture of one run


def _captured_nothing(run_dir: Path) -> bool:
    """Whether the directory's capture holds no packet at all: a run whose link never opened (a
    mistyped ``--connect``); an open link logs at least the GCS's own HEARTBEAT."""
    tlog = run_dir / TLOG_NAME
    try:
        return tlog.stat().st_size == 0
    except OSError:
        return False


def _set_aside_failed_start(run_dir: Path) -> Path:
    """Move a packet-less capture into ``failed-start-N/`` (kept, not overwritten) and return that."""
    n = 1
    while (run_dir / f"failed-start-{n}").exists():
        n += 1
    aside = run_dir / f"failed-start-{n}"
    try:
        aside.mkdir()
        for name in (TLOG_NAME, RUNLOG_NAME, SUMMARY_NAME):
            if (run_dir / name).exists():
                (run_dir / name).rename(aside / name)
    except OSError as err:
        raise TelemetryError(f"{run_dir}: cannot set the earlier failed start aside: {err.strerror}") from err
    _log.info("%s: an earlier start that captured nothing moved to %s", run_dir, aside.name)
    return aside


class RunCapture:
    """A run directory: the ``.tlog``, the run log, and ``summary.json`` written on close.

    A directory that already holds a capture is refused (the logs append), unless that capture holds
    no packet (its link never opened): it is moved into ``failed-start-N/`` and the directory reused,
    so a retry after a mistyped ``--connect`` can keep its ``--log-dir``.
    """

    def __init__(
        self,
        run_dir: str | Path,
        *,
        gcs_system_id: int = DEFAULT_GCS_SYSTEM_ID,
        clock: Callable[[], float] = time.time,
        fsync: bool = False,
    ) -> None:
        self.run_dir = Path(run_dir)
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise TelemetryError(f"{self.run_dir}: cannot create the run directory: {err.strerror}") from err
        # The logs are opened O_APPEND (crash safety): a second run into the same directory
        # would silently interleave with the first one's records and summary.
        used = [n for n in (TLOG_NAME, RUNLOG_NAME) if (self.run_dir / n).exists()]
        if used and _captured_nothing(self.run_dir):
            _set_aside_failed_start(self.run_dir)
            used = []
        if used:
            raise TelemetryError(
                f"{self.run_dir}: already holds a capture ({', '.join(used)}); choose another run directory"
            )
        self.gcs_system_id = gcs_system_id
        self.tlog = TlogWriter(self.run_dir / TLOG_NAME, clock=clock, fsync=fsync)
        self.log = RunLog(self.run_dir / RUNLOG_NAME, clock=clock, fsync=fsync)
        self._closed = False

    def close(self, **summary_extra: Any) -> dict[str, Any]:
        """Close both logs and write ``summary.json`` (``summary_extra`` merged in); returns it."""
        if self._closed:
            return load_summary(self.run_dir)
        self._closed = True
        self.tlog.close()
        self.log.close()
        summary = build_summary(self.run_dir, gcs_system_id=self.gcs_system_id)
        summary.update(_jsonable(summary_extra))
        write_summary(self.run_dir, summary)
        return summary

    def __enter__(self) -> RunCapture:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


# ---------------------------------------------------------------- summary


def _stats(values: Iterable[float | None]) -> dict[str, float | int | None]:
    arr = np.array([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if arr.size == 0:
        return {"n": 0, "median": None, "p99": None, "max": None, "mean": None}
    return {
        "n": int(arr.size),
        "median": float(np.median(arr)),
        "p99": float(np.percentile(arr, 99)),
        "max": float(arr.max()),
        "mean": float(arr.mean()),
    }


def as_number(x: Any) -> float:
    """``x`` as a float when it is a number (not a bool, not None, not a string), else NaN."""
    return float(x) if isinstance(x, int | float) and not isinstance(x, bool) else math.nan


def vector_series(
    records: Sequence[Mapping[str, Any]], key: str, width: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Times and rows of a vector field of run-log records, as float arrays.

    ``width`` None: the longest row's. A missing or non-numeric time, or an entry that is not
    a number (None, a string: a hand-edited or foreign log), becomes NaN, and so does a row
    shorter than ``width`` in full; callers skip the NaNs.
    """
    t = np.array([as_number(r.get("t_s")) for r in records], dtype=np.float64)
    lists = [v if isinstance(v := r.get(key), list) else [] for r in records]
    n = max((len(v) for v in lists), default=0) if width is None else width
    rows = np.full((len(records), n), math.nan)
    for i, v in enumerate(lists):
        if len(v) >= n:
            rows[i] = [as_number(x) for x in v[:n]]
    return t, rows


def tracking_errors(contents: RunLogContents) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Reference times, errors (estimate - reference, angles wrapped) and the controlled DOF.

    The estimate is interpolated at each reference time (angles unwrapped first).
    """
    refs = contents.of_kind("reference")
    ests = contents.of_kind("estimate")
    if not refs or len(ests) < 1:
        return np.zeros(0), np.zeros((0, 6)), []
    t_r, eta_r = vector_series(refs, "eta", 6)
    t_e, eta_e = vector_series(ests, "eta", 6)
    order = np.argsort(t_e, kind="stable")
    t_e, eta_e = t_e[order], eta_e[order]
    err = np.full_like(eta_r, math.nan)
    for j in range(6):
        ok = np.isfinite(eta_e[:, j]) & np.isfinite(t_e)
        if not np.any(ok):
            continue
        y = eta_e[ok, j]
        if j >= 3:
            y = np.unwrap(y)
        inside = (t_r >= t_e[ok][0]) & (t_r <= t_e[ok][-1])
        est_at = np.interp(t_r, t_e[ok], y)
        e = est_at - eta_r[:, j]
        if j >= 3:
            e = (e + math.pi) % (2 * math.pi) - math.pi
        err[:, j] = np.where(inside, e, math.nan)
    dofs_field = next((r.get("dofs") for r in refs if r.get("dofs")), None)
    dofs = [int(d) for d in dofs_field] if dofs_field else list(range(6))
    return t_r, err, dofs


def _rmse(err: np.ndarray, dofs: Sequence[int]) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for j, name in enumerate(DOF_NAMES):
        col = err[:, j] if err.size else np.zeros(0)
        col = col[np.isfinite(col)]
        out[name] = float(np.sqrt(np.mean(col**2))) if col.size else None
    sel = err[:, list(dofs)] if err.size and dofs else np.zeros((0, 1))
    sel = sel[np.all(np.isfinite(sel), axis=1)] if sel.size else sel
    out["total"] = float(np.sqrt(np.mean(sel**2))) if sel.size else None
    return out


def _tlog_summary(tlog: TlogContents, gcs_system_id: int) -> dict[str, Any]:
    counts: dict[str, Counter[str]] = {"rx": Counter(), "tx": Counter()}
    nbytes = {"rx": 0, "tx": 0}
    last_seq: dict[tuple[int, int], int] = {}
    # per source (system, component): the board's messages cross the radio, the pool camera's
    # fixes do not, so one ratio over every received message would dilute the radio's loss
    by_source: dict[tuple[int, int], list[int]] = {}
    for rec in tlog.records:
        direction = "tx" if rec.info.sysid == gcs_system_id else "rx"
        counts[direction][rec.name] += 1
        nbytes[direction] += len(rec.raw)
        if direction == "rx":
            key = (rec.info.sysid, rec.info.compid)
            tally = by_source.setdefault(key, [0, 0])  # packets, lost
            tally[0] += 1
            prev = last_seq.get(key)
            if prev is not None:
                gap = (rec.info.seq - prev - 1) % 256
                if gap < 128:  # a larger jump is a restart or reorder, not loss
                    tally[1] += gap
            last_seq[key] = rec.info.seq
    lost = sum(t[1] for t in by_source.values())
    times = [r.wall_s for r in tlog.records]
    duration = (times[-1] - times[0]) if len(times) > 1 else 0.0
    rx = sum(counts["rx"].values())
    return {
        "messages": {d: dict(sorted(c.items())) for d, c in counts.items()},
        "link": {
            "rx_packets": rx,
            "tx_packets": sum(counts["tx"].values()),
            "rx_bytes": nbytes["rx"],
            "tx_bytes": nbytes["tx"],
            "rx_lost_by_seq": lost,
            "rx_loss_ratio": lost / (rx + lost) if rx + lost else 0.0,
            "rx_by_source": {
                f"{sysid}/{compid}": {"packets": n, "lost_by_seq": k, "loss_ratio": k / (n + k)}
                for (sysid, compid), (n, k) in sorted(by_source.items())
            },
            "rx_bytes_per_s": nbytes["rx"] / duration if duration > 0 else None,
            "tx_bytes_per_s": nbytes["tx"] / duration if duration > 0 else None,
            "tlog_torn_bytes": tlog.torn_bytes,
        },
        "tlog_duration_s": duration,
    }


def gcs_system_id_of(runlog: RunLogContents) -> int:
    """The ground station's MAVLink system id of a run: its ``run_start`` event's, else 255."""
    start = next((r for r in runlog.of_kind("event") if r.get("name") == "run_start"), None)
    return int(start.get("gcs_system_id", DEFAULT_GCS_SYSTEM_ID)) if start else DEFAULT_GCS_SYSTEM_ID


def build_summary(run_dir: str | Path, *, gcs_system_id: int | None = None) -> dict[str, Any]:
    """Summarise a run directory from its files (either file may be missing).

    Directions in the ``.tlog`` are told apart by system id: packets from
    ``gcs_system_id`` (the ``run_start`` event's ``gcs_system_id``, else 255) are "tx".
    The RMSE is of the logged estimate against the logged reference.
    """
    run = Path(run_dir)
    summary: dict[str, Any] = {"run_dir": str(run), "format": 1}
    contents = (
        read_runlog(run / RUNLOG_NAME) if (run / RUNLOG_NAME).exists() else RunLogContents([], False, 0)
    )
    if gcs_system_id is None:
        gcs_system_id = gcs_system_id_of(contents)
    summary["gcs_system_id"] = gcs_system_id
    kinds = Counter(str(r["kind"]) for r in contents.records)
    summary["records"] = {k: kinds.get(k, 0) for k in RECORD_KINDS}
    summary["runlog_torn"] = contents.torn
    summary["runlog_corrupt"] = contents.corrupt
    t_all = [r["t_s"] for r in contents.records if isinstance(r.get("t_s"), int | float)]
    wall = [r["wall_s"] for r in contents.records if isinstance(r.get("wall_s"), int | float)]
    summary["durations"] = {
        "run_s": (max(t_all) - min(t_all)) if t_all else 0.0,
        "wall_s": (max(wall) - min(wall)) if wall else 0.0,
    }
    _, err, dofs = tracking_errors(contents)
    summary["rmse"] = _rmse(err, dofs)
    summary["rmse_dofs"] = [DOF_NAMES[d] for d in dofs]
    summary["rmse_samples"] = (
        int(np.sum(np.all(np.isfinite(err[:, dofs]), axis=1))) if err.size and dofs else 0
    )
    sources = sorted({str(r.get("source")) for r in contents.of_kind("estimate")})
    summary["estimate_sources"] = sources
    control = contents.of_kind("control")
    allocation = contents.of_kind("allocation")
    timing: dict[str, Any] = {}
    for kind, recs in (("control", control), ("allocation", allocation)):
        keys = sorted(
            {k for r in recs for k, v in r.items() if k.endswith("_us") and isinstance(v, int | float)}
        )
        for key in keys:
            timing[f"{kind}.{key}"] = _stats(r.get(key) for r in recs if isinstance(r.get(key), int | float))
    summary["timing_us"] = timing
    summary["solve_time_us"] = _stats(
        r.get("solve_time_us") for r in control if isinstance(r.get("solve_time_us"), int | float)
    )
    summary["overruns"] = sum(1 for r in control if r.get("overrun"))
    link_recs = contents.of_kind("link")
    summary["link_reported"] = (
        {k: v for k, v in link_recs[-1].items() if k not in ("kind",)} if link_recs else {}
    )
    summary["events"] = [str(r.get("name")) for r in contents.of_kind("event")][:200]
    tlog_path = run / TLOG_NAME
    if tlog_path.exists():
        t = _tlog_summary(read_tlog(tlog_path), gcs_system_id)
        summary["messages"] = t["messages"]
        summary["link"] = t["link"]
        summary["durations"]["tlog_s"] = t["tlog_duration_s"]
    else:
        summary["messages"] = {"rx": {}, "tx": {}}
        summary["link"] = {}
    return summary


def write_summary(run_dir: str | Path, summary: Mapping[str, Any] | None = None) -> Path:
    """Write ``summary.json`` atomically (temp file + rename); builds it when not given."""
    run = Path(run_dir)
    data = dict(summary) if summary is not None else build_summary(run)
    path = run / SUMMARY_NAME
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(
        json.dumps(_jsonable(data), indent=2, sort_keys=True, allow_nan=False) + "\n", encoding="utf-8"
    )
    os.replace(tmp, path)
    return path


def load_summary(run_dir: str | Path) -> dict[str, Any]:
    """Read ``summary.json`` of a run directory."""
    path = Path(run_dir) / SUMMARY_NAME
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise TelemetryError(f"cannot read {path}: {err}") from err
    if not isinstance(data, dict):
        raise TelemetryError(f"{path}: expected a JSON object")
    return data


def iter_messages(tlog: TlogContents) -> Iterator[tuple[float, Any]]:
    """Decode the packets of a ``.tlog`` with the project dialect: (Unix time, message) pairs.

    Undecodable packets (unknown id, bad CRC) are skipped.
    """
    from protocol.generated import oat as dialect

    parser = dialect.MAVLink(None)
    parser.robust_parsing = True
    for rec in tlog.records:
        try:
            msgs = parser.parse_buffer(rec.raw) or []
        except dialect.MAVError:
            continue
        for msg in msgs:
            if msg.get_type() != "BAD_DATA":
                yield rec.wall_s, msg


def field_names(records: Sequence[Mapping[str, Any]]) -> list[str]:
    """Union of the records' keys in first-seen order."""
    seen: dict[str, None] = {}
    for r in records:
        for k in r:
            seen.setdefault(k, None)
    return list(seen)


_VECTOR_LABELS: dict[str, tuple[str, ...]] = {
    "eta": DOF_NAMES,
    "eta_dot": DOF_NAMES,
    "nu": ("u", "v", "w", "p", "q", "r"),
    "wrench": ("X", "Y", "Z", "K", "M", "N"),
}


def flatten(record: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A flat column -> value view of a record (vectors split, known 6-vectors named)."""
    out: dict[str, Any] = {}
    for key, value in record.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}."))
        elif isinstance(value, list):
            labels = _VECTOR_LABELS.get(key)
            for i, v in enumerate(value):
                label = labels[i] if labels is not None and len(value) == len(labels) else str(i)
                if isinstance(v, list | Mapping):
                    out[f"{name}_{label}"] = json.dumps(v)
                else:
                    out[f"{name}_{label}"] = v
        else:
            out[name] = value
    return out


def group_by_kind(contents: RunLogContents) -> dict[str, list[dict[str, Any]]]:
    """The records grouped by kind, each group in file order."""
    groups: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in contents.records:
        groups[str(r["kind"])].append(r)
    return dict(groups)
