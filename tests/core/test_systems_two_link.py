"""Tests of the two-link MuJoCo systems against the MATLAB reference's equations.

Independent dynamics (the equations of the reference's scenarios/*/dynamics_*.m, UCL-SML/
pilco-matlab; Deisenroth 2010, Appendix C; parameters from those files, not read from the
MJCF models), converted to our angle convention
----------------------------------------------------------------------------------------
The reference's angles φ are absolute (each link against the vertical) with φ = 0 upright;
ours are θ = φ + π (θ = 0 hanging down), with the same velocities and the same sign of every
control, so each ODE below evaluates the reference's right-hand side at φ = θ - π.

Double pendulum and pendubot, z = [θ̇1, θ̇2, θ1, θ2], uniform rods m_k, l_k,
I_k = m_k l_k²/12, generalised forces f1 on φ1 and f2 on φ2 (the pendubot: f2 = 0):

    [l1² (m1/4 + m2) + I1      m2 l1 l2 cos(φ1 - φ2) / 2] [φ̈1]   [b_1]
    [m2 l1 l2 cos(φ1 - φ2) / 2       l2² m2 / 4 + I2    ] [φ̈2] = [b_2]
    b_1 = g l1 sin φ1 (m1/2 + m2) - m2 l1 l2 φ̇2² sin(φ1 - φ2) / 2 + f1 - b1 φ̇1
    b_2 = m2 l2 (l1 φ̇1² sin(φ1 - φ2) + g sin φ2) / 2 + f2 - b2 φ̇2

with m1 = m2 = 0.5 kg, l1 = l2 = 0.5 m, b1 = b2 = 0, g = 9.82 m/s².

Cart-double-pendulum, z = [x, ẋ, θ̇1, θ̇2, θ1, θ2], cart m1, rods m2, m3 of lengths l2, l3,
cart friction b, force f (dynamics_cdp.m):

    A [ẍ, φ̈1, φ̈2]^T = r with
    A = [[2 (m1+m2+m3),       -(m2+2m3) l2 cos φ1,  -m3 l3 cos φ2],
         [-(3m2+6m3) cos φ1,  (2m2+6m3) l2,         3 m3 l3 cos(φ1-φ2)],
         [-3 cos φ2,          3 l2 cos(φ1-φ2),      2 l3]]
    r = [2f - 2bẋ - (m2+2m3) l2 φ̇1² sin φ1 - m3 l3 φ̇2² sin φ2,
         (3m2+6m3) g sin φ1 - 3 m3 l3 φ̇2² sin(φ1-φ2),
         3 l2 φ̇1² sin(φ1-φ2) + 3 g sin φ2]

with m1 = m2 = m3 = 0.5 kg, l2 = l3 = 0.6 m, b = 0.1 N/(m/s).
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from core.systems import SCENARIOS, System, make_system

G = 9.82
DP = {"m1": 0.5, "m2": 0.5, "l1": 0.5, "l2": 0.5, "b1": 0.0, "b2": 0.0}
CDP = {"m1": 0.5, "m2": 0.5, "m3": 0.5, "l2": 0.6, "l3": 0.6, "b": 0.1}
NAMES = ["double_pendulum", "pendubot", "cart_double_pendulum"]
#: Physics steps per control period: dt / 10 as the other systems, but dt / 100 for the double
#: pendulum, whose random trials spin the links up to ~20 rad/s where the chaotic motion
#: amplifies RK4's truncation error at dt / 10 to 1e-2..1 over 40 steps (30 sequences: median
#: 5e-2); at dt / 100 the median is 5e-6 and 29 of 30 stay within 1e-3.
SUBSTEPS = {"double_pendulum": 100, "pendubot": 10, "cart_double_pendulum": 10}
N_STEPS = 40
ODE_TOL = 1e-3


def _two_link(z, f1, f2):
    """The reference's dynamics_dp.m right-hand side, at our angles (module docstring)."""
    m1, m2, l1, l2, b1, b2 = (DP[k] for k in ("m1", "m2", "l1", "l2", "b1", "b2"))
    I1, I2 = m1 * l1**2 / 12, m2 * l2**2 / 12
    d1, d2, th1, th2 = z
    p1, p2 = th1 - np.pi, th2 - np.pi  # the reference's angles (0 upright)
    A = np.array(
        [
            [l1**2 * (0.25 * m1 + m2) + I1, 0.5 * m2 * l1 * l2 * np.cos(p1 - p2)],
            [0.5 * m2 * l1 * l2 * np.cos(p1 - p2), l2**2 * 0.25 * m2 + I2],
        ]
    )
    b = np.array(
        [
            G * l1 * np.sin(p1) * (0.5 * m1 + m2)
            - 0.5 * m2 * l1 * l2 * d2**2 * np.sin(p1 - p2)
            + f1
            - b1 * d1,
            0.5 * m2 * l2 * (l1 * d1**2 * np.sin(p1 - p2) + G * np.sin(p2)) + f2 - b2 * d2,
        ]
    )
    dd1, dd2 = np.linalg.solve(A, b)
    return [dd1, dd2, d1, d2]


def double_pendulum_ode(t, z, u):
    return _two_link(z, u[0], u[1])


def pendubot_ode(t, z, u):
    return _two_link(z, u[0], 0.0)


def cart_double_pendulum_ode(t, z, u):
    """The reference's dynamics_cdp.m right-hand side, at our angles (module docstring)."""
    m1, m2, m3, l2, l3, b = (CDP[k] for k in ("m1", "m2", "m3", "l2", "l3", "b"))
    _, dx, d1, d2, th1, th2 = z
    p1, p2 = th1 - np.pi, th2 - np.pi
    f = u[0]
    A = np.array(
        [
            [2 * (m1 + m2 + m3), -(m2 + 2 * m3) * l2 * np.cos(p1), -m3 * l3 * np.cos(p2)],
            [
                -(3 * m2 + 6 * m3) * np.cos(p1),
                (2 * m2 + 6 * m3) * l2,
                3 * m3 * l3 * np.cos(p1 - p2),
            ],
            [-3 * np.cos(p2), 3 * l2 * np.cos(p1 - p2), 2 * l3],
        ]
    )
    rhs = np.array(
        [
            2 * f
            - 2 * b * dx
            - (m2 + 2 * m3) * l2 * d1**2 * np.sin(p1)
            - m3 * l3 * d2**2 * np.sin(p2),
            (3 * m2 + 6 * m3) * G * np.sin(p1) - 3 * m3 * l3 * d2**2 * np.sin(p1 - p2),
            3 * l2 * d1**2 * np.sin(p1 - p2) + 3 * G * np.sin(p2),
        ]
    )
    ddx, dd1, dd2 = np.linalg.solve(A, rhs)
    return [dx, ddx, dd1, dd2, d1, d2]


ODES = {
    "double_pendulum": double_pendulum_ode,
    "pendubot": pendubot_ode,
    "cart_double_pendulum": cart_double_pendulum_ode,
}


def energy(name: str, z: np.ndarray) -> float:
    """Total mechanical energy of the frictionless two-link pendulum (dynamics_dp.m's
    second form), at our angles."""
    m1, m2, l1, l2 = DP["m1"], DP["m2"], DP["l1"], DP["l2"]
    I1, I2 = m1 * l1**2 / 12, m2 * l2**2 / 12
    d1, d2, th1, th2 = z
    p1, p2 = th1 - np.pi, th2 - np.pi
    return (
        m1 * l1**2 * d1**2 / 8
        + I1 * d1**2 / 2
        + m2 / 2 * (l1**2 * d1**2 + l2**2 * d2**2 / 4 + l1 * l2 * d1 * d2 * np.cos(p1 - p2))
        + I2 * d2**2 / 2
        + m1 * G * l1 * np.cos(p1) / 2
        + m2 * G * (l1 * np.cos(p1) + l2 * np.cos(p2) / 2)
    )


def random_state(name: str, rng: np.random.Generator) -> np.ndarray:
    """A random state anywhere on the circles (upright included), moderate velocities."""
    angles = rng.uniform(-np.pi, np.pi, size=2)
    rates = rng.normal(0.0, 2.0, size=2)
    if name == "cart_double_pendulum":
        return np.concatenate([[rng.normal(0, 0.5), rng.normal(0, 1.0)], rates, angles])
    return np.concatenate([rates, angles])


def solve_ode(name: str, z: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """The ODE over one control period with u held, by DOP853 at rtol = atol = 1e-12."""
    sol = solve_ivp(ODES[name], (0.0, dt), z, method="DOP853", rtol=1e-12, atol=1e-12, args=(u,))
    return sol.y[:, -1]


def rk4_ode(name: str, z: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """The ODE over one control period with u held, by classical RK4 at h = dt / SUBSTEPS."""
    n = SUBSTEPS[name]
    f, h = ODES[name], dt / n
    z = np.asarray(z, dtype=np.float64)
    for _ in range(n):
        k1 = np.array(f(0.0, z, u))
        k2 = np.array(f(0.0, z + 0.5 * h * k1, u))
        k3 = np.array(f(0.0, z + 0.5 * h * k2, u))
        k4 = np.array(f(0.0, z + h * k3, u))
        z = z + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return z


def initial_state(name: str, rng: np.random.Generator) -> np.ndarray:
    """A draw near the hanging rest state (the scenarios' start), std 0.1 per state."""
    return rng.normal(0.0, 0.1, size=make_system(name).D)


def trajectory_deviation(name: str, seed: int, *, start: str, reference) -> float:
    """Max |MuJoCo - reference| over N_STEPS steps of random held controls, noise off.

    The reference integrates the ODE on its own from z0 (never re-synchronised).
    """
    rng = np.random.default_rng(seed)
    system = make_system(name)
    system.reset(np.random.default_rng(seed + 1000))
    z = initial_state(name, rng) if start == "initial" else random_state(name, rng)
    system.set_state(z)
    U = rng.uniform(-system.u_max, system.u_max, size=(N_STEPS, system.F))
    dev = 0.0
    for u in U:
        x = system.step(u)
        z = reference(name, z, u, system.dt)
        dev = max(dev, float(np.max(np.abs(x - z))))
    return dev


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("name", NAMES)
def test_matches_reference_ode(name, seed):
    """40 steps of random controls from near the start against solve_ivp: max dev <= 1e-3."""
    assert trajectory_deviation(name, seed, start="initial", reference=solve_ode) <= ODE_TOL


@pytest.mark.parametrize("name", NAMES)
def test_one_step_matches_reference_ode_anywhere(name):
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
        dev = max(dev, float(np.max(np.abs(x - solve_ode(name, z, u, system.dt)))))
    assert dev <= ODE_TOL


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("name", NAMES)
def test_equals_rk4_of_reference_ode(name, seed):
    """MuJoCo's RK4 (relative hinges) is classical RK4 of the reference's ODE (absolute
    angles) at its physics step: RK4 commutes with the linear change of coordinates, so only
    round-off remains over 40 steps from random states anywhere."""
    assert trajectory_deviation(name, seed, start="anywhere", reference=rk4_ode) <= 1e-7


@pytest.mark.parametrize("name", ["double_pendulum", "pendubot"])
def test_frictionless_energy_is_conserved(name):
    """With no control and no friction the reference's energy stays constant (RK4 error)."""
    rng = np.random.default_rng(11)
    system = make_system(name)
    system.reset(rng)
    z = random_state(name, rng)
    system.set_state(z)
    e0 = energy(name, z)
    for _ in range(N_STEPS):
        x = system.step(np.zeros(system.F))
        assert abs(energy(name, x) - e0) < 1e-4 * max(1.0, abs(e0))


def test_ode_comparison_can_fail():
    """A 1 % heavier outer link, a swapped control or physical joint torques are detected."""
    saved = dict(DP)
    try:
        DP["m2"] = 0.505
        dev = trajectory_deviation("double_pendulum", 0, start="initial", reference=solve_ode)
        assert dev > ODE_TOL
    finally:
        DP.update(saved)
    saved = dict(CDP)
    try:
        CDP["l3"] = 0.606
        dev = trajectory_deviation("cart_double_pendulum", 0, start="initial", reference=solve_ode)
        assert dev > ODE_TOL
    finally:
        CDP.update(saved)
    # torque2 as a plain elbow motor (joint torque u2 at the elbow only) is not the reference's
    # generalised force on theta2: the difference shows
    ODES["double_pendulum"] = lambda t, z, u: _two_link(z, u[0] - u[1], u[1])
    try:
        dev = trajectory_deviation("double_pendulum", 0, start="initial", reference=solve_ode)
        assert dev > ODE_TOL
    finally:
        ODES["double_pendulum"] = double_pendulum_ode


# ----------------------------------------------------------------------------- conventions
def pilco_tip(name: str, x: np.ndarray) -> np.ndarray:
    """The outer tip (x + l1 sin θ1 + l2 sin θ2, 0, -l1 cos θ1 - l2 cos θ2)."""
    l1, l2 = (CDP["l2"], CDP["l3"]) if name == "cart_double_pendulum" else (DP["l1"], DP["l2"])
    th1, th2 = x[-2], x[-1]
    cart = x[0] if name == "cart_double_pendulum" else 0.0
    return np.array(
        [cart + l1 * np.sin(th1) + l2 * np.sin(th2), 0.0, -l1 * np.cos(th1) - l2 * np.cos(th2)]
    )


@pytest.mark.parametrize("name", NAMES)
def test_tip_site_and_absolute_angles(name):
    rng = np.random.default_rng(3)
    system = make_system(name)
    system.reset(rng)
    for _ in range(20):
        x = random_state(name, rng)
        system.set_state(x)
        np.testing.assert_allclose(system.true_state, x, rtol=0, atol=1e-14)
        np.testing.assert_allclose(system.tip_position(), pilco_tip(name, x), atol=1e-12)
        system.step(rng.uniform(-system.u_max, system.u_max))
        np.testing.assert_allclose(
            system.tip_position(), pilco_tip(name, system.true_state), atol=1e-12
        )
    # both links upright: the tip is at l1 + l2 straight above the pivot
    x = np.zeros(system.D)
    x[list(system.angle_indices)] = np.pi
    system.set_state(x)
    np.testing.assert_allclose(system.tip_position(), [0, 0, sum(system.link_lengths)], atol=1e-12)


def test_names_and_bounds():
    dp = make_system("double_pendulum")
    assert isinstance(dp, System)
    assert dp.state_names == ("theta1_dot", "theta2_dot", "theta1", "theta2")
    assert dp.control_names == ("torque1", "torque2")
    assert dp.angle_indices == (2, 3)
    np.testing.assert_array_equal(dp.u_max, [2.0, 2.0])
    assert dp.dt == pytest.approx(0.1, abs=1e-15) and dp.n_substeps == 100
    assert dp.link_lengths == pytest.approx((0.5, 0.5), abs=1e-12) and dp.pole_length is None

    pb = make_system("pendubot")
    assert pb.state_names == dp.state_names
    assert pb.control_names == ("torque",)
    assert pb.angle_indices == (2, 3)
    np.testing.assert_array_equal(pb.u_max, [3.5])
    assert pb.dt == pytest.approx(0.05, abs=1e-15) and pb.n_substeps == 10
    assert pb.link_lengths == pytest.approx((0.5, 0.5), abs=1e-12)

    cdp = make_system("cart_double_pendulum")
    assert cdp.state_names == ("x", "x_dot", "theta1_dot", "theta2_dot", "theta1", "theta2")
    assert cdp.control_names == ("force",)
    assert cdp.angle_indices == (4, 5)
    np.testing.assert_array_equal(cdp.u_max, [20.0])
    assert cdp.dt == pytest.approx(0.05, abs=1e-15) and cdp.n_substeps == 10
    assert cdp.link_lengths == pytest.approx((0.6, 0.6), abs=1e-12)

    for name in NAMES:
        spec = SCENARIOS[name]
        assert spec.name == name
        m = make_system(name).model
        for n in ("link1", "link2"):
            assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) >= 0
        np.testing.assert_array_equal(m.actuator_ctrllimited, 1)
        np.testing.assert_array_equal(m.actuator_gear[:, 0], 1.0)


@pytest.mark.parametrize("name", NAMES)
def test_physics_settings(name):
    """RK4 at dt/SUBSTEPS, contacts off, massless geoms, explicit rod inertia, damping."""
    system = make_system(name)
    m = system.model
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert m.opt.timestep == pytest.approx(system.dt / SUBSTEPS[name], rel=1e-12)
    assert system.n_substeps == SUBSTEPS[name]
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    np.testing.assert_array_equal(m.geom_contype, 0)
    np.testing.assert_array_equal(m.geom_conaffinity, 0)
    mass, l = (CDP["m2"], CDP["l2"]) if name == "cart_double_pendulum" else (DP["m1"], DP["l1"])
    for body in ("link1", "link2"):
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
        assert m.body_mass[b] == pytest.approx(mass, rel=1e-12)
        np.testing.assert_allclose(m.body_ipos[b], [0, 0, -l / 2], atol=1e-15)
        assert m.body_inertia[b][1] == pytest.approx(mass * l**2 / 12, rel=1e-12)
    hinges = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    assert len(hinges) == 2
    np.testing.assert_array_equal(m.dof_damping[m.jnt_dofadr[hinges]], 0.0)
    if name == "cart_double_pendulum":
        cart = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "cart")
        slider = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "cart_slider")
        assert m.body_mass[cart] == pytest.approx(CDP["m1"], rel=1e-12)
        assert m.dof_damping[m.jnt_dofadr[slider]] == pytest.approx(CDP["b"], rel=1e-12)


@pytest.mark.parametrize("name", NAMES)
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
    if system.F == 2:  # each control is clipped to its own bound
        system.set_state(x0)
        a = system.step(np.array([system.u_max[0], 0.3]))
        system.set_state(x0)
        b = system.step(np.array([9.0 * system.u_max[0], 0.3]))
        np.testing.assert_array_equal(a, b)


# ----------------------------------------------------------------------------- randomness
def trajectory(system, seed: int, U: np.ndarray) -> np.ndarray:
    xs = [system.reset(np.random.default_rng(seed))]
    xs += [system.step(u) for u in U]
    return np.array(xs)


@pytest.mark.parametrize("name", NAMES)
def test_determinism(name):
    kw = {"init_std": 0.1, "noise_std": 0.01}
    a, b = make_system(name, **kw), make_system(name, **kw)
    U = np.random.default_rng(5).uniform(-a.u_max, a.u_max, size=(25, a.F))
    Xa = trajectory(a, 7, U)
    np.testing.assert_array_equal(trajectory(b, 7, U), Xa)
    np.testing.assert_array_equal(trajectory(a, 7, U), Xa)
    assert not np.array_equal(trajectory(a, 8, U), Xa)
    ya = [a.reset(np.random.default_rng(7))]
    yb = [b.reset(np.random.default_rng(7))]
    for u in U:
        ya.append(a.step(u))
        yb.append(b.step(u))
    np.testing.assert_array_equal(np.array(ya), Xa)
    np.testing.assert_array_equal(np.array(yb), Xa)


# ----------------------------------------------------------------------------- state slots
def test_summed_slots_must_be_invertible():
    """A state that does not determine every qpos / qvel exactly once is refused."""
    from core.systems import MujocoSystem, ScenarioSpec, StateSlot

    base = SCENARIOS["double_pendulum"]
    bad = (
        StateSlot("theta1_dot", "shoulder", "qvel"),
        StateSlot("theta2_dot", ("shoulder", "elbow"), "qvel"),
        StateSlot("theta1", ("shoulder", "elbow"), "qpos"),  # both angles the same sum
        StateSlot("theta2", ("shoulder", "elbow"), "qpos"),
    )
    spec = ScenarioSpec(
        name="broken",
        xml=base.xml,
        state=bad,
        control_names=base.control_names,
        angle_indices=base.angle_indices,
        dt=base.dt,
    )
    with pytest.raises(ValueError, match="must determine every qpos exactly once"):
        MujocoSystem(spec)
    missing = ScenarioSpec(
        name="short",
        xml=base.xml,
        state=base.state[:3],
        control_names=base.control_names,
        angle_indices=(2,),
        dt=base.dt,
    )
    with pytest.raises(ValueError, match="must determine every qpos exactly once"):
        MujocoSystem(missing)


def test_link_lengths_of_the_one_pole_systems():
    assert make_system("cartpole").link_lengths == pytest.approx((0.5,), abs=1e-12)
    assert make_system("pendulum").link_lengths == pytest.approx((1.0,), abs=1e-12)
    assert make_system("pendulum").pole_length == pytest.approx(1.0, abs=1e-12)
