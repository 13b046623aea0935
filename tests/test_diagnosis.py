"""The diagnosis along the path (ilcrun.analysis.diagnosis) against independent derivations, and its lines in
``ilcrun info`` / ``ilcrun certify`` end to end.

Independent two-link model (robots/two_link.urdf: m = 0.55 kg, J = 0.01 kg m^2, l1 = 0.089 m, a = 0.085 m; zero
angle hanging down, gravity g along -z)::

    M11 = J1 + J2 + m1 a1^2 + m2 (l1^2 + a2^2 + 2 l1 a2 cos q2),  M12 = J2 + m2 (a2^2 + l1 a2 cos q2),
    M22 = J2 + m2 a2^2
    G1 = (m1 a1 + m2 l1) g sin q1 + m2 g a2 sin(q1 + q2),  G2 = m2 g a2 sin(q1 + q2)
    D = [1 1] M^-1 [1 0]^T = (M22 - M12) / det M = -m2 l1 a2 cos q2 / det M

so D = 0 where q2 = -pi/2; the passive elbow's static balance G2 + K2 q2 = 0 then gives sin y = K2 (pi/2) /
(m2 g a2) for the output y = q1 + q2 on the quasi-static path.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import yaml
from conftest import ROOT
from scipy import optimize, signal
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import load_config

SOFT = ROOT / "configs" / "beyond" / "soft_two_link.yaml"
USER3 = ROOT / "configs" / "beyond" / "user_three_link.yaml"
m1 = m2 = 0.55
J1 = J2 = 0.01
l1, a1, a2, g = 0.089, 0.085, 0.085, 9.81
runner = CliRunner()


def _mass(q):
    c2 = np.cos(q[1])
    M11 = J1 + J2 + m1 * a1**2 + m2 * (l1**2 + a2**2 + 2 * l1 * a2 * c2)
    M12 = J2 + m2 * (a2**2 + l1 * a2 * c2)
    M22 = J2 + m2 * a2**2
    return np.array([[M11, M12], [M12, M22]])


def _gravity(q):
    s1, s12 = np.sin(q[0]), np.sin(q[0] + q[1])
    return np.array([(m1 * a1 + m2 * l1) * g * s1 + m2 * g * a2 * s12, m2 * g * a2 * s12])


def _dgravity(q):
    c1, c12 = np.cos(q[0]), np.cos(q[0] + q[1])
    return np.array([[(m1 * a1 + m2 * l1) * g * c1 + m2 * g * a2 * c12, m2 * g * a2 * c12],
                     [m2 * g * a2 * c12, m2 * g * a2 * c12]])


def _linearisation(q, K, H):
    """(A, B, C) of the two-link arm at rest at q, shoulder driven, y = q1 + q2 (independent of the package)."""
    M = _mass(q)
    A21 = np.linalg.solve(M, _dgravity(q) + np.diag(K))
    A22 = np.linalg.solve(M, np.diag(H))
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [-A21, -A22]])
    B = np.concatenate([np.zeros(2), np.linalg.solve(M, [1.0, 0.0])])[:, None]
    C = np.array([[1.0, 1.0, 0.0, 0.0]])
    return A, B, C


def _problem(path, *sets):
    from ilcrun.experiment.experiment import Experiment

    return Experiment(load_config(path, list(sets)))


@pytest.fixture(scope="module")
def soft():
    exp = _problem(SOFT)
    return exp, exp.diagnosis()


def test_D_crossing_where_the_quasi_static_elbow_passes_minus_pi_over_2(soft):
    exp, d = soft
    K2 = 0.2
    y_star = np.arcsin(K2 * (np.pi / 2) / (m2 * g * a2))
    tf, yf = 3.0, np.pi / 4

    def y_of(t):  # min-jerk from 0 to yf in tf
        s = t / tf
        return yf * (10 * s**3 - 15 * s**4 + 6 * s**5)

    t_star = optimize.brentq(lambda t: y_of(t) - y_star, 0.0, tf)
    assert d.crossings.shape == (1, 2)
    assert abs(d.crossings[0, 1] - y_star) < 1e-3
    assert abs(d.crossings[0, 0] - t_star) < 5e-3
    # det D along the path: the closed form at the path's own poses
    closed = np.array([-m2 * l1 * a2 * np.cos(q[1]) / np.linalg.det(_mass(q)) for q in d.q])
    np.testing.assert_allclose(d.det_D, closed, rtol=1e-8, atol=1e-10)
    # the poses are static equilibria: h(q) = y, passive row balanced, u = the shoulder's static torque
    K = np.array([0.2, 0.2])
    tau = np.array([_gravity(q) + K * q for q in d.q])
    np.testing.assert_allclose(d.q.sum(axis=1), d.y[:, 0], atol=1e-9)
    np.testing.assert_allclose(tau[:, 1], 0.0, atol=1e-8)
    np.testing.assert_allclose(tau[:, 0], d.u[:, 0], atol=1e-8)


def test_transmission_zeros_and_open_loop_against_the_transfer_function(soft):
    exp, d = soft
    q = d.q[-1]
    A, B, C = _linearisation(q, np.array([0.2, 0.2]), np.array([0.1, 0.1]))
    num, den = signal.ss2tf(A, B, C, np.zeros((1, 1)))
    num = np.trim_zeros(num[0], "f")
    num = num[np.abs(num) > 1e-12 * np.abs(num).max()] if num.size else num
    zeros = np.sort(np.roots(num).real)
    np.testing.assert_allclose(np.sort(d.zeros_final.real), zeros, rtol=1e-6)
    np.testing.assert_allclose(np.sort(d.eig_open_final.real), np.sort(np.linalg.eigvals(A).real), rtol=1e-7,
                               atol=1e-9)
    assert d.eig_open_final.real.max() > 0  # the target pose is open-loop unstable
    # a zero passes through infinity at the D crossing: the numerator's degree drops where D = 0 (C B = 0, C A B = D)
    assert np.isclose((C @ A @ B)[0, 0], d.det_D[-1], rtol=1e-8)


def test_feedback_kinds_on_the_soft_arm(soft):
    exp, d = soft
    paper, pd = d.kinds["paper"], d.kinds["pd"]
    assert paper.final and not paper.path      # the kappa rule's scale holds the final point, not the whole path
    assert pd.path
    kp, kd = (float(x) for x in re.findall(r"k[pd] = ([0-9.e+-]+)", pd.gain))
    assert kp <= exp.problem.kappa
    for q in d.q[:: max(1, len(d.q) // 40)]:    # independently: the shoulder PD stabilises every path point
        A, B, _ = _linearisation(q, np.array([0.2, 0.2]), np.array([0.1, 0.1]))
        F = np.array([[kp, 0.0, kd, 0.0]])
        assert np.linalg.eigvals(A - B @ F).real.max() < 0
    # the paper's scale of the final point does not stabilise the pose just before the crossing
    k = int(np.searchsorted(d.at, d.crossings[0, 0])) - 2
    A, B, C = _linearisation(d.q[k], np.array([0.2, 0.2]), np.array([0.1, 0.1]))
    assert (C @ A @ B)[0, 0] < 0 < d.det_D[-1]   # D changes sign between the two points
    lines = [f for f in d.findings if "det D(x) = 0" in f]
    assert len(lines) == 1 and "0.755" in lines[0] and "2.48 s" in lines[0] and "norm_optimal" in lines[0]


def test_holding_input_above_the_effort_limit_is_a_finding():
    exp = _problem(ROOT / "configs" / "two_link.yaml", "robot.effort_limits=[0.5]")
    d = exp.diagnosis()
    q = d.q[-1]
    u_hold = _gravity(q)[0] + 0.5 * q[0]     # the shoulder's static torque at the final pose (K1 = 0.5)
    assert abs(u_hold) > 0.5
    hit = [f for f in d.findings if "effort_limits" in f]
    assert len(hit) == 1 and f"{abs(u_hold):.3g} N m" in hit[0] and "0.5 N m" in hit[0]
    assert hit[0] in d.blocking
    assert not [f for f in _problem(ROOT / "configs" / "two_link.yaml").diagnosis().findings if "effort" in f]


def test_the_paper_case_has_no_problem_line():
    d = _problem(ROOT / "configs" / "two_link.yaml").diagnosis()
    assert d.findings == [] and d.stabilizable and len(d.crossings) == 0


@pytest.mark.slow
def test_info_names_the_cause_on_both_arms():
    r = runner.invoke(app, ["info", str(SOFT)])
    assert r.exit_code == 0, r.output
    probs = [ln for ln in r.output.splitlines() if ln.startswith("problem: ")]
    assert probs and "det D(x) = 0" in probs[0] and "y = 0.755" in probs[0] and "pd or state" in probs[0]
    r = runner.invoke(app, ["info", str(USER3)])
    assert r.exit_code == 0, r.output
    assert "CANNOT stabilize" in r.output and "stabilizable (Prop. 1)" not in r.output
    probs = [ln for ln in r.output.splitlines() if ln.startswith("problem: ")]
    assert len(probs) == 1
    assert "no gain of the configured feedback (paper)" in probs[0] and "open-loop unstable" in probs[0]
    assert "non-minimum phase" in probs[0] and "controller.feedback.kind: pd" in probs[0]


@pytest.mark.slow
def test_certify_with_no_law_of_the_configured_kind_is_a_verdict():
    r = runner.invoke(app, ["certify", str(USER3)])
    assert r.exit_code == 1, r.output
    assert "feedback scales tried by the kappa rule" in r.output             # the kappa table
    assert any(ln.startswith("problem: no gain of the configured feedback") for ln in r.output.splitlines())
    assert "error:" in r.output and "no feedback scale in [-0.99, 1]" in r.output
    assert "Traceback" not in r.output


@pytest.mark.slow
def test_certify_names_a_holding_input_above_the_limit_and_exits_1():
    r = runner.invoke(app, ["certify", str(ROOT / "configs" / "two_link.yaml"), "--set", "robot.effort_limits=[0.5]"])
    assert r.exit_code == 1, r.output
    probs = [ln for ln in r.output.splitlines() if ln.startswith("problem: ")]
    assert len(probs) == 1 and "robot.effort_limits" in probs[0] and "0.5 N m" in probs[0]
    # the verdict line says what the exit status says (it said "converges above tolerance", whose exit is 0)
    verdict = next(ln for ln in r.output.splitlines() if ln.startswith("verdict: "))
    assert verdict.startswith("verdict: no law of the configured kind can solve it (the static input holding y_f")
    assert "the learning updates alone: " in verdict


def test_run_into_a_holding_input_above_the_limit_writes_its_trials_and_exits_1(tmp_path):
    """A physical impossibility is a verdict: run simulates and writes the (saturated) trials, then ends on the
    diagnosis's line with exit 1 (it ended 'status complete', exit 0)."""
    from conftest import short_raw

    cfg = tmp_path / "lim.yaml"
    cfg.write_text(yaml.safe_dump(short_raw(**{"robot.effort_limits": [0.5]}), sort_keys=False))
    out = tmp_path / "lim.h5"
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(out)])
    assert r.exit_code == 1, r.output
    text = " ".join(r.output.split())
    assert "error: the static input holding y_f" in text and "robot.effort_limits" in text, text
    assert f"[the trials are written to {out}]" in text and out.is_file()


@pytest.mark.slow
def test_run_with_no_law_of_the_configured_kind_exits_1_and_writes_nothing(tmp_path):
    out = tmp_path / "u3.h5"
    r = runner.invoke(app, ["run", str(USER3), "-q", "-o", str(out)])
    assert r.exit_code == 1, r.output
    assert "problem: no gain of the configured feedback" in r.output
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_run_file_holds_the_diagnosis(short_run):
    import json

    import h5py

    with h5py.File(short_run, "r") as f:
        g = f["diagnosis"]
        q, y = g["q"][()], g["y"][()]
        assert q.shape[0] == y.shape[0] == g["t"].shape[0] > 100
        C = f["model/C"][()]
        np.testing.assert_allclose(q @ C.T, y, atol=1e-9)   # each pose holds its output value
        lines = json.loads(g.attrs["lines"])
        assert lines[0].startswith("quasi-static path: ") and g.attrs["configured_kind"] == "paper"
        assert g["det_D"].shape == g["t"].shape and np.all(g["det_D"][()] < 0)   # the paper arm: D < 0 throughout
        assert g["t"].attrs["units"] == "s"


@pytest.mark.slow
def test_info_json_says_stabilizable_only_of_the_configured_law():
    import json

    r = runner.invoke(app, ["info", str(USER3), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    e, g = d["equilibrium"], d["diagnosis"]
    assert e["n_unstable"] == 1 and e["count_ok"]          # Prop. 1's count allows some feedback ...
    assert not e["stabilizable"] and not g["stabilizable"]  # ... but not the configured one
    assert g["configured_kind"] == "paper" and len(g["findings"]) == 1 and g["blocking"] == g["findings"]


@pytest.mark.slow
def test_the_kappa_rule_failing_carries_its_problem_and_table():
    from ilcrun.errors import VerdictError

    with pytest.raises(VerdictError) as info:
        _problem(USER3)
    exc = info.value
    assert exc.problem is not None and len(exc.table) == 199
    assert not any(st and d <= 2.0 for _g, st, d in exc.table)   # what the message says: no scale qualifies


@pytest.mark.slow
def test_certify_of_the_soft_arm_names_the_D_crossing():
    r = runner.invoke(app, ["certify", str(SOFT)])
    assert r.exit_code == 1, r.output
    probs = [ln for ln in r.output.splitlines() if ln.startswith("problem: ")]
    assert probs and "det D(x) = 0" in probs[0] and "t = 2.48 s" in probs[0]


def test_state_feedback_reaches_whatever_pd_reaches():
    """A pd gain is a state gain, K_s = [Kp S^T, Kd S^T] (ilcrun.law.feedback.pd_gain): where a pd within kappa
    stabilises the user's three-link arm, the state kind is not reported as having no gain within kappa (its LQR
    designs with Q = I all exceed kappa there)."""
    d = _problem(USER3, "controller.gain_rule=paper").diagnosis()
    pd, state = d.kinds["pd"], d.kinds["state"]
    assert pd.final
    assert state.final and state.min_distance <= pd.min_distance + 1e-12
    assert (not pd.path) or state.path
    line = next(x for x in d.lines if x.startswith("feedback state"))
    assert "no gain within kappa" not in line and "kp S^T" in line, line


def test_info_json_has_the_verdict_of_every_feedback_kind():
    """info --json carries, per feedback kind, what the text prints: whether a gain within kappa holds the final pose
    and the path, and the smallest ||K - K_fb|| of a stabilising gain (above kappa where none is within it)."""
    import json

    r = runner.invoke(app, ["info", str(ROOT / "configs" / "beyond" / "impossible_kappa.yaml"), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)["diagnosis"]
    kappa = d["kappa"]
    assert set(d["kinds"]) == {"paper", "pd", "state"}
    for k, v in d["kinds"].items():
        assert v["final"] is False and v["path"] is False, k
        assert v["min_distance"] is None or v["min_distance"] > kappa, (k, v)
    r = runner.invoke(app, ["info", str(ROOT / "configs" / "beyond" / "soft_two_link.yaml"), "--json"])
    d = json.loads(r.output)["diagnosis"]
    pd = d["kinds"]["pd"]
    assert pd["final"] and pd["path"] and 0 < pd["distance"] <= d["kappa"]
    assert any(line.startswith("feedback pd:") and "whole path" in line for line in d["lines"])
