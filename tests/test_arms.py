"""More arms (issue 6): the 3-link arms and the example-robot-data double pendulum.

* the planar chains' M(q), G(q), C(q, q') q' against an independent hand derivation
  (CoM positions, their analytic Jacobians and Jacobian derivatives, the Christoffel symbols);
* the example-robot-data arm: energy conservation along an undamped, unforced rollout and M > 0 along it;
* every new config end to end through the CLI on a short horizon, with the shapes of the result file;
* m = 2: the law's algebra along a real rollout (the general m x m path of the simulator) and the
  implemented closed loop's Jacobian (ilcrun.analysis.stability) against finite differences.
"""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest
from conftest import PAPER, ROOT, closed_form_two_link
from reference import acceleration_crba, drift_and_input_matrix, feedback_input, lie_derivatives  # noqa: F401
from reference import core_rollout as rollout
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import gain_matrices, load_config
from ilcrun.experiment.adapters import arm_from_config, linear_output_from_config
from ilcrun.experiment.experiment import Experiment
from ilcrun.law.mixed import MixedILCLaw, QFilter
from ilcrun.model.arm import ArmModel, example_robot_data_dir
from ilcrun.model.outputs import LinearOutput
from ilcrun.reference.min_jerk import min_jerk
from ilcrun.results.readers import read_result

G0 = 9.81
DP_URDF = "double_pendulum_description/urdf/double_pendulum_simple.urdf"

# link parameters of the planar chains: masses m, inertias J about the CoM, joint-to-joint lengths l,
# joint-to-CoM distances a (the last link's l is irrelevant for the dynamics)
THREE_LINK = dict(m=[0.55] * 3, J=[0.01] * 3, l=[0.089] * 3, a=[0.085] * 3)
TWO_LINK = dict(m=[PAPER["m"]] * 2, J=[PAPER["J"]] * 2, l=[PAPER["l"]] * 2, a=[PAPER["a"]] * 2)
# double_pendulum_simple.urdf read by hand: joints about +x, links along +z at q = 0, joint2 0.1 m above joint1
# (its x offset lies on the joint axis and does not matter), CoMs 0.05 m and 0.1 m from their joints,
# ixx = 0.000177083 and 0.001015625 kg m^2 about the CoM. With gravity (0, 0, +g) this is the same chain
# as ours, hanging from its base (z = a cos(theta) is the depth below the base along gravity).
DOUBLE_PENDULUM = dict(m=[0.2, 0.3], J=[0.000177083, 0.001015625], l=[0.1, 0.2], a=[0.05, 0.1])

rng = np.random.default_rng(6)


# --------------------------------------------------------------------------- independent derivation
def planar_chain(q, dq, p, g=G0):
    """Hand derivation for a planar serial chain of revolute joints, zero angle hanging along gravity.

    Absolute angle of link i: th_i = q_1 + ... + q_i. In the plane (horizontal x, vertical z up), with the
    unit vector d(th) = (-sin th, -cos th) along link i (a rotation about +y of the downward -z axis):
        joint i+1:  p_{i+1} = p_i + l_i d(th_i),      CoM i:  c_i = p_i + a_i d(th_i)
        Jv_i[:, k] = dc_i/dq_k = sum_{s=k}^{i-1} l_s d'(th_s) + a_i d'(th_i)        (k <= i, else 0)
        dJv_i[:, k]/dq_j = sum_{s=max(j,k)}^{i-1} l_s d''(th_s) + a_i d''(th_i)     (j, k <= i, else 0)
        Jw_i = [1 .. 1 (i times), 0 ..]
    with d' = (-cos, sin), d'' = (sin, cos). Then
        M = sum_i m_i Jv_i^T Jv_i + J_i Jw_i^T Jw_i,     G = -sum_i m_i Jv_i^T (0, -g),
        (C q')_k = sum_{ij} (dM_kj/dq_i - 1/2 dM_ij/dq_k) q'_i q'_j    (Christoffel symbols of the first kind),
        V = sum_i m_i g z(c_i),  T = 1/2 q'^T M q'.
    Returns M, C q', G, T, V.
    """
    q = np.asarray(q, float)
    dq = np.asarray(dq, float)
    n = len(q)
    m, J, l, a = (np.asarray(p[k], float) for k in ("m", "J", "l", "a"))
    th = np.cumsum(q)
    d1 = np.stack([-np.cos(th), np.sin(th)], axis=1)    # d'(th_i)
    d2 = np.stack([np.sin(th), np.cos(th)], axis=1)     # d''(th_i)
    M = np.zeros((n, n))
    dM = np.zeros((n, n, n))  # dM[j] = dM/dq_j
    G = np.zeros(n)
    V = 0.0
    for i in range(n):
        Jv = np.zeros((2, n))
        dJv = np.zeros((n, 2, n))
        for k in range(i + 1):
            Jv[:, k] = sum(l[s] * d1[s] for s in range(k, i)) + a[i] * d1[i]
            for j in range(i + 1):
                dJv[j][:, k] = sum(l[s] * d2[s] for s in range(max(j, k), i)) + a[i] * d2[i]
        Jw = np.zeros((1, n))
        Jw[0, : i + 1] = 1.0
        M += m[i] * Jv.T @ Jv + J[i] * Jw.T @ Jw
        for j in range(n):
            dM[j] += m[i] * (dJv[j].T @ Jv + Jv.T @ dJv[j])
        G += -m[i] * Jv.T @ np.array([0.0, -g])
        z_c = -sum(l[s] * np.cos(th[s]) for s in range(i)) - a[i] * np.cos(th[i])
        V += m[i] * g * z_c
    Cdq = np.einsum("ikj,i,j->k", dM, dq, dq) - 0.5 * np.einsum("kij,i,j->k", dM, dq, dq)
    return M, Cdq, G, 0.5 * dq @ M @ dq, V


def _three_link(actuated=("shoulder",), K=(0.5, 3.0, 1.5), H=(0.1, 0.1, 0.1)):
    return ArmModel((ROOT / "robots" / "three_link.urdf").read_text(), list(actuated), list(K), list(H))


def _double_pendulum(H=(0.05, 0.05)):
    text = (example_robot_data_dir() / DP_URDF).read_text()
    return ArmModel(text, ["joint1"], [0.5, 0.5], list(H), gravity=(0, 0, G0))


STATES3 = [(rng.uniform(-3, 3, 3), rng.uniform(-5, 5, 3)) for _ in range(12)]
STATES2 = [(rng.uniform(-3, 3, 2), rng.uniform(-5, 5, 2)) for _ in range(6)]


def test_hand_derivation_reproduces_the_two_link_closed_form():
    """The general chain derivation agrees with conftest's closed-form 2-link (a check of the checker)."""
    for q, dq in STATES2:
        M, Cdq, G, _, _ = planar_chain(q, dq, TWO_LINK)
        M2, Cdq2, G2 = closed_form_two_link(q, dq)
        np.testing.assert_allclose(M, M2, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(Cdq, Cdq2, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(G, G2, rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("q,dq", STATES3)
def test_three_link_matches_hand_derivation(q, dq):
    arm = _three_link()
    M, Cdq, G, T, V = planar_chain(q, dq, THREE_LINK)
    np.testing.assert_allclose(arm.mass_matrix(q), M, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(arm.gravity_torque(q), G, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(arm.bias(q, dq), Cdq + G, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(arm.kinetic_energy(q, dq), T, rtol=1e-12)
    spring = 0.5 * q @ (arm.K * q)
    np.testing.assert_allclose(arm.potential_energy(q) - spring, V, rtol=1e-12, atol=1e-12)
    # equation (1) with springs, dampers and the shoulder input
    u = rng.normal(size=1)
    rhs = np.array([u[0], 0.0, 0.0]) - Cdq - G - arm.H * dq - arm.K * q
    np.testing.assert_allclose(arm.acceleration(q, dq, u), np.linalg.solve(M, rhs), rtol=1e-10, atol=1e-10)


def test_three_link_structure():
    arm = _three_link()
    assert arm.joint_names == ["shoulder", "elbow", "wrist"] and arm.n == 3 and arm.model.nq == 3
    np.testing.assert_array_equal(arm.S, [[1.0], [0.0], [0.0]])
    assert arm.passive_idx.tolist() == [1, 2]
    np.testing.assert_allclose(arm.acceleration(np.zeros(3), np.zeros(3), np.zeros(1)), 0.0, atol=1e-15)  # q = 0 rest
    arm2 = _three_link(("shoulder", "elbow"))
    np.testing.assert_array_equal(arm2.S, [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    assert arm2.passive_idx.tolist() == [2]


@pytest.mark.parametrize("q,dq", STATES2)
def test_double_pendulum_matches_hand_derivation(q, dq):
    """The example-robot-data URDF read by hand (see DOUBLE_PENDULUM) gives the same M, G, C q'."""
    arm = _double_pendulum()
    M, Cdq, G, _, _ = planar_chain(q, dq, DOUBLE_PENDULUM)
    np.testing.assert_allclose(arm.mass_matrix(q), M, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(arm.gravity_torque(q), G, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(arm.bias(q, dq), Cdq + G, rtol=1e-10, atol=1e-11)


def test_double_pendulum_joints_and_continuous_variant_rejected():
    d = example_robot_data_dir() / "double_pendulum_description" / "urdf"
    arm = _double_pendulum()
    assert arm.joint_names == ["joint1", "joint2"] and arm.model.nq == arm.model.nv == 2
    # with gravity along +z the links hang at q = 0: the origin is a rest position
    np.testing.assert_allclose(arm.acceleration(np.zeros(2), np.zeros(2), np.zeros(1)), 0.0, atol=1e-14)
    from ilcrun.errors import ModelError

    with pytest.raises(ModelError, match="continuous"):
        ArmModel((d / "double_pendulum_continuous.urdf").read_text(), ["joint1"], [0.5], [0.05])


def _free_law(m=1):
    return MixedILCLaw(ups_fb=gain_matrices([1, 1, 1], m, 2, "fb"), ups_ff=gain_matrices([0, 0, 1], m, 2, "ff"),
                       epsilon=0.5, feedback=False)


def _energy_drift(arm, q0, dt, T=2.0):
    out = LinearOutput(np.ones((1, arm.n)))
    N = int(round(T / dt)) + 1
    ro = rollout(arm, arm, out, _free_law(), np.zeros((N, 1, 3)), np.zeros((N, 1)), q0, dt)
    E = np.array([arm.energy(q, v) for q, v in zip(ro.q, ro.dq)])
    return ro, E, float(np.abs(E - E[0]).max() / np.abs(E).max())


def test_double_pendulum_energy_conserved_and_mass_matrix_positive_along_rollout():
    """H = 0, u = 0: the energy is constant up to the RK4 error, which falls at (at least) 4th order in dt.

    The light double pendulum swings at up to ~60 rad/s from this start, hence the small steps."""
    arm = _double_pendulum(H=(0.0, 0.0))
    q0 = np.array([1.2, -0.9])
    ro, E, drift = _energy_drift(arm, q0, 2.5e-4)
    assert not ro.diverged and np.ptp(ro.q[:, 0]) > 0.5 and np.ptp(ro.q[:, 1]) > 0.5  # it really swung
    assert drift < 5e-8
    _, _, drift_coarse = _energy_drift(arm, q0, 5e-4)
    assert drift_coarse / drift > 12  # 2^4 = 16: the drift is integration error, not a modelling error
    for q in ro.q[::200]:
        M = arm.mass_matrix(q)
        assert np.array_equal(M, M.T)
        assert np.linalg.eigvalsh(M).min() > 0
    # with the config's dampers the energy decays monotonically
    arm_d = _double_pendulum()
    _, E_d, _ = _energy_drift(arm_d, q0, 5e-4)
    assert E_d[-1] < E_d[0] - 1e-3 and np.all(np.diff(E_d) <= 1e-12)


def test_three_link_energy_conserved_without_damping():
    arm = _three_link(H=(0.0, 0.0, 0.0))
    ro, E, drift = _energy_drift(arm, np.array([1.0, -0.6, 0.8]), 5e-4)
    assert np.ptp(ro.q[:, 2]) > 0.5 and drift < 1e-8


# --------------------------------------------------------------------------- configs end to end
runner = CliRunner()
CONFIGS = {"three_link": (3, 1), "three_link_two_motors": (3, 2), "double_pendulum": (2, 1)}
SHORT = ["--set", "horizon=1.0", "--set", "dt=0.005", "--set", "iterations=2", "--set", "reference.tf=0.8"]


# the fast slice of the new arms end to end: two motors on three links (n = 3, m = 2, the general path)
ARMS_FAST = {"three_link_two_motors"}
ARMS_PARAMS = [pytest.param(n, marks=() if n in ARMS_FAST else pytest.mark.slow) for n in sorted(CONFIGS)]


@pytest.mark.parametrize("name", ARMS_PARAMS)
def test_config_runs_end_to_end_on_a_short_horizon(tmp_path, name):
    n, m = CONFIGS[name]
    out = tmp_path / f"{name}.h5"
    r = runner.invoke(app, ["run", str(ROOT / "configs" / f"{name}.yaml"), "-o", str(out), "-q"] + SHORT)
    assert r.exit_code == 0, r.output
    data = read_result(out)
    assert data["attrs"]["status"] == "complete", data["attrs"]["message"]
    N = 201
    assert len(data["iterations"]) == 2 and data["evaluation"] is not None
    for ro in data["iterations"] + [data["evaluation"]]:
        assert ro["q"].shape == (N, n) and ro["dq"].shape == (N, n) and ro["ddq"].shape == (N, n)
        assert ro["u"].shape == (N, m) and ro["u_ff"].shape == (N, m) and ro["u_fb"].shape == (N, m)
        assert ro["y"].shape == (N, m, 3) and ro["e"].shape == (N, m) and ro["D"].shape == (N, m, m)
        assert np.all(np.isfinite(ro["q"]))
    assert data["model"]["S"].shape == (n, m) and data["model"]["C"].shape == (m, n)
    assert data["model"]["K"].shape == (n,)
    assert data["reference"]["y_d"].shape == (N, m, 3)
    assert data["stability"] is not None and data["stability"]["q_eq"].shape == (n,)
    assert data["stability"]["u_eq"].shape == (m,)


@pytest.mark.parametrize("name", ARMS_PARAMS)
def test_certify_command_on_new_arms(name):
    """`ilcrun certify` (stability report and lifted map about trial 0) works for n = 3 and m = 2."""
    r = runner.invoke(app, ["certify", str(ROOT / "configs" / f"{name}.yaml")] + SHORT)
    assert r.exit_code in (0, 1), r.output
    assert "verdict:" in r.output and "stable" in r.output
    assert (r.exit_code == 0) == ("verdict: converges" in r.output)


def test_configs_load_full_length():
    """The shipped (full-length) configs validate and build; the decoupling matrix is invertible at q = 0."""
    for name, (n, m) in CONFIGS.items():
        loaded = load_config(ROOT / "configs" / f"{name}.yaml", [])
        arm = arm_from_config(loaded.config.robot, loaded.base_dir)
        out = linear_output_from_config(loaded.config.output, arm.n, arm.m)
        assert (arm.n, arm.m) == (n, m)
        _, B = drift_and_input_matrix(arm, np.zeros(n), np.zeros(n))
        assert abs(np.linalg.det((out.C @ B))) > 1e-3


# final RMS after the 10 trials of each shipped config (the claims in the configs' header comments)
FULL_RMS = {"three_link": (0.0117, 0.0025), "three_link_two_motors": (0.018, 0.0049), "double_pendulum": (0.0149, 0.0034)}


# full-length configs are the slow tier; the fast slice: the double pendulum (the shortest)
@pytest.mark.parametrize("name", [pytest.param(n, marks=() if n == "double_pendulum" else pytest.mark.slow)
                                  for n in sorted(FULL_RMS)])
def test_shipped_config_learns_monotonically(name):
    """The full-length configs (library run, no analysis): complete, the RMS falls in every trial to the value the
    config's comment states."""
    exp = Experiment(load_config(ROOT / "configs" / f"{name}.yaml", []))
    res = exp.run()
    assert res.status == "complete", res.message
    rms = res.rms
    first, last = FULL_RMS[name]
    assert len(rms) == 10 and np.all(np.diff(rms) < 0)
    assert rms[0] == pytest.approx(first, rel=0.03) and rms[-1] == pytest.approx(last, rel=0.03)
    assert exp.law.scale_fb < 0  # the kappa rule took a negative feedback scale on every new arm


# --------------------------------------------------------------------------- m = 2: the general path
C2 = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 1.0]])


def _law2(scale_fb, **kw):
    # full (non-diagonal) gain matrices so that nothing of the m x m algebra is trivially diagonal
    args = dict(
        ups_fb=gain_matrices([[[40, 5], [-3, 30]], [[15, 1], [0, 12]], [[1.0, 0.2], [-0.1, 0.8]]], 2, 2, "fb"),
        ups_ff=gain_matrices([0, 0, [[1.0, 0.1], [0.0, 0.9]]], 2, 2, "ff"),
        epsilon=0.4, scale_fb=scale_fb)
    args.update(kw)
    return MixedILCLaw(**args)


@pytest.mark.parametrize("scale", [-0.15, 0.1])
def test_two_motor_resolved_feedback_satisfies_law_4(scale):
    """u_fb = Lfb(D) e_fb with e_fb from the y'' that u produced, for m = 2 (the simulator's general path)."""
    arm = _three_link(("shoulder", "elbow"))
    out = LinearOutput(C2)
    law = _law2(scale)
    dt = 2e-3
    t = np.arange(0, 0.6 + dt / 2, dt)
    y_d = min_jerk(t, [0.0, 0.0], [np.pi / 4, np.pi / 2], 1.0)
    w = np.column_stack([1.5 * np.sin(2 * t), 0.8 + 0.5 * np.cos(3 * t)])
    ro = rollout(arm, arm, out, law, y_d, w, np.zeros(3), dt)
    assert not ro.diverged and ro.D.shape == (len(t), 2, 2)
    assert np.abs(ro.u_fb).max() > 1e-2  # the feedback really acts
    for k in range(0, len(t), 23):
        np.testing.assert_allclose(ro.u[k], w[k] + law.L_fb(ro.D[k]) @ ro.e_fb[k], rtol=1e-11, atol=1e-11)
        # the recorded y'' is the plant's acceleration under u, D is C M^-1 S
        acc = arm.acceleration(ro.q[k], ro.dq[k], ro.u[k])
        np.testing.assert_allclose(ro.y[k, :, 2], C2 @ acc, atol=1e-10)
        np.testing.assert_allclose(ro.D[k], C2 @ np.linalg.solve(arm.mass_matrix(ro.q[k]), arm.S), rtol=1e-10, atol=1e-10)
        # Lfb Ups_r D = Gamma Ups_r: the loop gain of (6) is constant
        np.testing.assert_allclose(law.L_fb(ro.D[k]) @ law.ups_fb[2] @ ro.D[k], scale * law.ups_fb[2], atol=1e-12)
    # the same input from the law's own general solve
    k = 77
    a0, B = drift_and_input_matrix(arm, ro.q[k], ro.dq[k])
    lie = lie_derivatives(out.C, ro.q[k], ro.dq[k], a0)
    np.testing.assert_allclose(feedback_input(law, w[k], (out.C @ B), lie, y_d[k]), ro.u[k], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ro.u_ff + ro.u_fb, ro.u, atol=1e-14)


def test_two_motor_learning_update_is_equation_4():
    law = _law2(-0.1)
    N = 7
    u = rng.normal(size=(N, 2))
    e = rng.normal(size=(N, 2))
    D = rng.normal(size=(N, 2, 2)) + 3 * np.eye(2)
    w_next = law.next_feedforward(u, np.zeros_like(u), e, D)
    for k in range(N):
        Lff = 0.4 * np.linalg.inv(D[k]) @ np.linalg.inv(law.ups_ff[2])
        np.testing.assert_allclose(w_next[k], u[k] + Lff @ e[k], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("loop", ["model", "previous_step"])
def test_two_motor_core_step_jacobian_matches_the_reference_step(loop):
    """The core's step Jacobian (ClosedLoop.jacobians) for m = 2 against central differences of the independent
    reference twin's step (tests/reference.py)."""
    from reference import reference_step

    from ilcrun.loop.closed_loop import ClosedLoop
    from ilcrun.loop.lanes import Lane

    arm = _three_link(("shoulder", "elbow"))
    out = LinearOutput(C2)
    law = dataclasses.replace(_law2(-0.12), loop=loop)
    n, dt = 3, 2e-3
    yd = np.array([[0.6, 0.1, -0.2], [1.0, 0.3, 0.1]])
    delayed = loop == "previous_step"

    def step(z):
        y2p = z[6:8] if delayed else np.zeros(2)
        qn, vn, u, y2, _, _ = reference_step(arm, arm, out, law, z[:n], z[n:2 * n], z[-2:], yd, y2p, dt)
        return np.concatenate([qn, vn] + ([y2] if delayed else []) + [u])

    z0 = np.array([0.5, 0.7, -0.3, 0.3, -0.2, 0.4] + ([1.5, -2.0] if delayed else []) + [2.0, 3.5])
    loop_ = ClosedLoop([Lane(arm, arm, out, law, yd[None], np.zeros(n), dt)])
    d = loop_.state_dim()
    jac = loop_.jacobians(z0[None, :6], z0[None, 6:8] if delayed else np.zeros((1, 2)), z0[None, -2:], loop_.c[0])
    h = 1e-6
    ref = np.column_stack([(step(z0 + h * e) - step(z0 - h * e)) / (2 * h) for e in np.eye(len(z0))])
    np.testing.assert_allclose(jac["s"][0][0], step(z0)[:d], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(jac["s"][1][0], ref[:d], rtol=1e-6, atol=1e-6 * np.abs(ref[:d]).max())
    np.testing.assert_allclose(jac["u"][1][0], ref[d:], rtol=1e-6, atol=1e-6 * np.abs(ref[d:]).max())


# the fast slice: no Q-filter (the Q-filtered trial map of m = 1 is in test_stability's fast tier)
@pytest.mark.parametrize("qfilter", [None] + [pytest.param(QFilter(2, 8.0, a), marks=pytest.mark.slow)
                                             for a in ("increment", "input")])
def test_two_motor_trial_map_matches_finite_differences_of_the_trial_map(qfilter):
    """The certificate's trial map for m = 2 on the trial's own grid (every sample, dense by applying it to the unit
    vectors) against central differences of the real trial-to-trial map w_j -> w_{j+1} (optionally Q-filtered),
    and its adjoint against the transpose."""
    from ilcrun.loop.closed_loop import ClosedLoop
    from ilcrun.loop.lanes import Lane
    from ilcrun.loop.tangent import TrialMap

    arm = _three_link(("shoulder", "elbow"))
    out = LinearOutput(C2)
    dt = 4e-3
    law = _law2(-0.12, dt=dt, qfilter=qfilter)
    t = np.arange(0, 0.2 + dt / 2, dt)
    N = len(t)
    y_d = min_jerk(t, [0.0, 0.0], [np.pi / 4, np.pi / 2], 1.0)
    w = np.column_stack([1.5 * np.sin(2 * t), 0.8 + 0.5 * np.cos(3 * t)])
    lane = Lane(arm, arm, out, law, y_d, np.zeros(3), dt)
    exp = types.SimpleNamespace(law=law, dt=dt, closed_loop=lambda: ClosedLoop([lane]))

    def trial(w):
        ro = rollout(arm, arm, out, law, y_d, w, np.zeros(3), dt)
        return ro, law.next_feedforward(ro.u, w, ro.e, ro.D)

    ro, _ = trial(w)
    tm = TrialMap(exp, ro, w)
    E = np.eye(2 * N).reshape(2 * N, N, 2).transpose(1, 2, 0)        # (N, m, 2N) unit vectors
    T = tm.apply(E).reshape(2 * N, 2 * N)
    h = 1e-6
    T_fd = np.zeros_like(T)
    for b in range(N):
        for i in range(2):
            wp, wm = w.copy(), w.copy()
            wp[b, i] += h
            wm[b, i] -= h
            T_fd[:, 2 * b + i] = ((trial(wp)[1] - trial(wm)[1]) / (2 * h)).ravel()
    assert np.linalg.norm(T - T_fd) / np.linalg.norm(T_fd) < 1e-6
    TT = tm.apply_T(E).reshape(2 * N, 2 * N)
    np.testing.assert_allclose(TT, T.T, atol=1e-10 * np.abs(T).max())
