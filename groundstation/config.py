"""Controller configuration: Np, Nc, weights, adaptation, solver, PID tuning.

Loaded from ``groundstation/data/controller.toml`` (or a file of the same shape) into
frozen dataclasses, validated once; a bad value is refused with its dotted key and
the reason (:class:`ControllerConfigError`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from groundstation.allocation import MAX_TURN_WEIGHT
from groundstation.errors import ControllerConfigError
from protocol.datafile import TableReader, read_table_file

__all__ = [
    "TUNINGS",
    "AdaptiveConfig",
    "AllocationConfig",
    "ControlConfig",
    "ControllerConfig",
    "ControllerConfigError",
    "LoopConfig",
    "PidConfig",
    "PidTuningConfig",
    "SolverConfig",
    "default_config_path",
    "load_controller_config",
    "parse_controller_config",
]


@dataclass(frozen=True)
class ControlConfig:
    """Loop rate and the bias of the initial inner model."""

    rate_hz: float
    model_error_pct: float

    @property
    def dt_s(self) -> float:
        """The control period."""
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class LoopConfig:
    """One incremental MPC of the cascade (outer: pose -> velocity, inner: velocity -> wrench)."""

    np: int
    nc: int
    r1: float
    r2: float
    terminal: bool
    error_scale: tuple[float, ...] = (1.0,) * 6
    velocity_fraction: float = 0.8
    velocity_cap: tuple[float, ...] = (1.0,) * 6
    accel_fraction: float = 0.5
    delta_tau_fraction: float = 0.25
    tau_fraction: float = 1.0
    # inner loop: the model carries the ESC's first-order thrust lag as a state driven by the
    # last "command" or the wrench "delivered" for it; "off": no lag state (docs/controller.md)
    thrust_lag: str = "off"
    # outer loop: the velocity plan is a deviation from the reference's own velocity (the window's
    # pose increments through Gamma1), so the input held after the Nc moves follows the reference
    # instead of lagging it (docs/controller.md, "Reference feedforward"); False: Wang's plain form
    reference_feedforward: bool = False
    # outer loop, FF-AMPC: the free response's pose increment. "velocity": J(eta_k) nu_k dT from the
    # measured velocity; "increment": the measured pose increment carried into the current frame,
    # J(eta_k) J(eta_{k-1})^-1 (eta_k - eta_{k-1}) (Wang's state increment of eq. 8, consistent with a
    # Gamma1 that moves with J; the MPC baseline's eta_k - eta_{k-1} wherever J is constant);
    # "trapezoid": J(eta_k) (nu_k + nu_{k-1}) / 2 dT, the measured increment to second order where J is
    # constant, in the current frame without J_{k-1}^-1 (measured: breaks the 6-DOF composites as
    # "increment" does, through the adaptive law; docs/controller.md)
    free_response: str = "velocity"
    # inner loop: weight of the measured velocity increment in the state increment the MPC
    # predicts from (1: the measured difference, Wang's plain form; below 1: the model's
    # one-step prediction corrected by this share of the innovation, an observer on the
    # augmented model, docs/controller.md "Estimate noise")
    increment_gain: tuple[float, ...] = (1.0,) * 6
    # inner loop: the same for the velocity itself (1: the measured velocity; below 1: the
    # observer's, which then also feeds the outer loop's pose increment and held velocity)
    velocity_gain: float = 1.0
    # outer loop: the same for the position (x, y, z only; 1: the measured pose; below 1: the
    # observer's, predicted by the pose increment the velocity estimate gives)
    position_gain: float = 1.0


@dataclass(frozen=True)
class AllocationConfig:
    """How the loop's thrust allocation weighs a servo's turn (``groundstation.allocation``)."""

    #: a force across a servo's present line costs 1 + this times one along it (0: minimum effort)
    turn_weight: float = 0.0
    #: each thruster keeps its force's sign (its side of the tilt limit) with hysteresis, a pair sharing
    #: a push on one side (``ThrustAllocator(side_lock=True)``; docs/controller.md, "Sides"), in missions
    #: that control all six DOF (:meth:`side_lock_for`)
    side_lock: bool = False

    def side_lock_for(self, dofs: Sequence[int]) -> bool:
        """Whether the allocation of a mission controlling ``dofs`` keeps sides: ``side_lock`` and all six.

        Measured on the 6-DOF composites (sway-pitch's cycle gone); in the 4-DOF yaw step it made the
        MPC baseline cycle (seeds 0 and 2: 31-33 % of its allocations not delivered, settling 18.6 and
        28.9 s against 2.1 and 4.3 s), so the reduced tasks (the paper's) keep the allocation they had.
        """
        return self.side_lock and len(set(dofs)) == 6


@dataclass(frozen=True)
class AdaptiveConfig:
    """The adaptive law of eqs. 12-13 and the projection that keeps the model usable."""

    lam: float
    alpha: float
    gamma_min_ratio: float
    gamma_max_ratio: float
    phi_min: float
    dead_zone: float
    structure: str = "diagonal"
    min_excitation: float = 0.0  # no update while the normalised X'X is below this
    lag_compensation: bool = True  # regressor from the wrench the thrusters deliver through the ESC lag


@dataclass(frozen=True)
class SolverConfig:
    """OSQP 1.x settings."""

    eps_abs: float
    eps_rel: float
    max_iter: int
    polishing: bool
    warm_starting: bool
    check_termination: int = 10
    adaptive_rho_interval: int = 10
    model_update_tol: float = 0.0  # skip re-condensing/re-factorising for smaller relative model changes


@dataclass(frozen=True)
class PidConfig:
    """Where the tuned PID gains live and the integrator clamp."""

    gains_file: str
    integral_limit: float


@dataclass(frozen=True)
class PidTuningConfig:
    """The automatic PID tuning: search ranges, budget and the disturbance-free scenario."""

    seed: int
    samples: int
    rounds: int
    omega_rad_s: tuple[float, float]
    zeta: tuple[float, float]
    ti_s: tuple[float, float]
    duration_s: float
    substeps: int
    sine_amplitude_m: float
    sine_period_s: float
    step: tuple[float, ...]


@dataclass(frozen=True)
class ControllerConfig:
    """Everything the controllers are parametrised by."""

    control: ControlConfig
    outer: LoopConfig
    inner: LoopConfig
    adaptive: AdaptiveConfig
    solver: SolverConfig
    pid: PidConfig
    pid_tuning: PidTuningConfig
    allocation: AllocationConfig = AllocationConfig()
    source: str = "<memory>"
    #: the file's ``[estimated_state]`` overrides, validated: per table ("outer", "inner",
    #: "allocation") the keys it sets and their values (empty: the file has no such table)
    estimated_overrides: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()

    @property
    def has_estimated_state(self) -> bool:
        """Whether the file gives an ``[estimated_state]`` tuning (else it equals the plain one)."""
        return bool(self.estimated_overrides)

    def for_estimated_state(self) -> ControllerConfig:
        """The configuration for a cascade fed an estimated state (``oat-gcs`` over the wire).

        The file's ``[estimated_state.inner]`` / ``[estimated_state.outer]`` /
        ``[estimated_state.allocation]`` keys replace those of ``[inner]`` / ``[outer]`` /
        ``[allocation]`` (applied to this object's loops, so a ``dataclasses.replace`` of
        other keys carries over); without that table, this configuration itself. The offline runner
        feeds the true state and uses the plain one unless asked (``oat-hil run --tuning``).
        """
        if not self.estimated_overrides:
            return self
        loops = {
            loop: dataclasses.replace(getattr(self, loop), **dict(values))
            for loop, values in self.estimated_overrides
        }
        return dataclasses.replace(
            self, **loops, estimated_overrides=(), source=f"{self.source} [estimated_state]"
        )

    def for_tuning(self, tuning: str) -> ControllerConfig:
        """This configuration for ``tuning``, one of :data:`TUNINGS`."""
        if tuning not in TUNINGS:
            raise ControllerConfigError("tuning", f"must be one of {', '.join(TUNINGS)}, got {tuning!r}")
        return self.for_estimated_state() if tuning == "estimated-state" else self


#: the controller tunings a run can ask for: the file's ``[estimated_state]`` overrides (what a
#: cascade fed an estimated state runs: oat-gcs's default) or the plain file (the true state:
#: the offline runner's default); docs/controller.md, "Tuning for the estimated state"
TUNINGS = ("estimated-state", "true-state")


#: environment variable naming a controller file that replaces the shipped one (read at each
#: load, not at import): how an experiment gives every process of a split run (``oat-hil up``
#: passes its environment on) the same variant without editing the shared default
CONFIG_ENV = "OAT_CONTROLLER_CONFIG"


def default_config_path() -> Path:
    """Path of the controller configuration: ``$OAT_CONTROLLER_CONFIG`` if set, else the shipped one."""
    override = os.environ.get(CONFIG_ENV, "")
    if override:
        return Path(override)
    return Path(str(resources.files("groundstation") / "data" / "controller.toml"))


def _interval(r: TableReader, name: str) -> tuple[float, float]:
    lo, hi = _floats(r, name, 2)
    if lo >= hi:
        raise r.fail(name, f"expected [low, high] with low < high, got [{lo}, {hi}]")
    return lo, hi


def _floats(r: TableReader, name: str, length: int) -> tuple[float, ...]:
    """``length`` numbers > 0, as the tuple the frozen config classes hold."""
    return tuple(float(v) for v in r.vector(name, length, positive=True))


def _gains(r: TableReader, name: str) -> tuple[float, ...]:
    """Six observer gains in (0, 1] (one number means all six; default all 1: no observer)."""
    v = r.vector(name, 6, default=(1.0,) * 6, positive=True, scalar_ok=True)
    if any(float(x) > 1.0 for x in v):
        raise r.fail(name, f"gains must be in (0, 1], got {v.tolist()}")
    return tuple(float(x) for x in v)


#: the keys of each loop's table (``_loop`` reads these and refuses others; ``[estimated_state]`` may
#: override any of them)
_LOOP_KEYS: dict[str, tuple[str, ...]] = {
    "outer": ("np", "nc", "r1", "r2", "terminal", "error_scale", "velocity_fraction", "velocity_cap",
              "accel_fraction", "reference_feedforward", "position_gain", "free_response"),
    "inner": ("np", "nc", "r1", "r2", "terminal", "delta_tau_fraction", "tau_fraction", "thrust_lag",
              "increment_gain", "velocity_gain", "reference_feedforward"),
}  # fmt: skip
#: the tables ``[estimated_state]`` may override, and their keys
_OVERRIDABLE_KEYS: dict[str, tuple[str, ...]] = {**_LOOP_KEYS, "allocation": ("turn_weight", "side_lock")}


def _allocation(top: TableReader) -> AllocationConfig:
    """The optional ``[allocation]`` table (a file without it: plain minimum effort)."""
    if not top.has("allocation"):
        return AllocationConfig()
    r = top.table("allocation")
    r.check_keys(_OVERRIDABLE_KEYS["allocation"])
    weight = r.number("turn_weight", AllocationConfig.turn_weight, lo=0.0, hi=MAX_TURN_WEIGHT)
    return AllocationConfig(turn_weight=weight, side_lock=r.boolean("side_lock", AllocationConfig.side_lock))


def _loop(r: TableReader, outer: bool) -> LoopConfig:
    r.check_keys(_LOOP_KEYS["outer" if outer else "inner"])
    np_ = r.integer("np", lo=1, hi=200)
    nc = r.integer("nc", lo=1, hi=200)
    if nc > np_:
        raise r.fail("nc", f"must be <= np ({np_}), got {nc}")
    r1 = r.number("r1", lo=0.0, lo_open=True)
    r2 = r.number("r2", lo=0.0, lo_open=True)
    terminal = r.boolean("terminal")
    if outer:
        return LoopConfig(
            np=np_,
            nc=nc,
            r1=r1,
            r2=r2,
            terminal=terminal,
            error_scale=_floats(r, "error_scale", 6),
            velocity_fraction=r.number("velocity_fraction", lo=0.0, hi=1.0, lo_open=True),
            velocity_cap=_floats(r, "velocity_cap", 6),
            accel_fraction=r.number("accel_fraction", lo=0.0, hi=1.0, lo_open=True),
            reference_feedforward=r.boolean("reference_feedforward", default=False),
            position_gain=r.number("position_gain", default=1.0, lo=0.0, hi=1.0, lo_open=True),
            free_response=r.string(
                "free_response", ("velocity", "increment", "trapezoid"), default="velocity"
            ),
        )
    return LoopConfig(
        np=np_,
        nc=nc,
        r1=r1,
        r2=r2,
        terminal=terminal,
        delta_tau_fraction=r.number("delta_tau_fraction", lo=0.0, hi=2.0, lo_open=True),
        tau_fraction=r.number("tau_fraction", lo=0.0, hi=1.0, lo_open=True),
        thrust_lag=r.string("thrust_lag", ("off", "command", "delivered")),
        increment_gain=_gains(r, "increment_gain"),
        velocity_gain=r.number("velocity_gain", default=1.0, lo=0.0, hi=1.0, lo_open=True),
        reference_feedforward=r.boolean("reference_feedforward", default=False),
    )


#: the tables a controller file may hold (any other is refused: a misspelt table would be ignored)
_TABLES = ("control", "outer", "inner", "adaptive", "solver", "pid", "pid_tuning", "allocation",
           "estimated_state")  # fmt: skip


def _estimated_overrides(
    top: TableReader, data: Mapping[str, Any], source: str
) -> tuple[tuple[str, tuple[tuple[str, Any], ...]], ...]:
    """The ``[estimated_state]`` loop overrides, validated as part of the whole merged file.

    An error in the merged file that comes from an override is named by its key in the override
    (``estimated_state.inner.r2``), one that a merge made (``nc`` above an overridden ``np``) says so.
    """
    if not top.has("estimated_state"):
        return ()
    est = top.table("estimated_state")
    est.check_keys(tuple(_OVERRIDABLE_KEYS))
    merged = {k: v for k, v in data.items() if k != "estimated_state"}
    overridden: dict[str, tuple[str, ...]] = {}
    for loop, keys in _OVERRIDABLE_KEYS.items():
        if est.has(loop):
            table = est.table(loop)
            table.check_keys(keys)
            base = top.table(loop).data if top.has(loop) else {}
            merged[loop] = {**base, **table.data}
            overridden[loop] = tuple(table.data)
    try:
        parsed = parse_controller_config(merged, source)
    except ControllerConfigError as err:
        loop, _, key = err.key.partition(".")
        if key in overridden.get(loop, ()):
            raise ControllerConfigError(f"estimated_state.{err.key}", err.reason, source) from err
        if loop in overridden:
            raise ControllerConfigError(
                err.key, f"{err.reason} (with the [estimated_state.{loop}] overrides)", source
            ) from err
        raise
    return tuple(
        (loop, tuple((k, getattr(getattr(parsed, loop), k)) for k in keys))
        for loop, keys in overridden.items()
    )


def parse_controller_config(data: Mapping[str, Any], source: str = "<memory>") -> ControllerConfig:
    """Validate a parsed TOML mapping into a :class:`ControllerConfig`."""
    top = TableReader(data, "", source, ControllerConfigError)
    top.check_keys(_TABLES)
    c = top.table("control")
    a = top.table("adaptive")
    s = top.table("solver")
    p = top.table("pid")
    t = top.table("pid_tuning")
    g_min = a.number("gamma_min_ratio", lo=0.0, hi=1.0, lo_open=True)
    g_max = a.number("gamma_max_ratio", lo=1.0)
    adaptive = AdaptiveConfig(
        lam=a.number("lambda", lo=0.0, lo_open=True),
        alpha=a.number("alpha", lo=0.0, hi=2.0),
        gamma_min_ratio=g_min,
        gamma_max_ratio=g_max,
        phi_min=a.number("phi_min", lo=0.0, hi=1.0),
        dead_zone=a.number("dead_zone", lo=0.0),
        structure=a.string("structure", ("diagonal", "full")),
        min_excitation=a.number("min_excitation", lo=0.0),
        lag_compensation=a.boolean("lag_compensation"),
    )
    step = _floats(t, "step", 6)
    outer, inner = _loop(top.table("outer"), outer=True), _loop(top.table("inner"), outer=False)
    if inner.reference_feedforward and not outer.reference_feedforward:
        # the inner feedforward follows the reference velocity the outer one hands down: alone it does nothing
        raise ControllerConfigError(
            "inner.reference_feedforward", "needs [outer] reference_feedforward = true (it acts on what that "
            "hands down; alone it would do nothing)", source,
        )  # fmt: skip
    return ControllerConfig(
        control=ControlConfig(
            rate_hz=c.number("rate_hz", lo=0.0, hi=1000.0, lo_open=True),
            model_error_pct=c.number("model_error_pct", lo=-90.0, hi=500.0),
        ),
        outer=outer,
        inner=inner,
        adaptive=adaptive,
        solver=SolverConfig(
            eps_abs=s.number("eps_abs", lo=0.0, hi=1e-2, lo_open=True),
            eps_rel=s.number("eps_rel", lo=0.0, hi=1e-2),
            max_iter=s.integer("max_iter", lo=10, hi=1_000_000),
            polishing=s.boolean("polishing"),
            warm_starting=s.boolean("warm_starting"),
            check_termination=s.integer("check_termination", lo=1, hi=10_000),
            adaptive_rho_interval=s.integer("adaptive_rho_interval", lo=0, hi=10_000),
            model_update_tol=s.number("model_update_tol", lo=0.0, hi=0.1),
        ),
        pid=PidConfig(
            gains_file=p.string("gains_file"),
            integral_limit=p.number("integral_limit", lo=0.0),
        ),
        pid_tuning=PidTuningConfig(
            seed=t.integer("seed", lo=0, hi=2**63 - 1),
            samples=t.integer("samples", lo=2, hi=100_000),
            rounds=t.integer("rounds", lo=1, hi=1000),
            omega_rad_s=_interval(t, "omega_rad_s"),
            zeta=_interval(t, "zeta"),
            ti_s=_interval(t, "ti_s"),
            duration_s=t.number("duration_s", lo=0.0, lo_open=True),
            substeps=t.integer("substeps", lo=1, hi=1000),
            sine_amplitude_m=t.number("sine_amplitude_m", lo=0.0, lo_open=True),
            sine_period_s=t.number("sine_period_s", lo=0.0, lo_open=True),
            step=step,
        ),
        allocation=_allocation(top),
        source=source,
        estimated_overrides=_estimated_overrides(top, data, source),
    )


def load_controller_config(path: str | Path | None = None) -> ControllerConfig:
    """Load and validate a controller configuration (the shipped defaults when ``path`` is None)."""
    p = Path(path) if path is not None else default_config_path()
    data = read_table_file(p, ControllerConfigError)
    return parse_controller_config(data, str(p))
