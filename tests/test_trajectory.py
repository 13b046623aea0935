import numpy as np

from ilcrun.reference.min_jerk import min_jerk


def test_boundary_values_and_hold():
    t = np.linspace(0, 10, 10001)
    y = min_jerk(t, [0.0], [np.pi / 2], 3.0, order=3)
    assert y.shape == (t.size, 1, 4)
    np.testing.assert_allclose(y[0, 0], [0, 0, 0, 60 * np.pi / 2 / 27], atol=1e-12)
    k = 3000
    np.testing.assert_allclose(y[k, 0, :3], [np.pi / 2, 0, 0], atol=1e-12)
    assert np.all(y[t > 3.0, 0, 0] == np.pi / 2) and np.all(y[t > 3.0, 0, 1:] == 0)
    # midpoint: p(1/2) = 1/2, p'(1/2) = 15/8 / tf
    np.testing.assert_allclose(y[1500, 0, :2], [np.pi / 4, np.pi / 2 * 15 / 8 / 3], rtol=1e-12)


def test_derivatives_are_consistent():
    t = np.linspace(0, 2, 200001)
    y = min_jerk(t, [0.3, -1.0], [1.0, 2.0], 2.0, order=3)
    dt = t[1] - t[0]
    for i in range(3):
        num = np.gradient(y[:, :, i], dt, axis=0)
        np.testing.assert_allclose(num[2:-2], y[2:-2, :, i + 1], atol=2e-6 * max(1, np.abs(y[:, :, i + 1]).max()))
