"""The arm's equations of motion: kinematics, forcing (eq 9), energy, static limits and torques."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from flexarm_bringup.cases import node_parameters
from flexarm_plant.case import arm_case_from_parameters
from flexarm_plant.dynamics import ArmDynamics, rotation, rotation_rates
from flexarm_plant.integrator import PlantIntegrator
from flexarm_plant.model import ArmModel, ArmParameters


def dynamics_for(name: str, damping: float | None = None) -> ArmDynamics:
    params = node_parameters(name, "plant")
    if damping is not None:
        params["damping_ratio"] = damping
    arm_case = arm_case_from_parameters(params)
    return ArmDynamics(arm_case.model(), arm_case.equilibrium().slide)


def random_state(dynamics: ArmDynamics, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    z = rng.normal(size=dynamics.layout.size) * 0.05
    z[0], z[1], z[2], z[3] = 0.3, 1.1, 0.4, -0.25
    return z


def held_joint_run(damping: float):
    dyn = dynamics_for("fig8", damping=damping)
    n = dyn.n
    # released undeformed at phi = 60 deg, joints still: a free vibration under gravity
    z0 = dyn.layout.pack(0.2, math.radians(60), np.zeros(n), np.zeros(n))
    z0[dyn.layout.u_y_dot] = 0.01 * np.linspace(0, 1, n)  # and some lateral motion
    integrator = PlantIntegrator(dyn, max_step=0.005)
    energies, z = [dyn.mechanical_energy(z0)], z0
    for _ in range(400):  # 2 s
        z = integrator.advance(z, (0.0, 0.0), 0.005)
        energies.append(dyn.mechanical_energy(z))
    return dyn, z0, z, np.array(energies)


def test_rotation_is_orthogonal_with_unit_determinant():
    rng = np.random.default_rng(0)
    for theta, phi in rng.uniform(-3, 3, size=(20, 2)):
        q = rotation(theta, phi)
        np.testing.assert_allclose(q.T @ q, np.eye(3), atol=1e-15)
        assert np.linalg.det(q) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(rotation(0.0, math.pi / 2), np.eye(3), atol=1e-16)  # home


def test_p_and_r_are_the_derivatives_of_q():
    # theta(t), phi(t) quadratic in t; P = Q^T Q'', R = 2 Q^T Q' by central differences
    t0, h = 0.0, 1e-4
    th = (0.4, 0.7, -1.3)  # value, rate, acceleration
    ph = (1.0, -0.3, 0.9)

    def q_at(t):
        return rotation(
            th[0] + th[1] * t + th[2] * t * t / 2, ph[0] + ph[1] * t + ph[2] * t * t / 2
        )

    dq = (q_at(t0 + h) - q_at(t0 - h)) / (2 * h)
    ddq = (q_at(t0 + h) - 2 * q_at(t0) + q_at(t0 - h)) / h**2
    p, r = rotation_rates(ph[0], th[1], ph[1], th[2], ph[2])
    np.testing.assert_allclose(p, q_at(t0).T @ ddq, atol=1e-6)
    np.testing.assert_allclose(r, 2 * q_at(t0).T @ dq, atol=1e-8)


def test_forcing_equals_the_nodal_force_of_eq_9():
    dyn = dynamics_for("fig8")
    z = random_state(dyn)
    u = (0.7, -1.9)
    lay = dyn.layout
    p, r = rotation_rates(z[1], z[2], z[3], *u)
    g = dyn.model.gravity
    forcing = dyn.forcing(z, u)[2:].reshape(2, dyn.n)
    for i in range(dyn.n):
        x = np.array([dyn.lever[i], z[lay.u_y][i], z[lay.u_z][i]])
        v = np.array([0.0, z[lay.u_y_dot][i], z[lay.u_z_dot][i]])
        # F = f/m + a with f = -m (P x + R v + a + g [cos phi, 0, sin phi]), eq (9), (20)
        expected = -(p @ x + r @ v + g * np.array([math.cos(z[1]), 0.0, math.sin(z[1])]))
        np.testing.assert_allclose(forcing[:, i], expected[1:], rtol=1e-13, atol=1e-13)


def test_eq_12_is_the_horizontal_special_case():
    dyn = dynamics_for("fig7")
    z = random_state(dyn)
    z[1], z[3] = math.pi / 2, 0.0  # phi = 90 deg, phi_dot = 0
    u1 = 0.8
    f_y = dyn.forcing(z, (u1, 0.0))[2 : 2 + dyn.n]
    expected = (
        -u1 * dyn.lever + z[2] ** 2 * z[dyn.layout.u_y]
    )  # eq (12): F_y = -th'' (X+d) + th'^2 U_y
    np.testing.assert_allclose(f_y, expected, rtol=1e-14, atol=1e-15)


def test_linear_split_reproduces_the_derivative():
    dyn = dynamics_for("fig9", damping=0.002)
    z = random_state(dyn, seed=4)
    u = (0.2, 0.5)
    g = np.zeros(z.size)
    g[dyn.layout.forcing_rows] = dyn.forcing(z, u)
    np.testing.assert_allclose(
        dyn.linear_operator() @ z + g, dyn.derivative(z, u), rtol=1e-12, atol=1e-9
    )


def test_energy_is_conserved_with_joints_still_and_no_damping():
    dyn, z0, z, energies = held_joint_run(0.0)
    m, lay = dyn.model, dyn.layout
    # the size of the terms that must cancel: kinetic + strain + |gravity| at the end
    scale = (
        0.5 * m.mass @ (z[lay.u_y_dot] ** 2 + z[lay.u_z_dot] ** 2)
        + 0.5 * z[lay.u_z] @ m.stiffness @ z[lay.u_z]
        + abs(m.gravity * math.sin(z[1]) * m.mass @ z[lay.u_z])
    )
    assert scale > 100.0  # joules: a real vibration, not a trivial state
    assert np.max(np.abs(energies - energies[0])) <= 1e-10 * scale
    # and the reference integrator of the same equations agrees
    sol = solve_ivp(
        lambda _t, y: dyn.derivative(y, (0.0, 0.0)),
        (0, 2.0),
        z0,
        method="DOP853",
        rtol=1e-11,
        atol=1e-13,
    )
    assert dyn.mechanical_energy(sol.y[:, -1]) == pytest.approx(energies[0], abs=1e-8 * scale)
    np.testing.assert_allclose(sol.y[:, -1][: 4 + 2 * dyn.n], z[: 4 + 2 * dyn.n], atol=1e-8)


def test_damping_dissipates_energy():
    _, _, _, energies = held_joint_run(0.002)
    assert energies[-1] < energies[0]
    assert np.all(np.diff(energies) <= 1e-12 * abs(energies[0]))


def test_static_state_is_an_equilibrium():
    dyn = dynamics_for("fig10")
    arm_case = arm_case_from_parameters(node_parameters("fig10", "plant"))
    eq = arm_case.equilibrium()
    z = dyn.static_state(eq.theta, eq.phi)
    np.testing.assert_allclose(dyn.derivative(z, (0.0, 0.0)), 0.0, atol=1e-9)
    z1 = PlantIntegrator(dyn, 0.01).advance(z, (0.0, 0.0), 1.0)
    np.testing.assert_allclose(z1, z, atol=1e-9)


def test_joint_torques_static_limit_eq_34():
    params = node_parameters("fig8", "plant")
    params.update(hub_inertia_kg_m2=0.7, hub_mass_kg=3.0, hub_length_m=0.4)
    arm_case = arm_case_from_parameters(params)
    model = arm_case.model()
    eq = arm_case.equilibrium()
    dyn = ArmDynamics(model, eq.slide)
    z = dyn.static_state(eq.theta, eq.phi)
    t_theta, t_phi = dyn.joint_torques(z, (0.0, 0.0))
    assert t_theta == pytest.approx(0.0, abs=1e-9)
    p = model.params
    masses = np.concatenate(([model.root_mass], model.mass))
    levers = np.concatenate(([0.0], model.node_positions)) + eq.slide
    s = math.sin(eq.phi)
    rigid = s * p.gravity * (p.hub_mass * (p.hub_length / 2 - eq.slide) - masses @ levers)  # (33)
    delta = p.gravity * math.cos(eq.phi) * float(model.mass @ eq.u_z)  # (34)
    assert t_phi - rigid == pytest.approx(delta, rel=1e-10)


def test_joint_torques_rigid_motion_eq_32():
    # a very stiff arm moving rigidly: T_theta -> (32)
    params = ArmParameters(
        length=1.0,
        outer_radius=0.05,
        inner_radius=0.0,
        elements=4,
        youngs_modulus=1e16,
        tip_payload=2.0,
        gravity=0.0,
        hub_inertia=0.3,
    )
    model = ArmModel(params)
    dyn = ArmDynamics(model, 0.1)
    z = dyn.layout.pack(0.0, 1.0, np.zeros(4), np.zeros(4), theta_dot=0.0, phi_dot=0.0)
    u = (2.0, 0.0)
    # the flexible coordinates respond instantly only through their accelerations; with zero
    # rates the torque is the rigid inertia times the acceleration, plus the elastic part
    t_theta, _ = dyn.joint_torques(z, u)
    masses = np.concatenate(([model.root_mass], model.mass))
    levers = np.concatenate(([0.0], model.node_positions)) + 0.1
    inertia = masses @ levers**2 + 0.3
    s = math.sin(1.0)
    acc = dyn.accelerations(z, u)
    # node accelerations along e2* are U_y'' + s th'' (X + d); rigid part from (32)
    elastic = float(np.sum(model.mass * acc[0] * (levers[1:] * s)))
    assert t_theta == pytest.approx(s * s * u[0] * inertia + elastic, rel=1e-9)
