"""6-DOF rigid-body dynamics of the OAT-AUV (Fossen 2011), as pure functions.

``M nu' + C_RB(nu) nu + C_A(nu_r) nu_r + D(nu_r) nu_r + g(q) = tau_E + tau + M_A nu_c'``
(Fossen 2011, "Handbook of Marine Craft Hydrodynamics and Motion Control": the 6-DOF
underwater-vehicle model with the ocean current entering through the relative velocity
``nu_r = nu - [R^T v_c; 0]``, chapter on environmental forces), with
quaternion kinematics ``p' = R(q) v``, ``q' = 1/2 q (x) [0, omega]`` and fixed-step RK4.

Two implementations of the same model live here:

- the numpy reference (``mass_matrix``, ``coriolis_rb``, ``coriolis_added``,
  ``damping_matrix``, ``restoring_forces``, ``reference_rhs``, ``reference_step``):
  matrices built every call and ``np.linalg.solve``, the way Fossen's Python Vehicle
  Simulator writes it; it calls :func:`protocol.vehicle.thruster_wrench` and the
  actuator functions of :mod:`hil.actuators`;
- the numba kernel (:func:`advance`): the same equations expanded into scalar
  vector products on a packed parameter vector, stepping many vehicles and many
  steps per call. It is what :class:`hil.plant.Plant` and :class:`hil.batch.BatchPlant`
  use; tests check it against the reference, and its inlined thruster wrench and
  disturbance formulas against :func:`protocol.vehicle.thruster_wrench` and
  :mod:`hil.disturbances`.

State layout, per vehicle (13 floats): position NED (3), quaternion w x y z body->NED
(4), body velocity u v w p q r (6). The body frame sits at the origin given by the
vehicle description (the CG for the OAT-AUV), x forward, y starboard, z down.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.actuators import esc_lag_step, servo_step
from hil.errors import PlantConfigError, PlantError
from protocol.vehicle import TiltPlane, VehicleDescription, thruster_wrench

__all__ = [
    "B_ANGLE",
    "B_NU_DOT",
    "B_THRUST",
    "B_X",
    "N_BUFFER",
    "N_PARAMS",
    "N_PHASES",
    "N_STATE",
    "Environment",
    "PlantConfigError",
    "PlantError",
    "PlantModel",
    "advance",
    "coriolis_added",
    "coriolis_rb",
    "damping_matrix",
    "euler_from_quaternion",
    "kernel_rhs",
    "kernel_thruster_wrench",
    "kinetic_energy",
    "mass_matrix",
    "momentum_ned",
    "new_buffer",
    "pack_params",
    "plant_model",
    "quaternion_from_euler",
    "quaternion_rate",
    "reference_rhs",
    "reference_rk4",
    "reference_step",
    "restoring_forces",
    "rotation_matrix",
    "skew",
    "wave_amplitude_from_pose",
]

FloatArray = NDArray[np.float64]

N_STATE = 13
N_PHASES = 9


# ------------------------------------------------------------------ the model


@dataclass(frozen=True)
class PlantModel:
    """Every physical number the plant integrates, taken from a vehicle description.

    ``inertia_origin_kg_m2`` is the inertia about the body origin (the CG inertia of
    the description moved by the parallel-axis theorem when ``cg_m`` is not zero).
    Damping and restoring switched off appear as zero coefficients.
    """

    mass_kg: float
    cg_m: FloatArray
    cb_m: FloatArray
    inertia_origin_kg_m2: FloatArray
    added_mass: FloatArray
    linear_damping: FloatArray
    quadratic_damping: FloatArray
    weight_n: float
    buoyancy_n: float
    positions_m: FloatArray
    tilt_planes: tuple[TiltPlane, ...]
    esc_time_constant_s: float
    servo_slew_rate_rad_s: float
    servo_dead_band_rad: float


def skew(a: ArrayLike) -> FloatArray:
    """The cross-product matrix S(a), ``S(a) b = a x b``."""
    x, y, z = np.asarray(a, dtype=np.float64)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def plant_model(
    vehicle: VehicleDescription,
    *,
    neutral_buoyancy: bool = True,
    damping: bool = True,
    restoring: bool = True,
) -> PlantModel:
    """Build the :class:`PlantModel` of a vehicle.

    ``neutral_buoyancy`` sets buoyancy equal to weight (the paper's Sec. III-A
    assumption; with CB at CG, as in the shipped description, g(eta) = 0 exactly).
    ``restoring=False`` removes weight and buoyancy altogether.
    """
    m = vehicle.mass_kg
    rg = np.array(vehicle.cg_m, dtype=np.float64)
    s = skew(rg)
    inertia = np.diag(vehicle.inertia_kg_m2) - m * s @ s  # parallel-axis theorem (Fossen 2011, Ch. 3)
    weight = vehicle.weight_n if restoring else 0.0
    buoyancy = (weight if neutral_buoyancy else vehicle.buoyancy_n) if restoring else 0.0
    zeros = np.zeros(6)
    return PlantModel(
        mass_kg=m,
        cg_m=rg,
        cb_m=np.array(vehicle.cb_m, dtype=np.float64),
        inertia_origin_kg_m2=inertia,
        added_mass=np.array(vehicle.added_mass, dtype=np.float64),
        linear_damping=np.array(vehicle.linear_damping, dtype=np.float64) if damping else zeros,
        quadratic_damping=np.array(vehicle.quadratic_damping, dtype=np.float64) if damping else zeros,
        weight_n=float(weight),
        buoyancy_n=float(buoyancy),
        positions_m=np.array(vehicle.positions_m, dtype=np.float64),
        tilt_planes=vehicle.tilt_planes,
        esc_time_constant_s=vehicle.esc.time_constant_s,
        servo_slew_rate_rad_s=vehicle.servo.slew_rate_rad_s,
        servo_dead_band_rad=vehicle.servo.dead_band_rad,
    )


# -------------------------------------------------------- numpy reference model


def mass_matrix(model: PlantModel) -> FloatArray:
    """M = M_RB + M_A (Fossen 2011, Ch. 3 and 6, diagonal M_A), 6 x 6."""
    m = model.mass_kg
    s = skew(model.cg_m)
    m_rb = np.block([[m * np.eye(3), -m * s], [m * s, model.inertia_origin_kg_m2]])
    return m_rb + np.diag(model.added_mass)


def wave_amplitude_from_pose(model: PlantModel, pose_amplitude: ArrayLike, period_s: ArrayLike) -> FloatArray:
    """Wave force/moment amplitudes (6,) whose open-loop response per DOF has the given pose peak.

    ``A_i = eta_e,i |-M_ii w^2 + j D_lin,ii w|``, w = 2 pi / period (linear, uncoupled DOF):
    how a mission's disturbance, stated as the paper's pose amplitudes ``eta_e``, becomes
    the plant's wave forcing (the offline runner and ``oat-hil plant`` both use it).
    """
    m = np.diag(mass_matrix(model))
    d = model.linear_damping
    w = 2.0 * np.pi / np.asarray(period_s, dtype=np.float64)
    return np.asarray(pose_amplitude, dtype=np.float64) * np.hypot(m * w * w, d * w)


def coriolis_rb(model: PlantModel, nu: ArrayLike) -> FloatArray:
    """C_RB(nu), the linear-velocity-independent form (Fossen 2011, Ch. 3)."""
    nu = np.asarray(nu, dtype=np.float64)
    m = model.mass_kg
    sw = skew(nu[3:])
    sg = skew(model.cg_m)
    return np.block(
        [
            [m * sw, -m * sw @ sg],
            [m * sg @ sw, -skew(model.inertia_origin_kg_m2 @ nu[3:])],
        ]
    )


def coriolis_added(model: PlantModel, nu_r: ArrayLike) -> FloatArray:
    """C_A(nu_r) for a diagonal added mass (Fossen 2011, Ch. 6), Munk moment included."""
    nu_r = np.asarray(nu_r, dtype=np.float64)
    a = model.added_mass[:3] * nu_r[:3]
    b = model.added_mass[3:] * nu_r[3:]
    return np.block([[np.zeros((3, 3)), -skew(a)], [-skew(a), -skew(b)]])


def damping_matrix(model: PlantModel, nu_r: ArrayLike) -> FloatArray:
    """D(nu_r) = D_lin + D_quad |nu_r|, diagonal (DESIGN section 3)."""
    nu_r = np.asarray(nu_r, dtype=np.float64)
    return np.diag(model.linear_damping + model.quadratic_damping * np.abs(nu_r))


def rotation_matrix(q: ArrayLike) -> FloatArray:
    """R(q), body -> NED, for a unit quaternion [w, x, y, z] (Fossen 2011, Ch. 2)."""
    w, x, y, z = np.asarray(q, dtype=np.float64)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quaternion_rate(q: ArrayLike, omega_rad_s: ArrayLike) -> FloatArray:
    """q' = T(q) omega = 1/2 [-eps^T; eta I + S(eps)] omega (Fossen 2011, Ch. 2)."""
    q = np.asarray(q, dtype=np.float64)
    t = 0.5 * np.vstack([-q[1:][None, :], q[0] * np.eye(3) + skew(q[1:])])
    return t @ np.asarray(omega_rad_s, dtype=np.float64)


def restoring_forces(model: PlantModel, q: ArrayLike) -> FloatArray:
    """g(q): weight at CG and buoyancy at CB in the body frame (Fossen 2011, Ch. 4)."""
    rt = rotation_matrix(q).T
    f_g = rt @ np.array([0.0, 0.0, model.weight_n])
    f_b = rt @ np.array([0.0, 0.0, -model.buoyancy_n])
    return -np.concatenate([f_g + f_b, np.cross(model.cg_m, f_g) + np.cross(model.cb_m, f_b)])


def euler_from_quaternion(q: ArrayLike) -> FloatArray:
    """Roll, pitch, yaw (ZYX, rad) of a unit quaternion [w, x, y, z]."""
    w, x, y, z = np.asarray(q, dtype=np.float64)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def quaternion_from_euler(euler_rad: ArrayLike) -> FloatArray:
    """Unit quaternion [w, x, y, z] of ZYX roll, pitch, yaw (rad)."""
    roll, pitch, yaw = (0.5 * float(a) for a in np.asarray(euler_rad, dtype=np.float64))
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def kinetic_energy(model: PlantModel, nu: ArrayLike) -> float:
    """Kinetic energy of vehicle plus added fluid, 1/2 nu^T M nu (J)."""
    nu = np.asarray(nu, dtype=np.float64)
    return float(0.5 * nu @ mass_matrix(model) @ nu)


def momentum_ned(model: PlantModel, position_m: ArrayLike, q: ArrayLike, nu: ArrayLike) -> FloatArray:
    """Kirchhoff impulse in NED: [R (M nu)_lin; R (M nu)_ang + p x R (M nu)_lin], conserved in free motion."""
    h = mass_matrix(model) @ np.asarray(nu, dtype=np.float64)
    r = rotation_matrix(q)
    lin = r @ h[:3]
    return np.concatenate([lin, r @ h[3:] + np.cross(np.asarray(position_m, dtype=np.float64), lin)])


#: Environment at a time: (current NED m/s, its rate m/s^2, wave wrench body [X Y Z K M N]).
Environment = Callable[[float], tuple[FloatArray, FloatArray, FloatArray]]


def _calm(t_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    return np.zeros(3), np.zeros(3), np.zeros(6)


def reference_rhs(
    model: PlantModel,
    x: FloatArray,
    tau: FloatArray,
    current_ned_m_s: FloatArray,
    current_rate_ned_m_s2: FloatArray,
) -> FloatArray:
    """State derivative of the 13-state model for a total external wrench ``tau`` (numpy reference)."""
    q = x[3:7]
    nu = x[7:13]
    r = rotation_matrix(q)
    nu_c_lin = r.T @ current_ned_m_s
    nu_c_dot_lin = r.T @ current_rate_ned_m_s2 - np.cross(nu[3:], nu_c_lin)
    nu_r = nu - np.concatenate([nu_c_lin, np.zeros(3)])
    m = mass_matrix(model)
    rhs = (
        tau
        - coriolis_rb(model, nu) @ nu
        - coriolis_added(model, nu_r) @ nu_r
        - damping_matrix(model, nu_r) @ nu_r
        - restoring_forces(model, q)
        + np.diag(model.added_mass) @ np.concatenate([nu_c_dot_lin, np.zeros(3)])
    )
    nu_dot = np.linalg.solve(m, rhs)
    return np.concatenate([r @ nu[:3], quaternion_rate(q, nu[3:]), nu_dot])


def reference_rk4(
    model: PlantModel,
    x: FloatArray,
    tau_thrusters: FloatArray,
    t_s: float,
    dt_s: float,
    environment: Environment = _calm,
) -> FloatArray:
    """One RK4 step of the rigid body with the thruster wrench held; quaternion renormalised."""

    def f(t: float, xs: FloatArray) -> FloatArray:
        vc, vc_dot, tau_e = environment(t)
        return reference_rhs(model, xs, tau_thrusters + tau_e, vc, vc_dot)

    k1 = f(t_s, x)
    k2 = f(t_s + 0.5 * dt_s, x + 0.5 * dt_s * k1)
    k3 = f(t_s + 0.5 * dt_s, x + 0.5 * dt_s * k2)
    k4 = f(t_s + dt_s, x + dt_s * k3)
    out = x + dt_s / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    out[3:7] /= np.linalg.norm(out[3:7])
    return out


def reference_step(
    model: PlantModel,
    x: FloatArray,
    thrust_n: FloatArray,
    angle_rad: FloatArray,
    thrust_target_n: FloatArray,
    angle_target_rad: FloatArray,
    t_s: float,
    dt_s: float,
    environment: Environment = _calm,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One plant step, straightforward numpy: actuators advance, then RK4 with their wrench held.

    Returns the new (state, thrust_n, angle_rad).
    """
    thrust = np.array(
        [
            esc_lag_step(float(f), float(ft), dt_s, model.esc_time_constant_s)
            for f, ft in zip(thrust_n, thrust_target_n, strict=True)
        ]
    )
    angle = np.array(
        [
            servo_step(float(a), float(at), dt_s, model.servo_slew_rate_rad_s, model.servo_dead_band_rad)
            for a, at in zip(angle_rad, angle_target_rad, strict=True)
        ]
    )
    tau = thruster_wrench(model.positions_m, model.tilt_planes, thrust, angle)
    return reference_rk4(model, x, tau, t_s, dt_s, environment), thrust, angle


# ------------------------------------------------------------ the numba kernel

# Layout of the packed parameter vector (one per model, shared by all vehicles of a batch).
_P_MINV = 0  # 36, M^-1 row-major
_P_MA = 36  # 6, added mass diagonal
_P_MASS = 42
_P_RG = 43  # 3
_P_IB = 46  # 9, inertia about the origin, row-major
_P_DLIN = 55  # 6
_P_DQUAD = 61  # 6
_P_W = 67
_P_B = 68
_P_RB = 69  # 3
_P_POS = 72  # 12, thruster positions row-major
_P_XZ = 84  # 4, 1.0 when the thruster tilts in the body x-z plane
_P_TAU_ESC = 88
_P_SLEW = 89
_P_DEAD = 90
_P_DT = 91
_P_C0 = 92  # 3, mean current NED
_P_CAMP = 95  # 3, current amplitude NED
_P_CW = 98  # current angular frequency
_P_WAMP = 99  # 6, wave amplitudes
_P_WW = 105  # 6, wave angular frequencies
_P_HAS_CSIN = 111  # 1.0 when any current amplitude is non-zero
_P_HAS_WAVES = 112  # 1.0 when any wave amplitude is non-zero
N_PARAMS = 113


def pack_params(
    model: PlantModel,
    dt_s: float,
    *,
    current_mean_ned_m_s: ArrayLike = (0.0, 0.0, 0.0),
    current_amplitude_ned_m_s: ArrayLike = (0.0, 0.0, 0.0),
    current_omega_rad_s: float = 0.0,
    wave_amplitude: ArrayLike = (0.0,) * 6,
    wave_omega_rad_s: ArrayLike = (0.0,) * 6,
) -> FloatArray:
    """The flat float64 parameter vector :func:`advance` reads (layout: the ``_P_*`` offsets)."""
    p = np.zeros(N_PARAMS)
    p[_P_MINV : _P_MINV + 36] = np.linalg.inv(mass_matrix(model)).ravel()
    p[_P_MA : _P_MA + 6] = model.added_mass
    p[_P_MASS] = model.mass_kg
    p[_P_RG : _P_RG + 3] = model.cg_m
    p[_P_IB : _P_IB + 9] = model.inertia_origin_kg_m2.ravel()
    p[_P_DLIN : _P_DLIN + 6] = model.linear_damping
    p[_P_DQUAD : _P_DQUAD + 6] = model.quadratic_damping
    p[_P_W] = model.weight_n
    p[_P_B] = model.buoyancy_n
    p[_P_RB : _P_RB + 3] = model.cb_m
    p[_P_POS : _P_POS + 12] = model.positions_m.ravel()
    p[_P_XZ : _P_XZ + 4] = [1.0 if plane == "xz" else 0.0 for plane in model.tilt_planes]
    p[_P_TAU_ESC] = model.esc_time_constant_s
    p[_P_SLEW] = model.servo_slew_rate_rad_s
    p[_P_DEAD] = model.servo_dead_band_rad
    p[_P_DT] = dt_s
    p[_P_C0 : _P_C0 + 3] = current_mean_ned_m_s
    p[_P_CAMP : _P_CAMP + 3] = current_amplitude_ned_m_s
    p[_P_CW] = current_omega_rad_s
    p[_P_WAMP : _P_WAMP + 6] = wave_amplitude
    p[_P_WW : _P_WW + 6] = wave_omega_rad_s
    p[_P_HAS_CSIN] = float(np.any(p[_P_CAMP : _P_CAMP + 3] != 0.0))
    p[_P_HAS_WAVES] = float(np.any(p[_P_WAMP : _P_WAMP + 6] != 0.0))
    return p


@numba.njit(cache=True)
def _wrench_nb(p: FloatArray, thrust: FloatArray, angle: FloatArray, tau: FloatArray) -> None:
    # Same formula as protocol.vehicle.thruster_wrench, inlined for speed (tested against it).
    for j in range(6):
        tau[j] = 0.0
    for i in range(4):
        s = math.sin(angle[i])
        c = math.cos(angle[i])
        xz = p[_P_XZ + i]
        ex = s * xz
        ey = s * (1.0 - xz)
        ez = c
        f = thrust[i]
        lx = p[_P_POS + 3 * i]
        ly = p[_P_POS + 3 * i + 1]
        lz = p[_P_POS + 3 * i + 2]
        tau[0] += ex * f
        tau[1] += ey * f
        tau[2] += ez * f
        tau[3] += (ly * ez - lz * ey) * f
        tau[4] += (lz * ex - lx * ez) * f
        tau[5] += (lx * ey - ly * ex) * f


@numba.njit(cache=True)
def _rhs_nb(x: FloatArray, tau: FloatArray, t: float, p: FloatArray, ph: FloatArray, dx: FloatArray) -> None:
    qw, qx, qy, qz = x[3], x[4], x[5], x[6]
    u, v, w = x[7], x[8], x[9]
    pr, qr, rr = x[10], x[11], x[12]
    # R(q), body -> NED
    r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    r01 = 2.0 * (qx * qy - qw * qz)
    r02 = 2.0 * (qx * qz + qw * qy)
    r10 = 2.0 * (qx * qy + qw * qz)
    r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
    r12 = 2.0 * (qy * qz - qw * qx)
    r20 = 2.0 * (qx * qz - qw * qy)
    r21 = 2.0 * (qy * qz + qw * qx)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    # current (hil.disturbances.current_ned / current_ned_rate), in body: nu_c = R^T v_c
    vcn0, vcn1, vcn2 = p[_P_C0], p[_P_C0 + 1], p[_P_C0 + 2]
    dcn0 = dcn1 = dcn2 = 0.0
    if p[_P_HAS_CSIN] != 0.0:  # skip six transcendentals per stage when the sinusoid is off
        cw = p[_P_CW]
        vcn0 += p[_P_CAMP] * math.sin(cw * t + ph[0])
        vcn1 += p[_P_CAMP + 1] * math.sin(cw * t + ph[1])
        vcn2 += p[_P_CAMP + 2] * math.sin(cw * t + ph[2])
        dcn0 = p[_P_CAMP] * cw * math.cos(cw * t + ph[0])
        dcn1 = p[_P_CAMP + 1] * cw * math.cos(cw * t + ph[1])
        dcn2 = p[_P_CAMP + 2] * cw * math.cos(cw * t + ph[2])
    vcb0 = r00 * vcn0 + r10 * vcn1 + r20 * vcn2
    vcb1 = r01 * vcn0 + r11 * vcn1 + r21 * vcn2
    vcb2 = r02 * vcn0 + r12 * vcn1 + r22 * vcn2
    # nu_c' = R^T v_c' - omega x nu_c
    dcb0 = r00 * dcn0 + r10 * dcn1 + r20 * dcn2 - (qr * vcb2 - rr * vcb1)
    dcb1 = r01 * dcn0 + r11 * dcn1 + r21 * dcn2 - (rr * vcb0 - pr * vcb2)
    dcb2 = r02 * dcn0 + r12 * dcn1 + r22 * dcn2 - (pr * vcb1 - qr * vcb0)
    ur = u - vcb0
    vr = v - vcb1
    wr = w - vcb2
    # C_RB(nu) nu = [m (w x v + w x (w x r_g)); m r_g x (w x v) + w x (I_b w)]
    m = p[_P_MASS]
    gx, gy, gz = p[_P_RG], p[_P_RG + 1], p[_P_RG + 2]
    wxv0 = qr * w - rr * v
    wxv1 = rr * u - pr * w
    wxv2 = pr * v - qr * u
    wxg0 = qr * gz - rr * gy
    wxg1 = rr * gx - pr * gz
    wxg2 = pr * gy - qr * gx
    ww0 = qr * wxg2 - rr * wxg1
    ww1 = rr * wxg0 - pr * wxg2
    ww2 = pr * wxg1 - qr * wxg0
    ib = p[_P_IB : _P_IB + 9]
    h0 = ib[0] * pr + ib[1] * qr + ib[2] * rr
    h1 = ib[3] * pr + ib[4] * qr + ib[5] * rr
    h2 = ib[6] * pr + ib[7] * qr + ib[8] * rr
    c0 = m * (wxv0 + ww0)
    c1 = m * (wxv1 + ww1)
    c2 = m * (wxv2 + ww2)
    c3 = m * (gy * wxv2 - gz * wxv1) + (qr * h2 - rr * h1)
    c4 = m * (gz * wxv0 - gx * wxv2) + (rr * h0 - pr * h2)
    c5 = m * (gx * wxv1 - gy * wxv0) + (pr * h1 - qr * h0)
    # C_A(nu_r) nu_r = [w x a; v_r x a + w x b], a = A_lin v_r, b = A_ang w
    ma = p[_P_MA : _P_MA + 6]
    a0, a1, a2 = ma[0] * ur, ma[1] * vr, ma[2] * wr
    b0, b1, b2 = ma[3] * pr, ma[4] * qr, ma[5] * rr
    c0 += qr * a2 - rr * a1
    c1 += rr * a0 - pr * a2
    c2 += pr * a1 - qr * a0
    c3 += vr * a2 - wr * a1 + qr * b2 - rr * b1
    c4 += wr * a0 - ur * a2 + rr * b0 - pr * b2
    c5 += ur * a1 - vr * a0 + pr * b1 - qr * b0
    # D(nu_r) nu_r
    dl = p[_P_DLIN : _P_DLIN + 6]
    dq = p[_P_DQUAD : _P_DQUAD + 6]
    d0 = (dl[0] + dq[0] * abs(ur)) * ur
    d1 = (dl[1] + dq[1] * abs(vr)) * vr
    d2 = (dl[2] + dq[2] * abs(wr)) * wr
    d3 = (dl[3] + dq[3] * abs(pr)) * pr
    d4 = (dl[4] + dq[4] * abs(qr)) * qr
    d5 = (dl[5] + dq[5] * abs(rr)) * rr
    # g(q): R^T e_z = (r20, r21, r22)
    wt = p[_P_W]
    bu = p[_P_B]
    net = wt - bu
    bx, by, bz = p[_P_RB], p[_P_RB + 1], p[_P_RB + 2]
    g0 = -net * r20
    g1 = -net * r21
    g2 = -net * r22
    # -(r_g x W k_b - r_b x B k_b), k_b = (r20, r21, r22)
    g3 = -((gy * wt - by * bu) * r22 - (gz * wt - bz * bu) * r21)
    g4 = -((gz * wt - bz * bu) * r20 - (gx * wt - bx * bu) * r22)
    g5 = -((gx * wt - bx * bu) * r21 - (gy * wt - by * bu) * r20)
    # waves (hil.disturbances.wave_wrench)
    e0 = e1 = e2 = e3 = e4 = e5 = 0.0
    if p[_P_HAS_WAVES] != 0.0:
        e0 = p[_P_WAMP] * math.sin(p[_P_WW] * t + ph[3])
        e1 = p[_P_WAMP + 1] * math.sin(p[_P_WW + 1] * t + ph[4])
        e2 = p[_P_WAMP + 2] * math.sin(p[_P_WW + 2] * t + ph[5])
        e3 = p[_P_WAMP + 3] * math.sin(p[_P_WW + 3] * t + ph[6])
        e4 = p[_P_WAMP + 4] * math.sin(p[_P_WW + 4] * t + ph[7])
        e5 = p[_P_WAMP + 5] * math.sin(p[_P_WW + 5] * t + ph[8])
    f0 = tau[0] - c0 - d0 - g0 + ma[0] * dcb0 + e0
    f1 = tau[1] - c1 - d1 - g1 + ma[1] * dcb1 + e1
    f2 = tau[2] - c2 - d2 - g2 + ma[2] * dcb2 + e2
    f3 = tau[3] - c3 - d3 - g3 + e3
    f4 = tau[4] - c4 - d4 - g4 + e4
    f5 = tau[5] - c5 - d5 - g5 + e5
    for j in range(6):
        k = _P_MINV + 6 * j
        dx[7 + j] = p[k] * f0 + p[k + 1] * f1 + p[k + 2] * f2 + p[k + 3] * f3 + p[k + 4] * f4 + p[k + 5] * f5
    # kinematics
    dx[0] = r00 * u + r01 * v + r02 * w
    dx[1] = r10 * u + r11 * v + r12 * w
    dx[2] = r20 * u + r21 * v + r22 * w
    dx[3] = 0.5 * (-qx * pr - qy * qr - qz * rr)
    dx[4] = 0.5 * (qw * pr - qz * qr + qy * rr)
    dx[5] = 0.5 * (qz * pr + qw * qr - qx * rr)
    dx[6] = 0.5 * (-qy * pr + qx * qr + qw * rr)


# Layout of a vehicle's row in the kernel buffer: state, actuator state, last nu'.
B_X = 0  # 13, the rigid-body state
B_THRUST = 13  # 4, thrust produced (N)
B_ANGLE = 17  # 4, servo angle reached (rad)
B_NU_DOT = 21  # 6, nu' at the end of the last call
N_BUFFER = 27


def new_buffer(n_vehicles: int) -> FloatArray:
    """A zeroed kernel buffer for ``n_vehicles`` (identity attitude), shape (N, 27)."""
    buf = np.zeros((n_vehicles, N_BUFFER))
    buf[:, B_X + 3] = 1.0
    return buf


@numba.njit(cache=True)
def advance(
    buf: FloatArray, targets: FloatArray, t0_s: float, n_steps: int, p: FloatArray, phases: FloatArray
) -> None:
    """Advance ``N`` vehicles by ``n_steps`` steps of ``dt`` in place (numba kernel).

    ``buf`` (N, 27) holds each vehicle's state, thrust, angle and last nu' (the ``B_*``
    offsets); ``targets`` (N, 8) the thrust (N) and servo angle (rad) the held commands
    ask for; ``phases`` (N, 9) the disturbance phases. Each step: ESC lag and servo
    slew/dead band advance over dt (:mod:`hil.actuators`), then one RK4 step of the rigid
    body with the wrench of the new actuator state held; the quaternion is renormalised.
    Step k starts at ``t0_s + k dt``; nu' is evaluated at the final state.
    """
    n = buf.shape[0]
    dt = p[_P_DT]
    tau_esc = p[_P_TAU_ESC]
    slew = p[_P_SLEW]
    dead = p[_P_DEAD]
    tau = np.empty(6)
    k1 = np.empty(N_STATE)
    k2 = np.empty(N_STATE)
    k3 = np.empty(N_STATE)
    k4 = np.empty(N_STATE)
    xs = np.empty(N_STATE)
    for i in range(n):
        xi = buf[i, B_X : B_X + N_STATE]
        fi = buf[i, B_THRUST : B_THRUST + 4]
        ai = buf[i, B_ANGLE : B_ANGLE + 4]
        ph = phases[i]
        for k in range(n_steps):
            t = t0_s + k * dt
            for j in range(4):
                fi[j] = esc_lag_step(fi[j], targets[i, j], dt, tau_esc)
                ai[j] = servo_step(ai[j], targets[i, 4 + j], dt, slew, dead)
            _wrench_nb(p, fi, ai, tau)
            _rhs_nb(xi, tau, t, p, ph, k1)
            for j in range(N_STATE):
                xs[j] = xi[j] + 0.5 * dt * k1[j]
            _rhs_nb(xs, tau, t + 0.5 * dt, p, ph, k2)
            for j in range(N_STATE):
                xs[j] = xi[j] + 0.5 * dt * k2[j]
            _rhs_nb(xs, tau, t + 0.5 * dt, p, ph, k3)
            for j in range(N_STATE):
                xs[j] = xi[j] + dt * k3[j]
            _rhs_nb(xs, tau, t + dt, p, ph, k4)
            for j in range(N_STATE):
                xi[j] += dt / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
            qn = math.sqrt(xi[3] * xi[3] + xi[4] * xi[4] + xi[5] * xi[5] + xi[6] * xi[6])
            for j in range(3, 7):
                xi[j] /= qn
        _wrench_nb(p, fi, ai, tau)
        _rhs_nb(xi, tau, t0_s + n_steps * dt, p, ph, k1)
        for j in range(6):
            buf[i, B_NU_DOT + j] = k1[7 + j]


def kernel_thruster_wrench(model: PlantModel, thrust_n: ArrayLike, angle_rad: ArrayLike) -> FloatArray:
    """The kernel's inlined thruster wrench, exposed so tests can hold it against ``thruster_wrench``."""
    p = pack_params(model, 1e-3)
    tau = np.empty(6)
    _wrench_nb(
        p, np.asarray(thrust_n, dtype=np.float64).copy(), np.asarray(angle_rad, dtype=np.float64).copy(), tau
    )
    return tau


def kernel_rhs(p: FloatArray, x: ArrayLike, tau: ArrayLike, t_s: float, phases: ArrayLike) -> FloatArray:
    """The kernel's state derivative for a packed ``p`` (exposed for tests against :func:`reference_rhs`)."""
    dx = np.empty(N_STATE)
    _rhs_nb(
        np.asarray(x, dtype=np.float64).copy(),
        np.asarray(tau, dtype=np.float64).copy(),
        float(t_s),
        p,
        np.asarray(phases, dtype=np.float64).copy(),
        dx,
    )
    return dx
