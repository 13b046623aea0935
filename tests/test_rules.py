"""The learning rules of ilcrun.rules.base (norm_optimal, gradient, model_free, constrained) and the input limits.

Independent checks: a linear closed loop (a one-joint arm without gravity: constant M, linear spring and damper, the
law linear in the state) whose lifted map is built column by column from real trials of the core, against which the
norm-optimal update's closed form is solved densely; the adjoint against the tangent; the tangent against central
differences of real trials; saturation on both backends; the constrained bounds; bad input through the CLI.
"""

from __future__ import annotations

import subprocess
import sys

import h5py
import numpy as np
import pytest
import yaml
from conftest import ROOT, short_raw
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import config_from_dict, load_config
from ilcrun.experiment.experiment import Experiment
from ilcrun.rules.base import lifted_map, saturation

runner = CliRunner()

ONE_LINK = """<?xml version="1.0"?>
<robot name="one_link">
  <link name="base"/>
  <link name="link1">
    <inertial>
      <origin xyz="0 0 -0.085" rpy="0 0 0"/>
      <mass value="0.55"/>
      <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <joint name="shoulder" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1000" upper="1000" effort="3.5" velocity="1000"/>
  </joint>
</robot>
"""


def rule_raw(rule: str, **changes) -> dict:
    """The short paper's case (conftest.short_raw) learning with ``rule`` on the position error."""
    base = {"controller.feedforward.rule": rule, "controller.feedforward.upsilon": [1, 0, 0], "evaluation": False,
            "u0": "quasi_static",
            "controller.learning": {"Q": 1.0, "S": 0.01, "beta": 1.5 if rule == "model_free" else "auto"}}
    base.update(changes)
    return short_raw(**base)


def exp_of(raw: dict, tmp_path=None) -> Experiment:
    return Experiment(config_from_dict(raw, tmp_path, "exp"))


def linear_raw(tmp_path, backend: str = "auto", **changes) -> dict:
    """A one-joint arm without gravity: M constant, K and H linear, y = q: the closed-loop core is linear in w."""
    (tmp_path / "one_link.urdf").write_text(ONE_LINK)
    raw = {"robot": {"urdf": str(tmp_path / "one_link.urdf"), "actuated": ["shoulder"], "stiffness": [0.5],
                     "damping": [0.1], "gravity": [0, 0, 0]},
           "output": {"C": [[1]]}, "reference": {"yf": [0.5], "tf": 0.3}, "horizon": 0.4, "dt": 0.01,
           "controller": {"epsilon": 0.4, "feedback": {"upsilon": [20, 10, 1], "scale": -0.5, "loop": "model"},
                          "feedforward": {"rule": "norm_optimal", "upsilon": [1, 0.1, 0.01]},
                          "learning": {"Q": 2.0, "S": 0.05, "R": 0.01, "cg_iterations": 200, "cg_tol": 1e-13}},
           "iterations": 2, "evaluation": False, "simulation": {"backend": backend}}
    for k, v in changes.items():
        cur = raw
        parts = k.split(".")
        for p in parts[:-1]:
            cur = cur.setdefault(p, {})
        cur[parts[-1]] = v
    return raw


# ---------------------------------------------------------------------------------------------- each rule learns
@pytest.mark.parametrize("rule", ["norm_optimal", "gradient", "model_free", "constrained"])
def test_each_rule_learns_on_a_short_case(rule, tmp_path):
    changes = {"robot.effort_limits": [2.3]} if rule == "constrained" else {}   # binds: trial 0 peaks at 2.37 N m
    exp = exp_of(rule_raw(rule, **changes))
    res = exp.run()
    assert res.status == "complete"
    rms = res.rms
    assert np.all(np.diff(rms) < 0), rms         # each trial is better than the one before
    # the two solving rules cut the error by an order of magnitude in two updates, the two descent rules take steps
    # of 1 / lambda_max (auto) or beta = 1.5 along the gradient (slow on the small singular values)
    # (constrained: the binding limit keeps the error of the motion's peak, 0.011 rad where norm_optimal reaches 0.002)
    factor = {"norm_optimal": 0.1, "constrained": 0.2}.get(rule, 0.9)
    assert rms[-1] < factor * rms[0], rms
    assert res.extra_rollouts == ([2, 2] if rule == "model_free" else [0, 0])


def test_norm_optimal_beats_gradient_per_trial():
    """The norm-optimal step solves the linearised problem; one gradient step only descends along it."""
    no = exp_of(rule_raw("norm_optimal")).run().rms
    gr = exp_of(rule_raw("gradient")).run().rms
    assert no[1] < gr[1]


# ---------------------------------------------------------------------------------------------- linear closed form
@pytest.mark.parametrize("backend", ["pinocchio", "casadi"])
def test_norm_optimal_matches_the_closed_form_of_a_linear_loop(tmp_path, backend):
    """For e(w) = e(0) + E w exactly (linear core), the update minimising ||e(w+)||_Q^2 + ||w+ - w||_S^2 + ||w+||_R^2
    is w+ = (E^T Q E + S + R)^-1 (S w - E^T Q e(0)) (set the gradient 2 [E^T Q (e(0) + E w+) + S (w+ - w) + R w+] to
    zero; with G = -E, r = e(0): (G^T Q G + S + R) w+ = G^T Q r + S w). E is built column by column from real trials
    of the core (e(unit impulse) - e(0)), independently of the tangent; the rule uses CG with tangent and adjoint."""
    exp = exp_of(linear_raw(tmp_path, backend))
    assert exp.backend == backend
    N = exp.N
    e0 = exp.simulate(np.zeros((N, 1)), [], "zero").e[:, 0]
    h = 1.0
    E = np.empty((N, N))
    for k in range(N):
        w = np.zeros((N, 1))
        w[k] = h
        E[:, k] = (exp.simulate(w, [], "column").e[:, 0] - e0) / h
    rng = np.random.default_rng(3)
    w = 0.3 + 0.1 * rng.standard_normal((N, 1))
    ro = exp.simulate(w, [], "trial")
    np.testing.assert_allclose(ro.e[:, 0], e0 + E @ w[:, 0], atol=1e-11)   # the loop is linear in w
    Q, S, R = 2.0, 0.05, 0.01
    H = Q * E.T @ E + (S + R) * np.eye(N)
    w_closed = np.linalg.solve(H, S * w[:, 0] - Q * E.T @ e0)
    w_rule = exp.next_feedforward(ro, 0)[:, 0]
    assert np.max(np.abs(w_rule - w_closed)) <= 1e-8 * np.max(np.abs(w_closed))
    # the rule's tangent is the same E (the core's exact Jacobians on this linear loop)
    tm = lifted_map(exp, ro, 0)
    E_t = np.column_stack([tm.error_tangent(np.eye(N)[:, [k]])[:, 0] for k in range(N)])
    np.testing.assert_allclose(E_t, E, atol=1e-9 * np.abs(E).max())
    # gradient: w+ = w - beta (E^T Q e + R w) with the given beta
    exp_g = exp_of(linear_raw(tmp_path, backend, **{"controller.feedforward.rule": "gradient",
                                                    "controller.learning.beta": 0.7}))
    wg = exp_g.next_feedforward(ro, 0)[:, 0]
    np.testing.assert_allclose(wg, w[:, 0] - 0.7 * (Q * E.T @ ro.e[:, 0] + 0.01 * w[:, 0]), atol=1e-10)


def test_model_free_estimate_equals_reversed_lifted_map_on_a_linear_loop(tmp_path):
    """On a linear loop the probes give exactly Rev E Rev (Q e) / ... : w+ = w - beta Rev E Rev (Q e) (no R)."""
    raw = linear_raw(tmp_path, "pinocchio", **{"controller.feedforward.rule": "model_free",
                                               "controller.learning": {"Q": 2.0, "beta": 0.5, "alpha": 0.1}})
    exp = exp_of(raw)
    N = exp.N
    e0 = exp.simulate(np.zeros((N, 1)), [], "zero").e[:, 0]
    E = np.column_stack([exp.simulate(np.eye(N)[:, [k]], [], "c").e[:, 0] - e0 for k in range(N)])
    w = np.full((N, 1), 0.2)
    ro = exp.simulate(w, [], "trial")
    got = exp.next_feedforward(ro, 0)[:, 0]
    Qe = 2.0 * ro.e[:, 0]
    want = w[:, 0] - 0.5 * (E @ Qe[::-1])[::-1]
    np.testing.assert_allclose(got, want, atol=1e-9)
    assert exp.rule.stats.extra_rollouts == 2


# ---------------------------------------------------------------------------------------------- adjoint and tangent
@pytest.mark.parametrize("loop", ["model", "previous_step"])
def test_adjoint_matches_tangent_on_the_nonlinear_arm(loop):
    raw = rule_raw("norm_optimal", **{"controller.feedback.loop": loop, "controller.feedforward.upsilon": [10, 1, 1]})
    exp = exp_of(raw)
    w = exp.initial_feedforward()
    ro = exp.simulate(w, [], "trial", 0)
    tm = lifted_map(exp, ro, 0)
    rng = np.random.default_rng(0)
    for _ in range(3):
        v = rng.standard_normal((exp.N, 1))
        z = rng.standard_normal((exp.N, 1))
        a = float(np.sum(tm.error_tangent(v) * z))
        b = float(np.sum(v * tm.error_adjoint(z)))
        assert abs(a - b) <= 1e-10 * max(abs(a), abs(b))


def test_tangent_matches_central_differences_of_real_trials():
    exp = exp_of(rule_raw("norm_optimal"))
    w = exp.initial_feedforward()
    ro = exp.simulate(w, [], "trial", 0)
    tm = lifted_map(exp, ro, 0)
    v = np.sin(np.linspace(0, 6, exp.N))[:, None]
    h = 1e-4
    fd = (exp.simulate(w + h * v, [], "+").e - exp.simulate(w - h * v, [], "-").e) / (2 * h)
    Ev = tm.error_tangent(v)
    assert np.max(np.abs(Ev - fd)) <= 1e-6 * np.max(np.abs(fd))


def test_model_based_rules_linearise_the_controllers_model_not_the_plant():
    exp = exp_of(rule_raw("norm_optimal", plant={"scale": {"mass": [1.2]}}, simulation={"backend": "pinocchio"}))
    assert exp.model_loop().lanes[0].plant is exp.ctrl and exp.closed_loop().lanes[0].plant is exp.plant
    # the tangent's Jacobians are the compiled step's exact ones even when the trials run on Pinocchio
    assert exp.backend == "pinocchio" and exp.model_loop().backend == "casadi"


# ---------------------------------------------------------------------------------------------- saturation
@pytest.mark.parametrize("rule", ["paper", "norm_optimal"])
def test_saturation_holds_on_both_backends(rule):
    lim = 0.9
    ros = {}
    for backend in ("pinocchio", "casadi"):
        raw = rule_raw(rule, **{"robot.effort_limits": [lim], "simulation.backend": backend, "iterations": 2})
        if rule == "paper":
            raw["controller"]["feedforward"]["upsilon"] = [10, 1, 1]
        exp = exp_of(raw)
        assert exp.backend == backend       # the compiled step with the clip passed its check against Pinocchio
        res = exp.run()
        for ro in res.iterations:
            assert np.nanmax(np.abs(ro.u)) <= lim
        sat = saturation(res.iterations[0], exp.u_lim)
        assert 0.0 < sat[0] < 1.0           # the limit binds on part of the trial
        ros[backend] = res.iterations
    # the same feedforward gives the same saturated trial on both backends to 1e-9; a learned one only for the paper's
    # rule: the tangent of the clip is exact (0 or 1) on CasADi, a central difference at samples within the
    # difference step of the limit on Pinocchio, so the norm-optimal updates differ there (2e-8 of the scale)
    pairs = zip(ros["pinocchio"], ros["casadi"]) if rule == "paper" else [(ros["pinocchio"][0], ros["casadi"][0])]
    for a, b in pairs:
        scale = np.nanmax(np.abs(a.u))
        assert np.nanmax(np.abs(a.u - b.u)) <= 1e-9 * scale
        assert np.nanmax(np.abs(a.q - b.q)) <= 1e-9 * np.nanmax(np.abs(a.q))


def test_effort_limits_from_the_urdf(tmp_path):
    exp = exp_of(linear_raw(tmp_path, **{"robot.effort_limits": "urdf"}))
    assert exp.u_lim.tolist() == [3.5]


def test_no_limits_no_change_in_the_resolved_config(tmp_path):
    lc = load_config(ROOT / "configs" / "two_link.yaml")
    text = lc.resolved_json()
    assert "effort_limits" not in text and '"learning"' not in text
    lc2 = load_config(ROOT / "configs" / "compare" / "constrained.yaml")
    assert "effort_limits" in lc2.resolved_json() and '"learning"' in lc2.resolved_json()


def test_constrained_learning_keeps_the_feedforward_within_the_limits():
    lim = 1.2
    exp = exp_of(rule_raw("constrained", **{"robot.effort_limits": [lim], "iterations": 3}))
    res = exp.run()
    for ro in res.iterations[1:]:            # w_1, w_2: learned by the rule
        assert np.max(np.abs(ro.u_ff)) <= lim
    w3 = exp.next_feedforward(res.iterations[-1], 2)
    assert np.max(np.abs(w3)) <= lim and np.isclose(np.max(np.abs(w3)), lim)   # the bound is active
    # the unconstrained norm-optimal update of the same trial leaves the bounds
    exp_u = exp_of(rule_raw("norm_optimal", **{"robot.effort_limits": [lim], "iterations": 3}))
    assert np.max(np.abs(exp_u.next_feedforward(res.iterations[-1], 2))) > lim


# ---------------------------------------------------------------------------------------------- the CLI
def _cfg(tmp_path, raw, name="exp.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(raw, sort_keys=False))
    return p


@pytest.mark.parametrize("change, needle", [
    ({"controller.learning": {"S": -1.0}}, "controller.learning.S = -1.0: must be positive definite"),
    ({"controller.learning": {"Q": [[1, 2], [3, 4]]}}, "controller.learning.Q"),
    ({"controller.learning": {"beta": -2}}, "controller.learning.beta = -2"),
    ({"controller.learning": {"alpha": 0}}, "controller.learning.alpha = 0"),
    ({"controller.learning": {"Q": 1e300}}, "controller.learning.Q = 1e+300: entries must be 0 or between"),
    ({"controller.learning": {"Q": 1e-200}}, "controller.learning.Q = 1e-200: entries must be 0 or between"),
    ({"controller.learning": {"cg_tol": 1e-300}}, "controller.learning.cg_tol"),
    ({"robot.effort_limits": [1.0, 2.0]}, "robot.effort_limits = [1.0, 2.0]: needs 1 values"),
    ({"robot.effort_limits": [-1.0]}, "robot.effort_limits = [-1.0]: limit 0 is -1; every limit must be > 0"),
    ({"robot.effort_limits": "max"}, "robot.effort_limits = 'max'"),
    ({"controller.feedforward.rule": "newton"}, "controller.feedforward.rule = 'newton'"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, change, needle):
    cfg = _cfg(tmp_path, rule_raw("norm_optimal", **change))
    r = runner.invoke(app, ["run", str(cfg), "-q", "-o", str(tmp_path / "o.h5")])
    assert r.exit_code == 2, r.output
    line = r.output.strip()
    assert "\n" not in line and needle in line and str(cfg) in line, line
    assert not (tmp_path / "o.h5").exists()


@pytest.mark.process
def test_rule_specific_bad_input_in_a_real_process(tmp_path):
    for change, needle in (({"controller.feedforward.rule": "model_free", "controller.learning": {"beta": "auto"}},
                            "controller.learning.beta = 'auto': the model_free rule has no model"),
                           ({"controller.feedforward.rule": "constrained"}, "needs input limits robot.effort_limits")):
        cfg = _cfg(tmp_path, rule_raw("norm_optimal", **change))
        proc = subprocess.run([sys.executable, "-m", "ilcrun", "run", str(cfg), "-q", "-o", str(tmp_path / "o.h5")],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 2, proc.stderr
        err = proc.stderr.strip()
        assert len(err.splitlines()) == 1 and needle in err and str(cfg) in err, err


SHORT = ["--set", "horizon=2", "--set", "reference.tf=1.5", "--set", "dt=0.005", "--set", "iterations=3",
         "--set", "disturbances.0.t=1.8"]


# the fast slice: norm_optimal (every rule learns on a short case in test_each_rule_learns_on_a_short_case)
@pytest.mark.parametrize("rule", ["norm_optimal"] + [pytest.param(r, marks=pytest.mark.slow)
                                                     for r in ("gradient", "model_free", "constrained")])
def test_compare_configs_run_end_to_end(tmp_path, rule):
    out = tmp_path / f"{rule}.h5"
    r = runner.invoke(app, ["run", str(ROOT / "configs" / "compare" / f"{rule}.yaml"), "-q", "-o", str(out), *SHORT])
    assert r.exit_code == 0, r.output
    with h5py.File(out, "r") as f:
        assert f.attrs["status"] == "complete"
        rms = f["summary/rms"][()]
        assert rms[-1] < rms[0]
        d = f["diagnostics"]   # every rule is certified (issue 23): its map linearised, the rule named
        assert d.attrs["rule"] == rule and np.isfinite(d["spectral_radius"][()])
        assert d.attrs["verdict"] != "not certified" and np.isfinite(d["predicted_rms_final"][()])
        s = f["summary"]
        if rule == "model_free":
            # the update after the last trial is applied by the evaluation rollout (evaluation_feedforward:
            # last_update, the default), so it runs its two probes too
            assert s["extra_rollouts"][()].tolist() == [2, 2, 2]
            assert s.attrs["rollouts"] == 3 + 6 + 1
        else:
            assert "extra_rollouts" not in s and "rollouts" not in s.attrs
        if rule == "constrained":
            lim = s.attrs["effort_limits"]
            assert s["saturation"].shape == (3, 1) and s["saturation_evaluation"].shape == (1,)
            for j in range(3):
                assert np.nanmax(np.abs(f[f"iterations/{j:04d}/u"][()])) <= lim[0]
                assert np.nanmax(np.abs(f[f"iterations/{j:04d}/u_ff"][()])) <= lim[0] or j == 0
        else:
            assert "saturation" not in s
    if rule == "model_free":  # the probes are recomputed by a rerun: identical file
        r = runner.invoke(app, ["rerun", str(out), "-o", str(tmp_path / "again.h5")])
        assert r.exit_code == 0 and "identical" in r.output, r.output


def test_resume_of_a_model_free_run_equals_the_uninterrupted_run():
    """run_trials continues from finished trials through the same seam: the probes of the update after the last
    finished trial are run again (same numbers), the earlier ones are counted."""
    from ilcrun.experiment.trials import run_trials

    exp = exp_of(rule_raw("model_free", iterations=3))
    full = run_trials([exp])[0]
    again = run_trials([exp_of(rule_raw("model_free", iterations=3))], start=[full.iterations[:2]])[0]
    assert again.extra_rollouts == full.extra_rollouts == [2, 2]
    for a, b in zip(full.iterations, again.iterations):
        assert np.array_equal(a.u, b.u, equal_nan=True) and np.array_equal(a.q, b.q, equal_nan=True)
