"""ilcrun.model.arm against an independent closed-form derivation and physical invariants."""

import numpy as np
import pytest
from conftest import ROOT, closed_form_two_link
from reference import acceleration_crba, drift_and_input_matrix, feedback_input, lie_derivatives  # noqa: F401

from ilcrun.errors import ModelError
from ilcrun.model.arm import ArmModel, example_robot_data_dir, resolve_urdf

rng = np.random.default_rng(0)
STATES = [(rng.uniform(-3, 3, 2), rng.uniform(-5, 5, 2)) for _ in range(20)]


@pytest.mark.parametrize("q,dq", STATES)
def test_mass_coriolis_gravity_match_closed_form(arm, q, dq):
    M, Cdq, G = closed_form_two_link(q, dq)
    np.testing.assert_allclose(arm.mass_matrix(q), M, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(arm.gravity_torque(q), G, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(arm.bias(q, dq), Cdq + G, rtol=1e-11, atol=1e-12)


@pytest.mark.parametrize("q,dq", STATES[:8])
def test_equation_1_with_springs_dampers(arm, q, dq):
    u = rng.normal(size=1)
    M, Cdq, G = closed_form_two_link(q, dq)
    rhs = np.array([u[0], 0.0]) - Cdq - G - 0.1 * dq - 0.5 * q
    expected = np.linalg.solve(M, rhs)
    np.testing.assert_allclose(arm.acceleration(q, dq, u), expected, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("q,dq", STATES)
def test_aba_agrees_with_crba_rnea(arm, q, dq):
    u = rng.normal(size=1)
    np.testing.assert_allclose(arm.acceleration(q, dq, u), acceleration_crba(arm, q, dq, u), atol=1e-10, rtol=0)


@pytest.mark.parametrize("q,dq", STATES[:8])
def test_drift_and_input_matrix_is_affine_split(arm, q, dq):
    a0, B = drift_and_input_matrix(arm, q, dq)
    for u in (np.array([0.0]), np.array([1.7]), np.array([-3.1])):
        np.testing.assert_allclose(a0 + B @ u, acceleration_crba(arm, q, dq, u), atol=1e-10)
    M = arm.mass_matrix(q)
    np.testing.assert_allclose(B, np.linalg.solve(M, arm.S), atol=1e-10)


def test_mass_matrix_symmetric_positive_definite(arm):
    for q, _ in STATES:
        M = arm.mass_matrix(q)
        assert np.array_equal(M, M.T)
        assert np.linalg.eigvalsh(M).min() > 0


def test_selection_matrix_and_joint_names(arm):
    assert arm.joint_names == ["shoulder", "elbow"]
    np.testing.assert_array_equal(arm.S, [[1.0], [0.0]])
    assert arm.passive_idx.tolist() == [1]


def test_decoupling_sign_of_paper_arm(arm):
    """NOTES: with y = q1 + q2 and only the shoulder driven, D < 0 for |q2| < pi/2."""
    for q2 in np.linspace(-1.4, 1.4, 15):
        q = np.array([0.7, q2])
        _, B = drift_and_input_matrix(arm, q, np.zeros(2))
        assert (B.sum()) < 0


def test_origin_is_rest(arm):
    np.testing.assert_allclose(arm.acceleration(np.zeros(2), np.zeros(2), np.zeros(1)), 0.0, atol=1e-15)


def test_bad_urdf_and_joint_names(tmp_path):
    text = (ROOT / "robots" / "two_link.urdf").read_text()
    with pytest.raises(ModelError, match="not in the URDF"):
        ArmModel(text, ["wrist"], [0.5], [0.1])
    with pytest.raises(ModelError, match="does not parse"):
        ArmModel("<robot name='x'><link name=", ["a"], [0.5], [0.1])
    with pytest.raises(ModelError, match="3 values"):
        ArmModel(text, ["shoulder"], [0.5, 0.5, 0.5], [0.1])
    with pytest.raises(ModelError, match="file not found"):
        resolve_urdf("nope.urdf", tmp_path)


def test_continuous_joint_rejected():
    text = (ROOT / "robots" / "two_link.urdf").read_text().replace('type="revolute"', 'type="continuous"', 1)
    with pytest.raises(ModelError, match="continuous"):
        ArmModel(text, ["shoulder"], [0.5], [0.1])


def test_example_robot_data_urdf_resolves():
    d = example_robot_data_dir()
    p = resolve_urdf("example-robot-data:double_pendulum_description/urdf/double_pendulum_simple.urdf", d)
    assert p.is_file() and p.suffix == ".urdf"
