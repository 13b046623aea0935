"""Output maps: linear y = C q and frame outputs (orientation angle, position) from Pinocchio kinematics."""

import numpy as np
import pytest
import yaml
from conftest import short_raw
from typer.testing import CliRunner

from ilcrun.config import config_from_dict
from ilcrun.errors import ConfigError
from ilcrun.experiment.experiment import Experiment
from ilcrun.model.outputs import FrameOutput, LinearOutput

rng = np.random.default_rng(7)
STATES = [(rng.uniform(-2, 2, 2), rng.uniform(-3, 3, 2)) for _ in range(6)]


def _raw(**out):
    raw = short_raw(**{"controller.feedback.scale": -0.3})
    raw["output"] = out
    return raw


@pytest.mark.parametrize("q,v", STATES)
def test_tip_angle_equals_sum_of_joint_angles(arm, q, v):
    """For the planar 2-link arm the tip's rotation about +y is q1 + q2: the frame output must agree with C = [1, 1]."""
    fo = FrameOutput(arm, "tip", "angle")
    y, J, Jdv = fo.evaluate(arm, q, v)
    assert abs(y[0] - (q[0] + q[1])) < 1e-12 or abs(abs(y[0] - (q[0] + q[1])) - 2 * np.pi) < 1e-9
    np.testing.assert_allclose(J, [[1.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(Jdv, [0.0], atol=1e-12)


@pytest.mark.parametrize("q,v", STATES)
def test_tip_position_against_closed_form_and_differences(arm, q, v):
    fo = FrameOutput(arm, "tip", "position", components=("x", "z"))
    l = 0.089
    y, J, Jdv = fo.evaluate(arm, q, v)
    q1, q12 = q[0], q[0] + q[1]
    np.testing.assert_allclose(y, [-l * np.sin(q1) - l * np.sin(q12), -l * np.cos(q1) - l * np.cos(q12)], atol=1e-12)
    h = 1e-6
    Jfd = np.column_stack([(fo.evaluate(arm, q + h * e, v)[0] - fo.evaluate(arm, q - h * e, v)[0]) / (2 * h) for e in np.eye(2)])
    np.testing.assert_allclose(J, Jfd, atol=1e-8)
    # J' q' = d/dt (J) q' along q' : central difference of J along the velocity
    Jp = fo.evaluate(arm, q + h * v, v)[1]
    Jm = fo.evaluate(arm, q - h * v, v)[1]
    np.testing.assert_allclose(Jdv, (Jp - Jm) / (2 * h) @ v, atol=1e-7)


def test_frame_angle_experiment_matches_linear_experiment():
    lin = Experiment(config_from_dict(_raw(kind="linear", C=[[1, 1]])))
    fr = Experiment(config_from_dict(_raw(kind="frame_angle", frame="tip")))
    assert not fr.output.linear
    a, b = lin.run(), fr.run()
    for ra, rb in zip(a.iterations + [a.evaluation], b.iterations + [b.evaluation]):
        np.testing.assert_allclose(rb.q, ra.q, atol=1e-9)
        np.testing.assert_allclose(rb.u, ra.u, atol=1e-8)
        np.testing.assert_allclose(rb.y, ra.y, atol=1e-8)
    from ilcrun.analysis.run import analyze_run

    sa, sb = analyze_run(lin.problem, a), analyze_run(fr.problem, b)
    np.testing.assert_allclose(sb.stability.q_eq, sa.stability.q_eq, atol=1e-9)
    np.testing.assert_allclose(np.sort_complex(sb.stability.eig_closed), np.sort_complex(sa.stability.eig_closed), atol=1e-4)
    assert abs(sb.stability.stiffness_distance - sa.stability.stiffness_distance) < 1e-5
    assert abs(sb.certificate.spectral_radius - sa.certificate.spectral_radius) < 1e-4


def test_frame_position_run_end_to_end(tmp_path):
    raw = _raw(kind="frame_position", frame="tip", components=["x"])
    raw["reference"]["yf"] = [0.1]  # tip 0.1 m to the side
    raw["iterations"] = 1  # the learning update of trial 0 drives trial 1 across D = 0 (relative degree lost, exit 1)
    cfg = tmp_path / "pos.yaml"
    cfg.write_text(yaml.safe_dump(raw, sort_keys=False))
    from ilcrun.cli import app
    from ilcrun.results.readers import read_result

    r = CliRunner().invoke(app, ["run", str(cfg), "-q", "-o", str(tmp_path / "pos.h5")])
    assert r.exit_code == 0, r.output
    data = read_result(tmp_path / "pos.h5")
    assert data["attrs"]["status"] in ("complete", "diverged")
    it = data["iterations"][0]
    # the recorded y is the tip's x coordinate
    q = it["q"][50]
    l = 0.089
    assert abs(it["y"][50, 0, 0] - (-l * np.sin(q[0]) - l * np.sin(q[0] + q[1]))) < 1e-12
    assert "C" not in data["model"]


def test_frame_output_errors():
    with pytest.raises(ConfigError, match="no such frame"):
        Experiment(config_from_dict(_raw(kind="frame_angle", frame="hand")))
    with pytest.raises(ConfigError, match="p = 2 components but robot.actuated has m = 1"):
        Experiment(config_from_dict(_raw(kind="frame_position", frame="tip", components=["x", "z"])))
    with pytest.raises(ConfigError, match="output.frame: required"):
        Experiment(config_from_dict(_raw(kind="frame_angle")))


def test_linear_output_evaluate(arm):
    out = LinearOutput(np.array([[1.0, 2.0]]))
    q, v = np.array([0.1, 0.2]), np.array([1.0, -1.0])
    y, J, Jdv = out.evaluate(arm, q, v)
    np.testing.assert_allclose(y, [0.5]) and np.testing.assert_allclose(J, [[1, 2]]) and np.testing.assert_allclose(Jdv, [0])
