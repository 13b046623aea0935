"""Rollouts: energy, the law's algebra along a real trajectory, divergence and the relative-degree check."""

import numpy as np
import pytest
from conftest import ROOT, short_raw
from reference import acceleration_crba, drift_and_input_matrix, feedback_input, lie_derivatives  # noqa: F401
from reference import core_rollout as rollout

from ilcrun.config import config_from_dict, gain_matrices
from ilcrun.errors import RelativeDegreeError
from ilcrun.experiment.experiment import Experiment
from ilcrun.law.mixed import MixedILCLaw
from ilcrun.loop.rollout import Disturbance
from ilcrun.model.arm import ArmModel
from ilcrun.model.outputs import LinearOutput
from ilcrun.reference.min_jerk import min_jerk


def _law(**kw):
    args = dict(ups_fb=gain_matrices([20, 10, 1], 1, 2, "fb"), ups_ff=gain_matrices([10, 1, 1], 1, 2, "ff"), epsilon=0.9)
    args.update(kw)
    return MixedILCLaw(**args)


def test_energy_conserved_without_damping_and_input():
    text = (ROOT / "robots" / "two_link.urdf").read_text()
    arm = ArmModel(text, ["shoulder"], [0.5, 0.5], [0.0, 0.0])
    out = LinearOutput(np.ones((1, 2)))
    N, dt = 2001, 1e-3
    y_d = np.zeros((N, 1, 3))
    q0 = np.array([1.0, -0.7])
    ro = rollout(arm, arm, out, _law(feedback=False), y_d, np.zeros((N, 1)), q0, dt)
    E = np.array([arm.energy(q, v) for q, v in zip(ro.q, ro.dq)])
    assert np.ptp(ro.q[:, 0]) > 0.5  # it really moved
    assert np.abs(E - E[0]).max() < 1e-9 * abs(E).max() + 1e-10
    # and with damping the energy must decay
    arm_d = ArmModel(text, ["shoulder"], [0.5, 0.5], [0.1, 0.1])
    ro_d = rollout(arm_d, arm_d, out, _law(feedback=False), y_d, np.zeros((N, 1)), q0, dt)
    E_d = np.array([arm_d.energy(q, v) for q, v in zip(ro_d.q, ro_d.dq)])
    assert E_d[-1] < E_d[0] - 1e-3 and np.all(np.diff(E_d) <= 1e-12)


def test_rk4_converges_at_fourth_order(arm):
    out = LinearOutput(np.ones((1, 2)))
    T = 1.0
    finals = []
    for dt in (0.02, 0.01, 0.005):
        N = int(round(T / dt)) + 1
        ro = rollout(arm, arm, out, _law(feedback=False), np.zeros((N, 1, 3)), np.full((N, 1), 0.3), np.array([0.5, 0.2]), dt)
        finals.append(ro.q[-1])
    e1 = np.linalg.norm(finals[0] - finals[1])
    e2 = np.linalg.norm(finals[1] - finals[2])
    assert 12 < e1 / e2 < 20  # 2^4 = 16


@pytest.mark.parametrize("scale", [-0.5, 0.3])
def test_resolved_feedback_satisfies_law_4(arm, scale):
    """u_fb = Lfb(x) e_fb with e_fb built from the y'' that u itself produced (to machine precision)."""
    out = LinearOutput(np.ones((1, 2)))
    law = _law(scale_fb=scale)
    dt = 1e-3
    t = np.arange(0, 0.5 + dt / 2, dt)
    y_d = min_jerk(t, [0.0], [np.pi / 2], 3.0)
    w = 0.2 * np.sin(3 * t)[:, None]
    ro = rollout(arm, arm, out, law, y_d, w, np.zeros(2), dt)
    assert not ro.diverged
    for k in range(0, len(t), 37):
        Lfb = law.L_fb(ro.D[k])
        lhs = ro.u[k]
        rhs = w[k] + Lfb @ ro.e_fb[k]
        np.testing.assert_allclose(lhs, rhs, rtol=1e-12, atol=1e-12)
    # the recorded y'' really is the plant's acceleration under u
    k = 123
    acc = arm.acceleration(ro.q[k], ro.dq[k], ro.u[k])
    np.testing.assert_allclose(ro.y[k, :, 2], out.C @ acc, atol=1e-12)
    # and the u_ff / u_fb split adds up
    np.testing.assert_allclose(ro.u_ff + ro.u_fb, ro.u, atol=1e-15)


def test_law_general_path_matches_rollout(arm):
    """feedback_input (general m x m solve) = the rollout's fast path."""
    law = _law(scale_fb=-0.4)
    out = LinearOutput(np.ones((1, 2)))
    q, v = np.array([0.4, -0.3]), np.array([0.2, 0.1])
    a0, B = drift_and_input_matrix(arm, q, v)
    D = (out.C @ B)
    lie = lie_derivatives(out.C, q, v, a0)[None][0]
    yd = np.array([[0.5, 0.1, -0.2]])
    u = feedback_input(law, np.array([0.3]), D, lie, yd)
    y = lie.copy()
    y[:, 2] = out.C @ (a0 + B @ u)
    e = law.composite_error(law.ups_fb, yd, y)
    np.testing.assert_allclose(u, 0.3 + law.L_fb(D) @ e, rtol=1e-13)


def test_learning_update_is_equation_4(arm):
    law = _law()
    N = 5
    u = np.arange(N, dtype=float)[:, None]
    e = np.linspace(-1, 1, N)[:, None]
    D = np.full((N, 1, 1), -17.0)
    w_next = law.next_feedforward(u, np.zeros_like(u), e, D)
    np.testing.assert_allclose(w_next, u + 0.9 / -17.0 * e)
    law_off = _law(feedforward=False)
    np.testing.assert_allclose(law_off.next_feedforward(u, 2 * u, e, D), 2 * u)


def test_literal_paper_gains_lose_relative_degree_between_samples():
    """Gamma_fb = 1 with D < 0 is positive feedback at low frequency: trial 0 runs away, and on the way D(x) changes
    sign between two samples although every sampled |D| is far above d_min: a RelativeDegreeError, not a
    divergence (issue 13, item 4)."""
    from ilcrun.errors import RelativeDegreeError

    raw = short_raw(**{"controller.feedback.scale": 1.0, "dt": 0.001, "safety.enabled": False})  # else the runaway
    exp = Experiment(config_from_dict(raw))                                     # leaves the safety envelope first
    with pytest.raises(RelativeDegreeError, match="relative degree lost between t = 0.2") as info:
        exp.run()
    assert "changes sign" in str(info.value)
    ro = exp.simulate(exp.initial_feedforward(), [], "t0", check=False)
    D = ro.D[np.isfinite(ro.D[:, 0, 0]), 0, 0]
    assert np.abs(D).min() > exp.cfg.divergence.d_min and (np.sign(D[1:]) != np.sign(D[:-1])).any()


def test_literal_paper_gains_diverge_in_first_trial():
    """Stopped by the divergence bound before the sign change (q_max below pi/2): a divergence."""
    raw = short_raw(**{"controller.feedback.scale": 1.0, "dt": 0.001, "divergence.q_max": 1.4, "safety.enabled": False})
    exp = Experiment(config_from_dict(raw))
    res = exp.run()
    assert res.status == "diverged" and len(res.iterations) == 1
    ro = res.iterations[0]
    assert ro.diverged and 0 < ro.diverged_at < 2.0
    k = int(round(ro.diverged_at / 0.001))
    assert np.isnan(ro.q[k:]).all() and np.isfinite(ro.q[:k]).all()


def test_disturbance_displaces_joint(arm):
    out = LinearOutput(np.ones((1, 2)))
    N, dt = 201, 1e-3
    ro0 = rollout(arm, arm, out, _law(feedback=False), np.zeros((N, 1, 3)), np.zeros((N, 1)), np.zeros(2), dt)
    ro1 = rollout(arm, arm, out, _law(feedback=False), np.zeros((N, 1, 3)), np.zeros((N, 1)), np.zeros(2), dt,
                  [Disturbance(k=100, idx=np.array([0]), delta=np.array([0.8]))])
    np.testing.assert_array_equal(ro0.q[:100], ro1.q[:100])
    np.testing.assert_allclose(ro1.q[100], [0.8, 0.0])
    assert np.abs(ro0.q).max() == 0.0


def test_relative_degree_loss_stops_with_message(arm):
    """Choose C so that D(x) = C M^-1 S vanishes at the rest configuration."""
    _, B = drift_and_input_matrix(arm, np.zeros(2), np.zeros(2))
    c2 = -B[0, 0] / B[1, 0]
    raw = short_raw(**{"output.C": [[1.0, float(c2)]]})
    exp = Experiment(config_from_dict(raw))
    with pytest.raises(RelativeDegreeError, match=r"relative degree lost at t = 0\.0000 s"):
        exp.run()


def test_q_max_bound_fires_at_small_velocity():
    """|q| > q_max must stop the rollout even while |q'| is far below dq_max (review finding)."""
    raw = short_raw()
    raw["divergence"] = {"q_max": 0.5}
    exp = Experiment(config_from_dict(raw))
    ro = exp.simulate(exp.initial_feedforward(), [], "t")
    assert ro.diverged and "q_max" in ro.reason
    k = int(round(ro.diverged_at / exp.dt))
    assert np.abs(ro.q[k - 1]).max() <= 0.5 and np.abs(ro.dq[:k]).max() < 100


def test_previous_step_loop_is_u_equals_w_plus_Lfb_e(arm):
    """loop: previous_step applies u = w + Lfb(D) e with the y'' measured one step earlier (no loop inverse)."""
    out = LinearOutput(np.ones((1, 2)))
    law = _law(scale_fb=-0.3, loop="previous_step")
    dt = 1e-3
    t = np.arange(0, 0.3 + dt / 2, dt)
    y_d = min_jerk(t, [0.0], [np.pi / 2], 3.0)
    w = 0.3 + 0.1 * np.sin(5 * t)[:, None]
    ro = rollout(arm, arm, out, law, y_d, w, np.zeros(2), dt)
    for k in (1, 50, 200):
        yk = ro.y[k].copy()
        yk[:, 2] = ro.y[k - 1, :, 2]
        e = law.composite_error(law.ups_fb, y_d[k], yk)
        np.testing.assert_allclose(ro.u[k], w[k] + law.L_fb(ro.D[k]) @ e, rtol=1e-12, atol=1e-12)
