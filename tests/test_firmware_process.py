"""A running ``oat-firmware`` process against a plain pymavlink client, over virtual null-modems.

The MAVLink side: ``oat-firmware --link PTY_A --baud 57600 --signing-key KEY`` on one end of
a baud-paced :class:`hil.vlink.VirtualNullModem`; on the other end a client built only
from pymavlink: its ``mavgen`` compiles the project's dialect XML into a temporary module
(no project code on the client side), pyserial carries the bytes, pymavlink signs them.
The CAN side: python-can's ``serial`` interface on both ends of a second null-modem
(the ``virtual`` bus cannot cross processes); the test plays the sensor nodes and reads
the ArrayCommands the board sends.

The steps build on each other (heartbeat, parameters, arming, setpoint, refusal, GCS
loss, SIGTERM), so they share one module-scoped process and run in file order.
"""

from __future__ import annotations

import importlib.util
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import serial

from firmware_sim.harness import SensorFeeder
from hil.vlink import Impairments, VirtualNullModem
from protocol.canbus import ActuatorCommand, CanNode, open_bus
from protocol.vehicle import VehicleDescription, load_vehicle

pytestmark = [pytest.mark.integration, pytest.mark.slow]

SYSID = 7
KEY = bytes(range(100, 132))
BAUD = 57600
DIALECT_XML = Path(__file__).resolve().parents[1] / "protocol" / "dialect" / "oat.xml"


def _compile_dialect(out_dir: Path) -> ModuleType:
    """pymavlink's mavgen on the project's XML, imported from a temporary file."""
    out = out_dir / "oat_client_mavlink.py"
    subprocess.run(
        [sys.executable, "-m", "pymavlink.tools.mavgen", "--lang=Python3", "--wire-protocol=2.0",
         f"--output={out}", str(DIALECT_XML)],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    spec = importlib.util.spec_from_file_location("oat_client_mavlink", out)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@dataclass
class Client:
    """A pymavlink GCS: one MAVLink object signs and sends, another parses (no shared state)."""

    mav_mod: ModuleType
    port: serial.Serial
    inbox: queue.Queue[Any] = field(default_factory=queue.Queue)
    log: list[Any] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)
    beating: threading.Event = field(default_factory=threading.Event)
    last_beat_s: float = 0.0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        m = self.mav_mod
        self.tx = m.MAVLink(self.port, srcSystem=255, srcComponent=m.MAV_COMP_ID_MISSIONPLANNER)
        self.rx = m.MAVLink(None, srcSystem=255, srcComponent=m.MAV_COMP_ID_MISSIONPLANNER)
        for mav in (self.tx, self.rx):
            mav.signing.secret_key = KEY
            mav.signing.link_id = 0
            # MAVLink 2 signing spec: 10 us units since 2015-01-01 (as mavutil's setup_signing does)
            mav.signing.timestamp = int((time.time() - 1_420_070_400) * 100_000)
        self.tx.signing.sign_outgoing = True
        self.threads = [threading.Thread(target=self._reader, daemon=True),
                        threading.Thread(target=self._heart, daemon=True)]
        for t in self.threads:
            t.start()

    def _reader(self) -> None:
        while not self.stop.is_set():
            data = self.port.read(4096)
            if data:
                for msg in self.rx.parse_buffer(data) or []:
                    if msg.get_type() != "BAD_DATA":
                        self.inbox.put((time.monotonic(), msg))

    def _heart(self) -> None:
        m = self.mav_mod
        while not self.stop.is_set():
            if self.beating.is_set():
                self.send(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
                self.last_beat_s = time.monotonic()
            self.stop.wait(0.2)  # 5 Hz: well inside the 1 s failsafe

    def send(self, msg: Any) -> None:
        with self.lock:
            self.tx.send(msg)

    def wait_for(self, pred: Callable[[Any], bool], timeout_s: float = 5.0) -> tuple[float, Any]:
        """The first received message (from now on) for which ``pred`` holds."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                t, msg = self.inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            self.log.append(msg)
            if pred(msg):
                return t, msg
        raise AssertionError(f"no matching message within {timeout_s} s")

    def drain(self) -> None:
        while not self.inbox.empty():
            self.log.append(self.inbox.get_nowait()[1])

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.mav_mod.MAVLink_command_long_message(SYSID, 1, cmd, 0, *p))

    def ack(self, cmd: int) -> Any:
        return self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd)[1]


@dataclass
class Bus:
    """The vehicle side of the CAN null-modem: sensors out, actuator commands in (one thread)."""

    vehicle: VehicleDescription
    path: str
    commands: list[tuple[float, ActuatorCommand]] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)
    feeding: threading.Event = field(default_factory=threading.Event)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self.bus = open_bus(f"serial:{self.path}")
        self.sensors = SensorFeeder(self.bus, self.vehicle)
        self.node = CanNode(self.bus, self.vehicle.can_node_ids["actuator"])
        self.feeding.set()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        next_pub = time.monotonic()
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= next_pub:
                if self.feeding.is_set():
                    self.sensors.publish()
                next_pub = now + 0.02  # 50 Hz
            got = self.node.recv(0.0)
            if isinstance(got, ActuatorCommand):
                with self.lock:
                    self.commands.append((time.monotonic(), got))

    def pwm(self) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
        with self.lock:
            if not self.commands:
                return None
            return self.commands[-1][1].thruster_pwm(self.vehicle)

    def since(self, t_s: float) -> list[tuple[float, ActuatorCommand]]:
        with self.lock:
            return [c for c in self.commands if c[0] >= t_s]

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5.0)
        self.bus.shutdown()


@dataclass
class Rig:
    client: Client
    bus: Bus
    proc: subprocess.Popen[bytes]
    params_path: Path
    mav: ModuleType
    vehicle: VehicleDescription


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    exe = shutil.which("oat-firmware")
    assert exe is not None, "oat-firmware entry point not installed (pip install -e .)"
    tmp = tmp_path_factory.mktemp("fw-process")
    mav = _compile_dialect(tmp)
    key_path = tmp / "signing.key"
    key_path.write_text(KEY.hex() + "\n")
    os.chmod(key_path, 0o600)
    params_path = tmp / "board.parm"
    vehicle = load_vehicle()
    with (
        VirtualNullModem(Impairments(baud=BAUD)) as mav_modem,
        VirtualNullModem(Impairments(baud=0)) as can_modem,
    ):
        log = (tmp / "firmware.log").open("wb")
        proc = subprocess.Popen(
            [exe, "--link", mav_modem.paths[0], "--baud", str(BAUD), "--can", f"serial:{can_modem.paths[0]}",
             "--params", str(params_path), "--signing-key", str(key_path), "--sysid", str(SYSID), "-v"],
            stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        port = serial.Serial(mav_modem.paths[1], baudrate=BAUD, timeout=0.05)
        client = Client(mav, port)
        bus = Bus(vehicle, can_modem.paths[1])
        client.beating.set()
        try:
            yield Rig(client, bus, proc, params_path, mav, vehicle)
        finally:
            client.stop.set()
            for t in client.threads:
                t.join(5.0)
            bus.close()
            port.close()
            if proc.poll() is None:
                proc.kill()
                proc.wait(5.0)
            log.close()
            if proc.returncode not in (0, None):
                print((tmp / "firmware.log").read_text(errors="replace")[-3000:])


def test_heartbeat_is_a_signed_submarine(rig: Rig) -> None:
    m = rig.mav
    _, hb = rig.client.wait_for(lambda x: x.get_type() == "HEARTBEAT" and x.get_srcSystem() == SYSID, 10.0)
    assert hb.type == m.MAV_TYPE_SUBMARINE
    assert hb.get_signed()  # the board signs what it sends


def test_whole_parameter_list_with_consistent_count_and_index(rig: Rig) -> None:
    c, m = rig.client, rig.mav
    c.drain()
    c.send(m.MAVLink_param_request_list_message(SYSID, 1))
    _, first = c.wait_for(lambda x: x.get_type() == "PARAM_VALUE")
    seen = {first.param_index: first}
    while len(seen) < first.param_count:
        _, p = c.wait_for(lambda x: x.get_type() == "PARAM_VALUE")
        assert p.param_index not in seen  # each index exactly once
        seen[p.param_index] = p
    assert sorted(seen) == list(range(first.param_count))
    assert {p.param_count for p in seen.values()} == {first.param_count}
    names = {p.param_id for p in seen.values()}
    assert {"SYSID_THISMAV", "FS_GCS_TIMEOUT", "MOT_PWM_MIN", "SERVO5_TRIM"} <= names
    assert next(p for p in seen.values() if p.param_id == "SYSID_THISMAV").param_value == 1.0


def test_set_read_back_and_out_of_range_refused(rig: Rig) -> None:
    c, m = rig.client, rig.mav
    c.drain()
    c.send(m.MAVLink_param_set_message(SYSID, 1, b"SR0_EXT_STAT", 2.0, m.MAV_PARAM_TYPE_REAL32))
    _, pv = c.wait_for(lambda x: x.get_type() == "PARAM_VALUE" and x.param_id == "SR0_EXT_STAT")
    assert pv.param_value == 2.0
    c.send(m.MAVLink_param_request_read_message(SYSID, 1, b"SR0_EXT_STAT", -1))
    _, pv = c.wait_for(lambda x: x.get_type() == "PARAM_VALUE" and x.param_id == "SR0_EXT_STAT")
    assert pv.param_value == 2.0
    assert "SR0_EXT_STAT 2.0" in rig.params_path.read_text()  # persisted
    c.send(m.MAVLink_param_set_message(SYSID, 1, b"FS_SENS_TIMEOUT", 99.0, m.MAV_PARAM_TYPE_REAL32))
    _, pv = c.wait_for(lambda x: x.get_type() == "PARAM_VALUE" and x.param_id == "FS_SENS_TIMEOUT")
    assert pv.param_value == 0.5  # refused: the old value comes back
    _, text = c.wait_for(lambda x: x.get_type() == "STATUSTEXT" and "FS_SENS_TIMEOUT" in x.text)
    assert "out of range" in text.text


def test_unsigned_and_wrongly_signed_arm_commands_are_ignored(rig: Rig) -> None:
    c, m = rig.client, rig.mav
    time.sleep(0.3)
    unsigned = m.MAVLink(rig.client.port, srcSystem=255, srcComponent=m.MAV_COMP_ID_MISSIONPLANNER)
    wrong = m.MAVLink(rig.client.port, srcSystem=255, srcComponent=m.MAV_COMP_ID_MISSIONPLANNER)
    wrong.signing.secret_key = bytes(32)
    wrong.signing.sign_outgoing = True
    wrong.signing.timestamp = int((time.time() - 1_420_070_400) * 100_000)
    arm = m.MAVLink_command_long_message(SYSID, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    c.drain()
    with c.lock:
        unsigned.send(arm)
        wrong.send(arm)
    time.sleep(0.8)
    c.drain()
    assert not [x for x in c.log if x.get_type() == "COMMAND_ACK"]
    _, hb = c.wait_for(lambda x: x.get_type() == "HEARTBEAT" and x.get_srcSystem() == SYSID, 3.0)
    assert not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    c.log.clear()


def test_arm_accepted_when_samples_flow(rig: Rig) -> None:
    c, m = rig.client, rig.mav
    time.sleep(0.3)  # samples at 50 Hz are flowing since the start
    c.drain()
    c.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(m.MAV_CMD_COMPONENT_ARM_DISARM).result == m.MAV_RESULT_ACCEPTED
    _, hb = c.wait_for(lambda x: x.get_type() == "HEARTBEAT" and x.get_srcSystem() == SYSID)
    assert hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED


def _send_setpoints(rig: Rig, force: list[float], angle: list[float], duration_s: float, seq0: int) -> int:
    m = rig.mav
    seq = seq0
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        seq += 1
        rig.client.send(m.MAVLink_oat_vector_setpoint_message(
            SYSID, 1, int(time.monotonic() * 1e6), seq, force, angle, 0))
        time.sleep(0.05)  # 20 Hz
    return seq


FORCE = [2.0, -1.0, 0.5, -3.0]
ANGLE = [0.3, -0.5, 0.7, 0.0]  # servo pulses below 2048 us: exact in the bus's float16


def test_setpoint_gives_the_curve_pwm_on_the_bus_and_in_servo_output_raw(rig: Rig) -> None:
    c, v = rig.client, rig.vehicle
    _send_setpoints(rig, FORCE, ANGLE, 0.6, 0)
    want_esc = tuple(float(round(v.esc.pwm_from_thrust(f))) for f in FORCE)
    want_servo = tuple(float(round(v.servo.pwm_from_angle(i, a))) for i, a in enumerate(ANGLE))
    assert rig.bus.pwm() == (want_esc, want_servo)
    c.drain()
    _, raw = c.wait_for(lambda x: x.get_type() == "SERVO_OUTPUT_RAW")
    for th, e, s in zip(v.thrusters, want_esc, want_servo, strict=True):
        assert getattr(raw, f"servo{th.esc_channel + 1}_raw") == e
        assert getattr(raw, f"servo{th.servo_channel + 1}_raw") == s


def test_arm_refused_with_a_reason_when_samples_stop(rig: Rig) -> None:
    c, m = rig.client, rig.mav
    c.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert c.ack(m.MAV_CMD_COMPONENT_ARM_DISARM).result == m.MAV_RESULT_ACCEPTED
    rig.bus.feeding.clear()
    time.sleep(0.8)  # past FS_SENS_TIMEOUT (0.5 s)
    c.drain()
    c.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(m.MAV_CMD_COMPONENT_ARM_DISARM).result == m.MAV_RESULT_FAILED
    _, text = c.wait_for(lambda x: x.get_type() == "STATUSTEXT" and x.text.startswith("Arm refused"))
    assert "IMU not fresh" in text.text
    rig.bus.feeding.set()
    time.sleep(0.3)


def test_heartbeat_loss_gives_neutral_within_timeout_plus_a_tick_and_disarms(rig: Rig) -> None:
    c, m, v = rig.client, rig.mav, rig.vehicle
    c.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(m.MAV_CMD_COMPONENT_ARM_DISARM).result == m.MAV_RESULT_ACCEPTED
    seq = _send_setpoints(rig, FORCE, ANGLE, 0.3, 100)
    neutral = (float(v.esc.pwm_neutral_us),) * 4
    assert rig.bus.pwm() is not None and rig.bus.pwm()[0] != neutral  # type: ignore[index]
    c.beating.clear()
    time.sleep(0.25)  # the heartbeat thread may be inside one last beat
    last_beat = c.last_beat_s
    seq = _send_setpoints(rig, FORCE, ANGLE, 1.8, seq)  # setpoints keep coming: only the heartbeats stop
    after = rig.bus.since(last_beat)
    first_neutral = next(t for t, cmd in after if cmd.thruster_pwm(v)[0] == neutral)
    delay = first_neutral - last_beat
    print(f"GCS heartbeat loss -> neutral after {delay:.3f} s (FS_GCS_TIMEOUT 1.0 s, failsafe tick 0.1 s)")
    # 1.0 s timeout + one 10 Hz failsafe tick on the board; + 0.1 s for the pty hops, the CAN
    # serial line and the scheduling of three processes on a shared 2-core machine
    assert 1.0 <= delay <= 1.0 + 0.1 + 0.1
    assert all(cmd.thruster_pwm(v)[0] == neutral for t, cmd in after if t > first_neutral)
    c.drain()
    _, hb = c.wait_for(lambda x: x.get_type() == "HEARTBEAT" and x.get_srcSystem() == SYSID)
    assert not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    texts = [x.text for x in c.log if x.get_type() == "STATUSTEXT"]
    assert "Failsafe: GCS heartbeat lost" in texts
    assert any(x.startswith("Disarmed by failsafe") for x in texts)


def test_sigterm_sends_neutral_then_exits_zero(rig: Rig) -> None:
    c, m, v = rig.client, rig.mav, rig.vehicle
    c.beating.set()
    time.sleep(0.5)
    c.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert c.ack(m.MAV_CMD_COMPONENT_ARM_DISARM).result == m.MAV_RESULT_ACCEPTED  # re-armed only on command
    _send_setpoints(rig, FORCE, ANGLE, 0.3, 1000)
    neutral = (float(v.esc.pwm_neutral_us),) * 4
    assert rig.bus.pwm()[0] != neutral  # type: ignore[index]
    t_term = time.monotonic()
    rig.proc.send_signal(signal.SIGTERM)
    assert rig.proc.wait(10.0) == 0
    time.sleep(0.2)
    after = rig.bus.since(t_term)
    assert after and after[-1][1].thruster_pwm(v)[0] == neutral
