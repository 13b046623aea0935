"""The feedforward's B-spline basis (controller.learning.basis, ilcrun.law.basis) and the rules that update its
coefficients (ilcrun.rules.base).

Independent checks: the design matrix against the Cox-de Boor recursion written here (and partition of unity,
support width); the adjoint identity of Phi and Phi^T; the basis norm-optimal and gradient updates against their
closed forms built densely from the lifted map of a linear loop measured column by column with real trials of the
core; the projection of u0; a short non-minimum-phase case (zeros of its linearisation computed here from
Pinocchio's CRBA/RNEA by central differences) that learns monotonically with the basis; bad input through the CLI.
"""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import yaml
from reference import acceleration_crba
from test_rules import exp_of, linear_raw, rule_raw
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.law.basis import BasisError, BSplineBasis

runner = CliRunner()


# ---------------------------------------------------------------------------------------------- the design matrix
def cox_de_boor(tau: np.ndarray, p: int, l: int, x: float) -> float:
    """B_{l,p}(x) on the knots tau by the Cox-de Boor recursion (0/0 = 0; the last knot belongs to the last
    nonempty interval, as for a clamped spline evaluated at its right end)."""
    if p == 0:
        last = tau[-1]
        if tau[l] <= x < tau[l + 1] or (x == last and tau[l] < tau[l + 1] == last):
            return 1.0
        return 0.0
    out = 0.0
    if tau[l + p] > tau[l]:
        out += (x - tau[l]) / (tau[l + p] - tau[l]) * cox_de_boor(tau, p - 1, l, x)
    if tau[l + p + 1] > tau[l + 1]:
        out += (tau[l + p + 1] - x) / (tau[l + p + 1] - tau[l + 1]) * cox_de_boor(tau, p - 1, l + 1, x)
    return out


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_design_matrix_equals_the_cox_de_boor_recursion(degree):
    t = np.arange(61) * 0.01                    # 0 .. 0.6 s
    b = BSplineBasis(t, 0.07, degree)             # 9 intervals of 0.6 / 9 = 0.0667 s <= 0.07 s
    assert b.intervals == 9 and abs(b.spacing - 0.6 / 9) < 1e-15 and b.size == 9 + degree
    tau = np.concatenate([np.zeros(degree), np.linspace(0, 0.6, 10), np.full(degree, 0.6)])
    want = np.array([[cox_de_boor(tau, degree, l, x) for l in range(9 + degree)] for x in t])
    Phi = b.Phi.toarray()
    np.testing.assert_allclose(Phi, want, atol=1e-13)
    # partition of unity, nonnegative, at most p + 1 nonzeros per row, column l supported on [tau_l, tau_{l+p+1}]
    np.testing.assert_allclose(Phi.sum(axis=1), 1.0, atol=1e-13)
    assert Phi.min() >= -1e-15
    assert (np.abs(Phi) > 1e-14).sum(axis=1).max() <= degree + 1
    for l in range(b.size):
        nz = t[np.abs(Phi[:, l]) > 1e-14]
        assert nz.min() >= tau[l] - 1e-12 and nz.max() <= tau[l + degree + 1] + 1e-12


def test_adjoint_projection_and_gram_solve():
    t = np.arange(401) * 0.005
    b = BSplineBasis(t, 0.05, 3)
    rng = np.random.default_rng(1)
    a, z = rng.standard_normal((b.size, 2)), rng.standard_normal((b.N, 2))
    lhs, rhs = float(np.sum(b.lift(a) * z)), float(np.sum(a * b.restrict(z)))
    assert abs(lhs - rhs) <= 1e-12 * max(abs(lhs), 1.0)
    # batched shapes (n_b, m, B) are the same maps column by column
    a3 = rng.standard_normal((b.size, 2, 3))
    np.testing.assert_allclose(b.lift(a3)[:, :, 1], b.lift(a3[:, :, 1]), atol=1e-14)
    # a spline is its own projection, its coefficients recovered; the projection is orthogonal (P^2 = P, P^T = P)
    np.testing.assert_allclose(b.coefficients(b.lift(a)), a, atol=1e-10)
    Pz = b.project(z)
    np.testing.assert_allclose(b.project(Pz), Pz, atol=1e-10)
    assert abs(float(np.sum(Pz * (z - Pz)))) <= 1e-9 * float(np.sum(z * z))
    # G^-1 against a dense solve of Phi^T Phi
    Phi = b.Phi.toarray()
    np.testing.assert_allclose(b.gram_solve(a), np.linalg.solve(Phi.T @ Phi, a), rtol=1e-9, atol=1e-12)


def test_bad_spacings_are_refused_by_the_basis():
    t = np.arange(101) * 0.01
    for h in (0.0, -1.0, 1.5, 0.001):
        with pytest.raises(BasisError):
            BSplineBasis(t, h, 3)


# ---------------------------------------------------------------------------------------------- the rules' updates
def lifted_error_map(exp):
    """E = de/dw column by column from real trials of the (linear) core, and e(0)."""
    N = exp.N
    e0 = exp.simulate(np.zeros((N, 1)), [], "zero").e[:, 0]
    E = np.column_stack([exp.simulate(np.eye(N)[:, [k]], [], "c").e[:, 0] - e0 for k in range(N)])
    return E, e0


@pytest.mark.parametrize("backend", ["pinocchio", "casadi"])
def test_basis_norm_optimal_matches_its_closed_form_on_a_linear_loop(tmp_path, backend):
    """w+ = w + Phi dtheta with Phi^T (Q E^T E + S + R) Phi dtheta = -Phi^T (Q E^T e + R w): the minimiser of
    ||e + E Phi dtheta||_Q^2 + ||Phi dtheta||_S^2 + ||w + Phi dtheta||_R^2 (gradient in dtheta set to zero), E from
    real trials; and the gradient rule w+ = w - beta P (Q E^T e + R w), P = Phi (Phi^T Phi)^-1 Phi^T."""
    basis = {"knot_spacing": 0.03, "degree": 3}
    exp = exp_of(linear_raw(tmp_path, backend, **{"controller.learning.basis": basis}))
    E, e0 = lifted_error_map(exp)
    Phi = exp.problem.basis.Phi.toarray()
    assert Phi.shape == (exp.N, 14 + 3)           # 0.4 s / ceil(0.4 / 0.03) = 14 intervals
    rng = np.random.default_rng(3)
    w = 0.3 + 0.1 * rng.standard_normal((exp.N, 1))   # not in the span: the increment does not need it
    ro = exp.simulate(w, [], "trial")
    e = ro.e[:, 0]
    np.testing.assert_allclose(e, e0 + E @ w[:, 0], atol=1e-11)
    Q, S, R = 2.0, 0.05, 0.01
    H = Phi.T @ (Q * E.T @ E + (S + R) * np.eye(exp.N)) @ Phi
    dtheta = np.linalg.solve(H, -Phi.T @ (Q * E.T @ e + R * w[:, 0]))
    want = w[:, 0] + Phi @ dtheta
    got = exp.next_feedforward(ro, 0)[:, 0]
    assert np.max(np.abs(got - want)) <= 1e-10 * np.max(np.abs(want)), np.max(np.abs(got - want))
    assert exp.rule.stats.residual <= 1e-12
    # the per-sample update differs (the basis restricts it)
    exp_ps = exp_of(linear_raw(tmp_path, backend))
    assert np.max(np.abs(exp_ps.next_feedforward(ro, 0)[:, 0] - want)) > 1e-4
    # gradient with the given beta: the step projected onto the span in the samples' metric
    exp_g = exp_of(linear_raw(tmp_path, backend, **{"controller.feedforward.rule": "gradient",
                                                    "controller.learning.beta": 0.7,
                                                    "controller.learning.basis": basis}))
    P = Phi @ np.linalg.solve(Phi.T @ Phi, Phi.T)
    wg = exp_g.next_feedforward(ro, 0)[:, 0]
    np.testing.assert_allclose(wg, w[:, 0] - 0.7 * P @ (Q * E.T @ e + R * w[:, 0]), atol=1e-10)
    # beta: auto is 1 / the largest eigenvalue of P (Q E^T E + R) P (power iterations: a lower bound within 5 %)
    exp_a = exp_of(linear_raw(tmp_path, backend, **{"controller.feedforward.rule": "gradient",
                                                    "controller.learning.beta": "auto",
                                                    "controller.learning.basis": basis}))
    exp_a.next_feedforward(ro, 0)
    lam = np.linalg.eigvalsh(P @ (Q * E.T @ E + R * np.eye(exp.N)) @ P).max()
    assert 0.95 * lam <= 1.0 / exp_a.rule.stats.residual <= lam * (1 + 1e-9)


def test_basis_model_free_step_is_the_projected_probe_gradient(tmp_path):
    """On a linear loop the probes give Rev E Rev (Q e) exactly; with a basis the step is projected:
    w+ = w - beta P Rev E Rev (Q e), P = Phi (Phi^T Phi)^-1 Phi^T (no R)."""
    raw = linear_raw(tmp_path, "pinocchio", **{"controller.feedforward.rule": "model_free",
                                               "controller.learning": {"Q": 2.0, "beta": 0.5, "alpha": 0.1,
                                                                       "basis": {"knot_spacing": 0.05}}})
    exp = exp_of(raw)
    E, _ = lifted_error_map(exp)
    Phi = exp.problem.basis.Phi.toarray()
    P = Phi @ np.linalg.solve(Phi.T @ Phi, Phi.T)
    w = np.full((exp.N, 1), 0.2)
    ro = exp.simulate(w, [], "trial")
    Qe = 2.0 * ro.e[:, 0]
    want = w[:, 0] - 0.5 * P @ (E @ Qe[::-1])[::-1]
    np.testing.assert_allclose(exp.next_feedforward(ro, 0)[:, 0], want, atol=1e-9)


def test_basis_constrained_keeps_coefficients_and_samples_in_the_box(tmp_path):
    """The constrained rule on the coefficients: |theta| <= limit, hence |Phi theta| <= limit (convex hull)."""
    lim = 0.25
    exp = exp_of(linear_raw(tmp_path, "pinocchio", **{"controller.feedforward.rule": "constrained",
                                                      "robot": {"urdf": str(tmp_path / "one_link.urdf"),
                                                                "actuated": ["shoulder"], "stiffness": [0.5],
                                                                "damping": [0.1], "gravity": [0, 0, 0],
                                                                "effort_limits": [lim]},
                                                      "controller.learning.basis": {"knot_spacing": 0.03}}))
    w = exp.initial_feedforward()
    ro = exp.simulate(w, [], "trial")
    new = exp.next_feedforward(ro, 0)
    theta = exp.problem.basis.coefficients(new)
    np.testing.assert_allclose(exp.problem.basis.lift(theta), new, atol=1e-12)  # w_1 is in the span
    assert np.abs(theta).max() <= lim * (1 + 1e-12) and np.abs(new).max() <= lim * (1 + 1e-12)
    assert np.abs(theta).max() >= 0.99 * lim   # the limit binds (the unconstrained step leaves the box)


# ---------------------------------------------------------------------------------------------- u0 projected
def test_initial_feedforward_is_projected_and_its_residual_recorded(tmp_path):
    raw = rule_raw("norm_optimal", **{"controller.learning.basis": {"knot_spacing": 0.1}, "iterations": 1})
    exp = exp_of(raw)
    b = exp.problem.basis
    u_qs = exp.problem.initial_input()          # the quasi-static input (cached), before the projection
    np.testing.assert_array_equal(u_qs, exp_of(rule_raw("norm_optimal")).initial_feedforward())
    w0 = exp.initial_feedforward()
    np.testing.assert_allclose(w0, b.lift(np.linalg.lstsq(b.Phi.toarray(), u_qs, rcond=None)[0]), atol=1e-10)
    res = exp.problem.initial_projection_residual()
    np.testing.assert_allclose(res, np.abs(u_qs - w0).max(axis=0), rtol=1e-9)
    assert 0 < res[0] < 1e-2 * np.abs(u_qs).max()   # a smooth input: the cubic spline holds it closely
    # a constant u0 is in the span (partition of unity): projected exactly
    exp_c = exp_of({**raw, "u0": [0.3]})
    np.testing.assert_allclose(exp_c.initial_feedforward(), 0.3, atol=1e-13)
    assert exp_c.problem.initial_projection_residual()[0] <= 1e-13


# ---------------------------------------------------------------------------------------------- NMP case learns
def _final_equilibrium_zeros(exp, y_f: float) -> np.ndarray:
    """Transmission zeros of y = q1 + q2 linearised at the rest pose with q1 + q2 = y_f (independent: the static
    equation g(q) = K (q - q_rest) + S u by Newton on (q2, u), A and B by central differences of CRBA + RNEA)."""
    from scipy.linalg import eig
    from scipy.optimize import fsolve

    arm = exp.ctrl

    def static(z):
        q = np.array([y_f - z[0], z[0]])
        return acceleration_crba(arm, q, np.zeros(2), [z[1]])

    q2, u = fsolve(static, [0.0, 0.0], xtol=1e-13)
    q = np.array([y_f - q2, q2])
    assert np.abs(static([q2, u])).max() < 1e-9
    h = 1e-6
    A = np.zeros((4, 4))
    A[:2, 2:] = np.eye(2)
    for i in range(4):
        dx = np.zeros(4)
        dx[i] = h
        fp = acceleration_crba(arm, q + dx[:2], dx[2:], [u])
        fm = acceleration_crba(arm, q - dx[:2], -dx[2:], [u])
        A[2:, i] = (fp - fm) / (2 * h)
    B = np.zeros((4, 1))
    B[2:, 0] = (acceleration_crba(arm, q, np.zeros(2), [u + h]) - acceleration_crba(arm, q, np.zeros(2), [u - h])) / (
        2 * h)
    C = np.array([[1.0, 1.0, 0.0, 0.0]])
    pencil_a = np.block([[A, B], [C, np.zeros((1, 1))]])
    pencil_b = np.block([[np.eye(4), np.zeros((4, 1))], [np.zeros((1, 5))]])
    z = eig(pencil_a, pencil_b, right=False)
    return z[np.isfinite(z)]


def test_a_non_minimum_phase_case_learns_monotonically_with_the_basis():
    """The short two-link case (y = q1 + q2 to pi/2) is non-minimum phase at its final pose; norm-optimal ILC on the
    position error over a cubic B-spline basis of 0.05 s spacing lowers the RMS at every trial."""
    raw = rule_raw("norm_optimal", **{"controller.learning.basis": {"knot_spacing": 0.05}, "iterations": 4})
    exp = exp_of(raw)
    zeros = _final_equilibrium_zeros(exp, float(np.pi / 2))
    assert zeros.real.max() > 1.0, zeros      # a right-half-plane zero
    res = exp.run()
    assert res.status == "complete"
    rms = res.rms
    assert np.all(np.diff(rms) < 0), rms
    assert rms[-1] < 0.05 * rms[0], rms
    # every learned feedforward is in the span (no Q-filter): w_j = Phi theta_j
    b = exp.problem.basis
    for ro in res.iterations:
        np.testing.assert_allclose(b.project(ro.u_ff), ro.u_ff, atol=1e-9)


# ---------------------------------------------------------------------------------------------- bad input
def _cfg(tmp_path, raw):
    p = tmp_path / "basis.yaml"
    p.write_text(yaml.safe_dump(raw, sort_keys=False))
    return p


@pytest.mark.parametrize("basis, rule, needle", [
    ({"knot_spacing": 0}, "norm_optimal", "controller.learning.basis.knot_spacing = 0"),
    ({"knot_spacing": -0.1}, "norm_optimal", "controller.learning.basis.knot_spacing = -0.1"),
    ({"knot_spacing": 2.5}, "norm_optimal", "controller.learning.basis.knot_spacing = 2.5: longer than the horizon"),
    ({"knot_spacing": 0.001}, "gradient", "controller.learning.basis.knot_spacing = 0.001: shorter than the step"),
    ({"knot_spacing": 0.1, "degree": 7}, "norm_optimal", "controller.learning.basis.degree = 7"),
    ({"knot_spacing": 0.1, "kind": "fourier"}, "norm_optimal", "controller.learning.basis.kind = 'fourier'"),
    ({"knot_spacing": 0.1}, "paper", "controller.learning.basis: the paper rule learns per sample"),
])
def test_bad_basis_is_one_line_and_exit_2(tmp_path, basis, rule, needle):
    raw = rule_raw(rule, **{"controller.learning.basis": basis})
    cfg = _cfg(tmp_path, raw)
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(tmp_path / "o.h5")])
    assert r.exit_code == 2, r.output
    line = r.output.strip()
    assert "\n" not in line and needle in line and str(cfg) in line, line
    assert not (tmp_path / "o.h5").exists()


# ---------------------------------------------------------------------------------------------- result file, rerun
@pytest.mark.slow
def test_basis_run_records_the_basis_and_reruns_and_continues(tmp_path):
    raw = rule_raw("norm_optimal", **{"controller.learning.basis": {"knot_spacing": 0.05}, "iterations": 2})
    cfg = _cfg(tmp_path, raw)
    out = tmp_path / "b.h5"
    r = runner.invoke(app, ["run", str(cfg), "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert "feedforward w = Phi theta over 43 cubic B-splines per input (knots every 0.05 s)" in " ".join(
        r.output.split()), r.output
    with h5py.File(out, "r") as f:
        g = f["law/basis"]
        assert g.attrs["kind"] == "bspline" and g.attrs["degree"] == 3
        assert g.attrs["coefficients_per_input"] == 40 + 3 and g.attrs["knot_spacing_used"] == pytest.approx(0.05)
        assert len(g.attrs["knots"]) == 40 + 1 + 2 * 3
        assert 0 < g.attrs["u0_projection_residual"][0] < 1e-2
        rms = f["summary/rms"][()]
    r = runner.invoke(app, ["rerun", str(out), "-o", str(tmp_path / "again.h5")])
    assert r.exit_code == 0 and "identical" in r.output, r.output
    # `ilcrun learn` (real_arm.Learner) from trial 0 of the file gives the feedforward trial 1 used
    r = runner.invoke(app, ["learn", str(cfg), str(out), "--trial", "0", "-o", str(tmp_path / "next.csv"), "-q"])
    assert r.exit_code == 0, r.output
    lines = (tmp_path / "next.csv").read_text().splitlines()
    nxt = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])[:, 1:]
    with h5py.File(out, "r") as f:
        stored = f["iterations/0001/u_ff"][()]
    assert np.abs(nxt - stored).max() <= 1e-12 * np.abs(stored).max()
    r = runner.invoke(app, ["continue", str(out), "--iterations", "1", "-o", str(tmp_path / "more.h5")])
    assert r.exit_code == 0, r.output
    with h5py.File(tmp_path / "more.h5", "r") as f:
        more = f["summary/rms"][()]
        assert "basis" in f["law"]
    np.testing.assert_array_equal(more[:2], rms)
    assert more[2] < more[1]
    # the same three trials from one run of three iterations
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(tmp_path / "three.h5"), "--set", "iterations=3"])
    assert r.exit_code == 0, r.output
    with h5py.File(tmp_path / "three.h5", "r") as f:
        np.testing.assert_allclose(f["summary/rms"][()], more, rtol=1e-12)


def test_files_without_a_basis_keep_their_resolved_config():
    """No basis: /config_resolved has no basis key, as before the basis existed (older files rerun identically)."""
    from ilcrun.config import config_from_dict

    lc = config_from_dict(rule_raw("norm_optimal"), None, "x")
    assert "basis" not in json.loads(lc.resolved_json())["controller"]["learning"]
    lc = config_from_dict(rule_raw("norm_optimal", **{"controller.learning.basis": {"knot_spacing": 0.05}}), None, "x")
    assert json.loads(lc.resolved_json())["controller"]["learning"]["basis"] == {"kind": "bspline",
                                                                                 "knot_spacing": 0.05, "degree": 3}


# ---------------------------------------------------------------------------------------------- across D = 0
def soft_two_link_raw(**changes) -> dict:
    """The shipped two-link arm with soft springs [0.2, 0.2] to y_f = pi/4 (every rest-to-rest motion crosses
    D(q) = 0 at |q2| = pi/2), shoulder PD kp = 1.5 (no D^-1), norm-optimal on the position error over cubic
    B-splines; 4 s horizon, dt = 0.01 s (short)."""
    raw = rule_raw("norm_optimal", **{
        "robot.stiffness": [0.2, 0.2], "reference.yf": ["pi/4"], "reference.tf": 3.0, "horizon": 4.0, "dt": 0.01,
        "disturbances": [], "iterations": 4, "evaluation": False,
        "controller.gain_rule": "paper",
        "controller.feedback": {"enabled": True, "kind": "pd", "kp": 1.5, "kd": 0.1, "upsilon": [40, 15, 1],
                                "scale": 1.0, "loop": "previous_step"},
        "controller.learning": {"Q": 1.0, "S": 0.01, "cg_iterations": 300, "cg_tol": 1e-10,
                                "basis": {"knot_spacing": 0.1}}})
    raw.update(changes)
    return raw


def test_a_d_crossing_case_learns_with_the_basis():
    """D(q) = C M^-1(q) S (CRBA, computed here from the recorded poses) changes sign in every trial; the run does not
    stop there (the law uses no D^-1) and the RMS falls at every trial, below 2e-3 rad within four trials."""
    exp = exp_of(soft_two_link_raw())
    res = exp.run()
    assert res.status == "complete"
    arm = exp.ctrl
    C = np.array([[1.0, 1.0]])
    for ro in res.iterations:
        D = np.array([(C @ np.linalg.solve(arm.mass_matrix(q), arm.S))[0, 0] for q in ro.q[::5]])
        assert D.min() < 0 < D.max(), (D.min(), D.max())
    rms = res.rms
    assert np.all(np.diff(rms) < 0), rms
    assert rms[-1] <= 2e-3 < rms[0], rms
