"""Controller configuration: Np, Nc, weights, adaptation, solver, PID tuning.

Loaded from ``groundstation/data/controller.toml`` (or a file of the same shape) into
frozen dataclasses, validated once; a bad value is refused with its dotted key and
the reason (:class:`ControllerConfigError`).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from groundstation.errors import ControllerConfigError

__all__ = [
    "AdaptiveConfig",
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
    source: str = "<memory>"


def default_config_path() -> Path:
    """Path of the shipped controller configuration."""
    return Path(str(resources.files("groundstation") / "data" / "controller.toml"))


class _Reader:
    """Typed access to a TOML table reporting the dotted key on every failure."""

    def __init__(self, data: Mapping[str, Any], prefix: str, path: str | None) -> None:
        self._data = data
        self._prefix = prefix
        self._path = path

    def fail(self, name: str, reason: str) -> ControllerConfigError:
        return ControllerConfigError(f"{self._prefix}{name}", reason, self._path)

    def raw(self, name: str) -> Any:
        if name not in self._data:
            raise self.fail(name, "missing")
        return self._data[name]

    def table(self, name: str) -> _Reader:
        value = self.raw(name)
        if not isinstance(value, Mapping):
            raise self.fail(name, f"expected a table, got {type(value).__name__}")
        return _Reader(value, f"{self._prefix}{name}.", self._path)

    def number(
        self,
        name: str,
        *,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
    ) -> float:
        value = self.raw(name)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(name, f"expected a number, got {value!r}")
        x = float(value)
        if not math.isfinite(x):
            raise self.fail(name, f"must be finite, got {x}")
        if lo is not None and (x < lo or (lo_open and x == lo)):
            raise self.fail(name, f"must be {'>' if lo_open else '>='} {lo}, got {x}")
        if hi is not None and x > hi:
            raise self.fail(name, f"must be <= {hi}, got {x}")
        return x

    def integer(self, name: str, *, lo: int, hi: int) -> int:
        value = self.raw(name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(name, f"expected an integer, got {value!r}")
        if not lo <= value <= hi:
            raise self.fail(name, f"must be in [{lo}, {hi}], got {value}")
        return int(value)

    def boolean(self, name: str) -> bool:
        value = self.raw(name)
        if not isinstance(value, bool):
            raise self.fail(name, f"expected true or false, got {value!r}")
        return value

    def string(self, name: str) -> str:
        value = self.raw(name)
        if not isinstance(value, str):
            raise self.fail(name, f"expected a string, got {value!r}")
        return value

    def choice(self, name: str, options: tuple[str, ...]) -> str:
        value = self.string(name)
        if value not in options:
            raise self.fail(name, f"must be one of {', '.join(options)}, got {value!r}")
        return value

    def vector(self, name: str, length: int, *, positive: bool = False) -> tuple[float, ...]:
        value = self.raw(name)
        if not isinstance(value, list) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value
        ):
            raise self.fail(name, f"expected a list of numbers, got {value!r}")
        if len(value) != length:
            raise self.fail(name, f"expected {length} values, got {len(value)}")
        out = tuple(float(v) for v in value)
        if not all(math.isfinite(v) for v in out):
            raise self.fail(name, "values must be finite")
        if positive and any(v <= 0.0 for v in out):
            raise self.fail(name, "values must be > 0")
        return out

    def interval(self, name: str) -> tuple[float, float]:
        lo, hi = self.vector(name, 2, positive=True)
        if lo >= hi:
            raise self.fail(name, f"expected [low, high] with low < high, got [{lo}, {hi}]")
        return lo, hi


def _loop(r: _Reader, outer: bool) -> LoopConfig:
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
            error_scale=r.vector("error_scale", 6, positive=True),
            velocity_fraction=r.number("velocity_fraction", lo=0.0, hi=1.0, lo_open=True),
            velocity_cap=r.vector("velocity_cap", 6, positive=True),
            accel_fraction=r.number("accel_fraction", lo=0.0, hi=1.0, lo_open=True),
        )
    return LoopConfig(
        np=np_,
        nc=nc,
        r1=r1,
        r2=r2,
        terminal=terminal,
        delta_tau_fraction=r.number("delta_tau_fraction", lo=0.0, hi=2.0, lo_open=True),
        tau_fraction=r.number("tau_fraction", lo=0.0, hi=1.0, lo_open=True),
    )


def parse_controller_config(data: Mapping[str, Any], source: str = "<memory>") -> ControllerConfig:
    """Validate a parsed TOML mapping into a :class:`ControllerConfig`."""
    top = _Reader(data, "", source)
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
        structure=a.choice("structure", ("diagonal", "full")),
        min_excitation=a.number("min_excitation", lo=0.0),
        lag_compensation=a.boolean("lag_compensation"),
    )
    step = t.vector("step", 6, positive=True)
    return ControllerConfig(
        control=ControlConfig(
            rate_hz=c.number("rate_hz", lo=0.0, hi=1000.0, lo_open=True),
            model_error_pct=c.number("model_error_pct", lo=-90.0, hi=500.0),
        ),
        outer=_loop(top.table("outer"), outer=True),
        inner=_loop(top.table("inner"), outer=False),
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
            omega_rad_s=t.interval("omega_rad_s"),
            zeta=t.interval("zeta"),
            ti_s=t.interval("ti_s"),
            duration_s=t.number("duration_s", lo=0.0, lo_open=True),
            substeps=t.integer("substeps", lo=1, hi=1000),
            sine_amplitude_m=t.number("sine_amplitude_m", lo=0.0, lo_open=True),
            sine_period_s=t.number("sine_period_s", lo=0.0, lo_open=True),
            step=step,
        ),
        source=source,
    )


def load_controller_config(path: str | Path | None = None) -> ControllerConfig:
    """Load and validate a controller configuration (the shipped defaults when ``path`` is None)."""
    p = Path(path) if path is not None else default_config_path()
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise ControllerConfigError("<file>", f"cannot read: {err.strerror}", str(p)) from err
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ControllerConfigError("<toml>", str(err), str(p)) from err
    return parse_controller_config(data, str(p))
