"""Processes whose peer goes away: ``oat-firmware`` losing its radio, ``oat-hil plant`` its bus, and
split-system children their launcher.

The radio: a pty pair whose master the test holds and then closes (what a USB radio pulled out, or
the end of a HIL launcher, does to the board's serial device). Before, the board's loop found the
hung-up descriptor readable at once, for ever: it spun at a full core and wrote the same warning
about 30 000 times a second to its log (68 MB in 15 s, measured).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
import tty
from pathlib import Path

import pytest

pytestmark = [pytest.mark.integration]


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a running process (/proc/PID/stat, Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _drain(fd: int, stop: threading.Event) -> None:
    while not stop.is_set():
        try:
            os.read(fd, 65536)
        except BlockingIOError:
            time.sleep(0.01)
        except OSError:
            return


def test_the_board_idles_in_failsafe_when_its_radio_goes_away(tmp_path: Path) -> None:
    exe = shutil.which("oat-firmware")
    assert exe is not None, "oat-firmware entry point not installed (pip install -e .)"
    radio_m, radio_s = os.openpty()
    can_m, can_s = os.openpty()
    for fd in (radio_m, can_m):
        tty.setraw(fd)
        os.set_blocking(fd, False)
    stop = threading.Event()
    drains = [threading.Thread(target=_drain, args=(fd, stop), daemon=True) for fd in (radio_m, can_m)]
    for t in drains:
        t.start()
    err_path = tmp_path / "firmware.stderr"
    with err_path.open("wb") as err:
        proc = subprocess.Popen(
            [exe, "--link", os.ttyname(radio_s), "--can", f"serial:{os.ttyname(can_s)}", "--no-signing",
             "--params", str(tmp_path / "board.parm")],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
        )  # fmt: skip
    os.close(radio_s)
    os.close(can_s)
    try:
        time.sleep(2.0)  # up and streaming on the radio
        assert proc.poll() is None, err_path.read_text()
        stop.set()
        for t in drains:
            t.join(2.0)
        os.close(radio_m)  # the radio goes away; the bus stays
        time.sleep(0.5)
        cpu0, t0 = _cpu_s(proc.pid), time.monotonic()
        time.sleep(3.0)
        cpu = (_cpu_s(proc.pid) - cpu0) / (time.monotonic() - t0)
        assert proc.poll() is None  # the board keeps running (its failsafe with it)
        text = err_path.read_text(errors="replace")
        assert text.count("link lost") == 1, text[-2000:]
        assert len(text.splitlines()) < 30, text[-2000:]  # one warning, not one per loop turn
        assert cpu < 0.5, cpu  # idle between ticks (it spun at ~1.0 before)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10.0) == 0  # and stops as usual
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5.0)
        for fd in (radio_m, can_m):
            try:
                os.close(fd)
            except OSError:
                pass


_LAUNCHER = textwrap.dedent(
    """
    import subprocess, sys, time, os
    from hil.launcher import _end_with_launcher
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"],
                             start_new_session=True, preexec_fn=_end_with_launcher(os.getpid()))
    print(child.pid, flush=True)
    time.sleep(60)
    """
)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_child_of_a_killed_launcher_does_not_outlive_it() -> None:
    """SIGKILL of the launcher (no cleanup of its own runs): its child, in a session of its own, gets
    SIGTERM from the kernel. Before, a benchmark killed mid-run left board and plant running for ever."""
    launcher = subprocess.Popen([sys.executable, "-c", _LAUNCHER], stdout=subprocess.PIPE, text=True)
    try:
        assert launcher.stdout is not None
        child_pid = int(launcher.stdout.readline())
        assert Path(f"/proc/{child_pid}").exists()
        launcher.kill()
        launcher.wait(5.0)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            try:
                state = Path(f"/proc/{child_pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
            except FileNotFoundError:
                break
            if state == "Z":  # dead, waiting for init to reap it
                break
            time.sleep(0.05)
        else:
            os.kill(child_pid, signal.SIGKILL)
            pytest.fail("the launcher's child outlived it by 5 s")
    finally:
        if launcher.poll() is None:
            launcher.kill()


def test_the_plant_stops_with_a_clear_error_when_its_bus_goes_away(tmp_path: Path) -> None:
    """The board's end of the vehicle bus closes (its process ended): the plant says so and exits 2
    with its truth log written (before: a CanOperationError traceback)."""
    exe = shutil.which("oat-hil")
    assert exe is not None
    master, slave = os.openpty()
    tty.setraw(master)
    truth = tmp_path / "truth.jsonl"
    argv = [exe, "plant", "--can", f"serial:{os.ttyname(slave)}", "--duration", "30", "--log", str(truth)]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    os.close(slave)
    try:
        time.sleep(2.0)
        assert proc.poll() is None
        os.close(master)
        _, err = proc.communicate(timeout=10.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5.0)
    text = err.decode(errors="replace")
    assert proc.returncode == 2, text
    assert "oat-hil plant: error: --can serial:" in text and "the vehicle bus failed" in text
    assert "Traceback" not in text
    assert truth.stat().st_size > 0 and truth.read_text().endswith("\n")
