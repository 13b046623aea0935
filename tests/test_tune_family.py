"""ilcrun tune beyond the paper's law (issue 22): across a D crossing it returns a law without D^-1 that learns; on an
impossible problem it exits 1 naming the binding constraint with its number; no law it returns leaves the safety
envelope in any trial, on a problem where the naive laws do."""

from __future__ import annotations

import copy
import math
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import config_from_dict, load_config
from ilcrun.experiment.experiment import Experiment
from ilcrun.law.feedback import law_uses_D_inverse
from ilcrun.tuning.search import tune

ROOT = Path(__file__).resolve().parents[1]
BEYOND = ROOT / "configs" / "beyond"
runner = CliRunner()
# the soft two-link arm on a shorter horizon and a coarser step (the crossing at t = 2.49 s of the 3 s motion stays)
SHORT_SOFT = ["horizon=5", "dt=0.002", "iterations=4", "disturbances=[]"]


def _rerun(res, base: Path):
    """The tuned YAML run as written (a fresh experiment from its text)."""
    exp = Experiment(config_from_dict(yaml.safe_load(res.yaml_text), base_dir=base))
    return exp, exp.run()


def _inside_one_turn(result, dq_max: float = 30.0) -> bool:
    """Every sample of every trial within |q| <= 2 pi and |q'| <= dq_max (the default envelope of these arms, whose
    URDFs give wide limits), checked on the recorded arrays."""
    for ro in result.iterations:
        if not (np.isfinite(ro.q).all() and np.abs(ro.q).max() <= 2 * np.pi and np.abs(ro.dq).max() <= dq_max):
            return False
    return True


@pytest.mark.slow
def test_soft_two_link_tunes_to_a_law_without_D_inverse_that_learns_across_the_crossing():
    lc = load_config(BEYOND / "soft_two_link.yaml", SHORT_SOFT)
    res = tune(lc, budget=math.inf)
    c = res.chosen
    exp, got = _rerun(res, BEYOND)
    assert not law_uses_D_inverse(exp.law)
    assert exp.cfg.controller.feedback.kind in ("pd", "state") and exp.cfg.controller.feedforward.rule != "paper"
    assert c.verdict.startswith("converges") and c.stiffness_distance <= lc.config.controller.kappa
    # learns: the tuned file's own run, as the header says, falls by more than an order of magnitude in 4 trials
    np.testing.assert_allclose(got.rms, c.rms, rtol=1e-3)
    assert got.status == "complete" and got.rms[-1] <= 0.1 * got.rms[0]
    assert _inside_one_turn(got)
    # and it does cross D = 0: D = -m2 l1 a2 cos q2 / det M changes sign where the elbow passes -pi/2 (the closed form
    # of the two-link arm, not the code's D): cos q2 changes sign along the learnt trial
    cq2 = np.cos(got.iterations[-1].q[:, 1])
    assert cq2.max() > 0 > cq2.min()
    # the problem is kept: everything but the controller section and u0
    a, b = copy.deepcopy(lc.raw), copy.deepcopy(res.raw)
    for d in (a, b):
        d.pop("u0", None)
        d["controller"] = {"kappa": d["controller"].get("kappa")}
    assert a == b


def _static_stiffness(lc, kp: float) -> np.ndarray:
    """K + dG/dq + S kp S^T at the final pose of the two-link arm, by finite differences of Pinocchio's gravity torque
    (an independent static balance: y = q1 + q2 = y_f, passive row g_2(q) + K_2 q_2 = 0, solved by scipy)."""
    import pinocchio as pin
    from scipy.optimize import brentq

    exp = Experiment(lc)
    model = exp.ctrl.model
    data = model.createData()
    K = np.asarray(lc.config.robot.stiffness, dtype=float)
    yf = float(exp.y_d[-1, 0, 0])

    def g(q):
        return np.asarray(pin.computeGeneralizedGravity(model, data, np.asarray(q, dtype=float))).copy()

    def passive(q2):
        return g([yf - q2, q2])[1] + K[1] * q2
    grid = np.linspace(-3.0, 3.0, 601)
    vals = [passive(x) for x in grid]
    roots = [brentq(passive, grid[i], grid[i + 1]) for i in range(600) if vals[i] * vals[i + 1] < 0]
    q2 = min(roots, key=abs)  # the equilibrium the motion from rest reaches
    q = np.array([yf - q2, q2])
    h = 1e-6
    dG = np.column_stack([(g(q + h * e) - g(q - h * e)) / (2 * h) for e in np.eye(2)])
    return np.diag(K) + dG + np.diag([kp, 0.0])


@pytest.mark.slow
def test_impossible_kappa_exits_1_naming_the_binding_constraint(tmp_path):
    """The soft two-link arm with kappa = 0.05: its final pose is statically unstable (K + dG/dq has a negative
    eigenvalue), and no feedback adding at most 0.05 N m/rad of stiffness can hold it: exit 1, one error line naming
    the smallest ||K - K_fb|| of a stabilising gain (> kappa), no YAML written."""
    out = tmp_path / "no.yaml"
    r = runner.invoke(app, ["tune", str(BEYOND / "soft_two_link.yaml"), "-o", str(out), "-q",
                            "--set", "controller.kappa=0.05", *[a for s in SHORT_SOFT for a in ("--set", s)]])
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert r.exit_code == 1 and len(errors) == 1, r.output
    m = re.search(r"no stabilising feedback within kappa = 0\.05: .*the smallest \|\|K - K_fb\|\| of a stabilising pd "
                  r"gain is ([0-9.e+-]+)", errors[0])
    assert m, errors[0]
    d = float(m.group(1))
    assert d > 0.05
    assert not out.exists()
    # independent: with kp = kappa the static stiffness at the final pose is indefinite (unstable for any damping);
    # with the reported kp it is positive definite
    lc = load_config(BEYOND / "soft_two_link.yaml", SHORT_SOFT)
    assert np.linalg.eigvalsh(_static_stiffness(lc, 0.05)).min() < 0
    assert np.linalg.eigvalsh(_static_stiffness(lc, d)).min() > 0


@pytest.mark.slow
def test_no_returned_law_leaves_the_envelope_where_the_naive_ones_do():
    """The non-minimum-phase 3-link arm with an unstable final pose: the quasi-static input with most stabilising
    feedback laws spins the shoulder past one turn in trial 0; tune returns only a law whose every trial stays
    inside the envelope."""
    lc = load_config(BEYOND / "nmp_unstable.yaml", ["iterations=6"])
    res = tune(lc, budget=math.inf)
    assert res.unsafe, "the problem should make some naive candidates leave the envelope"
    assert any("left the safety envelope" in c.unsafe or "reaches" in c.unsafe for c in res.unsafe)
    exp, got = _rerun(res, BEYOND)
    assert got.status == "complete" and _inside_one_turn(got)
    assert got.rms[-1] <= 0.5 * got.rms[0]


def _short_exp(**changes):
    from conftest import short_raw

    raw = short_raw(**{"horizon": 1.5, **changes})
    raw["disturbances"] = []
    return Experiment(config_from_dict(raw, base_dir=ROOT))


def test_envelope_violation_names_the_trial_the_joint_the_time_and_the_value():
    from types import SimpleNamespace

    from ilcrun.tuning.candidates import envelope_violation

    exp = _short_exp()
    N, n = exp.N, exp.ctrl.n
    t = np.arange(N) * exp.dt

    def ro(q_at=None):
        q = np.zeros((N, n))
        if q_at is not None:
            q[q_at[0], q_at[1]] = q_at[2]
        return SimpleNamespace(t=t, q=q, dq=np.zeros((N, n)), u=np.zeros((N, 1)))
    ok = SimpleNamespace(status="complete", message="", iterations=[ro(), ro()], evaluation=None)
    assert envelope_violation(exp, ok) == ""
    # one sample of the elbow a little past one turn (the default envelope of this URDF's wide limits) in trial 1
    bad = SimpleNamespace(status="complete", message="", iterations=[ro(), ro((7, 1, 2 * np.pi + 0.01))],
                          evaluation=None)
    msg = envelope_violation(exp, bad)
    assert msg.startswith("trial 1: q of elbow reaches 6.29 rad at t = ") and f"{t[7]:.3f}" in msg, msg
    # switched off by the config: nothing is checked
    off = _short_exp(safety={"enabled": False})
    assert envelope_violation(off, bad) == ""


@pytest.mark.slow
def test_norm_optimal_certificate_against_the_closed_form_map():
    """About trial 0 the norm-optimal update is T = I - (E^T Q E + S)^-1 E^T Q E (plant = model, R = 0; Amann, Owens
    and Rogers 1996): its eigenvalues s / (s + lambda_i(E^T E)) lie in (0, 1]. The certificate's spectral radius
    (the rule's own CG solve composed with the tangent) equals the closed form's on the directions that move the
    error."""
    from ilcrun.analysis.run import certify_config
    from ilcrun.loop.tangent import TrialMap

    exp = _short_exp(**{"controller.feedforward.rule": "norm_optimal", "controller.feedforward.upsilon": [1, 0, 0],
                        "controller.qfilter": None, "controller.learning": {"cg_iterations": 400, "cg_tol": 1e-12}})
    an, ro = certify_config(exp.problem, exp.rule)
    cert = an.certificate
    w = exp.problem.initial_feedforward()
    tm = TrialMap(exp.problem, ro, w)
    N = tm.N
    E = np.stack([tm.error_tangent(np.eye(N)[:, [i]]).ravel() for i in range(N)], axis=1)
    s = 1e-2  # controller.learning.S's default, Q = 1
    A = E.T @ E
    T = np.eye(N) - np.linalg.solve(A + s * np.eye(N), A)
    _, sv, Vt = np.linalg.svd(E)
    U = Vt[sv > 1e-9 * sv[0]].T
    lam = np.linalg.eigvals(U.T @ T @ U)
    assert np.all(np.abs(lam.imag) < 1e-8) and lam.real.min() > 0 and lam.real.max() < 1
    assert cert is not None and cert.verdict.startswith("converges")
    np.testing.assert_allclose(cert.spectral_radius, np.abs(lam).max(), rtol=1e-6)


@pytest.mark.slow
def test_tolerance_not_reached_is_a_verdict_naming_the_cause(tmp_path):
    """With --tolerance below what any law reaches, tune exits 1 naming the structural cause (here the D crossing)
    and the best law's RMS, and writes nothing."""
    out = tmp_path / "t.yaml"
    r = runner.invoke(app, ["tune", str(BEYOND / "soft_two_link.yaml"), "-o", str(out), "-q", "--tolerance", "1e-9",
                            *[a for s in SHORT_SOFT for a in ("--set", s)]])
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert r.exit_code == 1 and len(errors) == 1, r.output
    m = re.search(r"D\(q\*\) crosses zero at t = ([0-9.]+) s .*no law reached the tolerance 1e-09 in 4 trials \(best: "
                  r"RMS ([0-9.e+-]+) -> ([0-9.e+-]+) ", errors[0])
    assert m, errors[0]
    assert 0 < float(m.group(1)) < 3.0 and float(m.group(3)) < float(m.group(2))
    assert not out.exists()


def test_tune_messages_name_the_outputs_unit():
    """A frame position output is in metres: tune's RMS figures say m there, rad for joint-angle outputs."""
    from ilcrun.config import load_config
    from ilcrun.tuning.candidates import y_unit

    root = Path(__file__).resolve().parents[1] / "configs"
    assert y_unit(load_config(root / "beyond" / "frame_output.yaml")) == "m"
    assert y_unit(load_config(root / "two_link.yaml")) == "rad"
