"""The compiled backend (ilcrun.model.symbolic, ilcrun.loop.casadi_step): the symbolic dynamics against Pinocchio, whole trials
against the Pinocchio backend of the core on every shipped config and on the hard cases (disturbances, noise, model
error, frame outputs, both loops, divergence, lockstep lanes), the exact step Jacobians against central differences
and Pinocchio's ABA derivatives, the fallback, the recorded backend and rerun."""

from __future__ import annotations

import glob
import re
import textwrap

import casadi as ca
import h5py
import numpy as np
import pinocchio as pin
import pytest
from conftest import ROOT, short_raw
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import config_from_dict, load_config
from ilcrun.experiment.batch import run_batch
from ilcrun.experiment.experiment import Experiment
from ilcrun.loop import casadi_step as compiled
from ilcrun.loop.closed_loop import ClosedLoop
from ilcrun.loop.lanes import Lane
from ilcrun.model import symbolic
from ilcrun.model.arm import ArmModel, example_robot_data_dir
from ilcrun.model.outputs import FrameOutput

runner = CliRunner()

PRISMATIC = textwrap.dedent("""\
    <robot name="slider_arm">
      <link name="base"/>
      <link name="cart"><inertial><origin xyz="0.01 0.02 0" rpy="0 0 0"/><mass value="0.8"/>
        <inertia ixx="0.01" ixy="0.001" ixz="0" iyy="0.02" iyz="0.002" izz="0.015"/></inertial></link>
      <link name="arm"><inertial><origin xyz="0 0 -0.2" rpy="0.1 0 0"/><mass value="0.4"/>
        <inertia ixx="0.003" ixy="0" ixz="0.0005" iyy="0.004" iyz="0" izz="0.002"/></inertial></link>
      <link name="tip"><inertial><origin xyz="0 0 -0.1" rpy="0 0 0"/><mass value="0.2"/>
        <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial></link>
      <joint name="slide" type="prismatic"><parent link="base"/><child link="cart"/>
        <origin xyz="0 0 0.1" rpy="0 0.2 0"/><axis xyz="1 0 0"/><limit effort="10" velocity="10" lower="-1" upper="1"/></joint>
      <joint name="swing" type="revolute"><parent link="cart"/><child link="arm"/>
        <origin xyz="0.05 0 0" rpy="0 0 0.3"/><axis xyz="0 0.6 0.8"/><limit effort="10" velocity="10" lower="-3" upper="3"/></joint>
      <joint name="wrist" type="revolute"><parent link="arm"/><child link="tip"/>
        <origin xyz="0 0 -0.4" rpy="0 0 0"/><axis xyz="0 1 0"/><limit effort="10" velocity="10" lower="-3" upper="3"/></joint>
    </robot>""")


def _erd_arm():
    urdf = example_robot_data_dir() / "ur_description" / "urdf" / "ur5_robot.urdf"
    return ArmModel(urdf.read_text(), ["shoulder_lift_joint"], [20.0], [0.5], armature=[0.01], source="ur5")


def _arms():
    yield "two_link", Experiment(load_config(ROOT / "configs" / "two_link.yaml")).ctrl
    yield "three_link", Experiment(load_config(ROOT / "configs" / "three_link.yaml")).ctrl
    yield "prismatic+unaligned", ArmModel(PRISMATIC, ["slide", "wrist"], [3.0, 1.0, 0.5], [0.2], armature=[0.0, 0.02, 0.0])
    yield "ur5", _erd_arm()


@pytest.mark.parametrize("name,arm", list(_arms()), ids=lambda x: x if isinstance(x, str) else "")
def test_symbolic_dynamics_equal_pinocchio(name, arm):
    """M (crba), C q' + G (rnea), q'' (aba) of the transcription at random states, and a frame's angle/position
    with its Jacobian and drift, against Pinocchio's own."""
    sa = symbolic.SymbolicArm(arm)
    n = arm.n
    q, v, tau = ca.SX.sym("q", n), ca.SX.sym("v", n), ca.SX.sym("tau", n)
    M = sa.mass_matrix(q)
    f = ca.Function("f", [q, v, tau], [M, sa.bias(q, v), symbolic.chol_solve(symbolic.cholesky(M), tau - sa.bias(q, v))])
    rng = np.random.default_rng(7)
    data = arm.model.createData()
    for _ in range(5):
        qn, vn, tn = rng.uniform(-2, 2, n), rng.uniform(-3, 3, n), rng.uniform(-5, 5, n)
        Ms, bs, As = (np.array(r) for r in f(qn, vn, tn))
        Mp = pin.crba(arm.model, data, qn)
        Mp = np.triu(Mp) + np.triu(Mp, 1).T
        np.testing.assert_allclose(Ms, Mp, atol=1e-12 * max(1, np.abs(Mp).max()))
        np.testing.assert_allclose(bs.ravel(), pin.rnea(arm.model, data, qn, vn, np.zeros(n)), atol=1e-11)
        np.testing.assert_allclose(As.ravel(), pin.aba(arm.model, data, qn, vn, tn), rtol=1e-10, atol=1e-10)
    frame = [f.name for f in arm.model.frames][-1]
    for kind in ("angle", "position"):
        out = FrameOutput(arm, frame, kind, axis=(0.2, 1.0, 0.1), components=("x", "z"), q_ref=np.zeros(n))
        y, J, Jdv = symbolic.frame_output(sa, out, q, v)
        g = ca.Function("g", [q, v], [y, J, Jdv])
        for _ in range(3):
            qn, vn = rng.uniform(-1, 1, n), rng.uniform(-2, 2, n)
            got = [np.array(r) for r in g(qn, vn)]
            want = out.evaluate(arm, qn, vn)
            for a, b in zip(got, want):
                np.testing.assert_allclose(a.reshape(np.shape(b)), b, rtol=1e-10, atol=1e-12)


def test_symbolic_acceleration_derivatives_equal_pinocchio_aba_derivatives():
    """The exact derivatives the compiled step's Jacobians are made of: d q''/d(q, q', tau) of the transcription
    equal pin.computeABADerivatives (an independent, analytical derivation)."""
    arm = ArmModel(PRISMATIC, ["slide", "wrist"], [3.0, 1.0, 0.5], [0.2])
    sa = symbolic.SymbolicArm(arm)
    n = arm.n
    q, v, tau = ca.SX.sym("q", n), ca.SX.sym("v", n), ca.SX.sym("tau", n)
    acc = symbolic.chol_solve(symbolic.cholesky(sa.mass_matrix(q)), tau - sa.bias(q, v))
    f = ca.Function("f", [q, v, tau], [ca.jacobian(acc, q), ca.jacobian(acc, v), ca.jacobian(acc, tau)])
    data = arm.model.createData()
    rng = np.random.default_rng(3)
    for _ in range(4):
        qn, vn, tn = rng.uniform(-1, 1, n), rng.uniform(-2, 2, n), rng.uniform(-2, 2, n)
        pin.computeABADerivatives(arm.model, data, qn, vn, tn)
        Minv = np.triu(data.Minv) + np.triu(data.Minv, 1).T
        for got, want in zip(f(qn, vn, tn), (data.ddq_dq, data.ddq_dv, Minv)):
            np.testing.assert_allclose(np.array(got), want, rtol=1e-9, atol=1e-10)


def _scale_close(a, b, rel=1e-9):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape
    assert np.array_equal(np.isnan(a), np.isnan(b))
    ok = np.isfinite(b)
    scale = max(1.0, float(np.max(np.abs(b[ok])))) if ok.any() else 1.0
    err = float(np.max(np.abs(a[ok] - b[ok]))) if ok.any() else 0.0
    assert err <= rel * scale, (err, scale)


def _runs_equal(lc_maker, fields=("q", "dq", "ddq", "u", "u_fb", "D", "y", "e", "e_fb")):
    res = {}
    for be in ("pinocchio", "casadi"):
        exp = Experiment(lc_maker(be))
        assert exp.backend == be
        res[be] = exp.run()
    a, b = res["casadi"], res["pinocchio"]
    assert a.status == b.status and len(a.iterations) == len(b.iterations)
    for ra, rb in zip(a.iterations + [a.evaluation] * (a.evaluation is not None),
                      b.iterations + [b.evaluation] * (b.evaluation is not None)):
        for k in fields:
            _scale_close(getattr(ra, k), getattr(rb, k))
        assert ra.diverged == rb.diverged and ra.diverged_at == rb.diverged_at
        if rb.D_plant is not None:
            _scale_close(ra.D_plant, rb.D_plant)
    return res


SHIPPED = sorted(glob.glob(str(ROOT / "configs" / "*.yaml")) + glob.glob(str(ROOT / "configs" / "compare" / "*.yaml")))
# the fast slice of the default tier: two motors on three links (the paper's arm on its short case is in the hard
# cases below); the rest, with the paper's arm and the periodic reference on their full horizons, are marked slow
FAST_SHIPPED = {"three_link_two_motors.yaml"}
assert FAST_SHIPPED <= {p.split("configs/")[-1] for p in SHIPPED}, "a config of the fast slice was renamed"


@pytest.mark.parametrize("path", [pytest.param(p, marks=() if p.split("configs/")[-1] in FAST_SHIPPED
                                               else pytest.mark.slow) for p in SHIPPED],
                         ids=lambda p: p.split("configs/")[-1])
def test_every_shipped_config_equal_between_backends(path):
    """Every shipped experiment, 3 trials and the evaluation rollout (with its disturbance) on its own horizon and
    step, equal between the backends to 1e-9 of each array's scale; the literal case stops the same way."""
    def lc(be):
        return load_config(path, [f"simulation.backend={be}", "iterations=3"])

    try:
        _runs_equal(lc)
    except Exception as exc:  # the literal case: relative degree lost in trial 0 on both backends
        from ilcrun.errors import RelativeDegreeError

        if not isinstance(exc, RelativeDegreeError):
            raise
        msgs = []
        for be in ("pinocchio", "casadi"):
            with pytest.raises(RelativeDegreeError) as ei:
                Experiment(lc(be)).run()
            msgs.append(str(ei.value).split(";")[0].split("(")[0])
        assert msgs[0] == msgs[1]


HARD = {
    "impulse+torque, model loop": {"controller.feedback.loop": "model",
                                   "disturbances": [{"kind": "impulse", "t": 0.5, "joints": ["elbow"], "delta": [0.02]},
                                                    {"kind": "torque", "t": 1.2, "duration": 0.1, "joints": ["shoulder"], "delta": [0.3]}]},
    "displacement+noise, previous step": {"controller.feedback.loop": "previous_step", "noise": {"std": [1e-3, 1e-2, 0.1], "seed": 2},
                                          "disturbances": [{"kind": "displacement", "t": 0.7, "joints": ["elbow"], "delta": [0.3]}]},
    "model error + frame angle": {"plant": {"random": 0.2, "seed": 5}, "output": {"kind": "frame_angle", "frame": "tip"}},
    "frame position, model loop": {"output": {"kind": "frame_position", "frame": "tip", "components": ["x"]},
                                   "reference.yf": [0.1], "controller.feedback.loop": "model",
                                   "controller.feedback.scale": -0.3, "iterations": 1},
    "feedback off": {"controller.feedback.enabled": False},
    "diverges": {"controller.feedback.scale": 3.0, "divergence.q_max": 1.4, "safety.enabled": False},
}


@pytest.mark.parametrize("case", list(HARD))
def test_hard_cases_equal_between_backends(case):
    def lc(be):
        raw = short_raw(**HARD[case])
        raw["simulation"] = {"backend": be}
        return config_from_dict(raw)

    res = _runs_equal(lc)
    if case == "diverges":
        assert res["casadi"].status == "diverged" and res["casadi"].iterations[-1].reason == res["pinocchio"].iterations[-1].reason


def test_lockstep_lanes_equal_between_backends():
    """A batch of lanes with different gains, loops and a lane that diverges in its first trial: each lane equals
    its own pinocchio run (lanes are grouped by compiled function and mapped)."""
    changes = [{"controller.feedback.scale": s, "controller.feedback.loop": lp}
               for s in (-0.2, -0.5) for lp in ("model", "previous_step")]
    changes.append({"controller.feedback.scale": 3.0, "divergence.q_max": 1.4, "safety.enabled": False})
    got = {}
    for be in ("pinocchio", "casadi"):
        exps = []
        for ch in changes:
            raw = short_raw(**ch)
            raw["simulation"] = {"backend": be}
            exps.append(Experiment(config_from_dict(raw)))
        got[be] = run_batch(exps)
    for a, b in zip(got["casadi"], got["pinocchio"]):
        assert a.status == b.status and len(a.iterations) == len(b.iterations)
        for ra, rb in zip(a.iterations, b.iterations):
            for k in ("q", "u", "D", "y"):
                _scale_close(getattr(ra, k), getattr(rb, k))


@pytest.mark.parametrize("loop", ["model", "previous_step"])
def test_exact_jacobians_equal_central_differences(loop):
    """The compiled step's exact Jacobians against the Pinocchio backend's central differences of its own step."""
    raw = short_raw(**{"controller.feedback.loop": loop, "plant": {"random": 0.1, "seed": 1}})
    exp = Experiment(config_from_dict(raw))
    lanes = {be: Lane(exp.plant, exp.ctrl, exp.output, exp.law, exp.y_d, exp.q0, exp.dt, backend=be)
             for be in ("casadi", "pinocchio")}
    rng = np.random.default_rng(0)
    R, n, m, p = 6, exp.plant.n, exp.plant.m, exp.output.p
    X = np.concatenate([rng.uniform(-0.5, 0.5, (R, n)), rng.uniform(-1, 1, (R, n))], axis=1)
    Y2, W, c = rng.uniform(-1, 1, (R, p)), rng.uniform(-0.2, 0.2, (R, m)), rng.uniform(-1, 1, (R, m))
    tau = rng.uniform(-0.1, 0.1, (R, n))
    for te in (None, tau):
        jc = ClosedLoop([lanes["casadi"]]).jacobians(X, Y2, W, c, te)
        jp = ClosedLoop([lanes["pinocchio"]]).jacobians(X, Y2, W, c, te)
        assert ClosedLoop([lanes["casadi"]]).backend == "casadi"
        for k in ("s", "u", "y", "D"):
            np.testing.assert_allclose(jc[k][0], jp[k][0], rtol=1e-11, atol=1e-11)
            scale = max(1.0, np.abs(jp[k][1]).max())
            assert np.abs(jc[k][1] - jp[k][1]).max() <= 1e-6 * scale, k


def test_a_failed_self_check_falls_back_to_pinocchio_with_one_warning(monkeypatch, capsys):
    """A transcription that disagrees with Pinocchio (here: a bias term off by 1e-6) is never used: the loop runs
    on Pinocchio and says so once on stderr, naming the size of the mismatch."""
    orig = symbolic.SymbolicArm.bias
    monkeypatch.setattr(symbolic.SymbolicArm, "bias", lambda self, q, v, liMi=None: orig(self, q, v, liMi) + 1e-6)
    monkeypatch.setattr(compiled, "_CACHE", {})
    monkeypatch.setattr(compiled, "_CHECKED", {})
    monkeypatch.setattr(compiled, "_WARNED", set())
    for be in ("casadi", "auto"):
        raw = short_raw(**{"controller.feedback.scale": -0.41})
        raw["simulation"] = {"backend": be}
        exp = Experiment(config_from_dict(raw))
        assert exp.backend == "pinocchio"
        exp.run()
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"simulation.backend = {be}" in err[0], err
        assert re.search(r"differ from Pinocchio by 1\.\d+e-06 \(tolerance 1e-10\)\); using pinocchio$", err[0]), err


def test_a_lane_whose_constants_fail_the_step_check_leaves_the_compiled_step_to_other_lanes(monkeypatch, capsys):
    """The step check is made with a lane's constants: pd gains so large that the step overflows at the check's
    random states refuse the compiled step for that lane only; a later lane of the same key (same arm, law structure
    and dt) with ordinary gains is checked again and runs compiled (the failure used to be cached for the key, and
    every later lane of the process ran on Pinocchio); the first lane's constants stay refused after that (the
    backend of a lane does not depend on what the process ran before), and the key's functions are built once."""
    monkeypatch.setattr(compiled, "_CACHE", {})
    monkeypatch.setattr(compiled, "_CHECKED", {})
    monkeypatch.setattr(compiled, "_WARNED", set())

    def problem(kp):
        raw = short_raw(**{"controller.feedback.kind": "pd", "controller.feedback.kp": kp,
                           "controller.feedback.kd": 0.3})
        raw["simulation"] = {"backend": "casadi"}
        return Experiment(config_from_dict(raw)).problem

    bad = problem(1e150)
    assert bad.closed_loop().backend == "pinocchio"
    assert "differs from the Pinocchio step by inf" in capsys.readouterr().err
    built = dict(compiled._CACHE)
    assert len(built) == 1 and not isinstance(next(iter(built.values())), str)
    assert problem(1.5).closed_loop().backend == "casadi"
    assert problem(1e150).closed_loop().backend == "pinocchio"
    assert compiled._CACHE == built and len(compiled._CHECKED) == 2


@pytest.mark.slow  # two runs and two reruns; the casadi rerun: test_rerun
def test_run_records_the_backend_and_rerun_reproduces_on_it(tmp_path):
    cfg = tmp_path / "c.yaml"
    import yaml

    for be in ("pinocchio", "auto"):
        raw = short_raw()
        raw["simulation"] = {"backend": be}
        cfg.write_text(yaml.safe_dump(raw))
        out = tmp_path / f"{be}.h5"
        r = runner.invoke(app, ["run", str(cfg), "-o", str(out), "-q"])
        assert r.exit_code == 0, r.output
        with h5py.File(out) as f:
            assert f["law"].attrs["backend"] == ("pinocchio" if be == "pinocchio" else "casadi")
        r = runner.invoke(app, ["rerun", str(out), "-o", str(tmp_path / f"{be}.rerun.h5")])
        assert r.exit_code == 0 and "identical" in r.output, r.output


@pytest.mark.skipif(not (__import__("shutil").which("cc") or __import__("shutil").which("gcc")), reason="no C compiler")
def test_jit_compiled_step_gives_the_virtual_machine_results():
    """simulation.jit compiles the same expressions with cc: trials equal the virtual machine's to rounding."""
    res = {}
    for jit in (False, True):
        raw = short_raw(**{"controller.feedback.loop": "previous_step"})
        raw["simulation"] = {"backend": "casadi", "jit": jit}
        exp = Experiment(config_from_dict(raw))
        res[jit] = exp.run()
        comp = exp.closed_loop().compiled(False)
        assert next(iter(comp.values()))[0].jit is jit
    for ra, rb in zip(res[True].iterations, res[False].iterations):
        for k in ("q", "u", "D"):
            _scale_close(getattr(ra, k), getattr(rb, k), 1e-12)


def test_lanes_of_different_compiled_functions_in_one_loop():
    """Lanes that compile to different functions in one loop: a feedback scale of exactly 0 (no y''_{k-1} in its
    law) beside previous_step lanes in one batched linearisation (the kappa table), and a nominal lane beside a
    model-error lane in one trial (D_plant of the nominal lane is its D, as on Pinocchio)."""
    from ilcrun.analysis.kappa import kappa_table

    rows = {}
    for be in ("pinocchio", "casadi"):
        raw = short_raw(**{"controller.feedback.loop": "previous_step"})
        raw["simulation"] = {"backend": be}
        rows[be] = kappa_table(Experiment(config_from_dict(raw)), [-0.5, 0.0, 0.5])
    assert [r[:2] for r in rows["casadi"]] == [r[:2] for r in rows["pinocchio"]] and len(rows["casadi"]) == 3
    np.testing.assert_allclose([r[2] for r in rows["casadi"]], [r[2] for r in rows["pinocchio"]], rtol=1e-5)
    got = {}
    for be in ("pinocchio", "casadi"):
        exps = []
        for plant in (None, {"random": 0.2, "seed": 3}):
            raw = short_raw(**{"iterations": 1})
            raw["simulation"] = {"backend": be}
            if plant:
                raw["plant"] = plant
            exps.append(Experiment(config_from_dict(raw)))
        loop = ClosedLoop([e.problem.lane() for e in exps])
        assert loop.backend == be
        got[be] = loop.trial([e.initial_feedforward() for e in exps])
    for a, b in zip(got["casadi"], got["pinocchio"]):
        assert b.D_plant is not None
        _scale_close(a.D_plant, b.D_plant)
        _scale_close(a.q, b.q)


def test_ctrl_c_during_a_compiled_call_is_a_keyboard_interrupt_after_it():
    """SIGINT arriving inside a CasADi call is held until the call returns, then raised as KeyboardInterrupt (inside
    CasADi it would be swallowed and the call would return no outputs)."""
    import os
    import signal
    import threading

    exp = Experiment(config_from_dict(short_raw()))
    loop = exp.closed_loop()
    assert loop.backend == "casadi"
    fn = next(iter(loop.compiled(False).values()))[0]
    f = fn.trial_fn(200_000, 1)
    Lc, K = fn.trial_width(200_000)
    args = [np.zeros(fn.layout.ns), np.zeros((1, Lc * K)), np.zeros((1, Lc * K)), compiled.lane_params(loop.lanes[0])]
    # the test owns SIGINT: Python's default handler, also at the C level (a test before it in this process may have
    # left the disposition changed underneath Python)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        timer = threading.Timer(0.05, os.kill, (os.getpid(), signal.SIGINT))
        timer.start()
        with pytest.raises(KeyboardInterrupt):
            compiled._call(f, args)
        timer.join()
    finally:
        signal.signal(signal.SIGINT, previous)
    out = compiled._call(f, args)  # the handler is back and the function still works
    assert out[0].shape == (fn.layout.ns, Lc * K) and np.isfinite(out[0]).all()


@pytest.mark.slow  # two 200 000-step calls; the fast slice of signals held in CasADi: the Ctrl-C test and signals_held
def test_sigterm_during_a_compiled_call_is_held_and_raised_as_terminated_after_it():
    """SIGTERM under the CLI's handler (ilcrun.cli.signals) is held through a CasADi call as SIGINT is, then
    delivered: Terminated (a KeyboardInterrupt) right after the call, the handlers restored."""
    import os
    import signal
    import threading

    from ilcrun.cli import signals

    exp = Experiment(config_from_dict(short_raw()))
    loop = exp.closed_loop()
    fn = next(iter(loop.compiled(False).values()))[0]
    f = fn.trial_fn(200_000, 1)
    Lc, K = fn.trial_width(200_000)
    args = [np.zeros(fn.layout.ns), np.zeros((1, Lc * K)), np.zeros((1, Lc * K)), compiled.lane_params(loop.lanes[0])]
    before = signal.getsignal(signal.SIGTERM)
    with signals.handled():
        timer = threading.Timer(0.05, os.kill, (os.getpid(), signal.SIGTERM))
        timer.start()
        with pytest.raises(signals.Terminated):
            compiled._call(f, args)
        timer.join()
    assert signal.getsignal(signal.SIGTERM) == before
    out = compiled._call(f, args)
    assert out[0].shape == (fn.layout.ns, Lc * K) and np.isfinite(out[0]).all()


def test_a_signal_held_during_casadi_is_delivered_after_it_even_if_casadi_swallowed_it():
    """CasADi turns a KeyboardInterrupt raised inside it into a RuntimeError (a build then looked like an
    unsupported model and the run went on without the compiled step): under signals_held the signal is only
    recorded while CasADi runs, and delivered when the block ends, whatever the block did with its errors."""
    import os
    import signal

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            with compiled.signals_held() as held:
                os.kill(os.getpid(), signal.SIGINT)
                try:
                    raise RuntimeError("what CasADi makes of an interrupt")
                except RuntimeError:
                    pass  # the build's fallback path
                assert held == [signal.SIGINT]  # recorded, not raised, inside
        with compiled.signals_held() as held:  # nothing held: nothing raised
            pass
        assert held == []
    finally:
        signal.signal(signal.SIGINT, previous)
