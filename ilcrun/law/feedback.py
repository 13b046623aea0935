"""Feedback kinds of ``controller.feedback.kind`` that need no D^-1: a PD on the actuated joints and full-state
feedback, both about the quasi-static path of the controller's model; and which laws use D^-1 at all.

Kinds (x = [q; q'], q*(t) the quasi-static pose of the controller's model holding y_d(t),
:func:`ilcrun.model.equilibrium.quasi_static_path`, x*(t) = [q*(t); q*'(t)]; S the n x m input map, tau = S u)::

    paper:  u = P (w + Gamma Ups_r D^-1 Ups_r^-1 e_fb)                      eqs. (4)-(6), :mod:`ilcrun.law.mixed`
    pd:     u = w + Gamma (Kp (q*_a - q_a) + Kd (q*'_a - q'_a)),  q_a = S^T q
            = w - Gamma K_s (x - x*(t)),   K_s = [Kp S^T, Kd S^T]  (m x 2n, Kp, Kd diagonal)
    state:  u = w - Gamma K_s (x - x*(t)),  K_s given (controller.feedback.gains) or by LQR (below)

Gamma is ``controller.feedback.scale`` (1 by default; the kappa gain rule chooses it). pd and state have no
algebraic loop (the input does not depend on y''), so P = I, and nothing in them divides by D(x): they stay defined
where the relative degree is lost (D = 0). The core precomputes the reference part per sample,
``c_k = Gamma K_s x*(t_k)`` (:class:`ilcrun.loop.closed_loop.ClosedLoop`), so that one step is
``u_k = w_k + c_k - Gamma K_s x_k``; the measurement noise of ``noise:`` is on the output and does not enter (the
state feedback reads the joint encoders).

x*(t) on the grid: a cubic spline through the path's poses (``scipy.interpolate.CubicSpline``, clamped: q*' = 0 at
both ends of a rest-to-rest min_jerk motion, held at the final pose after tf; in the sample index for file and
periodic references) and its derivative for q*'.

LQR (kind state without gains): at the final equilibrium q~ of the controller's model (y = y_f) the open loop
(10) ``A = [[0, I], [-M^-1 (dG/dq + K), -M^-1 H]]``, ``B = [0; M^-1 S]``; the continuous-time Riccati equation
``A^T P + P A - P B R^-1 B^T P + Q = 0`` (:func:`scipy.linalg.solve_continuous_are`), ``K_s = R^-1 B^T P``, with
Q = diag(lqr.q) (2n), R = diag(lqr.r) (m). The continuous design is used on the sampled loop (RK4, u held over dt),
which for dt much smaller than the closed loop's time constants is close to the discrete design; the stability
report checks the sampled loop itself.

Stiffness the feedback adds (what ``||K - K_fb|| <= kappa`` bounds, one definition for every kind): with F_q the
q-Jacobian of the input at the rest point, the closed loop's static stiffness is ``K_fb = K - S F_q`` and::

    ||K - K_fb||_2 = ||S F_q||_2        paper: F_q from (6) at the point (the core's linearisation)
                                        pd:    F_q = -Gamma Kp S^T,  ||S Gamma Kp S^T||_2 = Gamma max_i kp_i
                                        state: F_q = -Gamma K_s[:, :n],  ||S Gamma K_s[:, :n]||_2

(:mod:`ilcrun.analysis.stability` computes it from the core's linearisation, so it holds for every kind.)

Relative degree (Assumption 1): :func:`law_uses_D_inverse` says whether a law divides by D(x) anywhere: the paper
feedback (6) with a non-zero scale, or the paper feedforward gain Lff = eps D^-1 Ups_r^-1 (6). Only then is a D(x)
crossing a stop (:func:`ilcrun.loop.checks.check_decoupling`); otherwise it is recorded on the rollout.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ilcrun.errors import ConfigError

if TYPE_CHECKING:
    from ilcrun.law.mixed import MixedILCLaw
    from ilcrun.model.arm import ArmModel
    from ilcrun.reference.base import Reference

FEEDBACK_KINDS = ("paper", "pd", "state")


@dataclass(frozen=True)
class FeedbackDesign:
    """What ``controller.feedback`` says about a pd or state feedback before the arm is known: pd gains (m,), a
    given state gain (m, 2n) or LQR weights (scalars or diagonals)."""

    kind: str
    kp: tuple[float, ...] | None = None
    kd: tuple[float, ...] | None = None
    gains: tuple[tuple[float, ...], ...] | None = None
    lqr_q: tuple[float, ...] | None = None
    lqr_r: tuple[float, ...] | None = None

    def describe(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if v is not None}


def law_uses_D_inverse(law: "MixedILCLaw") -> bool:
    """Whether the law divides by the decoupling matrix D(x) anywhere (so that Assumption 1 must hold along the
    trial): the paper's feedback gain (6) switched on with a non-zero scale, or the paper's feedforward gain
    Lff = Gamma_ff eps D^-1 Ups_r^-1 (6) with learning on. The pd and state feedback kinds, the arimoto rule and the
    optimisation-based rules (norm_optimal, gradient, constrained, model_free: they use the core's linearisation,
    never D^-1) do not."""
    fb = bool(law.feedback and getattr(law, "fb_kind", "paper") == "paper" and law.scale_fb != 0.0)
    ff = bool(law.feedforward and law.ff_rule == "paper")
    return fb or ff


def _per(value, size: int, name: str, positive: bool = False) -> np.ndarray:
    v = np.atleast_1d(np.asarray(value, dtype=float))
    if v.ndim != 1 or v.size not in (1, size):
        raise ConfigError(f"{name} = {value!r}: give a scalar or {size} entries")
    v = np.broadcast_to(v, (size,)).astype(float)
    if not np.all(np.isfinite(v)) or (positive and not np.all(v > 0)) or (not positive and np.any(v < 0)):
        raise ConfigError(f"{name} = {value!r}: entries must be finite and {'> 0' if positive else '>= 0'}")
    return v


def design_from_config(fb_cfg, m: int) -> FeedbackDesign | None:
    """``controller.feedback`` -> the :class:`FeedbackDesign` of a pd or state kind (None for paper); kp of pd
    required, gains and lqr of state exclusive (default lqr q = 1, r = 1); a field of another kind (kp or kd
    under paper or state, gains or lqr under paper or pd) is refused rather than ignored."""
    kind = getattr(fb_cfg, "kind", "paper")
    uses = {"paper": (), "pd": ("kp", "kd"), "state": ("gains", "lqr")}[kind]
    for name, owner in (("kp", "pd"), ("kd", "pd"), ("gains", "state"), ("lqr", "state")):
        value = getattr(fb_cfg, name, None)
        if name not in uses and value is not None and not (name == "kd" and value == 0.0):
            shown = value.model_dump() if hasattr(value, "model_dump") else value
            raise ConfigError(f"controller.feedback.{name} = {shown!r}: used only by kind = '{owner}', not by "
                              f"kind = '{kind}'; remove it or set controller.feedback.kind: {owner}")
    if kind == "paper":
        return None
    if kind == "pd":
        if fb_cfg.kp is None:
            raise ConfigError("controller.feedback.kp: required with controller.feedback.kind = 'pd' (a scalar or one "
                              f"gain per input, m = {m})")
        kp = _per(fb_cfg.kp, m, "controller.feedback.kp")
        kd = _per(fb_cfg.kd, m, "controller.feedback.kd")
        return FeedbackDesign("pd", kp=tuple(kp), kd=tuple(kd))
    if fb_cfg.gains is not None and fb_cfg.lqr is not None:
        raise ConfigError("controller.feedback: give either gains or lqr with kind = 'state', not both")
    if fb_cfg.gains is not None:
        G = fb_cfg.gains
        if len(G) != m or len({len(r) for r in G}) != 1:
            raise ConfigError(f"controller.feedback.gains: must be m = {m} rows of 2n entries each (x = [q; q'])")
        return FeedbackDesign("state", gains=tuple(tuple(float(x) for x in r) for r in G))
    lq = fb_cfg.lqr
    qv = 1.0 if lq is None else lq.q
    rv = 1.0 if lq is None else lq.r
    return FeedbackDesign("state", lqr_q=tuple(np.atleast_1d(np.asarray(qv, float)).tolist()),
                          lqr_r=tuple(np.atleast_1d(np.asarray(rv, float)).tolist()))


def pd_gain(kp, kd, S: np.ndarray) -> np.ndarray:
    """K_s = [Kp S^T, Kd S^T] (m x 2n): the pd feedback as a state feedback u_fb = -K_s (x - x*)."""
    return np.hstack([np.diag(np.asarray(kp, float)) @ S.T, np.diag(np.asarray(kd, float)) @ S.T])


def lqr_gain(A: np.ndarray, B: np.ndarray, q, r) -> np.ndarray:
    """K_s = R^-1 B^T P with P of ``A^T P + P A - P B R^-1 B^T P + Q = 0`` (scipy.linalg.solve_continuous_are),
    Q = diag(q) (2n entries or a scalar), R = diag(r) (m entries or a scalar)."""
    from scipy import linalg

    nx, m = B.shape
    Q = np.diag(_per(q, nx, "controller.feedback.lqr.q"))
    R = np.diag(_per(r, m, "controller.feedback.lqr.r", positive=True))
    import warnings

    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):  # absurd weights: the error below says it once
            warnings.simplefilter("ignore", RuntimeWarning)
            P = linalg.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ConfigError(f"controller.feedback.lqr: the Riccati equation at the final equilibrium has no stabilising "
                          f"solution ({' '.join(str(exc).split())[:120]}); the final pose may not be stabilisable "
                          "from the inputs, or the weights q leave an unstable mode unobserved") from None
    return np.linalg.solve(R, B.T @ P)


def resolve_gain(law: "MixedILCLaw", ctrl: "ArmModel", output, y_f: np.ndarray, guess: np.ndarray) -> "MixedILCLaw":
    """The law with its state gain K_s (unscaled, m x 2n) computed on the controller's model: pd from Kp, Kd and S;
    state from the given gains or by LQR at the final equilibrium (found from ``guess``). A paper law is returned as
    it is."""
    import dataclasses

    d = law.fb_design
    if law.fb_kind == "paper" or d is None:
        return law
    n, m = ctrl.n, ctrl.m
    if d.kind == "pd":
        Ks = pd_gain(d.kp, d.kd, ctrl.S)
    elif d.gains is not None:
        Ks = np.asarray(d.gains, dtype=float)
        if Ks.shape != (m, 2 * n):
            raise ConfigError(f"controller.feedback.gains has shape {list(Ks.shape)}; must be m x 2n = {m} x {2 * n} "
                              "(x = [q; q'])")
    else:
        from ilcrun.model.equilibrium import find_equilibrium, open_loop

        eq = find_equilibrium(ctrl, output, np.asarray(y_f, float), np.asarray(guess, float),
                              "the LQR design's guess")
        A, B, _ = open_loop(ctrl, output, eq.q)
        Ks = lqr_gain(A, B, d.lqr_q, d.lqr_r)
    if not np.all(np.isfinite(Ks)):
        raise ConfigError("controller.feedback: the state gain K_s is not finite")
    return dataclasses.replace(law, fb_gain=Ks)


def path_state(path, t: np.ndarray, reference: "Reference", dt: float) -> np.ndarray:
    """x*(t) = [q*(t); q*'(t)] on the grid ``t`` (N, 2n) from a :class:`ilcrun.model.equilibrium.QuasiStaticPath`:
    a cubic spline through its poses and the spline's derivative (module docstring)."""
    from scipy.interpolate import CubicSpline

    q = np.asarray(path.q, dtype=float)
    N = len(t)
    if len(q) < 2:
        return np.hstack([np.repeat(q[:1], N, axis=0), np.zeros((N, q.shape[1]))])
    if path.index is None:  # min_jerk: in time, rest to rest, held after tf
        sp = CubicSpline(path.at, q, axis=0, bc_type="clamped")
        tt = np.clip(t, path.at[0], path.at[-1])
        Q = sp(tt)
        V = np.where((t > path.at[-1])[:, None], 0.0, sp(tt, 1))
        return np.hstack([Q, V])
    ks = np.arange(N, dtype=float)
    idx = np.asarray(path.index, dtype=float)
    if reference.period_samples:
        ks = np.mod(ks, idx[-1])
    sp = CubicSpline(idx, q, axis=0)
    kk = np.clip(ks, idx[0], idx[-1])
    return np.hstack([sp(kk), sp(kk, 1) / dt])


_TARGETS: OrderedDict = OrderedDict()  # quasi-static key -> x*(t), the last 64 of the process


def feedback_target(ctrl: "ArmModel", output, reference: "Reference", t: np.ndarray, q0: np.ndarray,
                    tf: float | None) -> np.ndarray:
    """x*(t) of the controller's model along the reference on the grid (N, 2n), computed once per process for each
    distinct quasi-static key (:func:`ilcrun.model.equilibrium.quasi_static_key`); read-only, shared."""
    from ilcrun.model.equilibrium import quasi_static_key, quasi_static_path

    key = quasi_static_key(ctrl, output, reference, t, q0, tf)
    got = _TARGETS.get(key)
    if got is None:
        dt = float(t[1] - t[0]) if len(t) > 1 else 1.0
        got = path_state(quasi_static_path(ctrl, output, reference, t, q0, tf), t, reference, dt)
        got.setflags(write=False)
        _TARGETS[key] = got
        while len(_TARGETS) > 64:
            _TARGETS.popitem(last=False)
    return got
