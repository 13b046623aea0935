"""Lockstep batches (ilcrun.experiment.batch) reproduce each point's single run (Experiment.run)."""

import numpy as np
import pytest
from conftest import short_raw

from ilcrun.config import config_from_dict
from ilcrun.errors import RelativeDegreeError
from ilcrun.experiment.batch import group_points, run_batch
from ilcrun.experiment.experiment import Experiment
from ilcrun.experiment.trials import run_trials

KEYS = ("t", "q", "dq", "ddq", "u", "u_ff", "u_fb", "y", "e", "e_fb", "D")
FF_ACC = {"controller.feedforward.upsilon": [0, 0, 1]}


def _exp(raw):
    return Experiment(config_from_dict(raw))


def _raw(changes=None, **top):
    raw = short_raw(**(changes or {}))
    raw.update(top)
    return raw


def _close(a, b, tol=1e-9, upto=None):
    """Every recorded array within tol relative to the array's scale (max(1, max |b|)); same NaN pattern."""
    for k in KEYS:
        x, y = getattr(a, k), getattr(b, k)
        assert x.shape == y.shape, k
        assert np.array_equal(np.isnan(x), np.isnan(y)), k
        if upto is not None:
            x, y = x[:upto], y[:upto]
        fin = np.isfinite(y)
        if fin.any():
            scale = max(1.0, float(np.abs(y[fin]).max()))
            assert float(np.abs(x[fin] - y[fin]).max()) <= tol * scale, (k, float(np.abs(x[fin] - y[fin]).max()), scale)
    assert a.diverged == b.diverged and a.diverged_at == b.diverged_at and a.reason == b.reason
    assert a.disturbances == b.disturbances
    if np.isnan(b.rms):
        assert np.isnan(a.rms)
    else:
        assert abs(a.rms - b.rms) <= 1e-9 * max(1.0, b.rms)


def _same_result(batch, single, upto_last=None):
    assert batch.status == single.status and batch.message == single.message
    assert len(batch.iterations) == len(single.iterations)
    for a, b in zip(batch.iterations, single.iterations):
        _close(a, b, upto=upto_last if b.diverged else None)
    assert (batch.evaluation is None) == (single.evaluation is None)
    if single.evaluation is not None:
        _close(batch.evaluation, single.evaluation)


def test_batch_equals_single_runs():
    raws = [
        _raw({"controller.feedback.scale": -0.5, **FF_ACC}),
        _raw({"controller.feedback.scale": -0.2, "controller.epsilon": 0.5, **FF_ACC}),
        _raw({"controller.feedback.enabled": False}, iterations=2),                      # feedback off
        _raw({"controller.feedback.loop": "previous_step", "controller.feedback.scale": -0.3}),
        _raw({"robot.stiffness": [0.8, 0.3], "robot.damping": [0.2, 0.05], "robot.rest": [0.1, -0.2]}, q0=[0.2, -0.1]),
        _raw({"controller.feedforward.enabled": False}, disturbances=[
            {"kind": "displacement", "t": 0.5, "joints": ["elbow"], "delta": [0.3], "apply": "every"}], evaluation=False),
        _raw({"iterations": 4}, u0=[0.05]),
    ]
    exps = [_exp(r) for r in raws]
    assert len(group_points(exps)) == 1  # all in one lockstep batch
    finished = []
    res = run_batch(exps, on_done=lambda i, r, wall: finished.append((i, wall)))
    assert sorted(i for i, _ in finished) == list(range(len(raws)))
    assert all(w > 0 for _, w in finished)
    for r, raw in zip(res, raws):
        single = _exp(raw).run()
        assert single.status == "complete"
        _same_result(r, single)
    # the evaluation sees the evaluation-only disturbance (t = 1.5 s in short_raw) and not the others
    assert res[0].evaluation.disturbances and not res[0].iterations[0].disturbances
    assert res[5].iterations[1].disturbances


def test_diverging_points_drop_out_without_disturbing_the_others():
    good = [_raw({"controller.feedback.scale": s, **FF_ACC}) for s in (-0.5, -0.7)]
    literal = _raw({"controller.feedback.scale": 1.0, "divergence.q_max": 1.4, "safety.enabled": False})                      # the paper's gains: trial 0 blows up
    ff_only = _raw({"controller.feedback.enabled": False}, iterations=8)     # learns in the wrong direction: D flips in trial 3
    res = run_batch([_exp(r) for r in good[:1] + [literal, ff_only] + good[1:]])
    alone = run_batch([_exp(r) for r in good])
    # the stable points are bit for bit the same with and without the diverging ones in their batch
    for a, b in zip([res[0], res[3]], alone):
        assert a.status == "complete"
        for ra, rb in zip(a.iterations + [a.evaluation], b.iterations + [b.evaluation]):
            for k in KEYS:
                np.testing.assert_array_equal(getattr(ra, k), getattr(rb, k))
    s_lit = _exp(literal).run()
    s_ff = run_trials([_exp(ff_only)], catch=True)[0]
    assert res[1].status == s_lit.status == "diverged" and len(res[1].iterations) == 1
    assert res[2].status == s_ff.status == "error" and len(res[2].iterations) == 3
    assert "relative degree lost between" in res[2].message
    _same_result(res[2], s_ff)
    # the literal gains blow up within a few 5 ms steps (|q''| ~ 1e5): rounding differences of ~1e-14 between
    # abaInParallel and aba are amplified in the very last sample; everything before it agrees to 1e-9
    k_last = int(np.isfinite(s_lit.iterations[0].q[:, 0]).sum()) - 1
    _same_result(res[1], s_lit, upto_last=k_last)
    _close(res[1].iterations[0], s_lit.iterations[0], tol=1e-6)


def test_two_inputs_general_path():
    changes = {"robot.actuated": ["shoulder", "elbow"], "output.C": [[1, 0], [0, 1]], "reference.yf": [1.0, 0.5],
               "controller.feedback.scale": 0.5, "u0": [0.0]}
    raws = [_raw(changes), _raw({**changes, "controller.feedback.scale": -0.3, "controller.feedback.upsilon": [[4, 2], 1, [1, 2]]}),
            _raw({**changes, "controller.feedback.enabled": False})]
    res = run_batch([_exp(r) for r in raws])
    for r, raw in zip(res, raws):
        _same_result(r, _exp(raw).run())
    assert res[0].iterations[0].u.shape[1] == 2


def test_singular_decoupling_is_an_error_of_that_point_only():
    bad = _raw(divergence={"d_min": 100.0})  # |D| ~ 17 < d_min: Assumption 1 "fails" at t = 0
    good = _raw({"controller.feedback.scale": -0.5})
    with pytest.raises(RelativeDegreeError) as single:
        _exp(bad).run()
    res = run_batch([_exp(bad), _exp(good)])
    assert res[0].status == "error" and res[0].message == str(single.value) and not res[0].iterations
    _same_result(res[1], _exp(good).run())


def test_points_with_other_steps_form_other_batches():
    raws = [_raw(), _raw(dt=0.01), _raw(horizon=1.6)]
    exps = [_exp(r) for r in raws]
    assert len(group_points(exps)) == 3
    for r, raw in zip(run_batch(exps), raws):
        _same_result(r, _exp(raw).run())


def test_noise_torque_and_impulse_points_run_in_lockstep_and_still_match():
    """Measurement noise, torque and impulse disturbances are lanes of the same batch and equal their single runs."""
    raws = [_raw({"controller.feedback.scale": -0.5}),
            _raw({"controller.feedback.scale": -0.5}, noise={"std": [1e-3, 1e-2, 0.0], "seed": 3}),
            _raw({"controller.feedback.scale": -0.5}, disturbances=[
                {"kind": "torque", "t": 0.5, "duration": 0.1, "joints": ["elbow"], "delta": [0.05], "apply": "every"},
                {"kind": "impulse", "t": 1.0, "joints": ["shoulder"], "delta": [0.01], "apply": "every"}])]
    exps = [_exp(r) for r in raws]
    assert len(group_points(exps)) == 1
    for r, raw in zip(run_batch(exps), raws):
        single = _exp(raw).run()
        assert r.status == single.status == "complete"
        for a, b in zip(r.iterations + [r.evaluation], single.iterations + [single.evaluation]):
            for k in KEYS:
                np.testing.assert_allclose(getattr(a, k), getattr(b, k), rtol=1e-9, atol=1e-9)
