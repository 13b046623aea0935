"""Feedback kinds that need no D^-1 (controller.feedback.kind: pd | state, ilcrun.law.feedback) and the
relative-degree rule per law.

The linearisation checks are independent of the code under test: the open loop from Pinocchio's
computeABADerivatives on the arm's model (springs and dampers added by hand), the feedback's Jacobian written by
hand from the config's gains, the sampled closed loop (input held over dt) from the matrix exponential of the
augmented system, and the LQR gain from scipy's Riccati solver on that open loop.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yaml
from scipy import linalg

from ilcrun.config.loaded import config_from_dict
from ilcrun.errors import ConfigError, RelativeDegreeError
from ilcrun.experiment.build import build_problem
from ilcrun.law.feedback import law_uses_D_inverse

ROOT = Path(__file__).resolve().parents[1]


def soft_raw(**fb) -> dict:
    """configs/two_link.yaml with softer springs [0.2, 0.2] and y_f = pi/4 (its quasi-static path crosses D = 0),
    no disturbance, no evaluation, the paper's gain rule, no Q-filter; ``fb`` updates controller.feedback."""
    raw = yaml.safe_load((ROOT / "configs" / "two_link.yaml").read_text())
    raw["robot"]["urdf"] = str(ROOT / "ilcrun" / "robots" / "two_link.urdf")
    raw["robot"]["stiffness"] = [0.2, 0.2]
    raw["reference"]["yf"] = ["pi/4"]
    raw.pop("disturbances")
    raw["evaluation"] = False
    raw["controller"]["gain_rule"] = "paper"
    raw["controller"]["qfilter"] = None
    raw["controller"]["feedback"].update(fb)
    return raw


def problem_of(raw, **sim):
    raw = copy.deepcopy(raw)
    raw["simulation"] = dict(sim) or {"backend": "pinocchio"}
    return build_problem(config_from_dict(raw, ROOT / "configs"))


def open_loop_pinocchio(arm, q):
    """Continuous open loop at rest (q, 0) with the static input: A = [[0, I], [dqdd/dq, dqdd/dv]], B = [0; M^-1 S]
    from pin.computeABADerivatives at the total torque G(q) of the rest point, the derivatives of the joint springs
    K (q_rest - q) and dampers -H q' in that torque added by hand (-M^-1 K, -M^-1 H)."""
    n = arm.n
    v = np.zeros(n)
    tau = pin.computeGeneralizedGravity(arm.model, arm.data, q)  # the total torque S u + K (q_rest - q) at rest
    dq, dv, Minv = pin.computeABADerivatives(arm.model, arm.data, q, v, tau)
    Minv = np.array(Minv)
    Minv = np.triu(Minv) + np.triu(Minv, 1).T
    A = np.block([[np.zeros((n, n)), np.eye(n)],
                  [np.array(dq) - Minv @ np.diag(arm.K), np.array(dv) - Minv @ np.diag(arm.H)]])
    B = np.vstack([np.zeros((n, arm.m)), Minv @ arm.S])
    return A, B


def static_residual(arm, q):
    """Passive rows of G(q) + K (q - q_rest): zero at an equilibrium."""
    t = pin.computeGeneralizedGravity(arm.model, arm.data, q) + arm.K * (q - arm.q_rest)
    passive = np.ones(arm.n, dtype=bool)
    passive[np.flatnonzero(arm.S.any(axis=1))] = False
    return float(np.abs(t[passive]).max())


def sampled(A, B, F, dt):
    """x_{k+1} = Phi x_k for u_k = F x_k held over dt: Phi = E11 + E12 F with E = expm([[A, B], [0, 0]] dt)."""
    nx, m = B.shape
    E = linalg.expm(np.block([[A, B], [np.zeros((m, nx + m))]]) * dt)
    return E[:nx, :nx] + E[:nx, nx:] @ F


@pytest.mark.parametrize("kind", ["pd", "state_given", "state_lqr"])
def test_linearisation_at_the_equilibrium_matches_an_independent_one(kind):
    from ilcrun.analysis.stability import analyze

    fb = {"loop": "model", "scale": 0.8}
    if kind == "pd":
        fb.update(kind="pd", kp=1.5, kd=0.4)
    elif kind == "state_given":
        fb.update(kind="state", gains=[[2.0, -0.5, 0.7, 0.1]])
    else:
        fb.update(kind="state", lqr={"q": [10, 1, 1, 1], "r": 0.5})
    raw = soft_raw(**fb)
    raw["robot"]["stiffness"] = [0.5, 0.5]   # the shipped springs: the final pose is open-loop stable
    pr = problem_of(raw)
    rep = analyze(pr)
    arm = pr.ctrl
    n = arm.n
    q = rep.q_eq
    assert static_residual(arm, q) < 1e-9 and abs(q.sum() - np.pi / 4) < 1e-9
    A, B = open_loop_pinocchio(arm, q)
    g = 0.8
    if kind == "pd":
        Ks = np.array([[1.5, 0.0, 0.4, 0.0]])          # [kp S^T, kd S^T], shoulder actuated
    elif kind == "state_given":
        Ks = np.array([[2.0, -0.5, 0.7, 0.1]])
    else:
        P = linalg.solve_continuous_are(A, B, np.diag([10.0, 1, 1, 1]), np.array([[0.5]]))
        Ks = (B.T @ P) / 0.5
        np.testing.assert_allclose(pr.law.fb_gain, Ks, rtol=1e-6, atol=1e-8)
    F = -g * Ks
    # the core's discrete step map against the sampled independent closed loop
    np.testing.assert_allclose(rep.A_closed, sampled(A, B, F, pr.dt), atol=2e-7)
    # continuous equivalents log(z)/dt of the core's step against those of the sampled loop, and against the
    # continuous A - B g K_s to the first-order effect of holding u over dt (|lambda| dt / 2 relative)
    zs = np.log(np.linalg.eigvals(sampled(A, B, F, pr.dt)).astype(complex)) / pr.dt
    np.testing.assert_allclose(np.sort_complex(rep.eig_closed), np.sort_complex(zs), atol=1e-5 * np.abs(zs).max())
    eig = np.sort_complex(np.linalg.eigvals(A + B @ F))
    np.testing.assert_allclose(np.sort_complex(rep.eig_closed), eig, rtol=np.abs(eig).max() * pr.dt)
    # the stiffness the feedback adds: ||S g K_s[:, :n]||_2 (pd: g max kp)
    want = g * 1.5 if kind == "pd" else float(np.linalg.norm(arm.S @ (g * Ks[:, :n]), 2))
    assert rep.stiffness_distance == pytest.approx(want, rel=1e-6)
    assert rep.stable_closed == bool(np.all(eig.real < 0))


def test_pd_stiffness_is_the_largest_kp_with_two_inputs():
    from ilcrun.analysis.stability import analyze

    raw = yaml.safe_load((ROOT / "configs" / "three_link_two_motors.yaml").read_text())
    raw["robot"]["urdf"] = str(ROOT / "ilcrun" / "robots" / Path(raw["robot"]["urdf"]).name)
    raw["controller"]["gain_rule"] = "paper"
    raw["controller"]["feedback"].update(kind="pd", kp=[1.0, 2.5], kd=[0.2, 0.1], scale=0.6)
    pr = problem_of(raw)
    rep = analyze(pr)
    assert rep.stiffness_distance == pytest.approx(0.6 * 2.5, rel=1e-6)
    # F_q = -g Kp S^T: K_fb = K + g S Kp S^T
    Kp = np.diag([1.0, 2.5])
    np.testing.assert_allclose(rep.K_closed, rep.K_open + 0.6 * pr.ctrl.S @ Kp @ pr.ctrl.S.T, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["pd", "state"])
def test_both_backends_agree_on_a_trial(kind):
    fb = {"kind": kind, "loop": "model"}
    if kind == "pd":
        fb.update(kp=1.5, kd=0.3)
    raw = soft_raw(**fb)
    raw["horizon"] = 5.0
    ros = {}
    for be in ("pinocchio", "casadi"):
        pr = problem_of(raw, backend=be)
        loop = pr.closed_loop()
        assert loop.backend == be
        w = pr.initial_feedforward() + 0.05 * np.sin(np.arange(pr.N)[:, None] * 0.01)
        ros[be] = loop.trial([w])[0]
    a, b = ros["pinocchio"], ros["casadi"]
    assert not a.diverged and not b.diverged
    for name in ("q", "dq", "u", "D"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-9, rtol=0)
    assert np.abs(a.u_fb).max() > 1e-3   # the feedback acts


def test_pd_trial_input_is_the_pd_law_about_the_quasi_static_path():
    """u_k = w_k + g (kp (q*_1 - q_1) + kd (q*_1' - q_1')) at every sample, q* from the quasi-static path."""
    raw = soft_raw(kind="pd", kp=1.5, kd=0.3, scale=0.5, loop="model")
    raw["horizon"], raw["dt"], raw["reference"]["tf"] = 2.0, 0.004, 1.5
    pr = problem_of(raw)
    path = pr.quasi_static_path()
    w = path.input_on(pr.t, pr.reference)
    ro = pr.closed_loop().trial([w])[0]
    qs = np.interp(ro.t, path.at, path.q[:, 0])
    dqs = np.gradient(qs, ro.t)
    u = w[:, 0] + 0.5 * (1.5 * (qs - ro.q[:, 0]) + 0.3 * (dqs - ro.dq[:, 0]))
    assert np.abs(ro.u[:, 0] - u).max() < 5e-3 * max(1.0, np.abs(ro.u).max())


def test_law_uses_D_inverse_per_law():
    def law(**fb):
        rule = fb.pop("_rule", "paper")
        return build_problem(config_from_dict(_with_rule(soft_raw(**fb), rule), ROOT / "configs")).law

    assert law_uses_D_inverse(law())                                      # paper feedback and (6)
    assert law_uses_D_inverse(law(kind="pd", kp=1.0))                     # pd feedback, but Lff of (6)
    assert not law_uses_D_inverse(law(kind="pd", kp=1.0, _rule="norm_optimal"))
    assert not law_uses_D_inverse(law(kind="state", _rule="arimoto"))
    assert law_uses_D_inverse(law(_rule="norm_optimal"))                  # paper feedback (6)
    assert not law_uses_D_inverse(law(enabled=False, _rule="gradient"))


def _with_rule(raw, rule):
    raw["controller"]["feedforward"]["rule"] = rule
    if rule == "arimoto":
        raw["controller"]["feedforward"]["upsilon"] = [1, 0.1]
    return raw


@pytest.mark.slow
def test_relative_degree_rule_per_law_on_the_soft_two_link():
    """The paper's feedback stops at the D crossing; a pd with norm_optimal runs through it and records it."""
    from ilcrun.experiment.experiment import Experiment

    raw = soft_raw(scale=0.5)
    raw["iterations"] = 1
    raw["safety"] = {"enabled": False}  # else its runaway leaves the safety envelope (|q'| > 30 rad/s) first
    with pytest.raises(RelativeDegreeError, match="relative degree lost"):
        Experiment(config_from_dict(copy.deepcopy(raw), ROOT / "configs")).run()
    raw = soft_raw(kind="pd", kp=1.5, kd=0.1, loop="model")
    raw["controller"]["feedforward"].update(rule="norm_optimal", upsilon=[1, 0, 0])
    raw["iterations"] = 3
    res = Experiment(config_from_dict(raw, ROOT / "configs")).run()
    assert res.status == "complete", res.message
    assert len(res.iterations) == 3
    for ro in res.iterations:
        assert not ro.diverged and ro.d_crossings
        k, t = ro.d_crossings[0]
        assert np.sign(ro.D[k, 0, 0]) != np.sign(ro.D[k + 1, 0, 0]) and t == ro.t[k]
    assert res.iterations[-1].rms < 0.2 * res.iterations[0].rms


def test_config_errors_are_one_line():
    with pytest.raises(ConfigError, match="controller.feedback.kp: required"):
        problem_of(soft_raw(kind="pd"))
    with pytest.raises(ConfigError, match="controller.feedback.gains has shape"):
        problem_of(soft_raw(kind="state", gains=[[1.0, 2.0]]))
    with pytest.raises(ConfigError, match="controller.feedback.kd"):
        problem_of(soft_raw(kind="pd", kp=1.0, kd=[1.0, 2.0]))


@pytest.mark.parametrize("kind", ["pd", "state"])
def test_kappa_rule_scales_the_feedback_gain(kind):
    """gain_rule kappa on a pd / state feedback: the largest positive grid scale g with g ||S K_s[:, :n]|| <= kappa
    (pd: g kp) whose final equilibrium is stable."""
    fb = {"kind": kind, "loop": "model"}
    fb.update({"kp": 1.5, "kd": 0.3} if kind == "pd" else {"gains": [[2.0, -0.5, 0.7, 0.1]]})
    raw = soft_raw(**fb)
    raw["robot"]["stiffness"] = [0.5, 0.5]
    raw["controller"]["gain_rule"] = "kappa"
    raw["controller"]["kappa"] = 1.0
    raw["controller"]["kappa_search"] = {"scale_min": -1.0, "scale_max": 1.0, "num": 21}
    pr = problem_of(raw)
    g = pr.law.scale_fb
    stiff = 1.5 if kind == "pd" else float(np.hypot(2.0, 0.5))   # ||S K_s[:, :n]||_2 by hand
    assert 0 < g and g * stiff <= 1.0 + 1e-12    # within kappa
    assert (g + 0.1) * stiff > 1.0               # the largest such grid point


@pytest.mark.parametrize("backend", ["pinocchio", "casadi"])
def test_a_lockstep_batch_of_paper_and_pd_lanes_runs_each_lane_as_alone(backend):
    from ilcrun.loop.closed_loop import ClosedLoop

    def prob(**fb):
        raw = soft_raw(**fb)
        raw["robot"]["stiffness"] = [0.5, 0.5]
        raw["horizon"], raw["dt"], raw["reference"]["tf"] = 1.0, 0.005, 0.8
        return problem_of(raw, backend=backend)

    probs = [prob(scale=-0.5), prob(kind="pd", kp=1.0, kd=0.2, loop="model"), prob(kind="state", loop="model")]
    lanes = [p.lane() for p in probs]
    ws = [p.initial_feedforward() for p in probs]
    together = ClosedLoop(lanes).trial(ws)
    for lane, w, ro in zip(lanes, ws, together):
        alone = ClosedLoop([lane]).trial([w])[0]
        assert not alone.diverged
        np.testing.assert_allclose(ro.q, alone.q, atol=1e-12, rtol=0)
        np.testing.assert_allclose(ro.u, alone.u, atol=1e-12, rtol=0)
    assert np.abs(together[1].u - together[0].u).max() > 1e-3   # the kinds act differently


@pytest.mark.parametrize("kind", ["pd", "state"])
def test_the_certificate_tangent_predicts_pd_and_state_trials(kind):
    """The trial map's tangent (certificate, rules) through a pd / state feedback against central differences of
    real trials and updates (tests/reference.py)."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from reference import assert_trial_map_predicts

    fb = {"kind": kind, "loop": "model"}
    if kind == "pd":
        fb.update(kp=1.0, kd=0.2)
    raw = soft_raw(**fb)
    raw["robot"]["stiffness"] = [0.5, 0.5]
    raw["horizon"], raw["dt"], raw["reference"]["tf"] = 1.5, 0.005, 1.0
    pr = problem_of(raw)
    assert_trial_map_predicts(pr, pr.initial_feedforward(), 3)


@pytest.mark.slow
def test_run_of_a_pd_law_through_the_D_crossing_end_to_end(tmp_path):
    """`ilcrun run` of the soft case with a pd feedback and norm_optimal: exit 0, every trial in the file with its
    D crossings recorded; the same with the paper's feedback stops with the relative-degree verdict (exit 1)."""
    import h5py
    from typer.testing import CliRunner

    from ilcrun.cli import app

    raw = soft_raw(kind="pd", kp=1.5, kd=0.1, loop="model")
    raw["controller"]["feedforward"].update(rule="norm_optimal", upsilon=[1, 0, 0])
    raw["iterations"] = 2
    cfg = tmp_path / "soft_pd.yaml"
    cfg.write_text(yaml.safe_dump(raw, sort_keys=False))
    out = tmp_path / "soft_pd.h5"
    r = CliRunner().invoke(app, ["run", str(cfg), "-q", "-o", str(out)])
    assert r.exit_code == 0, r.output
    with h5py.File(out) as f:
        for j in ("0000", "0001"):
            g = f["iterations"][j]
            crossings = json.loads(g.attrs["d_crossings"])
            k = crossings[0][0]
            assert np.sign(g["D"][k, 0, 0]) != np.sign(g["D"][k + 1, 0, 0])
    raw = soft_raw(scale=0.5)
    raw["iterations"] = 1
    cfg.write_text(yaml.safe_dump(raw, sort_keys=False))
    r = CliRunner().invoke(app, ["run", str(cfg), "-q", "-o", str(tmp_path / "paper.h5")])
    # the paper's feedback runs away: with the safety envelope (the default) it leaves it before the D crossing
    assert r.exit_code == 1 and "error: trial 0 left the safety envelope: joint shoulder" in r.output, r.output
    r = CliRunner().invoke(app, ["run", str(cfg), "-q", "-o", str(tmp_path / "paper2.h5"), "--set",
                                 "safety.enabled=false"])
    assert r.exit_code == 1 and "relative degree lost" in r.output, r.output


@pytest.mark.parametrize("kind, extra, field", [
    ("paper", {"kp": 1.0}, "kp"),
    ("paper", {"gains": [[1.0, 0.0, 0.0, 0.0]]}, "gains"),
    ("paper", {"lqr": {"q": 1.0}}, "lqr"),
    ("paper", {"kd": 0.5}, "kd"),
    ("pd", {"kp": 1.0, "gains": [[1.0, 0.0, 0.0, 0.0]]}, "gains"),
    ("pd", {"kp": 1.0, "lqr": {"r": 2.0}}, "lqr"),
    ("state", {"kp": 1.0}, "kp"),
    ("state", {"kd": 0.3}, "kd"),
])
def test_gains_of_another_feedback_kind_are_refused(kind, extra, field):
    """A gain that the configured kind does not use (kp under kind state, LQR weights under pd, ...) is bad input
    naming the field and the kind it belongs to, not silently ignored."""
    with pytest.raises(ConfigError, match=rf"controller\.feedback\.{field} = .*kind = '{kind}'"):
        problem_of(soft_raw(kind=kind, **extra))


def test_an_lqr_weight_without_a_finite_riccati_solution_is_one_line_without_warnings():
    """q = 1e300: scipy's Riccati solver fails (after a RuntimeWarning of its own): one ConfigError line, no warning
    printed above it."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ConfigError, match="controller.feedback.lqr: the Riccati equation"):
            problem_of(soft_raw(kind="state", lqr={"q": 1e300}))
