"""Physics of the 6-DOF plant: conservation laws, analytic steady states, RK4 order, kernel vs reference."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from hil import cli as hil_cli
from hil.batch import BatchPlant
from hil.cmd_sim import simulate
from hil.disturbances import CurrentConfig, WaveConfig, current_ned, current_ned_rate, realize, wave_wrench
from hil.dynamics import (
    B_ANGLE,
    B_THRUST,
    B_X,
    N_STATE,
    advance,
    kernel_rhs,
    kernel_thruster_wrench,
    kinetic_energy,
    mass_matrix,
    momentum_ned,
    new_buffer,
    pack_params,
    plant_model,
    quaternion_from_euler,
    reference_rhs,
    reference_step,
    rotation_matrix,
)
from hil.plant import Plant, PlantConfig, PlantConfigError, PlantState, kernel_inputs
from protocol.vehicle import VehicleDescription, thruster_wrench

RNG_SEED = 20261212


@pytest.fixture(scope="module")
def offset_vehicle(vehicle: VehicleDescription) -> VehicleDescription:
    """The vehicle with CG off the origin and CB above it: exercises every term of C_RB and g."""
    return dataclasses.replace(
        vehicle,
        cg_m=np.array([0.01, -0.005, 0.004]),
        cb_m=np.array([0.0, 0.0, -0.02]),
    )


def _state(x: np.ndarray) -> PlantState:
    return PlantState(0.0, x[:3], x[3:7], x[7:])


def _free_run(
    vehicle: VehicleDescription, config: PlantConfig, nu0: np.ndarray, t_end_s: float, every: int
) -> tuple[Plant, list[PlantState]]:
    init = PlantState(0.0, np.zeros(3), quaternion_from_euler([0.3, -0.2, 1.0]), nu0)
    plant = Plant(vehicle, config, init)
    neutral = [vehicle.esc.pwm_neutral_us] * 4
    servo = [vehicle.servo.pwm_from_angle(i, 0.0) for i in range(4)]
    states = [plant.state]
    for _ in range(round(t_end_s / config.dt_s / every)):
        states.append(plant.step(neutral, servo, every))
    return plant, states


def test_kernel_thruster_wrench_matches_protocol(vehicle: VehicleDescription) -> None:
    model = plant_model(vehicle)
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(200):
        f = rng.uniform(-6.0, 6.0, 4)
        a = rng.uniform(-math.pi / 2, math.pi / 2, 4)
        np.testing.assert_allclose(
            kernel_thruster_wrench(model, f, a), vehicle.wrench(f, a), rtol=0, atol=1e-12
        )


def test_kernel_matches_numpy_reference(offset_vehicle: VehicleDescription) -> None:
    """Same model, two implementations: actuators moving, current and waves on, all terms of g."""
    config = PlantConfig(
        neutral_buoyancy=False,
        current=CurrentConfig((0.1, -0.05, 0.02), (0.05, 0.03, 0.01), 4.0),
        waves=WaveConfig((1.0, 0.5, 0.8, 0.05, 0.04, 0.03), (3.0, 4.0, 5.0, 2.5, 3.5, 4.5)),
        seed=7,
    )
    v = offset_vehicle
    model = plant_model(v, neutral_buoyancy=False)
    dist = realize(config.current, config.waves, config.seed)

    def env(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return current_ned(dist, t), current_ned_rate(dist, t), wave_wrench(dist, t)

    init = PlantState(
        0.0, [1.0, 2.0, 3.0], quaternion_from_euler([0.4, -0.3, 2.0]), [0.3, -0.1, 0.2, 0.5, -0.4, 0.6]
    )
    plant = Plant(v, config, init)
    x = np.concatenate([init.position_m, init.quaternion, init.nu])
    thrust, angle = np.zeros(4), np.zeros(4)
    rng = np.random.default_rng(RNG_SEED)
    dt = config.dt_s
    for block in range(6):
        esc = rng.uniform(1100, 1900, 4)
        servo = rng.uniform(500, 2500, 4)
        f_t = np.asarray(v.esc.thrust_from_pwm(esc))
        a_t = np.array([v.servo.angle_from_pwm(i, s) for i, s in enumerate(servo)])
        for k in range(50):
            x, thrust, angle = reference_step(
                model, x, thrust, angle, f_t, a_t, (block * 50 + k) * dt, dt, env
            )
        state = plant.step(esc, servo, 50)
    np.testing.assert_allclose(state.position_m, x[:3], atol=1e-10)
    np.testing.assert_allclose(state.quaternion, x[3:7], atol=1e-10)
    np.testing.assert_allclose(state.nu, x[7:], atol=1e-10)
    np.testing.assert_allclose(state.thrust_n, thrust, atol=1e-12)
    np.testing.assert_allclose(state.angle_rad, angle, atol=1e-12)
    tau = thruster_wrench(model.positions_m, model.tilt_planes, thrust, angle) + wave_wrench(dist, state.t_s)
    xdot = reference_rhs(model, x, tau, current_ned(dist, state.t_s), current_ned_rate(dist, state.t_s))
    np.testing.assert_allclose(plant.body_acceleration(), xdot[7:], atol=1e-10)
    assert np.linalg.norm(state.nu - init.nu) > 0.05  # the run really moved the state


@pytest.mark.parametrize("which", ["shipped", "offset"])
def test_free_motion_conserves_energy_and_momentum(
    vehicle: VehicleDescription, offset_vehicle: VehicleDescription, which: str
) -> None:
    v = vehicle if which == "shipped" else offset_vehicle
    config = PlantConfig(damping=False, restoring=False)
    nu0 = np.array([0.4, -0.3, 0.2, 0.8, -0.6, 1.1])
    plant, states = _free_run(v, config, nu0, 20.0, 100)
    model = plant.model
    e = np.array([kinetic_energy(model, s.nu) for s in states])
    h = np.array([momentum_ned(model, s.position_m, s.quaternion, s.nu) for s in states])
    assert np.max(np.abs(e - e[0])) / e[0] < 1e-8
    assert np.max(np.abs(h - h[0])) / np.linalg.norm(h[0]) < 1e-8
    # and it was not a trivial motion: the body velocity changed a lot (the Munk moment acts)
    assert np.max(np.abs(states[-1].nu - nu0)) > 0.1


def test_damping_never_adds_energy(vehicle: VehicleDescription) -> None:
    config = PlantConfig(damping=True, restoring=True, neutral_buoyancy=True)
    plant, states = _free_run(vehicle, config, np.array([0.6, -0.4, 0.3, 1.0, -0.8, 1.2]), 5.0, 10)
    e = np.array([kinetic_energy(plant.model, s.nu) for s in states])
    assert np.all(np.diff(e) <= 1e-12 * e[0])
    assert e[-1] < 0.2 * e[0]


def test_buoyancy_only_reaches_quadratic_terminal_speed(vehicle: VehicleDescription) -> None:
    plant = Plant(vehicle, PlantConfig(neutral_buoyancy=False))
    neutral = [vehicle.esc.pwm_neutral_us] * 4
    servo = [vehicle.servo.pwm_from_angle(i, 0.0) for i in range(4)]
    s = plant.step(neutral, servo, 12000)
    net_up_n = vehicle.buoyancy_n - vehicle.weight_n
    assert net_up_n > 0.0
    dl, dq = vehicle.linear_damping[2], vehicle.quadratic_damping[2]
    # D_lin |w| + D_quad w^2 = B - W, rising (w < 0 in NED)
    w_terminal = -(-dl + math.sqrt(dl * dl + 4.0 * dq * net_up_n)) / (2.0 * dq)
    assert s.nu[2] == pytest.approx(w_terminal, rel=1e-6)
    assert s.position_m[2] < -0.5  # it rose
    np.testing.assert_allclose(s.nu[[0, 1, 3, 4, 5]], 0.0, atol=1e-12)


def test_constant_surge_force_reaches_analytic_speed(vehicle: VehicleDescription) -> None:
    plant = Plant(vehicle, PlantConfig())
    esc_us = vehicle.esc.pwm_from_thrust(2.0)
    esc = [esc_us, esc_us, vehicle.esc.pwm_neutral_us, vehicle.esc.pwm_neutral_us]
    servo = [vehicle.servo.pwm_from_angle(i, a) for i, a in enumerate([math.pi / 2, math.pi / 2, 0.0, 0.0])]
    s = plant.step(esc, servo, 15000)
    x_n = float(np.sum(s.thrust_n[:2] * np.sin(s.angle_rad[:2])))
    assert x_n == pytest.approx(4.0, rel=1e-3)
    dl, dq = vehicle.linear_damping[0], vehicle.quadratic_damping[0]
    u_steady = (-dl + math.sqrt(dl * dl + 4.0 * dq * x_n)) / (2.0 * dq)
    assert s.nu[0] == pytest.approx(u_steady, rel=1e-6)
    assert s.position_m[0] > 1.0


def test_restoring_moment_gives_pendulum_period(vehicle: VehicleDescription) -> None:
    """CB 2 cm above CG, damping off: a small roll oscillates at sqrt(W BG / (Ix + K_p'))."""
    bg_m = 0.02
    v = dataclasses.replace(vehicle, cb_m=np.array([0.0, 0.0, -bg_m]))
    plant = Plant(v, PlantConfig(damping=False), PlantState.from_eta([0, 0, 0, 0.02, 0, 0]))
    neutral = [v.esc.pwm_neutral_us] * 4
    servo = [v.servo.pwm_from_angle(i, 0.0) for i in range(4)]
    roll = [plant.step(neutral, servo, 5).euler_rad[0] for _ in range(3000)]
    r = np.array(roll)
    t = 0.005 * np.arange(1, r.size + 1)
    up = np.nonzero((r[:-1] < 0.0) & (r[1:] >= 0.0))[0]
    t_cross = t[up] - r[up + 1] * 0.005 / (r[up + 1] - r[up])
    period = float(np.mean(np.diff(t_cross)))
    expected = 2.0 * math.pi * math.sqrt((v.inertia_kg_m2[0] + v.added_mass[3]) / (v.weight_n * bg_m))
    assert period == pytest.approx(expected, rel=2e-3)


def test_quaternion_stays_unit(vehicle: VehicleDescription) -> None:
    config = PlantConfig(damping=False, restoring=False)
    _, states = _free_run(vehicle, config, np.array([0.0, 0.0, 0.0, 6.0, -4.0, 5.0]), 10.0, 50)
    norms = np.array([np.linalg.norm(s.quaternion) for s in states])
    assert np.max(np.abs(norms - 1.0)) < 1e-14
    assert abs(states[-1].euler_rad[0] - states[0].euler_rad[0]) > 1e-3


def test_rk4_error_falls_16x_when_dt_halves(vehicle: VehicleDescription) -> None:
    model = plant_model(vehicle, neutral_buoyancy=False)
    x0 = np.zeros((1, N_STATE))
    x0[0, 3:7] = quaternion_from_euler([0.5, -0.4, 0.3])
    x0[0, 7:] = [1.0, -0.5, 0.4, 3.0, -2.0, 2.5]
    thrust = np.array([[3.0, -2.0, 4.0, 1.0]])
    angle = np.array([[0.5, -0.3, 1.0, -1.2]])
    t_end = 2.0

    def run(dt: float) -> np.ndarray:
        buf = new_buffer(1)
        buf[:, B_X : B_X + N_STATE] = x0
        buf[:, B_THRUST : B_THRUST + 4] = thrust
        buf[:, B_ANGLE : B_ANGLE + 4] = angle
        targets = np.concatenate([thrust, angle], axis=1)
        advance(buf, targets, 0.0, round(t_end / dt), pack_params(model, dt), np.zeros((1, 9)))
        return buf[0, B_X : B_X + N_STATE]

    ref = run(t_end / 10240)
    errors = [float(np.linalg.norm(run(t_end / n) - ref)) for n in (160, 320, 640)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    assert all(14.0 < r < 18.5 for r in ratios), (errors, ratios)


def test_mass_matrix_symmetric_positive(offset_vehicle: VehicleDescription) -> None:
    m = mass_matrix(plant_model(offset_vehicle))
    np.testing.assert_allclose(m, m.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(m) > 0.0)


def test_disturbance_phases_follow_seed() -> None:
    cur, wav = CurrentConfig(amplitude_ned_m_s=(0.1, 0.1, 0.0)), WaveConfig(amplitude=(1.0,) * 6)
    a, b, c = realize(cur, wav, 1), realize(cur, wav, 1), realize(cur, wav, 2)
    np.testing.assert_array_equal(a.phases_rad, b.phases_rad)
    assert not np.allclose(a.phases_rad, c.phases_rad)
    np.testing.assert_array_equal(realize(cur, wav, None).phases_rad, np.zeros(9))
    assert np.all((a.phases_rad >= 0.0) & (a.phases_rad < 2 * math.pi))


def test_same_seed_same_run_other_seed_other_run(vehicle: VehicleDescription) -> None:
    cfg = PlantConfig(waves=WaveConfig(amplitude=(2.0, 1.0, 1.0, 0.1, 0.1, 0.1)), seed=3)
    runs = []
    for seed in (3, 3, 4):
        plant = Plant(vehicle, dataclasses.replace(cfg, seed=seed))
        runs.append(plant.step([1500] * 4, [1500] * 4, 2000).nu)
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.allclose(runs[0], runs[2])


def test_current_drifts_vehicle_to_current_speed(vehicle: VehicleDescription) -> None:
    plant = Plant(vehicle, PlantConfig(current=CurrentConfig(mean_ned_m_s=(0.2, 0.0, 0.0))))
    s = plant.step([1500] * 4, [1500] * 4, 20000)
    np.testing.assert_allclose(rotation_matrix(s.quaternion) @ s.nu[:3], [0.2, 0.0, 0.0], atol=1e-6)


def test_bad_config_is_refused() -> None:
    with pytest.raises(PlantConfigError):
        PlantConfig(dt_s=0.0)
    with pytest.raises(PlantConfigError):
        PlantConfig(dt_s=float("nan"))
    for seed in (-1, 2.5, True):  # numpy would refuse these only when the plant starts
        with pytest.raises(PlantConfigError, match="seed"):
            PlantConfig(seed=seed)  # type: ignore[arg-type]
    assert PlantConfig(seed=np.int64(4)).seed == 4
    with pytest.raises(PlantConfigError):
        WaveConfig(period_s=(0.0,) * 6)
    with pytest.raises(PlantConfigError):
        CurrentConfig(mean_ned_m_s=(float("inf"), 0.0, 0.0))
    with pytest.raises(PlantConfigError):
        PlantState(0.0, np.zeros(3), [1.0, 1.0, 0.0, 0.0], np.zeros(6))


def test_state_from_eta_round_trip() -> None:
    eta = np.array([1.0, -2.0, 3.0, 0.3, -0.4, 2.5])
    s = PlantState.from_eta(eta, nu=np.arange(6.0), t_s=1.5)
    np.testing.assert_allclose(s.eta, eta, atol=1e-12)
    assert s.t_s == 1.5
    np.testing.assert_array_equal(s.nu, np.arange(6.0))
    with pytest.raises(ValueError):
        s.nu[0] = 1.0  # frozen arrays


def test_batch_matches_single_plants(vehicle: VehicleDescription) -> None:
    cfg = PlantConfig(waves=WaveConfig(amplitude=(1.0, 1.0, 1.0, 0.1, 0.1, 0.1)), seed=11)
    inits = [PlantState.from_eta([i, 0, 0, 0.1 * i, 0, 0], nu=[0.1 * i, 0, 0, 0, 0, 0]) for i in range(3)]
    batch = BatchPlant(vehicle, cfg, 3, inits)
    singles = [Plant(vehicle, dataclasses.replace(cfg, seed=11 + i), inits[i]) for i in range(3)]
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(4):
        esc = rng.uniform(1100, 1900, (3, 4))
        servo = rng.uniform(500, 2500, (3, 4))
        batch.step(esc, servo, 100)
        for i, plant in enumerate(singles):
            plant.step(esc[i], servo[i], 100)
    for i, plant in enumerate(singles):
        b = batch.state(i)
        np.testing.assert_array_equal(b.nu, plant.state.nu)
        np.testing.assert_array_equal(b.quaternion, plant.state.quaternion)
        np.testing.assert_array_equal(b.angle_rad, plant.state.angle_rad)
        np.testing.assert_array_equal(batch.body_acceleration()[i], plant.body_acceleration())
    assert batch.t_s == pytest.approx(0.4)
    np.testing.assert_allclose(batch.eta()[1], singles[1].state.eta)


def test_open_loop_sim_maneuvers_move_as_scheduled(tmp_path: Path) -> None:
    surge, _ = simulate("surge", 5.0)
    final = surge["final_eta"]
    assert isinstance(final, list) and final[0] > 0.2 and abs(final[1]) < 1e-6
    assert surge["steps"] == 5000
    spin, _ = simulate("spin", 5.0)
    heading = spin["heading_change_deg"]
    assert isinstance(heading, float) and heading > 30.0  # front +y, rear -y: positive yaw
    assert isinstance(spin["displacement_m"], float) and spin["displacement_m"] < 0.05
    assert (
        hil_cli.main(["sim", "--maneuver", "helix", "--duration", "3", "--json", "--plot", str(tmp_path)])
        == 0
    )
    assert (tmp_path / "sim_helix.png").stat().st_size > 10_000


def test_kernel_rhs_matches_reference_on_random_states(offset_vehicle: VehicleDescription) -> None:
    model = plant_model(offset_vehicle, neutral_buoyancy=False)
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(100):
        cur = CurrentConfig(tuple(rng.normal(0, 0.2, 3)), tuple(rng.normal(0, 0.1, 3)), rng.uniform(1, 10))
        wav = WaveConfig(tuple(rng.normal(0, 1, 6)), tuple(rng.uniform(1, 10, 6)))
        d = realize(cur, wav, int(rng.integers(1 << 30)))
        p = kernel_inputs(model, d, 1e-3)
        q = rng.normal(size=4)
        x = np.concatenate([rng.normal(size=3), q / np.linalg.norm(q), rng.normal(0, 1, 6)])
        tau = rng.normal(0, 5, 6)
        t = float(rng.uniform(0, 100))
        expected = reference_rhs(model, x, tau + wave_wrench(d, t), current_ned(d, t), current_ned_rate(d, t))
        np.testing.assert_allclose(kernel_rhs(p, x, tau, t, d.phases_rad), expected, rtol=1e-10, atol=1e-10)


def test_batch_broadcasts_one_command_row_and_counts_clamps(vehicle: VehicleDescription) -> None:
    batch = BatchPlant(vehicle, PlantConfig(), 5)
    batch.step([2000, 1700, 1500, 1500], [2500, 2500, 1500, 1500], 500)  # one row for all, one ESC clamped
    assert batch.pwm_clamped == 5
    nu = batch.nu
    np.testing.assert_array_equal(nu, np.broadcast_to(nu[0], nu.shape))
    assert nu[0, 0] > 0.0 and batch.thrust_n.shape == (5, 4)
    with pytest.raises(PlantConfigError):
        BatchPlant(vehicle, PlantConfig(), 0)


def test_sim_refuses_bad_duration(capsys: pytest.CaptureFixture[str]) -> None:
    assert hil_cli.main(["sim", "--duration", "-1"]) == 2
    assert "--duration" in capsys.readouterr().err


def test_restore_takes_the_plant_back_bit_for_bit(vehicle: VehicleDescription) -> None:
    p = Plant(vehicle, PlantConfig(dt_s=0.001, seed=3))
    p.step([1600.0] * 4, [1700.0] * 4, 30)
    snap = p.snapshot()
    p.step([1800.0, 1500.0, 1500.0, 1400.0], [1200.0] * 4, 25)  # a new command: targets and counters move
    ahead = (p.state.position_m.copy(), p.state.nu.copy(), p.state.angle_rad.copy(), p.t_s)
    p.restore(snap)
    assert p.t_s == pytest.approx(0.030)
    p.step([1800.0, 1500.0, 1500.0, 1400.0], [1200.0] * 4, 25)
    assert np.array_equal(p.state.position_m, ahead[0]) and np.array_equal(p.state.nu, ahead[1])
    assert np.array_equal(p.state.angle_rad, ahead[2]) and p.t_s == ahead[3]
