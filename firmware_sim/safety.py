"""Arming checks and the failsafe state machine, on an injected clock.

States: DISARMED <-> ARMED. Arming needs an explicit command and passes the checks
(fresh IMU and pressure samples, a GCS heartbeat within FS_GCS_TIMEOUT, no failsafe
active); disarming is always accepted. The failsafe check (10 Hz on the board) raises
a failsafe when GCS heartbeats stop (FS_GCS_ENABLE), when setpoints stop while armed,
or when the IMU or pressure sensor goes silent; an active failsafe disarms, and the
board then outputs neutral. A cleared failsafe does not re-arm: that takes a new command.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from firmware_sim.params import ParamTable

__all__ = [
    "ArmResult",
    "Failsafe",
    "SafetyConfig",
    "SafetyEvent",
    "SafetyMonitor",
]


class Failsafe(enum.Enum):
    """Why the board refuses to drive the thrusters."""

    GCS_LOST = "GCS heartbeat lost"
    SETPOINT_STALE = "setpoints stale"
    IMU_SILENT = "IMU silent"
    PRESSURE_SILENT = "pressure sensor silent"


@dataclass(frozen=True)
class SafetyConfig:
    """The safety parameters (FS_*, ARMING_CHECK), in SI units."""

    gcs_failsafe_enabled: bool = True
    gcs_timeout_s: float = 1.0
    setpoint_timeout_s: float = 1.0
    sensor_timeout_s: float = 0.5
    arming_check: bool = True

    @classmethod
    def from_params(cls, params: ParamTable) -> SafetyConfig:
        """Read FS_GCS_ENABLE, FS_GCS_TIMEOUT, FS_SETPT_TIMEOUT, FS_SENS_TIMEOUT, ARMING_CHECK."""
        return cls(
            gcs_failsafe_enabled=bool(params.get_int("FS_GCS_ENABLE")),
            gcs_timeout_s=params.get("FS_GCS_TIMEOUT"),
            setpoint_timeout_s=params.get("FS_SETPT_TIMEOUT"),
            sensor_timeout_s=params.get("FS_SENS_TIMEOUT"),
            arming_check=bool(params.get_int("ARMING_CHECK")),
        )


@dataclass(frozen=True)
class ArmResult:
    """The answer to an arm or disarm request: accepted, or refused with a reason."""

    accepted: bool
    reason: str = ""


@dataclass(frozen=True)
class SafetyEvent:
    """A failsafe raised or cleared, or a disarm it caused; ``text`` is for STATUSTEXT."""

    t_s: float
    failsafe: Failsafe | None
    raised: bool
    disarmed: bool
    text: str


def _age(now_s: float, last_s: float | None) -> float:
    return math.inf if last_s is None else now_s - last_s


def _fmt_age(age_s: float) -> str:
    return "never" if math.isinf(age_s) else f"{age_s:.2f} s ago"


@dataclass
class SafetyMonitor:
    """Arming state and failsafes; every method takes the current time ``now_s``."""

    config: SafetyConfig = field(default_factory=SafetyConfig)
    armed: bool = False
    armed_at_s: float | None = None
    last_gcs_heartbeat_s: float | None = None
    last_setpoint_s: float | None = None
    last_imu_s: float | None = None
    last_pressure_s: float | None = None
    active: frozenset[Failsafe] = frozenset()
    failsafe_disarms: int = 0

    # ---------------------------------------------------------- inputs

    def note_gcs_heartbeat(self, now_s: float) -> None:
        """A heartbeat from the configured GCS arrived."""
        self.last_gcs_heartbeat_s = now_s

    def note_setpoint(self, now_s: float) -> None:
        """A valid setpoint arrived."""
        self.last_setpoint_s = now_s

    def note_imu(self, now_s: float) -> None:
        """A valid IMU sample arrived."""
        self.last_imu_s = now_s

    def note_pressure(self, now_s: float) -> None:
        """A valid pressure sample arrived."""
        self.last_pressure_s = now_s

    # ---------------------------------------------------------- state

    def conditions(self, now_s: float) -> frozenset[Failsafe]:
        """The failsafe conditions true at ``now_s`` (pure: does not change the state)."""
        c = self.config
        out: set[Failsafe] = set()
        if c.gcs_failsafe_enabled and _age(now_s, self.last_gcs_heartbeat_s) > c.gcs_timeout_s:
            out.add(Failsafe.GCS_LOST)
        if _age(now_s, self.last_imu_s) > c.sensor_timeout_s:
            out.add(Failsafe.IMU_SILENT)
        if _age(now_s, self.last_pressure_s) > c.sensor_timeout_s:
            out.add(Failsafe.PRESSURE_SILENT)
        if self.armed:
            since = self.last_setpoint_s
            if self.armed_at_s is not None and (since is None or since < self.armed_at_s):
                since = self.armed_at_s  # the GCS gets a full timeout after arming to start sending
            if _age(now_s, since) > c.setpoint_timeout_s:
                out.add(Failsafe.SETPOINT_STALE)
        return frozenset(out)

    def arming_refusal(self, now_s: float) -> str | None:
        """Why arming would be refused at ``now_s``, or None when it would be accepted."""
        c = self.config
        if not c.arming_check:
            return None
        imu_age = _age(now_s, self.last_imu_s)
        if imu_age > c.sensor_timeout_s:
            return f"IMU not fresh (last {_fmt_age(imu_age)})"
        p_age = _age(now_s, self.last_pressure_s)
        if p_age > c.sensor_timeout_s:
            return f"pressure not fresh (last {_fmt_age(p_age)})"
        hb_age = _age(now_s, self.last_gcs_heartbeat_s)
        if hb_age > c.gcs_timeout_s:
            return f"no GCS heartbeat (last {_fmt_age(hb_age)})"
        active = self.conditions(now_s)
        if active:
            return "failsafe active: " + ", ".join(sorted(f.value for f in active))
        return None

    def request_arm(self, now_s: float) -> ArmResult:
        """An explicit arm command: arm if the checks pass."""
        if self.armed:
            return ArmResult(True, "already armed")
        reason = self.arming_refusal(now_s)
        if reason is not None:
            return ArmResult(False, reason)
        self.armed = True
        self.armed_at_s = now_s
        self.active = frozenset()
        return ArmResult(True)

    def request_disarm(self, now_s: float) -> ArmResult:
        """An explicit disarm command: always accepted."""
        self.armed = False
        self.armed_at_s = None
        return ArmResult(True)

    def check(self, now_s: float) -> list[SafetyEvent]:
        """The periodic failsafe check: update the active set, disarm on a new failsafe."""
        now_active = self.conditions(now_s)
        events: list[SafetyEvent] = []
        raised = now_active - self.active
        cleared = self.active - now_active
        disarm = self.armed and bool(now_active)
        for fs in sorted(raised, key=lambda f: f.value):
            events.append(SafetyEvent(now_s, fs, True, False, f"Failsafe: {fs.value}"))
        for fs in sorted(cleared, key=lambda f: f.value):
            events.append(SafetyEvent(now_s, fs, False, False, f"Failsafe cleared: {fs.value}"))
        if disarm:
            self.armed = False
            self.armed_at_s = None
            self.failsafe_disarms += 1
            why = ", ".join(sorted(f.value for f in now_active))
            events.append(SafetyEvent(now_s, None, True, True, f"Disarmed by failsafe: {why}"))
        self.active = now_active
        return events
