"""The closed-loop core (ilcrun.loop.closed_loop) and the certify command built on it: edge cases of the step, the
decoupling check, the divergence bounds, and the certificate's verdicts and exit codes."""

import json

import numpy as np
import pytest
import yaml
from conftest import ROOT, short_raw
from reference import assert_trial_map_predicts, reference_rollout
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import config_from_dict, load_config
from ilcrun.errors import RelativeDegreeError
from ilcrun.experiment.batch import run_batch
from ilcrun.experiment.experiment import Experiment
from ilcrun.experiment.trials import run_trials
from ilcrun.loop.checks import check_decoupling
from ilcrun.loop.rollout import Disturbance

runner = CliRunner()


def _exp(raw):
    return Experiment(config_from_dict(raw))


@pytest.mark.parametrize("loop", ["model", "previous_step"])
def test_core_trial_equals_the_reference_twin_with_noise(loop):
    """One trial of the core against the independent per-sample transcription, measurement noise included."""
    raw = short_raw(**{"controller.feedback.scale": -0.3, "controller.feedback.loop": loop})
    raw["noise"] = {"std": [1e-3, 1e-2, 0.1], "seed": 4}
    exp = _exp(raw)
    w = exp.initial_feedforward()
    noise = exp.noise_for(0)
    ro = exp.simulate(w, [], "t0", 0)
    ref = reference_rollout(exp.plant, exp.ctrl, exp.output, exp.law, exp.y_d, w, exp.q0, exp.dt, noise=noise)
    for k in ("q", "dq", "u", "D"):
        np.testing.assert_allclose(getattr(ro, k), ref[k], rtol=1e-10, atol=1e-10, err_msg=k)
    np.testing.assert_allclose(ro.y[:, :, 2], ref["y2"], rtol=1e-9, atol=1e-9)


def _singular_two_motor():
    """three_link_two_motors with the tip's (x, z) position as output: at q0 = 0 (arm hanging) the z row of the
    frame Jacobian is zero, so D = J M^-1 S is exactly singular at t = 0."""
    return load_config(ROOT / "configs" / "three_link_two_motors.yaml",
                       ["output={kind: frame_position, frame: tip, components: [x, z]}", "reference.yf=[0.05, -0.2]",
                        "reference.y0=[0, -0.26]", "horizon=0.2", "reference.tf=0.1", "iterations=1",
                        "controller.qfilter=null", "evaluation=false", "controller.gain_rule=paper",
                        "controller.feedback.scale=-0.1", "u0=[0, 0]", "disturbances=[]"])


def test_exactly_singular_D_with_two_inputs_is_a_relative_degree_error_not_a_crash():
    exp = Experiment(_singular_two_motor())
    with pytest.raises(RelativeDegreeError, match="relative degree lost at t = 0.0000 s"):
        exp.run()
    # in a batch only that lane stops; a well-posed lane (linear output) next to it is unaffected
    good = Experiment(load_config(ROOT / "configs" / "three_link_two_motors.yaml",
                                  ["horizon=0.2", "reference.tf=0.1", "iterations=1", "controller.qfilter=null",
                                   "evaluation=false", "disturbances=[]"]))
    res = run_batch([good, Experiment(_singular_two_motor())])
    assert res[0].status == "complete" and res[1].status == "error"
    assert "relative degree lost" in res[1].message


def test_sign_change_of_det_D_is_caught_but_not_across_a_displacement():
    t = np.arange(6) * 0.01
    D = np.array([-3.0, -2.0, -1.0, 1.5, 2.0, 2.5]).reshape(6, 1, 1)
    with pytest.raises(RelativeDegreeError, match="between t = 0.0200 and 0.0300 s"):
        check_decoupling(D, t, 1e-9, 1e8, "x")
    check_decoupling(D, t, 1e-9, 1e8, "x", jumps=[3])  # the sign change is the jump's
    D2 = D.copy()
    D2[5] = -1.0
    with pytest.raises(RelativeDegreeError, match="between t = 0.0400 and 0.0500 s"):
        check_decoupling(D2, t, 1e-9, 1e8, "x", jumps=[3])
    Dn = D.copy()
    Dn[3:] = np.nan  # samples after a divergence are NaN: no sign change across the gap
    with pytest.raises(RelativeDegreeError):  # but the small sampled value is still caught by d_min
        check_decoupling(Dn, t, 1.5, 1e8, "x")
    check_decoupling(Dn, t, 1e-9, 1e8, "x")


def test_displacement_across_D_zero_is_not_a_lost_relative_degree():
    """A -1.5 rad kick of the passive elbow takes |q2| past pi/2, where D(x) = [1 1] M^-1 S changes sign, at once:
    the trial goes on (no rank loss along the motion between samples)."""
    raw = short_raw(**{"controller.feedback.scale": -0.3, "iterations": 1})
    raw["disturbances"] = [{"kind": "displacement", "t": 1.5, "joints": ["elbow"], "delta": [-1.5],
                            "apply": "evaluation"}]
    exp = _exp(raw)
    res = run_trials([exp], catch=True)[0]
    ev = exp.simulate(exp.initial_feedforward(), exp.disturbances_for(None), "evaluation", check=False)
    k = int(round(1.5 / exp.dt))
    assert np.sign(ev.D[k - 1, 0, 0]) != np.sign(ev.D[k, 0, 0])  # the kick itself flips D
    # whatever the arm does afterwards (swinging back it does cross D = 0 along the motion, a real loss), the
    # interval of the kick is never reported
    assert "1.4950 and 1.5000" not in res.message


def test_divergence_bound_applies_right_after_a_displacement_and_at_the_start():
    raw = short_raw(**{"controller.feedback.scale": -0.3, "iterations": 1, "evaluation": False,
                       "divergence.q_max": 1.0})
    raw["disturbances"] = [{"kind": "displacement", "t": 0.5, "joints": ["elbow"], "delta": [-1.2],
                            "apply": "iterations", "iterations": [0]}]
    exp = _exp(raw)
    res = exp.run()
    ro = res.iterations[0]
    assert res.status == "diverged" and ro.diverged_at == pytest.approx(0.5)
    k = int(round(0.5 / exp.dt))
    assert np.isfinite(ro.q[k - 1]).all() and np.isnan(ro.q[k:]).all()
    assert "divergence.q_max" in ro.reason
    # a start outside the bounds: no sample at all
    ro0 = exp.closed_loop().trial([exp.initial_feedforward()], [[Disturbance(k=0, idx=np.array([0]),
                                                                             delta=np.array([2.0]))]])[0]
    assert ro0.diverged and ro0.diverged_at == 0.0 and np.isnan(ro0.q).all()


def _certify(tmp_path, changes, *extra):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(short_raw(**changes), sort_keys=False))
    return runner.invoke(app, ["certify", str(cfg), *extra])


def test_certify_json_and_exit_codes(tmp_path):
    r = _certify(tmp_path, {"controller.feedback.scale": -0.3, "controller.feedforward.upsilon": [0, 0, 1],
                            "controller.epsilon": 0.4, "controller.qfilter": {"cutoff": 2.0}}, "--json")
    d = json.loads(r.output)
    assert set(d) >= {"verdict", "explanation", "spectral_radius", "sigma_max", "growth", "notes", "loop"}
    assert r.exit_code == (0 if d["verdict"].startswith("converges") else 1)
    assert d["samples"] == 401 and d["dt"] == 0.005
    # no learning: its own verdict, exit 1
    r = _certify(tmp_path, {"controller.feedback.scale": -0.3, "controller.feedforward.enabled": False}, "--json")
    assert r.exit_code == 1 and json.loads(r.output)["verdict"] == "no learning"
    # bad input: exit 2, one line
    r = _certify(tmp_path, {"controller.epsilon": 1.5})
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1


@pytest.mark.slow  # 2001 samples (the transient needs the long horizon)
def test_without_a_q_filter_the_verdict_does_not_depend_on_few_configured_iterations(tmp_path):
    """A causal map with rho = 1 - eps but large non-normal growth: with 2 configured iterations the growth is
    still rising at J, the certificate looks further and does not say 'converges'."""
    changes = {"controller.feedback.scale": -0.3, "controller.feedforward.upsilon": [0, 0, 1], "iterations": 2,
               "horizon": 4.0, "dt": 0.002, "reference.tf": 3.0, "disturbances.0.t": 3.5, "controller.epsilon": 0.4,
               "controller.feedback.loop": "previous_step"}
    r = _certify(tmp_path, changes, "--json")
    d = json.loads(r.output)
    assert d["spectral_radius"] == pytest.approx(0.6, abs=1e-6)  # 1 - eps, the diagonal blocks (u_k = w_k + ...)
    assert d["verdict"] == "explosive transient" and r.exit_code == 1
    assert d["growth_iterations"] > 2 and d["growth"] > 10


@pytest.mark.slow  # a kappa search of 15 gains and the certificate
def test_kappa_rule_says_when_the_certificate_then_fails(tmp_path):
    """gain_rule kappa only speaks for the final equilibrium; with anti-learning weights the console says so."""
    changes = {"controller.gain_rule": "kappa", "controller.feedforward.upsilon": [10, 1, 1],
               "controller.kappa_search": {"scale_min": -0.9, "scale_max": 0.5, "num": 15}}
    r = _certify(tmp_path, changes)
    if r.exit_code == 1 and "verdict:" in r.output:
        assert "gain_rule kappa chose Gamma_fb" in " ".join(r.output.split())
    else:
        pytest.fail(f"expected a failing certificate with the paper's feedforward weights: {r.output}")


def test_run_trials_lanes_and_single_runs_agree():
    raws = [short_raw(**{"controller.feedback.scale": s, "iterations": 2}) for s in (-0.3, -0.5)]
    together = run_trials([_exp(r) for r in raws])
    for r, res in zip(raws, together):
        alone = _exp(r).run()
        for a, b in zip(res.iterations, alone.iterations):
            np.testing.assert_allclose(a.q, b.q, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("name,sets", [
    ("two_link", ["output={kind: frame_angle, frame: tip}", "controller.feedback.loop=previous_step"]),
    ("two_link", ["output={kind: frame_angle, frame: tip}", "controller.feedback.loop=model", "plant={random: 0.2, seed: 3}"]),
    ("three_link_two_motors", ["controller.feedback.loop=previous_step"]),
])
def test_trial_map_of_frame_outputs_model_error_and_two_inputs_predicts_real_trials(name, sets):
    """The certificate's tangent (TrialMap.apply) against central differences of real trials + learning updates, for
    a frame output (the tip angle through Pinocchio's frame kinematics), a model-error plant and m = 2."""
    exp = Experiment(load_config(ROOT / "configs" / f"{name}.yaml",
                                 sets + ["horizon=0.4", "reference.tf=0.3", "disturbances=[]", "iterations=1",
                                         "controller.gain_rule=paper", "controller.feedback.scale=-0.2"]))
    assert_trial_map_predicts(exp, exp.initial_feedforward(), seed=5)


def _strict(text):
    return json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))


def test_certify_json_is_strict_for_diverged_trials_deadbeat_modes_and_lost_relative_degree(tmp_path):
    r = _certify(tmp_path, {"controller.feedback.scale": -0.3, "divergence.q_max": 0.01}, "--json")
    d = _strict(r.output)
    assert r.exit_code == 1 and d["verdict"] == "diverges" and d["spectral_radius"] is None
    r = _certify(tmp_path, {"controller.feedback.scale": 1.0, "dt": 0.001, "safety.enabled": False}, "--json")
    assert r.exit_code == 1
    d = _strict(r.stdout)
    assert d["verdict"] == "relative degree lost" and "between t =" in d["explanation"]
    # with the safety envelope (the default) the runaway leaves it before D(x) changes sign: the trial stops there
    r = _certify(tmp_path, {"controller.feedback.scale": 1.0, "dt": 0.001}, "--json")
    d = _strict(r.stdout)
    assert r.exit_code == 1 and d["verdict"] == "diverges" and "left the safety envelope: joint" in d["explanation"]


def test_certify_without_a_final_equilibrium_is_not_certified(tmp_path):
    """A tip position the arm cannot hold: the learning map may contract, but the run cannot converge; exit 1."""
    changes = {"output": {"kind": "frame_position", "frame": "tip", "components": ["x"]}, "reference.yf": [0.2],
               "u0": [0.0], "controller.feedback.scale": 0.5}
    r = _certify(tmp_path, changes, "--json")
    d = _strict(r.output)
    assert r.exit_code == 1 and d["verdict"] in ("not certified", "diverges", "explosive transient")
    assert d["problems"] and "no static equilibrium" in d["problems"][0]
