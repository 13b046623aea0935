"""Static equilibria of the arm, eq. (1) at rest, and what depends on them alone.

Equilibrium. For an output value y_f, find q~ with::

    h(q~) = y_f                                          (p = m equations; y = C q for a linear output)
    [G(q~) + K (q~ - q_rest)]_i = 0   for passive i       (n - m equations: static balance)
    u~ = [G(q~) + K (q~ - q_rest)]_actuated               (the actuated rows of (1) at rest)

with the residual ``F(q) = [h(q) - y_f; (G(q) + K (q - q_rest))_passive]`` and its analytical Jacobian
``J(q) = [dh/dq; (dG/dq + K)_passive]`` (``dG/dq`` from :func:`pinocchio.computeGeneralizedGravityDerivatives`),
solved by a damped Newton iteration (:func:`newton`) from the guess::

    J(q_j) d_j = -F(q_j),   q_{j+1} = q_j + a_j d_j,   a_j = 2^-l, l >= 0 the first with
    ||F(q_j + a_j d_j)||_2 <= (1 - 1e-4 a_j) ||F(q_j)||_2          (backtracking; a_j = 1 near the root)

stopped when the full step is below 1e-14 (1 + ||q||_inf) (MINPACK hybr's xtol). Only when it fails (singular J,
no decrease, not finite, or a result off by more than 1e-8) :func:`scipy.optimize.root` is used (imported then):
hybr, hybr from the guess moved by 1e-6 rad, Levenberg-Marquardt, the best kept. Several equilibria can exist;
the one returned is the one the solver reaches from the guess.

Open loop, eq. (10), at x~ = [q~, 0], u~::

    A = [[0, I], [-A21, -A22]],  A21 = M^-1 (dG/dq + K),  A22 = M^-1 H,  B = [0; M^-1 S],  C = [C1, 0]

Quasi-static path (:func:`quasi_static_path`): the equilibria and static inputs holding the model at y_d(t),
found by continuation along the reference; :func:`quasi_static_input` interpolates its inputs on the trial grid;
:func:`cached_quasi_static_input` keeps the last 64 distinct ones of the process
(the points of a gain sweep share one).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ilcrun.errors import EquilibriumError
from ilcrun.model.arm import ArmModel, dynamics_key
from ilcrun.model.outputs import LinearOutput
from ilcrun.reference.base import Reference
from ilcrun.reference.min_jerk import min_jerk

__all__ = ["Equilibrium", "EquilibriumError", "as_output", "cached_quasi_static_input", "cached_quasi_static_path",
           "find_equilibrium", "gravity_jacobian", "newton", "open_loop", "open_loop_many", "quasi_static_input",
           "quasi_static_path", "QuasiStaticPath", "static_torque"]


@dataclass
class Equilibrium:
    q: np.ndarray
    u: np.ndarray
    residual: float
    guess: np.ndarray
    guess_source: str


def gravity_jacobian(arm: ArmModel, q: np.ndarray) -> np.ndarray:
    """dG/dq (analytical, Pinocchio)."""
    return np.array(pin.computeGeneralizedGravityDerivatives(arm.model, arm.data, q), dtype=float)


def static_torque(arm: ArmModel, q: np.ndarray) -> np.ndarray:
    """G(q) + K (q - q_rest): the torque the joints must carry at rest."""
    return arm.gravity_torque(q) + arm.K * (q - arm.q_rest)


def as_output(C_or_output):
    """An output map from a matrix C (y = C q) or an output object (passed through)."""
    if hasattr(C_or_output, "evaluate"):
        return C_or_output
    return LinearOutput(np.asarray(C_or_output, dtype=float))


NEWTON_XTOL = 1e-14   # relative step at which the Newton iteration stops (MINPACK hybr's xtol of the fallback)
NEWTON_MAX_ITER = 50


def newton(fun, x0: np.ndarray, xtol: float = NEWTON_XTOL, max_iter: int = NEWTON_MAX_ITER) -> np.ndarray | None:
    """A root of ``fun(x) -> (F, dF/dx)`` (square) by damped Newton from ``x0`` (module docstring), None when it fails
    (singular or non-finite Jacobian, no decrease of ||F||_2 along the Newton direction, ``max_iter`` reached)."""
    x = np.array(x0, dtype=float)
    F, J = fun(x)
    f = float(np.sqrt(F @ F))
    solve = np.linalg.solve
    for _ in range(max_iter):
        if not (np.isfinite(f) and np.isfinite(J.sum())):
            return None
        if f == 0.0:
            return x
        try:
            d = -solve(J, F)
        except np.linalg.LinAlgError:
            return None
        step = float(np.abs(d).max())
        if not np.isfinite(step):
            return None
        if step <= xtol * (1.0 + float(np.abs(x).max())):  # converged: this step only polishes the last digits
            return x + d
        a = 1.0
        while True:
            xn = x + a * d
            Fn, Jn = fun(xn)
            fn = float(np.sqrt(Fn @ Fn))
            if fn <= (1.0 - 1e-4 * a) * f:  # False for NaN
                break
            a *= 0.5
            if a < 1e-10:  # no decrease along the Newton direction: at the root to rounding, or stuck
                return x if f <= 1e-13 * (1.0 + float(np.abs(x).max())) else None
        x, F, J, f = xn, Fn, Jn, fn
    return None


def find_equilibrium(arm: ArmModel, C, y_f: np.ndarray, guess: np.ndarray, guess_source: str) -> Equilibrium:
    """``C`` is the matrix of y = C q or an output map (frame outputs: h(q) and its Jacobian from Pinocchio).
    Damped Newton (:func:`newton`), scipy's root solvers only when it fails (module docstring)."""
    pas = arm.passive_idx
    act = arm.actuated_idx
    out = as_output(C)
    n = arm.n
    zero = np.zeros(n)
    model, data, K, q_rest = arm.model, arm.data, arm.K, arm.q_rest
    y_f = np.asarray(y_f, dtype=float)
    p = len(y_f)
    Kp = np.diag(K)[pas]
    Cm = np.asarray(out.C, dtype=float) if getattr(out, "linear", False) else None

    def residual(q):  # F(q) (module docstring)
        tau = pin.computeGeneralizedGravity(model, data, q)[pas] + K[pas] * (q[pas] - q_rest[pas])
        y = Cm @ q if Cm is not None else out.evaluate(arm, q, zero)[0]
        return np.concatenate([y - y_f, tau])

    def fun(q):  # F(q), J(q)
        J = np.empty((p + len(pas), n))
        if Cm is not None:
            J[:p] = Cm
        else:
            J[:p] = out.evaluate(arm, q, zero)[1]
        J[p:] = np.asarray(pin.computeGeneralizedGravityDerivatives(model, data, q))[pas] + Kp
        return residual(q), J

    def residual_of(q):
        return float(np.abs(residual(q)).max())

    g0 = np.asarray(guess, dtype=float)
    with np.errstate(all="ignore"):
        qn = newton(fun, g0)
        res = residual_of(qn) if qn is not None else np.inf
    if qn is not None and np.isfinite(res) and res <= 1e-8:
        return Equilibrium(q=qn, u=static_torque(arm, qn)[act], residual=res, guess=g0.copy(),
                           guess_source=guess_source)
    return _find_equilibrium_scipy(arm, fun, residual_of, y_f, g0, guess_source)


def _find_equilibrium_scipy(arm: ArmModel, fun, residual_of, y_f: np.ndarray, g0: np.ndarray,
                            guess_source: str) -> Equilibrium:
    """The fallback of :func:`find_equilibrium` when Newton fails: :func:`scipy.optimize.root` (hybr, then hybr and
    Levenberg-Marquardt from the guess moved by 1e-6 rad), the best kept; :class:`EquilibriumError` when none
    reaches a residual of 1e-8."""
    from scipy import optimize  # imported only here: the common path (Newton) does without it

    act = arm.actuated_idx
    guess = g0
    sol = optimize.root(fun, g0, jac=True, method="hybr", options={"xtol": 1e-14})
    # MINPACK scales its first step by |x|: from a guess at (or of denormal size near) q = 0 it cannot move.
    # Retry from a guess moved by 1e-6 rad, then with Levenberg-Marquardt; keep the best.
    for method, start in (("hybr", g0 + 1e-6), ("lm", g0 + 1e-6)):
        if np.all(np.isfinite(sol.x)) and residual_of(sol.x) <= 1e-8:
            break
        alt = optimize.root(fun, start, jac=True, method=method, options={"xtol": 1e-14})
        if np.all(np.isfinite(alt.x)) and (not np.all(np.isfinite(sol.x)) or residual_of(alt.x) < residual_of(sol.x)):
            sol = alt
    q = sol.x
    tau = static_torque(arm, q)
    u = tau[act]
    residual = residual_of(q)
    if not np.all(np.isfinite(q)) or residual > 1e-8:
        raise EquilibriumError(
            f"no static equilibrium with y = {np.round(y_f, 6).tolist()} found from the guess q = "
            f"{np.round(guess, 4).tolist()} ({guess_source}): residual {residual:.3g} "
            f"({' '.join(str(sol.message).split())})"
        )
    return Equilibrium(q=q, u=u, residual=residual, guess=np.asarray(guess, dtype=float), guess_source=guess_source)


def open_loop(arm: ArmModel, C, q: np.ndarray):
    """(A, B, Cx) of eq. (10) at x~ = [q, 0] (C1 = dh/dq at q for a frame output)."""
    n = arm.n
    C = as_output(C).evaluate(arm, q, np.zeros(n))[1]
    M = arm.mass_matrix(q)
    A21 = np.linalg.solve(M, gravity_jacobian(arm, q) + np.diag(arm.K))
    A22 = np.linalg.solve(M, np.diag(arm.H))
    B2 = np.linalg.solve(M, arm.S)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-A21, -A22]])
    B = np.vstack([np.zeros((n, arm.m)), B2])
    Cx = np.hstack([C, np.zeros((C.shape[0], n))])
    return A, B, Cx


def open_loop_many(arm: ArmModel, C, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`open_loop` at each pose of ``qs`` (P, n), stacked: A (P, 2n, 2n), B (P, 2n, m), Cx (P, p, 2n); the
    three solves with M(q) of each pose done as one batched solve of ``M [A21 A22 B2] = [dG/dq + K, H, S]``."""
    qs = np.asarray(qs, dtype=float)
    P, n, m = len(qs), arm.n, arm.m
    out = as_output(C)
    zero = np.zeros(n)
    M = np.empty((P, n, n))
    rhs = np.empty((P, n, 2 * n + m))
    rhs[:, :, n:2 * n] = np.diag(arm.H)
    rhs[:, :, 2 * n:] = arm.S
    Cq = None if getattr(out, "linear", False) else np.empty((P, out.p, n))
    for i, q in enumerate(qs):
        M[i] = arm.mass_matrix(q)
        rhs[i, :, :n] = gravity_jacobian(arm, q) + np.diag(arm.K)
        if Cq is not None:
            Cq[i] = out.evaluate(arm, q, zero)[1]
    X = np.linalg.solve(M, rhs)
    A = np.zeros((P, 2 * n, 2 * n))
    A[:, :n, n:] = np.eye(n)
    A[:, n:, :n] = -X[:, :, :n]
    A[:, n:, n:] = -X[:, :, n:2 * n]
    B = np.zeros((P, 2 * n, m))
    B[:, n:] = X[:, :, 2 * n:]
    C1 = np.broadcast_to(np.asarray(out.C, dtype=float), (P, out.p, n)) if Cq is None else Cq
    Cx = np.concatenate([C1, np.zeros((P, out.p, n))], axis=2)
    return A, B, Cx


@dataclass(frozen=True)
class QuasiStaticPath:
    """The quasi-static equilibria along a reference: at the instants ``t_k`` (``k`` an index into the trial grid
    for file and periodic references, the time for min_jerk ones) the pose ``q_k`` with ``h(q_k) = y_d(t_k)`` and the
    passive rows of ``G(q_k) + K (q_k - q_rest) = 0``, and the static input ``u_k`` holding it (the actuated rows).
    ``at`` holds the instants as times [s]; ``y`` the output values solved for."""

    at: np.ndarray      # (P,) instants [s]
    y: np.ndarray       # (P, p) output values y_d(t_k)
    q: np.ndarray       # (P, n) quasi-static poses
    u: np.ndarray       # (P, m) static inputs holding them
    index: np.ndarray | None  # (P,) grid indices (file / periodic references), None for min_jerk (times)

    def input_on(self, t: np.ndarray, reference: Reference) -> np.ndarray:
        """u_qs on the grid ``t`` (N, m): linear interpolation in time (min_jerk, held after tf) or in the sample
        index (file, periodic: repeated with the period)."""
        m = self.u.shape[1]
        if self.index is None:
            return np.column_stack([np.interp(t, self.at, self.u[:, k]) for k in range(m)])
        ks = np.arange(len(t))
        if reference.period_samples:
            ks = np.mod(ks, int(self.index[-1]))
        return np.column_stack([np.interp(ks, self.index, self.u[:, c]) for c in range(m)])


def quasi_static_path(ctrl: ArmModel, output, reference: Reference, t: np.ndarray, q0: np.ndarray,
                      tf: float | None, points: int = 401) -> QuasiStaticPath:
    """The quasi-static equilibria of the model ``ctrl`` along the reference (:class:`QuasiStaticPath`).

    min_jerk references (``tf`` given): at ``points`` instants spread over [0, tf] solve ``h(q) = y_d(t)``, passive
    rows of ``G(q) + K (q - q_rest) = 0`` by continuation from q0 (:func:`find_equilibrium`, each point starting
    from the previous one), ``u = [G(q) + K (q - q_rest)]_actuated``.

    Other references: the instants are ``points`` grid samples spread over one period (``kind: periodic``: the
    static map is time-invariant, so the path repeats with the reference; the continuation runs once through the
    period) or over the whole horizon (``kind: file``), with y_d there.
    """
    y_d = reference.y_d
    N = len(t)
    if tf is None:
        span = reference.period_samples or (N - 1)
        idx = np.unique(np.round(np.linspace(0, span, points)).astype(int))
        ys = y_d[idx, :, 0]
        at = np.asarray(t, dtype=float)[idx]
    else:
        idx = None
        at = np.linspace(0.0, tf, points)
        ys = min_jerk(at, y_d[0, :, 0], y_d[-1, :, 0], tf, order=0)[:, :, 0]
    q = np.asarray(q0, dtype=float).copy()
    qs = np.empty((len(ys), ctrl.n))
    us = np.empty((len(ys), ctrl.m))
    for i, y in enumerate(ys):
        eq = find_equilibrium(ctrl, output, y, q, "the previous point of the quasi-static path")
        q, qs[i], us[i] = eq.q, eq.q, eq.u
    return QuasiStaticPath(at=at, y=np.array(ys, dtype=float), q=qs, u=us, index=idx)


def quasi_static_input(ctrl: ArmModel, output, reference: Reference, t: np.ndarray, q0: np.ndarray,
                       tf: float | None, points: int = 401) -> np.ndarray:
    """u_qs(t): the static input holding the model ``ctrl`` at y_d(t), on the grid ``t`` (N, m): the inputs of
    :func:`quasi_static_path` interpolated linearly in time (held at the final value after tf) or, for file and
    periodic references, in the sample index."""
    return quasi_static_path(ctrl, output, reference, t, q0, tf, points).input_on(t, reference)


QUASI_STATIC_CACHE_SIZE = 64
_CACHE: dict[tuple, np.ndarray] = {}  # quasi-static inputs of this process (oldest dropped beyond the size)
_PATHS: dict[tuple, "QuasiStaticPath"] = {}  # quasi-static paths of this process (the same keys)


def quasi_static_key(ctrl: ArmModel, output, reference: Reference, t: np.ndarray, q0: np.ndarray,
                     tf: float | None) -> tuple:
    """Everything :func:`quasi_static_input` depends on: the model's Pinocchio model, its springs and rest angles,
    the output map (a frame angle is measured from the orientation at q0), q0, the reference (kind, values, tf,
    period) and the grid."""
    dt = float(t[1] - t[0]) if len(t) > 1 else 0.0
    return (dynamics_key(ctrl), ctrl.K.tobytes(), ctrl.q_rest.tobytes(), repr(output.describe()),
            np.asarray(q0, dtype=float).tobytes(), reference.kind, tf, reference.period_samples,
            hashlib.sha256(np.ascontiguousarray(reference.y_d).tobytes()).hexdigest(), dt, int(len(t)))


def cached_quasi_static_path(ctrl: ArmModel, output, reference: Reference, t: np.ndarray, q0: np.ndarray,
                             tf: float | None) -> QuasiStaticPath:
    """:func:`quasi_static_path` (401 points), computed once per process for each distinct key of
    :func:`quasi_static_key` (at most :data:`QUASI_STATIC_CACHE_SIZE` kept): the initial feedforward and the path
    diagnosis (:mod:`ilcrun.analysis.diagnosis`) share it. Its arrays are read-only."""
    key = quasi_static_key(ctrl, output, reference, t, q0, tf)
    if key not in _PATHS:
        if len(_PATHS) >= QUASI_STATIC_CACHE_SIZE:
            _PATHS.pop(next(iter(_PATHS)))
        path = quasi_static_path(ctrl, output, reference, t, q0, tf)
        for a in (path.at, path.y, path.q, path.u):
            a.setflags(write=False)
        _PATHS[key] = path
    return _PATHS[key]


def cached_quasi_static_input(ctrl: ArmModel, output, reference: Reference, t: np.ndarray, q0: np.ndarray,
                              tf: float | None) -> np.ndarray:
    """:func:`quasi_static_input` (401 points) from :func:`cached_quasi_static_path`, computed once per process for
    each distinct key of :func:`quasi_static_key` (at most :data:`QUASI_STATIC_CACHE_SIZE` kept). The array returned
    is shared and read-only: copy it before changing it."""
    key = quasi_static_key(ctrl, output, reference, t, q0, tf)
    if key not in _CACHE:
        if len(_CACHE) >= QUASI_STATIC_CACHE_SIZE:
            _CACHE.pop(next(iter(_CACHE)))
        qs = cached_quasi_static_path(ctrl, output, reference, t, q0, tf).input_on(t, reference)
        qs.setflags(write=False)  # shared between problems: never changed in place
        _CACHE[key] = qs
    return _CACHE[key]
