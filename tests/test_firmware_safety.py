"""Arming checks and failsafes on an injected clock."""

from __future__ import annotations

from firmware_sim.safety import Failsafe, SafetyConfig, SafetyMonitor


def _fed(now_s: float) -> SafetyMonitor:
    s = SafetyMonitor(SafetyConfig())
    s.note_gcs_heartbeat(now_s)
    s.note_imu(now_s)
    s.note_pressure(now_s)
    return s


def test_arming_needs_fresh_sensors_and_a_gcs() -> None:
    s = SafetyMonitor(SafetyConfig())
    r = s.request_arm(0.0)
    assert not r.accepted and "IMU" in r.reason
    s.note_imu(0.0)
    r = s.request_arm(0.0)
    assert not r.accepted and "pressure" in r.reason
    s.note_pressure(0.0)
    r = s.request_arm(0.0)
    assert not r.accepted and "GCS" in r.reason
    s.note_gcs_heartbeat(0.0)
    assert s.request_arm(0.1).accepted and s.armed


def test_stale_sensors_refuse_arming_with_a_reason() -> None:
    s = _fed(0.0)
    r = s.request_arm(0.6)  # FS_SENS_TIMEOUT default 0.5 s
    assert not r.accepted and "not fresh" in r.reason and not s.armed


def test_gcs_loss_disarms_after_the_timeout_and_rearm_needs_a_command() -> None:
    s = _fed(0.0)
    assert s.request_arm(0.0).accepted
    t = 0.0
    disarmed_at = None
    while t < 2.0:
        t = round(t + 0.1, 10)  # 10 Hz failsafe ticks
        s.note_imu(t)
        s.note_pressure(t)
        s.note_setpoint(t)
        events = s.check(t)
        if any(e.disarmed for e in events):
            disarmed_at = t
            assert any(e.failsafe is Failsafe.GCS_LOST and e.raised for e in events)
            break
    assert disarmed_at is not None and 1.0 < disarmed_at <= 1.0 + 0.1 + 1e-9
    assert not s.armed
    s.note_gcs_heartbeat(t + 0.1)
    events = s.check(t + 0.1)
    assert any(e.failsafe is Failsafe.GCS_LOST and not e.raised for e in events)
    assert not s.armed  # cleared, but still disarmed until commanded
    assert s.request_arm(t + 0.1).accepted


def test_setpoint_stale_only_while_armed() -> None:
    s = _fed(0.0)
    for k in range(1, 30):
        t = k * 0.1
        s.note_gcs_heartbeat(t)
        s.note_imu(t)
        s.note_pressure(t)
        assert not any(e.disarmed for e in s.check(t))  # disarmed: no setpoints needed
    assert s.request_arm(3.0).accepted
    disarm_t = None
    for k in range(31, 60):
        t = k * 0.1
        s.note_gcs_heartbeat(t)
        s.note_imu(t)
        s.note_pressure(t)
        if any(e.disarmed for e in s.check(t)):
            disarm_t = t
            break
    assert disarm_t is not None and 4.0 < disarm_t <= 4.1 + 1e-9
    assert s.failsafe_disarms == 1


def test_disabled_gcs_failsafe_and_arming_check() -> None:
    s = SafetyMonitor(SafetyConfig(gcs_failsafe_enabled=False, arming_check=False))
    assert s.request_arm(0.0).accepted  # ARMING_CHECK=0 skips the checks
    s.note_imu(5.0)
    s.note_pressure(5.0)
    s.note_setpoint(5.0)
    assert Failsafe.GCS_LOST not in s.conditions(5.0)
