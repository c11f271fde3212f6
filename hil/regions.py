"""Attainable force/moment regions of the paper's Fig. 5, computed exactly from the geometry.

The attainable wrench set of a thruster configuration is a Minkowski sum: each
OAT-AUV thruster adds the image of its force disc (radius ``f_max``) under its two
wrench columns, a fixed-direction thruster the image of the segment
``[-f_max, f_max]``. Projected on a plane (two wrench components) each term is an
ellipse, a segment or a point, and the sum is convex with support function

    h(phi) = sum_k |M_k' u(phi)|,   u = (cos phi, sin phi),

``M_k`` the 2x2 projected generator. From it, exactly (Cauchy and the mixed-area
formula): perimeter ``P = int h dphi``, area ``A = 1/2 int (h^2 - h'^2) dphi``.
``h`` is analytic except at the finitely many directions normal to a segment
generator, so composite Gauss-Legendre quadrature between those breakpoints
converges spectrally; the error is estimated by comparing two node counts and
reported (``Region.rel_error``, below 1e-12 for these configurations).
Circularity is Cox's ``4 pi A / P^2`` (1 for a disc, pi/4 for a square).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from protocol.vehicle import VehicleDescription, wrench_matrix

__all__ = [
    "PAPER_TABLE_II",
    "PLANES",
    "FixedThruster",
    "Region",
    "aurora_like_configuration",
    "disc_generators",
    "fixed_generators",
    "planar_region",
    "regions",
]

FloatArray = NDArray[np.float64]

#: The six projections of the paper's Fig. 5 (a)-(f): plane name -> wrench indices [X, Y, Z, K, M, N].
PLANES: Mapping[str, tuple[int, int]] = {
    "Fx-Fy": (0, 1),
    "Fy-Fz": (1, 2),
    "Fx-Fz": (0, 2),
    "Mx-My": (3, 4),
    "My-Mz": (4, 5),
    "Mx-Mz": (3, 5),
}

#: Circularity of the OAT-AUV's regions, paper Table II, figures (a)-(f).
PAPER_TABLE_II: Mapping[str, float] = {
    "Fx-Fy": 0.79,
    "Fy-Fz": 0.82,
    "Fx-Fz": 0.82,
    "Mx-My": 0.77,
    "My-Mz": 0.80,
    "Mx-Mz": 0.89,
}


@dataclass(frozen=True)
class FixedThruster:
    """A thruster with a fixed direction (the AURORA-like comparison): force along ``direction``."""

    position_m: FloatArray
    direction: FloatArray


@dataclass(frozen=True)
class Region:
    """One planar projection of an attainable wrench set."""

    plane: str
    area: float
    perimeter: float
    circularity: float
    rel_error: float
    boundary: FloatArray  # (K, 2) closed polygon through boundary points, for plotting


def disc_generators(vehicle: VehicleDescription) -> list[FloatArray]:
    """Each orientation-adjustable thruster's 6x2 generator: its wrench columns times ``f_max``."""
    w = wrench_matrix(vehicle.positions_m, vehicle.tilt_planes)
    return [w[:, 2 * i : 2 * i + 2] * vehicle.force_max_n for i in range(len(vehicle.thrusters))]


def fixed_generators(thrusters: Sequence[FixedThruster], force_max_n: float) -> list[FloatArray]:
    """Each fixed thruster's 6x2 generator (second column zero: a segment)."""
    out = []
    for t in thrusters:
        e = np.asarray(t.direction, dtype=np.float64)
        e = e / np.linalg.norm(e)
        col = np.concatenate([e, np.cross(np.asarray(t.position_m, dtype=np.float64), e)]) * force_max_n
        out.append(np.stack([col, np.zeros(6)], axis=1))
    return out


def aurora_like_configuration(
    vehicle: VehicleDescription, tilt_rad: float = math.radians(45.0)
) -> list[FixedThruster]:
    """A fixed-tilt ("tilted propulsion") comparison of the AURORA kind (paper ref. [bak2022ras]).

    Four fixed thrusters at the corners of the OAT-AUV's own thruster footprint
    (x = +-l/2, y = +-d/2), vectored at +-45 deg in the horizontal plane the way a
    BlueROV2's horizontal thrusters are (front-right points forward-left, and so
    on, which gives yaw authority) and inclined ``tilt_rad`` downwards, so that
    every thruster contributes to surge, sway, heave, roll, pitch and yaw at once
    (see docs/attainable-regions.md).
    """
    half_l = float(np.max(np.abs(vehicle.positions_m[:, 0])))
    half_d = float(np.max(np.abs(vehicle.positions_m[:, 1])))
    out = []
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        psi = math.atan2(-sy, sx)  # +-45, +-135 deg, across the corner's radius: the vectored layout
        e = np.array(
            [math.cos(tilt_rad) * math.cos(psi), math.cos(tilt_rad) * math.sin(psi), math.sin(tilt_rad)]
        )
        out.append(FixedThruster(position_m=np.array([sx * half_l, sy * half_d, 0.0]), direction=e))
    return out


def _planar(generators: Sequence[FloatArray], plane: tuple[int, int]) -> list[FloatArray]:
    """The 2x2 projected generators, points dropped."""
    out = []
    for g in generators:
        m = np.asarray(g, dtype=np.float64)[list(plane), :]
        if np.linalg.norm(m) > 1e-14:
            out.append(m)
    return out


def _breakpoints(mats: Sequence[FloatArray]) -> FloatArray:
    """Directions phi in [0, 2 pi) normal to a segment generator (kinks of h)."""
    pts = [0.0]
    for m in mats:
        uu, s, _ = np.linalg.svd(m)
        if s[1] <= 1e-12 * s[0]:
            axis = uu[:, 0]  # the segment's direction in the plane
            base = math.atan2(axis[1], axis[0]) + math.pi / 2
            pts += [base % (2 * math.pi), (base + math.pi) % (2 * math.pi)]
    b = np.unique(np.round(np.array(pts), 15))
    return b


def _h_and_dh(mats: Sequence[FloatArray], phi: FloatArray) -> tuple[FloatArray, FloatArray]:
    u = np.stack([np.cos(phi), np.sin(phi)])  # (2, n)
    up = np.stack([-np.sin(phi), np.cos(phi)])
    h = np.zeros(phi.shape)
    dh = np.zeros(phi.shape)
    for m in mats:
        a = m.T @ u  # (2, n)
        ap = m.T @ up
        n = np.sqrt((a * a).sum(axis=0))
        h += n
        dh += np.where(n > 0.0, (a * ap).sum(axis=0) / np.where(n > 0.0, n, 1.0), 0.0)
    return h, dh


def _integrals(mats: Sequence[FloatArray], edges: FloatArray, nodes: int, sub: int) -> tuple[float, float]:
    """(perimeter, area) by composite Gauss-Legendre between the breakpoints."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    cuts = np.concatenate([np.linspace(lo, hi, sub + 1)[:-1] for lo, hi in itertools.pairwise(edges)])
    cuts = np.append(cuts, edges[-1])
    half = 0.5 * np.diff(cuts)  # (n_int,)
    mid = 0.5 * (cuts[:-1] + cuts[1:])
    phi = (mid[:, None] + half[:, None] * x[None, :]).ravel()
    wts = (half[:, None] * w[None, :]).ravel()
    h, dh = _h_and_dh(mats, phi)
    return float(wts @ h), 0.5 * float(wts @ (h * h - dh * dh))


def _boundary(mats: Sequence[FloatArray], breaks: FloatArray, n: int = 720) -> FloatArray:
    """Boundary points x(phi) = grad h, both ends of every straight edge included."""
    phis = np.concatenate([np.linspace(0.0, 2 * math.pi, n, endpoint=False), breaks - 1e-9, breaks + 1e-9])
    phis = np.sort(phis % (2 * math.pi))
    u = np.stack([np.cos(phis), np.sin(phis)])
    pts = np.zeros((2, phis.size))
    for m in mats:
        a = m.T @ u
        nrm = np.sqrt((a * a).sum(axis=0))
        pts += m @ (a / np.where(nrm > 0.0, nrm, 1.0))
    pts = pts.T
    return np.vstack([pts, pts[:1]])


def planar_region(generators: Sequence[FloatArray], plane: str) -> Region:
    """The exact projection of the Minkowski sum of ``generators`` (6x2 each) on ``plane``."""
    mats = _planar(generators, PLANES[plane])
    if not mats:
        return Region(plane, 0.0, 0.0, 0.0, 0.0, np.zeros((1, 2)))
    breaks = _breakpoints(mats)
    edges = np.append(breaks, 2 * math.pi)
    per1, area1 = _integrals(mats, edges, 32, 4)
    per2, area2 = _integrals(mats, edges, 64, 8)
    scale_a = max(abs(area2), per2**2 * 1e-300, 1e-300)
    rel_err = max(abs(per2 - per1) / max(per2, 1e-300), abs(area2 - area1) / scale_a)
    area = max(area2, 0.0)
    circ = 4 * math.pi * area / per2**2 if per2 > 0.0 else 0.0
    return Region(plane, area, per2, circ, rel_err, _boundary(mats, breaks))


def regions(generators: Sequence[FloatArray]) -> dict[str, Region]:
    """All six planes of Fig. 5 for one configuration."""
    return {name: planar_region(generators, name) for name in PLANES}
