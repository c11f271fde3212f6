"""The vehicle description: geometry, inertia, hydrodynamics, actuators, channels.

Loaded from a TOML file (``protocol/data/oat_auv.toml`` by default) into frozen,
validated dataclasses. The thrusters' wrench ``tau = sum_i [e_i; L_i x e_i] f_i``
lives here, once, and serves both the allocation and the plant.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from protocol.datafile import TableReader, read_table_file
from protocol.errors import VehicleDescriptionError

__all__ = [
    "EscCurve",
    "ServoMap",
    "Thruster",
    "VehicleDescription",
    "default_vehicle_path",
    "load_vehicle",
    "parse_vehicle",
    "thrust_directions",
    "thruster_wrench",
    "wrench_matrix",
]

TiltPlane = Literal["xz", "yz"]
FloatArray = NDArray[np.float64]


def _frozen(values: Sequence[float] | FloatArray) -> FloatArray:
    arr = np.array(values, dtype=np.float64)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Thruster:
    """One orientation-adjustable thruster: where it sits and how it tilts."""

    name: str
    position_m: FloatArray
    tilt_plane: TiltPlane
    esc_channel: int
    servo_channel: int


@dataclass(frozen=True)
class EscCurve:
    """ESC + thruster static curve: PWM pulse width to thrust, as a monotone table."""

    pwm_min_us: int
    pwm_max_us: int
    pwm_neutral_us: int
    pwm_us: FloatArray
    thrust_n: FloatArray
    time_constant_s: float

    @cached_property
    def dead_band_us(self) -> tuple[float, float]:
        """The PWM interval around neutral that gives zero thrust."""
        zero = self.pwm_us[self.thrust_n == 0.0]
        return float(zero.min()), float(zero.max())

    @cached_property
    def _branches(self) -> tuple[tuple[FloatArray, FloatArray], tuple[FloatArray, FloatArray]]:
        """(thrust, pwm) tables of the forward and the reverse branch, outside the dead band."""
        lo, hi = self.dead_band_us
        fwd = self.pwm_us >= hi
        rev = self.pwm_us <= lo
        return (self.thrust_n[fwd], self.pwm_us[fwd]), (self.thrust_n[rev], self.pwm_us[rev])

    def thrust_from_pwm(self, pwm_us: float | FloatArray) -> float | FloatArray:
        """Static thrust in N for a pulse width (clamped to the table)."""
        out = np.interp(pwm_us, self.pwm_us, self.thrust_n)
        return float(out) if np.ndim(out) == 0 else out

    def pwm_from_thrust(self, force_n: float) -> float:
        """The inverse curve: the pulse width giving ``force_n`` (dead band skipped).

        Zero force gives neutral; a positive force interpolates on the forward
        branch (above the dead band), a negative one on the reverse branch.
        Forces beyond the table saturate at its ends.
        """
        if not math.isfinite(force_n) or force_n == 0.0:
            return float(self.pwm_neutral_us)
        forward, reverse = self._branches
        thrust, pwm = forward if force_n > 0.0 else reverse
        return float(np.interp(force_n, thrust, pwm))


@dataclass(frozen=True)
class ServoMap:
    """Servo pulse width <-> tilt angle map, with trim, reversal and slew."""

    pwm_min_us: int
    pwm_max_us: int
    angle_at_min_rad: float
    angle_at_max_rad: float
    trim_us: tuple[int, ...]
    reversed: tuple[bool, ...]
    slew_rate_rad_s: float
    dead_band_us: float

    @property
    def us_per_rad(self) -> float:
        """Pulse width change per radian of tilt (nominal, before reversal)."""
        return (self.pwm_max_us - self.pwm_min_us) / (self.angle_at_max_rad - self.angle_at_min_rad)

    @property
    def dead_band_rad(self) -> float:
        """The servo dead band expressed as an angle."""
        return self.dead_band_us / self.us_per_rad

    def pwm_from_angle(self, index: int, angle_rad: float) -> float:
        """Pulse width for thruster ``index`` at ``angle_rad`` (clamped to the PWM limits)."""
        sign = -1.0 if self.reversed[index] else 1.0
        mid_us = 0.5 * (self.pwm_min_us + self.pwm_max_us)
        mid_rad = 0.5 * (self.angle_at_min_rad + self.angle_at_max_rad)
        pwm = mid_us + sign * (angle_rad - mid_rad) * self.us_per_rad + self.trim_us[index]
        return float(min(max(pwm, self.pwm_min_us), self.pwm_max_us))

    def angle_from_pwm(self, index: int, pwm_us: float) -> float:
        """The angle a servo settles at for ``pwm_us`` (inverse of :meth:`pwm_from_angle`)."""
        sign = -1.0 if self.reversed[index] else 1.0
        mid_us = 0.5 * (self.pwm_min_us + self.pwm_max_us)
        mid_rad = 0.5 * (self.angle_at_min_rad + self.angle_at_max_rad)
        pwm = min(max(pwm_us, self.pwm_min_us), self.pwm_max_us)
        return mid_rad + sign * (pwm - self.trim_us[index] - mid_us) / self.us_per_rad


@dataclass(frozen=True)
class VehicleDescription:
    """Everything about the vehicle that more than one process needs to agree on."""

    name: str
    mass_kg: float
    inertia_kg_m2: FloatArray
    length_m: float
    width_m: float
    height_m: float
    buoyancy_n: float
    gravity_m_s2: float
    cg_m: FloatArray
    cb_m: FloatArray
    added_mass: FloatArray
    linear_damping: FloatArray
    quadratic_damping: FloatArray
    thrusters: tuple[Thruster, ...]
    force_max_n: float
    angle_max_rad: float
    esc: EscCurve
    servo: ServoMap
    can_node_ids: Mapping[str, int]
    source: str

    @property
    def weight_n(self) -> float:
        """Weight in water-free terms, m g."""
        return self.mass_kg * self.gravity_m_s2

    @property
    def positions_m(self) -> FloatArray:
        """Thruster positions, shape (4, 3)."""
        return np.stack([t.position_m for t in self.thrusters])

    @property
    def tilt_planes(self) -> tuple[TiltPlane, ...]:
        """Each thruster's tilt plane, in thruster order."""
        return tuple(t.tilt_plane for t in self.thrusters)

    def wrench(self, force_n: FloatArray, angle_rad: FloatArray) -> FloatArray:
        """Body wrench [X, Y, Z, K, M, N] of the thrusters at these forces and angles."""
        return thruster_wrench(self.positions_m, self.tilt_planes, force_n, angle_rad)


def thrust_directions(tilt_planes: Sequence[TiltPlane], angle_rad: FloatArray) -> FloatArray:
    """Unit thrust directions e_i, shape (..., n, 3), for tilt angles of shape (..., n).

    ``xz``: e = [sin th, 0, cos th]; ``yz``: e = [0, sin th, cos th] (DESIGN section 3).
    """
    th = np.asarray(angle_rad, dtype=np.float64)
    s, c = np.sin(th), np.cos(th)
    is_xz = np.array([p == "xz" for p in tilt_planes])
    zero = np.zeros_like(th)
    return np.stack([np.where(is_xz, s, zero), np.where(is_xz, zero, s), c], axis=-1)


def thruster_wrench(
    positions_m: FloatArray,
    tilt_planes: Sequence[TiltPlane],
    force_n: FloatArray,
    angle_rad: FloatArray,
) -> FloatArray:
    """The wrench ``tau = sum_i [e_i; L_i x e_i] f_i`` (paper eq. 3), shape (..., 6).

    Works on batches: ``force_n`` and ``angle_rad`` of shape (..., n).
    """
    e = thrust_directions(tilt_planes, angle_rad)
    f = np.asarray(force_n, dtype=np.float64)[..., None]
    force = e * f
    moment = np.cross(positions_m, e) * f
    return np.concatenate([force.sum(axis=-2), moment.sum(axis=-2)], axis=-1)


def wrench_matrix(positions_m: FloatArray, tilt_planes: Sequence[TiltPlane]) -> FloatArray:
    """The 6 x 2n matrix mapping each thruster's in-plane force components to the wrench.

    Column 2i is the thruster's force along its tilt axis (``sin`` part: body x for
    ``xz``, body y for ``yz``), column 2i+1 the force along body z (``cos`` part).
    ``f_i sin th_i`` and ``f_i cos th_i`` are these two components, so the wrench is
    linear in them: the allocation solves on this matrix.
    """
    cols = []
    for pos, plane in zip(positions_m, tilt_planes, strict=True):
        along = np.array([1.0, 0.0, 0.0]) if plane == "xz" else np.array([0.0, 1.0, 0.0])
        down = np.array([0.0, 0.0, 1.0])
        for axis in (along, down):
            cols.append(np.concatenate([axis, np.cross(pos, axis)]))
    return np.array(cols).T


# ---------------------------------------------------------------- loading


def default_vehicle_path() -> Path:
    """Path of the shipped OAT-AUV description."""
    return Path(str(resources.files("protocol") / "data" / "oat_auv.toml"))


def _parse_esc(r: TableReader) -> EscCurve:
    pwm_min = r.integer("pwm_min_us", lo=500, hi=2500)
    pwm_max = r.integer("pwm_max_us", lo=500, hi=2500)
    neutral = r.integer("pwm_neutral_us", lo=500, hi=2500)
    if not pwm_min < neutral < pwm_max:
        raise r.fail("pwm_neutral_us", f"must lie strictly between {pwm_min} and {pwm_max}")
    pwm = r.vector("pwm_us")
    thrust = r.vector("thrust_n", len(pwm))
    if len(pwm) < 4:
        raise r.fail("pwm_us", "needs at least 4 points")
    if np.any(np.diff(pwm) <= 0):
        raise r.fail("pwm_us", "must be strictly increasing")
    if np.any(np.diff(thrust) < 0):
        raise r.fail("thrust_n", "must be non-decreasing with PWM (monotone curve)")
    if pwm[0] != pwm_min or pwm[-1] != pwm_max:
        raise r.fail("pwm_us", f"must span exactly {pwm_min}..{pwm_max}")
    zero = pwm[thrust == 0.0]
    if zero.size == 0 or not zero.min() <= neutral <= zero.max():
        raise r.fail("thrust_n", "zero thrust must include the neutral pulse")
    if thrust[0] >= 0.0 or thrust[-1] <= 0.0:
        raise r.fail("thrust_n", "must run from reverse (< 0) to forward (> 0) thrust")
    return EscCurve(
        pwm_min_us=pwm_min,
        pwm_max_us=pwm_max,
        pwm_neutral_us=neutral,
        pwm_us=pwm,
        thrust_n=thrust,
        time_constant_s=r.number("time_constant_s", positive=True),
    )


def _parse_servo(r: TableReader, n: int) -> ServoMap:
    pwm_min = r.integer("pwm_min_us", lo=100, hi=3000)
    pwm_max = r.integer("pwm_max_us", lo=100, hi=3000)
    if pwm_min >= pwm_max:
        raise r.fail("pwm_max_us", f"must be > pwm_min_us ({pwm_min})")
    a_min = r.number("angle_at_min_rad")
    a_max = r.number("angle_at_max_rad")
    if a_min >= a_max:
        raise r.fail("angle_at_max_rad", "must be > angle_at_min_rad")
    trim = r.raw("trim_us")
    if (
        not isinstance(trim, list)
        or len(trim) != n
        or not all(isinstance(t, int) and not isinstance(t, bool) for t in trim)
    ):
        raise r.fail("trim_us", f"expected {n} integers")
    rev = r.raw("reversed")
    if not isinstance(rev, list) or len(rev) != n or not all(isinstance(b, bool) for b in rev):
        raise r.fail("reversed", f"expected {n} booleans")
    return ServoMap(
        pwm_min_us=pwm_min,
        pwm_max_us=pwm_max,
        angle_at_min_rad=a_min,
        angle_at_max_rad=a_max,
        trim_us=tuple(trim),
        reversed=tuple(rev),
        slew_rate_rad_s=r.number("slew_rate_rad_s", positive=True),
        dead_band_us=r.number("dead_band_us", nonneg=True),
    )


def parse_vehicle(data: Mapping[str, Any], source: str = "<memory>") -> VehicleDescription:
    """Validate a parsed TOML mapping into a :class:`VehicleDescription`.

    Raises :class:`VehicleDescriptionError` naming the key and the reason.
    """
    path = source
    top = TableReader(data, "", path, VehicleDescriptionError)
    rb = top.table("rigid_body")
    rs = top.table("restoring")
    hy = top.table("hydrodynamics")
    lim = top.table("limits")

    raw_thrusters = top.raw("thrusters")
    if not isinstance(raw_thrusters, list) or len(raw_thrusters) != 4:
        raise top.fail("thrusters", "expected exactly 4 [[thrusters]] tables")
    thrusters = []
    channels: dict[int, str] = {}
    for i, t in enumerate(raw_thrusters):
        if not isinstance(t, Mapping):
            raise top.fail(f"thrusters[{i}]", "expected a table")
        tr = TableReader(t, f"thrusters[{i}].", path, VehicleDescriptionError)
        esc_ch = tr.integer("esc_channel", lo=0, hi=15)
        servo_ch = tr.integer("servo_channel", lo=0, hi=15)
        for ch, key in ((esc_ch, "esc_channel"), (servo_ch, "servo_channel")):
            if ch in channels:
                raise tr.fail(key, f"channel {ch} already used by {channels[ch]}")
            channels[ch] = tr.key(key)
        plane = tr.string("tilt_plane", ("xz", "yz"))
        thrusters.append(
            Thruster(
                name=tr.string("name"),
                position_m=tr.vector("position_m", 3),
                tilt_plane=plane,  # type: ignore[arg-type]
                esc_channel=esc_ch,
                servo_channel=servo_ch,
            )
        )

    can = top.table("can")
    node_ids = {}
    for role in ("board", "actuator", "imu", "baro", "mag"):
        node_ids[role] = can.integer(f"{role}_node_id", lo=1, hi=127)
    if len(set(node_ids.values())) != len(node_ids):
        raise can.fail("board_node_id", "node ids must be distinct")

    angle_max = lim.number("angle_max_rad", positive=True)
    if angle_max > math.pi / 2 + 1e-12:
        raise lim.fail("angle_max_rad", "must be <= pi/2 (the tilt mechanism spans 180 deg)")

    return VehicleDescription(
        name=top.string("name"),
        mass_kg=rb.number("mass_kg", positive=True),
        inertia_kg_m2=_positive(rb, "inertia_kg_m2"),
        length_m=rb.number("length_m", positive=True),
        width_m=rb.number("width_m", positive=True),
        height_m=rb.number("height_m", positive=True),
        buoyancy_n=rs.number("buoyancy_n", nonneg=True),
        gravity_m_s2=rs.number("gravity_m_s2", positive=True),
        cg_m=rs.vector("cg_m", 3),
        cb_m=rs.vector("cb_m", 3),
        added_mass=hy.vector("added_mass", 6, nonneg=True),
        linear_damping=hy.vector("linear_damping", 6, nonneg=True),
        quadratic_damping=hy.vector("quadratic_damping", 6, nonneg=True),
        thrusters=tuple(thrusters),
        force_max_n=lim.number("force_max_n", positive=True),
        angle_max_rad=angle_max,
        esc=_parse_esc(top.table("esc")),
        servo=_parse_servo(top.table("servo"), len(thrusters)),
        can_node_ids=dict(node_ids),
        source=source,
    )


def _positive(r: TableReader, name: str) -> FloatArray:
    arr = r.vector(name, 3)
    if np.any(arr <= 0.0):
        raise r.fail(name, "values must be > 0")
    return arr


def load_vehicle(path: str | Path | None = None) -> VehicleDescription:
    """Load and validate a vehicle description TOML (the OAT-AUV when ``path`` is None)."""
    p = Path(path) if path is not None else default_vehicle_path()
    data = read_table_file(p, VehicleDescriptionError)
    return parse_vehicle(data, str(p))
