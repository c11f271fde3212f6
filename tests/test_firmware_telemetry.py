"""Telemetry builders: units of common.xml, clamping, and packing through the real codec."""

from __future__ import annotations

import math

import pytest

from firmware_sim.telemetry import (
    STANDARD_GRAVITY_M_S2,
    heartbeat,
    param_value,
    scaled_imu,
    scaled_pressure,
    servo_output_raw,
    statustext,
    sys_status,
)
from protocol.mavlink_codec import MavCodec, mavlink


def _roundtrip(msg: mavlink.MAVLink_message) -> mavlink.MAVLink_message:
    tx = MavCodec(1, 1)
    rx = MavCodec(255, 190)
    out = rx.decode(tx.encode(msg))
    assert len(out) == 1
    return out[0]


def test_scaled_imu_units() -> None:
    m = _roundtrip(scaled_imu(1234, (0.0, 0.0, -STANDARD_GRAVITY_M_S2), (0.1, -0.2, 0.0), (0.2, 0.0, 0.45)))
    assert (m.xacc, m.yacc, m.zacc) == (0, 0, -1000)  # mG
    assert (m.xgyro, m.ygyro, m.zgyro) == (100, -200, 0)  # mrad/s
    assert (m.xmag, m.ymag, m.zmag) == (200, 0, 450)  # mgauss
    assert m.time_boot_ms == 1234


def test_wild_values_are_clamped_not_fatal() -> None:
    m = _roundtrip(scaled_imu(0, (1e30, -1e30, math.nan), (math.inf, 0.0, 0.0), (0.0, 0.0, 0.0)))
    assert (m.xacc, m.yacc, m.zacc, m.xgyro) == (32767, -32768, 0, 0)
    s = _roundtrip(sys_status({"gyro": True}, 5.0, 2.0, 10**9, [70000, -5]))
    assert s.load == 1000 and s.drop_rate_comm == 10000 and s.errors_comm == 65535
    assert (s.errors_count1, s.errors_count2) == (65535, 0)
    assert s.onboard_control_sensors_health == mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO


def test_scaled_pressure_units() -> None:
    m = _roundtrip(scaled_pressure(10, 111_325.0, 298.15))
    assert m.press_abs == pytest.approx(1113.25)  # hPa
    assert m.temperature == 2500  # cdegC


def test_heartbeat_is_a_submarine_with_the_armed_flag() -> None:
    m = _roundtrip(heartbeat(armed=True, failsafe=False, active=True))
    assert m.type == mavlink.MAV_TYPE_SUBMARINE
    assert m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert m.system_status == mavlink.MAV_STATE_ACTIVE
    d = _roundtrip(heartbeat(armed=False, failsafe=True, active=False))
    assert not d.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert d.system_status == mavlink.MAV_STATE_CRITICAL


def test_servo_output_raw_channels_and_statustext_chunks() -> None:
    m = _roundtrip(servo_output_raw(5_000_000, {0: 1500, 4: 1700, 7: 2500}))
    assert (m.servo1_raw, m.servo5_raw, m.servo8_raw, m.servo2_raw) == (1500, 1700, 2500, 0)
    chunks = statustext(mavlink.MAV_SEVERITY_WARNING, "x" * 120)
    assert len(chunks) == 3 and len({c.id for c in chunks}) == 1 and chunks[0].id != 0
    assert [c.chunk_seq for c in chunks] == [0, 1, 2]
    full = statustext(mavlink.MAV_SEVERITY_WARNING, "x" * 100)  # fills its last chunk
    assert [len(c.text) for c in full] == [50, 50, 0]  # an empty chunk ends it (common.xml: a NUL)
    p = _roundtrip(param_value("SYSID_MYGCS", 255, True, 30, 1))
    assert p.param_id == "SYSID_MYGCS" and p.param_value == 255.0
    assert p.param_type == mavlink.MAV_PARAM_TYPE_INT32 and (p.param_count, p.param_index) == (30, 1)
