"""The step contract shared by every controller, offline and in the ground station.

``u = controller.step(state, window)``: a measured (or estimated) vehicle state and
the reference over the prediction horizon in, a body wrench and internals out.
The same objects run unchanged in ``oat-hil run`` (offline) and ``oat-gcs``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from protocol.scenario import DOF_NAMES

__all__ = [
    "DOF_NAMES",
    "ControlOutput",
    "Controller",
    "ReferenceWindow",
    "VehicleState",
]

FloatArray = NDArray[np.float64]

# DOF_NAMES (protocol.scenario, the mission files' contract): the order of the six degrees of
# freedom in eta = [x, y, z, roll, pitch, yaw] (NED, rad) and in the body velocity
# nu = [u, v, w, p, q, r] and wrench [X, Y, Z, K, M, N] (Fossen).


@dataclass(frozen=True)
class VehicleState:
    """What the controller is allowed to know: a measured or estimated state.

    ``eta`` is [x, y, z, roll, pitch, yaw] in the inertial NED frame (m, rad; z is
    depth), ``nu`` the body velocity [u, v, w, p, q, r] (m/s, rad/s).
    """

    t_s: float
    eta: FloatArray
    nu: FloatArray


@dataclass(frozen=True)
class ReferenceWindow:
    """The reference over the horizon, sampled at the control period.

    ``t_s[0]`` is the current control instant; ``eta[j]`` the desired pose at
    ``t_s[j]`` (shape (Np + 1, 6)). ``eta_dot`` (same shape) is the reference's
    time derivative where the mission knows it, else None.
    """

    t_s: FloatArray
    eta: FloatArray
    eta_dot: FloatArray | None = None


@dataclass(frozen=True)
class ControlOutput:
    """The controller's answer: the body wrench [X, Y, Z, K, M, N] (N, N m) and internals.

    ``internals`` holds what the run log records (solve times in us, the inner
    reference velocity, ``theta_hat`` for the adaptive controller, saturation flags).
    """

    wrench: FloatArray
    internals: Mapping[str, float | FloatArray] = field(default_factory=dict)


class Controller(Protocol):
    """A discrete-time controller at a fixed period ``dt_s`` on a subset of DOF."""

    dt_s: float
    dofs: Sequence[int]
    horizon: int

    def reset(self, state: VehicleState) -> None:
        """Forget history and start from ``state``."""
        ...

    def step(self, state: VehicleState, window: ReferenceWindow) -> ControlOutput:
        """One control period: the wrench to apply until the next call."""
        ...

    def observe_applied(self, wrench: FloatArray, slew_limited: bool = False) -> None:
        """After each step: the wrench the allocation actually delivered (``Allocation.wrench``).

        ``slew_limited`` is ``Allocation.slew_limited``. Adaptive controllers learn from the
        wrench (and skip slew-limited periods); others ignore both.
        """
        ...
