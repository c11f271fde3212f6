"""The offline experiment: plant, controller, allocation and the force -> PWM map in one process.

One control period of :func:`run_mission`::

    state  = VehicleState(t, eta (angles unwrapped), nu)     # an explicit copy of the truth
    out    = controller.step(state, mission.window(t, Np, dT))
    alloc  = allocator.allocate(out.wrench, dT)
    pwm    = vehicle.esc.pwm_from_thrust(f_i), vehicle.servo.pwm_from_angle(i, th_i)
    plant.step(esc_pwm, servo_pwm, n_steps = dT / plant_dt)  # 50 steps of 1 ms at 20 Hz

The controller never sees the plant object: it gets a :class:`VehicleState` built from
the plant's state ("perfect state", DESIGN section 2), the same interface the ground
station feeds from its estimator. The force -> PWM map is the vehicle description's,
the same functions the firmware's mixer calls.

Disturbance (the paper's ``eta_e``, a pose amplitude): the plant's wave forces and
moments ``tau_E,i = A_i sin(w_i t + phase_i)`` (body frame, seeded phases) with
``A_i = eta_e,i |-(M_ii) w_i^2 + j D_lin,ii w_i|``: the amplitude whose steady response
on the uncontrolled, linearly damped DOF ``i`` is a pose sine of peak ``eta_e,i``
(:func:`wave_amplitude_from_pose`). Quadratic damping and coupling are left out of that
conversion (documented, not tuned).

Theta-tilde: the true inner model is the plant's own dynamics (:mod:`hil.dynamics`,
Coriolis and quadratic damping included) linearised at the measured velocity (analytic
Jacobian, checked against finite differences of the plant in the tests), restricted to
the controlled DOF and discretised over the control period the way the controller
discretises its model (exact ZOH, :class:`InnerModelLinearizer`).
Recorded every step: ``theta_tilde_norm``, ``||Theta_true - Theta_hat||_F`` in the adaptive
law's own normalised coordinates (``CascadeMPC.theta_tilde_norm``: the quantity eq. 12
never increases; the plain norm of the physical ``[Phi2 Gamma2]`` mixes units whose
entries span 1e-3..1 and is used only for controllers without that method), and
``theta_tilde_rel``, the block-relative form ``hypot(||Phi~||/||Phi||, ||Gamma~||/||Gamma||)``
in physical units.

The controller is told the wrench the allocation delivered (``observe_applied``) after
every step, so its adaptive law learns from what the thrusters were asked to give, not
from a command the allocation could not meet.

The loop runs with one BLAS thread (threadpoolctl): see :func:`run_mission`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from groundstation.allocation import ThrustAllocator
from groundstation.config import TUNINGS, ControllerConfig, load_controller_config
from groundstation.control_types import DOF_NAMES, Controller, VehicleState
from groundstation.controllers import make_controller
from groundstation.metrics import (
    command_ripple,
    oscillation,
    percentiles_us,
    rmse,
    settling_time,
    steady_state_error,
    steady_state_max,
    target_motion_slack,
    tracking_error,
    ultimate_bound,
)
from groundstation.missions import Mission
from hil.disturbances import CurrentConfig, WaveConfig
from hil.dynamics import (
    PlantModel,
    coriolis_added,
    coriolis_rb,
    mass_matrix,
    plant_model,
    wave_amplitude_from_pose,
)
from hil.errors import RunnerError
from hil.plant import Plant, PlantConfig, PlantState
from protocol.vehicle import EscCurve, ServoMap, VehicleDescription, load_vehicle

__all__ = [
    "BANDS",
    "CONTROLLERS",
    "InnerModelLinearizer",
    "RunOptions",
    "RunRecord",
    "RunResult",
    "compute_metrics",
    "plant_setup",
    "run_mission",
    "settling_scale",
    "true_inner_model",
    "wave_amplitude_from_pose",
]

FloatArray = NDArray[np.float64]
_log = logging.getLogger(__name__)

CONTROLLERS: tuple[str, ...] = ("ffampc", "mpc", "pid")

#: Settling bands reported for every DOF (fractions of the settling scale).
BANDS: tuple[float, ...] = (0.02, 0.05, 0.10)

#: Smallest settling scale (m or rad) for a DOF that starts on a constant reference.
SCALE_FLOOR: float = 0.05


@dataclass(frozen=True)
class RunOptions:
    """How to run a mission; ``None`` means the mission's own setting."""

    controller: str = "ffampc"
    disturbance: bool | None = None
    model_error_pct: float | None = None
    seed: int = 0
    duration_s: float | None = None
    plant_dt_s: float = 0.001
    theta_tilde: bool = True
    controller_config: ControllerConfig | None = None
    #: "true-state" (the plain controller file: this runner feeds the true state) or
    #: "estimated-state" (its ``[estimated_state]`` overrides, what ``oat-gcs`` runs over the wire)
    tuning: str = "true-state"

    def __post_init__(self) -> None:
        if self.tuning not in TUNINGS:
            raise ValueError(f"tuning must be one of {', '.join(TUNINGS)}, got {self.tuning!r}")


@dataclass(frozen=True)
class RunRecord:
    """Time series at the control rate (row k: the state at ``t_s[k]`` and the command answering it)."""

    t_s: FloatArray
    eta: FloatArray  # (n, 6) measured pose, roll and yaw unwrapped
    nu: FloatArray  # (n, 6)
    eta_ref: FloatArray  # (n, 6)
    wrench_cmd: FloatArray  # (n, 6) the controller's output
    wrench_alloc: FloatArray  # (n, 6) what the allocation achieves
    force_n: FloatArray  # (n, 4)
    angle_rad: FloatArray  # (n, 4)
    esc_pwm_us: FloatArray  # (n, 4)
    servo_pwm_us: FloatArray  # (n, 4)
    saturated: NDArray[np.bool_]  # (n,)
    solve_time_us: FloatArray  # (n,) controller's QP time (outer + inner), NaN for PID
    step_time_us: FloatArray  # (n,) wall time of controller.step
    allocation_time_us: FloatArray  # (n,) wall time of allocator.allocate
    theta_tilde_norm: FloatArray  # (n,) ||Theta_true - Theta_hat||_F, NaN without theta_hat
    #: (n,) sqrt((||Phi~|| / ||Phi||)^2 + (||Gamma~|| / ||Gamma||)^2): Gamma's entries (~dT/M) are
    #: 500x smaller than Phi's, so the plain norm sees Phi only
    theta_tilde_rel: FloatArray | None = None
    #: (n, d * 2d) the plant's [Phi Gamma] in the adaptive law's coordinates, row-major per step
    #: (``CascadeMPC.normalised_theta``), NaN where not recorded: the moving target of theta_tilde_norm
    theta_true: FloatArray | None = None
    #: (n,) at each adaptive update (NaN elsewhere): |x_tilde| and |x_{k+1} - Theta_true X_k|, the
    #: part of the measured increment no inner model explains (disturbance, lag, slew, coupling)
    adapt_x_tilde: FloatArray | None = None
    adapt_residual: FloatArray | None = None


@dataclass(frozen=True)
class RunResult:
    """A finished run: what was run, the record, the metrics and the wall time."""

    mission: Mission
    options: RunOptions
    disturbance_on: bool
    model_error_pct: float
    record: RunRecord
    metrics: Mapping[str, Any]
    wall_s: float

    def to_json(self) -> dict[str, Any]:
        """The metrics plus the run's definition, JSON-ready (NaN becomes null)."""
        out: dict[str, Any] = {
            "mission": self.mission.name,
            "controller": self.options.controller,
            "dofs": list(self.mission.dof_names),
            "duration_s": float(self.record.t_s[-1] - self.record.t_s[0]) if len(self.record.t_s) else 0.0,
            "seed": self.options.seed,
            "tuning": self.options.tuning,
            "disturbance": self.disturbance_on,
            "model_error_pct": self.model_error_pct,
            "control_rate_hz": self.mission.control_rate_hz,
            "plant_rate_hz": 1.0 / self.options.plant_dt_s,
            "wall_s": self.wall_s,
        }
        out.update(self.metrics)
        return _json_clean(out)


def _json_clean(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _json_clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _json_clean(x.tolist())
    if isinstance(x, np.bool_ | bool):
        return bool(x)
    if isinstance(x, np.integer | int):
        return int(x)
    if isinstance(x, np.floating | float):
        return float(x) if math.isfinite(x) else None
    return x


# ---------------------------------------------------------------- physics helpers


class InnerModelLinearizer:
    """The plant's velocity dynamics on ``dofs``, linearised at a velocity and ZOH-discretised.

    ``nu' = M^-1 (tau - C(nu) nu - D(nu) nu)`` (no current, no restoring: the paper's
    neutral case). ``C = C_RB + C_A`` is linear in ``nu``, so with the precomputed
    ``T_j = C(e_j)`` the Jacobian of ``C(nu) nu`` is ``C(nu) + [T_1 nu ... T_6 nu]``
    exactly; that of the diagonal ``D(nu) nu`` is ``D_lin + 2 D_quad |nu|``. The matrices
    come from :mod:`hil.dynamics` (the plant's own functions), the derivative by hand
    because finite differences of them cost 2 ms a step, too slow for a 20 Hz record.
    """

    def __init__(self, model: PlantModel, dofs: Sequence[int], dt_s: float) -> None:
        self.model = model
        self.idx = list(dofs)
        self.dt_s = dt_s
        eye = np.eye(6)
        self._t = np.stack([coriolis_rb(model, eye[j]) + coriolis_added(model, eye[j]) for j in range(6)])
        self._m_inv: FloatArray = np.asarray(np.linalg.inv(mass_matrix(model)), dtype=np.float64)

    def continuous(self, nu: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(A_c, B_c) of the full 6-DOF velocity dynamics at ``nu``."""
        nu = np.asarray(nu, dtype=np.float64)
        c_nu = np.einsum("j,jik->ik", nu, self._t)
        j_c = c_nu + np.einsum("jik,k->ij", self._t, nu)
        j_d = np.diag(self.model.linear_damping + 2.0 * self.model.quadratic_damping * np.abs(nu))
        a_c: FloatArray = -self._m_inv @ (j_c + j_d)
        b_c: FloatArray = self._m_inv
        return a_c, b_c

    def __call__(self, nu: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(Phi, Gamma) on the DOF subset over one control period."""
        a_full, b_full = self.continuous(nu)
        ix = np.ix_(self.idx, self.idx)
        k = len(self.idx)
        block = np.zeros((2 * k, 2 * k))
        block[:k, :k] = a_full[ix] * self.dt_s
        block[:k, k:] = b_full[ix] * self.dt_s
        e = np.asarray(scipy.linalg.expm(block), dtype=np.float64)
        return e[:k, :k], e[:k, k:]


def true_inner_model(
    model: PlantModel, nu: FloatArray, dofs: Sequence[int], dt_s: float
) -> tuple[FloatArray, FloatArray]:
    """One-off :class:`InnerModelLinearizer`: (Phi, Gamma) of the plant at ``nu`` on ``dofs``."""
    return InnerModelLinearizer(model, dofs, dt_s)(nu)


def _theta_tilde(theta_hat: Any, phi: FloatArray, gamma: FloatArray) -> tuple[float, float]:
    """``||Theta - Theta_hat||_F`` and its block-relative form (each block over its true norm)."""
    th = np.asarray(theta_hat, dtype=np.float64)
    k = phi.shape[0]
    if th.shape == (k, 2 * k):
        d_phi = np.linalg.norm(phi - th[:, :k])
        d_gamma = np.linalg.norm(gamma - th[:, k:])
        rel = math.hypot(d_phi / np.linalg.norm(phi), d_gamma / np.linalg.norm(gamma))
        return float(math.hypot(d_phi, d_gamma)), float(rel)
    if th.shape == (2 * k, 3 * k):  # Wang's augmented [A B] of the incremental model
        true = np.hstack([np.block([[phi, np.zeros((k, k))], [phi, np.eye(k)]]), np.vstack([gamma, gamma])])
        return float(np.linalg.norm(true - th)), math.nan
    return math.nan, math.nan


class _Unwrapper:
    """Keeps roll and yaw continuous across +-pi, as a ground station does for its controller."""

    def __init__(self, eta0: FloatArray) -> None:
        self._prev = np.array(eta0, dtype=np.float64)

    def __call__(self, eta: FloatArray) -> FloatArray:
        out = np.array(eta, dtype=np.float64)
        for d in (3, 5):
            out[d] = self._prev[d] + math.remainder(out[d] - self._prev[d], 2.0 * math.pi)
        self._prev = out
        return out


# ---------------------------------------------------------------- the run


def _controller_config(options: RunOptions, model_error_pct: float) -> ControllerConfig:
    base = (options.controller_config or load_controller_config()).for_tuning(options.tuning)
    return dataclasses.replace(
        base, control=dataclasses.replace(base.control, model_error_pct=model_error_pct)
    )


def _full_wrench(wrench: Any, dofs: Sequence[int]) -> FloatArray:
    w = np.asarray(wrench, dtype=np.float64).ravel()
    if w.shape == (6,):
        return w
    out = np.zeros(6)
    out[list(dofs)] = w
    return out


def plant_setup(
    mission: Mission,
    vehicle: VehicleDescription,
    disturbance_on: bool,
    seed: int | None,
    dt_s: float = 0.001,
) -> tuple[PlantConfig, PlantState]:
    """The plant configuration and initial state of a mission (neutral buoyancy, the paper's case).

    With ``disturbance_on`` the mission's pose-amplitude disturbance becomes wave forces
    (:func:`wave_amplitude_from_pose`) and its constant current the plant's mean current.
    """
    waves, current = WaveConfig(), CurrentConfig()
    if disturbance_on:
        spec = mission.disturbance
        model = plant_model(vehicle, neutral_buoyancy=True)
        waves = WaveConfig(
            amplitude=tuple(wave_amplitude_from_pose(model, spec.pose_amplitude, spec.period_s)),
            period_s=tuple(spec.period_s),
        )
        current = CurrentConfig(mean_ned_m_s=tuple(spec.current_ned_m_s))
    config = PlantConfig(dt_s=dt_s, neutral_buoyancy=True, current=current, waves=waves, seed=seed)
    return config, PlantState.from_eta(mission.initial.eta, mission.initial.nu)


def _loop(
    n_steps: int,
    t_grid: FloatArray,
    plant: Plant,
    unwrap: _Unwrapper,
    mission: Mission,
    ctrl: Controller,
    allocator: ThrustAllocator,
    dofs: Sequence[int],
    dt_ctrl: float,
    esc_map: EscCurve,
    servo_map: ServoMap,
    rec: dict[str, FloatArray],
    saturated: NDArray[np.bool_],
    options: RunOptions,
    linearize: InnerModelLinearizer,
    n_sub: int,
    progress: Callable[[float], None] | None,
) -> None:
    """The control loop of :func:`run_mission`, filling ``rec`` and ``saturated`` in place."""
    law_norm = getattr(ctrl, "theta_tilde_norm", None)
    law_theta = getattr(ctrl, "normalised_theta", None)
    for k in range(n_steps):
        t = float(t_grid[k])
        truth = plant.state
        eta = unwrap(truth.eta)
        state = VehicleState(t_s=t, eta=eta, nu=np.array(truth.nu))
        window = mission.window(t, ctrl.horizon, dt_ctrl)
        c0 = time.perf_counter()
        out = ctrl.step(state, window)
        c1 = time.perf_counter()
        alloc = allocator.allocate(_full_wrench(out.wrench, dofs), dt_ctrl)
        c2 = time.perf_counter()
        # the adaptive law learns from what was delivered, skipping slew-limited periods
        ctrl.observe_applied(alloc.wrench, alloc.slew_limited)
        rec["step_time_us"][k] = (c1 - c0) * 1e6
        rec["allocation_time_us"][k] = (c2 - c1) * 1e6
        esc = [esc_map.pwm_from_thrust(float(f)) for f in alloc.force_n]
        servo = [servo_map.pwm_from_angle(i, float(a)) for i, a in enumerate(alloc.angle_rad)]
        rec["eta"][k] = eta
        rec["nu"][k] = truth.nu
        rec["wrench_cmd"][k] = _full_wrench(out.wrench, dofs)
        rec["wrench_alloc"][k] = alloc.wrench
        rec["force_n"][k] = alloc.force_n
        rec["angle_rad"][k] = alloc.angle_rad
        rec["esc_pwm_us"][k] = esc
        rec["servo_pwm_us"][k] = servo
        saturated[k] = alloc.saturated
        internals = out.internals
        if "solve_time_us_outer" in internals or "solve_time_us_inner" in internals:
            rec["solve_time_us"][k] = float(internals.get("solve_time_us_outer", 0.0)) + float(
                internals.get("solve_time_us_inner", 0.0)
            )
        if options.theta_tilde and "theta_hat" in internals:
            phi, gamma = linearize(np.asarray(truth.nu))
            rec["theta_tilde_norm"][k], rec["theta_tilde_rel"][k] = _theta_tilde(
                internals["theta_hat"], phi, gamma
            )
            if law_norm is not None:  # one definition: the norm the adaptive law bounds
                rec["theta_tilde_norm"][k] = law_norm(phi, gamma)
            if law_theta is not None:
                theta_true = np.asarray(law_theta(phi, gamma))
                rec["theta_true"][k] = theta_true.ravel()
                if float(internals.get("adapt_gain", 0.0)) > 0.0 and "adapt_regressor" in internals:
                    x_k = np.asarray(internals["adapt_regressor"])
                    y_k = np.asarray(internals["adapt_measured"])
                    rec["adapt_x_tilde"][k] = float(internals["adapt_x_tilde_norm"])
                    rec["adapt_residual"][k] = float(np.linalg.norm(y_k - theta_true @ x_k))
        plant.step(esc, servo, n_sub)
        if progress is not None:
            progress((k + 1) / n_steps)


def run_mission(
    mission: Mission,
    options: RunOptions = RunOptions(),
    vehicle: VehicleDescription | None = None,
    progress: Callable[[float], None] | None = None,
    controller: Controller | None = None,
) -> RunResult:
    """Run ``mission`` offline with ``options.controller``; ``progress(fraction)`` is called each step.

    ``controller`` replaces the one ``make_controller`` would build (same step contract).
    """
    if controller is None and options.controller not in CONTROLLERS:
        raise RunnerError(f"controller must be one of {', '.join(CONTROLLERS)}, got {options.controller!r}")
    veh = vehicle or load_vehicle()
    dist_on = mission.disturbance.enabled if options.disturbance is None else options.disturbance
    model_error = mission.model_error_pct if options.model_error_pct is None else options.model_error_pct
    duration = mission.duration_s if options.duration_s is None else options.duration_s
    dt_ctrl = mission.control_dt_s
    n_sub = round(dt_ctrl / options.plant_dt_s)
    if n_sub < 1 or abs(n_sub * options.plant_dt_s - dt_ctrl) > 1e-9:
        raise RunnerError(
            f"control period {dt_ctrl} s is not a multiple of the plant step {options.plant_dt_s}"
        )
    n_steps = round(duration / dt_ctrl)
    if duration < dt_ctrl - 1e-9:  # (no step, no metric: the summary's means would be of nothing)
        raise RunnerError(
            f"duration {duration:g} s is shorter than one control period ({dt_ctrl:g} s at "
            f"{1.0 / dt_ctrl:g} Hz): nothing to run"
        )

    model = plant_model(veh, neutral_buoyancy=True)
    plant_cfg, initial = plant_setup(mission, veh, dist_on, options.seed, options.plant_dt_s)
    plant = Plant(veh, plant_cfg, initial=initial)
    dofs = mission.dofs
    cfg = _controller_config(options, model_error)
    ctrl = controller or make_controller(options.controller, veh, dofs, cfg, options.seed)
    if abs(ctrl.dt_s - dt_ctrl) > 1e-12:
        _log.warning("controller period %.4f s differs from the mission's %.4f s", ctrl.dt_s, dt_ctrl)
    allocator = ThrustAllocator(
        veh, dofs, turn_weight=cfg.allocation.turn_weight, side_lock=cfg.allocation.side_lock_for(dofs)
    )
    ctrl.reset(VehicleState(t_s=0.0, eta=mission.controller_initial_eta(), nu=np.array(mission.initial.nu)))
    unwrap = _Unwrapper(mission.initial.eta)
    linearize = InnerModelLinearizer(model, dofs, dt_ctrl)

    rec: dict[str, FloatArray] = {
        "eta": np.empty((n_steps, 6)),
        "nu": np.empty((n_steps, 6)),
        "wrench_cmd": np.empty((n_steps, 6)),
        "wrench_alloc": np.empty((n_steps, 6)),
        "force_n": np.empty((n_steps, 4)),
        "angle_rad": np.empty((n_steps, 4)),
        "esc_pwm_us": np.empty((n_steps, 4)),
        "servo_pwm_us": np.empty((n_steps, 4)),
        "solve_time_us": np.full(n_steps, math.nan),
        "step_time_us": np.empty(n_steps),
        "allocation_time_us": np.empty(n_steps),
        "theta_tilde_norm": np.full(n_steps, math.nan),
        "theta_tilde_rel": np.full(n_steps, math.nan),
        "theta_true": np.full((n_steps, 2 * len(dofs) ** 2), math.nan),
        "adapt_x_tilde": np.full(n_steps, math.nan),
        "adapt_residual": np.full(n_steps, math.nan),
    }
    saturated = np.zeros(n_steps, dtype=bool)
    t_grid = dt_ctrl * np.arange(n_steps, dtype=np.float64)
    esc_map, servo_map = veh.esc, veh.servo
    # One BLAS thread: every matrix here is at most 16 x 16, and OpenBLAS's worker threads on a
    # shared 2-core machine turn a 40 us LAPACK call (expm, solve) into 2-15 ms (measured).
    with threadpool_limits(limits=1, user_api="blas"):
        wall0 = time.perf_counter()
        _loop(
            n_steps, t_grid, plant, unwrap, mission, ctrl, allocator, dofs, dt_ctrl, esc_map, servo_map,
            rec, saturated, options, linearize, n_sub, progress,
        )  # fmt: skip
        wall = time.perf_counter() - wall0
    eta_ref, _ = mission.reference(t_grid)
    record = RunRecord(
        t_s=t_grid,
        eta=rec["eta"],
        nu=rec["nu"],
        eta_ref=eta_ref,
        wrench_cmd=rec["wrench_cmd"],
        wrench_alloc=rec["wrench_alloc"],
        force_n=rec["force_n"],
        angle_rad=rec["angle_rad"],
        esc_pwm_us=rec["esc_pwm_us"],
        servo_pwm_us=rec["servo_pwm_us"],
        saturated=saturated,
        solve_time_us=rec["solve_time_us"],
        step_time_us=rec["step_time_us"],
        allocation_time_us=rec["allocation_time_us"],
        theta_tilde_norm=rec["theta_tilde_norm"],
        theta_tilde_rel=rec["theta_tilde_rel"],
        theta_true=rec["theta_true"],
        adapt_x_tilde=rec["adapt_x_tilde"],
        adapt_residual=rec["adapt_residual"],
    )
    metrics = compute_metrics(mission, record)
    law = getattr(ctrl, "estimator", None)  # the Lyapunov margin with the controller's own alpha
    if law is not None and hasattr(law, "alpha"):
        metrics["adaptation"] = _adaptation_figures(record, float(law.alpha))
    metrics["wall_s"] = wall
    # what the loop itself costs beyond controller.step and allocate (plant, PWM map, reference, record)
    metrics["loop_overhead_s"] = wall - 1e-6 * float(
        np.sum(record.step_time_us) + np.sum(record.allocation_time_us)
    )
    metrics["real_time_factor"] = duration / wall if wall > 0 else math.inf
    metrics["pwm_clamped"] = plant.pwm_clamped
    _log.info("%s/%s: %.1f s simulated in %.2f s wall", mission.name, options.controller, duration, wall)
    return RunResult(mission, options, bool(dist_on), float(model_error), record, metrics, wall)


# ---------------------------------------------------------------- metrics of a run


def settling_scale(mission: Mission, eta_ref: FloatArray, error0: float, dof: int) -> float:
    """What a DOF's settling bands are fractions of: the initial error, else the reference's span."""
    if abs(error0) >= SCALE_FLOOR:
        return abs(error0)
    span = float(np.ptp(eta_ref[:, dof])) if len(eta_ref) else 0.0
    return max(span, SCALE_FLOOR)


#: Default alpha for the Lyapunov margin below (the shipped [adaptive] alpha); run_mission
#: uses the controller's own.
_ALPHA_FOR_MARGIN = 0.5


def _adaptation_figures(record: RunRecord, alpha: float = _ALPHA_FOR_MARGIN) -> dict[str, float] | None:
    """How much of what the adaptive law saw an inner model can explain, over its updates.

    With ``x_tilde = Theta_tilde X + w`` (``w`` the residual no Theta explains), one normalised
    step changes ``||Theta_tilde||^2`` by at most ``-lambda_eff |x_tilde| (alpha |x_tilde| - 2|w|)``
    (docs/controller.md): a decrease is guaranteed only when ``|x_tilde| >= 2 |w| / alpha``.
    """
    xt, w = record.adapt_x_tilde, record.adapt_residual
    if xt is None or w is None:
        return None
    ok = np.isfinite(xt) & np.isfinite(w)
    if not np.any(ok):
        return None
    xt, w = xt[ok], w[ok]
    return {
        "updates": int(ok.sum()),
        "x_tilde_median": float(np.median(xt)),
        "residual_median": float(np.median(w)),
        "residual_p90": float(np.percentile(w, 90)),
        "decrease_guaranteed_fraction": float(np.mean(xt >= 2.0 * w / alpha)),
    }


def compute_metrics(mission: Mission, record: RunRecord) -> dict[str, Any]:
    """The run's metrics per controlled DOF (see :mod:`groundstation.metrics` for definitions)."""
    t = record.t_s
    dofs = mission.dofs
    err = tracking_error(record.eta, record.eta_ref, dofs)
    per_dof_rmse = np.atleast_1d(rmse(err))
    out: dict[str, Any] = {
        "rmse": {DOF_NAMES[d]: float(per_dof_rmse[j]) for j, d in enumerate(dofs)},
        "settling_time_s": {},
        "settled_within": {},
        "settling_scale": {},
        "oscillation": {},
        "steady_state_error": {},
        "steady_state_max": {},
        "rmse_after_settling": {},
    }
    # total: RMS over all controlled DOF together (m and rad mixed, as the paper's single figures)
    out["rmse"]["total"] = float(np.sqrt(np.mean(err * err))) if err.size else math.nan
    for j, d in enumerate(dofs):
        name = DOF_NAMES[d]
        e = err[:, j]
        scale = settling_scale(mission, record.eta_ref, float(e[0]), d)
        s = settling_time(t, e, scale, 0.05, 0.10)
        out["settling_scale"][name] = scale
        out["settling_time_s"][name] = {"time_s": s.time_s, "band": s.band, "flagged": s.flagged}
        out["settled_within"][name] = {f"{b:g}": settling_time(t, e, scale, b, None).time_s for b in BANDS}
        after = s.time_s if s.settled else math.nan
        out["oscillation"][name] = oscillation(t, e, after)
        out["steady_state_error"][name] = steady_state_error(t, e)
        out["steady_state_max"][name] = steady_state_max(t, e)
        out["rmse_after_settling"][name] = float(rmse(e[t >= after])) if s.settled else math.nan
    out["saturated_fraction"] = float(np.mean(record.saturated)) if len(record.saturated) else 0.0
    # the same over the last three quarters (after the initial transient) and the command's
    # ripple there: the two figures a limit cycle between controller and allocation shows
    late = t >= (t[0] + 0.25 * (t[-1] - t[0])) if len(t) else np.zeros(0, dtype=bool)
    out["saturated_fraction_late"] = float(np.mean(record.saturated[late])) if np.any(late) else 0.0
    t_late = float(t[late][0]) if np.any(late) else 0.0
    ripple = command_ripple(t, record.wrench_cmd[:, list(dofs)], after_s=t_late) if len(t) else np.zeros(0)
    out["command_ripple"] = {DOF_NAMES[d]: float(ripple[j]) for j, d in enumerate(dofs) if j < len(ripple)}
    for key, series in (
        ("theta_tilde_norm", record.theta_tilde_norm),
        ("theta_tilde_rel", record.theta_tilde_rel),
    ):
        if series is not None and np.any(np.isfinite(series)):
            # theta_tilde_norm is a distance to a moving target (the plant linearised at the
            # measured velocity): its windowed maximum may grow by what the target's own motion
            # explains with Theta_hat held (target_motion_slack); only growth beyond that is the
            # law drifting. The plain criterion (slack 0) is kept beside it.
            slack = 0.0
            if key == "theta_tilde_norm" and record.theta_true is not None:
                slack = target_motion_slack(t, record.theta_true)
            b = ultimate_bound(t, series, slack=slack)
            out[key] = {
                "max": b.max,
                "final_bound": b.final_bound,
                "previous_bound": b.previous_bound,
                "initial": b.initial,
                "final_window_fraction": b.tail_fraction,
                "target_motion_slack": b.slack,
                "bounded": b.bounded,
                "bounded_fixed_target": dataclasses.replace(b, slack=0.0).bounded,
            }
        else:
            out[key] = None
    out["adaptation"] = _adaptation_figures(record)
    out["solve_time_us"] = percentiles_us(record.solve_time_us)
    out["step_time_us"] = percentiles_us(record.step_time_us)
    out["allocation_time_us"] = percentiles_us(record.allocation_time_us)
    return out
