"""Telemetry: the board's MAVLink messages built from its state, in the units common.xml states.

Pure builders (state in, generated message object out) and the table of streams
with the parameter that sets each one's default rate. Values are clamped to their
field types, so no sensor value, however wild, can make packing fail.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from protocol.generated import oat as mavlink
from protocol.mavlink_codec import STATUSTEXT_LEN
from protocol.units import STANDARD_GRAVITY_M_S2  # the "g" of SCALED_IMU's mG unit

__all__ = [
    "STANDARD_GRAVITY_M_S2",
    "STATUSTEXT_LEN",
    "STREAMS",
    "SYS_SENSORS",
    "StreamSpec",
    "command_ack",
    "heartbeat",
    "param_value",
    "scaled_imu",
    "scaled_pressure",
    "servo_output_raw",
    "statustext",
    "stream_rates_from_params",
    "sys_status",
]

_ZERO_C_K = 273.15

_INT16 = (-32768, 32767)
_UINT16 = (0, 65535)


@dataclass(frozen=True)
class StreamSpec:
    """A periodic telemetry stream: message name and id, and the parameter of its default rate."""

    name: str
    msg_id: int
    rate_param: str


STREAMS: tuple[StreamSpec, ...] = (
    StreamSpec("SCALED_IMU", mavlink.MAVLINK_MSG_ID_SCALED_IMU, "SR0_RAW_SENS"),
    StreamSpec("SCALED_PRESSURE", mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE, "SR0_PRESSURE"),
    StreamSpec("SYS_STATUS", mavlink.MAVLINK_MSG_ID_SYS_STATUS, "SR0_EXT_STAT"),
    StreamSpec("SERVO_OUTPUT_RAW", mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, "SR0_RC_CHAN"),
)

# The sensors this board reports in SYS_STATUS (MAV_SYS_STATUS_SENSOR bits, common.xml).
SYS_SENSORS: dict[str, int] = {
    "gyro": mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO,
    "accel": mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
    "mag": mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG,
    "pressure": mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE,
    "motors": mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS,
}


def stream_rates_from_params(values: Mapping[str, float]) -> dict[str, float]:
    """Default rate in Hz of every stream (and HEARTBEAT, fixed at 1 Hz) from parameter values."""
    rates = {s.name: float(values[s.rate_param]) for s in STREAMS}
    rates["HEARTBEAT"] = 1.0
    return rates


def _clamp(value: float, bounds: tuple[int, int]) -> int:
    if not math.isfinite(value):
        return 0
    return int(min(max(round(value), bounds[0]), bounds[1]))


def _u16(value: float) -> int:
    return _clamp(value, _UINT16)


def heartbeat(armed: bool, failsafe: bool, active: bool) -> mavlink.MAVLink_heartbeat_message:
    """HEARTBEAT of a submarine: armed flag, and STANDBY / ACTIVE / CRITICAL state."""
    base_mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        base_mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    if failsafe:
        state = mavlink.MAV_STATE_CRITICAL
    elif active:
        state = mavlink.MAV_STATE_ACTIVE
    else:
        state = mavlink.MAV_STATE_STANDBY
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_AUTOPILOT_GENERIC, base_mode, 0, state, 3
    )


def sys_status(
    healthy: Mapping[str, bool],
    load: float,
    drop_rate: float,
    errors_comm: int,
    errors_count: Sequence[int],
) -> mavlink.MAVLink_sys_status_message:
    """SYS_STATUS: sensor presence/health bits, load (0..1), comm drop rate (0..1) and drop counters.

    ``errors_count`` are the four autopilot-specific counters (see docs/firmware.md).
    """
    present = 0
    health = 0
    for name, bit in SYS_SENSORS.items():
        present |= bit
        if healthy.get(name, False):
            health |= bit
    counts = [_u16(c) for c in errors_count] + [0] * (4 - len(errors_count))
    return mavlink.MAVLink_sys_status_message(
        present,
        present,
        health,
        _clamp(load * 1000.0, (0, 1000)),  # permille
        65535,
        -1,
        -1,  # no battery monitor: UINT16_MAX / -1 = "not sent"
        _clamp(drop_rate * 10000.0, (0, 10000)),  # c%
        _u16(errors_comm),
        counts[0],
        counts[1],
        counts[2],
        counts[3],
    )


def scaled_imu(
    time_boot_ms: int,
    accel_m_s2: Sequence[float],
    gyro_rad_s: Sequence[float],
    mag_gauss: Sequence[float],
) -> mavlink.MAVLink_scaled_imu_message:
    """SCALED_IMU: acceleration in mG, rates in mrad/s, field in mgauss (int16, clamped)."""
    acc = [_clamp(a / STANDARD_GRAVITY_M_S2 * 1000.0, _INT16) for a in accel_m_s2]
    gyr = [_clamp(g * 1000.0, _INT16) for g in gyro_rad_s]
    mag = [_clamp(m * 1000.0, _INT16) for m in mag_gauss]
    return mavlink.MAVLink_scaled_imu_message(
        int(time_boot_ms) & 0xFFFFFFFF,
        acc[0],
        acc[1],
        acc[2],
        gyr[0],
        gyr[1],
        gyr[2],
        mag[0],
        mag[1],
        mag[2],
        0,  # temperature 0: not provided (common.xml)
    )


def scaled_pressure(
    time_boot_ms: int, pressure_pa: float, temperature_k: float
) -> mavlink.MAVLink_scaled_pressure_message:
    """SCALED_PRESSURE: absolute pressure in hPa, temperature in cdegC."""
    press_hpa = pressure_pa / 100.0 if math.isfinite(pressure_pa) else 0.0
    temp_cdeg = (temperature_k - _ZERO_C_K) * 100.0
    if temp_cdeg == 0.0:
        temp_cdeg = 1.0  # common.xml: 0 means "no temperature"; a real 0 C is sent as 0.01 C
    return mavlink.MAVLink_scaled_pressure_message(
        int(time_boot_ms) & 0xFFFFFFFF, press_hpa, 0.0, _clamp(temp_cdeg, _INT16), 0
    )


def servo_output_raw(time_usec: int, channels: Mapping[int, int]) -> mavlink.MAVLink_servo_output_raw_message:
    """SERVO_OUTPUT_RAW: the pulse of output channel n (0-based) in servo{n+1}_raw, 0 for unused."""
    raw = [0] * 16
    for ch, pwm in channels.items():
        if 0 <= ch < 16:
            raw[ch] = _u16(pwm)
    return mavlink.MAVLink_servo_output_raw_message(int(time_usec) & 0xFFFFFFFF, 0, *raw)


def statustext(severity: int, text: str) -> list[mavlink.MAVLink_statustext_message]:
    """STATUSTEXT, split into 50-character chunks (``id``/``chunk_seq``) when longer."""
    data = text.encode("ascii", "replace")
    if len(data) <= STATUSTEXT_LEN:
        return [mavlink.MAVLink_statustext_message(severity, data, 0, 0)]
    msg_id = (zlib.crc32(data) & 0xFFFE) + 1  # any non-zero id groups the chunks
    chunks = [data[i : i + STATUSTEXT_LEN] for i in range(0, len(data), STATUSTEXT_LEN)]
    if len(chunks[-1]) == STATUSTEXT_LEN:  # the last one fills the field: an empty chunk ends the text
        chunks.append(b"")
    return [mavlink.MAVLink_statustext_message(severity, c, msg_id, k) for k, c in enumerate(chunks)]


def param_value(
    name: str, value: float, is_int: bool, count: int, index: int
) -> mavlink.MAVLink_param_value_message:
    """PARAM_VALUE; integers as C-cast floats (ArduPilot's convention)."""
    ptype = mavlink.MAV_PARAM_TYPE_INT32 if is_int else mavlink.MAV_PARAM_TYPE_REAL32
    return mavlink.MAVLink_param_value_message(name.encode("ascii"), float(value), ptype, count, index)


def command_ack(
    command: int, result: int, target_system: int, target_component: int
) -> mavlink.MAVLink_command_ack_message:
    """COMMAND_ACK addressed to the requester."""
    return mavlink.MAVLink_command_ack_message(
        command & 0xFFFF, result, 0, 0, target_system, target_component
    )
