"""ilcrun.real_arm.learner and `ilcrun learn`: the learning update on measured trials equals the next trial of a run, the
feedback controller's input equals the core's, and bad input is one line with exit code 2."""

from __future__ import annotations

import subprocess
import sys

import h5py
import numpy as np
import pytest
import yaml
from conftest import closed_form_two_link, short_raw
from typer.testing import CliRunner

from ilcrun.cli import app
from ilcrun.config import config_from_dict
from ilcrun.experiment.experiment import Experiment
from ilcrun.real_arm import Learner, MeasuredTrial, TrialError, write_trial_csv

runner = CliRunner()


def _raw(**changes) -> dict:
    """The paper's arm on a 0.5 s horizon, dt 0.01 s, three trials, no disturbance."""
    raw = short_raw(**{"horizon": 0.5, "dt": 0.01, "reference.tf": 0.4, **changes})
    raw["disturbances"] = []
    raw["evaluation"] = False
    return raw


CASES = {
    "paper": {},
    "qfilter": {"controller.qfilter": {"order": 2, "cutoff": 5.0, "apply": "input"}},
    "increment_filter_previous_step": {"controller.qfilter": {"order": 2, "cutoff": 8.0, "apply": "increment"},
                                       "controller.feedback.loop": "previous_step"},
    "noise": {"noise": {"std": [1e-4, 1e-3, 1e-2], "seed": 3}, "controller.feedback.loop": "previous_step"},
    "noise_model_loop": {"noise": {"std": [1e-4, 1e-3, 1e-2], "seed": 4}},
    "model_error": {"plant": {"random": 0.2, "seed": 5}},
    "frame_output_model_error": {"output": {"kind": "frame_angle", "frame": "tip"}, "plant": {"random": 0.2, "seed": 2},
                                 "controller.feedback.loop": "previous_step"},
}


def _config(tmp_path, raw, name="exp.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(raw, sort_keys=False))
    return p


def _run_file(tmp_path, raw, name="run"):
    cfg = _config(tmp_path, raw, f"{name}.yaml")
    out = tmp_path / f"{name}.h5"
    r = runner.invoke(app, ["run", str(cfg), "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    return cfg, out


def _stored(out, key="u_ff"):
    with h5py.File(out, "r") as f:
        return [f["iterations"][k][key][()] for k in sorted(f["iterations"])]


def _read_csv(path):
    lines = path.read_text().splitlines()
    return lines[0].split(","), np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])


# ------------------------------------------------------------------------------------------------ reproduction
# the fast slice: the paper's law, noise on the previous-step loop, a frame output on a model-error plant
LEARN_FAST = {"paper", "noise", "frame_output_model_error"}
assert LEARN_FAST <= set(CASES)


@pytest.mark.parametrize("case", [pytest.param(c, marks=() if c in LEARN_FAST else pytest.mark.slow) for c in CASES])
def test_learn_reproduces_the_next_trial_of_a_run(tmp_path, case):
    """`ilcrun learn CONFIG RUN --trial j` writes the feedforward trial j+1 of that run used (its stored u_ff), to
    1e-12 of its scale, for every j; the API gives the same numbers."""
    cfg, out = _run_file(tmp_path, _raw(**CASES[case]))
    uff = _stored(out)
    learner = Learner.from_config(cfg)
    for j in range(len(uff) - 1):
        nxt = tmp_path / f"next{j}.csv"
        r = runner.invoke(app, ["learn", str(cfg), str(out), "--trial", str(j), "-o", str(nxt)])
        assert r.exit_code == 0, r.output
        head, data = _read_csv(nxt)
        assert head == ["t", "u_ff_shoulder"]
        np.testing.assert_array_equal(data[:, 0], learner.t)
        scale = np.abs(uff[j + 1]).max()
        assert np.abs(data[:, 1:] - uff[j + 1]).max() <= 1e-12 * scale, case
        tr, jj = MeasuredTrial.from_run(out, j)
        w = learner.next_feedforward(tr, jj)
        np.testing.assert_array_equal(w, data[:, 1:])   # the file holds the doubles exactly (repr)
    # default: the last learning trial (its successor was not run; the value is what a next run would use)
    r = runner.invoke(app, ["learn", str(cfg), str(out), "-o", str(tmp_path / "last.csv"), "-q"])
    assert r.exit_code == 0 and r.output == ""
    tr, jj = MeasuredTrial.from_run(out)
    assert jj == len(uff) - 1
    np.testing.assert_array_equal(_read_csv(tmp_path / "last.csv")[1][:, 1:], learner.next_feedforward(tr, jj))


def test_update_matches_an_independent_derivation(tmp_path):
    """The paper's rule (6) by hand: w_{j+1} = u_j + eps D^-1 Ups_r^-1 e_j, D = C M^-1 S from the closed-form
    Lagrangian of the arm (conftest), e_j = sum_i Ups^ff_i (y_d^(i) - y^(i)) from the measured outputs."""
    raw = _raw(**{"simulation.backend": "pinocchio"})
    exp = Experiment(config_from_dict(raw))
    ro = exp.run().iterations[1]
    learner = Learner(exp)
    w = learner.next_feedforward(MeasuredTrial(t=ro.t, q=ro.q, dq=ro.dq, ddq=ro.ddq, u=ro.u, u_ff=ro.u_ff), 1)
    ups = np.array([float(x) for x in raw["controller"]["feedforward"]["upsilon"]])
    eps = raw["controller"]["epsilon"]
    C, S = np.array([[1.0, 1.0]]), np.array([[1.0], [0.0]])
    yd = exp.y_d[:, 0, :]
    y = np.stack([ro.q @ C.T, ro.dq @ C.T, ro.ddq @ C.T], axis=-1)[:, 0, :]
    e = (ups[None, :] * (yd - y)).sum(axis=1)
    want = np.empty_like(w)
    for k in range(len(ro.t)):
        M, _, _ = closed_form_two_link(ro.q[k], ro.dq[k])
        D = (C @ np.linalg.solve(M, S))[0, 0]
        want[k] = ro.u[k] + eps * e[k] / (D * ups[2])
    assert np.abs(w - want).max() <= 1e-12 * np.abs(want).max()   # measured 1.5e-15


@pytest.mark.parametrize("with_y", [False, True])
@pytest.mark.parametrize("output", ["linear", "frame_angle"])
def test_csv_trial_reproduces_the_next_trial(tmp_path, with_y, output):
    """A CSV of the logged signals (what a lab writes; y computed from q, q', q'' through the output map when its
    columns are absent) gives the same next feedforward as the run file."""
    raw = _raw(**({"noise": {"std": [1e-4, 1e-3, 1e-2], "seed": 1}} if with_y else {}),
               **({"output": {"kind": "frame_angle", "frame": "tip"}} if output == "frame_angle" else {}))
    cfg, out = _run_file(tmp_path, raw)
    uff = _stored(out)
    exp = Experiment(config_from_dict(raw))
    with h5py.File(out, "r") as f:
        from ilcrun.loop.rollout import Rollout
        from ilcrun.results.readers import rollout_fields

        ro = Rollout(**rollout_fields(f["iterations/0000"]))
    csv = tmp_path / "trial0.csv"
    write_trial_csv(csv, ro, exp.ctrl.joint_names, exp.ctrl.actuated, with_y=with_y)
    r = runner.invoke(app, ["learn", str(cfg), str(csv), "-o", str(tmp_path / "n.csv")])
    assert r.exit_code == 0, r.output
    got = _read_csv(tmp_path / "n.csv")[1][:, 1:]
    assert np.abs(got - uff[1]).max() <= 1e-12 * np.abs(uff[1]).max()
    # the same file as a spreadsheet program writes it (byte-order mark, CRLF, a comment line)
    csv2 = tmp_path / "trial0_excel.csv"
    csv2.write_bytes(b"\xef\xbb\xbf# logged on the arm\r\n" + csv.read_text().replace("\n", "\r\n").encode())
    learner = Learner.from_config(cfg)
    np.testing.assert_array_equal(learner.next_feedforward(MeasuredTrial.from_csv(csv2, learner)), got)


def test_initial_feedforward_and_readback(tmp_path):
    raw = _raw(u0="quasi_static")
    cfg = _config(tmp_path, raw)
    r = runner.invoke(app, ["learn", str(cfg), "--initial", "-o", str(tmp_path / "w0.csv")])
    assert r.exit_code == 0, r.output
    learner = Learner.from_config(cfg)
    w0 = learner.read_feedforward(tmp_path / "w0.csv")
    np.testing.assert_array_equal(w0, learner.initial_feedforward())
    cfg2, out = _run_file(tmp_path, raw, "q")
    np.testing.assert_array_equal(_stored(out)[0], w0)   # the run's trial 0 used exactly this w_0


# ------------------------------------------------------------------------------------------------ the controller
@pytest.mark.parametrize("case", ["model", "previous_step", "model_error", "frame_previous_step", "feedback_off"])
def test_controller_input_equals_the_stored_input(case):
    """FeedbackController.compute_input at the states of a simulated trial gives the core's u sample by sample
    (1e-12), with the previous sample's measured y'' (or q'') for loop previous_step."""
    ch = {"model": {}, "previous_step": {"controller.feedback.loop": "previous_step"},
          "model_error": {"plant": {"random": 0.2, "seed": 4}},
          "frame_previous_step": {"output": {"kind": "frame_angle", "frame": "tip"}, "controller.feedback.loop": "previous_step"},
          "feedback_off": {"controller.feedback.enabled": False, "iterations": 1}}[case]
    for backend in ("pinocchio", "casadi"):
        exp = Experiment(config_from_dict(_raw(**ch, **{"simulation.backend": backend})))
        ro = exp.run().iterations[-1]
        ctrl = Learner(exp).controller(ro.u_ff)
        for use_ddq in (False, True):
            ctrl.reset()
            u = np.empty_like(ro.u)
            for k, tk in enumerate(ro.t):
                prev = {} if k == 0 else ({"ddq_prev": ro.ddq[k - 1]} if use_ddq else {"ddy_prev": ro.y[k - 1, :, 2]})
                u[k] = ctrl.compute_input(tk, ro.q[k], ro.dq[k], **prev)
            assert np.abs(u - ro.u).max() <= 1e-12 * max(1.0, np.abs(ro.u).max()), (case, backend, use_ddq)
        if case == "feedback_off":
            np.testing.assert_array_equal(u, ro.u_ff)
        tr = MeasuredTrial(t=ro.t, q=ro.q, dq=ro.dq, ddq=ro.ddq, u=ro.u, u_ff=ro.u_ff, y=ro.y)
        assert np.abs(Learner(exp).law_input(tr) - ro.u).max() <= 1e-12 * max(1.0, np.abs(ro.u).max())


def test_controller_saturates_as_the_core_does():
    """With robot.effort_limits binding, the controller's u is the core's saturated u sample by sample."""
    umax = float(np.abs(Experiment(config_from_dict(_raw())).run().iterations[-1].u).max())
    lim = 0.7 * umax
    for backend in ("pinocchio", "casadi"):
        exp = Experiment(config_from_dict(_raw(**{"robot.effort_limits": [lim], "simulation.backend": backend})))
        ro = exp.run().iterations[-1]
        assert np.isclose(np.abs(ro.u).max(), lim)  # the limit binds in the stored trial
        ctrl = Learner(exp).controller(ro.u_ff)
        u = np.array([ctrl.compute_input(tk, ro.q[k], ro.dq[k]) for k, tk in enumerate(ro.t)])
        assert np.abs(u).max() <= lim
        assert np.abs(u - ro.u).max() <= 1e-12 * umax, backend


def test_controller_refuses_what_it_cannot_compute():
    exp = Experiment(config_from_dict(_raw(**{"controller.feedback.loop": "previous_step"})))
    learner = Learner(exp)
    ctrl = learner.controller(learner.initial_feedforward())
    q, v = exp.q0, np.zeros(exp.ctrl.n)
    ctrl.compute_input(0.0, q, v)
    with pytest.raises(ValueError, match="previous_step needs the measured y''"):
        ctrl.compute_input(0.01, q, v)
    with pytest.raises(ValueError, match="outside the trial"):
        ctrl.compute_input(0.6, q, v, ddy_prev=[0.0])
    with pytest.raises(TrialError, match="shape"):
        learner.controller(np.zeros((3, 1)))
    with pytest.raises(ValueError, match="finite real numbers"):
        ctrl.compute_input(0.01, np.array([np.nan, 0.0]), v, ddy_prev=[0.0])
    with pytest.raises(ValueError, match="finite real numbers"):
        ctrl.compute_input(0.01, q[:1], v, ddy_prev=[0.0])
    with pytest.raises(ValueError, match="not a finite time"):
        ctrl.compute_input(float("nan"), q, v, ddy_prev=[0.0])


# ------------------------------------------------------------------------------------------------ certificate
def test_certify_on_a_measured_trial_is_the_certificate_of_that_trial(tmp_path):
    """Learner.certify(trial) is certify(exp, ro, w) about the same trial (here a noise-free simulated one)."""
    from ilcrun.analysis.certificate import certify
    from ilcrun.analysis.stability import analyze

    raw = _raw(**{"controller.qfilter": {"order": 2, "cutoff": 5.0, "apply": "input"}, "simulation.backend": "pinocchio"})
    cfg, out = _run_file(tmp_path, raw)
    learner = Learner.from_config(cfg)
    tr, j = MeasuredTrial.from_run(out, 1)
    got = learner.certify(tr)
    exp = Experiment(config_from_dict(raw))
    ro = exp.run().iterations[1]
    want = certify(exp, ro, ro.u_ff, analyze(exp, None))
    assert got.verdict == want.verdict
    assert got.spectral_radius == pytest.approx(want.spectral_radius, rel=1e-6)
    r = runner.invoke(app, ["learn", str(cfg), str(out), "--trial", "1", "--certify", "-o", str(tmp_path / "n.csv")])
    assert r.exit_code == (0 if want.verdict.startswith("converges") else 1), r.output
    assert f"certificate about {out}:/iterations/0001: {want.verdict}" in " ".join(r.output.split())
    assert (tmp_path / "n.csv").is_file()


# ------------------------------------------------------------------------------------------------ bad input
@pytest.fixture(scope="module")
def bad_setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bad")
    raw = _raw()
    cfg, out = _run_file(tmp, raw)
    exp = Experiment(config_from_dict(raw))
    with h5py.File(out, "r") as f:
        from ilcrun.loop.rollout import Rollout
        from ilcrun.results.readers import rollout_fields

        ro = Rollout(**rollout_fields(f["iterations/0000"]))
    good = tmp / "good.csv"
    write_trial_csv(good, ro, exp.ctrl.joint_names, exp.ctrl.actuated, with_y=False)
    return tmp, cfg, out, good


def _edit(good, tmp, name, fn):
    lines = good.read_text().splitlines()
    p = tmp / name
    p.write_text("\n".join(fn(lines)) + "\n")
    return p


def _cols(lines, fn):
    rows = [ln.split(",") for ln in lines]
    return [",".join(r) for r in fn(rows)]


BAD = {
    "missing column": (lambda L: _cols(L, lambda R: [r[:1] + r[2:] for r in R]), "column 'q_shoulder' [rad] is missing"),
    "wrong joint name": (lambda L: [L[0].replace("q_elbow", "q_ellbow", 1)] + L[1:], "column 'q_ellbow': 'ellbow' is not a joint"),
    "input of a passive joint": (lambda L: [L[0].replace("u_ff_shoulder", "u_ff_elbow")] + L[1:],
                                 "'elbow' is not an actuated joint of the URDF (a passive joint has no input)"),
    "non-monotonic t": (lambda L: L[:5] + [L[6], L[5]] + L[7:], "column 't': not increasing at sample 5"),
    "non-uniform t": (lambda L: L[:4] + [L[4].replace("0.03", "0.0312", 1)] + L[5:], "column 't': not uniform"),
    "dt mismatch": (lambda L: [L[0]] + [",".join([repr(0.02 * k)] + ln.split(",")[1:]) for k, ln in enumerate(L[1:])],
                    "column 't': step 0.02 s but the config's dt is 0.01 s"),
    "horizon mismatch": (lambda L: L[:-5], "column 't': 46 samples from 0 to 0.45 s; the config's grid has 51"),
    "grid offset": (lambda L: [L[0]] + [",".join([repr(0.01 * k + 0.005)] + ln.split(",")[1:]) for k, ln in enumerate(L[1:])],
                    "column 't': t = 0.005 s at sample 0; the config's grid has 0.0 s there"),
    "NaN": (lambda L: L[:8] + [",".join(L[8].split(",")[:3] + ["nan"] + L[8].split(",")[4:])] + L[9:],
            "line 9: column 'dq_shoulder': value nan; every value must be a finite number"),
    "not a number": (lambda L: L[:3] + [L[3].replace(",", ",abc,", 1).replace(",abc,", ",abc", 1)] + L[4:],
                     "is not a number"),
    "short row": (lambda L: L[:3] + [",".join(L[3].split(",")[:-1])] + L[4:], "line 4: 8 values; the header has 9 columns"),
    "no acceleration": (lambda L: _cols(L, lambda R: [r[:5] + r[7:] for r in R]),
                        "needs the accelerations ddq (or the output's second derivative ddy)"),
    "partial block": (lambda L: _cols(L, lambda R: [r[:5] + r[6:] for r in R]), "column 'ddq_shoulder' is missing: accelerations"),
    "duplicate column": (lambda L: _cols(L, lambda R: [r + [r[1]] for r in R]), "column 'q_shoulder' appears twice"),
    "empty": (lambda L: [], "no header line"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_csv_is_one_line_with_exit_2(bad_setup, case):
    tmp, cfg, out, good = bad_setup
    fn, msg = BAD[case]
    p = _edit(good, tmp, f"bad_{case.replace(' ', '_')}.csv", fn)
    dest = tmp / f"n_{case.replace(' ', '_')}.csv"
    r = runner.invoke(app, ["learn", str(cfg), str(p), "-o", str(dest)])
    assert r.exit_code == 2, (case, r.output)
    text = " ".join(r.output.split())
    assert text.startswith(f"error: {p}") and msg in text, (case, text)
    assert len(r.output.strip().splitlines()) == 1 or len(text) > 150   # one line (wrapped by the test terminal)
    assert not dest.exists()


def test_bad_run_files_and_output(bad_setup, tmp_path):
    tmp, cfg, out, good = bad_setup
    dest = tmp_path / "n.csv"

    def fails(args, msg):
        r = runner.invoke(app, ["learn", *map(str, args)])
        assert r.exit_code == 2, r.output
        assert msg in " ".join(r.output.split()), r.output
        assert "Traceback" not in r.output

    fails([cfg, out, "--trial", "3", "-o", dest], "--trial 3: out of range; the file has learning trials 0 .. 2")
    fails([cfg, out, "--trial", "-1", "-o", dest], "--trial -1: out of range")
    sw = tmp_path / "sw.yaml"
    sw.write_text(yaml.safe_dump({"base": str(cfg), "axes": {"controller.epsilon": [0.3, 0.5]}, "store": "summary"}))
    sweep = tmp_path / "sweep.h5"
    r = runner.invoke(app, ["sweep", str(sw), "-o", str(sweep), "-q"])
    assert r.exit_code == 0, r.output
    fails([cfg, sweep, "-o", dest], f"{sweep}: a sweep file; learn needs the result file of one `ilcrun run`")
    trunc = tmp_path / "trunc.h5"
    trunc.write_bytes(out.read_bytes()[:3000])
    fails([cfg, trunc, "-o", dest], f"{trunc}: not a readable HDF5 file (")
    dcfg, dout = _run_file(tmp_path, _raw(**{"divergence.q_max": 0.2}), "div")
    fails([dcfg, dout, "--trial", "0", "-o", dest], "trial 0 diverged at t = ")
    fails([cfg, tmp_path / "missing.csv", "-o", dest], "missing.csv: file not found")
    fails([cfg, "-o", dest], "TRIAL is missing")
    dest.write_text("keep\n")
    fails([cfg, out, "-o", dest], f"{dest}: exists; use --force")
    assert dest.read_text() == "keep\n"
    fails([cfg, out, "-o", out, "--force"], "is the trial file being run")
    fails([cfg, out, "-o", tmp_path / "nofolder" / "n.csv"], "does not exist")
    r = runner.invoke(app, ["learn", str(cfg), str(out), "-o", str(dest), "--force", "-q"])
    assert r.exit_code == 0 and dest.read_text().startswith("t,u_ff_shoulder\n")
    # a config with another grid than the run's (here by --set): the t column says so
    fails([cfg, out, "-o", tmp_path / "m.csv", "--set", "dt=0.005"], "step 0.01 s but the config's dt is 0.005 s")
    fails([cfg, out, "-o", tmp_path / "m.csv", "--set", "horizon=0.4"], "51 samples from 0 to 0.5 s; the config's grid has 41")
    fails([cfg, out, "--initial", "-o", tmp_path / "m.csv"], "--initial writes w_0 and reads no trial")


def test_rules_that_need_extra_rollouts_are_refused():
    """A rule estimating its update from extra rollouts per trial (model_free) cannot learn from one measured trial."""
    from types import SimpleNamespace

    stub = SimpleNamespace(cfg=SimpleNamespace(controller=SimpleNamespace(
        model_dump=lambda: {"feedforward": {"rule": "paper"}, "learning": {"rule": "model_free"}})))
    with pytest.raises(TrialError, match="controller.learning.rule = model_free: estimates its gradient from extra rollouts"):
        Learner(stub)._check_rule()
    stub.cfg.controller.model_dump = lambda: {"feedforward": {"rule": "arimoto"}}
    Learner(stub)._check_rule()


@pytest.mark.process
def test_bad_input_in_a_real_process_and_debug(bad_setup):
    """The real console entry point: one 'error:' line, exit 2, no traceback; --debug shows the traceback."""
    tmp, cfg, out, good = bad_setup
    p = _edit(good, tmp, "nan_proc.csv", BAD["NaN"][0])
    cmd = [sys.executable, "-m", "ilcrun", "learn", str(cfg), str(p), "-o", str(tmp / "proc.csv")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: ") and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "ilcrun", "--debug", *cmd[3:]], capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "Traceback" in proc.stderr and "TrialError" in proc.stderr


def test_api_arrays_are_checked():
    exp = Experiment(config_from_dict(_raw()))
    learner = Learner(exp)
    N, n = exp.N, exp.ctrl.n
    ok = dict(t=exp.t, q=np.zeros((N, n)), dq=np.zeros((N, n)), ddq=np.zeros((N, n)), u=np.zeros((N, 1)),
              u_ff=np.zeros((N, 1)))
    learner.next_feedforward(MeasuredTrial(**ok))
    with pytest.raises(TrialError, match=r"q: shape \[51, 3\]; needs \(51, 2\)"):
        learner.next_feedforward(MeasuredTrial(**{**ok, "q": np.zeros((N, 3))}))
    bad = ok["u"].copy()
    bad[7, 0] = np.inf
    with pytest.raises(TrialError, match=r"u: value inf at sample 7 \(t = 0.07 s\)"):
        learner.next_feedforward(MeasuredTrial(**{**ok, "u": bad}))
    with pytest.raises(TrialError, match="needs the accelerations"):
        learner.next_feedforward(MeasuredTrial(**{**ok, "ddq": None}))
    y = np.full((N, 1, 3), np.nan)
    y[:, 0, 2] = 0.0  # y'' measured, y and y' from q and q'
    learner.next_feedforward(MeasuredTrial(**{**ok, "ddq": None, "y": y}))


# ------------------------------------------------------------------------------------------------ a lab's loop
def _lab_trial(plant, ctrl, learner, w, loop):
    """A stand-in for the real arm: the plant's own ABA (ArmModel.acceleration) under RK4 with u held over each step,
    the input from FeedbackController at every sample (the measured y'' of the previous sample for previous_step),
    everything logged as a lab would."""
    exp = learner.exp
    N, n, dt = exp.N, exp.ctrl.n, exp.dt
    C = exp.output.C
    q, v = exp.q0.copy(), np.zeros(n)
    log = {k: np.empty((N, s)) for k, s in (("q", n), ("dq", n), ("ddq", n), ("u", exp.ctrl.m))}
    ctrl.set_feedforward(w)
    ctrl.reset()
    ddy = None
    for k, t in enumerate(exp.t):
        u = ctrl.compute_input(t, q, v, **({"ddy_prev": ddy} if ddy is not None and loop == "previous_step" else {}))
        a = plant.acceleration(q, v, u)
        log["q"][k], log["dq"][k], log["ddq"][k], log["u"][k] = q, v, a, u
        ddy = C @ a
        f = lambda qq, vv, u=u: (vv, plant.acceleration(qq, vv, u))  # noqa: E731
        k1 = (v, a)
        k2 = f(q + dt / 2 * k1[0], v + dt / 2 * k1[1])
        k3 = f(q + dt / 2 * k2[0], v + dt / 2 * k2[1])
        k4 = f(q + dt * k3[0], v + dt * k3[1])
        q = q + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v = v + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return MeasuredTrial(t=exp.t.copy(), u_ff=np.array(w), **log, source="lab trial")


@pytest.mark.parametrize("loop", ["model", "previous_step"])
def test_a_lab_loop_from_the_public_api_reproduces_the_run(loop):
    """The loop of the README on a stand-in arm (the plant with a 20 % model error, integrated by the test's own RK4
    on ArmModel.acceleration): FeedbackController for the input, Learner.next_feedforward between trials. Its trials
    are the core's trials of the same config (states, inputs and feedforwards to 1e-12 of their scale), so the learned
    feedforward sequence is the one `ilcrun run` computes."""
    raw = _raw(**{"plant": {"random": 0.2, "seed": 5}, "controller.feedback.loop": loop,
                  "controller.qfilter": {"order": 2, "cutoff": 5.0, "apply": "input"}, "simulation.backend": "pinocchio"})
    exp = Experiment(config_from_dict(raw))
    res = exp.run()
    learner = Learner(exp)           # the controller side: exp.ctrl only; the stand-in arm is exp.plant
    assert exp.plant is not exp.ctrl
    ctrl = learner.controller(learner.initial_feedforward())
    w = learner.initial_feedforward()
    for j, ro in enumerate(res.iterations):
        tr = _lab_trial(exp.plant, ctrl, learner, w, loop)
        np.testing.assert_allclose(tr.u_ff, ro.u_ff, rtol=0, atol=1e-12 * np.abs(ro.u_ff).max())
        np.testing.assert_allclose(tr.q, ro.q, rtol=0, atol=1e-12 * np.abs(ro.q).max())
        np.testing.assert_allclose(tr.u, ro.u, rtol=0, atol=1e-12 * np.abs(ro.u).max())
        w = learner.next_feedforward(tr, j)


def test_a_run_of_another_config_is_noted(bad_setup, tmp_path):
    """learn on a run file whose stored config differs from CONFIG says where (the update is CONFIG's)."""
    tmp, cfg, out, good = bad_setup
    r = runner.invoke(app, ["learn", str(cfg), str(out), "--trial", "0", "-o", str(tmp_path / "n.csv"),
                            "--set", "controller.epsilon=0.3"])
    assert r.exit_code == 0, r.output
    assert f"note: {out}: the run's config differs from {cfg} in controller.epsilon;" in " ".join(r.output.split())
    learner = Learner.from_config(cfg, ["controller.epsilon=0.3"])
    tr, j = MeasuredTrial.from_run(out, 0)
    np.testing.assert_array_equal(_read_csv(tmp_path / "n.csv")[1][:, 1:], learner.next_feedforward(tr, j))


def test_singular_decoupling_at_the_measured_states(bad_setup, tmp_path):
    """A trial through states where D(x) = C M^-1 S changes sign (elbow swept from 0 to 3 rad): the gains (6) need
    D^-1, so learn says where the relative degree was lost (exit 1, as `run` does) and writes nothing."""
    from ilcrun.errors import RelativeDegreeError

    tmp, cfg, out, good = bad_setup
    learner = Learner.from_config(cfg)
    N, n = learner.exp.N, learner.exp.ctrl.n
    q = np.zeros((N, n))
    q[:, 1] = np.linspace(0.0, 3.0, N)
    tr = MeasuredTrial(t=learner.t, q=q, dq=np.zeros((N, n)), ddq=np.zeros((N, n)), u=np.zeros((N, 1)),
                       u_ff=np.zeros((N, 1)))
    with pytest.raises(RelativeDegreeError, match="measured trial: relative degree lost between t = "):
        learner.next_feedforward(tr)
    lines = good.read_text().splitlines()
    rows = [ln.split(",") for ln in lines[1:]]
    for k, r in enumerate(rows):
        r[2] = repr(float(q[k, 1]))   # q_elbow
    p = tmp_path / "sweep_elbow.csv"
    p.write_text("\n".join([lines[0]] + [",".join(r) for r in rows]) + "\n")
    r = runner.invoke(app, ["learn", str(cfg), str(p), "-o", str(tmp_path / "n.csv")])
    assert r.exit_code == 1 and f"error: {p}: relative degree lost" in " ".join(r.output.split()), r.output
    assert not (tmp_path / "n.csv").exists()


# ------------------------------------------------------------------------------------------------ ilcrun export
# the fast slice: paper (learn on a noisy run is in the fast slice of test_learn_reproduces_the_next_trial_of_a_run)
@pytest.mark.parametrize("case", ["paper", pytest.param("noise", marks=pytest.mark.slow)])
def test_export_round_trips_with_learn(tmp_path, case):
    """`ilcrun export RUN --trial j -o trial.csv` then `ilcrun learn CONFIG trial.csv` gives the same next feedforward
    as `ilcrun learn CONFIG RUN --trial j` (to 1e-12; measured: bit for bit), for a middle and the default trial."""
    cfg, out = _run_file(tmp_path, _raw(**CASES[case]))
    for j in (1, None):
        csv, a, b = tmp_path / f"trial{j}.csv", tmp_path / f"a{j}.csv", tmp_path / f"b{j}.csv"
        r = runner.invoke(app, ["export", str(out), "-o", str(csv)] + ([] if j is None else ["--trial", str(j)]))
        assert r.exit_code == 0, r.output
        assert f"learning trial {2 if j is None else j} of {out}" in r.output
        r = runner.invoke(app, ["learn", str(cfg), str(csv), "-o", str(a)] + ([] if j is None else ["--trial", str(j)]))
        assert r.exit_code == 0, r.output
        assert "within it, the logged u is the law's input" in r.output
        r = runner.invoke(app, ["learn", str(cfg), str(out), "-o", str(b)] + ([] if j is None else ["--trial", str(j)]))
        assert r.exit_code == 0, r.output
        wa, wb = _read_csv(a)[1], _read_csv(b)[1]
        assert np.abs(wa - wb).max() <= 1e-12 * np.abs(wb).max()
        assert a.read_text() == b.read_text()


def test_export_evaluation_and_errors(tmp_path):
    raw = _raw()
    raw["evaluation"] = True
    raw["disturbances"] = [{"kind": "displacement", "t": 0.2, "joints": ["shoulder"], "delta": [0.1],
                            "apply": "evaluation"}]
    cfg, out = _run_file(tmp_path, raw)
    ev = tmp_path / "eval.csv"
    r = runner.invoke(app, ["export", str(out), "--evaluation", "-o", str(ev)])
    assert r.exit_code == 0, r.output
    assert "the evaluation rollout of" in r.output and "disturbance at 0.2 s" in r.output
    with h5py.File(out, "r") as f:
        q = f["evaluation/q"][()]
    head, data = _read_csv(ev)
    assert head[:3] == ["t", "q_shoulder", "q_elbow"]
    np.testing.assert_array_equal(data[:, 1:3], q)
    before = ev.read_text()
    cases = [
        (["export", str(out), "--trial", "9", "-o", str(tmp_path / "x.csv")], "--trial 9: out of range; the file has "
         "learning trials 0 .. 2"),
        (["export", str(out), "--trial", "-1", "-o", str(tmp_path / "x.csv")], "a trial index is >= 0"),
        (["export", str(tmp_path / "none.h5"), "-o", str(tmp_path / "x.csv")], "none.h5: file not found"),
        (["export", str(cfg), "-o", str(tmp_path / "x.csv")], "not a readable HDF5 file"),
        (["export", str(out), "--evaluation", "--trial", "1", "-o", str(tmp_path / "x.csv")], "give one of them"),
        (["export", str(out), "-o", str(ev)], "exists; use --force"),
        (["export", str(out), "-o", str(tmp_path / "no" / "x.csv")], "does not exist"),
    ]
    for args, msg in cases:
        r = runner.invoke(app, args)
        assert r.exit_code == 2, (args, r.output)
        assert msg in r.output, (args, r.output)
        assert r.output.count("\n") == 1, r.output
    assert ev.read_text() == before and not (tmp_path / "x.csv").exists()
    r = runner.invoke(app, ["export", str(out), "--trial", "0", "-o", str(ev), "--force", "-q"])
    assert r.exit_code == 0 and r.output == "" and ev.read_text() != before
    with h5py.File(tmp_path / "sweep_like.h5", "w") as f:
        f.attrs["kind"] = "sweep"
    r = runner.invoke(app, ["export", str(tmp_path / "sweep_like.h5"), "-o", str(tmp_path / "x.csv")])
    assert r.exit_code == 2 and "a sweep file; export needs the result file of one `ilcrun run`" in r.output
    r = runner.invoke(app, ["export", "--help"])
    assert r.exit_code == 0 and "--evaluation" in r.output and "ilcrun learn" in r.output


def test_logged_input_check_flags_a_different_loop(tmp_path):
    """The logged-u threshold is computed from the trial (noise effect + rounding): a noisy simulated trial is within
    it, the same trial with its logged u changed by 1e-3 max |u| is above it."""
    cfg, out = _run_file(tmp_path, _raw(**CASES["noise_model_loop"]))
    learner = Learner.from_config(cfg)
    tr, _ = MeasuredTrial.from_run(out, 1)
    c = learner.logged_input_check(tr)
    assert c["noise_effect"] > 0 and not c["matters"] and c["difference"] <= c["threshold"]
    tr.u = tr.u + 1e-3 * np.abs(tr.u).max() + c["threshold"]
    c2 = learner.logged_input_check(tr)
    assert c2["matters"]
    csv = tmp_path / "off.csv"
    write_trial_csv(csv, tr, learner.joint_names, learner.actuated)
    r = runner.invoke(app, ["learn", str(cfg), str(csv), "-o", str(tmp_path / "n.csv")])
    assert r.exit_code == 0, r.output
    assert "ABOVE it, so the arm's loop did not apply law (4)" in r.output


@pytest.mark.parametrize("damage", ["scaled", "offset", "shifted"])
def test_a_damaged_output_column_is_named(tmp_path, damage):
    """The noise effect of the logged-u check comes from the logged outputs' deviation from the output map, so a
    damaged y'' column (scaled, offset, shifted by a few samples) widened the threshold by part of the damage's
    effect (0.4 to 1.3 N m of 1.4 to 2.4 here), and the update learns from it, without a word. Such a column departs
    from J q'' + J' q' of the logged accelerations by far more than noise: the check names it. The clean noisy trial
    (std 1e-2 on y'', under 1 % of its range) names nothing."""
    cfg, out = _run_file(tmp_path, _raw(**CASES["noise"]))
    learner = Learner.from_config(cfg)
    tr, _ = MeasuredTrial.from_run(out, 1)
    assert tr.ddq is not None and tr.y is not None
    c = learner.logged_input_check(tr)
    assert not c["matters"] and c["implausible"] == [], c
    ddy = np.array(tr.y[:, 0, 2])
    span = float(np.ptp(ddy))
    tr.y = np.array(tr.y)
    tr.y[:, 0, 2] = {"scaled": 1.5 * ddy, "offset": ddy + 0.3 * span, "shifted": np.roll(ddy, 3)}[damage]
    c2 = learner.logged_input_check(tr)
    assert [b["column"] for b in c2["implausible"]] == ["ddy_0"], c2
    assert c2["implausible"][0]["deviation"] > 0.1 * c2["implausible"][0]["range"] > 0
    csv = tmp_path / "damaged.csv"
    write_trial_csv(csv, tr, learner.joint_names, learner.actuated)
    r = runner.invoke(app, ["learn", str(cfg), str(csv), "-o", str(tmp_path / "n.csv")])
    assert r.exit_code == 0, r.output
    text = " ".join(r.output.split())
    assert "the logged ddy_0 departs from J q'' + J' q' at the logged states by" in text, text
    assert "more than measurement noise" in text and "the threshold counts it as noise" in text, text
    clean = tmp_path / "clean.csv"
    tr.y[:, 0, 2] = ddy
    write_trial_csv(clean, tr, learner.joint_names, learner.actuated)
    r = runner.invoke(app, ["learn", str(cfg), str(clean), "-o", str(tmp_path / "n2.csv")])
    assert r.exit_code == 0 and "departs from" not in r.output, r.output


def test_export_and_codegen_default_to_the_last_trial_that_did_not_diverge(bad_setup, tmp_path):
    """A run whose last trial diverged (a run stopped by the safety envelope or the divergence bound): the default
    trial of export (and codegen, read the same way) is the last trial that did not, said in a note; the diverged
    trial asked for by --trial is refused in one line naming the trial to use; a run whose every trial diverged
    names that. (The default took the diverged last trial and was refused, naming no way out.)"""
    import shutil

    tmp, cfg, out, good = bad_setup
    run = tmp_path / "div.h5"
    shutil.copy(out, run)
    with h5py.File(run, "r+") as f:
        names = sorted(f["iterations"])
        f["iterations"][names[-1]].attrs["diverged"] = True
        f["iterations"][names[-1]].attrs["diverged_at"] = 0.5
        f["iterations"][names[-1]].attrs["reason"] = "q_max exceeded"
    last = len(names) - 1
    r = runner.invoke(app, ["export", str(run), "-o", str(tmp_path / "t.csv")])
    assert r.exit_code == 0, r.output
    text = " ".join(r.output.split())
    assert f"note: the last learning trial ({last}) diverged; using trial {last - 1}, the last that did not" in text
    assert f"learning trial {last - 1} of {run}" in text, text
    r = runner.invoke(app, ["export", str(run), "--trial", str(last), "-o", str(tmp_path / "t2.csv")])
    text = " ".join(r.output.split())
    assert r.exit_code == 2 and f"trial {last} diverged at t = 0.500 s (q_max exceeded)" in text, text
    assert f"(the last learning trial that did not diverge: --trial {last - 1})" in text, text
    r = runner.invoke(app, ["codegen", str(run), "--trial", str(last), "-o", str(tmp_path / "c")])
    text = " ".join(r.output.split())
    assert r.exit_code == 2 and "a diverged trial's feedforward is no controller for the arm" in text, text
    with h5py.File(run, "r+") as f:
        for name in names:
            f["iterations"][name].attrs["diverged"] = True
            f["iterations"][name].attrs["diverged_at"] = 0.25
    r = runner.invoke(app, ["export", str(run), "-o", str(tmp_path / "t3.csv")])
    text = " ".join(r.output.split())
    assert r.exit_code == 2 and "every learning trial diverged (trial 0 at t = 0.250 s); there is no trial to export" \
        in text, text
