"""The whole split system as three OS processes over virtual links (``oat-hil up``).

:class:`SplitSystem` builds the links, starts the processes through their own
commands and stops them again:

- the wireless link: a :class:`hil.vlink.VirtualNullModem` (pty pair) with the
  radio's baud pacing and impairments, GCS on end A, board on end B;
- the vehicle bus: an unimpaired, unpaced pty pair carrying python-can's ``serial``
  wire format (no vcan on these machines, DESIGN section 6), used directly
  (:class:`hil.vlink.DirectPty`): the board opens the slave path with python-can's
  ``serial`` interface, the plant works on the master descriptor it inherits
  (``--can serial:fd:N``); ``UpConfig.relay_links`` puts a relayed null-modem there
  instead (board on A, plant on B), as before. A radio without pacing or impairments
  (lockstep) is a direct pty pair the same way: the board on the master (``--link fd:N``),
  the GCS on the slave path;
- the pool camera: MAVLink over UDP on loopback, plant -> GCS;
- ``oat-hil plant``, ``oat-firmware`` and ``oat-gcs`` as ``sys.executable -m ...``
  children, each in its own process group (``start_new_session``), stdout and stderr
  into the log directory.

On every exit path (the GCS finishing, a child dying, a wall-clock timeout, Ctrl-C)
:meth:`SplitSystem.stop` sends SIGTERM to each process group, SIGKILL after a grace
period, and stops both null-modems. :func:`run_up` does one whole run and returns the
summary written to ``summary.json`` in the log directory: the tracking error against the
plant's truth and as the GCS saw it, wall and simulated time, link statistics, exit codes.

The tracking error against the truth comes from :mod:`hil.evaluation` (the offline
runner's metrics on the run's logs); plots from ``oat-telemetry plot`` run as a process.
This module imports no ground-station code: it starts ``oat-gcs`` and reads the files
it leaves (:mod:`protocol.capture`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import IO, Any, cast

import numpy as np
from numpy.typing import NDArray

from hil.cli_types import nearest_existing
from hil.errors import LauncherError
from hil.vlink import DirectPty, Impairments, VirtualNullModem
from protocol.capture import RUNLOG_NAME, TLOG_NAME
from protocol.errors import OatError
from protocol.scenario import load_scenario

__all__ = [
    "CPU_PINNING_MODES",
    "LauncherError",
    "Progress",
    "RunLogTail",
    "SplitSystem",
    "UpConfig",
    "check_run_inputs",
    "cpu_plan",
    "gcs_supports_lockstep",
    "run_up",
    "usable_cpus",
]

_log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

PROCESS_NAMES: tuple[str, ...] = ("plant", "firmware", "gcs")
GCS_RUN_SUBDIR = "gcs"
TRUTH_NAME = "truth.jsonl"
SUMMARY_NAME = "summary.json"

# Lockstep: wall-clock seconds a silent peer is waited for. The defaults (plant 2 s, board 5 s)
# are shorter than a cold start of the next process on this loaded 2-core machine (the plant's
# first sample waited 2 s for a board still importing); the launcher watches for dead children
# itself, so a long wait only delays the message of a peer that hangs.
LOCKSTEP_TIMEOUT_S = 20.0
# Lockstep: the board holds the plant's first sample until the GCS has armed it (a deterministic
# start), so the plant's first answer waits for the GCS's whole start (imports, parameters,
# controller warm-up): on this loaded machine up to about 15 s.
LOCKSTEP_START_TIMEOUT_S = 90.0

# Plant seconds the plant is told to run: "until stopped". With --mission alone it would stop
# at the mission's duration, which its pre-roll (plant time before the GCS arms) eats into.
PLANT_DURATION_S = 1e6

# Settling bands of the paper's depth-orientation task (Section IV-A-2: depth within 2 %,
# orientation within 5 % of the initial error).
PAPER_BANDS: dict[str, float] = {"z": 0.02, "roll": 0.05, "pitch": 0.05, "yaw": 0.05}


@dataclass(frozen=True)
class UpConfig:
    """One ``oat-hil up`` run, validated once."""

    log_dir: Path
    mission: str = "helix"
    controller: str = "ffampc"
    duration_s: float | None = None
    lockstep: bool = False
    baud: int = 57600
    pacing: bool = True
    latency_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    loss_block_bytes: int = 1
    loss_unit: str = "block"
    ber: float = 0.0
    #: which way the latency, jitter, loss and bit errors apply: "both", "uplink" (GCS -> board:
    #: setpoints, commands) or "downlink" (board -> GCS: telemetry); the pacing applies both ways
    impaired_direction: str = "both"
    seed: int = 0
    signing: bool = True
    camera: bool = True
    grace_s: float = 3.0
    timeout_s: float | None = None
    plot: bool = True
    # Relay the clean links (the bus; the radio when unimpaired and unpaced) through vlink's
    # null-modems (two pty pairs and a relay thread) instead of using one pty pair directly.
    relay_links: bool = False
    #: "auto": in lockstep on a machine with two or more usable CPUs, oat-firmware on one CPU and the
    #: plant and oat-gcs on another (:func:`cpu_plan`); "off": the scheduler's choice.
    #: Real-time runs are never pinned.
    cpu_pinning: str = "auto"
    gcs_args: tuple[str, ...] = ()
    firmware_args: tuple[str, ...] = ()
    plant_args: tuple[str, ...] = ()
    python: str = sys.executable

    def __post_init__(self) -> None:
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0.0):
            raise LauncherError(f"--duration must be > 0 s, got {self.duration_s}")
        if self.baud <= 0:
            raise LauncherError(f"--baud must be > 0, got {self.baud} (use --no-pacing for full speed)")
        if not self.grace_s > 0.0:
            raise LauncherError(f"grace_s must be > 0, got {self.grace_s}")
        if self.timeout_s is not None and not self.timeout_s > 0.0:
            raise LauncherError(f"timeout_s must be > 0, got {self.timeout_s}")
        if self.cpu_pinning not in CPU_PINNING_MODES:
            raise LauncherError(
                f"--cpu-pinning must be one of {', '.join(CPU_PINNING_MODES)}, got {self.cpu_pinning!r}"
            )
        if self.impaired_direction not in IMPAIRED_DIRECTIONS:
            raise LauncherError(
                f"--impair must be one of {', '.join(IMPAIRED_DIRECTIONS)}, got {self.impaired_direction!r}"
            )
        self.radio_impairments()  # validates the impairment values (VlinkConfigError)

    def radio_impairments(self) -> Impairments:
        """What the wireless link's null-modem does (the bus is never impaired), where it is impaired."""
        return Impairments(
            baud=self.baud if self.pacing else 0,
            latency_s=self.latency_s,
            jitter_s=self.jitter_s,
            loss=self.loss,
            ber=self.ber,
            loss_block_bytes=self.loss_block_bytes,
            loss_unit=self.loss_unit,
        )

    def radio_directions(self) -> tuple[Impairments, Impairments]:
        """(GCS -> board, board -> GCS) impairments: ``impaired_direction``'s way, pacing only the other."""
        full = self.radio_impairments()
        paced = Impairments(baud=full.baud)
        return (
            full if self.impaired_direction in ("both", "uplink") else paced,
            full if self.impaired_direction in ("both", "downlink") else paced,
        )


#: ``UpConfig.impaired_direction`` (``oat-hil up --impair``)
IMPAIRED_DIRECTIONS = ("both", "uplink", "downlink")
#: ``UpConfig.cpu_pinning`` (``oat-hil up --cpu-pinning``)
CPU_PINNING_MODES = ("auto", "off")


def usable_cpus() -> tuple[int, ...]:
    """The CPUs this process may run on, in order (empty where the OS cannot say or pin)."""
    getter = getattr(os, "sched_getaffinity", None)
    if getter is None or not hasattr(os, "sched_setaffinity"):
        return ()
    try:
        return tuple(sorted(getter(0)))
    except OSError:  # (a sandbox that refuses the call: run unpinned)
        return ()


def cpu_plan(lockstep: bool, mode: str, cpus: tuple[int, ...]) -> dict[str, tuple[int, ...]] | None:
    """Which CPUs each child may run on (None: unpinned).

    Lockstep is one chain: the plant steps, the board answers it, on control ticks the GCS
    answers the board (the three processes' CPU time added up to 1.07 cores of 2 over a run).
    Left to the scheduler, the three migrate over both CPUs and wake on caches others filled:
    one FF-AMPC step took 130 us back to back but 400-580 us after a 3 ms pause, what it took
    inside oat-gcs. The board is the chain's hub, so it gets a CPU of its own, and the plant and
    the GCS, which never run at once (each waits on the board), share the other: what either
    does after handing over to the board (the plant's truth log, the GCS's run log) then runs
    beside the board instead of before it. Measured (40 s depth-orientation, 2-core machine,
    2026-12-25, the variants alternated): the board alone 9.65-14.74x real time against
    8.07-13.98x with the plant beside the board (6 of 7 pairs; means 12.5 / 10.5x), which itself
    beat the unpinned 7.0-8.45x (9.26-9.72x, three pairs), and the board beside the GCS 7.28-8.43x.
    ``python -m benchmarks.fil --only lockstep`` measures pinned against unpinned in one run. A
    machine with more CPUs uses the first two it offers us (only two were measured). Real time
    is never pinned: there the plant and the GCS run on their own clocks at once.
    """
    if mode not in CPU_PINNING_MODES:
        raise LauncherError(f"--cpu-pinning must be one of {', '.join(CPU_PINNING_MODES)}, got {mode!r}")
    if not lockstep or mode == "off" or len(cpus) < 2:
        return None
    return {"gcs": (cpus[0],), "plant": (cpus[0],), "firmware": (cpus[1],)}


@dataclass(frozen=True)
class Progress:
    """What the GCS's run log says so far (for the live status line)."""

    mission_t_s: float
    wall_s: float
    realtime_factor: float | None
    tracking_error: float | None
    lost: int
    crc_errors: int
    setpoints_sent: int
    ended: bool


def gcs_supports_lockstep(python: str = sys.executable) -> bool:
    """Whether ``oat-gcs`` has a ``--lockstep`` option (asked through its own ``--help``)."""
    out = subprocess.run(
        [python, "-m", "groundstation.cli", "--help"], capture_output=True, text=True, timeout=60, check=False
    )
    return "--lockstep" in out.stdout


def _free_udp_port() -> int:
    # The kernel picks a free port; another process could take it before the GCS binds it
    # (a small race, acceptable on a test machine).
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class RunLogTail:
    """Reads a JSON-lines file as it grows (a torn last line is kept for the next read)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._pos = 0
        self._partial = b""

    def read(self) -> list[dict[str, Any]]:
        """The complete records appended since the last call."""
        try:
            with self.path.open("rb") as f:
                f.seek(self._pos)
                data = f.read()
        except FileNotFoundError:
            return []
        self._pos += len(data)
        data = self._partial + data
        lines = data.split(b"\n")
        self._partial = lines.pop()
        out = []
        for line in lines:
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict):
                out.append(rec)
        return out


class _ProgressTracker:
    """Folds GCS run-log records into a :class:`Progress`."""

    def __init__(self, path: Path) -> None:
        self.tail = RunLogTail(path)
        self.t_s = 0.0
        self.wall_start: float | None = None
        self.wall_last: float | None = None
        self.ref: list[float] | None = None
        self.error: float | None = None
        self.link: dict[str, Any] = {}
        self.ended = False
        self.dofs: list[int] = list(range(6))

    def update(self) -> Progress:
        for rec in self.tail.read():
            kind = rec.get("kind")
            if kind == "event" and rec.get("name") == "mission_start":
                self.wall_start = rec.get("wall_s")
                self.dofs = [int(d) for d in rec.get("dofs") or self.dofs]
            elif kind == "event" and rec.get("name") == "run_end":
                self.ended = True
            elif kind == "reference":
                self.ref = rec.get("eta")
            elif kind == "estimate" and self.ref is not None and rec.get("eta") is not None:
                self.t_s = float(rec.get("t_s") or 0.0)
                self.wall_last = rec.get("wall_s")
                est = [math.nan if v is None else float(v) for v in rec["eta"]]
                ref = [math.nan if v is None else float(v) for v in self.ref]
                err = [_wrap(est[d] - ref[d]) if d >= 3 else est[d] - ref[d] for d in self.dofs]
                self.error = math.sqrt(sum(e * e for e in err) / len(err)) if err else None
            elif kind == "link":
                self.link = rec
        wall = (
            (self.wall_last - self.wall_start)
            if self.wall_start is not None and self.wall_last is not None
            else 0.0
        )
        return Progress(
            mission_t_s=self.t_s,
            wall_s=wall,
            realtime_factor=self.t_s / wall if wall > 0.0 else None,
            tracking_error=self.error,
            lost=int(self.link.get("lost") or 0),
            crc_errors=int(self.link.get("crc_errors") or 0),
            setpoints_sent=int(self.link.get("setpoints_sent") or 0),
            ended=self.ended,
        )


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass
class _Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen[bytes]
    stdout_path: Path
    stderr_path: Path
    files: list[IO[bytes]] = field(default_factory=list)
    started_s: float = 0.0
    returncode: int | None = None
    killed: bool = False
    restarts: int = 0


class SplitSystem:
    """The three processes and two null-modems of one run; use as a context manager.

    ``start()`` brings everything up (plant, board, then GCS); ``wait()`` returns
    when the GCS has exited (or raises when another child died or the timeout
    passed); ``stop()`` ends whatever still runs (idempotent). Tests reach the
    children through :meth:`kill`, :meth:`restart`, :meth:`pid` and the paths.
    """

    def __init__(
        self,
        config: UpConfig,
        *,
        radio_paths: tuple[str, str] | None = None,
        bus_paths: tuple[str, str] | None = None,
    ) -> None:
        self.config = config
        # Devices made by the caller (a benchmark's tap): (GCS end, board end), (board end, plant end).
        self._radio_paths = radio_paths
        self._bus_paths = bus_paths
        self.log_dir = Path(config.log_dir)
        self.gcs_dir = self.log_dir / GCS_RUN_SUBDIR
        self.truth_path = self.log_dir / TRUTH_NAME
        self.key_path = self.log_dir / "signing.key"
        self.radio: VirtualNullModem | None = None
        self.bus: VirtualNullModem | None = None
        self.bus_pty: DirectPty | None = None
        self.radio_pty: DirectPty | None = None
        self.camera_port: int | None = None
        self.children: dict[str, _Child] = {}
        #: the children's CPUs (``UpConfig.cpu_pinning``); None: unpinned
        self.cpu_plan = cpu_plan(config.lockstep, config.cpu_pinning, usable_cpus())
        self.started_wall_s: float | None = None
        self.stopped_wall_s: float | None = None
        self._stopped = False

    # ------------------------------------------------------------ lifecycle

    def __enter__(self) -> SplitSystem:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> SplitSystem:
        """Create the links and start the three processes."""
        c = self.config
        if c.lockstep and not gcs_supports_lockstep(c.python):
            raise LauncherError(
                "lockstep: oat-gcs has no --lockstep mode (its loop runs on the wall clock and never "
                "sets OAT_SETPOINT_FLAGS_LOCKSTEP, so a lockstep board would wait for a setpoint that "
                "never comes); run in real time (--realtime)"
            )
        try:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise LauncherError(f"{self.log_dir}: cannot create the log directory: {err.strerror}") from err
        self.started_wall_s = time.monotonic()
        try:
            if c.signing:
                from protocol.signing import write_key

                write_key(self.key_path, overwrite=True)
            clean_radio = c.radio_impairments() == Impairments(baud=0)
            if self._radio_paths is None and (c.relay_links or not clean_radio):
                up, down = c.radio_directions()  # (the GCS on end A, the board on end B)
                self.radio = VirtualNullModem(up, seed=c.seed, impairments_b_to_a=down).start()
                self._radio_paths = self.radio.paths
            elif self._radio_paths is None:
                self.radio_pty = DirectPty().start()
                self._radio_paths = (self.radio_pty.path, f"fd:{self.radio_pty.master_fd}")
            if self._bus_paths is None and c.relay_links:
                self.bus = VirtualNullModem(Impairments(baud=0), seed=c.seed).start()
                self._bus_paths = self.bus.paths
            elif self._bus_paths is None:
                self.bus_pty = DirectPty().start()
                self._bus_paths = (self.bus_pty.path, f"fd:{self.bus_pty.master_fd}")
            self.camera_port = _free_udp_port() if c.camera else None
            if c.lockstep:
                # The plant is the clock: it first, then the board that answers it, then the GCS.
                self._spawn("plant")
                self._wait_started("plant", "plant:")
                self._spawn("firmware")
                self._spawn("gcs")
            else:
                # Real time: the plant last, once the GCS has the board's parameters and waits
                # for sensor data, so the vehicle drifts unpowered for as short a time as the
                # GCS's own start allows (its warm-up) before the mission begins.
                self._spawn("firmware")
                self._spawn("gcs")
                self._wait_gcs_event("params")
                self._spawn("plant")
        except BaseException:
            self.stop()
            raise
        return self

    def argv(self, name: str) -> list[str]:
        """The command line of one child (``sys.executable -m <its module> ...``)."""
        c = self.config
        assert self._radio_paths is not None and self._bus_paths is not None
        gcs_dev, board_dev = self._radio_paths
        board_bus, plant_bus = self._bus_paths
        # both refuse to start with neither option (DESIGN section 5): unsigned is said explicitly
        key = ["--signing-key", str(self.key_path)] if c.signing else ["--no-signing"]
        mode = ["--lockstep"] if c.lockstep else []
        timeout = ["--lockstep-timeout", f"{LOCKSTEP_TIMEOUT_S:g}"] if c.lockstep else []
        if name == "plant":
            start = ["--lockstep-start-timeout", f"{LOCKSTEP_START_TIMEOUT_S:g}"] if c.lockstep else []
            argv = [c.python, "-m", "hil.cli", "plant", "--can", f"serial:{plant_bus}",
                    "--duration", f"{PLANT_DURATION_S:g}", "--mission", c.mission,
                    "--seed", str(c.seed), "--log", str(self.truth_path), "--json",
                    *(mode or ["--realtime"]), *timeout, *start, *c.plant_args]  # fmt: skip
            if self.camera_port is not None:
                argv += ["--vision", f"udpout:127.0.0.1:{self.camera_port}"]
            return argv
        if name == "firmware":
            return [c.python, "-m", "firmware_sim.cli", "--link", board_dev, "--baud", str(c.baud),
                    "--can", f"serial:{board_bus}", "--params", str(self.log_dir / "board.parm"),
                    *key, *mode, *timeout, *c.firmware_args]  # fmt: skip
        if name == "gcs":
            argv = [c.python, "-m", "groundstation.cli", "--connect", gcs_dev, "--baud", str(c.baud),
                    "--mission", c.mission, "--controller", c.controller, "--run-dir", str(self.gcs_dir),
                    "--no-status", "--json", *key, *mode, *c.gcs_args]  # fmt: skip
            if c.duration_s is not None:
                argv += ["--duration", f"{c.duration_s:g}"]
            if self.camera_port is not None:
                argv += ["--camera", f"udpin:127.0.0.1:{self.camera_port}"]
            return argv
        raise LauncherError(f"unknown process {name!r}; one of {', '.join(PROCESS_NAMES)}")

    def wall_timeout_s(self) -> float:
        """The run's wall-clock limit: the configured one, else 3 x the mission duration + 60 s."""
        c = self.config
        if c.timeout_s is not None:
            return c.timeout_s
        duration = c.duration_s if c.duration_s is not None else _mission_duration(c.mission)
        return 3.0 * duration + 60.0

    def _spawn(self, name: str) -> _Child:
        argv = self.argv(name)
        old = self.children.get(name)
        suffix = "" if old is None else f".{old.restarts + 1}"
        out_path = self.log_dir / f"{name}{suffix}.stdout"
        err_path = self.log_dir / f"{name}{suffix}.stderr"
        out = out_path.open("wb")
        err = err_path.open("wb")
        env = dict(os.environ, MAVLINK20="1", PYTHONUNBUFFERED="1")
        cpus = (self.cpu_plan or {}).get(name)
        try:
            now_usable = usable_cpus() if cpus is not None else ()
            if cpus is not None and not set(cpus) <= set(now_usable):
                # (the machine's CPUs changed since the plan, e.g. a cpuset before a late restart)
                raise LauncherError(
                    f"cannot start {name} on CPU {', '.join(map(str, cpus))}: this process may use only "
                    f"{', '.join(map(str, now_usable)) or 'none it can name'} now (--cpu-pinning off "
                    "runs unpinned)"
                )
            proc = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=out, stderr=err, env=env, start_new_session=True,
                pass_fds=self._inherited_fds(name), preexec_fn=_child_setup(os.getpid(), cpus),
            )
        except (OSError, subprocess.SubprocessError, LauncherError) as e:
            out.close()
            err.close()
            if isinstance(e, LauncherError):
                raise
            # SubprocessError: the preexec_fn raised (the affinity refused between fork and exec)
            where = f" on CPU {', '.join(map(str, cpus))}" if cpus is not None else ""
            raise LauncherError(f"cannot start {name}{where}: {e} (--cpu-pinning off runs unpinned)") from e
        child = _Child(name, argv, proc, out_path, err_path, [out, err], time.monotonic())
        if old is not None:
            child.restarts = old.restarts + 1
        self.children[name] = child
        _log.info("started %s (pid %d): %s", name, proc.pid, " ".join(argv))
        return child

    def _inherited_fds(self, name: str) -> tuple[int, ...]:
        """Descriptors a child inherits: the plant the direct bus pty's master, the board the radio's."""
        if name == "plant" and self.bus_pty is not None:
            return (self.bus_pty.master_fd,)
        if name == "firmware" and self.radio_pty is not None:
            return (self.radio_pty.master_fd,)
        return ()

    def _wait_started(self, name: str, marker: str, timeout_s: float = 30.0) -> None:
        """Wait until a child printed ``marker`` on stdout (its bus is open), or fail."""
        child = self.children[name]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if marker.encode() in child.stdout_path.read_bytes():
                return
            if child.proc.poll() is not None:
                raise LauncherError(f"{name} exited with {child.proc.returncode} at start: {self.tail(name)}")
            time.sleep(0.02)
        raise LauncherError(f"{name} did not start within {timeout_s:g} s: {self.tail(name)}")

    def _wait_gcs_event(self, event: str, timeout_s: float = 60.0) -> None:
        """Wait until the GCS's run log holds ``event`` (or the GCS exits: then fail)."""
        tail = RunLogTail(self.gcs_dir / RUNLOG_NAME)
        gcs = self.children["gcs"]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(r.get("kind") == "event" and r.get("name") == event for r in tail.read()):
                return
            if gcs.proc.poll() is not None:
                raise LauncherError(f"oat-gcs exited with {gcs.proc.returncode} at start: {self.tail('gcs')}")
            for name in ("firmware", "plant"):
                ch = self.children.get(name)
                if ch is not None and ch.proc.poll() is not None:
                    raise LauncherError(
                        f"{name} exited with {ch.proc.returncode} at start: {self.tail(name)}"
                    )
            time.sleep(0.05)
        raise LauncherError(f"oat-gcs logged no {event!r} event within {timeout_s:g} s: {self.tail('gcs')}")

    def tail(self, name: str, n_chars: int = 600) -> str:
        """The end of a child's stderr (for error messages)."""
        child = self.children.get(name)
        if child is None:
            return ""
        try:
            text = child.stderr_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        return text[-n_chars:].strip()

    def pid(self, name: str) -> int:
        """The pid of a running child."""
        return self.children[name].proc.pid

    def poll(self) -> dict[str, int | None]:
        """Exit code of each child (None: running)."""
        return {n: c.proc.poll() for n, c in self.children.items()}

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to a child's process group (tests: a crash, a kill -9)."""
        child = self.children[name]
        with contextlib.suppress(ProcessLookupError):
            os.killpg(child.proc.pid, sig)
        child.killed = True

    def restart(self, name: str, down_s: float = 0.0, sig: int = signal.SIGTERM) -> None:
        """Stop a child (``sig``, then SIGKILL after the grace period), wait ``down_s``, start it again."""
        self._terminate(self.children[name], sig)
        time.sleep(down_s)
        self._spawn(name)

    def wait(
        self,
        progress: Callable[[Progress], None] | None = None,
        poll_s: float = 0.2,
    ) -> int:
        """Wait for the GCS to exit; return its exit code.

        Raises :class:`LauncherError` when the plant or the board dies first, or when
        the wall-clock timeout (default: 3 x the mission duration + 60 s) passes.
        """
        tracker = _ProgressTracker(self.gcs_dir / RUNLOG_NAME)
        timeout_s = self.wall_timeout_s()
        deadline = time.monotonic() + timeout_s
        gcs = self.children["gcs"]
        while True:
            code = gcs.proc.poll()
            if progress is not None:
                progress(tracker.update())
            if code is not None:
                return code
            for name in ("plant", "firmware"):
                child = self.children[name]
                rc = child.proc.poll()
                if rc is not None and not child.killed:
                    raise LauncherError(f"{name} exited with {rc} during the run: {self.tail(name)}")
            for modem in (self.radio, self.bus):
                if modem is not None:
                    modem.check()
            if time.monotonic() > deadline:
                raise LauncherError(f"the run did not end within {timeout_s:g} s of wall clock")
            time.sleep(poll_s)

    def _terminate(self, child: _Child, sig: int = signal.SIGTERM) -> None:
        if child.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(child.proc.pid, sig)
            try:
                child.proc.wait(self.config.grace_s)
            except subprocess.TimeoutExpired:
                _log.warning("%s did not stop within %.1f s of %s: SIGKILL", child.name, self.config.grace_s,
                             signal.Signals(sig).name)  # fmt: skip
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(child.proc.pid, signal.SIGKILL)
                child.killed = True
                child.proc.wait()
        # Any grandchild left in the group goes too.
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(child.proc.pid, signal.SIGKILL)
        child.returncode = child.proc.returncode
        for f in child.files:
            f.close()

    def stop(self) -> None:
        """SIGTERM every child still running (GCS, board, plant), SIGKILL after the grace; stop the links."""
        if self._stopped:
            return
        self._stopped = True
        for name in ("gcs", "firmware", "plant"):
            child = self.children.get(name)
            if child is not None:
                self._terminate(child)
        for modem in (self.radio, self.bus):
            if modem is not None:
                modem.stop()
        for pair in (self.bus_pty, self.radio_pty):
            if pair is not None:
                pair.stop()
        self.stopped_wall_s = time.monotonic()

    # ------------------------------------------------------------ results

    def link_stats(self) -> dict[str, Any]:
        """Per-direction byte counters of both null-modems (``gcs_to_board`` ...)."""
        out: dict[str, Any] = {}
        if self.radio is not None:
            s = self.radio.stats()
            out["radio"] = {"gcs_to_board": asdict(s["a_to_b"]), "board_to_gcs": asdict(s["b_to_a"]),
                            "impairments": asdict(self.config.radio_impairments()),
                            "impaired_direction": self.config.impaired_direction}  # fmt: skip
        if self.bus is not None:
            s = self.bus.stats()
            out["bus"] = {"board_to_plant": asdict(s["a_to_b"]), "plant_to_board": asdict(s["b_to_a"])}
        elif self.bus_pty is not None:  # no relay to count bytes: the plant's own counters (plant_stats)
            out["bus"] = {"direct_pty": self._bus_paths[0] if self._bus_paths else None}
        if self.radio is None and self.radio_pty is not None:
            out["radio"] = {"direct_pty": self._radio_paths[0] if self._radio_paths else None,
                            "impairments": asdict(self.config.radio_impairments())}  # fmt: skip
        return out

    def plant_stats(self) -> dict[str, Any] | None:
        """The plant's final statistics (its ``--json`` line), None when it did not print them."""
        child = self.children.get("plant")
        if child is None:
            return None
        for line in reversed(child.stdout_path.read_text(encoding="utf-8", errors="replace").splitlines()):
            with contextlib.suppress(json.JSONDecodeError):
                data = json.loads(line)
                if isinstance(data, dict):
                    return data
        return None

    def gcs_summary(self) -> dict[str, Any]:
        """The GCS's own ``summary.json`` (empty when it wrote none)."""
        path = self.gcs_dir / "summary.json"
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            return {}
        return data if isinstance(data, dict) else {}


def _mission_duration(mission: str) -> float:
    from protocol.scenario import load_scenario

    return float(load_scenario(mission).duration_s)


# ---------------------------------------------------------------- truth and alignment


# ---------------------------------------------------------------- one run


def _plot(python: str, run_dir: Path, out_dir: Path) -> list[str]:
    """``oat-telemetry plot`` on the GCS's run directory, as a process (the launcher imports no
    ground-station code); its chatter goes to the log, not stdout."""
    argv = [python, "-m", "groundstation.telemetry_cli", "plot", str(run_dir), "--out", str(out_dir)]
    try:
        done = subprocess.run(argv, capture_output=True, text=True, timeout=300, check=False)
    except subprocess.TimeoutExpired as err:
        raise LauncherError(f"oat-telemetry plot took longer than {err.timeout:g} s") from err
    _log.info(
        "oat-telemetry plot (exit %d): %s %s", done.returncode, done.stdout.strip(), done.stderr.strip()
    )
    if done.returncode != 0:
        tail = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise LauncherError(f"oat-telemetry plot exited {done.returncode}: {tail}")
    return sorted(str(p) for p in out_dir.glob("*.png"))


def _json_clean(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, Mapping):
        return {str(k): _json_clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_clean(v) for v in x]
    if isinstance(x, np.floating | np.integer):
        return _json_clean(x.item())
    return x


def summarise(system: SplitSystem, gcs_code: int | None, error: str | None) -> dict[str, Any]:
    """The run's summary: tracking error (truth and estimate), times, links, exit codes."""
    c = system.config
    gcs = system.gcs_summary()
    plant = system.plant_stats() or {}
    start, end = system.started_wall_s, system.stopped_wall_s
    wall_s = (end - start) if start is not None and end is not None else math.nan
    sim_s = float(plant.get("plant_time_s", math.nan))
    summary: dict[str, Any] = {
        "mission": c.mission,
        "controller": c.controller,
        "mode": "lockstep" if c.lockstep else "realtime",
        "seed": c.seed,
        "log_dir": str(system.log_dir),
        "gcs_run_dir": str(system.gcs_dir),
        "wall_s": wall_s,
        "sim_s": sim_s,
        "realtime_factor": sim_s / wall_s if wall_s and wall_s > 0 else math.nan,
        "exit_codes": {n: ch.returncode for n, ch in system.children.items()},
        "pids": {n: ch.proc.pid for n, ch in system.children.items()},
        "restarts": {n: ch.restarts for n, ch in system.children.items()},
        "gcs_exit_code": gcs_code,
        "gcs_reason": gcs.get("reason"),
        "error": error,
        # the CPUs each child was given (None: unpinned: real time, --cpu-pinning off, or one CPU)
        "cpu_pinning": {n: list(cpus) for n, cpus in system.cpu_plan.items()} if system.cpu_plan else None,
        "cpu_pinning_mode": c.cpu_pinning,
    }
    durations = gcs.get("durations") or {}
    summary["mission_sim_s"] = durations.get("run_s")
    runlog = system.gcs_dir / RUNLOG_NAME
    walls = [r["wall_s"] for r in RunLogTail(runlog).read()
             if r.get("kind") == "event" and r.get("name") in ("mission_start", "run_end")]  # fmt: skip
    mission_wall = (walls[-1] - walls[0]) if len(walls) >= 2 else math.nan
    summary["mission_wall_s"] = mission_wall
    ms = summary["mission_sim_s"]
    summary["mission_realtime_factor"] = ms / mission_wall if ms and mission_wall > 0 else math.nan
    summary["rmse_estimate"] = gcs.get("rmse")
    summary["rmse"] = None
    from hil.evaluation import lockstep_offset_s, read_truth, truth_metrics

    try:
        truth = read_truth(system.truth_path)
        tm = truth_metrics(truth, runlog, c.mission, lockstep_offset_s(runlog) if c.lockstep else None)
        summary["rmse"] = tm["rmse"]
        summary["truth"] = tm
    except (LauncherError, OSError, ValueError, KeyError) as err:
        summary["truth_error"] = str(err)
    link = system.link_stats()
    link["gcs_codec"] = gcs.get("link_reported") or {}
    link["gcs_tlog"] = gcs.get("link") or {}
    summary["link"] = link
    summary["plant"] = {k: plant.get(k) for k in ("plant_steps", "lockstep_steps", "commands_applied",
                                                   "late_events", "max_lateness_s", "published",
                                                   "speculation")}  # fmt: skip
    summary["overruns"] = gcs.get("overruns")
    summary["skipped_ticks"] = gcs.get("skipped_ticks")
    cleaned: dict[str, Any] = _json_clean(summary)
    return cleaned


def _prctl() -> Callable[..., int] | None:
    """libc's ``prctl`` (Linux), looked up once here: the child between fork and exec must not load it."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        return cast("Callable[..., int]", ctypes.CDLL(None, use_errno=True).prctl)
    except (OSError, AttributeError):
        return None


_PRCTL = _prctl()
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _child_setup(launcher_pid: int, cpus: tuple[int, ...] | None) -> Callable[[], None] | None:
    """The child's ``preexec_fn``: :func:`_end_with_launcher`'s, then its CPUs (``cpus``, when pinned).

    Set before exec, so every thread the child starts inherits them."""
    end = _end_with_launcher(launcher_pid)
    if cpus is None:
        return end
    wanted = set(cpus)

    def preexec() -> None:  # (in the child, between fork and exec)
        if end is not None:
            end()
        os.sched_setaffinity(0, wanted)

    return preexec


def _end_with_launcher(launcher_pid: int) -> Callable[[], None] | None:
    """A ``preexec_fn`` that has the child sent SIGTERM when the launcher dies (Linux ``PR_SET_PDEATHSIG``).

    The children run in their own sessions (a Ctrl-C reaches only the launcher, which stops them in
    order), so a launcher killed outright (SIGKILL, the OOM killer, a benchmark's SIGTERM before its
    handler was in) used to leave all three running: the board and the plant went on for ever.
    The signal is SIGTERM, which each command handles (the board sends neutral, the plant writes its
    logs). A launcher already gone by the time the child runs this ends the child before exec. (Linux
    sends it when the *thread* that started the child ends: start the system from a thread that
    outlives it, as the commands and the tests do, the main one.)
    """
    prctl = _PRCTL
    if prctl is None:
        return None

    def preexec() -> None:  # (in the child, between fork and exec: no locks, no imports)
        # the launcher's own SIGTERM handler is still in place until exec: the default action, so a
        # signal arriving before exec ends the child instead of running (or losing) that handler
        with contextlib.suppress(ValueError):  # (not the main thread: Python refuses; exec resets it anyway)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
        prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        if os.getppid() != launcher_pid:
            os._exit(1)

    return preexec


def check_log_dir(log_dir: Path) -> None:
    """Refuse a log directory that already holds a run (raises LauncherError).

    The plant and the board would overwrite their files, oat-gcs refuses its used run directory
    (exit 2), and the summary would then be read from the old run's files: a new run silently
    reported as the old one's figures, and the old run's summary overwritten.
    """
    # What a run leaves (its summary, the truth, the GCS's capture and summary, the plots); the
    # processes' stdout/stderr, board.parm and the signing key are rewritten by every run.
    d = nearest_existing(log_dir)
    if d is not None and not d.is_dir():
        where = "exists" if d == log_dir else f"is below {d}, which exists"
        raise LauncherError(f"{log_dir}: {where} and is not a directory; choose another --log-dir")
    names = (SUMMARY_NAME, TRUTH_NAME, f"{GCS_RUN_SUBDIR}/{RUNLOG_NAME}", f"{GCS_RUN_SUBDIR}/{TLOG_NAME}",
             f"{GCS_RUN_SUBDIR}/{SUMMARY_NAME}", "plots")  # fmt: skip
    used = [n for n in names if (log_dir / n).exists()]
    if used:
        raise LauncherError(
            f"{log_dir}: already holds a run ({', '.join(used)}); choose another --log-dir (or remove it)"
        )


def check_run_inputs(config: UpConfig) -> None:
    """What ``run_up`` refuses before it starts anything: a used log directory, an unreadable mission.

    The mission is read here, not first by oat-gcs once the processes run (ScenarioError: the field
    and the reason); the ground station's own parse of the file stays the full check.
    """
    check_log_dir(Path(config.log_dir))
    load_scenario(config.mission)


def run_up(
    config: UpConfig,
    progress: Callable[[Progress], None] | None = None,
    on_started: Callable[[SplitSystem], None] | None = None,
) -> dict[str, Any]:
    """One whole run of the split system; returns the summary (also written to ``summary.json``).

    ``on_started`` is called once everything runs (tests use it to inject faults). A log directory
    that already holds a run (LauncherError) or a mission that cannot be read (ScenarioError) is
    refused before anything starts, nothing written.
    """
    check_run_inputs(config)
    system = SplitSystem(config)
    gcs_code: int | None = None
    error: str | None = None
    try:
        system.start()
        if on_started is not None:
            on_started(system)
        gcs_code = system.wait(progress)
    except LauncherError as err:
        error = str(err)
        _log.error("%s", err)
    except KeyboardInterrupt:
        error = "interrupted"
    finally:
        system.stop()
    summary = summarise(system, gcs_code, error)
    if config.plot and (system.gcs_dir / RUNLOG_NAME).exists():
        try:
            summary["plots"] = _plot(config.python, system.gcs_dir, system.log_dir / "plots")
        except (OatError, OSError, ValueError) as err:
            summary["plot_error"] = str(err)
    summary["tlog"] = str(system.gcs_dir / TLOG_NAME)
    path = Path(config.log_dir) / SUMMARY_NAME
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return summary


def with_overrides(config: UpConfig, **changes: Any) -> UpConfig:
    """A copy of ``config`` with ``changes`` (tests and the benchmark)."""
    return replace(config, **changes)
