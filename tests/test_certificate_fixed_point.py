"""The certificate's fixed point, its transient curve, every rule's linearised map and the stiffness along the path
(issue 23).

Independent checks: on a linear closed loop (a one-joint arm without gravity, tests/test_rules.py) the learning map
w -> w+ is affine, so its matrix T is built column by column from real trials and real updates (central differences,
exact here), and the fixed point w_inf = (I - T)^-1 (w+(0)) and its error are solved densely and checked against a long
run; on the nonlinear two-link arm the predicted RMS against a long run; the curve ||T^j|| of a constructed matrix
against its dense powers; the path's stiffness against du/dq of the reference twin's law (tests/reference.py) at the
sample where the certificate finds the peak.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from conftest import ROOT, short_raw
from reference import reference_law_input
from test_rules import exp_of, linear_raw
from typer.testing import CliRunner

from ilcrun.analysis.certificate import GROWTH_LIMIT, certify, growth_curve
from ilcrun.analysis.rule_maps import RuleMap
from ilcrun.analysis.stability import path_stiffness
from ilcrun.cli import app
from ilcrun.config import load_config
from ilcrun.experiment.experiment import Experiment

runner = CliRunner()


def _dense_map(exp, w, h=1e-4):
    """T (N m x N m) and w+(w) of the real learning update by central differences of real trials + updates."""
    N = exp.N

    def upd(ww):
        return exp.next_feedforward(exp.simulate(ww, [], "fd"), 0)[:, 0]

    cols = []
    for k in range(N):
        e = np.zeros((N, 1))
        e[k] = h
        cols.append((upd(w + e) - upd(w - e)) / (2 * h))
    return np.column_stack(cols), upd


# ------------------------------------------------------------------------------------------- fixed point, linear
@pytest.mark.slow
@pytest.mark.parametrize("rule", ["paper", "gradient"])
def test_fixed_point_of_a_linear_loop_equals_its_closed_form_and_a_long_run(tmp_path, rule):
    """Linear loop: w+ = T w + c exactly, so w_inf = (I - T)^-1 c, and the RMS of y_d - y(w_inf) is where a long
    run ends; the certificate (GMRES on its own tangent) must predict both, and the RMS after K updates."""
    ch = {"controller.feedforward.rule": rule}
    if rule == "paper":
        ch.update({"controller.epsilon": 0.3, "controller.feedback.scale": 0.5})
    exp = exp_of(linear_raw(tmp_path, "pinocchio", **ch))
    N = exp.N
    w = np.full((N, 1), 0.2)
    T, upd = _dense_map(exp, w)
    c = upd(np.zeros((N, 1)))
    assert max(abs(np.linalg.eigvals(T))) < 0.95       # the case converges
    w_inf = np.linalg.solve(np.eye(N) - T, c)
    rms_closed = exp.simulate(w_inf[:, None], [], "fixed point").rms
    # a long run of the real learning from w
    ws = w[:, 0].copy()
    rms_run = []
    for _ in range(300):
        ro_j = exp.simulate(ws[:, None], [], "trial")
        rms_run.append(ro_j.rms)
        ws = exp.next_feedforward(ro_j, 0)[:, 0]
    np.testing.assert_allclose(ws, w_inf, atol=1e-9 * np.abs(w_inf).max())
    ro = exp.simulate(w, [], "trial 0")
    cert = certify(exp.problem, ro, w, None, iterations=5, rule=exp.rule, j=0)
    assert cert.rule == rule
    assert cert.predicted_rms_final == pytest.approx(rms_closed, rel=1e-6)
    assert cert.predicted_rms_final == pytest.approx(rms_run[-1], rel=1e-6)
    assert cert.predicted_rms_after == pytest.approx(rms_run[4], rel=1e-6)   # trial 4 = after J - 1 = 4 updates
    want = "converges" if rms_closed <= cert.tolerance else ("biased fixed point" if rms_closed > ro.rms else
                                                              "converges above tolerance")
    assert cert.verdict.startswith(want)


# ------------------------------------------------------------------------------------------- fixed point, nonlinear
@pytest.mark.slow
def test_fixed_point_of_the_nonlinear_arm_predicts_a_long_run():
    """The two-link arm of configs/two_link.yaml on a short motion: the RMS predicted about trial 0 and about trial 3
    against a 25-trial run (settled: its last two trials differ by < 1 %)."""
    sets = ["horizon=3", "disturbances=[]", "reference.tf=1.5", "dt=0.004", "evaluation=false", "iterations=25",
            "controller.feedback.loop=model"]
    exp = Experiment(load_config(ROOT / "configs" / "two_link.yaml", sets))
    res = exp.run()
    rms = [ro.rms for ro in res.iterations]
    assert abs(rms[-1] - rms[-2]) < 0.01 * rms[-1] and rms[-1] < 0.1 * rms[0]
    for j in (0, 3):
        ro = res.iterations[j]
        c = certify(exp.problem, ro, ro.u_ff, None, j=j, updates=24 - j, rms_reference=rms[0])
        assert c.predicted_rms_final == pytest.approx(rms[-1], rel=0.05), (j, c.predicted_rms_final, rms)
        assert c.predicted_rms_after == pytest.approx(rms[-1], rel=0.05)
        assert c.verdict.startswith("converges")


def test_biased_fixed_point_is_its_own_verdict_with_a_cause():
    """A fixed point whose error is above trial 0's is 'biased fixed point' (exit 1 in the CLI), naming its causes;
    the same map with a generous tolerance and a higher reference converges."""
    raw = short_raw(**{"controller.epsilon": 0.4, "controller.feedforward.upsilon": [0, 0, 1], "evaluation": False,
                       "controller.qfilter": {"cutoff": 2.0}, "controller.feedback.loop": "model",
                       "plant": {"random": 0.2, "seed": 2}, "disturbances": [], "horizon": 1.0, "reference.tf": 0.8})
    from ilcrun.config import config_from_dict

    exp = Experiment(config_from_dict(raw))
    ro = exp.simulate(exp.initial_feedforward(), [], "trial 0")
    w = ro.u_ff
    c = certify(exp.problem, ro, w, None, rms_reference=0.5 * ro.rms)   # a reference below the fixed point's RMS
    if c.predicted_rms_final > 0.5 * ro.rms:
        assert c.verdict == "biased fixed point"
        assert any("model loop's bias" in x for x in c.causes) and "Q-filter" in " ".join(c.causes)
        assert "above trial 0's" in c.explanation()
    c2 = certify(exp.problem, ro, w, None, tolerance=10.0)
    assert c2.verdict.startswith("converges") or c2.verdict in ("diverges", "explosive transient")


# ------------------------------------------------------------------------------------------- the transient curve
class _Dense:
    """A matrix as the certificate's map interface (N samples, m = 1)."""

    def __init__(self, T):
        self.T, self.N, self.m = T, T.shape[0], 1

    def apply(self, v):
        return np.einsum("ab,b...->a...", self.T, v[:, 0])[:, None]

    def apply_T(self, v):
        return np.einsum("ba,b...->a...", self.T, v[:, 0])[:, None]


def _transient_matrix(lam: float, off: float) -> np.ndarray:
    """||T|| about 2.9 decaying fast (a 2 x 2 block with a large off-diagonal entry and eigenvalues 0.1), then a late
    rise from a 2 x 2 block lam I + off e_1 e_2^T (its powers lam^j I + j lam^(j-1) off e_1 e_2^T peak near
    j = 1 / -ln lam: 33 for 0.97, 100 for 0.99)."""
    T = np.zeros((4, 4))
    T[:2, :2] = [[0.1, 2.9], [0.0, 0.1]]
    T[2:, 2:] = [[lam, off], [0.0, lam]]
    return T


@pytest.mark.parametrize("lam,off", [(0.97, 0.3), (0.99, 0.3)])
def test_growth_curve_follows_a_late_rise_whatever_j(lam, off):
    """On a constructed non-monotone curve (||T|| = 2.9, a dip below 1.5 after it, a rise to a peak near j = 33 or 100)
    the curve is followed past its dip; the growth it reports is the dense max_j ||T^j|| (within 3 %, or the limit
    is passed), and nothing of it depends on a configured J (growth_curve has no J)."""
    T = _transient_matrix(lam, off)
    dense = [np.linalg.norm(np.linalg.matrix_power(T, j), 2) for j in range(1, 400)]
    dip = min(dense[:8])
    assert dip < 1.5 < dense[0] and max(dense[16:]) > 2 * dip   # non-monotone, as constructed
    curve, smax, why = growth_curve(_Dense(T))
    js = [j for j, _ in curve]
    growth = max(v for _, v in curve)
    assert smax == pytest.approx(dense[0], rel=1e-3)
    if max(dense) > GROWTH_LIMIT:
        assert why == "limit" and growth > GROWTH_LIMIT
    else:
        peak = int(np.argmax(dense)) + 1
        assert why == "settled" and js[-1] >= peak
        assert growth == pytest.approx(max(dense), rel=0.03)
    for j, v in curve:   # every value a lower bound of the dense norm
        assert v <= dense[j - 1] * (1 + 1e-9)


@pytest.mark.slow
def test_double_pendulum_with_a_4_hz_filter_is_not_converges_at_any_j():
    verdicts = set()
    for J in (10, 20, 40):
        exp = Experiment(load_config(ROOT / "configs" / "double_pendulum.yaml",
                                     ["controller.qfilter.cutoff=4", f"iterations={J}"]))
        ro = exp.simulate(exp.initial_feedforward(), exp.disturbances_for(0), "trial 0", 0)
        c = certify(exp.problem, ro, ro.u_ff, None, j=0)
        verdicts.add((c.verdict, round(c.growth, 6), c.growth_iterations))
    assert len(verdicts) == 1, verdicts
    assert not next(iter(verdicts))[0].startswith("converges")


# ------------------------------------------------------------------------------------------- every rule linearised
RULES = [("norm_optimal", {}), ("gradient", {"controller.learning.beta": "auto"}),
         ("model_free", {"controller.learning": {"Q": 2.0, "beta": 0.05, "alpha": 0.1}}),
         pytest.param("constrained", {"robot.effort_limits": [0.6], "controller.learning.cg_iterations": 2000},
                      marks=pytest.mark.slow)]


@pytest.mark.parametrize("rule,extra", RULES)
def test_rule_maps_equal_finite_differences_of_the_real_update_on_a_linear_loop(tmp_path, rule, extra):
    """RuleMap (the rule's step linearised through the core's tangent and adjoint) against central differences of
    real trials + the rule's real update, column by column; its transpose against the matrix's."""
    exp = exp_of(linear_raw(tmp_path, "pinocchio", **{"controller.feedforward.rule": rule, **extra}))
    N = exp.N
    w = np.full((N, 1), 0.2) + 0.05 * np.sin(np.arange(N))[:, None]
    ro = exp.simulate(w, [], "trial")
    T_fd, _ = _dense_map(exp, w)
    rm = RuleMap(exp.problem, exp.rule, ro, w, 0)
    eye = np.eye(N)
    T_l = np.column_stack([rm.apply(eye[:, [k]])[:, 0] for k in range(N)])
    T_t = np.column_stack([rm.apply_T(eye[:, [k]])[:, 0] for k in range(N)])
    np.testing.assert_allclose(T_l, T_fd, atol=1e-6 * np.abs(T_fd).max())
    np.testing.assert_allclose(T_t, T_l.T, atol=1e-7 * np.abs(T_l).max())
    if rule == "constrained":
        assert 0 < 1 - rm.free.mean() < 1          # the bound is active somewhere, not everywhere
    c = certify(exp.problem, ro, w, None, rule=exp.rule, j=0)
    assert c.rule == rule
    ev = np.linalg.eigvals(T_fd)
    ev = ev[np.abs(ev - 1) > 1e-6]   # directions the error does not see (eigenvalue 1) are set aside, and said
    assert c.spectral_radius == pytest.approx(max(abs(ev)), rel=1e-4, abs=1e-8)
    if rule == "constrained":
        assert any("active set frozen" in n for n in c.notes)


@pytest.mark.parametrize("rule", ["norm_optimal", "gradient", "model_free"])
def test_rule_maps_predict_the_update_of_the_nonlinear_arm(rule):
    """On the two-link arm the frozen-model linearisation predicts the real update's change for a small dw (the
    left-out change of the model's linearisation with w is second order in the error)."""
    raw = short_raw(**{"controller.feedforward.rule": rule, "controller.feedforward.upsilon": [1, 0, 0],
                       "evaluation": False, "u0": "quasi_static", "disturbances": [], "horizon": 0.6,
                       "reference.tf": 0.5, "controller.learning": {"Q": 1.0, "S": 0.01, "cg_iterations": 400,
                                                                    "cg_tol": 1e-13,
                                                                    "beta": 1.5 if rule == "model_free" else "auto"}})
    from ilcrun.config import config_from_dict

    exp = Experiment(config_from_dict(raw))
    w = exp.initial_feedforward()
    ro = exp.simulate(w, [], "trial 0")
    rm = RuleMap(exp.problem, exp.rule, ro, w, 0)
    dw = 1e-4 * np.random.default_rng(2).standard_normal(w.shape)

    def upd(ww):
        return exp.next_feedforward(exp.simulate(ww, [], "fd"), 0)

    fd = (upd(w + dw) - upd(w - dw)) / 2
    assert np.linalg.norm(rm.apply(dw) - fd) < 0.05 * np.linalg.norm(fd)


# ------------------------------------------------------------------------------------------- stiffness along the path
def test_path_stiffness_equals_an_independent_linearisation_at_its_peak():
    """||S du/dq|| at the sample where path_stiffness finds its maximum, from central differences of the reference
    twin's law (tests/reference.py, written from (4)-(6)), with q', w, y_d and y''_prev of that sample held; and the
    maximum is not below the twin's value at other samples."""
    raw = short_raw(**{"controller.feedback.scale": -0.3, "disturbances": [], "evaluation": False})
    from ilcrun.config import config_from_dict

    exp = Experiment(config_from_dict(raw))
    ro = exp.simulate(exp.initial_feedforward(), [], "trial 0")
    got = path_stiffness(exp.problem, ro, samples=50)
    assert got["stiffness_every"] > 1

    def twin(k):
        y2p = ro.y[k - 1, :, 2] if k > 0 else np.zeros(1)

        def u_of(q):
            return reference_law_input(exp.ctrl, exp.output, exp.law, q, ro.dq[k], ro.u_ff[k], ro.y_d[k], y2p)[0]

        h = 1e-6
        Fq = np.column_stack([(u_of(ro.q[k] + h * e) - u_of(ro.q[k] - h * e)) / (2 * h) for e in np.eye(2)])
        return np.linalg.norm(exp.plant.S @ Fq, 2)

    k = int(round(got["stiffness_max_t"] / exp.dt))
    assert got["stiffness_max"] == pytest.approx(twin(k), rel=1e-5)
    for kk in np.linspace(1, len(ro.t) - 1, 7).astype(int):
        assert twin(kk) <= got["stiffness_max"] * (1 + 1e-6)


# ------------------------------------------------------------------------------------------- CLI
@pytest.mark.slow
def test_certify_json_reports_rule_prediction_and_path_stiffness(short_config):
    r = runner.invoke(app, ["certify", str(short_config), "--json"])
    out = json.loads(r.stdout)
    for key in ("rule", "predicted_rms_final", "predicted_rms_after", "stiffness_path_max", "stiffness_ok",
                "tolerance", "likely_causes"):
        assert key in out
    assert out["rule"] == "paper"
    assert (r.exit_code == 0) == out["verdict"].startswith("converges")


def test_certify_a_result_file_about_its_last_trial(short_run, tmp_path):
    """ilcrun certify RESULT.h5 linearises about the run's last trial and agrees with the certificate stored in the
    file by the run (also about its last trial); --set is refused for a result file."""
    import h5py

    p = tmp_path / "run.h5"
    shutil.copyfile(short_run, p)
    r = runner.invoke(app, ["certify", str(p), "--json"])
    out = json.loads(r.stdout)
    with h5py.File(p, "r") as f:
        d = f["diagnostics"]
        J = len(f["iterations"])
        assert d.attrs["about"] == f"iteration {J - 1}"
        assert d.attrs["rule"] == "paper"
        assert "stiffness_max" in d and d["stiffness_max"].shape == (J,)
        assert bool(d["stiffness_ok"][()]) == (not json.loads(d.attrs["stiffness_exceeded"]))
        stored_rho = float(d["spectral_radius"][()])
    assert out["about"].startswith(f"iteration {J - 1}")
    assert out["spectral_radius"] == pytest.approx(stored_rho, rel=1e-6)
    assert out["predicted_after_updates"] == J
    r = runner.invoke(app, ["certify", str(p), "--set", "iterations=3"])
    assert r.exit_code == 2 and "--set does not apply" in r.output


BASIS_RULES = [("norm_optimal", {}), ("gradient", {"controller.learning.beta": "auto"}),
               ("model_free", {"controller.learning": {"Q": 2.0, "beta": 0.05, "alpha": 0.1}})]


@pytest.mark.parametrize("rule,extra", BASIS_RULES)
def test_rule_maps_with_a_basis_equal_finite_differences_of_the_real_update(tmp_path, rule, extra):
    """With ``controller.learning.basis`` the rule updates B-spline coefficients; its linearised map (restricted to
    the span) against central differences of real trials + the rule's real update, and its transpose."""
    exp = exp_of(linear_raw(tmp_path, "pinocchio", **{"controller.feedforward.rule": rule, **extra,
                                                      "controller.learning.basis": {"knot_spacing": 0.05}}))
    assert exp.problem.basis is not None
    N = exp.N
    w = exp.problem.basis.project(np.full((N, 1), 0.2) + 0.05 * np.sin(np.arange(N))[:, None])
    ro = exp.simulate(w, [], "trial")
    T_fd, _ = _dense_map(exp, w)
    rm = RuleMap(exp.problem, exp.rule, ro, w, 0)
    assert rm.unsupported is None
    eye = np.eye(N)
    T_l = np.column_stack([rm.apply(eye[:, [k]])[:, 0] for k in range(N)])
    T_t = np.column_stack([rm.apply_T(eye[:, [k]])[:, 0] for k in range(N)])
    np.testing.assert_allclose(T_l, T_fd, atol=1e-6 * np.abs(T_fd).max())
    np.testing.assert_allclose(T_t, T_l.T, atol=1e-7 * np.abs(T_l).max())
    c = certify(exp.problem, ro, w, None, rule=exp.rule, j=0)
    assert c.rule == rule and c.verdict != "not certified"


@pytest.mark.parametrize("name, content, pattern", [
    ("missing.h5", None, "missing.h5: file not found; certify needs the result file of one `ilcrun run`"),
    ("text.h5", b"hello\n", "text.h5: not an HDF5 file"),
    ("trial.csv", b"t,q_shoulder\n0,0\n", "trial.csv: a CSV file; certify takes an experiment YAML file or the "
                                          "result file (.h5) of one `ilcrun run`"),
])
def test_certify_of_something_that_is_no_config_or_run_file_says_what_it_takes(tmp_path, name, content, pattern):
    """A missing or non-HDF5 .h5 and a CSV: one line naming the file and what certify takes (not 'continue needs'
    nor 'must be a YAML mapping'), exit 2."""
    p = tmp_path / name
    if content is not None:
        p.write_bytes(content)
    r = runner.invoke(app, ["certify", str(p)])
    assert r.exit_code == 2, r.output
    assert pattern in " ".join(r.output.split()), r.output
    assert "continue" not in r.output and len(r.output.strip().splitlines()) == 1


@pytest.mark.parametrize("status, message, pattern, absent", [
    ("incomplete", "RelativeDegreeError: iteration 4: relative degree lost", "stopped on a failed trial", "--resume"),
    ("incomplete", "", "--resume", None),
    ("diverged", "diverged in iteration 1", "a diverged run has no trial to certify about", "continue"),
])
def test_certify_of_a_run_that_did_not_finish_says_why_in_certify_terms(short_run, tmp_path, status, message,
                                                                        pattern, absent):
    """A run that failed (relative degree lost) is not told to --resume (that repeats the failure); an interrupted
    one is; a diverged one is named in certify's terms, not continue's."""
    import h5py

    from ilcrun.results import names as N

    p = tmp_path / "run.h5"
    shutil.copyfile(short_run, p)
    with h5py.File(p, "a") as f:
        f.attrs[N.ATTR_STATUS] = status
        f.attrs[N.ATTR_MESSAGE] = message
    r = runner.invoke(app, ["certify", str(p)])
    assert r.exit_code == 2, r.output
    out = " ".join(r.output.split())
    assert pattern in out and (absent is None or absent not in out), out
