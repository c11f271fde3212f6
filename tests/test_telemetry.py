"""Telemetry capture: .tlog and run-log formats, crash safety, summary, oat-telemetry, status line."""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from groundstation import telemetry
from groundstation.control_types import DOF_NAMES, ControlOutput, VehicleState
from groundstation.status import StatusLine, format_status
from groundstation.telemetry import (
    RUNLOG_NAME,
    SUMMARY_NAME,
    TLOG_NAME,
    RunCapture,
    RunLog,
    TelemetryError,
    TlogWriter,
    _jsonable,
    build_summary,
    frame_info,
    load_summary,
    read_runlog,
    read_tlog,
)
from groundstation.telemetry_cli import main as telemetry_main

BOARD_SYSID = 1
GCS_SYSID = 255


def board_and_gcs(gcs_sysid: int = GCS_SYSID) -> tuple[mavlink.MAVLink, mavlink.MAVLink]:
    return (
        mavlink.MAVLink(None, srcSystem=BOARD_SYSID, srcComponent=1),
        mavlink.MAVLink(None, srcSystem=gcs_sysid, srcComponent=190),
    )


def pack(mav: mavlink.MAVLink, msg: mavlink.MAVLink_message) -> bytes:
    """Pack as ``MAVLink.send`` would, advancing the sequence number (``pack`` alone does not)."""
    raw = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return bytes(raw)


def mavlogdump(path: Path, *extra: str) -> list[str]:
    """Lines that pymavlink's own mavlogdump prints for a tlog (one per message)."""
    out = subprocess.run(
        [sys.executable, "-m", "pymavlink.tools.mavlogdump", "--no-bad-data", *extra, str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "MAVLINK20": "1"},
        check=True,
    )
    return [line for line in out.stdout.splitlines() if line.strip()]


# ---------------------------------------------------------------- .tlog


def test_tlog_roundtrip_and_mavlogdump_reads_it(tmp_path: Path) -> None:
    board, gcs = board_and_gcs()
    path = tmp_path / TLOG_NAME
    written: list[tuple[float, bytes]] = []
    t0 = 1_765_000_000.0
    with TlogWriter(path) as tlog:
        for i in range(50):
            raw = mavlink.MAVLink_heartbeat_message(12, 0, 0, 0, 4, 3).pack(board)
            tlog.write(raw, "rx", wall_s=t0 + 0.1 * i)
            written.append((t0 + 0.1 * i, raw))
            if i % 5 == 0:
                raw = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(gcs)
                tlog.write(raw, "tx", wall_s=t0 + 0.1 * i + 0.01)
                written.append((t0 + 0.1 * i + 0.01, raw))
        assert tlog.counts["rx"]["HEARTBEAT"] == 50 and tlog.counts["tx"]["HEARTBEAT"] == 10
    contents = read_tlog(path)
    assert contents.torn_bytes == 0
    assert [r.raw for r in contents.records] == [raw for _, raw in written]
    np.testing.assert_allclose([r.wall_s for r in contents.records], [t for t, _ in written], atol=1e-6)
    # the format is pymavlink's: mavlogdump reads every packet, with our timestamps
    lines = mavlogdump(path)
    assert len(lines) == len(written)
    assert all("HEARTBEAT" in line for line in lines)


def test_tlog_batch_of_one_read_equals_one_write_per_packet(tmp_path: Path) -> None:
    """``write_many`` (the receive path: one os.write a read) leaves the records ``write`` would."""
    board, _ = board_and_gcs()
    t0 = 1_765_000_000.0
    reads = [
        [pack(board, mavlink.MAVLink_heartbeat_message(12, 0, 0, 0, 4, 3)),
         pack(board, mavlink.MAVLink_scaled_pressure_message(k, 1013.0, 0.0, 2000)),
         pack(board, mavlink.MAVLink_scaled_imu_message(k, 1, 2, -1000, 0, 0, 0, 200, 0, 450))]
        for k in range(20)
    ]  # fmt: skip
    one, many = tmp_path / "one.tlog", tmp_path / "many.tlog"
    with TlogWriter(one) as a, TlogWriter(many) as b:
        for k, frames in enumerate(reads):
            for raw in frames:
                a.write(raw, "rx", wall_s=t0 + 0.05 * k)
            b.write_many(frames, "rx", wall_s=t0 + 0.05 * k)
        b.write_many([], "rx")  # nothing: no record
        assert a.counts == b.counts and a.bytes == b.bytes
        assert b.counts["rx"]["SCALED_IMU"] == 20
        with pytest.raises(TelemetryError):
            b.write_many(reads[0], "up")  # type: ignore[arg-type]
    assert one.read_bytes() == many.read_bytes()
    assert len(read_tlog(many).records) == 60


def test_tlog_timestamps_never_go_backwards(tmp_path: Path) -> None:
    board, _ = board_and_gcs()
    path = tmp_path / TLOG_NAME
    with TlogWriter(path) as tlog:
        for t in (100.0, 99.0, 101.0):
            tlog.write(mavlink.MAVLink_heartbeat_message(12, 0, 0, 0, 4, 3).pack(board), "rx", wall_s=t)
    times = [r.wall_s for r in read_tlog(path).records]
    assert times == sorted(times) and times[0] == 100.0 and times[-1] == 101.0


def test_torn_tlog_tail_is_skipped(tmp_path: Path) -> None:
    board, _ = board_and_gcs()
    path = tmp_path / TLOG_NAME
    with TlogWriter(path) as tlog:
        for i in range(10):
            tlog.write(mavlink.MAVLink_system_time_message(i, i).pack(board), "rx")
    size = path.stat().st_size
    last = 8 + len(read_tlog(path).records[-1].raw)
    with path.open("r+b") as fh:
        fh.truncate(size - 5)  # a crash in the middle of the last record
    contents = read_tlog(path)
    assert len(contents.records) == 9
    assert contents.torn_bytes == last - 5
    assert len(mavlogdump(path)) == 9


def test_frame_info_reads_v1_v2_and_signed_headers() -> None:
    board, _ = board_and_gcs()
    raw = mavlink.MAVLink_heartbeat_message(12, 0, 0, 0, 4, 3).pack(board)
    info = frame_info(raw)
    assert info is not None and info.length == len(raw) and info.msg_id == 0 and info.sysid == BOARD_SYSID
    signer = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.link_id = 1
    signer.signing.sign_outgoing = True
    signed = mavlink.MAVLink_heartbeat_message(12, 0, 0, 0, 4, 3).pack(signer)
    sinfo = frame_info(signed)
    assert sinfo is not None and sinfo.signed and sinfo.length == len(signed) == len(raw) + 13
    v1 = bytes([0xFE, 9, 3, 7, 1, 0]) + bytes(9) + b"\x00\x00"
    v1info = frame_info(v1)
    assert v1info is not None and v1info.length == len(v1) and v1info.seq == 3
    assert frame_info(b"\x00" * 20) is None
    with pytest.raises(TelemetryError):
        TlogWriter(Path("/proc/definitely/not/here.tlog"))


# ---------------------------------------------------------------- run log


def test_runlog_records_and_readers(tmp_path: Path) -> None:
    path = tmp_path / RUNLOG_NAME
    state = VehicleState(1.5, np.array([1.0, 2.0, 0.5, 0.0, math.nan, 0.1]), np.zeros(6))
    with RunLog(path, clock=lambda: 42.0) as log:
        log.reference(1.5, np.ones(6), dofs=[2, 5])
        log.estimate(state, nis={"fix": 2.9})
        log.control(1.5, ControlOutput(np.arange(6.0), {"theta_tilde_norm": 0.3}), solve_time_us=55.0)
        log.control(2.0, ControlOutput(np.zeros(6), {"solve_time_us": 7.0, "wrench": 1.0, "t_s": 9.0}))
        log.allocation(1.5, [1, 2, 3, 4], np.zeros(4), solve_time_us=20)
        log.link(1.5, rx_packets=10, lost=np.int64(1))
        log.event(1.5, "armed")
        with pytest.raises(TelemetryError, match="kind"):
            log.record("truth", 1.0)
        with pytest.raises(TelemetryError, match="reserved"):
            log.record("event", 1.0, wall_s=3.0)
    contents = read_runlog(path)
    assert not contents.torn and contents.corrupt == 0
    assert [r["kind"] for r in contents.records] == [
        "reference",
        "estimate",
        "control",
        "control",
        "allocation",
        "link",
        "event",
    ]
    est = contents.of_kind("estimate")[0]
    assert est["eta"][4] is None  # NaN is logged as null: strict JSON on every line
    assert est["nis"] == {"fix": 2.9} and est["wall_s"] == 42.0
    control = contents.of_kind("control")[0]
    assert control["wrench"] == [0, 1, 2, 3, 4, 5] and control["theta_tilde_norm"] == 0.3
    # internals never clash with the record's own fields
    clash = contents.of_kind("control")[1]
    assert clash["solve_time_us"] == 7.0 and clash["t_s"] == 2.0 and clash["wrench"] == [0] * 6
    assert clash["internal_wrench"] == 1.0 and clash["internal_t_s"] == 9.0
    for line in path.read_text().splitlines():
        json.loads(line, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))


@dataclass(frozen=True)
class _Sample:
    name: str
    value_m: np.ndarray
    _raw: float = 0.0  # orjson's own dataclass support would leave this field out


def test_runlog_fast_serialiser_writes_what_the_general_path_writes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # RunLog.record goes through orjson and falls back to _jsonable + json for what orjson does not
    # take; both must log the same values (float32 as its exact double, NaN / inf as null, numpy
    # scalars and arrays as plain numbers, dataclasses as all their fields, tuples as lists).
    fields = {
        "f": 0.1,
        "nan": math.nan,
        "inf": -math.inf,
        "f64": np.float64(2.5),
        "f64_nan": np.float64(math.nan),
        "f32": np.float32(0.1),
        "i64": np.int64(-3),
        "flag": np.bool_(True),
        "arr": np.array([1.0, math.nan, math.inf, -0.0]),
        "arr32": np.array([0.1, 0.2], dtype=np.float32),
        "ints": np.arange(3),
        "bools": np.array([True, False]),
        "matrix": np.eye(2),
        "nested": {"a": (1, 2.0), "b": [np.float64(1.0), None, "s"]},
        "sample": _Sample("x", np.array([0.5, math.nan]), 2.0),
        "strided": np.arange(6.0)[::2],  # a strided view
    }
    expected = {k: _jsonable(v) for k, v in fields.items()}
    path = tmp_path / RUNLOG_NAME
    general = telemetry._jsonable
    with RunLog(path, clock=lambda: 1.0) as log:
        # the fast path alone: the general path would fail the record
        with monkeypatch.context() as m:
            m.setattr(telemetry, "_jsonable", lambda v: pytest.fail(f"general path taken for {v!r}"))
            log.record("event", 0.5, **fields)
        # what orjson refuses (a 70-bit int, a non-str key) takes the general path: it must be taken
        calls: list[Any] = []
        monkeypatch.setattr(telemetry, "_jsonable", lambda v: (calls.append(v), general(v))[1])
        log.record("event", 0.5, big=2**70, **fields)
        assert calls, "the general path was not taken for a value orjson refuses"
        log.record("event", 0.5, keys={1: "one"})
        for bad in ({1, 2}, np.datetime64("2026-12-25"), np.array([1 + 2j])):
            with pytest.raises(TelemetryError, match="cannot log a value of type"):
                log.record("event", 0.5, bad=bad)  # what neither path takes is refused, as before
    first, second, keyed = read_runlog(path).records
    assert {k: first[k] for k in expected} == expected
    assert second["big"] == 2**70 and {k: second[k] for k in expected} == expected
    assert first["f32"] == float(np.float32(0.1)) != 0.1 and first["nan"] is None
    assert first["sample"] == {"name": "x", "value_m": [0.5, None], "_raw": 2.0}
    assert keyed["keys"] == {"1": "one"}
    for line in path.read_text().splitlines():
        json.loads(line, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))


def test_runlog_torn_last_line_and_corrupt_lines_are_skipped(tmp_path: Path) -> None:
    path = tmp_path / RUNLOG_NAME
    with RunLog(path) as log:
        for i in range(5):
            log.event(float(i), "tick", i=i)
    with path.open("ab") as fh:
        fh.write(b'{"kind":"event","t_s":9.0,"na')  # torn by a crash
    contents = read_runlog(path)
    assert contents.torn and [r["i"] for r in contents.records] == [0, 1, 2, 3, 4]
    lines = path.read_bytes().split(b"\n")
    lines.insert(2, b"\x00garbage{")
    path.write_bytes(b"\n".join(lines))
    contents = read_runlog(path)
    assert contents.corrupt == 1 and len(contents.records) == 5


# ---------------------------------------------------------------- kill -9


WRITER_SCRIPT = textwrap.dedent(
    """
    import os, sys
    os.environ["MAVLINK20"] = "1"
    import numpy as np
    from pymavlink.dialects.v20 import common as mavlink
    from groundstation.telemetry import RunCapture
    board = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    capture = RunCapture(sys.argv[1])
    i = 0
    while True:
        raw = mavlink.MAVLink_scaled_imu_message(i, 1, 2, -1000, 3, 4, 5, 200, 0, 450, 0).pack(board)
        board.seq = (board.seq + 1) % 256
        capture.tlog.write(raw, "rx")
        capture.log.record("estimate", i * 0.01, eta=np.full(6, i * 1.0), nu=np.zeros(6), i=i,
                           pad="x" * (i % 200))
        i += 1
        if i == 500:
            print("ready", flush=True)
    """
)


def test_kill_9_leaves_readable_logs(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER_SCRIPT, str(run_dir)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.2)  # keep writing flat out, then die mid-stream
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    tlog = read_tlog(run_dir / TLOG_NAME)
    runlog = read_runlog(run_dir / RUNLOG_NAME)
    assert len(tlog.records) >= 500 and len(runlog.records) >= 500
    assert runlog.corrupt == 0
    # every whole record is intact and in order, up to the last one
    assert [m.info.msg_id for m in tlog.records] == [26] * len(tlog.records)  # SCALED_IMU
    seqs = [r.info.seq for r in tlog.records]
    assert all((b - a) % 256 == 1 for a, b in itertools.pairwise(seqs))
    assert [r["i"] for r in runlog.records] == list(range(len(runlog.records)))
    assert all(r["eta"] == [float(r["i"])] * 6 for r in runlog.records)
    assert abs(len(tlog.records) - len(runlog.records)) <= 1
    assert len(mavlogdump(run_dir / TLOG_NAME, "--types", "SCALED_IMU")) == len(tlog.records)
    # the summary still builds from what survived
    summary = build_summary(run_dir)
    assert summary["messages"]["rx"]["SCALED_IMU"] == len(tlog.records)


# ---------------------------------------------------------------- summary and oat-telemetry


def synthetic_run(run_dir: Path, seed: int = 0, gcs_sysid: int = GCS_SYSID) -> dict[str, object]:
    """A run with known truth: estimate = reference + offsets, solve times, packets with gaps."""
    rng = np.random.default_rng(seed)
    offsets = rng.uniform(-0.05, 0.05, 6)
    solve = rng.uniform(20.0, 200.0, 200)
    board, gcs = board_and_gcs(gcs_sysid)
    dropped = 0
    with RunCapture(run_dir, gcs_system_id=gcs_sysid) as cap:
        cap.log.event(0.0, "run_start", gcs_system_id=gcs_sysid)
        for k in range(200):
            t = 0.05 * k
            ref = np.array([np.sin(t), np.cos(t), 1.0 + 0.1 * t, 0.0, 0.1 * np.sin(t), 3.1])
            cap.log.reference(t, ref, dofs=[0, 1, 2, 5])
            eta = ref + offsets
            eta[5] = (eta[5] + math.pi) % (2 * math.pi) - math.pi  # wraps through +-pi
            cap.log.estimate(VehicleState(t, eta, np.zeros(6)))
            cap.log.control(
                t,
                ControlOutput(np.zeros(6), {"theta_tilde_norm": 1.0 / (1 + t)}),
                solve_time_us=float(solve[k]),
                overrun=k % 50 == 0,
            )
            cap.log.allocation(t, np.full(4, np.sin(t)), np.full(4, 0.5 * np.cos(t)), solve_time_us=15.0)
            wall = 1_765_000_000.0 + t
            imu = pack(board, mavlink.MAVLink_scaled_imu_message(k, 0, 0, -1000, 0, 0, 0, 200, 0, 450, 0))
            if k % 20 == 7:
                dropped += 1  # lost on the radio: never reaches the GCS
            else:
                cap.tlog.write(imu, "rx", wall_s=wall)
            servo = pack(board, mavlink.MAVLink_servo_output_raw_message(k, 0, *([1500 + k] * 8)))
            cap.tlog.write(servo, "rx", wall_s=wall + 0.001)
            if k % 4 == 0:
                cap.tlog.write(
                    mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(gcs), "tx", wall_s=wall
                )
            if k % 20 == 0:
                cap.log.link(t, rx_packets=2 * k, lost=dropped)
        cap.log.event(10.0, "run_end")
    return {"offsets": offsets, "solve": solve, "dropped": dropped}


def test_a_second_run_into_the_same_directory_is_refused(tmp_path: Path) -> None:
    """The logs append (crash safety): reusing a run directory would mix two runs' records."""
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    with RunCapture(tmp_path / "run") as cap:
        cap.log.event(0.0, "run_start")
        cap.tlog.write(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(gcs), "tx")
    before = (tmp_path / "run" / RUNLOG_NAME).read_bytes()
    with pytest.raises(TelemetryError, match="already holds a capture"):
        RunCapture(tmp_path / "run")
    assert (tmp_path / "run" / RUNLOG_NAME).read_bytes() == before
    RunCapture(tmp_path / "other").close()  # a fresh directory is fine
    with pytest.raises(TelemetryError, match="cannot create"):
        RunCapture(tmp_path / "run" / RUNLOG_NAME / "sub")  # below a file


def test_summary_figures_match_what_was_logged(tmp_path: Path) -> None:
    truth = synthetic_run(tmp_path / "run")
    s = load_summary(tmp_path / "run")  # written by RunCapture.close
    offsets = truth["offsets"]
    assert isinstance(offsets, np.ndarray)
    for j, name in enumerate(DOF_NAMES):
        assert s["rmse"][name] == pytest.approx(abs(offsets[j]), abs=1e-9)
    assert s["rmse_dofs"] == ["x", "y", "z", "yaw"]
    assert s["rmse"]["total"] == pytest.approx(np.sqrt(np.mean(offsets[[0, 1, 2, 5]] ** 2)), abs=1e-9)
    solve = truth["solve"]
    assert isinstance(solve, np.ndarray)
    assert s["solve_time_us"]["median"] == pytest.approx(np.median(solve))
    assert s["solve_time_us"]["p99"] == pytest.approx(np.percentile(solve, 99))
    assert s["timing_us"]["allocation.solve_time_us"]["median"] == pytest.approx(15.0)
    assert s["overruns"] == 4
    dropped = truth["dropped"]
    assert isinstance(dropped, int)
    assert s["messages"]["rx"] == {"SCALED_IMU": 200 - dropped, "SERVO_OUTPUT_RAW": 200}
    assert s["messages"]["tx"] == {"HEARTBEAT": 50}
    # SCALED_IMU and SERVO_OUTPUT_RAW share the board's sequence: each dropped packet is a gap
    assert s["link"]["rx_lost_by_seq"] == truth["dropped"]
    (board,) = s["link"]["rx_by_source"].values()
    assert board == {"packets": 400 - dropped, "lost_by_seq": dropped, "loss_ratio": dropped / 400}
    assert s["link_reported"]["lost"] == 9  # the last link record, at k = 180, before the 10th drop
    assert s["durations"]["run_s"] == pytest.approx(10.0)
    assert s["durations"]["tlog_s"] == pytest.approx(0.05 * 199 + 0.001, abs=1e-5)
    assert s["records"]["reference"] == 200 and s["events"] == ["run_start", "run_end"]


def test_oat_telemetry_summary_export_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run_dir = tmp_path / "run"
    synthetic_run(run_dir, seed=3)
    (run_dir / SUMMARY_NAME).unlink()
    assert telemetry_main(["summary", str(run_dir), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == load_summary(run_dir)
    assert telemetry_main(["summary", str(run_dir)]) == 0
    assert "rmse" in capsys.readouterr().out

    assert telemetry_main(["export", str(run_dir)]) == 0
    capsys.readouterr()
    csv_dir = run_dir / "csv"
    names = {p.name for p in csv_dir.iterdir()}
    assert {
        "reference.csv",
        "estimate.csv",
        "control.csv",
        "allocation.csv",
        "link.csv",
        "event.csv",
    } <= names
    assert "packets.csv" in names
    header, *rows = (csv_dir / "estimate.csv").read_text().splitlines()
    assert "eta_x" in header.split(",") and "nu_r" in header.split(",") and len(rows) == 200
    packets = (csv_dir / "packets.csv").read_text().splitlines()
    assert len(packets) == 1 + len(read_tlog(run_dir / TLOG_NAME).records)

    assert telemetry_main(["plot", str(run_dir)]) == 0
    capsys.readouterr()
    plots = run_dir / "plots"
    for name in ("tracking.png", "errors.png", "forces_angles.png", "pwm.png", "theta_tilde.png", "link.png"):
        data = (plots / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name


def test_oat_telemetry_summary_keeps_what_only_the_run_knew_and_export_takes_the_gcs_id_from_the_log(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run_dir = tmp_path / "run"
    synthetic_run(run_dir, seed=4, gcs_sysid=7)  # not the default 255: said in run_start only
    written = load_summary(run_dir)
    written.update({"exit_code": 0, "reason": "completed", "controller": "ffampc", "rmse": "stale"})
    (run_dir / SUMMARY_NAME).write_text(json.dumps(written))
    assert telemetry_main(["summary", str(run_dir), "--json"]) == 0
    capsys.readouterr()
    s = load_summary(run_dir)
    assert (s["exit_code"], s["reason"], s["controller"]) == (0, "completed", "ffampc")  # kept
    assert s["rmse"] == build_summary(run_dir)["rmse"]  # rebuilt from the logs
    assert telemetry_main(["export", str(run_dir)]) == 0
    capsys.readouterr()
    with (run_dir / "csv" / "packets.csv").open() as fh:
        directions = Counter(row["direction"] for row in csv.DictReader(fh))
    assert directions["tx"] == s["messages"]["tx"]["HEARTBEAT"] == 50  # the GCS's own packets


def test_vector_series_turns_what_is_not_a_number_into_nan() -> None:
    from groundstation.telemetry import vector_series

    recs = [{"t_s": 0.0, "eta": [1, 2, 3]}, {"t_s": "abc", "eta": [1, 2, 3]}, {"t_s": 0.2, "eta": [1, 2]},
            {"t_s": 0.3, "eta": [1, "x", None]}, {"t_s": True, "eta": "no"}]  # fmt: skip
    t, rows = vector_series(recs, "eta", 3)
    assert np.array_equal(t, [0.0, np.nan, 0.2, 0.3, np.nan], equal_nan=True)
    assert rows[0].tolist() == [1, 2, 3] and np.isnan(rows[2]).all() and np.isnan(rows[4]).all()
    assert rows[3][0] == 1 and np.isnan(rows[3][1:]).all()
    assert vector_series(recs, "eta")[1].shape == (5, 3)  # no width: the longest row's


def test_oat_telemetry_plot_survives_records_with_wrong_types(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run_dir = tmp_path / "run"
    synthetic_run(run_dir)
    lines = (run_dir / RUNLOG_NAME).read_text().splitlines()
    est = [i for i, line in enumerate(lines) if '"kind":"estimate"' in line.replace(" ", "")]
    for i, change in zip(est[:3], ({"t_s": "abc"}, {"eta": [1.0, 2.0]}, {"eta": ["x"] * 6}), strict=True):
        lines[i] = json.dumps({**json.loads(lines[i]), **change})
    for kind, change in (("control", {"t_s": "abc"}), ("link", {"wall_s": None})):
        i = next(i for i, line in enumerate(lines) if f'"kind":"{kind}"' in line.replace(" ", ""))
        lines[i] = json.dumps({k: v for k, v in {**json.loads(lines[i]), **change}.items() if v is not None})
    (run_dir / RUNLOG_NAME).write_text("\n".join(lines) + "\n")
    assert telemetry_main(["plot", str(run_dir)]) == 0
    assert "Traceback" not in capsys.readouterr().err
    assert (run_dir / "plots" / "tracking.png").stat().st_size > 5000


def test_a_file_that_is_no_tlog_is_refused_and_a_short_torn_one_is_not(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / TLOG_NAME).write_bytes(b"\x00" * 5000)  # no frame marker anywhere
    assert telemetry_main(["summary", str(run_dir)]) == 2
    assert "not a MAVLink .tlog (no timestamped frame in its 5000 bytes)" in capsys.readouterr().err
    (run_dir / TLOG_NAME).write_bytes(b"\x00" * 20)  # a first record cut short by a crash
    assert read_tlog(run_dir / TLOG_NAME).torn_bytes == 20


def test_oat_telemetry_refuses_a_missing_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert telemetry_main(["summary", str(tmp_path / "nope")]) == 2
    assert "not a run directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert telemetry_main(["plot", str(tmp_path / "empty")]) == 2


def test_oat_telemetry_bad_options_and_outputs_give_one_line_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    synthetic_run(tmp_path / "run")
    (tmp_path / "file").write_text("x")
    blocked = tmp_path / "file" / "out"  # below a regular file: cannot be made
    for cmd in ("export", "plot"):
        assert telemetry_main([cmd, str(tmp_path / "run"), "--out", str(blocked)]) == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err and err.startswith(f"oat-telemetry {cmd}: error:"), err
    for argv in (["plot", str(tmp_path / "run"), "--dpi", "0"], ["summary", str(tmp_path / "run"),
                                                                 "--gcs-system-id", "999"]):  # fmt: skip
        with pytest.raises(SystemExit) as exc:
            telemetry_main(argv)
        assert exc.value.code == 2
        assert "Traceback" not in capsys.readouterr().err


# ---------------------------------------------------------------- status line


def test_status_line_only_on_a_tty() -> None:
    pipe = io.StringIO()
    line = StatusLine(pipe)
    assert not line.enabled and not line.due() and not line.update("hello")
    line.close()
    assert pipe.getvalue() == ""

    master, slave = os.openpty()
    try:
        with os.fdopen(slave, "w", closefd=False) as tty:
            clock = iter([0.0, 0.0, 0.05, 0.05, 0.5, 0.5])  # due() and update() each read the clock
            status = StatusLine(tty, min_interval_s=0.2, clock=lambda: next(clock))
            assert status.enabled
            assert status.due() and status.update("first")
            assert not status.due() and not status.update("throttled")
            assert status.due() and status.update("second")
            status.close()
        out = os.read(master, 4096).decode()
    finally:
        os.close(master)
        os.close(slave)
    assert "\rfirst" in out and "\rsecond" in out and "throttled" not in out
    assert out.rstrip("\r\n").endswith("\x1b[K")


def test_format_status_reports_errors_in_cm_and_deg() -> None:
    state = VehicleState(3.0, np.array([1.0, 0.0, 0.52, 0.0, 0.0, math.radians(179.0)]), np.zeros(6))
    ref = np.array([1.0, 0.0, 0.50, 0.0, 0.0, math.radians(-179.0)])
    text = format_status(3.0, state, ref, dofs=[2, 5], link={"lost": 3})
    assert "ez=  +2.0cm" in text and "eyaw= -2.00deg" in text and "lost=3" in text


def test_a_retry_after_a_link_that_never_opened_keeps_its_run_directory(tmp_path: Path) -> None:
    """oat-gcs with a mistyped --connect, twice into the same --log-dir: the second start fails for
    the link again (not for the directory), and the first start's logs are kept aside, not lost."""
    run_dir = tmp_path / "run"
    argv = [sys.executable, "-m", "groundstation.cli", "--connect", str(tmp_path / "no-such-radio"),
            "--log-dir", str(run_dir), "--no-signing"]  # fmt: skip
    for _ in range(2):
        p = subprocess.run(argv, capture_output=True, text=True, timeout=60)
        assert p.returncode != 0 and "cannot open the board link" in p.stderr, p.stderr
        assert "already holds a capture" not in p.stderr
    first = json.loads((run_dir / "failed-start-1" / RUNLOG_NAME).read_text().splitlines()[0])
    assert first["name"] == "run_start"
    assert (run_dir / RUNLOG_NAME).exists() and not (run_dir / "failed-start-2").exists()
