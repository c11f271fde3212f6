"""Integration tests of the split system: plant, oat-firmware and oat-gcs as three OS processes.

Links are real: the wireless link is a pty pair relayed by ``hil.vlink.VirtualNullModem``
(in lockstep, unimpaired: one pty pair used directly), the vehicle bus one pty pair used
directly (``hil.vlink.DirectPty``: the board on the slave through python-can's ``serial``
interface, the plant on the master it inherits), the camera is MAVLink over UDP on
loopback. Each test runs a short mission in real time (lockstep where it is asked for
explicitly); the figures asserted come from the plant's truth log or the GCS's own capture,
never from the test itself.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from groundstation.missions import load_mission
from hil.launcher import (
    PAPER_BANDS,
    RUNLOG_NAME,
    LauncherError,
    RunLogTail,
    SplitSystem,
    UpConfig,
    cpu_plan,
    gcs_supports_lockstep,
    run_up,
    usable_cpus,
)
from protocol.vehicle import load_vehicle

pytestmark = [pytest.mark.integration, pytest.mark.slow]

NEUTRAL_US = float(load_vehicle().esc.pwm_neutral_us)
FAILSAFE_LIMIT_S = 1.5  # issue 6: "fail safe to neutral within 1.5 s, measured at the plant"


def _group_gone(pid: int) -> bool:
    try:
        os.killpg(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # pragma: no cover - a reused id of someone else's group
        return True
    return False


def _wait_until(predicate: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.05) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


class _RunLogCounter:
    """Counts the GCS's control records as its run log grows."""

    def __init__(self, path: Path) -> None:
        self.tail = RunLogTail(path)
        self.controls = 0
        self.events: list[str] = []

    def __call__(self) -> int:
        for rec in self.tail.read():
            if rec.get("kind") == "control":
                self.controls += 1
            elif rec.get("kind") == "event":
                self.events.append(str(rec.get("name")))
        return self.controls


def _neutral(rec: dict[str, Any]) -> bool:
    return all(abs(float(p) - NEUTRAL_US) < 0.5 for p in rec["esc_pwm_us"])


def _assert_all_stopped(system: SplitSystem) -> None:
    for name, child in system.children.items():
        assert child.proc.poll() is not None, f"{name} still running"
        assert _group_gone(child.proc.pid), f"{name}'s process group still has members"
    # each link is a relayed null-modem or a pty pair used directly (hil.vlink.DirectPty): closed
    radio = system.radio if system.radio is not None else system.radio_pty
    bus = system.bus if system.bus is not None else system.bus_pty
    assert radio is not None and not radio.running
    assert bus is not None and not bus.running


# ---------------------------------------------------------------- the CLI, depth-orientation


@pytest.fixture(scope="module")
def depth_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """``oat-hil up --json`` on the depth-orientation mission (15 s, real time), as a user runs it."""
    log_dir = tmp_path_factory.mktemp("up-depth")
    out = subprocess.run(
        [sys.executable, "-m", "hil.cli", "up", "--mission", "depth-orientation", "--duration", "15",
         "--log-dir", str(log_dir), "--json"],
        capture_output=True, text=True, timeout=170, check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    summary = json.loads(out.stdout)  # --json: nothing but the summary on stdout
    return {"summary": summary, "log_dir": log_dir, "stderr": out.stderr}


def test_up_cli_writes_the_summary_plot_and_tlog(depth_run: dict[str, Any]) -> None:
    s, log_dir = depth_run["summary"], depth_run["log_dir"]
    for key in ("rmse", "wall_s", "sim_s", "realtime_factor", "link", "log_dir"):
        assert s.get(key) is not None, key
    assert Path(s["log_dir"]) == log_dir
    assert json.loads((log_dir / "summary.json").read_text()) == s
    assert s["exit_codes"] == {"plant": 0, "firmware": 0, "gcs": 0}
    assert s["gcs_reason"] == "completed"
    assert s["mission_sim_s"] == pytest.approx(15.0, abs=0.2)
    # real time: the plant ran at the wall clock's pace
    assert 0.5 < s["realtime_factor"] <= 1.05
    assert s["link"]["radio"]["board_to_gcs"]["bytes_relayed"] > 10_000
    assert s["link"]["gcs_codec"]["rx_packets"] > 300
    tlog = Path(s["tlog"])
    assert tlog.stat().st_size > 10_000
    assert (log_dir / "plots" / "tracking.png").stat().st_size > 10_000
    for pid in s["pids"].values():
        assert _group_gone(pid)


def test_depth_orientation_truth_matches_the_gcs_estimate(depth_run: dict[str, Any]) -> None:
    s = depth_run["summary"]
    truth, est = s["rmse"], s["rmse_estimate"]
    # The estimator is good to millimetres / fractions of a degree: the two RMSEs agree.
    for dof in ("z", "roll", "pitch", "yaw"):
        assert truth[dof] == pytest.approx(est[dof], abs=0.01), dof
    assert s["truth"]["samples"] > 250


#: "Settled" in the paper's sense ("the steady-state error ... remained within a 2 % error range",
#: IV-A-2): inside the band from some time on AND for at least the run's final quarter. A settling
#: time alone (first time after which the band holds to the end) is met by a run that enters the band
#: in its last sample, which says nothing about a steady state.
_STEADY_FRACTION = 0.25
_LOCKSTEP_DURATION_S = 20.0


@pytest.fixture(scope="module")
def depth_lockstep_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The depth-orientation mission over the real split in lockstep (20 s of plant time)."""
    s = run_up(UpConfig(log_dir=tmp_path_factory.mktemp("up-depth-lockstep"), mission="depth-orientation",
                        duration_s=_LOCKSTEP_DURATION_S, lockstep=True, pacing=False, baud=115200, plot=False,
                        timeout_s=150.0, seed=0))  # fmt: skip
    assert s["error"] is None and s["gcs_exit_code"] == 0, (s.get("error"), s.get("gcs_reason"))
    return s


def _steady(
    settled: dict[str, dict[str, float | None]],
    dof: str,
    band: float,
    duration_s: float = _LOCKSTEP_DURATION_S,
) -> float | None:
    """The settling time into ``band`` when it leaves at least the final quarter inside it, else None."""
    t = settled[dof][f"{band:g}"]
    return t if t is not None and t <= (1.0 - _STEADY_FRACTION) * duration_s else None


def test_depth_orientation_angles_settle_in_the_paper_band(depth_lockstep_run: dict[str, Any]) -> None:
    """Paper IV-A-2: orientation within 5 % of its initial error, held for the final quarter, on the truth."""
    settled = depth_lockstep_run["truth"]["settled_within"]
    for dof in ("roll", "pitch", "yaw"):
        assert _steady(settled, dof, PAPER_BANDS[dof]) is not None, (dof, settled)


def test_depth_orientation_depth_settles_within_10_percent(depth_lockstep_run: dict[str, Any]) -> None:
    """Depth through the wire holds 10 % of its 0.25 m initial error for the final quarter (offline: 2 %)."""
    settled = depth_lockstep_run["truth"]["settled_within"]
    assert _steady(settled, "z", 0.1) is not None, settled


@pytest.fixture(scope="module")
def depth_lockstep_other_seeds(tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, Any]]:
    """The same lockstep run with seeds 1-4 (the sensors' noise and the link's seeds)."""
    runs = []
    for seed in (1, 2, 3, 4):
        s = run_up(UpConfig(log_dir=tmp_path_factory.mktemp(f"up-depth-lockstep-{seed}"),
                            mission="depth-orientation", duration_s=_LOCKSTEP_DURATION_S, lockstep=True,
                            pacing=False, baud=115200, plot=False, timeout_s=150.0, seed=seed))  # fmt: skip
        assert s["error"] is None and s["gcs_exit_code"] == 0, (seed, s.get("error"), s.get("gcs_reason"))
        runs.append(s)
    return runs


def test_depth_orientation_depth_holds_the_paper_band_for_the_last_quarter_of_20_s(
    depth_lockstep_run: dict[str, Any], depth_lockstep_other_seeds: list[dict[str, Any]]
) -> None:
    """Paper IV-A-2's 2 % depth band, held for the final quarter of the 20 s lockstep run, on the truth,
    with every seed 0-4: one seed holding it by half a second is no steady state of the system.

    Held from 6.4 / 4.25 / 7.95 / 4.35 / 4.6 s (seeds 5-9: never / 4.15 / 4.1 / 4.45 / 5.55 s, seed 5 out
    at 18.6 s for 0.1 s; 2026-12-25, with the board's pressure mean, BARO_MEAN) with oat-gcs's
    estimated-state tuning (the ESC lag in the inner model, wrench-move weight 0.5: controller.toml's
    [estimated_state]); before the pressure mean
    14.25 / 9.85 / 4.6 / 9.4 / 4.5 s (5-9: 4.65 / 4.25 / 4.7 / 13.7 / 5.25 s), and with the true-state
    tuning over the wire 14.5 / 18.15 / 19.5 / 17.95 / 11.45 s, 3 of 10 seeds (docs/controller.md,
    "Tuning for the estimated state"). Over the paper's 40 s: the test below."""
    times = [_steady(r["truth"]["settled_within"], "z", PAPER_BANDS["z"])
             for r in [depth_lockstep_run, *depth_lockstep_other_seeds]]  # fmt: skip
    assert all(t is not None for t in times), times


_PAPER_DURATION_S = load_mission("depth-orientation").duration_s  # its own length, the paper's 40 s (IV-A)



@pytest.fixture(scope="module")
def depth_lockstep_40s_runs(tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, Any]]:
    """The depth-orientation mission at its full 40 s in lockstep, seeds 0-4."""
    runs = []
    for seed in range(5):
        s = run_up(UpConfig(log_dir=tmp_path_factory.mktemp(f"up-depth-40-{seed}"),
                            mission="depth-orientation", duration_s=_PAPER_DURATION_S, lockstep=True,
                            pacing=False, baud=115200, plot=False, timeout_s=200.0, seed=seed))  # fmt: skip
        assert s["error"] is None and s["gcs_exit_code"] == 0, (seed, s.get("error"), s.get("gcs_reason"))
        runs.append(s)
    return runs


def test_depth_orientation_depth_settles_in_the_paper_band_over_the_paper_40_s(
    depth_lockstep_40s_runs: list[dict[str, Any]],
) -> None:
    """The same 2 % band, held for the final quarter (10 s) of the paper's 40 s run, every seed 0-4.

    Held from 6.4 / 4.25 / 7.95 / 4.35 / 27.55 s (seeds 5-9: 18.7 / 4.15 / 4.1 / 4.45 / 29.25 s; 2026-12-25)
    since the board sends the mean of the pressure samples of each SCALED_PRESSURE period (BARO_MEAN,
    docs/firmware.md "Pressure decimation"). With the newest sample alone, as before, the band was held
    for the final quarter in 5 of 10 seeds (37.5 / 29.85 / 4.6 / 39.85 / 4.5 / 31.15 / 34.05 / 36.45 /
    25.55 / 20.75 s): the estimate's depth error (1.2 mm std), doubled by the loop, made excursions of
    5.4-6.8 mm every 10-20 s."""
    times = [_steady(r["truth"]["settled_within"], "z", PAPER_BANDS["z"], _PAPER_DURATION_S)
             for r in depth_lockstep_40s_runs]  # fmt: skip
    assert all(t is not None for t in times), times


def test_the_steady_state_check_refuses_a_band_entered_at_the_end() -> None:
    # The check itself: entering at 19 s of 20 is not a steady state; at 10 s it is; never is None.
    settled = {"z": {"0.02": 19.0, "0.05": 10.0, "0.1": None}}
    assert _steady(settled, "z", 0.02) is None
    assert _steady(settled, "z", 0.05) == 10.0
    assert _steady(settled, "z", 0.1) is None


# ---------------------------------------------------------------- faults


def _config(tmp_path: Path, **changes: Any) -> UpConfig:
    base: dict[str, Any] = {"log_dir": tmp_path, "mission": "depth-orientation", "duration_s": 30.0,
                            "plot": False, "timeout_s": 120.0}  # fmt: skip
    base.update(changes)
    return UpConfig(**base)


def _wait_mission(system: SplitSystem, controls: int, timeout_s: float = 90.0) -> _RunLogCounter:
    counter = _RunLogCounter(system.gcs_dir / RUNLOG_NAME)

    def ready() -> bool:
        for name, rc in system.poll().items():
            assert rc is None, f"{name} exited with {rc}: {system.tail(name)}"
        return counter() >= controls

    _wait_until(ready, timeout_s, f"{controls} control ticks of the GCS")
    return counter


def test_cpu_plan_pins_lockstep_only_with_two_cpus() -> None:
    """Lockstep on >= 2 CPUs: the board (the chain's hub) alone on the second, plant and GCS on the first."""
    assert cpu_plan(True, "auto", (0, 1)) == {"gcs": (0,), "plant": (0,), "firmware": (1,)}
    assert cpu_plan(True, "auto", (2, 5, 7)) == {"gcs": (2,), "plant": (2,), "firmware": (5,)}
    assert cpu_plan(True, "auto", (3,)) is None  # one CPU: nothing to separate
    assert cpu_plan(True, "auto", ()) is None  # the OS cannot pin
    assert cpu_plan(True, "off", (0, 1)) is None
    assert cpu_plan(False, "auto", (0, 1)) is None  # real time: the plant and the board run at once
    with pytest.raises(LauncherError, match="--cpu-pinning must be one of auto, off"):
        UpConfig(log_dir=Path("unused"), cpu_pinning="on")
    with pytest.raises(LauncherError, match="--cpu-pinning must be one of auto, off"):
        cpu_plan(True, "on", (0, 1))
    # what SplitSystem takes: real time unpinned whatever the machine
    assert SplitSystem(UpConfig(log_dir=Path("unused"), lockstep=False)).cpu_plan is None


@pytest.mark.skipif(len(usable_cpus()) < 2, reason="needs two CPUs to pin")
def test_pinned_child_setup_still_ends_the_child_with_its_launcher_and_sets_the_cpu() -> None:
    """_child_setup = _end_with_launcher's preexec (a child of a launcher already gone ends before exec)
    and then the affinity: a pinned child loses neither."""
    from hil.launcher import _child_setup

    cpu = usable_cpus()[1]
    code = "import os; print(sorted(os.sched_getaffinity(0)))"
    ok = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30,
                        preexec_fn=_child_setup(os.getpid(), (cpu,)), check=False)  # fmt: skip
    assert ok.returncode == 0 and ok.stdout.strip() == f"[{cpu}]", (ok.returncode, ok.stdout, ok.stderr)
    gone = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30,
                          preexec_fn=_child_setup(os.getpid() + 999_999, (cpu,)), check=False)  # fmt: skip
    assert gone.returncode == 1 and gone.stdout == ""  # "its launcher" is not its parent: ended before exec


@pytest.mark.skipif(not gcs_supports_lockstep(), reason="oat-gcs has no --lockstep")
def test_a_planned_cpu_the_machine_no_longer_offers_is_a_clear_error(tmp_path: Path) -> None:
    """A plan naming a CPU this process may not use (the cpuset changed before a late restart) stops the
    start with a LauncherError naming the CPU, and nothing is left running."""
    system = SplitSystem(_config(tmp_path, lockstep=True, pacing=False, baud=115200, duration_s=2.0))
    system.cpu_plan = {"gcs": (9999,), "plant": (9999,), "firmware": (9999,)}
    with pytest.raises(LauncherError, match="cannot start plant on CPU 9999"):
        system.start()
    assert all(ch.proc.poll() is not None for ch in system.children.values())


@pytest.mark.skipif(len(usable_cpus()) < 2, reason="needs two CPUs to pin")
@pytest.mark.skipif(not gcs_supports_lockstep(), reason="oat-gcs has no --lockstep")
def test_lockstep_children_run_on_their_planned_cpus(tmp_path: Path) -> None:
    """The running processes (and every thread they started) have the plan's CPUs, not only the summary."""
    with SplitSystem(_config(tmp_path, lockstep=True, pacing=False, baud=115200, duration_s=5.0)) as system:
        _wait_mission(system, controls=5)
        plan = system.cpu_plan
        assert plan is not None
        for name, cpus in plan.items():
            pid = system.pid(name)
            for tid in os.listdir(f"/proc/{pid}/task"):
                try:
                    got = os.sched_getaffinity(int(tid))
                except ProcessLookupError:  # a thread that ended since the listing
                    continue
                assert got == set(cpus), (name, tid)


def test_killing_the_gcs_makes_the_board_fail_safe_within_1_5_s(tmp_path: Path) -> None:
    with SplitSystem(_config(tmp_path)) as system:
        _wait_mission(system, controls=30)  # 1.5 s into the mission: thrusters working
        truth = RunLogTail(system.truth_path)
        recs = truth.read()
        assert recs and not _neutral(recs[-1]), "thrusters should be running before the kill"
        t_kill = time.monotonic()
        plant_wall_at_kill = recs[-1]["wall_s"]  # written before the kill: an early bound
        system.kill("gcs", signal.SIGKILL)
        neutral_rec: dict[str, Any] | None = None
        seen_s = math.nan
        while time.monotonic() - t_kill < 5.0 and neutral_rec is None:
            for rec in truth.read():
                if _neutral(rec):
                    neutral_rec, seen_s = rec, time.monotonic() - t_kill
                    break
            time.sleep(0.005)
        assert neutral_rec is not None, "the board never went neutral after the GCS died"
        at_plant_s = neutral_rec["wall_s"] - plant_wall_at_kill
        time.sleep(0.5)
        after = truth.read()
        assert after and all(_neutral(r) for r in after), "neutral must hold once the failsafe tripped"
        print(f"kill -9 oat-gcs -> neutral at the plant: {at_plant_s:.3f} s (observed {seen_s:.3f} s)")
        assert at_plant_s <= FAILSAFE_LIMIT_S
        assert seen_s <= FAILSAFE_LIMIT_S + 0.1  # + the test's own polling and file latency
    _assert_all_stopped(system)
    assert system.children["gcs"].returncode == -signal.SIGKILL


@pytest.mark.parametrize("down_s", [0.5, 4.0], ids=["quick-restart", "restart-after-link-timeout"])
def test_gcs_survives_a_restart_of_the_firmware(tmp_path: Path, down_s: float) -> None:
    """The GCS reconnects (and the vehicle is driven again) or exits with a clear message; never hangs."""
    duration_s = 6.0
    with SplitSystem(_config(tmp_path, duration_s=duration_s)) as system:
        counter = _wait_mission(system, controls=30)
        truth = RunLogTail(system.truth_path)
        truth.read()  # what came before the restart
        system.restart("firmware", down_s=down_s)
        t_restart = time.monotonic()
        # Never hangs: the GCS ends within its mission plus its link timeout (3 s) and a margin.
        code = system.wait(poll_s=0.1)
        ended_s = time.monotonic() - t_restart
        counter()
        after = truth.read()
    _assert_all_stopped(system)
    assert ended_s < duration_s + 3.0 + 10.0
    stderr = system.tail("gcs", 2000)
    if code == 0:
        # "reconnects": once the new board is up (2 s of plant time after the restart, at the
        # plant's 100 Hz IMU rate), the thrusters are driven again
        settle = round((down_s + 2.0) * 100)
        driven_after = [r for r in after[settle:] if not _neutral(r)]
        assert driven_after, (
            "oat-gcs completed (exit 0) although the restarted board stayed disarmed (neutral at the plant "
            f"from the restart to the end); events {counter.events[-6:]}"
        )
    else:
        assert code in (2, 3), stderr
        assert "link lost" in stderr or "board" in stderr, stderr


# ---------------------------------------------------------------- impaired wireless link


HELIX_S = 12.0


@pytest.fixture(scope="module")
def clean_helix(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The helix over a clean 57600-baud link (the reference for the impaired run)."""
    return run_up(UpConfig(log_dir=tmp_path_factory.mktemp("helix-clean"), mission="helix",
                           duration_s=HELIX_S, plot=False, timeout_s=120.0))  # fmt: skip


def test_helix_over_a_clean_link_tracks(clean_helix: dict[str, Any]) -> None:
    s = clean_helix
    assert s["error"] is None and s["gcs_exit_code"] == 0, s.get("error")
    # Nothing lost or damaged during the mission. Before it, one frame may be cut: the GCS
    # attaches to a radio that is already streaming, and a paced vlink drops what nobody reads.
    runlog = RunLogTail(Path(s["log_dir"]) / "gcs" / RUNLOG_NAME).read()
    links = [r for r in runlog if r.get("kind") == "link"]
    assert len(links) >= 2
    for key in ("lost", "crc_errors"):
        assert links[-1][key] == links[0][key], (key, links[0][key], links[-1][key])
    assert s["link"]["gcs_codec"]["lost"] == 0
    assert s["link"]["gcs_codec"]["crc_errors"] <= 1
    assert s["rmse"]["total"] < 0.1  # m and rad mixed, as the paper's single figures


def test_helix_stays_stable_on_a_lossy_slow_noisy_link(tmp_path: Path, clean_helix: dict[str, Any]) -> None:
    """5 % of the MAVLink frames lost, 30 ms latency, BER 1e-5: stable, losses counted; 2x clean or xfail."""
    # The loss as a SiK-style radio with MAVLink framing loses it: whole frames (docs/hil.md,
    # "Loss granularity"); benchmarks.link_helix measures the harsher 64-byte stream blocks too.
    s = run_up(UpConfig(log_dir=tmp_path, mission="helix", duration_s=HELIX_S, plot=False, timeout_s=120.0,
                        loss=0.05, loss_unit="mavlink", latency_s=0.030, ber=1e-5))  # fmt: skip
    assert s["error"] is None and s["gcs_exit_code"] == 0, (s.get("error"), s.get("gcs_reason"))
    radio = s["link"]["radio"]
    assert radio["board_to_gcs"]["bytes_dropped"] > 0 and radio["gcs_to_board"]["bytes_dropped"] > 0
    codec = s["link"]["gcs_codec"]
    assert codec["lost"] + codec["crc_errors"] > 0, codec  # the telemetry counts the losses
    assert s["link"]["gcs_tlog"]["rx_lost_by_seq"] > 0
    board = s["link"]["gcs_tlog"]["rx_by_source"]["1/1"]  # the board's frames, the ones on the radio
    assert 0.01 < board["loss_ratio"] < 0.12, board  # 5 % of the frames, 600-900 of them in 12 s
    ratio = s["rmse"]["total"] / clean_helix["rmse"]["total"]
    print(f"helix RMSE impaired / clean = {s['rmse']['total']:.4f} / {clean_helix['rmse']['total']:.4f} "
          f"= {ratio:.2f}; GCS codec lost {codec['lost']}, crc errors {codec['crc_errors']}")  # fmt: skip
    # Stable: the run completed (above) and the error stays bounded. The bound is absolute: one
    # pair's ratio swings with the clean run and the machine's load (seed 0: 1.5-2.7x in four sets,
    # 7.4x once in a .ci/run beside a pip install; docs/groundstation.md "Frame loss"), so the issue's
    # 2x is measured over seeds by benchmarks.link_helix and only reported here. One diverging
    # DOF fails the per-DOF bound at 0.3 (the total alone would let it reach sqrt(6) x 0.15 = 0.37).
    assert s["rmse"]["total"] < 0.15, s["rmse"]
    assert max(v for k, v in s["rmse"].items() if k != "total") < 0.3, s["rmse"]
    if ratio > 2.0:
        pytest.xfail(f"helix RMSE {ratio:.2f}x the clean run on the impaired link in this one pair (issue 6 "
                     "asks <= 2x; over seeds the ratio of medians was 1.67-1.88x on 2026-12-25: "
                     "python -m benchmarks.link_helix --json --seeds 0 1 2 3 4 5 6 7 8 9, "
                     "docs/groundstation.md 'Frame loss')")  # fmt: skip


# ---------------------------------------------------------------- lockstep


@pytest.mark.skipif(not gcs_supports_lockstep(), reason="oat-gcs has no --lockstep")
def test_lockstep_same_seed_same_summary(tmp_path: Path) -> None:
    """Issue 6 item 4: same mission and seed in lockstep -> the same summary numbers to 1e-9."""
    # the second run unpinned: where the processes run (hil.launcher.cpu_plan) must not change a digit
    runs = [
        run_up(UpConfig(log_dir=tmp_path / f"r{i}", mission="depth-orientation", duration_s=3.0,
                        lockstep=True, pacing=False, baud=115200, plot=False, timeout_s=120.0, seed=7,
                        cpu_pinning=pinning))
        for i, pinning in enumerate(("auto", "off"))
    ]  # fmt: skip
    for s in runs:
        assert s["error"] is None and s["gcs_exit_code"] == 0, (s.get("error"), s.get("gcs_reason"))
    a, b = runs
    plan = cpu_plan(True, "auto", usable_cpus())
    assert a["cpu_pinning"] == ({n: list(c) for n, c in plan.items()} if plan else None)
    assert b["cpu_pinning"] is None
    # the mission starts at plant time 0 in both (the board held the first sample until armed)
    assert a["truth"]["time_offset_s"] == b["truth"]["time_offset_s"] == pytest.approx(0.0, abs=1e-9)
    assert a["mission_sim_s"] == pytest.approx(b["mission_sim_s"], abs=1e-9)
    for key in ("rmse_estimate", "rmse"):
        assert set(a[key]) == set(b[key]), key
        for dof in a[key]:
            assert a[key][dof] == pytest.approx(b[key][dof], rel=0.0, abs=1e-9), (key, dof, a[key], b[key])
    for key in ("final_abs_error", "settled_within"):
        assert a["truth"][key] == b["truth"][key], key
    print(
        f"lockstep, seed 7, two runs: rmse_estimate total {a['rmse_estimate'].get('total')} / "
        f"{b['rmse_estimate'].get('total')}, truth total {a['rmse']['total']} / {b['rmse']['total']}"
    )


@pytest.mark.skipif(not gcs_supports_lockstep(), reason="oat-gcs has no --lockstep")
def test_up_no_signing_runs_both_commands_unsigned_said_explicitly(tmp_path: Path) -> None:
    """``oat-hil up --no-signing`` (UpConfig.signing=False): both children told --no-signing, no key made."""
    s = run_up(
        UpConfig(
            log_dir=tmp_path,
            mission="depth-orientation",
            duration_s=1.0,
            lockstep=True,
            pacing=False,
            baud=115200,
            plot=False,
            camera=False,
            timeout_s=90.0,
            signing=False,
        )
    )
    assert s["error"] is None and s["gcs_exit_code"] == 0, (s.get("error"), s.get("gcs_reason"))
    assert not (tmp_path / "signing.key").exists()
    for name in ("firmware", "gcs"):
        assert "--no-signing" in (tmp_path / f"{name}.stderr").read_text(), name  # the warning each logs


def test_up_stopped_by_a_signal_leaves_nothing_behind(tmp_path: Path) -> None:
    """SIGTERM (or Ctrl-C) to ``oat-hil up`` mid-mission: exit 130, summary written, no child left."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "up", "--mission", "depth-orientation", "--duration", "30",
         "--log-dir", str(tmp_path), "--json", "--no-plot"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        counter = _RunLogCounter(tmp_path / "gcs" / RUNLOG_NAME)
        _wait_until(lambda: counter() >= 10 or proc.poll() is not None, 90.0, "the mission to start")
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        stop_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-2000:]
    s = json.loads(out)
    assert s["error"] == "interrupted"
    assert json.loads((tmp_path / "summary.json").read_text()) == s
    for name, pid in s["pids"].items():
        assert _group_gone(pid), name
    assert stop_s < 3.0 * 3 + 5.0  # three children, SIGTERM then SIGKILL after 3 s at worst
