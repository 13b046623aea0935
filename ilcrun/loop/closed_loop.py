"""The one closed-loop core: the law's input at one instant, the plant's acceleration, the RK4 step, the
divergence and decoupling checks, the trial loop and the :class:`Rollout` they produce, vectorised over a
leading *lane* axis (one lane for ``ilcrun run``, many for a sweep's lockstep batch or for the finite-difference
directions of a linearisation). Everything that simulates or linearises the closed loop goes through
:meth:`ClosedLoop.step`; nothing else in the package computes the law's input, integrates, or builds a Rollout.

State of one lane at sample ``t_k = k dt`` (k = 0 .. N-1, ``N = T/dt + 1``)::

    s_k = (q_k, q'_k, y''_{k-1})        y''_{k-1}: the output's measured 2nd derivative one step earlier
                                        (used by loop: previous_step, zero at k = 0)

One step (the paper's equations (4)-(6), with the algebraic loop resolved as configured, see :mod:`ilcrun.law.mixed`):

1. controller's model at x_k: ``a0 = ABA(q, q', tau_p)``, ``B = M^-1 S`` (one lane: :func:`ilcrun.model.arm.minverse`; a
batch: one ``abaInParallel`` call on the columns
   ``tau0`` and ``tau0 + S e_i``, q'' being affine in tau, so B is their difference; equal to rounding), the output's
   ``y = h(q)``, ``J = dh/dq``, ``J' q'``,
   so ``D = J B`` and ``L_f^2 h = J a0 + J' q'``;
2. measured derivatives the feedback sees: ``lie = [y, J q', L2] + noise_k`` with ``L2 = L_f^2 h`` (``model``
   loop; its noise entry is dropped: it is a prediction) or ``L2 = y''_{k-1}`` (``previous_step``);
3. the feedback composite error (5) ``e_fb = sum_i Ups^fb_i (y_d^(i) - lie_i)`` and the input::

       u_k = P (w_k + Gamma Ups_r D^-1 Ups_r^-1 e_fb),   P = (I + Gamma Ups_r)^-1 (model), I (previous_step)

   (``u_k = w_k`` with the feedback off), saturated to ``robot.effort_limits`` when configured:
   ``u_k <- clip(u_k, -limit, limit)`` (the recorded ``u`` is what the plant receives);
4. the plant's acceleration ``q''_k = ABA_plant(q, q', S u_k + tau_ext,k + tau_p)`` (``a0 + B u_k`` when the plant is
   the controller's model and no external torque acts), the measured ``y''_k = J q''_k + J' q'_k``;
5. RK4 with ``u_k`` held: ``x_{k+1} = x_k + dt/6 (k1 + 2 k2 + 2 k3 + k4)``, ``f(x) = [q'; q''(x, u_k)]``.

Divergence: a lane stops when its state is not finite, ``|q_i| > q_max`` or ``|q'_i| > dq_max`` (samples after it
are NaN). Relative degree (Assumption 1, :func:`check_decoupling`): D(x) at every sample with smallest singular value
below ``d_min`` or condition number above ``d_cond_max``, *or* ``det D`` changing sign between two consecutive samples
(rank lost between samples, however large the sampled values are), is a :class:`RelativeDegreeError`.

Linearisation (:meth:`ClosedLoop.jacobians`): the Jacobian of the step map ``s_{k+1} = F(s_k, w_k)`` and of its
outputs (``u_k``, the learned input ``u_k + Lff_k e_k``) by central differences *of this same step*, all directions
evaluated at once as lanes. The certificate and the stability report are built on it, so what is analysed is
what runs (including the one-step delay of ``previous_step``, model error and frame outputs).

Backends. Everything outside this module uses :class:`ClosedLoop` through four calls with lane-first arrays:
``trial(W, disturbances, noises) -> [Rollout]``, ``step(X, y2p, W, c, ...) -> StepOut``,
``jacobians(X, Y2, W, c, tau_ext) -> {name: (value, d value / d z)}`` and ``state_dim()``; the Pinocchio dynamics sit
behind :class:`_Dynamics` (``aba``, ``drift_and_B``, ``minv``). A compiled backend (a CasADi transcription of the same
step) replaces those calls and keeps :func:`run_trials`, :class:`Rollout` and the analysis as they are.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Sequence, cast

import numpy as np
import pinocchio as pin

from ilcrun.errors import RelativeDegreeError
from ilcrun.law.mixed import MixedILCLaw
from ilcrun.model.arm import ArmModel, minverse
from ilcrun.model.outputs import FrameOutput, LinearOutput

if TYPE_CHECKING:  # experiment imports this module
    from ilcrun.experiment.experiment import Experiment, ExperimentResult

PARALLEL_MIN_LANES = 2  # fewer lanes: pin.aba / minverse; more (one shared model): abaInParallel on all lanes


@dataclass
class Disturbance:
    """At sample k: ``displacement`` q[idx] += delta; ``impulse`` q' += M(q)^-1 p with p[idx] = delta;
    ``torque``: tau_ext[idx] = delta on the steps k .. k_end - 1 (held over each step like u)."""

    k: int
    idx: np.ndarray
    delta: np.ndarray
    kind: str = "displacement"
    k_end: int | None = None


@dataclass
class Rollout:
    """One trial. Shared by simulation, storage, analysis and report."""

    t: np.ndarray          # (N,)
    q: np.ndarray          # (N, n)
    dq: np.ndarray         # (N, n)
    ddq: np.ndarray        # (N, n)
    u: np.ndarray          # (N, m)
    u_ff: np.ndarray       # (N, m)
    u_fb: np.ndarray       # (N, m)
    y: np.ndarray          # (N, p, r+1) true output and derivatives (y'' from the plant's q'')
    y_d: np.ndarray        # (N, p, r+1)
    D: np.ndarray          # (N, m, m) controller-model decoupling matrix
    e: np.ndarray          # (N, p) feedforward composite error (5) with Ups_ff (the learning error)
    e_fb: np.ndarray       # (N, p) feedback composite error (5) with Ups_fb
    rms: float             # RMS of y_d - y over the horizon (all outputs)
    diverged: bool = False
    diverged_at: float | None = None
    reason: str = ""
    disturbances: list = field(default_factory=list)
    D_plant: np.ndarray | None = None  # (N, m, m) plant decoupling matrix, when the plant is not the controller's model
    noise: np.ndarray | None = None     # (N, p, r+1) measurement noise added to what the law saw

    @property
    def valid(self) -> int:
        """Number of finite samples."""
        ok = np.isfinite(self.q).all(axis=1)
        return int(ok.sum()) if not ok.all() else len(self.t)


def check_decoupling(D: np.ndarray, t: np.ndarray, d_min: float, d_cond_max: float, where: str,
                     jumps: Sequence[int] = ()) -> None:
    """Raise RelativeDegreeError at the first sample where D is (nearly) singular, or where det D changes sign
    between two consecutive finite samples (D lost rank between them). ``jumps`` are samples where a displacement
    disturbance moved q at once: a sign change from the sample before to such a sample is the jump's, not a rank loss
    along the motion, and is not counted."""
    finite = np.isfinite(D).all(axis=(1, 2))
    if not finite.any():
        return
    idx = np.flatnonzero(finite)
    Df = D[finite]
    m = D.shape[1]
    if m == 1:
        d = Df[:, 0, 0]
        smin, smax, det = np.abs(d), np.abs(d), d
    else:
        sv = np.linalg.svd(Df, compute_uv=False)
        smin, smax, det = sv[:, -1], sv[:, 0], np.linalg.det(Df)
    with np.errstate(divide="ignore"):
        cond = np.where(smin > 0, smax / np.where(smin > 0, smin, 1.0), np.inf)
    bad = (smin < d_min) | (cond > d_cond_max)
    contiguous = np.diff(idx) == 1
    if len(jumps):
        contiguous &= ~np.isin(idx[1:], np.asarray(list(jumps), dtype=int))
    flip = np.flatnonzero(contiguous & (np.sign(det[:-1]) * np.sign(det[1:]) < 0))
    k_bad = int(idx[np.flatnonzero(bad)[0]]) if bad.any() else None
    k_flip = int(idx[flip[0]]) if len(flip) else None
    if k_flip is not None and (k_bad is None or k_flip < k_bad):
        i = int(flip[0])
        n_flip = len(flip)
        raise RelativeDegreeError(
            f"{where}: relative degree lost between t = {t[k_flip]:.4f} and {t[k_flip + 1]:.4f} s: det D(x) of the "
            f"decoupling matrix D = J M^-1 S changes sign ({det[i]:.3g} -> {det[i + 1]:.3g}; {n_flip} sign change"
            f"{'s' if n_flip > 1 else ''} in the trial), so D is singular in between although every sampled value "
            f"passes divergence.d_min = {d_min:g}; Assumption 1 fails, the gains (6) need D^-1")
    if k_bad is not None:
        i = int(np.flatnonzero(bad)[0])
        raise RelativeDegreeError(
            f"{where}: relative degree lost at t = {t[k_bad]:.4f} s: decoupling matrix D(x) = J M^-1 S has smallest "
            f"singular value {smin[i]:.3g} (threshold divergence.d_min = {d_min:g}) and condition number "
            f"{cond[i]:.3g} (threshold divergence.d_cond_max = {d_cond_max:g}); Assumption 1 fails, the gains (6) need "
            f"D^-1"
        )


def _solve_lanes(D: np.ndarray, b: np.ndarray) -> np.ndarray:
    """D^-1 b per lane ((P, m, m), (P, m) or one lane (m, m), (m,)); NaN for a lane whose D is exactly singular, so
    that the lane stops as non-finite and the decoupling check reports where D lost rank (the other lanes go on)."""
    try:
        return np.linalg.solve(D, b[..., None])[..., 0]
    except np.linalg.LinAlgError:
        if D.ndim == 2:
            return np.full(b.shape, np.nan)
        out = np.full(b.shape, np.nan)
        for i in range(D.shape[0]):
            try:
                out[i] = np.linalg.solve(D[i], b[i])
            except np.linalg.LinAlgError:
                pass
        return out


# ---------------------------------------------------------------------------------------------------- dynamics
class _Dynamics:
    """Forward dynamics of one Pinocchio model (shared by all lanes) or of one model per lane.

    ``aba(Q, V, T)`` -> (P, n) accelerations; ``drift_and_B(Q, V, T0)`` -> a0 (P, n), B = M^-1 S (P, n, m).
    """

    def __init__(self, arms: Sequence, threads: int = 1):
        self.arms = list(arms)
        a0 = self.arms[0]
        self.n, self.m = a0.n, a0.m
        self.act = a0.actuated_idx
        distinct = {id(a): a for a in self.arms}  # lanes often repeat one arm object
        self.shared = len({dynamics_key(a) for a in distinct.values()}) == 1
        self.P = len(self.arms)
        self.threads = max(1, int(threads))
        # fixed at construction, so that lanes dropping out of a batch do not change how the others are computed
        self.parallel = self.shared and self.P >= PARALLEL_MIN_LANES
        self._pool = None
        self._buffers: dict = {}
        self._datas = [a.model.createData() for a in self.arms] if not self.shared else None
        self._data = a0.model.createData() if self.shared else None
        self.E = np.zeros((self.m, 1, self.n))
        for i in range(self.m):
            self.E[i, 0, self.act[i]] = 1.0
        a_lo = int(self.act[0])
        contiguous = np.array_equal(self.act, np.arange(a_lo, a_lo + self.m))
        self._cols = slice(a_lo, a_lo + self.m) if contiguous else self.act  # a view of M^-1's columns when possible
        if self.shared and not self.parallel and self.P == 1:  # one lane: bind the plain calls (no per-step branching)
            model, data, cols = a0.model, self._data, self._cols
            aba, minv = pin.aba, minverse

            def aba1(Q, V, T):
                if Q.ndim == 1:
                    return aba(model, data, Q, V, T)
                return aba(model, data, Q[0], V[0], T[0])[None]

            def drift1(Q, V, T0):
                if Q.ndim == 1:
                    return aba(model, data, Q, V, T0), minv(model, data, Q)[:, cols]
                q = Q[0]
                return aba(model, data, q, V[0], T0[0])[None], minv(model, data, q)[:, cols][None]

            self.aba, self.drift_and_B = aba1, drift1  # type: ignore[method-assign]  # per-instance fast path

    def take(self, keep: np.ndarray) -> "_Dynamics":
        new = object.__new__(_Dynamics)
        new.__dict__.update(self.__dict__)
        new.arms = [a for a, k in zip(self.arms, keep) if k]
        new.P = len(new.arms)
        if not self.shared:
            assert self._datas is not None  # one data per arm when the lanes' models differ
            new._datas = [d for d, k in zip(self._datas, keep) if k]
        return new

    def _get_pool(self):
        if self._pool is None:
            self._pool = pin.ModelPool(self.arms[0].model, self.threads)
        return self._pool

    def _md(self, i):
        if self.shared:
            return self.arms[0].model, self._data
        return self.arms[i].model, self._datas[i]

    def aba(self, Q, V, T):
        P = Q.shape[0]
        if self.parallel:
            out = np.empty((P, self.n))
            pin.abaInParallel(self.threads, self._get_pool(), Q.T, V.T, T.T, out.T)
            return out
        out = np.empty((P, self.n))  # one model per lane (one lane of a shared model is bound in __init__)
        for i in range(P):
            model, data = self._md(i)
            out[i] = pin.aba(model, data, Q[i], V[i], T[i])
        return out

    def drift_and_B(self, Q, V, T0):
        P, n, m = Q.shape[0], self.n, self.m
        if self.parallel:  # one batched call: the drift and, q'' being affine in tau, B = a(tau0 + S e_i) - a(tau0)
            buf = self._buffers.get(P)
            if buf is None:  # column blocks [drift, input 1, .., input m] of P lanes each, reused every step
                buf = self._buffers[P] = tuple(np.empty((1 + m, P, n)) for _ in range(4))
            Qs, Vs, Ts, As = buf
            Qs[:] = Q
            Vs[:] = V
            Ts[0] = T0
            np.add(T0, self.E, out=Ts[1:])
            pin.abaInParallel(self.threads, self._get_pool(), Qs.reshape(-1, n).T, Vs.reshape(-1, n).T,
                              Ts.reshape(-1, n).T, As.reshape(-1, n).T)
            a0 = As[0].copy()
            if m == 1:
                return a0, (As[1] - a0)[:, :, None]
            return a0, np.stack([As[1 + i] - a0 for i in range(m)], axis=-1)
        a0 = np.empty((P, n))  # one model per lane
        B = np.empty((P, n, m))
        for i in range(P):
            model, data = self._md(i)
            a0[i] = pin.aba(model, data, Q[i], V[i], T0[i])
            B[i] = minverse(model, data, Q[i])[:, self._cols]
        return a0, B

    def minv(self, i: int, q):
        model, data = self._md(i)
        return minverse(model, data, q)


def dynamics_key(arm) -> tuple:
    """Arms with equal keys have the same Pinocchio model (URDF, gravity, armature, inertia factors)."""
    f = getattr(arm, "factors", None)
    return (arm.urdf_text, tuple(arm.gravity.tolist()), tuple(arm.armature.tolist()), tuple(arm.actuated),
            None if f is None else tuple((k, tuple(v)) for k, v in sorted(f.items())))


# ---------------------------------------------------------------------------------------------------- lanes
class _Mat:
    """A matrix per lane, (P, a, b); ``mv(v)`` is the product with a vector per lane, v (P, b) -> (P, a).
    When every lane holds the same matrix the product is one 2-D ``v @ M^T`` (the common case, and faster)."""

    def __init__(self, M: np.ndarray):
        self.M = M
        self.shared = bool(len(M)) and bool(np.all(M == M[:1]))
        self.MT = np.ascontiguousarray(M[0].T) if self.shared else None

    def mv(self, v: np.ndarray) -> np.ndarray:
        if self.shared:
            return v @ self.MT
        return np.matmul(self.M, v[..., None])[..., 0]

    def take(self, keep) -> "_Mat":
        return _Mat(self.M[keep])

    def repeat(self, R: int) -> "_Mat":
        return _Mat(np.repeat(self.M[:1], R, axis=0))


@dataclass
class Lane:
    """One lane's closed loop: plant, controller's model, output map, law, reference, start and bounds."""

    plant: ArmModel
    ctrl: ArmModel
    output: LinearOutput | FrameOutput
    law: MixedILCLaw
    y_d: np.ndarray          # (N, p, r+1)
    q0: np.ndarray
    dt: float
    q_max: float = 100.0
    dq_max: float = 1e4
    backend: str = "pinocchio"   # auto | pinocchio | casadi (simulation.backend)
    jit: bool = False  # simulation.jit
    u_lim: np.ndarray | None = (
        None  # (m,) input limits |u_i| <= u_lim_i saturating the plant's input (robot.effort_limits)
    )

    @classmethod
    def of(cls, exp, model: bool = False) -> "Lane":
        """The lane of experiment ``exp``; with ``model`` its controller's model as the plant (what a model-based
        learning rule linearises: the controller cannot know the plant's error)."""
        dv = exp.cfg.divergence
        return cls(exp.ctrl if model else exp.plant, exp.ctrl, exp.output, exp.law, exp.y_d, exp.q0, exp.dt, dv.q_max,
                   dv.dq_max, exp.cfg.simulation.backend, exp.cfg.simulation.jit, getattr(exp, "u_lim", None))


class _Consts:
    """Per-lane constants as arrays over lanes (first axis); matrices as :class:`_Mat`."""

    C: np.ndarray | None
    GX: _Mat | None
    G2C: _Mat | None
    Cm: _Mat | None

    PER_LANE = ("Kqrp", "Kqrc", "model_loop", "q_max", "dq_max", "same", "C", "GX", "G2C", "Cm", "KHpm", "KHcm",
                "U0m", "U1m", "U2m", "Ur_invm", "gUrm", "Pinm", "gUr_s", "ulim")

    def __init__(self, lanes: Sequence[Lane]):
        self.Kqrp = np.array([l.plant.K * l.plant.q_rest for l in lanes])
        self.Kqrc = np.array([l.ctrl.K * l.ctrl.q_rest for l in lanes])
        U = np.array([l.law.ups_fb for l in lanes])                            # (P, r+1, m, m)
        gUr = np.array([(l.law.scale_fb if l.law.feedback else 0.0) * l.law.ups_fb[l.law.r] for l in lanes])
        Ur_inv = np.array([l.law.Ur_fb_inv for l in lanes])
        self.model_loop = np.array([l.law.loop == "model" for l in lanes])
        self.q_max = np.array([float(l.q_max) for l in lanes])
        self.dq_max = np.array([float(l.dq_max) for l in lanes])
        self.same = np.array([l.plant is l.ctrl for l in lanes])
        self.C = np.array([l.output.C for l in lanes]) if all(l.output.linear for l in lanes) else None
        self.SpT = np.ascontiguousarray(lanes[0].plant.S.T)
        if self.C is not None:  # linear output: e_fb = c - [U0 C, U1 C] x - U2 L2, L2 = C a0 (model) or y''_prev
            self.GX = _Mat(np.concatenate([U[:, 0] @ self.C, U[:, 1] @ self.C], axis=2))
            self.G2C = _Mat(U[:, 2] @ self.C)
            self.Cm = _Mat(self.C)
        else:
            self.GX = self.G2C = self.Cm = None
        # tau_p = Kqr - [K, H] x as one product with the stacked state x = [q; q'] (n x 2n per lane)
        self.KHpm = _Mat(np.array([np.hstack([np.diag(l.plant.K), np.diag(l.plant.H)]) for l in lanes]))
        self.KHcm = _Mat(np.array([np.hstack([np.diag(l.ctrl.K), np.diag(l.ctrl.H)]) for l in lanes]))
        self.U0m, self.U1m, self.U2m = _Mat(U[:, 0]), _Mat(U[:, 1]), _Mat(U[:, 2])
        self.Ur_invm, self.gUrm = _Mat(Ur_inv), _Mat(gUr)
        self.Pinm = _Mat(np.array([l.law.input_map for l in lanes]))
        self.gUr_s = (
            gUr[:, :, 0] * Ur_inv[:, :, 0] if gUr.shape[1] == 1 else None
        )  # m = 1: Gamma Ups_r Ups_r^-1, (P, 1)
        # input limits (P, m): inf for a lane without; None when no lane has any (the step then does not clip)
        m = lanes[0].plant.m
        self.ulim = None if all(getattr(l, "u_lim", None) is None for l in lanes) else np.array(
            [np.full(m, np.inf) if getattr(l, "u_lim", None) is None else np.asarray(l.u_lim, float) for l in lanes])
        self.P = len(lanes)
        self._derive()

    def _derive(self):
        self.all_same = bool(self.same.all())
        self.all_model = bool(self.model_loop.all())
        self.no_model = not self.model_loop.any()
        self.fb_any = bool(np.any(self.gUrm.M != 0))

    def one(self) -> "_Consts":
        """The constants of a one-lane set without the lane axis (for the 1-D single-lane step)."""
        new = object.__new__(_Consts)
        new.__dict__.update(self.__dict__)
        for name in self.PER_LANE:
            v = getattr(self, name)
            if v is not None and not isinstance(v, _Mat):
                setattr(new, name, v[0])
        return new

    def repeat(self, R: int) -> "_Consts":
        """The constants of a one-lane set repeated for R lanes."""
        new = object.__new__(_Consts)
        new.__dict__.update(self.__dict__)
        for name in self.PER_LANE:
            v = getattr(self, name)
            if isinstance(v, _Mat):
                setattr(new, name, v.repeat(R))
            elif v is not None:
                setattr(new, name, np.repeat(v[:1], R, axis=0))
        new.P = R
        new._derive()
        return new

    def take(self, keep: np.ndarray) -> "_Consts":
        new = object.__new__(_Consts)
        new.__dict__.update(self.__dict__)
        for name in self.PER_LANE:
            v = getattr(self, name)
            if v is not None:
                setattr(new, name, v.take(keep) if isinstance(v, _Mat) else v[keep])
        new.P = int(np.sum(keep)) if np.asarray(keep).dtype == bool else len(keep)  # a mask or lane indices
        new._derive()
        return new


class StepOut:
    """What one step of the core computes for every lane: ``x_next`` (P, 2n) state after the RK4 step (the input state
    at the last sample), ``u`` (P, m) input held over the step, ``a`` (P, n) plant acceleration at the sample,
    ``D`` (P, m, m) controller-model decoupling matrix, ``Dp`` the plant's (model error only), ``J`` the output
    Jacobian (P, p, n), ``Jdv`` J' q' (P, p; None for a linear output), ``y0`` h(q) for a frame output."""

    __slots__ = ("x_in", "x_next", "u", "a", "D", "Dp", "J", "Jdv", "y0", "_y")

    def __init__(self, X, u, a, D, Dp, J, Jdv, y0):
        self.x_in = self.x_next = X
        self.u, self.a, self.D, self.Dp, self.J, self.Jdv, self.y0 = u, a, D, Dp, J, Jdv, y0
        self._y = None

    @property
    def y2(self) -> np.ndarray:
        """The measured y'' = J q'' + J' q' (P, p)."""
        if self.a.ndim == 1:
            y2 = self.J @ self.a
            return y2 if self.Jdv is None else y2 + self.Jdv
        y2 = np.matmul(self.J, self.a[..., None])[..., 0]
        return y2 if self.Jdv is None else y2 + self.Jdv

    @property
    def y(self) -> np.ndarray:
        """[y, y', y''] at the sample (P, p, 3)."""
        if self._y is None:
            X = self.x_in
            n = self.a.shape[-1]
            y0 = np.matmul(self.J, X[..., :n, None])[..., 0] if self.y0 is None else self.y0
            y1 = np.matmul(self.J, X[..., n:, None])[..., 0]
            self._y = np.stack([y0, y1, self.y2], axis=-1)
        return self._y


class ClosedLoop:
    """The closed loop of one or more lanes that share n, m, p, dt and the output kind."""

    def __init__(self, lanes: Sequence[Lane], threads: int = 1, backend: str | None = None):
        self.lanes = list(lanes)
        l0 = self.lanes[0]
        # the backend asked for: the lanes' (simulation.backend), unless given; "pinocchio" if they differ
        asked = {l.backend for l in self.lanes} if backend is None else {backend}
        self.backend_asked = asked.pop() if len(asked) == 1 else "pinocchio"
        self.threads = max(1, int(threads))
        self._compiled: dict = {}
        self.n, self.m, self.p, self.r = l0.plant.n, l0.plant.m, l0.output.p, l0.law.r
        self.dt = float(l0.dt)
        self.N = l0.y_d.shape[0]
        self.linear = all(l.output.linear for l in self.lanes)
        self.consts = _Consts(self.lanes)
        self.ctrl_dyn = _Dynamics([l.ctrl for l in self.lanes], threads)
        same = self.consts.all_same
        self.plant_dyn = self.ctrl_dyn if same else _Dynamics([l.plant for l in self.lanes], threads)
        # reference part of the feedback error, c_k = sum_i Ups_i y_d^(i): (N, P, m)
        self.c = np.stack([np.einsum("iab,kbi->ka", l.law.ups_fb, l.y_d) for l in self.lanes], axis=1)

    def reference_terms(self, i: int, noise: np.ndarray | None = None) -> np.ndarray:
        """c_k = sum_i Ups^fb_i (y_d^(i)(t_k) - n^(i)(t_k)) of lane i (N, m): the feedback sees y + n; with the
        ``model`` loop the y'' entry is the model's prediction, not a measurement, and carries no noise."""
        if noise is None:
            return self.c[:, i]
        law = self.lanes[i].law
        z = np.array(noise, dtype=float)
        if law.loop == "model":
            z[:, :, self.r] = 0.0
        return self.c[:, i] - np.einsum("iab,kbi->ka", law.ups_fb, z)

    # ------------------------------------------------------------------------------------------------ output
    def _output(self, K, dyn, Q, V, lanes):
        """(y0, J, Jdv) per lane: (P, p), (P, p, n), (P, p) on the controller's kinematics."""
        if K.C is not None:
            y0 = np.matmul(K.C, Q[..., None])[..., 0]
            return y0, K.C, None
        if Q.ndim == 1:  # one lane without the lane axis
            return lanes[0].output.evaluate(lanes[0].ctrl, Q, V)
        P = Q.shape[0]
        y0 = np.empty((P, self.p))
        J = np.empty((P, self.p, self.n))
        Jdv = np.empty((P, self.p))
        for i in range(P):
            y0[i], J[i], Jdv[i] = lanes[i].output.evaluate(lanes[i].ctrl, Q[i], V[i])
        return y0, J, Jdv

    # ------------------------------------------------------------------------------------------------ the step
    def step(self, X, y2p, W, c, K: _Consts | None = None, tau_ext=None, lanes=None, ctrl_dyn=None,
             plant_dyn=None, integrate: bool = True, plant_D: bool = False) -> StepOut:
        """One sample of every lane (module docstring, items 1-5). ``X`` (P, 2n), ``y2p`` (P, p) the measured y''
        of the previous step, ``W`` (P, m) feedforward, ``c`` (P, m) = sum_i Ups^fb_i (y_d^(i)(t_k) - n^(i)(t_k)) with
        the
        measurement noise n the feedback sees, ``tau_ext`` (P, n) or None. A single lane may also be given without the
        lane axis (X (2n,), ...) with ``K = consts.one()``: the same arithmetic on 1-D arrays, which is cheaper."""
        K = K or self.consts
        lanes = lanes or self.lanes
        cd = ctrl_dyn or self.ctrl_dyn
        pd = plant_dyn or self.plant_dyn
        n, dt, mm = self.n, self.dt, np.matmul
        Q, V = X[..., :n], X[..., n:]
        # 1. controller's model
        a0, B = cd.drift_and_B(Q, V, K.Kqrc - K.KHcm.mv(X))
        # type ignores in this step: the branch taken (linear output, model loop) fixes which optionals are set
        linear = K.GX is not None
        if linear:
            J, Jdv = K.C, None
            D = mm(J, B) if not K.Cm.shared else mm(K.Cm.M[0], B)  # type: ignore[arg-type, union-attr]
        else:
            y0, J, Jdv = self._output(K, cd, Q, V, lanes)
            D = mm(J, B)
        # 2.-3. the law's input (noise is already in c: c = sum_i Ups_i (y_d^(i) - n^(i)))
        if K.fb_any:
            if linear:
                L2m = None if K.no_model else K.G2C.mv(a0)  # type: ignore[union-attr]  # linear: G2C set
                L2p = None if K.all_model else K.U2m.mv(y2p)
                U2L2 = L2m if K.all_model else (L2p if K.no_model else np.where(K.model_loop[:, None], L2m, L2p))  # type: ignore[arg-type]
                e_fb = c - K.GX.mv(X) - U2L2  # type: ignore[union-attr]  # linear: GX set
            else:
                y1 = mm(J, V[..., None])[..., 0]  # type: ignore[arg-type]  # frame output: J from _output
                L2m = None if K.no_model else mm(J, a0[..., None])[..., 0] + Jdv  # type: ignore[arg-type]
                L2 = L2m if K.all_model else (y2p if K.no_model else np.where(K.model_loop[:, None], L2m, y2p))
                e_fb = c - K.U0m.mv(y0) - K.U1m.mv(y1) - K.U2m.mv(L2)  # type: ignore[arg-type]
            if self.m == 1:  # Lfb e = Gamma Ups_r D^-1 Ups_r^-1 e is a scalar product per lane
                u = W + K.gUr_s * e_fb / D[..., 0]
            else:
                u = W + K.gUrm.mv(_solve_lanes(D, K.Ur_invm.mv(e_fb)))
            if not K.no_model:
                u = K.Pinm.mv(u)
        else:
            u = W
        if K.ulim is not None:  # robot.effort_limits: the plant receives sat(u) = clip(u, -limit, limit)
            u = np.clip(u, -K.ulim, K.ulim)
        # 4. plant acceleration at the sample
        tau_u = u @ K.SpT
        if tau_ext is not None:
            tau_u = tau_u + tau_ext
        tc = tau_u + K.Kqrp
        if K.all_same and tau_ext is None:
            a = a0 + (B[..., 0] * u if self.m == 1 else mm(B, u[..., None])[..., 0])
        else:
            a = pd.aba(Q, V, tc - K.KHpm.mv(X))
        Dp = None
        if plant_D and not K.all_same:
            Bp = pd.drift_and_B(Q, V, np.zeros_like(Q))[1]
            if linear:
                Jp = J
            elif Q.ndim == 1:
                Jp = lanes[0].output.evaluate(lanes[0].plant, Q, V)[1]
            else:
                Jp = np.stack([l.output.evaluate(l.plant, Q[i], V[i])[1] for i, l in enumerate(lanes)])
            Dp = mm(Jp, Bp)  # type: ignore[arg-type]  # J set by either branch
        out = StepOut(X, u, a, D, Dp, J, Jdv, None if linear else y0)
        if not integrate:
            return out
        # 5. RK4 with u held, f(x) = [q'; q''(x, u_k)]
        aba, KH = pd.aba, K.KHpm.mv
        h2 = 0.5 * dt
        cat = np.concatenate
        k1 = cat((V, a), axis=-1)
        X2 = X + h2 * k1
        V2 = X2[..., n:]
        k2 = cat((V2, aba(X2[..., :n], V2, tc - KH(X2))), axis=-1)
        X3 = X + h2 * k2
        V3 = X3[..., n:]
        k3 = cat((V3, aba(X3[..., :n], V3, tc - KH(X3))), axis=-1)
        X4 = X + dt * k3
        V4 = X4[..., n:]
        k4 = cat((V4, aba(X4[..., :n], V4, tc - KH(X4))), axis=-1)
        out.x_next = X + ((dt / 6.0) * (k1 + k4) + (dt / 3.0) * (k2 + k3))
        return out

    # ------------------------------------------------------------------------------------------------ one trial
    def trial(self, W: Sequence[np.ndarray], disturbances: Sequence[Sequence[Disturbance]] | None = None,
              noises: Sequence[np.ndarray | None] | None = None) -> list[Rollout]:
        """One trial of every lane in lockstep with feedforward ``W[i]`` (N, m); lanes that leave the divergence
        bounds drop out at that step. Returns one :class:`Rollout` per lane (before the decoupling check).
        Floating-point warnings are silenced: a lane that meets an exactly singular D or overflows becomes non-finite
        and stops, and the decoupling check or the divergence reason says why, in one line."""
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            return self._trial(W, disturbances, noises)

    def _trial(self, W, disturbances, noises) -> list[Rollout]:
        P0, N, n, m, p = len(self.lanes), self.N, self.n, self.m, self.p
        t = np.arange(N) * self.dt
        disturbances = disturbances or [()] * P0
        noises = noises or [None] * P0
        Wall = np.stack([np.asarray(w, dtype=float) for w in W], axis=1)            # (N, P, m)
        tau_all = None
        jumps: dict[int, list[tuple[int, Disturbance]]] = {}
        for i, ds in enumerate(disturbances):
            for d in ds:
                if d.kind == "torque":
                    if tau_all is None:
                        tau_all = np.zeros((N, P0, n))
                    tau_all[d.k:d.k_end, i, d.idx] += d.delta
                else:
                    jumps.setdefault(d.k, []).append((i, d))
        tau_on = None if tau_all is None else cast(np.ndarray, tau_all.any(axis=(1, 2)))  # axes given: an array
        c_all = np.stack([self.reference_terms(i, z) for i, z in enumerate(noises)], axis=1) \
            if any(z is not None for z in noises) else self.c
        comp = self.compiled(tau_all is not None)
        div_at: list[float | None]
        if comp is not None:
            from ilcrun.loop.casadi_step import CompiledTrials

            Xr, Ar, Urec, Dr, Yr, Dpr, div_at, reasons = CompiledTrials(self, comp, self.threads).run(
                Wall, c_all, tau_all, jumps, t)
            return [self._assemble(i, t, Xr[:, i], Ar[:, i], Urec[:, i], Dr[:, i], None if Yr is None else Yr[:, i],
                                   None if Dpr is None else Dpr[:, i], Wall[:, i], noises[i], div_at[i], reasons[i],
                                   disturbances[i]) for i in range(P0)]
        need_y2 = not self.linear or not self.consts.all_model
        plant_D = not self.consts.all_same
        nan = np.nan
        Xr = np.full((N, P0, 2 * n), nan)
        Ar = np.full((N, P0, n), nan)
        Urec = np.full((N, P0, m), nan)
        Dr = np.full((N, P0, m, m), nan)
        Yr = None if self.linear else np.full((N, P0, p, self.r + 1), nan)  # linear: y from q, q', q'' afterwards
        Dpr = np.full((N, P0, m, m), nan) if plant_D else None
        div_at = [None] * P0
        reasons = [""] * P0

        alive = np.arange(P0)
        full = True
        K, cd, pd, lanes = self.consts, self.ctrl_dyn, self.plant_dyn, self.lanes
        X = np.zeros((P0, 2 * n))
        X[:, :n] = np.array([l.q0 for l in lanes], dtype=float)
        y2p = np.zeros((P0, p))
        # samples are kept in lists (cheaper than row writes) and written out per segment of constant lanes
        rec: list = []
        k0 = 0

        one = P0 == 1 and not cd.parallel   # a single lane runs on 1-D arrays (same arithmetic, fewer costs)
        if one:
            K, X, y2p = K.one(), X[0], y2p[0]
            c_rows, W_rows = list(c_all[:, 0]), list(Wall[:, 0])

        def flush(k_end):
            if not rec:
                return
            sl = slice(k0, k_end)

            def put(target, i):
                vals = np.asarray([r[i] for r in rec])
                target[sl, alive] = vals[:, None] if one else vals

            put(Xr, 0), put(Ar, 1), put(Urec, 2), put(Dr, 3)
            if not self.linear:
                put(Yr, 4)
            if plant_D:
                put(Dpr, 5)
            rec.clear()

        xb = float(np.min(np.minimum(K.q_max, K.dq_max)))  # |x_i| <= the smaller bound: both bounds hold (cheap test)
        xb2 = xb * xb
        linear = self.linear
        for k in range(N):
            if k in jumps:
                pos = {int(o): j for j, o in enumerate(alive)}
                X = X.copy()
                Xv = X.reshape(len(alive), 2 * n)  # a view: lane rows
                for i, d in jumps[k]:
                    if i in pos:
                        j = pos[i]
                        apply_jump(Xv[j], d, n, lambda q, j=j, pd=pd: pd.minv(j, q))
            # divergence bounds on the state at t_k (the start, after a jump, after each step): a lane out of them
            # stops here, its samples from k on stay NaN
            if not ((X @ X <= xb2) if one else (X.max() <= xb and X.min() >= -xb)):  # ||x|| <= b: every |x_i| <= b
                drop = np.zeros(len(alive), dtype=bool)
                Xv = X.reshape(len(alive), 2 * n)
                qm, dqm = np.atleast_1d(K.q_max), np.atleast_1d(K.dq_max)
                for j in range(len(alive)):
                    reason = divergence_reason(np.abs(Xv[j, :n]).max(), np.abs(Xv[j, n:]).max(), qm[j], dqm[j])
                    if not reason:
                        continue
                    drop[j] = True
                    div_at[int(alive[j])] = float(t[k])
                    reasons[int(alive[j])] = reason
                if drop.any():
                    flush(k)
                    k0 = k
                    keep = ~drop
                    if one:
                        break
                    alive, X, y2p, full = alive[keep], X[keep], y2p[keep], False
                    if not len(alive):
                        break
                    shared_dyn = pd is cd
                    K, cd = K.take(keep), cd.take(keep)
                    pd = cd if shared_dyn else pd.take(keep)
                    lanes = [l for l, kp in zip(lanes, keep) if kp]
                    xb = float(np.min(np.minimum(K.q_max, K.dq_max)))
                    xb2 = xb * xb
            te = None
            if tau_on is not None and tau_on[k]:
                assert tau_all is not None  # tau_on is only set with tau_all
                te = tau_all[k, 0] if one else (tau_all[k] if full else tau_all[k, alive])
            if one:
                c_k, W_k = c_rows[k], W_rows[k]
            else:
                c_k = c_all[k] if full else c_all[k, alive]
                W_k = Wall[k] if full else Wall[k, alive]
            last = k == N - 1
            s = self.step(X, y2p, W_k, c_k, K, te, lanes, cd, pd, integrate=not last, plant_D=plant_D)
            rec.append((X, s.a, s.u, s.D, None if linear else s.y, s.Dp))
            if last:
                break
            X = s.x_next
            if need_y2:
                y2p = s.y2
        if rec:
            flush(k0 + len(rec))
        return [self._assemble(i, t, Xr[:, i], Ar[:, i], Urec[:, i], Dr[:, i], None if Yr is None else Yr[:, i],
                               None if Dpr is None else Dpr[:, i], Wall[:, i], noises[i], div_at[i], reasons[i],
                               disturbances[i]) for i in range(P0)]

    def _assemble(self, i, t, X, A, U, D, Y, Dp, w, noise, t_div, reason, disturbances) -> Rollout:
        lane = self.lanes[i]
        n = self.n
        law, y_d = lane.law, lane.y_d
        Q, V = np.ascontiguousarray(X[:, :n]), np.ascontiguousarray(X[:, n:])
        if self.linear:
            C = lane.output.C
            Y = np.stack([Q @ C.T, V @ C.T, A @ C.T], axis=-1)
        U = np.ascontiguousarray(U)
        u_ff = np.where(np.isfinite(U), w, np.nan)
        y_meas = Y if noise is None else Y + noise
        diverged = t_div is not None
        err = y_d[:, :, 0] - Y[:, :, 0]
        return Rollout(t=t.copy(), q=Q, dq=V, ddq=np.ascontiguousarray(A), u=U, u_ff=u_ff, u_fb=U - u_ff,
                       y=np.ascontiguousarray(Y), y_d=y_d, D=np.ascontiguousarray(D),
                       e=MixedILCLaw.composite_error(law.ups_ff, y_d, y_meas),
                       e_fb=MixedILCLaw.composite_error(law.ups_fb, y_d, y_meas),
                       rms=float(np.sqrt(np.mean(err**2))) if not diverged else float("nan"),
                       diverged=diverged, diverged_at=t_div, reason=reason, D_plant=Dp, noise=noise,
                       disturbances=[(float(t[d.k]), d.idx.tolist(), d.delta.tolist()) for d in disturbances])

    # ------------------------------------------------------------------------------------------------ backend
    def compiled(self, has_tau: bool):
        """The compiled groups of :mod:`ilcrun.loop.casadi_step` for these lanes (None: run on Pinocchio)."""
        if self.backend_asked == "pinocchio":
            return None
        if has_tau not in self._compiled:
            from ilcrun.loop.casadi_step import build_groups

            self._compiled[has_tau] = build_groups(self, self.backend_asked, has_tau)
        return self._compiled[has_tau]

    @property
    def backend(self) -> str:
        """The backend trials run on: ``casadi`` or ``pinocchio``."""
        return "casadi" if self.compiled(False) is not None else "pinocchio"

    # ------------------------------------------------------------------------------------------------ tangent
    def state_dim(self) -> int:
        """Dimension of the step map's state s = (q, q', y''_prev): 2n, plus p when the law uses the measured y'' of
        the previous step (``previous_step`` with the feedback on)."""
        K = self.consts
        return 2 * self.n + (0 if K.all_model or not K.fb_any else self.p)

    def jacobians(self, X, Y2, W, c, tau_ext=None, h: float = 1e-6, lane_of: np.ndarray | None = None) -> dict:
        """Jacobians of the step at R points at once: point r on lane ``lane_of[r]`` (default lane 0 for all). On
        the compiled backend CasADi's exact forward-mode Jacobians of the compiled step (one mapped call); on
        Pinocchio central differences (every point and every direction one lane of a single batched :meth:`step`
        call).

        ``X`` (R, 2n), ``Y2`` (R, p) measured y'' of the previous step, ``W`` (R, m), ``c`` (R, m), ``tau_ext`` (R, n)
        or None. With z = (s, w), s = (x, y''_prev) of :meth:`state_dim`, returns for each output name
        ``(value, d value / d z)``: ``s`` the next state (R, d) / (R, d, d + m), ``u`` (R, m) / (R, m, d + m),
        ``y`` the measured [y, y', y''] (R, p, 3) / (R, p, 3, d + m) and ``D`` (R, m, m) / (R, m, m, d + m).
        The step size is ``h (1 + |z_i|)`` per coordinate.
        """
        n, m = self.n, self.m
        d = self.state_dim()
        R = X.shape[0]
        lane_of = np.zeros(R, dtype=int) if lane_of is None else np.asarray(lane_of, dtype=int)
        comp = self.compiled(tau_ext is not None)
        if comp is not None:  # exact derivatives of the compiled step (forward mode), one call per compiled function
            from ilcrun.loop.casadi_step import jacobians

            parts = []
            for fn, idx in comp.values():
                rows = np.flatnonzero(np.isin(lane_of, idx))
                if len(rows):
                    sub = (X[rows], Y2[rows], W[rows], c[rows], None if tau_ext is None else tau_ext[rows])
                    parts.append((rows, jacobians(fn, [self.lanes[i] for i in lane_of[rows]], *sub,
                                                  2 if len(rows) >= 1000 else 1)))
            if len(parts) == 1:
                return parts[0][1]
            res = {}
            for name in parts[0][1]:
                val = np.empty((R,) + parts[0][1][name][0].shape[1:])
                jac = np.empty((R,) + parts[0][1][name][1].shape[1:])
                for rows, part in parts:
                    val[rows], jac[rows] = part[name]
                res[name] = (val, jac)
            return res
        Z0 = np.concatenate([X, Y2[:, :d - 2 * n], W], axis=1)               # (R, d + m)
        nz = d + m
        H = h * (1.0 + np.abs(Z0))                                            # (R, nz)
        Z = np.repeat(Z0[:, None, :], 2 * nz + 1, axis=1)                      # (R, 2 nz + 1, nz)
        ar = np.arange(nz)
        Z[:, 1 + 2 * ar, ar] += H
        Z[:, 2 + 2 * ar, ar] -= H
        L = 2 * nz + 1
        Zf = Z.reshape(R * L, nz)
        Xf = Zf[:, :2 * n]
        Y2f = Zf[:, 2 * n:d] if d > 2 * n else np.repeat(Y2, L, axis=0)
        cf = np.repeat(c, L, axis=0)
        tf = None if tau_ext is None else np.repeat(tau_ext, L, axis=0)
        tl = self._copies_of(np.repeat(lane_of, L))
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            st = tl.step(
                np.ascontiguousarray(Xf), np.ascontiguousarray(Y2f), np.ascontiguousarray(Zf[:, d:]), cf, tau_ext=tf
            )
        nxt = st.x_next if d == 2 * n else np.concatenate([st.x_next, st.y2], axis=1)
        res = {}
        for name, val in (("s", nxt), ("u", st.u), ("y", st.y), ("D", st.D)):
            val = val.reshape((R, L) + val.shape[1:])
            den = (2 * H).reshape((R, nz) + (1,) * (val.ndim - 2))
            jac = (val[:, 1::2] - val[:, 2::2]) / den                          # (R, nz, ...)
            res[name] = (val[:, 0], np.moveaxis(jac, 1, -1))
        return res

    def _copies_of(self, idx: np.ndarray) -> "ClosedLoop":
        """A closed loop whose lane r is a copy of lane ``idx[r]`` (constants taken per lane)."""
        new = object.__new__(ClosedLoop)
        new.__dict__.update(self.__dict__)
        R = len(idx)
        new.lanes = [self.lanes[i] for i in idx]
        new.backend_asked, new._compiled = "pinocchio", {}
        new.consts = self.consts.take(np.asarray(idx, dtype=int))
        threads = min(2, os.cpu_count() or 1) if R >= 1000 else 1  # a large batch pays for a second thread
        new.ctrl_dyn = _Dynamics([lane.ctrl for lane in new.lanes], threads)
        same = all(lane.plant is lane.ctrl for lane in new.lanes)
        new.plant_dyn = new.ctrl_dyn if same else _Dynamics([lane.plant for lane in new.lanes], threads)
        return new


def apply_jump(x: np.ndarray, d: Disturbance, n: int, minv: Callable) -> None:
    """A displacement (``q[idx] += delta``) or impulse (``q' += M(q)^-1 p`` with ``p[idx] = delta``, ``minv(q)`` the
    plant's M^-1) disturbance on one lane's state ``x = (q, q', ...)``, in place, at the start of its sample."""
    if d.kind == "impulse":
        imp = np.zeros(n)
        imp[d.idx] = d.delta
        x[n:2 * n] += minv(x[:n]) @ imp
    else:
        x[d.idx] += d.delta


def divergence_reason(qa: float, va: float, q_max: float, dq_max: float) -> str:
    """Why a state with ``max |q_i| = qa`` and ``max |q'_i| = va`` is outside the divergence bounds ('' if it is
    not)."""
    if not (np.isfinite(qa) and np.isfinite(va)):
        return "non-finite state"
    if qa > q_max:
        return f"|q| = {qa:.3g} > divergence.q_max = {q_max:g}"
    if va > dq_max:
        return f"|q'| = {va:.3g} > divergence.dq_max = {dq_max:g}"
    return ""


def displacement_samples(disturbances: Sequence[Disturbance]) -> list[int]:
    """Samples at which a displacement disturbance moves q (D(x) may jump there)."""
    return [d.k for d in disturbances if d.kind == "displacement"]


# ---------------------------------------------------------------------------------------------------- trials
@dataclass
class TrialState:
    """One experiment's progress through its trials (the ILC trial loop)."""

    exp: Experiment
    result: ExperimentResult
    w: np.ndarray
    w_last: np.ndarray
    j: int = 0
    phase: str = "iteration"        # iteration | evaluation | done
    wall: float = 0.0


def _learns_after(exp, j: int) -> bool:
    """Whether the update after learning trial j is computed: before every further learning trial, and after the
    last one when the evaluation rollout applies it (``evaluation_feedforward: last_update``); an update nobody
    applies is not computed (a model_free update costs two extra rollouts)."""
    cfg = exp.cfg
    return j + 1 < cfg.iterations or (bool(cfg.evaluation) and cfg.evaluation_feedforward == "last_update")


def run_trials(exps: Sequence, threads: int = 1, on_rollout: Callable | None = None,
               on_done: Callable | None = None, on_round: Callable | None = None, catch: bool = False,
               start: Sequence | None = None) -> list:
    """The ILC trial loop (law (4)) for one or more experiments in lockstep.

    Iteration j = 0 .. J-1 applies ``u_j = w_j + u_fb`` from ``x_j(0) = x0``; ``w_0 = u0``; after trial j
    ``w_{j+1} = u_j + Lff_j e_j`` (:meth:`MixedILCLaw.next_feedforward`); the evaluation rollout, when configured,
    applies ``w_J`` (``evaluation_feedforward: last_update``, the newest learned input) or replays ``w_{J-1}``
    (``last_trial``) with the evaluation disturbances. ``on_rollout(i, kind, j, rollout)`` after each rollout,
    ``on_done(i, result, wall_s)`` when experiment i has finished, ``on_round(active, finished)`` after each round.
    With ``catch`` a failed decoupling check ends that experiment with ``status = "error"``; without, it raises.
    ``start[i]`` (resume): the finished, non-diverged learning trials 0 .. k-1 of experiment i from an interrupted
    run; the loop continues with trial k from ``w_k = next_feedforward`` of trial k-1 (its ``u_ff`` is ``w_{k-1}``
    exactly), so the result equals an uninterrupted run. Only the last one needs to be a full rollout.
    """
    import time

    from ilcrun.experiment.experiment import ExperimentResult

    loop = ClosedLoop([Lane.of(e) for e in exps], threads)
    states = []
    for i, e in enumerate(exps):
        done = list(start[i]) if start is not None and start[i] else []
        extra = int(getattr(e, "extra_rollouts", 0))
        lim = getattr(e, "u_lim", None)
        if done:
            last = done[-1]
            # the updates after trials 0 .. k-2 ran their extra rollouts (deterministic: counted, not re-run)
            res = ExperimentResult(iterations=done, extra_rollouts=[extra] * (len(done) - 1), u_lim=lim)
            w = last.u_ff
            if _learns_after(e, len(done) - 1):
                w = e.next_feedforward(last, len(done) - 1)
                res.extra_rollouts.append(extra)
            states.append(TrialState(e, res, w, last.u_ff, j=len(done)))
        else:
            w0 = e.initial_feedforward()
            states.append(TrialState(e, ExperimentResult(u_lim=lim), w0, w0))
    results = [s.result for s in states]

    def finish(i):
        states[i].phase = "done"
        if on_done:
            on_done(i, states[i].result, states[i].wall)

    for i, s in enumerate(states):
        if s.j >= s.exp.cfg.iterations:
            if s.exp.cfg.evaluation:
                s.phase = "evaluation"
            else:
                finish(i)
    while True:
        active = [i for i, s in enumerate(states) if s.phase != "done"]
        if not active:
            break
        t0 = time.perf_counter()
        ws, dists, noises, wheres = [], [], [], []
        for i in active:
            s = states[i]
            j = s.j if s.phase == "iteration" else None
            ws.append(s.w if j is not None or s.exp.cfg.evaluation_feedforward == "last_update" else s.w_last)
            dists.append(s.exp.disturbances_for(j))
            noises.append(s.exp.noise_for(j))
            wheres.append(f"iteration {j}" if j is not None else "evaluation rollout")
        sub = loop if len(active) == len(exps) else ClosedLoop([loop.lanes[i] for i in active], threads)
        ros = sub.trial(ws, dists, noises)
        dists_by_i = dict(zip(active, dists))
        share = (time.perf_counter() - t0) / len(active)
        finished = []
        for i, ro, where in zip(active, ros, wheres):
            s = states[i]
            s.wall += share
            dv = s.exp.cfg.divergence
            try:
                check_decoupling(ro.D, ro.t, dv.d_min, dv.d_cond_max, where, displacement_samples(dists_by_i[i]))
            except RelativeDegreeError as exc:
                if not catch:
                    raise
                s.result.status, s.result.message = "error", str(exc)
                finished.append(i)
                continue
            if s.phase == "iteration":
                s.result.iterations.append(ro)
                if on_rollout:
                    on_rollout(i, "iteration", s.j, ro)
                if ro.diverged:
                    s.result.status = "diverged"
                    s.result.message = f"diverged in iteration {s.j} at t = {ro.diverged_at:.3f} s ({ro.reason})"
                    finished.append(i)
                    continue
                s.w_last = s.w
                if _learns_after(s.exp, s.j):
                    s.w = s.exp.next_feedforward(ro, s.j)
                    s.result.extra_rollouts.append(int(getattr(s.exp, "extra_rollouts", 0)))
                s.j += 1
                if s.j >= s.exp.cfg.iterations:
                    if s.exp.cfg.evaluation:
                        s.phase = "evaluation"
                    else:
                        finished.append(i)
            else:
                s.result.evaluation = ro
                if on_rollout:
                    on_rollout(i, "evaluation", None, ro)
                if ro.diverged:
                    s.result.status = "diverged"
                    s.result.message = f"evaluation rollout diverged at t = {ro.diverged_at:.3f} s ({ro.reason})"
                finished.append(i)
        for i in finished:
            finish(i)
        if on_round:
            on_round(active, finished)
    return results
