"""Static equilibria by damped Newton (:func:`ilcrun.model.equilibrium.newton`, used by ``find_equilibrium`` and the
quasi-static path) against scipy's MINPACK hybr on an independently written residual (its own difference Jacobian),
the scipy fallback when Newton fails; the path stiffness from the q-Jacobian of the core's input alone
(:meth:`ClosedLoop.input_jacobian_q`) against the whole step's Jacobian and against the reference twin's input; and
that a plain run imports no scipy.optimize."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from conftest import cli_probe, short_raw
from reference import reference_law_input
from scipy import optimize

from ilcrun.analysis.stability import path_stiffness, stiffness_at
from ilcrun.config import config_from_dict, load_config
from ilcrun.experiment.experiment import Experiment
from ilcrun.model import equilibrium as E

ROOT = Path(__file__).resolve().parents[1]


def _hybr_equilibrium(arm, output, y_f, guess):
    """The static equilibrium written from (1) at rest: h(q) = y_f, passive rows of G(q) + K (q - q_rest) = 0 (G by
    Pinocchio's RNEA at rest, not the code under test), solved by MINPACK hybr with its own difference Jacobian."""
    zero = np.zeros(arm.n)

    def f(q):
        tau = pin.rnea(arm.model, arm.data, q, zero, zero) + arm.K * (q - arm.q_rest)
        return np.concatenate([output.evaluate(arm, q, zero)[0] - y_f, tau[arm.passive_idx]])

    sol = optimize.root(f, np.asarray(guess, dtype=float), method="hybr", options={"xtol": 1e-14})
    assert np.abs(f(sol.x)).max() < 1e-10
    return sol.x


def _assert_path_equals_hybr(problem, every: int):
    arm, out = problem.ctrl, problem.output
    path = E.quasi_static_path(arm, out, problem.reference, problem.t, problem.q0, problem.reference_tf)
    q = np.asarray(problem.q0, dtype=float)
    for i in range(len(path.y)):  # continuation, each point from the previous one
        q = _hybr_equilibrium(arm, out, path.y[i], q)
        if i % every == 0 or i == len(path.y) - 1:
            np.testing.assert_allclose(path.q[i], q, rtol=0, atol=1e-12)
            tau = pin.rnea(arm.model, arm.data, q, 0 * q, 0 * q) + arm.K * (q - arm.q_rest)
            np.testing.assert_allclose(path.u[i], tau[arm.actuated_idx], rtol=0, atol=1e-12)
    return path


def test_newton_is_damped_and_converges_to_the_root():
    # undamped Newton on atan diverges from |x0| > 1.39; the backtracking keeps it converging to 0
    x = E.newton(lambda x: (np.arctan(x), np.array([[1.0 / (1.0 + x[0] ** 2)]])), np.array([3.0]))
    assert x is not None and abs(x[0]) < 1e-15
    x = E.newton(lambda x: (x**3 - 2.0, np.diag(3 * x**2)), np.array([10.0]))
    assert x is not None and abs(x[0] - 2.0 ** (1 / 3)) < 1e-15
    # no root (x^2 + 1 > 0): Newton reports failure rather than a point
    assert E.newton(lambda x: (x**2 + 1.0, np.diag(2 * x)), np.array([0.5])) is None
    # singular Jacobian at the start
    assert E.newton(lambda x: (x**2 - 1.0, np.diag(2 * x)), np.array([0.0])) is None


def test_final_equilibrium_and_path_equal_minpack_hybr():
    exp = Experiment(config_from_dict(short_raw()))
    pb = exp.problem
    y_f = pb.y_d[-1, :, 0]
    for guess in (np.zeros(2), np.array([1.0, 0.5]), np.array([2.5, -0.9]), pb.q0 + 1e-300):
        eq = E.find_equilibrium(pb.plant, pb.output, y_f, guess, "a test guess")
        np.testing.assert_allclose(eq.q, _hybr_equilibrium(pb.plant, pb.output, y_f, guess + 1e-6), atol=1e-12)
        assert eq.residual < 1e-12 and eq.guess_source == "a test guess"
    _assert_path_equals_hybr(pb, every=40)


def test_fallback_to_scipy_when_newton_fails(monkeypatch):
    exp = Experiment(config_from_dict(short_raw()))
    pb = exp.problem
    y_f, guess = pb.y_d[-1, :, 0], np.array([1.0, 0.5])
    direct = E.find_equilibrium(pb.plant, pb.output, y_f, guess, "g")
    calls = []
    real_root = optimize.root

    def root(*a, **k):
        calls.append(k.get("method"))
        return real_root(*a, **k)

    monkeypatch.setattr(optimize, "root", root)
    monkeypatch.setattr(E, "newton", lambda fun, x0, **k: None)
    eq = E.find_equilibrium(pb.plant, pb.output, y_f, guess, "g")
    assert calls == ["hybr"]  # the fallback ran (and needed no retry)
    np.testing.assert_allclose(eq.q, direct.q, atol=1e-12)
    # a failing Newton with a failing first hybr: the retries from the moved guess run (MINPACK cannot leave q = 0
    # of denormal size), and the best is kept
    calls.clear()
    eq = E.find_equilibrium(pb.plant, pb.output, y_f, np.full(2, 1e-310), "g")
    assert calls[:2] == ["hybr", "hybr"] and eq.residual < 1e-8
    np.testing.assert_allclose(eq.q, _hybr_equilibrium(pb.plant, pb.output, y_f, np.full(2, 1e-6)), atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("config, sets", [
    ("configs/two_link.yaml", []),
    ("configs/three_link.yaml", []),
    ("configs/beyond/frame_output.yaml", []),
    ("configs/beyond/soft_two_link.yaml", []),
    ("configs/beyond/nmp_unstable.yaml", []),
    ("configs/beyond/user_three_link.yaml", ["controller.gain_rule=paper"]),
])
def test_quasi_static_path_and_final_equilibrium_equal_minpack_hybr(config, sets):
    pb = Experiment(load_config(ROOT / config, sets)).problem
    path = _assert_path_equals_hybr(pb, every=1)
    y_f = pb.y_d[-1, :, 0]
    for guess in (pb.q0, path.q[-1] + 0.05):
        eq = E.find_equilibrium(pb.ctrl, pb.output, y_f, guess, "g")
        np.testing.assert_allclose(eq.q, _hybr_equilibrium(pb.ctrl, pb.output, y_f, guess), atol=1e-12)


def _stiffness_by_step_jacobians(problem, ro, idx, disturbances=()):
    """||S F_q|| with F_q the q block of the whole step's Jacobian (ClosedLoop.jacobians), how it was computed before
    the input's own Jacobian."""
    loop = problem.closed_loop()
    n, p = loop.n, loop.p
    X = np.concatenate([ro.q, ro.dq], axis=1)[idx]
    Y2 = np.zeros((len(ro.t), p))
    Y2[1:] = ro.y[:-1, :, 2]
    c = loop.reference_terms(0, ro.noise)[idx]
    jac = loop.jacobians(X, Y2[idx], np.asarray(ro.u_ff, dtype=float)[idx], c)
    return np.linalg.norm(problem.plant.S[None] @ jac["u"][1][:, :, :n], 2, axis=(1, 2))


def _rollout(changes):
    pb = Experiment(config_from_dict(short_raw(**changes))).problem
    return pb, pb.simulate(pb.initial_feedforward() + 0.05, [], "test", check=False)


@pytest.mark.parametrize("changes", [
    {"simulation": {"backend": "pinocchio"}},
    {"simulation": {"backend": "pinocchio"}, "controller.feedback.loop": "previous_step"},
    {"simulation": {"backend": "pinocchio"}, "controller.feedback.kind": "pd", "controller.feedback.kp": 1.5,
     "controller.feedback.kd": 0.4, "controller.feedback.scale": 1.0},
])
def test_input_q_jacobian_equals_the_step_jacobian_and_the_reference_input(changes):
    pb, ro = _rollout(changes)
    idx = np.arange(0, pb.N, 23)
    got = stiffness_at(pb, ro, idx)
    np.testing.assert_allclose(got, _stiffness_by_step_jacobians(pb, ro, idx), rtol=1e-9)
    if pb.law.state_gain is not None:  # pd: u = w + c - Gamma K_s x, F_q = -Gamma Kp S^T
        np.testing.assert_allclose(got, 1.5, rtol=1e-9)
        return
    # the reference twin's input (tests/reference.py), differentiated in q by central differences
    k, h = int(idx[len(idx) // 2]), 1e-6
    q, v = ro.q[k], ro.dq[k]
    y2 = ro.y[k - 1, :, 2] if k else np.zeros(pb.output.p)

    def u_of(qq):
        return reference_law_input(pb.ctrl, pb.output, pb.law, qq, v, ro.u_ff[k], pb.y_d[k], y2)[0]

    F_q = np.column_stack([(u_of(q + h * e) - u_of(q - h * e)) / (2 * h) for e in np.eye(pb.plant.n)])
    np.testing.assert_allclose(got[len(idx) // 2], np.linalg.norm(pb.plant.S @ F_q, 2), rtol=1e-7)


@pytest.mark.slow
@pytest.mark.parametrize("config, sets", [
    ("configs/two_link.yaml", []),                                           # the compiled backend (auto)
    ("configs/beyond/soft_two_link.yaml", ["controller.feedback.kind=pd", "controller.feedback.kp=3",
                                           "controller.gain_rule=paper"]),
    ("configs/beyond/frame_output.yaml", []),
])
def test_path_stiffness_equals_the_step_jacobian_on_the_example_configs(config, sets):
    pb = Experiment(load_config(ROOT / config, sets)).problem
    dist = pb.disturbances_for(None)
    ro = pb.simulate(pb.initial_feedforward(), dist, "test", check=False)
    idx = np.flatnonzero(np.isfinite(ro.q).all(axis=1))[::17]
    np.testing.assert_allclose(stiffness_at(pb, ro, idx, dist), _stiffness_by_step_jacobians(pb, ro, idx),
                               rtol=1e-9)
    ps = path_stiffness(pb, ro, dist)
    assert ps["stiffness_max"] >= stiffness_at(pb, ro, idx, dist).max() - 1e-12


# after the command: which scipy modules the process imported
_REPORT = """
probe = {"optimize": "scipy.optimize" in sys.modules, "linalg": "scipy.linalg" in sys.modules,
         "signal": "scipy.signal" in sys.modules}
"""


@pytest.mark.process
@pytest.mark.parametrize("command", ["run", "certify"])
def test_the_paper_case_imports_no_scipy_optimize_nor_signal(tmp_path, command):
    """The equilibria, the stability report, the path stiffness, the diagnosis, the Q-filter and the certificate of
    the paper's case need neither scipy.optimize nor scipy.signal (which imports it), in run and in certify."""
    (tmp_path / "two_link.yaml").write_text((ROOT / "configs" / "two_link.yaml").read_text())
    args = [command, "two_link.yaml", "--set", "iterations=2"] + (["-q", "-o", "r.h5"] if command == "run" else [])
    got, proc = cli_probe(args, tmp_path, _REPORT)
    assert got["code"] == 0, proc.stderr
    assert command != "run" or (tmp_path / "r.h5").exists()
    assert got["linalg"]  # the probe sees the scipy modules a run does import (the diagnosis uses scipy.linalg)
    assert not got["optimize"] and not got["signal"]
