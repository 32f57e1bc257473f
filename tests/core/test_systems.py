"""Tests of the MuJoCo systems (core.systems) against independent ODEs and PILCO conventions.

Independent dynamics (written from first principles, parameters from the issue, not read from
the MJCF model)
---------------------------------------------------------------------------------------------
Cart-pole, state z = [x, ẋ, θ̇, θ]: cart mass m1 on a rail, uniform rod of mass m2 and length
l on a hinge at the cart, θ = 0 hanging down, tip at (x + l sin θ, -l cos θ), horizontal
force u on the cart, viscous cart friction b. The rod's centre is at
(x + (l/2) sin θ, -(l/2) cos θ) and its inertia about the centre is m2 l²/12, so

    T = ½ (m1 + m2) ẋ² + ½ m2 l cos θ ẋ θ̇ + ⅙ m2 l² θ̇²,      V = -½ m2 g l cos θ,

and Lagrange's equations with the generalised forces (u - b ẋ, 0) give

    (m1 + m2) ẍ + ½ m2 l cos θ θ̈ - ½ m2 l sin θ θ̇² = u - b ẋ
    ½ m2 l cos θ ẍ + ⅓ m2 l² θ̈ + ½ m2 g l sin θ = 0.

Solved for the accelerations (the same as PILCO's MATLAB dynamics_cp):

    ẍ = (2 m2 l θ̇² sin θ + 3 m2 g sin θ cos θ + 4 (u - b ẋ)) / (4 (m1 + m2) - 3 m2 cos² θ)
    θ̈ = -(3 m2 l θ̇² sin θ cos θ + 6 (m1 + m2) g sin θ + 6 (u - b ẋ) cos θ)
         / (l (4 (m1 + m2) - 3 m2 cos² θ))

with m1 = m2 = 0.5 kg, l = 0.5 m, b = 0.1 N/(m/s), g = 9.82 m/s².

Pendulum, state z = [θ̇, θ]: uniform rod of mass m and length l on a fixed pivot, torque u,
viscous friction b:  (m l²/3) θ̈ = u - b θ̇ - m g (l/2) sin θ,  m = 1 kg, l = 1 m, b = 0.01.

Axis mapping checked below: MuJoCo world x is PILCO's horizontal axis (the rail), world z is
up (gravity (0, 0, -9.82)), world y is always 0; PILCO's tip (horizontal, vertical) is the
``tip`` site's world (x, z).
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from core.systems import SCENARIOS, MujocoSystem, System, make_system

G = 9.82
CP = {"m1": 0.5, "m2": 0.5, "l": 0.5, "b": 0.1}
PD = {"m": 1.0, "l": 1.0, "b": 0.01}
N_STEPS = 40
ODE_TOL = 1e-3


def cartpole_ode(t, z, u):
    """dz/dt for z = [x, ẋ, θ̇, θ] (module docstring)."""
    m1, m2, l, b = CP["m1"], CP["m2"], CP["l"], CP["b"]
    _, dx, dth, th = z
    s, c = np.sin(th), np.cos(th)
    f = u - b * dx
    den = 4.0 * (m1 + m2) - 3.0 * m2 * c**2
    ddx = (2.0 * m2 * l * dth**2 * s + 3.0 * m2 * G * s * c + 4.0 * f) / den
    ddth = -(3.0 * m2 * l * dth**2 * s * c + 6.0 * (m1 + m2) * G * s + 6.0 * f * c) / (l * den)
    return [dx, ddx, ddth, dth]


def pendulum_ode(t, z, u):
    """dz/dt for z = [θ̇, θ]: (m l²/3) θ̈ = u - b θ̇ - m g (l/2) sin θ."""
    m, l, b = PD["m"], PD["l"], PD["b"]
    dth, th = z
    ddth = (u - b * dth - m * G * 0.5 * l * np.sin(th)) / (m * l**2 / 3.0)
    return [ddth, dth]


ODES = {"cartpole": cartpole_ode, "pendulum": pendulum_ode}


def random_state(name: str, rng: np.random.Generator) -> np.ndarray:
    """A random state anywhere on the circle (upright included), with moderate velocities."""
    if name == "cartpole":
        return np.array(
            [rng.normal(0, 0.5), rng.normal(0, 1.0), rng.normal(0, 3.0), rng.uniform(-np.pi, np.pi)]
        )
    return np.array([rng.normal(0, 2.0), rng.uniform(-np.pi, np.pi)])


def solve_ode(name: str, z: np.ndarray, u: float, dt: float) -> np.ndarray:
    """The ODE over one control period with u held, by DOP853 at rtol = atol = 1e-12."""
    sol = solve_ivp(ODES[name], (0.0, dt), z, method="DOP853", rtol=1e-12, atol=1e-12, args=(u,))
    return sol.y[:, -1]


def rk4_ode(name: str, z: np.ndarray, u: float, dt: float, h: float = 0.01) -> np.ndarray:
    """The ODE over one control period with u held, by classical RK4 at a fixed step h."""
    f = ODES[name]
    z = np.asarray(z, dtype=np.float64)
    for _ in range(round(dt / h)):
        k1 = np.array(f(0.0, z, u))
        k2 = np.array(f(0.0, z + 0.5 * h * k1, u))
        k3 = np.array(f(0.0, z + 0.5 * h * k2, u))
        k4 = np.array(f(0.0, z + h * k3, u))
        z = z + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return z


def trajectory_deviation(name: str, seed: int, *, start: str, reference) -> float:
    """Max |MuJoCo - reference| over N_STEPS steps of random held controls, noise off.

    ``start="initial"`` draws z0 ~ N(0, 0.1² I) (the scenarios' initial distribution),
    ``start="anywhere"`` uses :func:`random_state`. The reference integrates the ODE on its
    own from z0 (it is never re-synchronised with MuJoCo).
    """
    rng = np.random.default_rng(seed)
    system = make_system(name)
    system.reset(np.random.default_rng(seed + 1000))
    z = rng.normal(0.0, 0.1, size=system.D) if start == "initial" else random_state(name, rng)
    system.set_state(z)
    U = rng.uniform(-system.u_max, system.u_max, size=(N_STEPS, system.F))
    dev = 0.0
    for u in U:
        x = system.step(u)
        z = reference(name, z, float(u[0]), system.dt)
        dev = max(dev, float(np.max(np.abs(x - z))))
    return dev


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("name", ["cartpole", "pendulum"])
def test_matches_independent_ode(name, seed):
    """40 steps from the initial distribution against solve_ivp: max deviation <= 1e-3.

    The deviation is RK4 truncation error of the 0.01 s physics step (see the RK4 test
    below), amplified where the pole passes near the unstable upright. For the cart-pole it
    is typically ~1e-5 but it depends on the control sequence: over 200 random sequences the
    median was 4e-5, the 90 % quantile 8e-4 and the worst 1.5e-2 (pendulum: ≤ 5e-7).
    """
    assert trajectory_deviation(name, seed, start="initial", reference=solve_ode) <= ODE_TOL


@pytest.mark.parametrize("name", ["cartpole", "pendulum"])
def test_one_step_matches_ode_anywhere(name):
    """One control period from random states anywhere (upright, fast) against solve_ivp."""
    rng = np.random.default_rng(10)
    system = make_system(name)
    system.reset(rng)
    dev = 0.0
    for _ in range(N_STEPS):
        z = random_state(name, rng)
        u = rng.uniform(-system.u_max, system.u_max)
        system.set_state(z)
        x = system.step(u)
        dev = max(dev, float(np.max(np.abs(x - solve_ode(name, z, float(u[0]), system.dt)))))
    assert dev <= ODE_TOL


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("name", ["cartpole", "pendulum"])
def test_equals_rk4_of_independent_ode(name, seed):
    """MuJoCo's RK4 is classical RK4 of the same ODE at h = 0.01 s: only round-off remains.

    40 steps from random states anywhere; the observed worst case over 200 sequences was
    4e-9 (round-off amplified by the chaotic dynamics), so any modelling difference shows.
    """
    assert trajectory_deviation(name, seed, start="anywhere", reference=rk4_ode) <= 1e-7


def test_ode_comparison_can_fail():
    """The ODE checks are sensitive: a 1 % heavier pole is far outside the tolerances."""
    saved = dict(CP)
    try:
        CP["m2"] = 0.505
        assert trajectory_deviation("cartpole", 0, start="initial", reference=solve_ode) > ODE_TOL
        assert trajectory_deviation("cartpole", 0, start="anywhere", reference=rk4_ode) > 1e-3
    finally:
        CP.update(saved)


# ----------------------------------------------------------------------------- conventions
@pytest.mark.parametrize("name", ["cartpole", "pendulum"])
def test_tip_site_is_pilco_tip(name):
    rng = np.random.default_rng(3)
    system = make_system(name)
    l = CP["l"] if name == "cartpole" else PD["l"]
    system.reset(rng)

    def pilco_tip(x):
        th = x[system.angle_indices[0]]
        x_cart = x[0] if name == "cartpole" else 0.0
        return np.array([x_cart + l * np.sin(th), 0.0, -l * np.cos(th)])

    for _ in range(20):
        x = random_state(name, rng)
        system.set_state(x)
        np.testing.assert_allclose(system.tip_position(), pilco_tip(x), rtol=0, atol=1e-12)
        # after a step the positions belong to the new state, not the previous one
        system.step(rng.uniform(-system.u_max, system.u_max))
        np.testing.assert_allclose(
            system.tip_position(), pilco_tip(system.true_state), rtol=0, atol=1e-12
        )


@pytest.mark.parametrize("name", ["cartpole", "pendulum"])
def test_world_axes(name):
    """World z is up, world x is the rail / horizontal; θ = 0 is down, θ = π is up."""
    system = make_system(name)
    np.testing.assert_array_equal(system.model.opt.gravity, [0.0, 0.0, -G])
    i_th = system.angle_indices[0]
    l = CP["l"] if name == "cartpole" else PD["l"]
    x = np.zeros(system.D)
    system.set_state(x)
    np.testing.assert_allclose(system.tip_position(), [0, 0, -l], atol=1e-12)
    x[i_th] = np.pi
    system.set_state(x)
    np.testing.assert_allclose(system.tip_position(), [0, 0, l], atol=1e-12)
    x[i_th] = np.pi / 2
    system.set_state(x)
    np.testing.assert_allclose(system.tip_position(), [l, 0, 0], atol=1e-12)
    if name == "cartpole":
        cart = mujoco.mj_name2id(system.model, mujoco.mjtObj.mjOBJ_BODY, "cart")
        system.set_state([1.5, 0, 0, 0])
        np.testing.assert_allclose(system.data.xpos[cart], [1.5, 0, 0], atol=1e-12)


# ----------------------------------------------------------------------------- names, bounds
def test_names_and_bounds():
    cp = make_system("cartpole")
    assert isinstance(cp, System)
    assert cp.state_names == ("x", "x_dot", "theta_dot", "theta")
    assert cp.control_names == ("force",)
    assert cp.angle_indices == (3,)
    np.testing.assert_array_equal(cp.u_max, [10.0])
    assert cp.dt == pytest.approx(0.1, abs=1e-15) and cp.n_substeps == 10

    pd = make_system("pendulum")
    assert isinstance(pd, System)
    assert pd.state_names == ("theta_dot", "theta")
    assert pd.control_names == ("torque",)
    assert pd.angle_indices == (1,)
    np.testing.assert_array_equal(pd.u_max, [2.5])
    assert pd.dt == pytest.approx(0.1, abs=1e-15) and pd.n_substeps == 10

    for name in ("cartpole", "pendulum"):  # the two-link ones: test_systems_two_link.py
        spec = SCENARIOS[name]
        assert spec.name == name
        system = make_system(name)
        m = system.model
        for obj, names in [
            (mujoco.mjtObj.mjOBJ_ACTUATOR, spec.control_names),
            (mujoco.mjtObj.mjOBJ_JOINT, [s.joint for s in spec.state]),
            (mujoco.mjtObj.mjOBJ_SITE, ["tip"]),
            (mujoco.mjtObj.mjOBJ_BODY, ["pole"]),
        ]:
            for n in names:
                assert mujoco.mj_name2id(m, obj, n) >= 0, n
        np.testing.assert_array_equal(m.actuator_ctrllimited, 1)
        np.testing.assert_array_equal(m.actuator_gear[:, 0], 1.0)


@pytest.mark.parametrize("name", ["cartpole", "pendulum"])
def test_physics_settings(name):
    """RK4 at dt/10, contacts off, massless geoms, explicit uniform-rod inertia, damping."""
    m = make_system(name).model
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert m.opt.timestep == 0.01
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    np.testing.assert_array_equal(m.geom_contype, 0)
    np.testing.assert_array_equal(m.geom_conaffinity, 0)
    pole = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "pole")
    hinge = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "pole_hinge")
    mass, l, b_hinge = (CP["m2"], CP["l"], 0.0) if name == "cartpole" else (1.0, 1.0, PD["b"])
    assert m.body_mass[pole] == pytest.approx(mass, rel=1e-12)
    np.testing.assert_allclose(m.body_ipos[pole], [0, 0, -l / 2], atol=1e-15)
    # hinge axis is y: inertia about the pivot = centre inertia + m (l/2)^2 = m l^2 / 3
    I_pivot = m.body_inertia[pole][1] + mass * (l / 2) ** 2
    assert I_pivot == pytest.approx(mass * l**2 / 3, rel=1e-12)
    assert m.dof_damping[m.jnt_dofadr[hinge]] == pytest.approx(b_hinge, abs=1e-15)
    if name == "cartpole":
        cart = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "cart")
        slider = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "cart_slider")
        assert m.body_mass[cart] == pytest.approx(CP["m1"], rel=1e-12)
        assert m.dof_damping[m.jnt_dofadr[slider]] == pytest.approx(CP["b"], rel=1e-12)


@pytest.mark.parametrize("name", ["cartpole", "pendulum"])
def test_controls_beyond_bounds_are_clipped(name):
    rng = np.random.default_rng(4)
    system = make_system(name)
    system.reset(rng)
    x0 = random_state(name, rng)
    for sign in (1.0, -1.0):
        system.set_state(x0)
        at_bound = system.step(sign * system.u_max)
        system.set_state(x0)
        beyond = system.step(sign * 7.0 * system.u_max)
        system.set_state(x0)
        inside = system.step(sign * 0.5 * system.u_max)
        np.testing.assert_array_equal(beyond, at_bound)
        assert not np.array_equal(inside, at_bound)


def test_dt_must_be_multiple_of_timestep():
    system = make_system("cartpole", dt=0.2)
    assert system.n_substeps == 20 and system.dt == pytest.approx(0.2, abs=1e-15)
    for bad in (0.105, 0.0, -0.1, 0.004, float("nan")):
        with pytest.raises(ValueError, match="integer multiple"):
            make_system("cartpole", dt=bad)


def test_bad_arguments():
    with pytest.raises(ValueError, match="allowed: 'cartpole', 'pendulum'"):
        make_system("acrobot")
    with pytest.raises(ValueError, match="init_mean .* length 4"):
        make_system("cartpole", init_mean=[0.0, 0.0])
    with pytest.raises(ValueError, match="noise_std .* length 2"):
        make_system("pendulum", noise_std=[0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match="non-negative"):
        make_system("pendulum", init_std=-0.1)
    system = make_system("cartpole")
    with pytest.raises(RuntimeError, match="reset"):
        system.step([0.0])
    with pytest.raises(TypeError, match="Generator"):
        system.reset(0)
    system.reset(np.random.default_rng(0))
    with pytest.raises(ValueError, match="shape"):
        system.step([0.0, 1.0])
    with pytest.raises(ValueError, match="finite"):
        system.step([np.nan])
    with pytest.raises(ValueError, match="length 4"):
        system.set_state([0.0])


# ----------------------------------------------------------------------------- randomness
def trajectory(system: MujocoSystem, seed: int, U: np.ndarray) -> np.ndarray:
    xs = [system.reset(np.random.default_rng(seed))]
    xs += [system.step(u) for u in U]
    return np.array(xs)


@pytest.mark.parametrize("name", ["cartpole", "pendulum"])
def test_determinism(name):
    kw = {"init_std": 0.1, "noise_std": 0.01}
    a, b = make_system(name, **kw), make_system(name, **kw)
    U = np.random.default_rng(5).uniform(-a.u_max, a.u_max, size=(25, a.F))
    Xa = trajectory(a, 7, U)
    np.testing.assert_array_equal(trajectory(b, 7, U), Xa)
    np.testing.assert_array_equal(trajectory(a, 7, U), Xa)  # reuse of an instance
    assert not np.array_equal(trajectory(a, 8, U), Xa)
    # two instances stepped in lockstep do not share state
    ya = [a.reset(np.random.default_rng(7))]
    yb = [b.reset(np.random.default_rng(7))]
    for u in U:
        ya.append(a.step(u))
        yb.append(b.step(u))
    np.testing.assert_array_equal(np.array(ya), Xa)
    np.testing.assert_array_equal(np.array(yb), Xa)


@pytest.mark.parametrize("name", ["cartpole", "pendulum"])
def test_measurement_noise(name):
    """Measured - true ~ N(0, noise_std^2) per dimension; noise off returns the true state."""
    quiet = make_system(name)
    quiet.reset(np.random.default_rng(0))
    assert np.array_equal(quiet.step(quiet.u_max), quiet.true_state)

    D = quiet.D
    noise_std = 0.01 * np.arange(1, D + 1)
    system = make_system(name, noise_std=noise_std)
    rng = np.random.default_rng(6)
    system.reset(rng)
    U = rng.uniform(-system.u_max, system.u_max, size=(4000, system.F))
    E = np.array([system.step(u) - system.true_state for u in U])
    n = len(E)
    # mean within 4 standard errors, std within 4 standard errors (rel. SE 1/sqrt(2n))
    assert np.all(np.abs(E.mean(0)) < 4 * noise_std / np.sqrt(n))
    assert np.all(np.abs(E.std(0) / noise_std - 1) < 4 / np.sqrt(2 * n))


@pytest.mark.parametrize("name", ["cartpole", "pendulum"])
def test_initial_state_distribution(name):
    """x0 ~ N(init_mean, diag(init_std^2)), returned as measured (noise off here)."""
    D = make_system(name).D
    init_mean = np.linspace(-0.5, 0.5, D)
    init_std = 0.1 * np.arange(1, D + 1)
    system = make_system(name, init_mean=init_mean, init_std=init_std)
    rng = np.random.default_rng(9)
    n = 20000
    X0 = np.empty((n, D))
    for k in range(n):
        X0[k] = system.reset(rng)
        assert system.time == 0.0
    np.testing.assert_array_equal(X0[-1], system.true_state)
    assert np.all(np.abs(X0.mean(0) - init_mean) < 4 * init_std / np.sqrt(n))
    assert np.all(np.abs(X0.std(0) / init_std - 1) < 4 / np.sqrt(2 * n))
