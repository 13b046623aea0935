"""Plant versus controller model, measurement noise, disturbance kinds and the Arimoto baseline (issue 6)."""

import numpy as np
import pytest
from conftest import short_raw
from reference import core_rollout as rollout

from ilcrun.config import config_from_dict
from ilcrun.errors import ConfigError
from ilcrun.experiment.experiment import Experiment
from ilcrun.loop.rollout import Disturbance
from ilcrun.results.run_writer import ResultWriter


def _exp(raw):
    return Experiment(config_from_dict(raw))


def test_no_error_configured_means_identical_models():
    exp = _exp(short_raw())
    assert exp.plant is exp.ctrl
    ro = exp.simulate(exp.initial_feedforward(), [], "t", 0)
    assert ro.D_plant is None and ro.noise is None


def test_plant_really_differs_from_the_controller_model():
    raw = short_raw()
    raw["plant"] = {"random": 0.2, "seed": 3}
    exp = _exp(raw)
    assert exp.plant is not exp.ctrl
    f = exp.plant.factors
    for key in ("mass", "inertia", "com", "stiffness", "damping"):
        assert all(0.8 <= x <= 1.2 for x in f[key]) and len(set(f[key])) == 2
    lp, lc = exp.plant.link_parameters(), exp.ctrl.link_parameters()
    np.testing.assert_allclose(lp["link_mass"], lc["link_mass"] * f["mass"])
    np.testing.assert_allclose(lp["link_com"], lc["link_com"] * np.array(f["com"])[:, None])
    np.testing.assert_allclose(exp.plant.K, exp.ctrl.K * f["stiffness"])
    ro = exp.simulate(exp.initial_feedforward(), [], "t", 0)
    assert ro.D_plant is not None
    assert np.abs(ro.D_plant - ro.D).max() > 0.05 * np.abs(ro.D).max()  # the controller's D(x) is not the plant's
    # the recorded q'' is the plant's acceleration, not the model's
    k = 57
    np.testing.assert_allclose(ro.ddq[k], exp.plant.acceleration(ro.q[k], ro.dq[k], ro.u[k]), atol=1e-10)
    assert np.abs(ro.ddq[k] - exp.ctrl.acceleration(ro.q[k], ro.dq[k], ro.u[k])).max() > 1e-3
    # same seed, same plant; another seed, another plant
    raw2 = short_raw()
    raw2["plant"] = {"random": 0.2, "seed": 3}
    assert _exp(raw2).plant.factors == f
    raw2["plant"]["seed"] = 4
    assert _exp(raw2).plant.factors != f


def test_scaled_plant_matches_hand_changed_urdf():
    """Doubling link masses via plant.scale = editing the URDF masses (an independent path)."""
    from ilcrun.model.arm import ArmModel

    raw = short_raw()
    raw["plant"] = {"scale": {"mass": [2.0, 2.0]}}
    exp = _exp(raw)
    text = exp.ctrl.urdf_text.replace('<mass value="0.55"/>', '<mass value="1.1"/>')
    ref = ArmModel(text, ["shoulder"], [0.5, 0.5], [0.1, 0.1])
    q, v = np.array([0.4, -0.7]), np.array([0.3, 0.2])
    # mass doubled with the same rotational inertia about the CoM
    np.testing.assert_allclose(exp.plant.mass_matrix(q), ref.mass_matrix(q), atol=1e-12)
    np.testing.assert_allclose(exp.plant.bias(q, v), ref.bias(q, v), atol=1e-12)


def test_both_models_saved(tmp_path):
    raw = short_raw()
    raw["plant"] = {"random": 0.2, "seed": 1}
    exp = _exp(raw)
    with ResultWriter(tmp_path / "r.h5") as w:
        w.write_header(exp.problem, exp.provenance)
        res = exp.run(lambda kind, j, ro: w.write_iteration(j, ro) if kind == "iteration" else w.write_rollout("evaluation", ro))
        w.finish(res)
    import h5py

    with h5py.File(tmp_path / "r.h5") as f:
        assert "controller_model" in f and not f["model"].attrs["controller_model_is_plant"]
        assert not np.allclose(f["model/link_mass"][()], f["controller_model/link_mass"][()])
        assert "factors" in f["model"].attrs
        assert "D_plant" in f["iterations/0000"]


def test_measurement_noise_is_seeded_and_enters_the_law():
    raw = short_raw()
    raw["noise"] = {"std": [1e-3, 1e-2, 0.0], "seed": 5}
    exp = _exp(raw)
    n0, n0b = exp.noise_for(0), exp.noise_for(0)
    np.testing.assert_array_equal(n0, n0b)
    assert not np.allclose(n0, exp.noise_for(1)) and np.all(n0[:, :, 2] == 0)
    assert abs(n0[:, 0, 0].std() - 1e-3) < 2e-4
    ro = exp.simulate(exp.initial_feedforward(), [], "t", 0)
    clean = _exp(short_raw()).simulate(exp.initial_feedforward(), [], "t", 0)
    assert np.abs(ro.u - clean.u).max() > 1e-4  # the feedback saw the noise
    # the recorded learning error is the measured one
    e_true = exp.law.composite_error(exp.law.ups_ff, ro.y_d, ro.y)
    np.testing.assert_allclose(ro.e - e_true, -np.einsum("iab,kbi->ka", exp.law.ups_ff, ro.noise), atol=1e-12)


def test_impulse_and_torque_disturbances(arm):
    from ilcrun.config import gain_matrices
    from ilcrun.law.mixed import MixedILCLaw
    from ilcrun.model.outputs import LinearOutput

    law = MixedILCLaw(gain_matrices([1, 1, 1], 1, 2, "x"), gain_matrices([1, 1, 1], 1, 2, "x"), 0.5, feedback=False)
    out = LinearOutput(np.ones((1, 2)))
    N, dt = 301, 1e-3
    yd, w, q0 = np.zeros((N, 1, 3)), np.zeros((N, 1)), np.array([0.3, 0.0])
    base = rollout(arm, arm, out, law, yd, w, q0, dt)
    p = np.array([0.02, 0.0])
    imp = rollout(arm, arm, out, law, yd, w, q0, dt, [Disturbance(k=100, idx=np.array([0]), delta=p[:1], kind="impulse")])
    np.testing.assert_array_equal(imp.q[:101], base.q[:101])
    dv = imp.dq[100] - base.dq[100]
    np.testing.assert_allclose(arm.mass_matrix(base.q[100]) @ dv, p, atol=1e-12)  # M dv = p
    # a torque pulse on the shoulder = the same torque fed through the input
    tq = rollout(arm, arm, out, law, yd, w, q0, dt,
                 [Disturbance(k=50, idx=np.array([0]), delta=np.array([0.3]), kind="torque", k_end=150)])
    w2 = w.copy()
    w2[50:150] = 0.3
    via_u = rollout(arm, arm, out, law, yd, w2, q0, dt)
    np.testing.assert_allclose(tq.q, via_u.q, atol=1e-13)
    np.testing.assert_allclose(tq.ddq, via_u.ddq, atol=1e-12)


def test_torque_pulse_must_last_a_step():
    raw = short_raw()
    raw["disturbances"] = [{"kind": "torque", "t": 0.5, "joints": ["elbow"], "delta": [0.1], "duration": 0.0}]
    with pytest.raises(ConfigError, match="must last at least one step"):
        _exp(raw)


def test_arimoto_baseline_update():
    raw = short_raw(**{"controller.feedback.enabled": False})
    raw["controller"]["feedforward"].update(rule="arimoto", upsilon=[2.0, 0.5], scale=1.0)
    exp = _exp(raw)
    w = exp.initial_feedforward()
    ro = exp.simulate(w, [], "t", 0)
    w1 = exp.law.next_feedforward(ro.u, w, ro.e, ro.D)
    err = ro.y_d - ro.y
    np.testing.assert_allclose(w1[:, 0], ro.u[:, 0] + 2.0 * err[:, 0, 0] + 0.5 * err[:, 0, 1], atol=1e-12)
    with pytest.raises(ConfigError, match=r"arimoto rule needs \[Kp, Kd\]"):
        raw["controller"]["feedforward"]["upsilon"] = [1, 2, 3]
        _exp(raw)
