"""FF-AMPC step time, 4-DOF and 6-DOF, against the same controller as parametrised cvxpy problems.

Also reported, as a yardstick of the machine's load in the same run: one public
``update(q) + solve()`` of the step's own inner QP (DESIGN section 10 quotes ~35 us for
that on a quiet machine), and the step time as a multiple of it.

``python -m benchmarks.controller --json``. One step = both loops: the outer
re-condensing with ``Gamma1 = J(eta) dT``, the adaptation, the inner re-condensing and
both OSQP solves (warm-started, in-place matrix updates). The inputs are recorded from a
closed-loop run on the hil plant (``depth-orientation`` for 4-DOF, ``helix`` for 6-DOF,
through the real allocation and PWM maps), then replayed into a fresh controller, which
therefore takes exactly the same decisions; only ``step`` is timed.

Before/after, in the same run: the same controller with `solver.model_update_tol = 0` (re-condense
and re-factorise OSQP on every model change, as before the tolerance existed), interleaved; and
the same replay into the controller whose inner model carries the ESC thrust-lag state
(``[inner] thrust_lag``, docs/controller.md), interleaved as well.

Baseline, measured in the same run on the same replay: the identical cascade whose two
QPs are cvxpy problems with Parameters for everything that changes (prediction matrix,
free response, bounds), solved by OSQP through cvxpy with warm start and the same
tolerances (cvxpy is the ``bench`` extra). The machine is shared: expect noise.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from typing import Any

import numpy as np

from groundstation.allocation import ThrustAllocator
from groundstation.config import ControllerConfig, load_controller_config
from groundstation.control_types import ReferenceWindow, VehicleState
from groundstation.controllers import CascadeMPC, make_controller
from groundstation.missions import load_mission
from groundstation.mpc import _INF, IncrementalMPC
from hil.plant import Plant, PlantConfig, PlantState
from protocol.vehicle import VehicleDescription, load_vehicle


def record(
    vehicle: VehicleDescription, config: ControllerConfig, mission_name: str, steps: int
) -> list[tuple[VehicleState, ReferenceWindow]]:
    """Closed loop on the plant: the (state, window) pairs the controller saw."""
    mission = load_mission(mission_name)
    ctrl = make_controller("ffampc", vehicle, mission.dofs, config, model_error_pct=20.0)
    assert isinstance(ctrl, CascadeMPC)
    alloc = ThrustAllocator(vehicle, mission.dofs)
    plant = Plant(vehicle, PlantConfig(dt_s=0.001), initial=PlantState.from_eta(mission.initial.eta))
    dt = ctrl.dt_s
    ctrl.reset(VehicleState(0.0, mission.controller_initial_eta(), np.zeros(6)))
    out: list[tuple[VehicleState, ReferenceWindow]] = []
    st = plant.state
    for k in range(steps):
        state = VehicleState(k * dt, np.array(st.eta), np.array(st.nu))
        window = mission.window(k * dt, ctrl.horizon, dt)
        out.append((state, window))
        a = alloc.allocate(ctrl.step(state, window).wrench, dt)
        ctrl.observe_applied(a.wrench, a.slew_limited)  # as hil/runner.py does
        esc = [vehicle.esc.pwm_from_thrust(float(f)) for f in a.force_n]
        servo = [vehicle.servo.pwm_from_angle(i, float(x)) for i, x in enumerate(a.angle_rad)]
        st = plant.step(esc, servo, round(dt / 0.001))
    return out


class CvxpyMPC(IncrementalMPC):
    """The same condensed incremental MPC, its QP posed as a parametrised cvxpy problem."""

    def __init__(self, base: IncrementalMPC, eps: float) -> None:
        import cvxpy as cp

        self.__dict__.update(base.__dict__)  # same condensing, bounds and state as ``base``
        self._cp = cp
        self._eps = eps
        n, nz, nh = self.n, self._nz, self.np_horizon
        z = cp.Variable(nz)
        self._z = z
        self._p_theta = cp.Parameter((nh * n, nz))
        self._p_err = cp.Parameter(nh * n)
        self._p_lo = cp.Parameter(nz)
        self._p_up = cp.Parameter(nz)
        sw1 = np.sqrt(np.tile(self._w1, nh))
        sw2 = np.sqrt(np.tile(self._w2, self.nc_horizon))
        cost = cp.sum_squares(cp.multiply(sw1, self._p_theta @ z + self._p_err)) + cp.sum_squares(
            cp.multiply(sw2, z)
        )
        lower = np.kron(np.tril(np.ones((self.nc_horizon, self.nc_horizon))), np.eye(self.m))
        dvm = np.tile(self.dv_max, self.nc_horizon)
        box = [lower @ z >= self._p_lo, lower @ z <= self._p_up, cp.abs(z) <= dvm]
        k = (self.nc_horizon - 1) * n
        term = [self._p_theta[k : k + n, :] @ z + self._p_err[k : k + n] == 0]
        self._prob_term = cp.Problem(cp.Minimize(cost), box + term)
        self._prob_free = cp.Problem(cp.Minimize(cost), box)
        self._ext = None

    def _vectors(self, dx: np.ndarray, y: np.ndarray, v_prev: np.ndarray, ref: np.ndarray) -> None:
        super()._vectors(dx, y, v_prev, ref)
        self._err = (y[None, :] + self._s @ dx - ref).reshape(-1)

    def _run(self, lo: np.ndarray, up: np.ndarray) -> tuple[np.ndarray | None, str, float, int]:
        off = self.n if self.terminal else 0
        self._p_theta.value = self._theta
        self._p_err.value = self._err
        self._p_lo.value = lo[off : off + self._nz]
        self._p_up.value = up[off : off + self._nz]
        relaxed = (not self.terminal) or lo[0] <= -_INF
        prob = self._prob_free if relaxed else self._prob_term
        t0 = time.perf_counter()
        prob.solve(solver="OSQP", warm_start=True, eps_abs=self._eps, eps_rel=self._eps, max_iter=4000)
        t = (time.perf_counter() - t0) * 1e6
        status = "solved" if prob.status == "optimal" else str(prob.status)
        if status != "solved" and not relaxed:
            status = "primal infeasible"
        x = None if self._z.value is None else np.array(self._z.value)
        self._pending_mat = False
        return x, status, t, 0


def cvxpy_twin(ctrl: CascadeMPC) -> CascadeMPC:
    """The same controller object with both QPs replaced by their cvxpy form."""
    eps = ctrl.config.solver.eps_abs
    ctrl.outer = CvxpyMPC(ctrl.outer, eps)
    ctrl.inner = CvxpyMPC(ctrl.inner, eps)
    return ctrl


def time_steps(
    ctrl: CascadeMPC, seq: list[tuple[VehicleState, ReferenceWindow]]
) -> tuple[np.ndarray, np.ndarray]:
    """Wall time of each ``step`` (us) and the wrenches it returned."""
    ctrl.reset(seq[0][0])
    times = np.empty(len(seq))
    wrench = np.empty((len(seq), 6))
    for k, (state, window) in enumerate(seq):
        t0 = time.perf_counter_ns()
        out = ctrl.step(state, window)
        times[k] = (time.perf_counter_ns() - t0) / 1e3
        wrench[k] = out.wrench
    return times, wrench


def measure(steps: int = 400, cvxpy_steps: int = 100) -> dict[str, Any]:
    """Every case; JSON-ready figures."""
    vehicle = load_vehicle()
    config = load_controller_config()
    cases = {"4dof": "depth-orientation", "6dof": "helix"}
    out: dict[str, Any] = {"steps": steps, "cvxpy_steps": cvxpy_steps, "cases": {}}
    for case, mission_name in cases.items():
        seq = record(vehicle, config, mission_name, steps)
        dofs = load_mission(mission_name).dofs
        ours = make_controller("ffampc", vehicle, dofs, config, model_error_pct=20.0)
        assert isinstance(ours, CascadeMPC)
        # "before": the same controller re-condensing and re-factorising on every model change
        # (solver.model_update_tol = 0), timed in the same run, interleaved with ours
        cfg0 = dataclasses.replace(config, solver=dataclasses.replace(config.solver, model_update_tol=0.0))
        before = make_controller("ffampc", vehicle, dofs, cfg0, model_error_pct=20.0)
        assert isinstance(before, CascadeMPC)
        # the inner model with the ESC thrust-lag state ([inner] thrust_lag = "command": not the
        # offline (true-state) default, but what oat-gcs's estimated-state tuning runs, with r2 0.5
        # there): same replay, interleaved too. It decides differently (another model),
        # so its wrenches are not compared; the QP has the same size, the condensing twice the states.
        lag_name = "delivered" if config.inner.thrust_lag == "command" else "command"
        cfg_lag = dataclasses.replace(config, inner=dataclasses.replace(config.inner, thrust_lag=lag_name))
        lag = make_controller("ffampc", vehicle, dofs, cfg_lag, model_error_pct=20.0)
        assert isinstance(lag, CascadeMPC)
        time_steps(ours, seq[:20])  # warm-up (numba kernels load from cache)
        time_steps(before, seq[:20])
        time_steps(lag, seq[:20])
        t_runs, t_before_runs, t_lag_runs = [], [], []
        for _ in range(3):
            t_ours, w_ours = time_steps(ours, seq)
            t_b, w_before = time_steps(before, seq)
            t_l, _ = time_steps(lag, seq)
            t_runs.append(t_ours)
            t_before_runs.append(t_b)
            t_lag_runs.append(t_l)
        t_ours = np.concatenate(t_runs)
        t_before = np.concatenate(t_before_runs)
        t_lag = np.concatenate(t_lag_runs)
        # OSQP's own time per QP, from one more replay's internals
        ours.reset(seq[0][0])
        osqp_us: list[float] = []
        relaxed = 0
        for state, window in seq:
            o = ours.step(state, window)
            osqp_us += [float(o.internals["osqp_time_us_outer"]), float(o.internals["osqp_time_us_inner"])]
            relaxed += o.internals["qp_status"] == 1.0
        # machine-load yardstick: DESIGN section 10's "update(q) + solve() from Python" on
        # this step's own inner QP (public wrapper, no matrix update), ~35 us on a quiet machine
        qp = ours.inner._solver
        q0 = np.array(ours.inner._q)
        yard = []
        for k in range(300):
            t0 = time.perf_counter_ns()
            qp.update(q=q0 * (1.0 + 1e-3 * (k % 7)))
            qp.solve(raise_error=False)
            yard.append((time.perf_counter_ns() - t0) / 1e3)
        entry: dict[str, Any] = {
            "osqp_update_q_solve_us": float(np.median(yard)),
            "step_over_update_q_solve": float(np.median(t_ours) / np.median(yard)),
            "mission": mission_name,
            "dofs": list(dofs),
            "ffampc_step_us": {"median": float(np.median(t_ours)), "p99": float(np.percentile(t_ours, 99))},
            "refactor_every_step_us": {
                "median": float(np.median(t_before)),
                "p99": float(np.percentile(t_before, 99)),
            },
            "speedup_vs_refactor_every_step": float(np.median(t_before) / np.median(t_ours)),
            "thrust_lag": {
                "variant": f"[inner] thrust_lag = {lag_name!r} (true-state tuning: "
                f"{config.inner.thrust_lag!r}; oat-gcs's estimated-state tuning runs 'command')",
                "step_us": {"median": float(np.median(t_lag)), "p99": float(np.percentile(t_lag, 99))},
                "over_shipped": float(np.median(t_lag) / np.median(t_ours)),
            },
            "max_wrench_difference_vs_refactor_every_step": float(np.max(np.abs(w_ours - w_before))),
            "model_updates_skipped_per_step": {
                "outer": ours.outer.model_updates_skipped / (4 * len(seq) + 20),
                "inner": ours.inner.model_updates_skipped / (4 * len(seq) + 20),
            },
            "osqp_solve_us_per_qp": {
                "median": float(np.median(osqp_us)),
                "p99": float(np.percentile(osqp_us, 99)),
            },
            "steps_with_terminal_relaxed": int(relaxed),
        }
        try:
            twin = make_controller("ffampc", vehicle, dofs, config, model_error_pct=20.0)
            assert isinstance(twin, CascadeMPC)
            cvxpy_twin(twin)
            sub = seq[:cvxpy_steps]
            time_steps(twin, sub[:5])
            t_cvx, w_cvx = time_steps(twin, sub)
            entry["cvxpy_step_us"] = {
                "median": float(np.median(t_cvx)),
                "p99": float(np.percentile(t_cvx, 99)),
            }
            entry["speedup_vs_cvxpy"] = float(np.median(t_cvx) / np.median(t_ours))
            entry["max_wrench_difference"] = float(np.max(np.abs(w_cvx - w_ours[: len(sub)])))
        except ImportError:
            entry["cvxpy_step_us"] = None
            entry["speedup_vs_cvxpy"] = math.nan
        out["cases"][case] = entry
    out["targets"] = {"4dof_median_us": 250.0, "speedup_vs_cvxpy": 20.0}
    return out


def main(argv: list[str] | None = None) -> int:
    """Command line: ``--json`` prints the figures as JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--steps", type=int, default=400, help="replayed steps per case")
    parser.add_argument("--cvxpy-steps", type=int, default=100, help="replayed steps for the cvxpy twin")
    args = parser.parse_args(argv)
    res = measure(args.steps, args.cvxpy_steps)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        for case, e in res["cases"].items():
            print(
                f"{case}: FF-AMPC step median {e['ffampc_step_us']['median']:.0f} us, "
                f"p99 {e['ffampc_step_us']['p99']:.0f} us; cvxpy x{e.get('speedup_vs_cvxpy', math.nan):.1f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
