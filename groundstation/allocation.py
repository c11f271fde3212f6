"""Thrust allocation: a body wrench in, per-thruster (force N, tilt rad) out.

Each OAT-AUV thruster reaches, with a signed force ``|f| <= f_max`` and a tilt
``|th| <= 90 deg``, exactly the disc of radius ``f_max`` of in-plane force vectors
``c_i = (a_i, b_i) = (f_i sin th_i, f_i cos th_i)``; the wrench is linear in them,
``tau = W c`` (``protocol.vehicle.wrench_matrix``). The allocation is therefore

    min ||c||^2  s.t.  W c = tau,  ||c_i|| <= f_max            (minimum effort)

and, when ``tau`` is not attainable, the ``c`` in the discs minimising the weighted
residual ``||Q (W c - tau)||`` (then the smallest effort among those), flagged
``saturated``.

Solver: the discs make it a second-order cone program, solved by Clarabel (an
interior-point SOCP solver, exact on the discs) as up to three small programs
built once and updated in place: minimum effort with ``B y = t``; if that is
infeasible, the least residual; then the least effort at that residual. Measured
against the alternatives (``docs/attainable-regions.md``): a hand-written
semismooth Newton on the dual was 3-9x slower from Python and needed this
fallback anyway for requests on the boundary of the attainable set; a polygon
for OSQP misreports requests near the rim. ``tests/test_allocation.py`` checks the
results against scipy SLSQP, cvxpy and random feasible candidates.

Fast path (exact, no solver): when ``pinv(B) t`` lies inside every disc it is the optimum of
program 1 (``t`` in B's range) or of programs 2 and 3 (out of it: a servo held by its slew
limit), so the cone programs are skipped (``_fast_path``).

Force/angle back: ``c_i`` has one representation with ``|th| < 90 deg`` unless it is
horizontal (then ``+-90 deg``): the one nearest the previous angle is taken, and a
direction just beyond the +-90 deg limit on the side the servo already is (within
``flip_margin_rad``, 2 deg) is held at the limit rather than flipped through 180 deg; with
the slew limit on, so is one up to ``slew_hold_rad`` (60 deg, see ``SLEW_HOLD_RAD``)
beyond it whose flip the servo could not finish this step. With
``dt_s`` the servo slew ``vehicle.servo.slew_rate_rad_s`` is respected: a thruster
that cannot reach its angle this step is held at the reachable angle (its force
free along that direction) and the allocation is solved again so the other
thrusters make up what they can; the rest is reported as the residual, and a
weighted residual above ``saturation_tol_n`` (default 1e-3 N) sets ``saturated``. The same
mechanism keeps a vehicle description with ``angle_max_rad < 90 deg`` (where a
thruster no longer reaches its whole disc) within its limits: directions beyond the
limit are held at it and solved again (feasible, not necessarily optimal).

Turn weight (``turn_weight`` w, default 0): the effort becomes ``|c|^2 + w |c_across|^2``, where
``c_across`` is each free thruster's vector across the line its servo is at now, so a push the
servo can give where it points costs less than one it must turn for. Away from the tilt limits its
only fixed point is the plain minimum effort (a vector with nothing across its line), so a constant
request settles there; a servo that reaches +-90 deg may stay there, held, the others making up
(within 0.6 % of the least effort at w = 1, tests). What it changes is how a changing request is
followed: over the wire the estimated state's noise swings the direction of small forces, and the
servos, slewing after it, spend most steps pointing wrong (docs/groundstation.md, "Turning the
servos less"); offline it ends the spiral's limit cycle (docs/controller.md, "Turn weight"). It is
the change of variables ``y = H^(-1/2) z`` (``_turn_map``), so the programs keep their form (the
discs' rows carry ``H^(-1/2)``). The idea is the angle-rate penalty of azimuth-thruster allocation
(Johansen, Fossen, Berge, "Constrained nonlinear control allocation with singularity avoidance
using sequential quadratic programming", IEEE TCST 12(1), 2004), in this allocation's linear form:
for a small turn ``|c_across| ~ |f| |d theta|``.

Sides (``side_lock``, default off; the shipped offline configuration turns it on with the turn
weight): for a tilt within +-90 deg ``cos th >= 0``, so the sign of a thruster's force is the sign
of its vector's vertical part ``b``, its side of the limit. A kept side ``s`` is the half-plane
``s b >= 0`` (``s f >= 0`` along a held tilt): one linear row per group in the programs (a second
cone solver with those rows; ``_side_fast_path`` first), and with it fixed the tilt
``atan2(s a, s b)`` is continuous, no flip across the limit. A group keeps its sign from
``SIDE_LOCK_RAD`` / ``SIDE_LOCK_N`` on and lets it go near vertical or near zero force; it changes
it where that is cheap (the wanted vector on the other side where the servo is, or its push
reversing along the limit: the hold at the limit) or when the kept sides cannot deliver what the
free allocation could (the one change with the least effort). A pair tilting in one plane that pushes
along it from opposite sides keeps both signs; when the two share one push (sway-pitch's thrusters 3,
4 at +90 / -90 deg: one sign of pitch moment without a 180 deg swing) the one with the smaller
vertical part goes over to its partner's side, so either sign of the moment is one servo tilting
inward (docs/controller.md, "Sides").

Reduced cases (paper eqs. 4, 5): ``dofs`` picks the requested wrench components;
the others are *held at zero* (a surge-only controller must not yaw the vehicle
as a side effect), or left free with ``hold_others=False``. ``groups`` ties
thrusters together (same in-plane vector up to a sign, optionally at a fixed
tilt): :func:`paper_four_dof_allocator` builds the paper's depth-orientation case
from it; the paper's 1-DOF case is the plain allocator with one DOF. See
``docs/attainable-regions.md`` for the consistent reading of the two equations.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from groundstation.errors import AllocationError
from protocol.vehicle import VehicleDescription, wrench_matrix

__all__ = [
    "Allocation",
    "ThrustAllocator",
    "ThrusterGroup",
    "allocate_once",
    "default_weights",
    "paper_four_dof_allocator",
    "paper_one_dof_allocator",
]

_log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Default tolerance (N of equivalent thruster force, weighted residual norm) above which a
#: request counts as not delivered (``saturated``): 0.02 % of one thruster's 5 N, far above
#: the cone solver's ~1e-9 accuracy and far below anything the plant would notice.
SATURATION_TOL_N = 1e-3
#: Default ``slew_hold_rad``. With a slew limit (``dt_s`` given), a direction up to this far
#: beyond the tilt limit, whose exact tilt the servo cannot reach this step, is held at the
#: limit (force along it, the other thrusters re-solved to make up the rest) instead of
#: swinging the servo through up to 180 deg: that swing takes up to 9 control periods at
#: 400 deg/s and 20 Hz, during which the thruster points wrong, and when the vertical
#: component keeps changing sign the servo never arrives (a limit cycle). Holding delivers
#: at least cos(60 deg) = 50 % along the wanted direction at once. Measured on the 6-DOF
#: helix (FF-AMPC, docs/attainable-regions.md): not delivered within 1e-3 N on 94 % of the
#: steps with 2 deg, 93-96 % with 10-30 deg, 48 % with 45 deg, 3 % with 60 deg and 90 deg.
SLEW_HOLD_RAD = math.radians(60.0)
#: Periods in a row a direction beyond the tilt limit is held there before the hold expires and
#: the servo goes round (20: 1 s at 20 Hz). A sign change passing the limit lasts a few periods; a
#: request that stays beyond it is a deadlock (servos parked at +-90 deg, not delivering). Measured
#: on ``oat-hil run sway-pitch --controller ffampc``: 5 or 10 periods release holds the oscillating
#: request would have ended by itself (late undelivered 24 % -> 53 % / 44 %); 20 leaves it as it was.
HOLD_PERIODS = 20
#: Sides (``side_lock``, see the module docstring): a group keeps its force's sign once its tilt is this
#: far from vertical with at least ``SIDE_LOCK_N``, and lets it go within ``SIDE_UNLOCK_RAD`` of vertical
#: or below ``SIDE_UNLOCK_N`` (where a force reversal costs little). Measured (docs/controller.md,
#: "Sides"): sway-pitch's cycle is gone for lock 40-50 deg, unlock 25-35 deg; but lock 50 deg costs the
#: spiral and the helix 0.4 N of ripple, unlock 35 deg the helix 0.27 N, unlock force 0.05 N the spiral
#: its cycle back (31 %): a working region, not a wide one.
SIDE_LOCK_RAD = math.radians(45.0)
SIDE_UNLOCK_RAD = math.radians(30.0)
SIDE_LOCK_N = 0.25
SIDE_UNLOCK_N = 0.1
#: a pair in one plane counts as sharing a push when both push along it by at least this (N) ...
SIDE_SHARE_N = 0.2
#: ... and one goes over to its partner's side only while their push is at most this (N) and the
#: period delivered (the partner carries it alone meanwhile); 2.0-2.5 measured alike, 3.0 brings
#: sway-pitch's cycle back (the swap then falls in the start-up transient)
SIDE_SWAP_MAX_N = 2.5
#: a group whose side a period changed (a force reversal) keeps the new one this many periods (without:
#: a force reversal and the hold at the limit alternated every period on random step requests; 5 brings
#: the spiral's cycle back, 2-3 not)
SIDE_COOLDOWN_PERIODS = 3
#: Largest ``turn_weight``: in the weighted variables a disc's vector may be sqrt(1 + w) times its
#: force, which scales the pseudo-inverse's rcond error (``_build_problem``) by as much; at 1e3 it
#: stays ~6e-8, near the fast path's 1e-8 attainability tolerance (the weights that help are 1-10).
MAX_TURN_WEIGHT = 1e3
_EYE2 = np.eye(2)
_EYE2.setflags(write=False)
#: In-plane vectors shorter than this (N) count as zero: the servo keeps its angle.
_ZERO_FORCE_N = 1e-9
#: Requests beyond this multiple of the attainable size are scaled down before solving.
_FAR = 1e3
#: a kept side's vertical part below this fraction of its vector counts as zero (the side row active)
_SIDE_ACTIVE_REL = 1e-9


@dataclass(frozen=True)
class Allocation:
    """One allocation: per-thruster forces and tilts, and what they achieve."""

    force_n: FloatArray
    angle_rad: FloatArray
    wrench: FloatArray
    residual: FloatArray
    saturated: bool  # the request was not delivered: weighted residual norm > the allocator's tolerance
    slew_limited: bool = False  # some servo could not reach its wanted tilt this step (slew rate)


@dataclass(frozen=True)
class ThrusterGroup:
    """Thrusters driven as one: ``c_i = sign_i * c_group``, optionally at a fixed tilt.

    ``members`` holds ``(thruster index, sign)`` pairs, the first being the leader;
    ``angle_rad`` (None = free) fixes the group's tilt, leaving only the signed force.
    """

    members: tuple[tuple[int, float], ...]
    angle_rad: float | None = None


def default_weights(vehicle: VehicleDescription) -> FloatArray:
    """Residual weights per DOF: 1 for forces, 1/arm for moments (the RMS thruster lever arm).

    A moment residual of ``arm`` N m then counts like a force residual of 1 N, so an
    unattainable request is approximated evenly in "equivalent thruster force".
    """
    arm_m = float(np.sqrt(np.mean(np.sum(vehicle.positions_m**2, axis=1))))
    arm_m = arm_m if arm_m > 0.0 else 1.0
    return np.array([1.0, 1.0, 1.0, 1.0 / arm_m, 1.0 / arm_m, 1.0 / arm_m])


# ------------------------------------------------------------------ solver


@dataclass(frozen=True)
class _Problem:
    """The scaled problem: ``min |y|^2`` s.t. ``B y = t``, ``|y_k| <= rho_k`` (else least squares).

    ``B = Q W[rows] S`` with ``S`` the group map scaled so that ``|y|^2`` is the effort.
    """

    b: FloatArray  # (m, 2 nb)
    rho: FloatArray  # (nb,)
    to_c: FloatArray  # (8, 2 nb): c = to_c @ y
    reach: float  # an upper bound on |B y| over the discs
    #: (2 nb, m): the Moore-Penrose pseudo-inverse of B (the exact fast path); None: built for the cone
    #: programs only (:func:`_turned`)
    pinv: FloatArray | None
    #: (nb, 2, 2): with a turn penalty the variable is z, y_k = disc[k] @ z_k the disc's vector
    #: (``_turn_map``); None: z = y
    disc: FloatArray | None = None
    disc_full: FloatArray | None = None  # (2 nb, 2 nb): the block-diagonal matrix of ``disc``


def _spectral_norm_2col(m: FloatArray) -> float:
    """The 2-norm of an (n, 2) matrix from its 2x2 Gram matrix in closed form.

    ``np.linalg.norm(m, 2)`` runs an SVD (~40 us from Python); this is rebuilt for every held tilt,
    four blocks each time, on the control loop's path.
    """
    a = float(m[:, 0] @ m[:, 0])
    d = float(m[:, 1] @ m[:, 1])
    b = float(m[:, 0] @ m[:, 1])
    return math.sqrt(max(0.5 * (a + d) + math.hypot(0.5 * (a - d), b), 0.0))


def _turn_map(
    groups: Sequence[ThrusterGroup], angles_rad: Sequence[float], turn_weight: float
) -> tuple[FloatArray, FloatArray]:
    """Per group, ``H^(-1/2)`` of the effort ``|c|^2 + w |c_perp|^2`` at the group's tilt: the blocks
    (nb, 2, 2) and the block-diagonal matrix they make, (2 nb, 2 nb).

    ``c_perp`` is the vector's part across the servo's line; a group with a fixed tilt has none
    (identity). With ``y = H^(-1/2) z`` the weighted effort is ``|z|^2``, so the three programs keep
    their form.

    Python floats, then two arrays: this runs every control step, and in the GCS a step runs after
    50 ms idle, when each numpy call costs 5-10x its time in a loop (measured: the numpy version of
    this, 95 us in oat-gcs against ~10 us replayed hot; docs/groundstation.md, "Cold steps").
    """
    blocks, full = _turn_blocks(groups, angles_rad, 1.0 / math.sqrt(1.0 + turn_weight) - 1.0)
    return np.array(blocks), np.array(full)


def _turn_blocks(
    groups: Sequence[ThrusterGroup], angles_rad: Sequence[float], k: float
) -> tuple[list[list[list[float]]], list[list[float]]]:
    """Per free group ``I + k n n^T`` (``n`` across the present line), identity for a fixed tilt: the
    blocks and the block-diagonal matrix, as Python lists (``k = 1/sqrt(1 + w) - 1``: ``H^(-1/2)``;
    ``k = 1/(1 + w) - 1``: ``H^-1``)."""
    nb = len(groups)
    blocks: list[list[list[float]]] = []
    full = [[0.0] * (2 * nb) for _ in range(2 * nb)]
    for j, (g, a) in enumerate(zip(groups, angles_rad, strict=True)):
        if g.angle_rad is not None:
            blk = [[1.0, 0.0], [0.0, 1.0]]
        else:
            n0, n1 = math.cos(a), -math.sin(a)  # across the line (sin th, cos th)
            blk = [[1.0 + k * n0 * n0, k * n0 * n1], [k * n1 * n0, 1.0 + k * n1 * n1]]
        blocks.append(blk)
        full[2 * j][2 * j : 2 * j + 2] = blk[0]
        full[2 * j + 1][2 * j : 2 * j + 2] = blk[1]
    return blocks, full


def _turned(base: _Problem, disc: FloatArray, disc_full: FloatArray, fast_path: bool) -> _Problem:
    """``base`` (no group held, no turn weight) in the turn-weighted variables of ``disc``.

    What :func:`_build_problem` gives for the same groups and tilts, without rebuilding the rest.
    The pseudo-inverse (an SVD: 255 us of a cold step in oat-gcs) only with ``fast_path``: where
    :func:`_turn_fast_path` has been tried the cone programs decide and it would go unused.
    """
    b = base.b @ disc_full
    pinv = np.asarray(np.linalg.pinv(b, rcond=1e-10), dtype=np.float64) if fast_path else None  # rcond: below
    return _Problem(b=b, rho=base.rho, to_c=base.to_c @ disc_full, reach=base.reach, pinv=pinv,
                    disc=disc, disc_full=disc_full)  # fmt: skip


def _build_problem(
    w: FloatArray,
    rows: Sequence[int],
    q: FloatArray,
    groups: Sequence[ThrusterGroup],
    force_max_n: float,
    turn_angles_rad: Sequence[float] | None = None,
    turn_weight: float = 0.0,
) -> _Problem:
    """The scaled problem; with ``turn_angles_rad`` (the groups' present tilts) and ``turn_weight`` > 0
    a force across a free group's present line costs ``1 + turn_weight`` times one along it."""
    n_thr = w.shape[1] // 2
    s = np.zeros((2 * n_thr, 2 * len(groups)))
    rho = np.empty(len(groups))
    for k, g in enumerate(groups):
        if g.angle_rad is None:
            e = _EYE2
        else:
            e = np.array([[math.sin(g.angle_rad), 0.0], [math.cos(g.angle_rad), 0.0]])
        n_k = len(g.members)
        for i, sign in g.members:
            s[2 * i : 2 * i + 2, 2 * k : 2 * k + 2] = sign * e / math.sqrt(n_k)
        # every member's vector has norm |z_k| = |y_k| / sqrt(n_k) <= f_max
        rho[k] = force_max_n * math.sqrt(n_k)
    b = (q[:, None] * w[list(rows)]) @ s
    reach = sum(_spectral_norm_2col(b[:, 2 * k : 2 * k + 2]) * rho[k] for k in range(len(groups)))
    disc = disc_full = None
    if turn_angles_rad is not None and turn_weight > 0.0:
        disc, disc_full = _turn_map(groups, turn_angles_rad, turn_weight)
        s, b = s @ disc_full, b @ disc_full
    # rcond 1e-10, not numpy's 1e-15: two held tilts 1e-12 rad apart leave a singular value ~1e-12 of
    # B's largest, which numpy's default inverts (0.13 N of opposing forces for a 1e-12 N request,
    # where the cone solver, at its 1e-10 tolerances, gives none). Cut, the point is the least-squares
    # optimum without those directions; within the discs its residual exceeds the true optimum's by at
    # most rcond sigma_max |rho| (~2e-9 for this vehicle: sigma_max ~2, |rho| 10 N), under the 1e-8
    # attainability tolerance of _fast_path (a vehicle with far larger thrusters would need a smaller rcond)
    pinv = np.asarray(np.linalg.pinv(b, rcond=1e-10), dtype=np.float64)
    return _Problem(b=b, rho=rho, to_c=s, reach=max(reach, 1e-12), pinv=pinv, disc=disc, disc_full=disc_full)


class _ConeSolver:
    """The allocation as three small second-order cone programs for Clarabel (interior point).

    1. ``min |y|^2/2`` s.t. ``B y = t``, ``(rho_k, y_k)`` in the Lorentz cone: the
       minimum-effort allocation; Clarabel reports ``PrimalInfeasible`` when ``t`` is
       out of reach.
    2. ``min s`` s.t. ``|B y - t| <= s`` and the discs: the least residual (a linear
       objective, so ``s`` is exact to the solver's tolerance, not its square root).
    3. ``min |y|^2/2`` s.t. ``|B y - t| <= bound`` and the discs: minimum effort among
       the least-squares solutions.

    The three are built once; their data are updated in place (the B block is kept
    dense in the sparsity pattern so held-angle re-solves can change it).
    """

    def __init__(self, p: _Problem, *, turn: bool = False, sides: bool = False) -> None:
        import clarabel  # imported here: importing the module stays light
        from scipy import sparse

        m, n = p.b.shape
        nb = p.rho.size
        self._n, self._m = n, m
        n_side = nb if sides else 0
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.tol_gap_abs = 1e-10
        settings.tol_gap_rel = 1e-10
        settings.tol_feas = 1e-10
        settings.presolve_enable = False
        discs: list[Any] = [clarabel.SecondOrderConeT(3) for _ in range(nb)]
        if n_side:
            # the side rows: slack = -(-G y) = G y >= 0 (``_side_rows``), zero rows for groups without a side
            discs.append(clarabel.NonnegativeConeT(n_side))
        self._side_row0 = m + 1 + 3 * nb
        self._n_side = n_side
        self._current_side: FloatArray | None = np.zeros((n_side, n)) if n_side else None
        # x = [y, s]; slack = b - A x: rows (s, t - B y), then (rho_k, y_k) per disc
        a = np.zeros((m + 1 + 3 * nb + n_side, n + 1))
        a[0, n] = -1.0
        a[1 : m + 1, :n] = p.b
        b = np.zeros(m + 1 + 3 * nb + n_side)
        for k in range(nb):
            self._set_disc(a, m, k, p)
            b[m + 1 + 3 * k] = p.rho[k]
        self._a, self._b = a, b
        pattern = a.copy()
        pattern[1 : m + 1, :n] = 1.0
        for k in range(nb if turn else 0):  # dense 2x2 blocks: a turn weight changes them (_turn_map)
            # (only then: explicit zeros change Clarabel's factorisation in the last digits, and with
            # them every lockstep figure measured before)
            pattern[m + 1 + 3 * k + 1 : m + 1 + 3 * k + 3, 2 * k : 2 * k + 2] = 1.0
        if n_side:
            pattern[self._side_row0 :, :n] = 1.0

        def matrix(rows: slice, cols: slice) -> tuple[Any, tuple[NDArray[np.intp], NDArray[np.intp]]]:
            csc = sparse.csc_matrix(pattern[rows, cols])
            r0 = rows.start or 0
            idx = (csc.indices + r0, np.repeat(np.arange(csc.shape[1]), np.diff(csc.indptr)))
            csc.data = a[idx]
            return csc, idx

        eq_a, self._eq_idx = matrix(slice(1, None), slice(0, n))
        self._eq = clarabel.DefaultSolver(
            sparse.identity(n, format="csc"), np.zeros(n), eq_a, b[1:].copy(),
            [clarabel.ZeroConeT(m), *discs], settings,
        )  # fmt: skip
        cones = [clarabel.SecondOrderConeT(m + 1), *discs]
        ls_a, self._ls_idx = matrix(slice(0, None), slice(0, n + 1))
        self._ls = clarabel.DefaultSolver(
            sparse.csc_matrix((n + 1, n + 1)), np.r_[np.zeros(n), 1.0], ls_a, b.copy(), cones, settings
        )
        eff_a, self._eff_idx = matrix(slice(0, None), slice(0, n))
        self._eff = clarabel.DefaultSolver(
            sparse.identity(n, format="csc"), np.zeros(n), eff_a, b.copy(), cones, settings
        )
        self._current = p.b.copy()
        self._current_disc = None if p.disc is None else p.disc.copy()
        self._stale: set[str] = set()  # programs whose matrix lags self._a (see use)
        self._programs = {"eq": (self._eq, self._eq_idx), "ls": (self._ls, self._ls_idx),
                          "eff": (self._eff, self._eff_idx)}  # fmt: skip
        self._solved = clarabel.SolverStatus.Solved
        self._almost = clarabel.SolverStatus.AlmostSolved

    @staticmethod
    def _set_disc(a: FloatArray, m: int, k: int, p: _Problem) -> None:
        """Disc k's rows of ``a``: the slack (rho_k, y_k) with y_k = disc_k z_k (identity without one)."""
        r = m + 1 + 3 * k + 1
        a[r : r + 2, 2 * k : 2 * k + 2] = -(np.eye(2) if p.disc is None else p.disc[k])

    def use(self, p: _Problem, side: FloatArray | None = None) -> _ConeSolver:
        """Switch to the matrices of ``p`` (same shape as the one built for); returns self.

        ``side`` (nb, n), on a solver built with ``sides``: the rows ``G`` of ``G y >= 0``."""
        if self._n_side:
            g = np.zeros((self._n_side, self._n)) if side is None else side
            if self._current_side is None or not np.array_equal(g, self._current_side):
                self._a[self._side_row0 :, : self._n] = -g
                self._current_side = g.copy()
                self._stale = {"eq", "ls", "eff"}
        old = self._current_disc
        disc_changed = (p.disc is None) != (old is None) or (
            p.disc is not None and old is not None and not np.array_equal(p.disc, old)
        )
        if disc_changed or not np.array_equal(p.b, self._current):
            self._a[1 : self._m + 1, : self._n] = p.b
            for k in range(p.rho.size):
                self._set_disc(self._a, self._m, k, p)
            self._current_disc = None if p.disc is None else p.disc.copy()
            # each program takes the new matrix when it is next solved (most allocations need
            # program 1 only; with a turn weight the matrix changes every step, and each update is
            # a refactorisation: three of them were ~0.45 ms of the GCS's answer)
            self._stale = {"eq", "ls", "eff"}
            self._current = p.b.copy()
        return self

    def _fresh(self, name: str) -> None:
        """Hand program ``name`` the current matrix if it has not had it yet."""
        if name in self._stale:
            self._stale.discard(name)
            solver, idx = self._programs[name]
            solver.update(A=self._a[idx])

    def min_effort_exact(self, t: FloatArray) -> FloatArray | None:
        """Program 1: the minimum-effort ``y`` with ``B y = t``, or None if out of reach."""
        self._fresh("eq")
        b = self._b[1:].copy()
        b[: self._m] = t
        self._eq.update(b=b)
        sol = self._eq.solve()
        if sol.status not in (self._solved, self._almost):
            return None
        return np.asarray(sol.x, dtype=np.float64)

    def least_squares(self, t: FloatArray) -> FloatArray:
        """Program 2: a ``y`` in the discs minimising ``|B y - t|``."""
        self._fresh("ls")
        b = self._b.copy()
        b[1 : self._m + 1] = t
        self._ls.update(b=b)
        return np.asarray(self._ls.solve().x, dtype=np.float64)[: self._n]

    def min_effort(self, t: FloatArray, bound: float) -> FloatArray:
        """Program 3: the smallest ``y`` in the discs with ``|B y - t| <= bound``."""
        self._fresh("eff")
        b = self._b.copy()
        b[0] = bound
        b[1 : self._m + 1] = t
        self._eff.update(b=b)
        return np.asarray(self._eff.solve().x, dtype=np.float64)


def _disc_vectors(p: _Problem, y: FloatArray) -> FloatArray:
    """The (nb, 2) vectors the discs bound: the blocks of ``y``, mapped by ``p.disc`` when there is one."""
    return y.reshape(-1, 2) if p.disc_full is None else (p.disc_full @ y).reshape(-1, 2)


def _project_discs(p: _Problem, y: FloatArray) -> FloatArray:
    """Clip each block of ``y`` into its disc (removes an interior point's last 1e-10)."""
    yb = y.reshape(-1, 2).copy()
    v = _disc_vectors(p, y)
    n = np.sqrt((v * v).sum(axis=1))
    over = n > p.rho
    yb[over] *= (p.rho[over] / n[over])[:, None]
    return yb.ravel()


def _fast_path(p: _Problem, t: FloatArray, scale: float) -> tuple[FloatArray, bool] | None:
    """The exact fast path: ``(pinv(B) t, attainable)`` when that point lies inside every disc, else None.

    ``pinv(B) t`` is the minimum-norm point among the minimisers of ``|B y - t|``. When ``t`` is
    in B's range (residual within ``1e-9 scale``) that set is ``{y : B y = t}`` and the point, in
    every disc, is program 1's optimum (unique: the objective is strictly convex). When it is not
    (a servo held short of its tilt by the slew limit, a group's fixed tilt: a rank-deficient B),
    the point is program 2's optimum (the discs cannot do better than the unconstrained least
    squares) and program 3's (the smallest ``y`` at that residual); ``attainable`` is then judged
    as program 2 judges it (residual norm within ``1e-8 scale``). None: a disc is active, the
    cone solver decides. The GCS's own requests of a lockstep depth-orientation run, replayed
    (docs/hil.md, "Lockstep speed, third pass"): cone solves 190 -> 58 of 800 allocations, mean
    485 -> 272 us.
    """
    if p.pinv is None:
        raise AllocationError("internal: a fast path on a problem built without its pseudo-inverse")
    y: FloatArray = p.pinv @ t
    yl = y.tolist() if p.disc is None else _disc_vectors(p, y).ravel().tolist()
    for k, rho in enumerate(p.rho.tolist()):
        if yl[2 * k] ** 2 + yl[2 * k + 1] ** 2 > rho * rho:
            return None
    res = (p.b @ y - t).tolist()
    if max(map(abs, res)) <= 1e-9 * scale:
        return y, True
    return y, math.hypot(*res) <= 1e-8 * scale


def _turn_inverse(
    groups: Sequence[ThrusterGroup], angles_rad: Sequence[float], turn_weight: float
) -> FloatArray:
    """``H^-1`` of the turn-weighted effort (the square of :func:`_turn_map`'s block-diagonal matrix),
    (2 nb, 2 nb): per free group ``I + (1/(1 + w) - 1) n n^T``, ``n`` across the present line."""
    return np.array(_turn_blocks(groups, angles_rad, 1.0 / (1.0 + turn_weight) - 1.0)[1])


def _turn_fast_path(base: _Problem, h_inv: FloatArray, t: FloatArray) -> FloatArray | None:
    """The exact fast path with a turn weight, in the base problem's variables: the discs' vectors
    ``v`` minimising ``v^T H v`` with ``B v = t``, when they lie inside every disc; else None.

    ``v = H^-1 B^T (B H^-1 B^T)^-1 t``: what :func:`_fast_path` gives on :func:`_turned`'s problem
    (``v = D y``, ``y = pinv(B D) t``, ``D = H^(-1/2)``) without building it; for a base with full row
    rank (``ThrustAllocator._base_well_conditioned``; ``t`` is then always in range). Five numpy
    calls instead of ~twenty: the GCS's step runs cold (docs/groundstation.md, "Cold steps").
    """
    t_l = t.tolist()
    if math.hypot(*t_l) > _FAR * base.reach:
        return None  # (_solve scales it down, with its warning)
    g = base.b @ h_inv
    v: FloatArray = g.T @ np.linalg.solve(g @ base.b.T, t)  # (h_inv symmetric)
    vl = v.tolist()
    for k, rho in enumerate(base.rho.tolist()):
        if vl[2 * k] ** 2 + vl[2 * k + 1] ** 2 > rho * rho:
            return None
    scale = 1.0 + max(map(abs, t_l), default=0.0)
    if max(map(abs, (base.b @ v - t).tolist())) > 1e-9 * scale:
        return None  # (rounding on a badly scaled request: the cone solver decides)
    return v


def _sides_hold(side: FloatArray | None, y: FloatArray, scale: float) -> bool:
    """Whether ``y`` meets the side rows ``G y >= 0`` (to 1e-9 of the request's scale)."""
    return side is None or float((side @ y).min()) >= -1e-9 * scale


def _side_fast_path(
    p: _Problem, t: FloatArray, side: FloatArray, active: NDArray[np.bool_], scale: float
) -> FloatArray | None:
    """The exact fast path with kept sides: the least ``|y|`` with ``B y = t`` and the ``active`` side
    rows at equality, when it is the optimum of the sided program 1 (else None: the cone solver decides).

    It is when every disc and side row holds there and the active rows' multipliers are >= 0 (KKT of
    a convex program: ``y = B^T mu + G_A^T lam``, ``lam >= 0``). ``active`` is the set the unconstrained
    point violates: one small solve, where the cone program was ~0.2 ms a step.
    """
    m = np.vstack([p.b, side[active]])
    rhs = np.concatenate([t, np.zeros(int(active.sum()))])
    try:
        nu = np.linalg.solve(m @ m.T, rhs)
    except np.linalg.LinAlgError:
        return None
    y: FloatArray = m.T @ nu
    if not np.all(np.isfinite(y)):
        return None
    tol = 1e-9 * scale
    if float(np.abs(p.b @ y - t).max()) > tol or float(nu[t.size :].min()) < -tol:
        return None
    if not _sides_hold(side, y, scale):
        return None
    v = _disc_vectors(p, y)
    if np.any((v * v).sum(axis=1) > p.rho * p.rho):
        return None
    return y


def _solve(
    p: _Problem,
    t: FloatArray,
    solver: _ConeSolver,
    fast_path: bool = True,
    side: FloatArray | None = None,
) -> tuple[FloatArray, bool]:
    """Minimum-effort ``y`` with ``B y = t`` in the discs, else least squares; (y, attainable).

    ``side`` (nb, n): also ``side @ y >= 0`` (the groups' kept sides), ``solver`` then one built
    with ``sides``."""
    t_l = t.tolist()
    t_norm = math.hypot(*t_l)  # (hypot scales internally: no overflow on absurd requests)
    if t_norm > _FAR * p.reach:
        # the interior-point solver loses accuracy on absurd requests: aim at the same
        # direction from 1e3 x the attainable size instead
        _log.warning("allocation: request %.3g times the attainable size, scaled down", t_norm / p.reach)
        t = t * (_FAR * p.reach / t_norm)
        t_l = t.tolist()
    scale = 1.0 + max(map(abs, t_l), default=0.0)
    if fast_path:
        fast = _fast_path(p, t, scale)
        if fast is not None and _sides_hold(side, fast[0], scale):
            return fast
        if fast is not None and side is not None and fast[1]:
            y_side = _side_fast_path(p, t, side, side @ fast[0] < -1e-9 * scale, scale)
            if y_side is not None:
                return y_side, True
    cones = solver.use(p, side)
    y_exact = cones.min_effort_exact(t)
    if y_exact is not None:
        y = _project_discs(p, y_exact)
        if float(np.abs(p.b @ y - t).max()) <= 1e-9 * scale:
            return y, True
    y = _project_discs(p, cones.least_squares(t))
    res = float(np.linalg.norm(p.b @ y - t))
    if res <= 1e-8 * scale:
        return y, True  # attainable, on the boundary of the attainable set
    _log.debug("allocation: request out of reach by %.3g (weighted)", res)
    y_eff = _project_discs(p, cones.min_effort(t, res * (1.0 + 5e-10)))
    if float(np.linalg.norm(p.b @ y_eff - t)) <= res * (1.0 + 1e-9):
        return y_eff, False
    if not np.all(np.isfinite(y)):
        _log.warning("allocation: the cone solver returned no finite solution; zero thrust")
        return np.zeros_like(y), False
    return y, False


# ------------------------------------------------------------------ angles


def _fold(angle_rad: float) -> float:
    """The line direction of ``angle_rad`` folded into [-pi/2, pi/2]."""
    if angle_rad > math.pi / 2:
        return angle_rad - math.pi
    if angle_rad < -math.pi / 2:
        return angle_rad + math.pi
    return angle_rad


def _same_line(x_rad: float, y_rad: float, tol_rad: float = 1e-9) -> bool:
    """Whether two directions lie on one line through the origin (equal modulo pi)."""
    d = (x_rad - y_rad) % math.pi
    return min(d, math.pi - d) <= tol_rad


def _target_angle(
    a: float, b: float, prev: float, limit: float, margin: float, step: float = math.inf, hold: float = 0.0
) -> float:
    """The tilt for in-plane vector (a, b), continuous with ``prev`` (see module docstring).

    A direction beyond the limit on the servo's side is held at the limit when it is within
    ``margin`` of it, or within ``hold`` when the exact tilt on the other side is out of this
    step's slew ``step`` (a flip the servo cannot finish now).
    """
    return _target_angle_kind(a, b, prev, limit, margin, step, hold)[0]


#: what :func:`_target_angle_kind` chose: within the limit, held at it, the flip to the other side
_WITHIN, _HELD, _FLIP = 0, 1, 2


def _target_angle_kind(
    a: float, b: float, prev: float, limit: float, margin: float, step: float = math.inf, hold: float = 0.0
) -> tuple[float, int]:
    """:func:`_target_angle` and which of ``_WITHIN``, ``_HELD``, ``_FLIP`` it took."""
    norm = math.hypot(a, b)
    if norm < _ZERO_FORCE_N:
        return prev, _WITHIN
    if abs(b) <= 1e-12 * norm:
        # horizontal: +-90 deg are the same line, and the sign of b's rounding would pick one
        # (the fast path and the cone solver differ in the last digit); b = +0 picks it by a's sign
        b = 0.0
    phi = _fold(math.atan2(a, b))
    # the representation continuous with prev: phi or phi -+ pi, whichever is nearest
    cont = phi
    for alt in (phi - math.pi, phi + math.pi):
        if abs(alt - prev) < abs(cont - prev):
            cont = alt
    if abs(cont) <= limit + 1e-12:
        return max(-limit, min(limit, cont)), _WITHIN
    exact = max(-limit, min(limit, phi))
    over = abs(cont) - limit
    if over <= margin and abs(prev) >= limit - margin:
        return math.copysign(limit, cont), _HELD  # at the limit: no 180 deg flip for a small crossing
    if over <= hold and abs(prev) >= limit - hold and abs(exact - prev) > step + 1e-12:
        return math.copysign(limit, cont), _HELD  # the flip would not finish this step: hold instead
    return exact, _FLIP


def _reach(g: ThrusterGroup, lo: Sequence[float], hi: Sequence[float]) -> tuple[float, float]:
    """The tilt interval every member of ``g`` can reach this step (the leader's if they disagree)."""
    if len(g.members) == 1:
        i = g.members[0][0]
        return lo[i], hi[i]
    g_lo = max(lo[i] for i, _ in g.members)
    g_hi = min(hi[i] for i, _ in g.members)
    if g_lo > g_hi:
        lead = g.members[0][0]
        return lo[lead], hi[lead]
    return g_lo, g_hi


# ------------------------------------------------------------------ allocator


class ThrustAllocator:
    """Stateful allocator for the control loop: remembers the last angles (continuity, slew).

    ``dofs`` are the wrench components asked for (indices into [X, Y, Z, K, M, N]);
    the others are held at zero (``hold_others=True``) or left free. ``weights``
    (6,) weight the residual per DOF (default :func:`default_weights`).
    ``saturated`` of a result means the request was not delivered: the weighted residual
    norm (N of equivalent thruster force) exceeds ``saturation_tol_n``, whatever the cause
    (out of the attainable set, servo slew, tilt limit); ``slew_limited`` says whether the
    slew rate held a servo back.
    """

    def __init__(
        self,
        vehicle: VehicleDescription,
        dofs: Sequence[int] = range(6),
        weights: ArrayLike | None = None,
        *,
        hold_others: bool = True,
        groups: Sequence[ThrusterGroup] | None = None,
        flip_margin_rad: float = math.radians(2.0),
        slew_hold_rad: float = SLEW_HOLD_RAD,
        saturation_tol_n: float = SATURATION_TOL_N,
        fast_path: bool = True,
        hold_periods: int = HOLD_PERIODS,
        turn_weight: float = 0.0,
        side_lock: bool = False,
    ) -> None:
        self.vehicle = vehicle
        #: solve with the pseudo-inverse when no disc is active (exact; see _fast_path);
        #: False: always the cone solver (the reference the fast path is tested against)
        self.fast_path = fast_path
        self.dofs = tuple(int(d) for d in dofs)
        if not self.dofs or len(set(self.dofs)) != len(self.dofs) or not all(0 <= d < 6 for d in self.dofs):
            raise AllocationError(f"dofs must be distinct indices in 0..5, got {self.dofs}")
        self.hold_others = hold_others
        self.rows = tuple(range(6)) if hold_others else tuple(sorted(self.dofs))
        q = default_weights(vehicle) if weights is None else np.asarray(weights, dtype=np.float64)
        if q.shape != (6,) or not np.all(np.isfinite(q)) or np.any(q <= 0.0):
            raise AllocationError(f"weights must be 6 positive finite numbers, got {q!r}")
        self.weights = q
        n_thr = len(vehicle.thrusters)
        if groups is None:
            groups = [ThrusterGroup(((i, 1.0),)) for i in range(n_thr)]
        if any(abs(abs(sign) - 1.0) > 1e-12 for g in groups for _, sign in g.members):
            raise AllocationError("group signs must be +1 or -1")
        seen = [i for g in groups for i, _ in g.members]
        if (
            len(seen) != len(set(seen))
            or not all(0 <= i < n_thr for i in seen)
            or any(not g.members for g in groups)
        ):
            raise AllocationError("each thruster may belong to at most one non-empty group")
        self.groups = tuple(groups)
        self.flip_margin_rad = float(flip_margin_rad)
        self.slew_hold_rad = float(slew_hold_rad)
        if hold_periods < 1:
            raise AllocationError(f"hold_periods must be >= 1, got {hold_periods}")
        self.hold_periods = int(hold_periods)
        if not (math.isfinite(turn_weight) and 0.0 <= turn_weight <= MAX_TURN_WEIGHT):
            raise AllocationError(f"turn_weight must be in [0, {MAX_TURN_WEIGHT:g}], got {turn_weight}")
        self._turn_weight = float(turn_weight)
        # per group: periods in a row held at the tilt limit; whether the hold expired (flipping)
        self._held = [0] * len(self.groups)
        self._releasing = [False] * len(self.groups)
        if not (math.isfinite(saturation_tol_n) and saturation_tol_n > 0.0):
            raise AllocationError(f"saturation_tol_n must be > 0, got {saturation_tol_n}")
        self.saturation_tol_n = float(saturation_tol_n)
        self._w = wrench_matrix(vehicle.positions_m, vehicle.tilt_planes)
        self._row_idx = np.array(self.rows)
        self._free_idx = np.array([j for j in range(6) if j not in self.dofs], dtype=int)
        self._q_rows = q[self._row_idx]
        self._base = _build_problem(self._w, self.rows, self._q_rows, self.groups, vehicle.force_max_n)
        # a turn weight's H^(-1/2) has condition number sqrt(1 + w) <= ~32: a base of condition 1e3 or
        # less (this vehicle's: 1.5) keeps the weighted B's normal equations accurate (_turn_fast_path)
        sv = np.linalg.svd(self._base.b, compute_uv=False)
        m_rows, n_cols = self._base.b.shape
        self._base_well_conditioned = bool(m_rows <= n_cols and sv[-1] > 1e-3 * sv[0])
        self._angle = np.zeros(n_thr)
        # built now, not on the first call: the control loop should not see the setup
        self._cones = _ConeSolver(self._base, turn=self.turn_weight > 0.0)
        #: per group, the sign its force keeps (+1, -1; 0: none), when ``side_lock`` (see "Sides")
        self.side_lock = bool(side_lock)
        self._forget_sides()
        self._side_cones = (
            _ConeSolver(self._base, turn=self.turn_weight > 0.0, sides=True) if side_lock else None
        )
        # pairs of free single-thruster groups tilting in one plane (this vehicle: 1-2 in xz, 3-4 in yz)
        by_plane: dict[str, list[int]] = {}
        for k, g in enumerate(self.groups):
            if g.angle_rad is None and len(g.members) == 1:
                by_plane.setdefault(vehicle.tilt_planes[g.members[0][0]], []).append(k)
        self._pairs = [(ks[0], ks[1]) for ks in by_plane.values() if len(ks) == 2]

    @property
    def turn_weight(self) -> float:
        """Extra cost of a force across a servo's present line (0: plain minimum effort); fixed at
        construction (the cone programs' sparsity depends on it)."""
        return self._turn_weight

    @property
    def angle_rad(self) -> FloatArray:
        """The tilt angles the allocator believes the servos are at (its last output)."""
        return self._angle.copy()

    def reset(self, angle_rad: ArrayLike | None = None) -> None:
        """Forget the history; start from ``angle_rad`` (default all zero)."""
        n_thr = len(self.vehicle.thrusters)
        a = np.zeros(n_thr) if angle_rad is None else np.asarray(angle_rad, dtype=np.float64)
        if a.shape != (n_thr,) or not np.all(np.isfinite(a)):
            raise AllocationError(f"angle_rad must be {n_thr} finite numbers")
        lim = self.vehicle.angle_max_rad
        self._angle = np.clip(a, -lim, lim)
        self._held = [0] * len(self.groups)
        self._releasing = [False] * len(self.groups)
        self._forget_sides()

    def _forget_sides(self) -> None:
        """No group keeps a side, none is going over to its partner's, no cooldown runs."""
        self._side = [0] * len(self.groups)
        self._pinned: dict[int, int] = {}  # groups going over to their partner's side: periods so far
        # periods since _keep_sides last changed the group's side (none yet: no cooldown)
        self._flipped = [SIDE_COOLDOWN_PERIODS] * len(self.groups)
        self._last_saturated = False

    def _side_rows(
        self, problem: _Problem, groups: Sequence[ThrusterGroup], sides: Sequence[int]
    ) -> FloatArray | None:
        """The rows ``G`` of ``G y >= 0`` keeping each sided group's force sign, in ``problem``'s variables.

        A free group: ``s b >= 0`` (``b`` its vector's vertical part, whose sign is the force's for a
        tilt within +-90 deg); a group held at a tilt: ``s f >= 0`` (``f`` the force along it)."""
        if not any(sides):
            return None
        to_c = problem.to_c
        g = np.zeros((len(groups), to_c.shape[1]))
        for k, grp in enumerate(groups):
            sk = sides[k]
            if sk == 0:
                continue
            lead, lead_sign = grp.members[0]
            if grp.angle_rad is None:
                row = to_c[2 * lead + 1]
            else:
                row = math.sin(grp.angle_rad) * to_c[2 * lead] + math.cos(grp.angle_rad) * to_c[2 * lead + 1]
            g[k] = (sk * lead_sign) * row
        return g

    def _requested(self, tau: ArrayLike) -> FloatArray:
        # on Python floats: numpy's fancy indexing and isfinite cost ~30 us here, per call
        t = np.asarray(tau, dtype=np.float64).ravel().tolist()
        full_l = [0.0] * 6
        if len(t) == 6:
            for d in self.dofs:
                full_l[d] = t[d]
        elif len(t) == len(self.dofs):
            for d, v in zip(self.dofs, t, strict=True):
                full_l[d] = v
        else:
            raise AllocationError(f"tau must have 6 or {len(self.dofs)} components, got {len(t)}")
        full = np.array(full_l)
        if not all(map(math.isfinite, full_l)):
            raise AllocationError(f"tau must be finite, got {full}")
        return full

    def allocate(self, tau: ArrayLike, dt_s: float | None = None) -> Allocation:
        """Allocate ``tau`` ((6,) or one value per DOF in ``dofs``); ``dt_s`` enables the slew limit."""
        full = self._requested(tau)
        if dt_s is not None and not (math.isfinite(dt_s) and dt_s > 0.0):
            raise AllocationError(f"dt_s must be > 0, got {dt_s}")
        veh = self.vehicle
        lim = veh.angle_max_rad
        f_max = veh.force_max_n
        prev = self._angle.tolist()
        step = math.inf if dt_s is None else veh.servo.slew_rate_rad_s * dt_s
        lo = [max(p - step, -lim) for p in prev]
        hi = [min(p + step, lim) for p in prev]
        t = full[self._row_idx] * self._q_rows
        groups = list(self.groups)
        turn = [prev[g.members[0][0]] for g in groups] if self.turn_weight > 0.0 else None
        problem = self._base
        solver = self._cones
        y: FloatArray | None = None
        fast = self.fast_path
        if turn is not None:
            if fast and self._base_well_conditioned:
                # y in the base's variables (the discs' vectors), as the passes below read it
                y = _turn_fast_path(self._base, _turn_inverse(groups, turn, self.turn_weight), t)
                fast = False  # a disc is active when it returns None: the turned fast path would fail too
            if y is None:
                problem = _turned(self._base, *_turn_map(groups, turn, self.turn_weight), fast)
        free_ok = True
        if y is None:
            y, free_ok = _solve(problem, t, solver, fast)
        side_solver = self._side_cones
        sides = list(self._side)
        if side_solver is not None and any(sides):
            problem, y, sides = self._keep_sides(problem, y, free_ok, t, groups, turn, prev, step, sides)
        thetas: dict[int, float] = {}
        slew_limited = False
        kinds: dict[int, int] = {}
        arrived: dict[int, bool] = {}
        for _pass in range(len(groups) + 1):
            c = (problem.to_c @ y).reshape(-1, 2).tolist()
            changed = False
            for k, g in enumerate(groups):
                if g.angle_rad is not None:
                    continue
                lead, lead_sign = g.members[0]
                a, b = lead_sign * c[lead][0], lead_sign * c[lead][1]
                # a hold that expired (held too long in a row) lets the servo go round to the
                # other side, without being held back at the limit while it travels
                released = self._releasing[k]
                margin, hold = (0.0, 0.0) if released else (self.flip_margin_rad, self.slew_hold_rad)
                sk = sides[k]
                if sk != 0 and math.hypot(a, b) >= _ZERO_FORCE_N:
                    # a kept side: the one tilt within the limits with the force of that sign. On an
                    # active side row (b zero to the solvers' tolerance: exactly 0 from the fast path,
                    # ~1e-11 from the cone solver) the tilt is the limit itself, for both paths alike
                    sb = sk * b
                    if sb <= _SIDE_ACTIVE_REL * math.hypot(a, b):
                        sb = 0.0
                    want, kind = max(-lim, min(lim, math.atan2(sk * a, sb))), _WITHIN
                else:
                    want, kind = _target_angle_kind(a, b, prev[lead], lim, margin, step, hold)
                kinds[k] = kind
                g_lo, g_hi = _reach(g, lo, hi)
                reach = min(max(want, g_lo), g_hi)
                arrived[k] = reach == want
                thetas[k] = reach
                if reach != want and math.hypot(a, b) >= _ZERO_FORCE_N:
                    slew_limited = True
                if math.hypot(a, b) >= _ZERO_FORCE_N and not (
                    reach == want and _same_line(math.atan2(a, b), want)
                ):
                    # cannot point along the wanted vector this step: hold the reachable
                    # angle and solve again so the other thrusters make up what they can
                    groups[k] = ThrusterGroup(g.members, reach)
                    changed = True
            if not changed:
                break
            problem = _build_problem(self._w, self.rows, self._q_rows, groups, f_max, turn, self.turn_weight)
            g_rows = self._side_rows(problem, groups, sides) if side_solver is not None else None
            if g_rows is None:
                y, _ = _solve(problem, t, solver, self.fast_path)
            else:
                assert side_solver is not None
                y, _ = _solve(problem, t, side_solver, self.fast_path, g_rows)
        self._update_holds(kinds, arrived)
        c = (problem.to_c @ y).reshape(-1, 2).tolist()
        force = [0.0] * len(prev)
        angle = list(prev)
        for k, g in enumerate(groups):
            lead, lead_sign = g.members[0]
            theta = g.angle_rad if g.angle_rad is not None else thetas[k]
            # the signed force along the chosen tilt: the projection of the wanted vector
            f_lead = lead_sign * (c[lead][0] * math.sin(theta) + c[lead][1] * math.cos(theta))
            for i, sign in g.members:
                angle[i] = theta
                force[i] = min(max(sign * f_lead, -f_max), f_max)
        force_n = np.array(force)
        angle_rad = np.array(angle)
        # the description's wrench in its linear form, tau = W c with c_i = f_i (sin th_i, cos th_i)
        # (wrench_matrix; equal to veh.wrench to rounding, tested): one 6x8 product instead of
        # the batched cross products, which were 9 % of an offline run's loop
        c_flat = np.array(
            [v for f, th in zip(force, angle, strict=True) for v in (f * math.sin(th), f * math.cos(th))]
        )
        achieved = self._w @ c_flat
        residual = full - achieved
        if not self.hold_others:
            residual[self._free_idx] = 0.0
        saturated = math.hypot(*(residual * self.weights).tolist()) > self.saturation_tol_n
        if side_solver is not None:
            self._last_saturated = saturated
            self._update_sides(sides, force, angle, arrived)
        self._angle = angle_rad.copy()
        for arr in (force_n, angle_rad, achieved, residual):
            arr.setflags(write=False)
        return Allocation(
            force_n=force_n,
            angle_rad=angle_rad,
            wrench=achieved,
            residual=residual,
            saturated=saturated,
            slew_limited=slew_limited,
        )

    def _keep_sides(
        self,
        problem: _Problem,
        y: FloatArray,
        free_ok: bool,
        t: FloatArray,
        groups: Sequence[ThrusterGroup],
        turn: Sequence[float] | None,
        prev: Sequence[float],
        step: float,
        sides: list[int],
    ) -> tuple[_Problem, FloatArray, list[int]]:
        """The unconstrained ``y`` (attainable: ``free_ok``) made to keep the groups' sides: (problem,
        y, sides); see "Sides" in the module docstring."""
        side_solver = self._side_cones
        assert side_solver is not None
        lim = self.vehicle.angle_max_rad
        scale = 1.0 + float(np.abs(t).max(initial=0.0))
        c = (problem.to_c @ y).reshape(-1, 2).tolist()
        wrong: list[int] = []
        for k, g in enumerate(groups):
            sk = sides[k]
            if sk == 0:
                continue
            lead, lead_sign = g.members[0]
            a, b = lead_sign * c[lead][0], lead_sign * c[lead][1]
            pinned = k in self._pinned or self._flipped[k] < SIDE_COOLDOWN_PERIODS
            if sk * b >= -1e-9 * scale:  # on its side
                if pinned or math.hypot(a, b) < _ZERO_FORCE_N:
                    continue
                if abs(math.atan2(sk * a, max(sk * b, 0.0)) - prev[lead]) <= step + 1e-12:
                    continue
                # out of reach on its side (its push reverses): the other side's tilt, held at the
                # limit, is where the servo is (the hold at the limit of _target_angle_kind)
                phi = math.atan2(-sk * a, -sk * b)
                if (
                    abs(phi) - lim <= self.slew_hold_rad
                    and abs(math.copysign(lim, phi) - prev[lead]) <= step + 1e-12
                ):
                    sides[k] = -sk
                    self._flipped[k] = 0
                continue
            if not pinned and abs(math.atan2(-sk * a, -sk * b) - prev[lead]) <= step + 1e-12:
                sides[k] = -sk  # wanted on the other side where the servo is: a force reversal
                self._flipped[k] = 0
            else:
                wrong.append(k)
        if not wrong:
            return problem, y, sides
        if turn is not None and problem.disc is None:
            problem = _turned(self._base, *_turn_map(groups, turn, self.turn_weight), self.fast_path)
        # a turned problem without its pseudo-inverse is one whose free fast point left a disc: the
        # sided fast path starts from that point, so it would fail too (the cone programs decide)
        fast = self.fast_path and problem.pinv is not None
        y_s, ok = _solve(problem, t, side_solver, fast, self._side_rows(problem, groups, sides))
        if ok or not free_ok:
            return problem, y_s, sides
        # the kept sides cannot deliver what the free allocation does: the one change of side that
        # delivers with the least effort (that servo goes round)
        best: tuple[float, FloatArray, list[int]] | None = None
        for k in wrong:
            if k in self._pinned:
                continue
            trial = list(sides)
            trial[k] = -trial[k]
            y_k, ok_k = _solve(
                problem, t, side_solver, fast, self._side_rows(problem, groups, trial)
            )
            if ok_k and (best is None or float(y_k @ y_k) < best[0]):
                best = (float(y_k @ y_k), y_k, trial)
        if best is None:
            return problem, y_s, sides
        return problem, best[1], best[2]

    def _update_sides(
        self, sides: list[int], force: Sequence[float], angle: Sequence[float], arrived: dict[int, bool]
    ) -> None:
        """The sides for the next period, from this period's forces and tilts (see "Sides")."""
        self._flipped = [n + 1 for n in self._flipped]
        for k in list(self._pinned):
            self._pinned[k] += 1
            if arrived.get(k, False) or self._pinned[k] > self.hold_periods:
                del self._pinned[k]  # there, or (the request moved on) let go like an expired hold
        for k, g in enumerate(self.groups):
            if g.angle_rad is not None or k in self._pinned:
                continue
            lead, lead_sign = g.members[0]
            th = abs(angle[lead])
            f = lead_sign * force[lead]
            if th <= SIDE_UNLOCK_RAD or (abs(f) < SIDE_UNLOCK_N and arrived.get(k, True)):
                sides[k] = 0
            elif th >= SIDE_LOCK_RAD - 1e-12 and abs(f) >= SIDE_LOCK_N:
                sides[k] = 1 if f > 0.0 else -1
        for j, k in self._pairs:
            if j in self._pinned or k in self._pinned:
                continue
            lj, sj = self.groups[j].members[0]
            lk, sk = self.groups[k].members[0]
            fj, fk = sj * force[lj], sk * force[lk]
            if fj * fk >= 0.0 or min(abs(fj), abs(fk)) < SIDE_LOCK_N:
                continue  # one side already (or a force too small to matter)
            aj, ak = fj * math.sin(angle[lj]), fk * math.sin(angle[lk])
            if min(abs(aj), abs(ak)) < SIDE_SHARE_N:
                continue
            # both push along their plane from opposite sides: each keeps its side, whatever its tilt ...
            sides[j] = 1 if fj > 0.0 else -1
            sides[k] = 1 if fk > 0.0 else -1
            if aj * ak <= 0.0:
                continue  # (opposite pushes: a moment about the other axis)
            if abs(aj) + abs(ak) > SIDE_SWAP_MAX_N or self._last_saturated:
                continue  # not now (this period not delivered, or a push the partner could not carry alone)
            # ... and sharing one push, they have one sign of this plane's moment only: the one with the
            # smaller vertical part goes over to its partner's side (kept there until it arrives)
            bj, bk = abs(fj * math.cos(angle[lj])), abs(fk * math.cos(angle[lk]))
            if bj < bk or (bj == bk and abs(fj) <= abs(fk)):
                sides[j] = sides[k]
                self._pinned[j] = 0
            else:
                sides[k] = sides[j]
                self._pinned[k] = 0
        self._side = sides

    def _update_holds(self, kinds: dict[int, int], arrived: dict[int, bool]) -> None:
        """Count the periods each group was held at its tilt limit; expire a hold held too long.

        A held direction delivers only its projection on the limit (and nothing across it): if
        the request stays beyond the limit for ``hold_periods`` in a row it is no passing sign
        change but a deadlock (a servo parked at +-90 deg while the request needs the other
        side), so the servo is let go round; the release ends once it got there, or once the
        wanted direction is within the limit again.
        """
        for k, kind in kinds.items():
            if self._releasing[k]:
                if kind == _WITHIN or arrived.get(k, False):
                    self._releasing[k] = False
                continue
            self._held[k] = self._held[k] + 1 if kind == _HELD else 0
            if self._held[k] >= self.hold_periods:
                _log.debug("group %d held at its tilt limit %d periods in a row: released", k, self._held[k])
                self._held[k] = 0
                self._releasing[k] = True


# ------------------------------------------------------------------ helpers

_CACHE: dict[int, tuple[VehicleDescription, ThrustAllocator]] = {}


def allocate_once(
    vehicle: VehicleDescription,
    tau: ArrayLike,
    previous_angle_rad: ArrayLike | None = None,
    dt_s: float | None = None,
) -> Allocation:
    """Allocate one 6-DOF wrench without keeping state (continuity from ``previous_angle_rad``)."""
    hit = _CACHE.get(id(vehicle))
    if hit is None or hit[0] is not vehicle:
        hit = (vehicle, ThrustAllocator(vehicle))
        if len(_CACHE) > 8:
            _CACHE.clear()
        _CACHE[id(vehicle)] = hit
    alloc = hit[1]
    alloc.reset(previous_angle_rad)
    return alloc.allocate(tau, dt_s)


def paper_one_dof_allocator(vehicle: VehicleDescription, dof: int) -> ThrustAllocator:
    """The paper's 1-DOF case (eq. 4) for any single DOF: that component asked, the other five held at 0."""
    return ThrustAllocator(vehicle, dofs=(dof,))


def paper_four_dof_allocator(vehicle: VehicleDescription) -> ThrustAllocator:
    """The paper's depth-orientation case (eq. 5): Z, K, M, N with its thruster structure.

    Thrusters 1, 2 (left, right) vertical (``e = [0, 0, 1]``); thrusters 3, 4 (front,
    rear) at one common tilt with ``f3 = -f4``; X and Y are then zero by construction.
    """
    groups = [
        ThrusterGroup(((0, 1.0),), angle_rad=0.0),
        ThrusterGroup(((1, 1.0),), angle_rad=0.0),
        ThrusterGroup(((2, 1.0), (3, -1.0))),
    ]
    return ThrustAllocator(vehicle, dofs=(2, 3, 4, 5), groups=groups)
