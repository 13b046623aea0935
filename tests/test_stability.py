"""Equilibrium, linearisation (10), closed loop as implemented, stiffness, kappa rule, lifted map."""

import numpy as np
import pytest
from conftest import short_raw
from reference import assert_trial_map_predicts, reference_step
from reference import core_rollout as rollout

from ilcrun.analysis.stability import analyze, linearise_rest
from ilcrun.config import config_from_dict
from ilcrun.experiment.build import build
from ilcrun.experiment.experiment import Experiment
from ilcrun.model.equilibrium import (
    cached_quasi_static_input,
    find_equilibrium,
    gravity_jacobian,
    open_loop,
    quasi_static_key,
    static_torque,
)
from ilcrun.reference.min_jerk import min_jerk


def _exp(**changes):
    return Experiment(config_from_dict(short_raw(**changes)))


def _fd(f, x, h=1e-6):
    return np.column_stack([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(len(x))])


def test_equilibrium_residual_and_passive_balance():
    exp = _exp()
    rep = analyze(exp)
    q, u = rep.q_eq, rep.u_eq
    assert rep.residual < 1e-10
    tau = static_torque(exp.plant, q)
    assert abs(tau[1]) < 1e-10  # the passive elbow carries no torque: gravity balanced by its spring
    assert abs(q.sum() - np.pi / 2) < 1e-12
    np.testing.assert_allclose(tau[0], u[0], atol=1e-12)
    # and it really is an equilibrium of the simulated arm
    np.testing.assert_allclose(exp.plant.acceleration(q, np.zeros(2), u), 0.0, atol=1e-9)


def test_equilibrium_solution_depends_on_guess_and_says_so():
    exp = _exp()
    C, yf = exp.output.C, np.array([np.pi / 2])
    eq = find_equilibrium(exp.plant, C, yf, np.array([1.0, 0.5]), "a test guess")
    assert eq.guess_source == "a test guess" and eq.residual < 1e-10


def test_gravity_derivatives_equal_finite_differences(arm):
    for q in (np.array([0.3, -1.1]), np.array([2.5, -0.9])):
        np.testing.assert_allclose(gravity_jacobian(arm, q), _fd(arm.gravity_torque, q), atol=1e-7)


def test_open_loop_matrix_is_jacobian_of_dynamics(arm):
    q = np.array([2.488, -0.917])
    C = np.ones((1, 2))
    A, B, Cx = open_loop(arm, C, q)
    u = static_torque(arm, q)[:1]
    f = lambda x: np.concatenate([x[2:], arm.acceleration(x[:2], x[2:], u)])  # noqa: E731
    x0 = np.concatenate([q, np.zeros(2)])
    # at a non-equilibrium q the M^-1 derivative term is not zero: use the equilibrium from the solver
    exp = _exp()
    rep = analyze(exp)
    x0 = np.concatenate([rep.q_eq, np.zeros(2)])
    f = lambda x: np.concatenate([x[2:], arm.acceleration(x[:2], x[2:], rep.u_eq)])  # noqa: E731
    A, B, Cx = open_loop(arm, C, rep.q_eq)
    np.testing.assert_allclose(A, _fd(f, x0), atol=1e-6)
    np.testing.assert_allclose(B[2:], np.linalg.solve(arm.mass_matrix(rep.q_eq), arm.S), atol=1e-12)


@pytest.mark.parametrize("loop", ["model", "previous_step"])
@pytest.mark.parametrize("scale", [-0.3, 1.0])
def test_core_step_jacobian_equals_finite_differences_of_the_reference_step(scale, loop):
    """The core's step linearisation (ClosedLoop.jacobians) against central differences of the independent
    reference twin's step (tests/reference.py), off equilibrium: state (q, q', y''_prev) and feedforward."""
    exp = _exp(**{"controller.feedback.scale": scale, "controller.feedback.loop": loop})
    law, arm, out = exp.law, exp.plant, exp.output
    yd = np.array([[0.9, 0.4, -0.3]])
    w = np.array([0.7])
    delayed = loop == "previous_step"

    def step(z):
        q, v = z[:2], z[2:4]
        y2p = z[4:5] if delayed else np.zeros(1)
        ww = z[-1:]
        qn, vn, u, y2, _, _ = reference_step(arm, arm, out, law, q, v, ww, yd, y2p, exp.dt)
        return np.concatenate([qn, vn] + ([y2] if delayed else []) + [u])

    z0 = np.array([0.4, -0.2, 0.3, -0.5] + ([2.0] if delayed else []) + [0.7])
    loop_ = exp.closed_loop()
    c = np.einsum("iab,bi->a", law.ups_fb, yd)[None]
    jac = loop_.jacobians(z0[None, :4], z0[None, 4:5] if delayed else np.zeros((1, 1)), w[None], c)
    d = loop_.state_dim()
    assert d == (5 if delayed else 4)
    ref = _fd(step, z0)
    np.testing.assert_allclose(jac["s"][1][0], ref[:d], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(jac["u"][1][0], ref[d:], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(jac["s"][0][0], step(z0)[:d], rtol=1e-12, atol=1e-13)


def test_model_loop_step_agrees_with_the_linear_counterpart_as_dt_shrinks():
    """log(z)/dt of the core's model-loop step converges to Prop. 1's continuous counterpart (input held over dt)."""
    agree = [analyze(_exp(dt=dt, **{"controller.feedback.loop": "model"})).closed_loop_agreement for dt in (1e-3, 1e-4)]
    assert agree[0] < 0.05 * abs(analyze(_exp(dt=1e-3)).eig_closed.real).max()
    assert agree[1] < 0.2 * agree[0]  # O(dt)
    assert np.isnan(analyze(_exp(**{"controller.feedback.loop": "previous_step"})).closed_loop_agreement)


def test_paper_arm_open_loop_has_one_unstable_eigenvalue():
    rep = analyze(_exp())
    assert rep.n_unstable == 1 and rep.stabilizable  # 1 <= r m = 2


@pytest.mark.parametrize("loop", ["model", "previous_step"])
@pytest.mark.parametrize("scale,stable", [(-0.3, True), (1.0, False), (-0.05, False)])
def test_eigenvalues_predict_the_nonlinear_simulation(scale, stable, loop):
    """A small perturbation of the equilibrium decays in the core's simulation exactly when eig_closed says so,
    at the rate of the slowest eigenvalue (the delayed loop's too: its y''_prev state is part of the linearisation)."""
    exp = _exp(**{"controller.feedback.scale": scale, "controller.feedback.loop": loop, "dt": 0.001})
    rep = analyze(exp)
    assert rep.stable_closed is stable
    assert rep.stable_closed == bool(np.all(np.abs(rep.eig_closed_discrete) < 1))
    lam = rep.eig_closed.real.max()
    dt, T = 0.001, min(5.0, (6.0 if stable else 4.0) / abs(lam))  # unstable: stay in the linear regime
    t = np.arange(0, T + dt / 2, dt)
    y_d = min_jerk(t, [np.pi / 2], [np.pi / 2], 1.0)  # constant reference y_f
    w = np.tile(rep.u_eq, (len(t), 1))
    q0 = rep.q_eq + np.array([1e-5, -2e-5])
    ro = rollout(exp.plant, exp.plant, exp.output, exp.law, y_d, w, q0, dt, q_max=1e3)
    dev = np.linalg.norm(np.hstack([ro.q - rep.q_eq, ro.dq]), axis=1)
    assert np.all(np.isfinite(dev))
    if stable:
        assert dev[-1] < 0.1 * dev[0]
    else:
        assert dev[-1] > 3 * dev[0]
    # the linearised step map Phi propagates the same initial perturbation as the nonlinear core simulation
    s = np.zeros((len(t), rep.A_closed.shape[0]))
    s[0, :2] = q0 - rep.q_eq
    for k in range(len(t) - 1):
        s[k + 1] = rep.A_closed @ s[k]
    dev_lin = np.linalg.norm(s[:, :4], axis=1)
    assert np.max(np.abs(dev_lin - dev) / dev[0]) < 0.02 * max(1.0, dev.max() / dev[0])


def test_previous_step_fast_mode_is_the_delay():
    """The delayed loop's extra discrete mode is about -Gamma Ups_r per step (NOTES), and it is in the report."""
    exp = _exp(**{"controller.feedback.scale": -0.3, "controller.feedback.loop": "previous_step", "dt": 0.001})
    rep = analyze(exp)
    z = rep.eig_closed_discrete
    assert len(z) == 5
    fast = z[np.argmin(np.abs(z))]
    assert abs(fast.imag) < 1e-12 and fast.real == pytest.approx(0.3, abs=0.05)


@pytest.mark.parametrize("loop", ["model", "previous_step"])
def test_stiffness_definition(loop):
    exp = _exp(**{"controller.feedback.scale": -0.3, "controller.feedback.loop": loop})
    rep = analyze(exp)
    lin = linearise_rest(exp.plant, exp.plant, exp.output, exp.law, rep.q_eq, rep.u_eq, np.array([np.pi / 2]), exp.dt)
    np.testing.assert_allclose(rep.K_closed, np.diag([0.5, 0.5]) - exp.plant.S @ lin.du_ds[:, :2])
    assert rep.stiffness_distance == pytest.approx(np.linalg.norm(lin.du_ds[:, :2], 2))
    # du/dq at the rest point from the reference twin's law, with q' and y''_prev held at zero
    f = lambda q: reference_step(exp.plant, exp.plant, exp.output, exp.law, q, np.zeros(2), rep.u_eq,  # noqa: E731
                                 np.array([[np.pi / 2, 0, 0]]), np.zeros(1), exp.dt)[2]
    np.testing.assert_allclose(lin.du_ds[:, :2], _fd(f, rep.q_eq), rtol=1e-6, atol=1e-8)
    off = analyze(_exp(**{"controller.feedback.enabled": False}))
    assert off.stiffness_distance == 0.0 and not off.stable_closed


def test_kappa_rule_picks_largest_admissible_scale():
    raw = short_raw(**{"controller.gain_rule": "kappa"})
    raw["controller"]["kappa_search"] = {"scale_min": -0.9, "scale_max": 0.5, "num": 57}
    built = build(config_from_dict(raw))  # the kappa rule is a step of building the problem; its table is the record
    g = built.problem.law.scale_fb
    rep = analyze(built.problem)
    assert rep.stable_closed and rep.stiffness_distance <= 2.0
    assert built.kappa_table is not None
    ok = [row for row in built.kappa_table if row[1] and row[2] <= 2.0]
    assert abs(g) == max(abs(r[0]) for r in ok)
    bigger = [r for r in built.kappa_table if abs(r[0]) > abs(g)]
    assert bigger and all(not r[1] or r[2] > 2.0 for r in bigger)


def test_kappa_rule_reports_when_impossible():
    from ilcrun.errors import IlcrunError

    raw = short_raw(**{"controller.gain_rule": "kappa", "controller.kappa": 0.01})
    with pytest.raises(IlcrunError, match="no feedback scale"):
        Experiment(config_from_dict(raw))


@pytest.mark.parametrize("loop,qfilter", [("model", None), ("previous_step", None),
                                         ("previous_step", {"cutoff": 3.0}),
                                         ("model", {"cutoff": 3.0, "apply": "increment"})])
def test_trial_map_predicts_the_next_update_of_a_real_trial(loop, qfilter):
    """The certificate's tangent map applied to a perturbation dw of the feedforward against central differences of
    the real trial + learning update (one-step prediction of w_{j+1} - w_j), and its adjoint identity."""
    raw = short_raw(**{"controller.feedback.scale": -0.3, "horizon": 0.5, "reference.tf": 0.5,
                       "controller.feedforward.upsilon": [1, 1, 1], "controller.feedback.loop": loop})
    raw["disturbances"] = []
    raw["controller"]["qfilter"] = qfilter
    exp = Experiment(config_from_dict(raw))
    tm = assert_trial_map_predicts(exp, exp.initial_feedforward() + 0.2, seed=3)
    assert tm.rest_residual < 1e-12  # the recorded trial is the core's own trajectory


def test_quasi_static_initial_guess_holds_the_arm_on_the_reference():
    exp = _exp(**{"u0": "quasi_static"})
    w = exp.initial_feedforward()
    assert w.shape == (exp.N, 1) and w[0, 0] == pytest.approx(0.0, abs=1e-12)
    rep = analyze(exp)
    np.testing.assert_allclose(w[-1], rep.u_eq, rtol=1e-9)
    # at a sample, the static torque of the equilibrium at y_d(t) is what w holds (interpolation aside)
    k = exp.N // 4
    eq = find_equilibrium(exp.plant, exp.output.C, exp.y_d[k, :, 0], np.zeros(2), "test")
    assert abs(w[k, 0] - eq.u[0]) < 1e-3 * abs(eq.u[0])


def test_result_file_has_stability_and_diagnostics(tmp_path):
    import yaml
    from typer.testing import CliRunner

    from ilcrun.cli import app
    from ilcrun.results.readers import read_result

    cfg = tmp_path / "s.yaml"
    cfg.write_text(yaml.safe_dump(short_raw(**{"controller.feedback.scale": -0.3}), sort_keys=False))
    r = CliRunner().invoke(app, ["run", str(cfg), "-o", str(tmp_path / "s.h5")])
    assert r.exit_code == 0, r.output
    assert "eigenvalues" in r.output and "certificate" in r.output and "kappa" in r.output
    data = read_result(tmp_path / "s.h5")
    st, dg = data["stability"], data["diagnostics"]
    rep = analyze(_exp(**{"controller.feedback.scale": -0.3}))
    np.testing.assert_allclose(st["q_eq"], rep.q_eq, atol=1e-8)
    assert st["eig_open"].dtype.kind == "c" and st["eig_open"].shape == (4,)
    assert bool(st["stable_closed"]) and st["kappa"] == 2.0 and st["K_closed"].shape == (2, 2)
    assert dg["D_max"].shape == (3,) and np.all(dg["D_max"] < 0)  # D < 0 along the motion of this arm
    np.testing.assert_allclose(dg["rho_ff_max"], 0.1, atol=1e-12)  # |1 - eps| for the rule (6)
    assert dg["verdict"] in ("converges", "converges (monotone)", "explosive transient", "diverges")
    assert float(dg["spectral_radius"]) < 1


@pytest.mark.slow  # the literal case on 2001 samples; its certify verdict is in test_closed_loop's strict JSON test too
def test_certify_command_flags_literal_and_feedforward_only(tmp_path):
    import yaml
    from typer.testing import CliRunner

    from ilcrun.cli import app

    for changes in ({"controller.feedback.scale": 1.0, "dt": 0.001, "safety.enabled": False},
                    {"controller.feedback.enabled": False}):
        cfg = tmp_path / "c.yaml"
        cfg.write_text(yaml.safe_dump(short_raw(**changes), sort_keys=False))
        r = CliRunner().invoke(app, ["certify", str(cfg)])
        assert r.exit_code == 1, r.output  # 1: not converging (2 is bad input)
        last = r.output.strip().splitlines()[-1]
        assert last.startswith(("verdict: diverges", "verdict: explosive transient")) or "relative degree lost" in r.output, r.output


def test_kappa_rule_uses_the_controller_model_only():
    raw = short_raw(**{"controller.gain_rule": "kappa"})
    raw["controller"]["kappa_search"] = {"scale_min": -0.9, "scale_max": 0.5, "num": 29}
    nominal = Experiment(config_from_dict(raw)).law.scale_fb
    raw["plant"] = {"random": 0.2, "seed": 2}
    exp = Experiment(config_from_dict(raw))
    assert exp.plant is not exp.ctrl and exp.law.scale_fb == nominal


def test_model_error_report_is_at_the_closed_loop_rest_point():
    raw = short_raw(**{"controller.feedback.scale": -0.3, "iterations": 2})
    raw["plant"] = {"random": 0.2, "seed": 2}
    exp = Experiment(config_from_dict(raw))
    res = exp.run()
    rep = analyze(exp.problem, res)
    assert any("model error" in n for n in rep.notes)
    # A_closed really is the Jacobian at a rest point of the implemented loop: the field vanishes there
    from ilcrun.analysis.stability import closed_loop_equilibrium

    w_end = res.iterations[-1].u_ff[-1]
    q_cl = closed_loop_equilibrium(exp.problem, w_end, rep.q_eq)
    lin = linearise_rest(exp.plant, exp.ctrl, exp.output, exp.law, q_cl, w_end, np.array([np.pi / 2]), exp.dt)
    assert lin.residual < 1e-10  # a rest point of the core's step
    np.testing.assert_allclose(rep.A_closed, lin.Phi)


def test_law_group_records_the_rule_used(tmp_path):
    import h5py

    from ilcrun.results.run_writer import ResultWriter

    raw = short_raw(**{"controller.gain_rule": "kappa", "iterations": 1})
    raw["controller"]["kappa_search"] = {"scale_min": -0.9, "scale_max": 0.5, "num": 15}
    exp = Experiment(config_from_dict(raw))
    with ResultWriter(tmp_path / "k.h5") as w:
        w.write_header(exp.problem, exp.provenance)
        w.finish(exp.run())
    with h5py.File(tmp_path / "k.h5") as f:
        assert f["law"].attrs["gain_rule"] == "kappa"
        assert f["law"].attrs["feedback_scale"] == exp.law.scale_fb != 1.0


def test_quasi_static_guess_from_a_start_off_the_path():
    """q0 = [0.5, 0] is not on the quasi-static path (C q0 != y0): the first point moves the solver to q = 0, from
    where MINPACK's first step (scaled by |q|) cannot move; the equilibrium search retries and the guess is built."""
    exp = _exp(**{"q0": [0.5, 0.0], "u0": "quasi_static"})
    w = exp.initial_feedforward()
    assert np.all(np.isfinite(w)) and abs(w[0, 0]) < 1e-6  # hanging at rest: no torque
    assert w[-1, 0] == pytest.approx(analyze(exp).u_eq[0], rel=1e-6)


def test_quasi_static_guess_is_shared_by_points_that_only_differ_in_gains():
    a = _exp(**{"u0": "quasi_static", "controller.feedback.scale": -0.4})
    b = _exp(**{"u0": "quasi_static", "controller.feedback.scale": -0.6, "controller.epsilon": 0.3})
    c = _exp(**{"u0": "quasi_static", "robot.stiffness": [0.6, 0.5]})
    wa, wb, wc = a.initial_feedforward(), b.initial_feedforward(), c.initial_feedforward()

    def cached(e):
        pb = e.problem
        return cached_quasi_static_input(pb.ctrl, pb.output, pb.reference, pb.t, pb.q0, pb.reference_tf)

    assert quasi_static_key(a.ctrl, a.output, a.reference, a.t, a.q0, a.problem.reference_tf) == quasi_static_key(
        b.ctrl, b.output, b.reference, b.t, b.q0, b.problem.reference_tf)
    assert cached(a) is cached(b) and np.array_equal(wa, wb)
    assert cached(c) is not cached(a) and np.abs(wc - wa).max() > 1e-3
    assert not cached(a).flags.writeable  # shared between problems: read-only
    np.testing.assert_allclose(wa, a.quasi_static_input(), rtol=0, atol=0)  # the cache holds exactly the computed guess
    wa[:] = 0.0  # a returned guess is a copy
    assert np.abs(a.initial_feedforward()).max() > 0


def test_path_stiffness_time_is_the_first_sample_of_a_plateau(monkeypatch):
    """||K - K_fb|| flat at its maximum with rounding-level ripple (as at rest): the reported time is the plateau's
    first sample, whichever sample the ripple makes largest."""
    import types

    import ilcrun.analysis.stability as st

    N = 3001
    t = np.arange(N) * 1e-3
    ro = types.SimpleNamespace(t=t, q=np.zeros((N, 2)), u_ff=np.zeros((N, 1)))
    level = 1.5 * np.minimum(1.0, t / 1.0)           # ramps up, flat from t = 1 s
    rng = np.random.default_rng(3)
    ripple = 1e-13 * rng.standard_normal(N)
    prob = types.SimpleNamespace(closed_loop=lambda: None)
    monkeypatch.setattr(st, "stiffness_at", lambda problem, r, idx, dist, loop: level[idx] + ripple[idx])
    got = st.path_stiffness(prob, ro, (), samples=300)
    assert got["stiffness_max"] == pytest.approx(1.5, abs=1e-12)
    assert got["stiffness_max_t"] == pytest.approx(1.0, abs=1e-3 * got["stiffness_every"])
