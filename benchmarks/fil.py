"""Firmware-in-the-loop figures of the split system (issue 6): ``python -m benchmarks.fil --json``.

1. Lockstep real-time factor: the depth-orientation mission (40 s) through the three
   processes in lockstep over pty links at 115200 baud without pacing; the baseline,
   measured in the same run, is the offline runner (``hil.runner.run_mission``: plant,
   controller and allocation in one process, no wire), timed before each run. Target >= 10x
   real time, judged on the median of ``--repeats`` runs (default 3; every run is printed). Where the
   wall time goes: the GCS's own time per control step (from its .tlog: SCALED_IMU read ->
   setpoint written) summed over the mission, and the same lockstep
   without a GCS (plant and board processes only, the board never armed: every step
   answered at once), the floor of the plant, the board and the bus wire. The links are
   what ``oat-hil up`` makes in lockstep: pty pairs used directly (``hil.vlink.DirectPty``);
   ``relayed_links`` is the same run and floor with both links through vlink relays (the
   set-up before), measured in the same session, with the ratio ``direct_over_relayed``.
2. Real-time loop latency at 57600 baud with pacing: from a sensor sample leaving the
   plant to the PWM answering it arriving back, median and p99, against the link's
   floor (the serialisation time of the SCALED_IMU that carried the sample up and the
   OAT_VECTOR_SETPOINT that answered it down, at that baud, 10 bits a byte). Target:
   median <= 1.5x the floor.

For (2) the benchmark puts a tap in the middle of both links (the radio paced once, on
the GCS side; the bus unpaced), timestamps on one clock what passes, and chains
``RawIMU`` (plant -> board, first frame) -> ``SCALED_IMU`` (board -> GCS; the last
RawIMU before it is the sample it carries) -> ``OAT_VECTOR_SETPOINT`` (GCS -> board,
``time_usec`` = the SCALED_IMU's board time) -> the first ``ArrayCommand`` (board ->
plant, last frame) after that setpoint reached the board.
"""

from __future__ import annotations

import argparse
import json
import os
import selectors
import struct
import sys
import tempfile
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import numpy as np

from hil.launcher import SplitSystem, UpConfig, cpu_plan, run_up, usable_cpus
from hil.vlink import DirectPty, Impairments, VirtualNullModem

# DroneCAN data type ids (uavcan DSDL defaults): uavcan.equipment.ahrs.RawIMU = 1003,
# uavcan.equipment.actuator.ArrayCommand = 1010.
RAW_IMU_DTID = 1003
ARRAY_COMMAND_DTID = 1010
BITS_PER_BYTE = 10  # 8N1


@dataclass
class _Side:
    """One direction through the tap: bytes in, a parser, timestamped events out."""

    name: str
    src: int
    dst: int
    kind: str  # "mavlink" or "can"
    buf: bytearray = field(default_factory=bytearray)
    pending: bytearray = field(default_factory=bytearray)
    events: list[tuple[float, str, Any]] = field(default_factory=list)
    mav: Any = None


class Tap:
    """Relays bytes between pairs of serial devices (no pacing) and timestamps the messages passing.

    Written by hand because a timestamp per message on one clock, both links together,
    is what the measurement needs; the relays in :mod:`hil.vlink` do not expose it.
    """

    def __init__(self, radio: tuple[str, str], bus: tuple[str, str]) -> None:
        from protocol.generated import oat

        self._fds: list[int] = []
        fds = [self._open(p) for p in (*radio, *bus)]
        gcs, board_r, board_b, plant = fds
        self.sides = [
            _Side("gcs_to_board", gcs, board_r, "mavlink", mav=oat.MAVLink(None)),
            _Side("board_to_gcs", board_r, gcs, "mavlink", mav=oat.MAVLink(None)),
            _Side("board_to_plant", board_b, plant, "can"),
            _Side("plant_to_board", plant, board_b, "can"),
        ]
        for side in self.sides:
            if side.mav is not None:
                side.mav.robust_parsing = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fil-tap", daemon=True)

    def _open(self, path: str) -> int:
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(fd)
        self._fds.append(fd)
        return fd

    def start(self) -> Tap:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for fd in self._fds:
            os.close(fd)

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        for each in self.sides:
            sel.register(each.src, selectors.EVENT_READ, each)
        while not self._stop.is_set():
            for key, _ in sel.select(0.05):
                side: _Side = key.data
                try:
                    data = os.read(side.src, 4096)
                except (BlockingIOError, OSError):
                    continue
                t = time.monotonic()
                side.pending += data
                self._flush(side)
                self._parse(side, data, t)
            for side in self.sides:
                if side.pending:
                    self._flush(side)

    @staticmethod
    def _flush(side: _Side) -> None:
        try:
            n = os.write(side.dst, side.pending)
        except (BlockingIOError, OSError):
            return
        del side.pending[:n]

    @staticmethod
    def _parse(side: _Side, data: bytes, t: float) -> None:
        if side.kind == "mavlink":
            for msg in side.mav.parse_buffer(data) or ():
                side.events.append((t, msg.get_type(), msg))
            return
        side.buf += data
        buf = side.buf
        while True:  # python-can serial framing: AA, 4 B timestamp, DLC, 4 B id, data, BB
            start = buf.find(b"\xaa")
            if start < 0:
                buf.clear()
                return
            del buf[:start]
            if len(buf) < 10:
                return
            dlc = buf[5]
            end = 10 + dlc
            if dlc > 8 or len(buf) < end + 1:
                if dlc > 8:
                    del buf[:1]
                    continue
                return
            if buf[end] != 0xBB:
                del buf[:1]
                continue
            (arb,) = struct.unpack_from("<I", buf, 6)
            payload = bytes(buf[10:end])
            del buf[: end + 1]
            if not payload:
                continue
            dtid = (arb >> 8) & 0xFFFF
            tail = payload[-1]
            side.events.append((t, "can", (dtid, bool(tail & 0x80), bool(tail & 0x40), tail & 0x1F)))


def _latency(tap: Tap, baud: int) -> dict[str, Any]:
    """Chain the tap's events into sample -> PWM latencies (s)."""
    by = {s.name: s.events for s in tap.sides}
    raw_t = np.array([t for t, k, v in by["plant_to_board"] if k == "can" and v[0] == RAW_IMU_DTID and v[1]])
    ac_t = np.array(
        [t for t, k, v in by["board_to_plant"] if k == "can" and v[0] == ARRAY_COMMAND_DTID and v[2]]
    )
    imus = [(t, m) for t, k, m in by["board_to_gcs"] if k == "SCALED_IMU"]
    imu_ms = np.array([m.time_boot_ms for _, m in imus], dtype=np.int64)
    sps = [(t, m) for t, k, m in by["gcs_to_board"] if k == "OAT_VECTOR_SETPOINT"]
    lat, parts = [], []
    up_len = down_len = 0
    for t_sp, sp in sps:
        ms = round(sp.time_usec / 1000.0)
        i = int(np.searchsorted(imu_ms, ms))
        # the GCS maps board time to its own clock and back (ClockMapper): within a few ms
        near = sorted((abs(int(imu_ms[j]) - ms), j) for j in (i - 1, i) if 0 <= j < len(imus))
        cand = [j for d, j in near if d <= 3]
        if not cand:
            continue
        t_imu, imu = imus[cand[0]]
        r = int(np.searchsorted(raw_t, t_imu)) - 1
        a = int(np.searchsorted(ac_t, t_sp))
        if r < 0 or a >= len(ac_t):
            continue
        lat.append(ac_t[a] - raw_t[r])
        parts.append((t_imu - raw_t[r], t_sp - t_imu, ac_t[a] - t_sp))
        up_len, down_len = len(imu.get_msgbuf()), len(sp.get_msgbuf())
    if not lat:
        return {"n": 0}
    arr = np.array(lat)
    floor_s = (up_len + down_len) * BITS_PER_BYTE / baud
    p = np.array(parts)
    return {
        "n": int(arr.size),
        "median_ms": float(np.median(arr) * 1e3),
        "p99_ms": float(np.percentile(arr, 99) * 1e3),
        "floor_ms": floor_s * 1e3,
        "floor_bytes": {"scaled_imu_up": up_len, "setpoint_down": down_len},
        "median_over_floor": float(np.median(arr) / floor_s),
        "target_median_over_floor": 1.5,
        "target_met": bool(np.median(arr) <= 1.5 * floor_s),
        "median_parts_ms": {
            "plant_sample_to_scaled_imu_sent": float(np.median(p[:, 0]) * 1e3),
            "scaled_imu_to_setpoint_back": float(np.median(p[:, 1]) * 1e3),
            "setpoint_to_pwm_at_plant": float(np.median(p[:, 2]) * 1e3),
        },
    }


def realtime_latency(duration_s: float, baud: int, work: Path) -> dict[str, Any]:
    """One real-time run of depth-orientation through the tap; the latency figures."""
    radio_gcs = VirtualNullModem(Impairments(baud=baud)).start()  # paced once, on the GCS side
    radio_board = VirtualNullModem(Impairments(baud=0)).start()
    bus_board = VirtualNullModem(Impairments(baud=0)).start()
    bus_plant = VirtualNullModem(Impairments(baud=0)).start()
    tap = Tap((radio_gcs.path_b, radio_board.path_a), (bus_board.path_b, bus_plant.path_a)).start()
    config = UpConfig(log_dir=work / "realtime", mission="depth-orientation", duration_s=duration_s,
                      baud=baud, plot=False, timeout_s=duration_s * 3 + 90)  # fmt: skip
    system = SplitSystem(config, radio_paths=(radio_gcs.path_a, radio_board.path_b),
                         bus_paths=(bus_board.path_a, bus_plant.path_b))  # fmt: skip
    try:
        system.start()
        code = system.wait()
    finally:
        system.stop()
        tap.stop()
        for m in (radio_gcs, radio_board, bus_board, bus_plant):
            m.stop()
    out = _latency(tap, baud)
    out["gcs_exit_code"] = code
    out["baud"] = baud
    out["mission_s"] = duration_s
    return out


def _gcs_time(run_dir: str | None) -> dict[str, Any]:
    """The GCS's own time per control step, from its .tlog: SCALED_IMU read -> setpoint written.

    The .tlog stamps every packet both ways (8-byte big-endian us before each, DESIGN
    section 8) on the GCS's clock; a setpoint answers the SCALED_IMU whose ``time_boot_ms``
    is its ``time_usec`` (lockstep: the plant time of the sample). The run log's own
    ``rx_to_tx_us`` is not recorded in lockstep.
    """
    from protocol.generated import oat

    if run_dir is None:
        return {}
    try:
        data = (Path(run_dir) / "telemetry.tlog").read_bytes()
    except OSError:
        return {}
    mav = oat.MAVLink(None)
    mav.robust_parsing = True
    imu_rx: dict[int, float] = {}
    answers: list[float] = []
    pos = 0
    while pos + 8 < len(data):
        t_s = int.from_bytes(data[pos : pos + 8], "big") / 1e6
        start = pos + 8
        if data[start] == 0xFD:  # MAVLink 2: 10-byte header + payload + CRC (+ 13-byte signature)
            size = 12 + data[start + 1] + (13 if data[start + 2] & 0x01 else 0)
        else:  # MAVLink 1
            size = 8 + data[start + 1]
        packet = data[start : start + size]
        pos = start + size
        for msg in mav.parse_buffer(packet) or ():
            kind = msg.get_type()
            if kind == "SCALED_IMU" and msg.get_srcSystem() != 255:
                imu_rx.setdefault(int(getattr(msg, "time_boot_ms")), t_s)  # noqa: B009 - first arrival
            elif kind == "OAT_VECTOR_SETPOINT":
                t_rx = imu_rx.get(round(getattr(msg, "time_usec") / 1000))  # noqa: B009 - no static fields
                if t_rx is not None:
                    answers.append(t_s - t_rx)
    if not answers:
        return {}
    arr = np.array(answers)
    return {
        "control_steps": int(arr.size),
        "imu_to_setpoint_median_ms": float(np.median(arr) * 1e3),
        "imu_to_setpoint_p99_ms": float(np.percentile(arr, 99) * 1e3),
        "imu_to_setpoint_total_s": float(arr.sum()),
    }


def lockstep_floor(duration_s: float, work: Path, relay: bool = False) -> dict[str, Any]:
    """Plant and board in lockstep over a pty bus, no GCS: wall time per IMU step.

    The bus as ``oat-hil up`` makes it (one pty pair used directly: the plant on the master it
    inherits, the board on the slave) or, with ``relay``, through a vlink relay (two pairs). Each
    on the CPU ``oat-hil up`` gives it in lockstep (``hil.launcher.cpu_plan``), when it pins.
    """
    import subprocess

    plan = cpu_plan(True, "auto", usable_cpus())

    def pin(name: str) -> Callable[[], None]:
        def preexec() -> None:  # (in the child, before exec)
            if plan is not None:
                os.sched_setaffinity(0, set(plan[name]))

        return preexec

    direct = None if relay else DirectPty().start()
    bus = VirtualNullModem(Impairments(baud=0)).start() if relay else None
    radio = VirtualNullModem(Impairments(baud=0)).start()  # the board's link; nobody on the GCS end
    if direct is not None:
        fds: tuple[int, ...] = (direct.master_fd,)
        plant_can, board_can = f"serial:fd:{direct.master_fd}", f"serial:{direct.path}"
    else:
        assert bus is not None
        plant_can, board_can, fds = f"serial:{bus.path_a}", f"serial:{bus.path_b}", ()
    truth = work / ("floor-truth-relay.jsonl" if relay else "floor-truth.jsonl")
    env = dict(os.environ, MAVLINK20="1")
    plant = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "plant", "--can", plant_can, "--lockstep",
         "--duration", str(duration_s), "--log", str(truth), "--json"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, pass_fds=fds, preexec_fn=pin("plant"),
    )  # fmt: skip
    board = subprocess.Popen(
        [sys.executable, "-m", "firmware_sim.cli", "--link", radio.path_b, "--baud", "115200",
         "--can", board_can, "--lockstep", "--lockstep-no-hold", "--no-signing"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, preexec_fn=pin("firmware"),
    )  # fmt: skip
    n_steps = round(duration_s * 100)
    first, last = n_steps // 10, n_steps - n_steps // 10  # leave out start-up and the end
    marks: dict[int, float] = {}
    n, pos = 0, 0
    try:
        deadline = time.monotonic() + duration_s * 20 + 60
        while plant.poll() is None and time.monotonic() < deadline:
            # only what was appended: re-reading the whole growing log every 2 ms took a
            # noticeable share of a core from the processes being timed
            try:
                with truth.open("rb") as f:
                    f.seek(pos)
                    chunk = f.read()
            except FileNotFoundError:
                chunk = b""
            pos += len(chunk)
            n += chunk.count(b"\n")
            t = time.monotonic()
            for mark in (first, last):
                if n >= mark and mark not in marks:
                    marks[mark] = t
            time.sleep(0.002)
    finally:
        for proc in (plant, board):
            if proc.poll() is None:
                proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
        for link in (bus, direct, radio):
            if link is not None:
                link.stop()
    if first not in marks or last not in marks:
        return {"error": "the plant did not get through the run", "plant_exit_code": plant.returncode}
    wall = marks[last] - marks[first]
    steps = last - first
    return {
        "imu_steps_timed": steps,
        "wall_s": wall,
        "ms_per_imu_step": wall / steps * 1e3,
        "realtime_factor": steps * 0.01 / wall,
        "cpus": {n: list(plan[n]) for n in ("plant", "firmware")} if plan is not None else None,
    }


class _ChildCpu:
    """CPU seconds of the plant, the board and the GCS, by role, sampled from /proc while they run (Linux).

    The launcher hands over its children (``run_up``'s ``on_started``); only their own
    ``/proc/PID/stat`` files are read, every 0.1 s (a scan of all of /proc took ~4 ms, 4 % of a
    core taken from the processes being timed); a child's last sample before it exits is its
    total (to within the sampling).
    """

    def __init__(self) -> None:
        self.cpu_s: dict[str, float] = {}
        self._pids: dict[str, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fil-cpu", daemon=True)
        self._tick = os.sysconf("SC_CLK_TCK")

    def __enter__(self) -> _ChildCpu:
        self._self0 = time.process_time()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)
        # this process: the launcher (and vlink relay threads when links are relayed), the sampler
        self.cpu_s["launcher_and_relays"] = time.process_time() - self._self0

    def watch(self, system: SplitSystem) -> None:
        """Sample these children (``run_up``'s ``on_started`` hook)."""
        roles = {"plant": "plant", "firmware": "board", "gcs": "gcs"}
        self._pids = {roles[name]: child.proc.pid for name, child in system.children.items() if name in roles}

    def _run(self) -> None:
        while not self._stop.wait(0.1):
            for role, pid in list(self._pids.items()):
                try:
                    stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                except (OSError, IndexError):
                    continue
                self.cpu_s[role] = (int(stat[11]) + int(stat[12])) / self._tick


def lockstep_rtf(
    duration_s: float,
    work: Path,
    compare_relays: bool = True,
    compare_pinning: bool = True,
    repeats: int = 3,
) -> dict[str, Any]:
    """The split system in lockstep (115200 baud, no pacing) against the offline runner.

    The pinned run (``oat-hil up``'s own plan) is repeated ``repeats`` times; the figure and the
    target are the median run's. Why: on the shared 2-core machines of docs/hil.md the same code
    read 7.98-14.53x in 19 single runs within 15 minutes, so one run says which minute it was.
    ``compare_pinning``: each repeat also runs with ``cpu_pinning="off"`` (the scheduler's choice),
    the two in alternating order (pinned first in even repeats), so an order effect falls on both.
    ``compare_relays``: the same run once more with both links through vlink relays (as before
    the direct pty pairs), and the floor likewise, for the ratio of the two in the same session.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    runs: list[dict[str, Any]] = []
    unpinned: list[dict[str, Any]] = []
    for i in range(repeats):
        order = ("pinned", "unpinned") if i % 2 == 0 else ("unpinned", "pinned")
        for variant in order:
            if variant == "pinned":
                runs.append(_pinned_run(duration_s, work / f"pinned-{i}", i))
            elif compare_pinning:
                summary, figures = _lockstep_variant(duration_s, work, f"unpinned-{i}", cpu_pinning="off")
                figures["repeat"] = i
                figures["rmse_truth"] = summary.get("rmse")
                unpinned.append(figures)
    median = _median_run(runs)
    rtf = median.get("mission_realtime_factor")
    rtfs = [r.get("mission_realtime_factor") for r in runs]
    rmses = [r.get("rmse_truth") for r in runs]
    out: dict[str, Any] = {
        "mission_s": duration_s,
        "repeats": repeats,
        # the median run's figures (the target is judged on it); every run's in "runs"
        "median_run": median.get("repeat"),
        "error": median.get("error"),
        "gcs_exit_code": median.get("gcs_exit_code"),
        "exit_codes": median.get("exit_codes"),
        "mission_wall_s": median.get("mission_wall_s"),
        "mission_realtime_factor": rtf,
        "mission_realtime_factor_range": _range(rtfs),
        "runs_meeting_target": sum(1 for x in rtfs if x is not None and x >= 10.0),
        "whole_run_wall_s": median.get("whole_run_wall_s"),
        "whole_run_realtime_factor": median.get("whole_run_realtime_factor"),
        "target_realtime_factor": 10.0,
        "target_met": bool(rtf is not None and rtf >= 10.0),
        "baseline_offline_wall_s": median.get("baseline_offline_wall_s"),
        "baseline_offline_realtime_factor": median.get("baseline_offline_realtime_factor"),
        "split_over_offline": median.get("split_over_offline"),
        "ms_per_imu_step": median.get("ms_per_imu_step"),
        "gcs_time": median.get("gcs_time"),
        "cpu_pinning": median.get("cpu_pinning"),
        "cpu_s_by_process": median.get("cpu_s_by_process"),
        # lockstep is deterministic: every repeat must give the same truth RMSE to the digit
        "same_rmse_every_run": all(r == rmses[0] for r in rmses) if rmses[0] is not None else None,
        "runs": runs,
    }
    if compare_pinning:
        u_rtfs = [u.get("mission_realtime_factor") for u in unpinned]
        u_median = _median_run(unpinned)
        out["unpinned"] = {
            "mission_realtime_factor": u_median.get("mission_realtime_factor"),
            "mission_realtime_factor_range": _range(u_rtfs),
            "pinned_over_unpinned": _ratio(rtf, u_median.get("mission_realtime_factor")),
            # the pair of each repeat, pinned over unpinned (same minute of the machine)
            "pair_ratios": [
                _ratio(r.get("mission_realtime_factor"), u.get("mission_realtime_factor"))
                for r, u in zip(runs, unpinned, strict=True)
            ],
            # where the processes run must not change a digit (None: no truth to compare)
            "same_rmse_as_pinned": (
                all(u.get("rmse_truth") == rmses[0] for u in unpinned) if rmses[0] is not None else None
            ),
            "order": "alternating: pinned first in even repeats, unpinned first in odd ones",
            "runs": unpinned,
        }
    out["without_gcs"] = lockstep_floor(min(duration_s, 20.0), work)
    if compare_relays:
        out.update(_relayed(duration_s, work, rtf))
    out["rmse_truth"] = median.get("rmse_truth")
    out["rmse_offline"] = median.get("rmse_offline")
    # the wire's oat-gcs runs the estimated-state tuning, the offline runner the true-state one
    # (docs/controller.md, "Tuning for the estimated state")
    out["tuning"] = {"wire": "estimated-state", "offline": "true-state"}
    return out


def _pinned_run(duration_s: float, work: Path, repeat: int) -> dict[str, Any]:
    """One pinned lockstep run with the offline baseline timed just before it (the same minute)."""
    from groundstation.missions import load_mission
    from hil.runner import RunOptions, run_mission

    t0 = time.perf_counter()
    offline = run_mission(load_mission("depth-orientation"), RunOptions(duration_s=duration_s))
    offline_wall = time.perf_counter() - t0
    with _ChildCpu() as cpu:
        s = run_up(_lockstep_config(duration_s, work / "lockstep"), on_started=cpu.watch)
    rtf = s.get("mission_realtime_factor")
    offline_rtf = duration_s / offline_wall
    gcs = _gcs_time(s.get("gcs_run_dir"))
    mission_wall = s.get("mission_wall_s")
    if gcs and mission_wall:
        gcs["share_of_mission_wall"] = gcs["imu_to_setpoint_total_s"] / mission_wall
        gcs["rest_of_mission_wall_s"] = mission_wall - gcs["imu_to_setpoint_total_s"]
        gcs["rest_ms_per_imu_step"] = gcs["rest_of_mission_wall_s"] / (duration_s * 100) * 1e3
    return {
        "repeat": repeat,
        "error": s.get("error"),
        "gcs_exit_code": s.get("gcs_exit_code"),
        "exit_codes": s.get("exit_codes"),
        "mission_wall_s": mission_wall,
        "mission_realtime_factor": rtf,
        "whole_run_wall_s": s.get("wall_s"),
        "whole_run_realtime_factor": s.get("realtime_factor"),
        "baseline_offline_wall_s": offline_wall,
        "baseline_offline_realtime_factor": offline_rtf,
        "split_over_offline": (rtf / offline_rtf) if rtf else None,
        "ms_per_imu_step": (mission_wall / (duration_s * 100) * 1e3) if mission_wall else None,
        "gcs_time": gcs,
        "cpu_pinning": s.get("cpu_pinning"),
        # whole processes, start-up and the held first sample included (not only the mission)
        "cpu_s_by_process": {k: round(v, 2) for k, v in cpu.cpu_s.items()},
        "rmse_truth": s.get("rmse"),
        "rmse_offline": offline.metrics.get("rmse"),
    }


def _median_run(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The run with the median real-time factor (the lower middle one of an even count; a failed
    run, with no factor, counts as the slowest)."""
    if not runs:
        return {}
    ranked = sorted(runs, key=lambda r: r.get("mission_realtime_factor") or 0.0)
    return ranked[(len(ranked) - 1) // 2]


def _range(values: list[float | None]) -> list[float | None]:
    """[min, max] of the figures that exist ([None, None] when none does)."""
    got = [v for v in values if v is not None]
    return [min(got), max(got)] if got else [None, None]


def _lockstep_config(duration_s: float, log_dir: Path, **changes: Any) -> UpConfig:
    """The benchmark's lockstep run: depth-orientation over pty links at 115200 baud, unpaced."""
    return UpConfig(log_dir=log_dir, mission="depth-orientation", duration_s=duration_s, lockstep=True,
                    pacing=False, baud=115200, plot=False, timeout_s=duration_s * 20 + 120,
                    **changes)  # fmt: skip


def _lockstep_variant(
    duration_s: float, work: Path, name: str, **changes: Any
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The lockstep run again with ``changes`` to its UpConfig: (its summary, the figures compared)."""
    s = run_up(_lockstep_config(duration_s, work / f"lockstep-{name}", **changes))
    return s, {
        "error": s.get("error"),
        "exit_codes": s.get("exit_codes"),
        "mission_wall_s": s.get("mission_wall_s"),
        "mission_realtime_factor": s.get("mission_realtime_factor"),
        "gcs_time": _gcs_time(s.get("gcs_run_dir")),
    }


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a and b else None


def _relayed(duration_s: float, work: Path, direct_rtf: float | None) -> dict[str, Any]:
    """The lockstep run and the floor with both links relayed (``UpConfig.relay_links``)."""
    _, out = _lockstep_variant(duration_s, work, "relayed", relay_links=True)
    out["direct_over_relayed"] = _ratio(direct_rtf, out["mission_realtime_factor"])
    out["without_gcs"] = lockstep_floor(min(duration_s, 20.0), work, relay=True)
    return {"relayed_links": out}


def main() -> int:
    """Run both figures; print JSON (``--json``) or a short table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true")
    p.add_argument("--lockstep-s", type=float, default=40.0, help="lockstep mission seconds (default 40)")
    p.add_argument("--realtime-s", type=float, default=20.0, help="real-time mission seconds (default 20)")
    p.add_argument("--baud", type=int, default=57600, help="real-time radio baud (default 57600)")
    p.add_argument("--only", choices=("lockstep", "realtime"), default=None, help="run one figure only")
    p.add_argument("--no-relay-comparison", action="store_true",
                   help="skip the lockstep run with relayed links (the baseline of the direct pty pairs)")
    p.add_argument("--no-pinning-comparison", action="store_true",
                   help="skip the lockstep runs with the processes unpinned (the CPU pinning's baseline)")
    p.add_argument("--repeats", type=int, default=3,
                   help="pinned lockstep runs (each with an unpinned one); the figure is the median run's "
                        "(default 3)")
    args = p.parse_args()
    if args.repeats < 1:
        p.error(f"--repeats must be >= 1, got {args.repeats}")
    with tempfile.TemporaryDirectory(prefix="bench-fil-") as tmp:
        work = Path(tmp)
        result: dict[str, Any] = {"load_average": os.getloadavg()}
        if args.only in (None, "lockstep"):
            result["lockstep"] = lockstep_rtf(args.lockstep_s, work, not args.no_relay_comparison,
                                              not args.no_pinning_comparison, args.repeats)
        if args.only in (None, "realtime"):
            result["realtime_latency"] = realtime_latency(args.realtime_s, args.baud, work)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        ls, rt = result.get("lockstep"), result.get("realtime_latency")
        if ls is not None:
            print(f"lockstep RTF {ls['mission_realtime_factor']} (median of {ls['repeats']}, "
                  f"range {ls['mission_realtime_factor_range']}; "
                  f"offline {ls['baseline_offline_realtime_factor']:.1f})")  # fmt: skip
        if rt is not None:
            print(f"latency median {rt.get('median_ms')} ms, p99 {rt.get('p99_ms')} ms, "
                  f"floor {rt.get('floor_ms')} ms")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
