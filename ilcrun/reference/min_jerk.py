"""Reference trajectories y_d(t) and their time derivatives.

Minimum jerk from y0 to yf in tf seconds, then held::

    s = t / tf,  y_d = y0 + (yf - y0) p(s),  p(s) = 10 s^3 - 15 s^4 + 6 s^5     (0 <= t <= tf)
    y_d' = (yf - y0) (30 s^2 - 60 s^3 + 30 s^4) / tf
    y_d'' = (yf - y0) (60 s - 180 s^2 + 120 s^3) / tf^2
    y_d''' = (yf - y0) (60 - 360 s + 360 s^2) / tf^3
    y_d = yf and all derivatives 0 for t > tf.

p(0) = 0, p(1) = 1, and p', p'' vanish at both ends, so y_d is C^2 at tf.
"""

from __future__ import annotations

import numpy as np


def min_jerk(t: np.ndarray, y0, yf, tf: float, order: int = 2) -> np.ndarray:
    """Samples of the minimum-jerk reference.

    Returns an array of shape ``(len(t), p, order + 1)``: ``[..., i]`` is the i-th derivative.
    ``order`` may be 0 to 3.
    """
    if not 0 <= order <= 3:
        raise ValueError("order must be 0..3")
    t = np.asarray(t, dtype=float)
    y0 = np.atleast_1d(np.asarray(y0, dtype=float))
    yf = np.atleast_1d(np.asarray(yf, dtype=float))
    y0, yf = np.broadcast_arrays(y0, yf)
    s = np.clip(t / tf, 0.0, 1.0)
    moving = (t <= tf).astype(float)
    polys = [
        10 * s**3 - 15 * s**4 + 6 * s**5,
        (30 * s**2 - 60 * s**3 + 30 * s**4) / tf * moving,
        (60 * s - 180 * s**2 + 120 * s**3) / tf**2 * moving,
        (60 - 360 * s + 360 * s**2) / tf**3 * moving,
    ]
    out = np.empty((t.size, y0.size, order + 1))
    d = yf - y0
    for i in range(order + 1):
        out[:, :, i] = polys[i][:, None] * d[None, :]
    out[:, :, 0] += y0[None, :]
    return out
