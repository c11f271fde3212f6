"""The board's parameter table: ArduPilot-style names, types, ranges, defaults, persistence.

The table is ordered (the MAVLink parameter protocol addresses parameters by index
as well as by name, so the order is part of the contract). Values persist to a file
in the ``NAME VALUE`` format of ArduPilot/MAVProxy ``.parm`` files, written
atomically (temporary file, fsync, rename), so a crash never leaves a torn file.
Integer parameters travel in PARAM_VALUE as C-cast floats (ArduPilot's convention,
``MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT``).
"""

from __future__ import annotations

import logging
import math
import os
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from firmware_sim.errors import ParamError, ParamFileError
from protocol.units import FRESH_WATER_DENSITY_KG_M3
from protocol.vehicle import VehicleDescription

__all__ = [
    "PARAM_ID_MAX_LEN",
    "ParamSpec",
    "ParamTable",
    "default_param_specs",
    "servo_param_prefix",
]

logger = logging.getLogger(__name__)

PARAM_ID_MAX_LEN = 16  # MAVLink PARAM_VALUE.param_id is char[16]

ParamKind = Literal["int", "float"]


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, type, inclusive range, default and a one-line meaning."""

    name: str
    kind: ParamKind
    default: float
    min_value: float
    max_value: float
    description: str
    units: str = ""

    def __post_init__(self) -> None:
        if not self.name or len(self.name) > PARAM_ID_MAX_LEN or not self.name.isascii():
            raise ParamError(self.name, f"name must be 1..{PARAM_ID_MAX_LEN} ASCII characters")
        if not self.min_value <= self.default <= self.max_value:
            raise ParamError(
                self.name, f"default {self.default} outside [{self.min_value}, {self.max_value}]"
            )
        if self.kind == "int" and not float(self.default).is_integer():
            raise ParamError(self.name, "integer parameter with a fractional default")

    def check(self, value: float) -> float:
        """Validate ``value`` for this parameter and return it normalised; raise :class:`ParamError`."""
        if isinstance(value, bool):
            value = float(value)
        if not isinstance(value, int | float) or not math.isfinite(value):
            raise ParamError(self.name, f"value {value!r} is not a finite number")
        if self.kind == "int":
            if not float(value).is_integer():
                raise ParamError(self.name, f"value {value} is not an integer")
            value = float(int(value))
        else:
            value = float(value)
        if not self.min_value <= value <= self.max_value:
            span = f"{_fmt(self.min_value)}..{_fmt(self.max_value)}"
            raise ParamError(self.name, f"{_fmt(value)} out of range {span}")
        return value


def _fmt(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:g}"


def servo_param_prefix(channel: int) -> str:
    """ArduPilot's name prefix for output channel ``channel`` (0-based): ``SERVO{channel + 1}_``."""
    return f"SERVO{channel + 1}_"


def default_param_specs(vehicle: VehicleDescription) -> tuple[ParamSpec, ...]:
    """The board's parameters; actuator defaults come from the vehicle description."""
    esc = vehicle.esc
    servo = vehicle.servo
    mid_us = 0.5 * (servo.pwm_min_us + servo.pwm_max_us)
    specs: list[ParamSpec] = [
        ParamSpec("SYSID_THISMAV", "int", 1, 1, 255, "MAVLink system id of this board (applies at restart)"),
        ParamSpec("SYSID_MYGCS", "int", 255, 1, 255, "MAVLink system id of the ground station"),
        ParamSpec("SYSID_ENFORCE", "int", 1, 0, 1, "1: accept commands and setpoints only from SYSID_MYGCS"),
        ParamSpec("ARMING_CHECK", "int", 1, 0, 1, "1: arm only with fresh sensors, a GCS, no failsafe"),
        ParamSpec("FS_GCS_ENABLE", "int", 1, 0, 1, "1: neutral and disarm when GCS heartbeats stop"),
        # DESIGN section 11: 1 s default (ArduSub's FS_GCS_TIMEOUT is 5 s).
        ParamSpec("FS_GCS_TIMEOUT", "float", 1.0, 0.2, 30.0, "GCS heartbeat timeout", "s"),
        # DESIGN section 11: setpoints stopping for longer than 1 s is a failsafe.
        ParamSpec("FS_SETPT_TIMEOUT", "float", 1.0, 0.1, 30.0, "setpoint timeout while armed", "s"),
        ParamSpec("FS_SENS_TIMEOUT", "float", 0.5, 0.05, 10.0, "IMU / pressure sample timeout", "s"),
        # Stream rates (ArduPilot SRn_ groups): RAW_SENS = SCALED_IMU, EXT_STAT = SYS_STATUS,
        # RC_CHAN = SERVO_OUTPUT_RAW; PRESSURE (ours: ArduPilot puts it in RAW_SENS) = SCALED_PRESSURE,
        # apart so that depth can run slower than the IMU. Budget: docs/firmware.md.
        ParamSpec("SR0_RAW_SENS", "float", 20.0, 0.0, 50.0, "SCALED_IMU rate", "Hz"),
        ParamSpec("SR0_PRESSURE", "float", 10.0, 0.0, 50.0, "SCALED_PRESSURE rate", "Hz"),
        ParamSpec("SR0_EXT_STAT", "float", 1.0, 0.0, 10.0, "SYS_STATUS rate", "Hz"),
        ParamSpec("SR0_RC_CHAN", "float", 5.0, 0.0, 50.0, "SERVO_OUTPUT_RAW rate", "Hz"),
        ParamSpec("MOT_PWM_MIN", "int", esc.pwm_min_us, 1000, esc.pwm_neutral_us, "lowest ESC pulse", "us"),
        ParamSpec("MOT_PWM_MAX", "int", esc.pwm_max_us, esc.pwm_neutral_us, 2000, "highest ESC pulse", "us"),
        # fresh water at 25 C (the pool, protocol.units); for the GCS's depth from pressure.
        ParamSpec(
            "WATER_DENSITY",
            "float",
            FRESH_WATER_DENSITY_KG_M3,
            950.0,
            1100.0,
            "water density for depth",
            "kg/m^3",
        ),
    ]
    for i, thruster in enumerate(vehicle.thrusters):
        p = servo_param_prefix(thruster.servo_channel)
        specs += [
            ParamSpec(
                f"{p}MIN",
                "int",
                servo.pwm_min_us,
                servo.pwm_min_us,
                servo.pwm_max_us,
                f"{thruster.name} servo lowest pulse",
                "us",
            ),
            ParamSpec(
                f"{p}MAX",
                "int",
                servo.pwm_max_us,
                servo.pwm_min_us,
                servo.pwm_max_us,
                f"{thruster.name} servo highest pulse",
                "us",
            ),
            ParamSpec(
                f"{p}TRIM",
                "int",
                mid_us + servo.trim_us[i],
                servo.pwm_min_us,
                servo.pwm_max_us,
                f"{thruster.name} servo pulse at zero tilt",
                "us",
            ),
            ParamSpec(
                f"{p}REVERSED",
                "int",
                int(servo.reversed[i]),
                0,
                1,
                f"{thruster.name} servo direction reversed",
            ),
        ]
    # (after the servo groups: the parameter indices before them are unchanged)
    # SCALED_IMU at SR0_RAW_SENS carries one of every INS_RATE_HZ / SR0_RAW_SENS bus samples
    # (100 / 20 = 5 with the defaults). The newest sample alone aliases the vehicle's motion
    # within the period and keeps a single sample's noise; the mean of the period's samples is
    # what the velocity integration wants (a boxcar decimation, as the DroneCAN RawIMU's
    # accelerometer_integral carries). The gyro stays the newest sample: the rate feedback
    # wants it without the half-period lag of a mean (docs/groundstation.md, "IMU decimation").
    specs += [
        ParamSpec("INS_ACC_MEAN", "int", 1, 0, 1,
                  "1: SCALED_IMU's acceleration is the mean of the IMU samples since the last one; "
                  "0: the newest"),
        # the IMU node's publish rate on the bus (hil.plant_node.PlantNodeConfig.imu_hz: 100 Hz); the
        # GCS scales the accelerometer's per-sample noise by 1/sqrt(INS_RATE_HZ / SR0_RAW_SENS)
        ParamSpec("INS_RATE_HZ", "float", 100.0, 1.0, 1000.0, "IMU sample rate on the vehicle bus", "Hz"),
        # Ours (docs/firmware.md, "A missing setpoint"): in real time a setpoint 1.2 periods late
        # is stood in for by the last two carried on, for at most this many periods; 0: hold.
        ParamSpec("SP_COAST_MAX", "int", 1, 0, 5, "periods a missing setpoint is carried on (0: hold)"),
        # SCALED_PRESSURE at SR0_PRESSURE carries one of every BARO_RATE_HZ / SR0_PRESSURE bus samples
        # (50 / 10 = 5). The newest alone keeps one sample's 20 Pa (2 mm of water) and throws four
        # away; the mean of the period's samples, stamped at their mean time, has 1/sqrt(5) of it.
        # ArduPilot's MS56XX driver does the same: its timer accumulates every conversion and
        # update() hands the frontend their average (libraries/AP_Baro/AP_Baro_MS5611.cpp,
        # _update_and_wrap_accumulator). docs/firmware.md, "Pressure decimation".
        ParamSpec("BARO_MEAN", "int", 1, 0, 1,
                  "1: SCALED_PRESSURE is the mean of the pressure samples since the last one, stamped at "
                  "their mean time; 0: the newest"),
        # the baro node's publish rate on the bus (hil.plant_node.PlantNodeConfig.pressure_hz: 50 Hz); the
        # GCS scales the pressure noise of a mean by 1/sqrt(BARO_RATE_HZ / SR0_PRESSURE)
        ParamSpec("BARO_RATE_HZ", "float", 50.0, 1.0, 1000.0, "pressure sample rate on the vehicle bus",
                  "Hz"),
    ]
    return tuple(specs)


class ParamTable:
    """An ordered parameter table with validated sets and atomic persistence.

    ``path`` is None for a table that lives in memory only (tests).
    """

    def __init__(self, specs: Iterable[ParamSpec], path: str | Path | None = None) -> None:
        self._specs: dict[str, ParamSpec] = {}
        for spec in specs:
            if spec.name in self._specs:
                raise ParamError(spec.name, "declared twice")
            self._specs[spec.name] = spec
        self._names = tuple(self._specs)
        self._index = {n: i for i, n in enumerate(self._names)}
        self._values: dict[str, float] = {n: float(s.default) for n, s in self._specs.items()}
        self.path = Path(path) if path is not None else None
        self.load_warnings: list[str] = []

    # ------------------------------------------------------------- access

    @property
    def count(self) -> int:
        """Number of parameters (PARAM_VALUE.param_count)."""
        return len(self._names)

    @property
    def names(self) -> tuple[str, ...]:
        """Parameter names in index order."""
        return self._names

    def __contains__(self, name: object) -> bool:
        return name in self._specs

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def spec(self, name: str) -> ParamSpec:
        """The declaration of ``name``; raise :class:`ParamError` if unknown."""
        try:
            return self._specs[name]
        except KeyError:
            raise ParamError(name, "unknown parameter") from None

    def index(self, name: str) -> int:
        """PARAM_VALUE.param_index of ``name``."""
        self.spec(name)
        return self._index[name]

    def name_at(self, index: int) -> str:
        """The name at ``index``; raise :class:`ParamError` when out of range."""
        if not 0 <= index < len(self._names):
            raise ParamError(f"#{index}", f"index out of range 0..{len(self._names) - 1}")
        return self._names[index]

    def get(self, name: str) -> float:
        """Current value of ``name`` (a float; integral for int parameters)."""
        self.spec(name)
        return self._values[name]

    def get_int(self, name: str) -> int:
        """Current value of an integer parameter."""
        return int(self.get(name))

    def as_dict(self) -> dict[str, float]:
        """A copy of every value, in index order."""
        return {n: self._values[n] for n in self._names}

    # ------------------------------------------------------------- change

    def set(self, name: str, value: float, *, persist: bool = True) -> float:
        """Validate and set ``name``; return the stored value. The old value stays on error.

        Cross-parameter rules (a MIN below its MAX, TRIM between them) are checked here too.
        """
        new = self.spec(name).check(value)
        trial = dict(self._values)
        trial[name] = new
        reason = _cross_check(trial, name)
        if reason is not None:
            raise ParamError(name, reason)
        old = self._values[name]
        self._values[name] = new
        if persist and new != old and self.path is not None:
            self.save()
        return new

    def reset_defaults(self) -> None:
        """Every parameter back to its default (not saved)."""
        self._values = {n: float(s.default) for n, s in self._specs.items()}

    # ------------------------------------------------------------- file

    def save(self, path: str | Path | None = None) -> Path:
        """Write every value atomically (temp file in the same folder, fsync, rename)."""
        target = Path(path) if path is not None else self.path
        if target is None:
            raise ParamFileError("<memory>", 0, "no file to save to")
        target.parent.mkdir(parents=True, exist_ok=True)
        lines = ["# OAT-AUV board parameters (NAME VALUE, ArduPilot .parm style); written by oat-firmware"]
        for n in self._names:
            lines.append(f"{n} {_fmt_file(self._specs[n], self._values[n])}")
        data = ("\n".join(lines) + "\n").encode("ascii")
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return target

    def load(self, path: str | Path | None = None) -> list[str]:
        """Read values from a ``.parm`` file; returns warnings for unknown or bad entries.

        A line that cannot be parsed raises :class:`ParamFileError`; an unknown name
        or an out-of-range value is skipped (default kept) with a warning, as ArduPilot does.
        """
        source = Path(path) if path is not None else self.path
        if source is None:
            raise ParamFileError("<memory>", 0, "no file to load from")
        try:
            text = source.read_text(encoding="ascii")
        except (OSError, UnicodeDecodeError) as err:
            raise ParamFileError(str(source), 0, f"cannot read: {err}") from err
        warnings: list[str] = []
        # The whole file is checked as one set, not line by line: a consistent file (e.g.
        # SERVOn_TRIM raised, then SERVOn_MIN raised above the old trim) must reload as it
        # was saved, whatever order its lines come in.
        trial = dict(self._values)
        lines: dict[str, int] = {}
        for lineno, raw in enumerate(text.splitlines(), start=1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.replace(",", " ").split()
            if len(parts) != 2:
                raise ParamFileError(str(source), lineno, f"expected 'NAME VALUE', got {raw.strip()!r}")
            name, text_value = parts
            try:
                value = float(text_value)
            except ValueError:
                raise ParamFileError(str(source), lineno, f"{name}: {text_value!r} is not a number") from None
            try:
                trial[name] = self.spec(name).check(value)
                lines[name] = lineno
            except ParamError as err:
                warnings.append(f"{source}:{lineno}: {err} (kept {self._values.get(name, 'nothing')})")
        for name, lineno in lines.items():
            reason = _cross_check(trial, name)
            if reason is None:
                continue
            # the inconsistent group (MOT_PWM_* or one servo's SERVOn_*) keeps its old values
            group = _cross_group(name)
            kept = {n: self._values[n] for n in self._names if _cross_group(n) == group}
            warnings.append(f"{source}:{lineno}: {name}: {reason} (kept {kept})")
            trial.update(kept)
        self._values = trial
        for w in warnings:
            logger.warning("parameter file: %s", w)
        self.load_warnings = warnings
        return warnings

    @classmethod
    def open(cls, specs: Iterable[ParamSpec], path: str | Path) -> ParamTable:
        """The table backed by ``path``: loaded when it exists, created with the defaults otherwise."""
        table = cls(specs, path)
        if table.path is not None and table.path.exists():
            table.load()
        else:
            table.save()
        return table


def _fmt_file(spec: ParamSpec, value: float) -> str:
    return str(int(value)) if spec.kind == "int" else repr(float(value))


def _cross_group(name: str) -> str:
    """The group of parameters :func:`_cross_check` checks together with ``name``."""
    if name.startswith("MOT_PWM_"):
        return "MOT_PWM_"
    if name.startswith("SERVO") and "_" in name:
        return name.rsplit("_", 1)[0] + "_"
    return name


def _cross_check(values: dict[str, float], changed: str) -> str | None:
    """The reason the set of values is inconsistent after changing ``changed``, or None."""
    if changed.startswith("MOT_PWM_"):
        if values.get("MOT_PWM_MIN", 0.0) >= values.get("MOT_PWM_MAX", math.inf):
            return "MOT_PWM_MIN must stay below MOT_PWM_MAX"
    if changed.startswith("SERVO") and "_" in changed:
        prefix = changed.rsplit("_", 1)[0] + "_"
        lo = values.get(prefix + "MIN")
        hi = values.get(prefix + "MAX")
        trim = values.get(prefix + "TRIM")
        if lo is not None and hi is not None and trim is not None and not lo <= trim <= hi:
            return f"{prefix}MIN <= {prefix}TRIM <= {prefix}MAX must hold"
        if lo is not None and hi is not None and lo >= hi:
            return f"{prefix}MIN must stay below {prefix}MAX"
    return None
