"""The safety envelope (``safety:``): checked at every sample of every trial on both backends, a trial that leaves
it stops with a one-line verdict naming joint, time, value and limit, the trials before it are kept, its defaults
come from the URDF (capped at one turn), and bad values are one line, exit 2."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest
import yaml
from conftest import ROOT, short_raw
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import load_config
from ilcrun.experiment.experiment import Experiment
from ilcrun.loop.closed_loop import ClosedLoop
from ilcrun.results.readers import read_result, rollout_fields

runner = CliRunner()
TWO_PI = 2 * np.pi


def _write(tmp_path, raw, name="exp.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(raw, sort_keys=False))
    return p


def _spin_raw(**changes):
    """The short paper case with a target of 8 rad, more than a turn of y = q1 + q2: trials 0 and 1 lag behind it
    (inside the default envelope), trial 2 learns enough to take the shoulder past 2 pi."""
    return short_raw(**{"reference.yf": [8.0], **changes})


# ------------------------------------------------------------------------------------------------ the CLI verdict
def test_spinning_target_stops_with_a_verdict_and_keeps_the_trials_before(tmp_path):
    cfg = _write(tmp_path, _spin_raw())
    out = tmp_path / "spin.h5"
    r = runner.invoke(app, ["run", str(cfg), "-o", str(out)])
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output
    m = re.search(r"error: trial (\d+) left the safety envelope: joint (\w+) at t = ([0-9.]+) s, q = ([0-9.]+) rad > "
                  r"q_max = ([0-9.]+) rad", r.output)
    assert m, r.output
    j, joint, t, value, limit = int(m[1]), m[2], float(m[3]), float(m[4]), float(m[5])
    assert joint == "shoulder" and j >= 1 and value > limit and abs(limit - TWO_PI) < 0.005
    data = read_result(out)
    assert data["attrs"]["status"] == "unsafe"
    assert data["attrs"]["message"].startswith(f"trial {j} left the safety envelope: joint shoulder")
    its = list(data["iterations"])
    assert len(its) == j + 1 and data["evaluation"] is None   # the run stopped there: no later trial, no evaluation
    for ro in its[:j]:  # the finished trials before it: whole, inside the envelope
        assert np.isfinite(ro["q"]).all() and np.abs(ro["q"]).max() <= TWO_PI and not ro["diverged"]
    last = its[j]
    tt = data["reference"]["t"]
    k = int(np.argmin(np.abs(tt - t)))
    assert last["diverged"] and abs(last["diverged_at"] - t) < 1e-9
    assert np.isfinite(last["q"][:k]).all() and np.isnan(last["q"][k:]).all()
    assert np.abs(last["q"][:k]).max() <= TWO_PI   # every recorded sample is inside
    v = __import__("json").loads(last["envelope_violation"])
    assert v["joint"] == "shoulder" and v["quantity"] == "q" and v["bound"] == "q_max" and v["index"] == 0
    # the value named is the state the trial reached at that sample: the same trial without the envelope has it
    exp = Experiment(load_config(cfg, ["safety.enabled=false", f"iterations={j + 1}", "evaluation=false"]))
    free = exp.run().iterations[j]
    assert abs(free.q[k, 0] - v["value"]) < 1e-12 and free.q[k, 0] > TWO_PI
    assert np.abs(free.q[:k]).max() <= TWO_PI    # and it is the first sample outside
    np.testing.assert_array_equal(free.q[:k], last["q"][:k])
    # the stored rollout reads back with its violation (resume and continue see where it stopped)
    import h5py

    with h5py.File(out, "r") as f:
        ro = rollout_fields(f[f"iterations/{j:04d}"], data["reference"]["y_d"])
        assert ro["violation"].joint == "shoulder" and ro["diverged"]
        env = __import__("json").loads(f["model"].attrs["safety_envelope"])
    assert env["q_max"] == [TWO_PI, TWO_PI] and env["joints"] == ["shoulder", "elbow"]


def test_disabled_envelope_runs_the_same_config_to_the_end(tmp_path):
    cfg = _write(tmp_path, _spin_raw(**{"safety": {"enabled": False}}))
    r = runner.invoke(app, ["run", str(cfg), "-o", str(tmp_path / "free.h5"), "-q"])
    assert r.exit_code == 0, r.output
    data = read_result(tmp_path / "free.h5")
    assert data["attrs"]["status"] == "complete" and len(data["iterations"]) == 3


def test_a_kick_out_of_the_envelope_in_a_learning_trial_and_in_the_evaluation(tmp_path):
    """A displacement of 6 rad in trial 1 throws the shoulder past 2 pi at the kick's sample: trial 1 stops there;
    the same kick in the evaluation rollout only: every learning trial is kept, the evaluation stops."""
    raw = short_raw(**{"disturbances.0.apply": "iterations", "disturbances.0.iterations": [1],
                       "disturbances.0.delta": [6.0]})
    exp = Experiment(load_config(_write(tmp_path, raw)))
    res = exp.run()
    assert res.status == "unsafe" and len(res.iterations) == 2 and res.evaluation is None
    v = res.violation
    assert v is not None and v.joint == "shoulder" and v.quantity == "q" and abs(v.t - 1.5) < 1e-9
    assert res.message == f"trial 1 {v.line()}"
    raw = short_raw(**{"disturbances.0.delta": [6.0]})
    res = Experiment(load_config(_write(tmp_path, raw, "ev.yaml"))).run()
    assert res.status == "unsafe" and len(res.iterations) == 3 and res.evaluation is not None
    assert all(np.isfinite(ro.q).all() for ro in res.iterations)
    assert res.message.startswith("the evaluation rollout left the safety envelope: joint shoulder at t = 1.500 s")


def test_the_shipped_kick_stays_inside_the_default_envelope():
    """configs/two_link.yaml's evaluation kick of 0.8 rad at 6 s, applied to trial 0's feedforward w_0 (the learned
    inputs are measured by benchmarks/envelope_margins.py): inside the default envelope, with margin."""
    exp = Experiment(load_config(ROOT / "configs" / "two_link.yaml", ["iterations=1"]))
    w = exp.initial_feedforward()
    ro = exp.simulate(w, exp.disturbances_for(None), "evaluation", "evaluation")
    env = exp.problem.envelope
    assert ro.violation is None and not ro.diverged
    assert np.abs(ro.q).max() < env.q_hi.min() and np.abs(ro.dq).max() < env.dq_max.min()


# ------------------------------------------------------------------------------------------------ both backends
def _problem(tmp_path, sets):
    return Experiment(load_config(_write(tmp_path, short_raw()), sets)).problem


@pytest.mark.parametrize("sets, quantity", [
    (["safety.q_max=0.5"], "q"),                       # trial 0 of the short case: max |q| 0.68 rad
    (["safety.dq_max=1.0"], "q'"),                     # max |q'| 1.40 rad/s
    (["robot.effort_limits=[0.9]", "safety.u_max=[0.7]"], "u"),  # max |u| 1.01 N m without limits
    (["disturbances.0.delta=[6.0]"], "q"),             # the evaluation kick at 1.5 s, 6 rad: past 2 pi at once
])
def test_both_backends_stop_at_the_same_sample(tmp_path, sets, quantity):
    pb = _problem(tmp_path, sets)
    w = pb.initial_feedforward()
    kick = pb.disturbances_for(None)  # the evaluation's kick (0.8 rad at 1.5 s unless changed): a split trial
    got = {}
    for be in ("pinocchio", "casadi"):
        loop = ClosedLoop([pb.lane()], backend=be)
        assert loop.backend == be
        got[be] = loop.trial([w], [kick])[0]
    a, b = got["pinocchio"], got["casadi"]
    assert a.violation is not None and b.violation is not None
    assert a.violation.quantity == b.violation.quantity == quantity
    assert a.violation.joint == b.violation.joint and a.diverged_at == b.diverged_at
    assert abs(a.violation.value - b.violation.value) < 1e-9 * max(1.0, abs(a.violation.value))
    k = int(round(a.diverged_at / pb.dt))
    for ro in (a, b):
        assert np.isfinite(ro.q[:k]).all() and np.isnan(ro.q[k:]).all() and np.isnan(ro.u[k:]).all()
    # independently of the check: the first sample outside, from the same trial without the envelope
    ro = ClosedLoop([replace(pb.lane(), envelope=None)], backend="pinocchio").trial([w], [kick])[0]
    env = pb.envelope
    series = {"q": np.abs(ro.q) > env.q_hi, "q'": np.abs(ro.dq) > env.dq_max, "u": np.abs(ro.u) > env.u_max}[quantity]
    assert int(np.flatnonzero(series.any(axis=1))[0]) == k
    if quantity == "u":  # the input the plant receives is the saturated one: at most the effort limit, above u_max
        assert 0.7 < abs(a.violation.value) <= 0.9


def test_a_lane_that_leaves_the_envelope_drops_out_without_changing_the_others(tmp_path):
    """Lockstep lanes (a sweep's batch): one lane's input check stops it, the other lane is the same as alone."""
    pb = _problem(tmp_path, ["robot.effort_limits=[0.9]", "safety.u_max=[0.7]"])
    free = _problem(tmp_path, ["robot.effort_limits=[0.9]"])
    w = pb.initial_feedforward()
    for be in ("pinocchio", "casadi"):
        both = ClosedLoop([pb.lane(), free.lane()], backend=be).trial([w, w])
        alone = ClosedLoop([free.lane()], backend=be).trial([w])[0]
        assert both[0].violation is not None and both[0].violation.quantity == "u"
        assert both[1].violation is None and not both[1].diverged
        np.testing.assert_allclose(both[1].q, alone.q, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------------------ defaults
URDF = """<?xml version="1.0"?>
<robot name="limited">
  <link name="base"/>
  <link name="l1"><inertial><origin xyz="0 0 -0.05"/><mass value="0.5"/>
    <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial></link>
  <link name="l2"><inertial><origin xyz="0 0 -0.05"/><mass value="0.5"/>
    <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial></link>
  <joint name="hip" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 1 0"/>
    <limit lower="-1.0" upper="2.5" effort="4" velocity="3.5"/></joint>
  <joint name="knee" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0 0 -0.1"/><axis xyz="0 1 0"/>
    <limit lower="-50" upper="40" effort="2" velocity="500"/></joint>
</robot>
"""


def _limited(tmp_path, **changes):
    (tmp_path / "limited.urdf").write_text(URDF)
    raw = short_raw(**{"robot.urdf": "limited.urdf", "robot.actuated": ["hip"], "disturbances.0.joints": ["hip"],
                       **changes})
    return _write(tmp_path, raw)


def test_defaults_come_from_the_urdf_capped_at_one_turn(tmp_path):
    from ilcrun.config.sections import DQ_CAP

    env = Experiment(load_config(_limited(tmp_path, **{"robot.effort_limits": "urdf"}))).problem.envelope
    np.testing.assert_array_equal(env.q_lo, [-1.0, -TWO_PI])     # hip's own range; knee's capped at one turn
    np.testing.assert_array_equal(env.q_hi, [2.5, TWO_PI])
    np.testing.assert_array_equal(env.dq_max, [3.5, DQ_CAP])     # hip's velocity limit; knee's 500 capped
    np.testing.assert_array_equal(env.u_max, [4.0])              # = robot.effort_limits (the URDF's effort here)
    assert env.joints == ("hip", "knee") and env.inputs == ("hip",)
    env = Experiment(load_config(_limited(tmp_path))).problem.envelope
    assert np.isinf(env.u_max).all()                             # no effort limits: no input bound
    given = Experiment(load_config(_limited(tmp_path), ["safety.q_max=[0.5, 3]", "safety.dq_max=2",
                                                        "safety.u_max=1"])).problem.envelope
    np.testing.assert_array_equal(given.q_lo, [-0.5, -3.0])
    np.testing.assert_array_equal(given.dq_max, [2.0, 2.0])
    np.testing.assert_array_equal(given.u_max, [1.0])
    assert Experiment(load_config(_limited(tmp_path), ["safety.enabled=false"])).problem.envelope is None


def test_a_violation_below_the_lower_urdf_limit_names_q_min(tmp_path):
    """The URDF's asymmetric range: a kick of -2 rad takes the hip below its lower limit -1 rad."""
    cfg = _limited(tmp_path, **{"disturbances.0.joints": ["hip"], "disturbances.0.delta": [-3.0],
                                "disturbances.0.apply": "iterations", "disturbances.0.iterations": [0],
                                "reference.yf": [0.3], "u0": [0.0]})
    res = Experiment(load_config(cfg)).run()
    v = res.violation
    assert res.status == "unsafe" and v is not None and v.joint == "hip" and v.bound == "q_min" and v.limit == -1.0
    assert v.value < -1.0 and "q = -" in res.message and "< q_min = -1 rad" in res.message


# ------------------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("sets, pattern", [
    (["safety.q_max=-1"], "safety.q_max"),
    (["safety.dq_max=0"], "safety.dq_max"),
    (["safety.u_max=[1, 2]"], "safety.u_max = [1.0, 2.0]: needs 1 values"),
    (["safety.q_max=[1, 2, 3]"], "safety.q_max = [1.0, 2.0, 3.0]: needs 2 values"),
    (["safety.speed=3"], "safety.speed"),
    (["safety.q_max=abc"], "safety.q_max"),
    (["safety.enabled=false", "safety.q_max=[1]"], "safety.q_max = [1.0]: a bound with safety.enabled = false "
                                                   "is never checked"),
    (["q0=[7, 0]", "divergence.q_max=100"], "q0 = [7.0, 0.0]: joint 'shoulder' starts at 7 rad, outside the safety "
                                            "envelope"),
])
def test_bad_safety_values_are_one_line_exit_2(tmp_path, sets, pattern):
    cfg = _write(tmp_path, short_raw())
    out = tmp_path / "bad.h5"
    args = ["run", str(cfg), "-o", str(out), "-q"]
    for s in sets:
        args += ["--set", s]
    r = runner.invoke(app, args)
    assert r.exit_code == 2, r.output
    assert pattern in " ".join(r.output.split()), r.output
    assert "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1
    assert not out.exists()


def test_a_sweep_point_that_leaves_the_envelope_is_unsafe_with_the_verdict(tmp_path):
    import h5py

    _write(tmp_path, short_raw(), "base.yaml")
    (tmp_path / "sw.yaml").write_text("base: base.yaml\naxes:\n  reference.yf: [[1.0], [8.0]]\n")
    r = runner.invoke(app, ["sweep", str(tmp_path / "sw.yaml"), "-o", str(tmp_path / "sw.h5"), "-q"])
    assert r.exit_code == 0, r.output
    with h5py.File(tmp_path / "sw.h5", "r") as f:
        status = [s.decode() if isinstance(s, bytes) else s for s in f["table"]["status"]]
        msgs = {f["points"][k].attrs["index"]: f["points"][k].attrs["message"] for k in f["points"]}
    assert status == ["complete", "unsafe"]
    assert "1 left the safety envelope" in " ".join(r.output.split())
    assert msgs[1].startswith("trial 2 left the safety envelope: joint shoulder at t = ")
