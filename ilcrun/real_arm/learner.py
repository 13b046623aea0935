"""From simulation to a real arm: the learning update and the feedback term for a lab's own trial loop.

A lab runs trial j on its arm with the feedforward ``w_j`` and the feedback term of law (4) computed by
:class:`FeedbackController` at every sample, logs the measured signals, and asks :class:`Learner` for ``w_{j+1}``::

    learner = Learner.from_config("configs/two_link.yaml")
    w = learner.initial_feedforward()                      # w_0 (N, m) on the config's grid t_k = k dt
    for j in range(J):
        ctrl = learner.controller(w)                       # u = P (w(t) + Lfb e_fb), items 1-3 of the core's step
        ctrl.reset()
        ... at every sample k:  u_k = ctrl.compute_input(t_k, q_k, dq_k, ddy_prev=y''_{k-1})  -> the arm
        trial = MeasuredTrial.from_csv("trial_j.csv", learner)      # or MeasuredTrial(t=..., q=..., ...)
        print(learner.certify(trial).summary())            # the certificate on the measured trial
        w = learner.next_feedforward(trial, j)             # w_{j+1}

Both halves are the project's own code paths, not copies:

* the input is :meth:`ilcrun.loop.closed_loop.ClosedLoop.step` with ``integrate=False`` on a one-lane loop of the
  controller's model (its 1-D single-lane path), so that ``u_k = P (w_k + Gamma Ups_r D^-1(x_k) Ups_r^-1 e_fb,k)``
  with ``e_fb = sum_i Ups^fb_i (y_d^(i) - y^(i))`` (paper eqs. (4)-(6); Table I: Ups^fb = [20, 10, 1]) and
  ``P = (I + Gamma Ups_r)^-1`` (loop ``model``: y'' = L_f^2 h(x) + D(x) u predicted by the model) or ``P = I``
  (loop ``previous_step``: y'' is the measured y''_{k-1} of the previous sample) is computed by the same arithmetic
  as in every simulated trial;
* the update is :meth:`ilcrun.experiment.experiment.Experiment.next_feedforward` (the one seam every learning rule
enters
  through) on a :class:`ilcrun.loop.rollout.Rollout` built from the measured trial: ``D(x_k) = J M^-1(q_k) S`` of
  the
  controller's model from the same step, the learning error (5) ``e_k = sum_i Ups^ff_i (y_d^(i)(t_k) - y^(i)_k)``
  from the measured outputs by :meth:`ilcrun.law.mixed.MixedILCLaw.composite_error` (as the core's Rollout), so that for
  the paper's rule ``w_{j+1}(t) = u_j(t) + Gamma_ff eps D^-1(x_j(t)) Ups_r^-1 e_j(t)`` (eps = 0.9 in the paper),
  Q-filtered when configured.

Given trial j of an ilcrun run file, :meth:`Learner.next_feedforward` therefore returns the feedforward that trial
j + 1 of that run used (its stored ``u_ff``), to rounding (``tests/test_learning.py``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from ilcrun.errors import IlcrunError

if TYPE_CHECKING:
    from ilcrun.analysis.certificate import Certificate
    from ilcrun.loop.rollout import Rollout

#: largest CSV of measured signals read (a 10 s trial at 1 kHz on a 6-joint arm is a few MB)
MAX_CSV_BYTES = 512 << 20
#: learning rules whose update needs rollouts beyond the one trial measured (refused by Learner.next_feedforward)
EXTRA_ROLLOUT_RULES = ("model_free",)
#: relative tolerance of a measured time grid against the config's t_k = k dt (in units of dt)
T_TOL = 1e-6


class TrialError(IlcrunError):
    """A measured trial (arrays, CSV or run file) that does not fit the experiment: one line naming the source, the
    field or column, the value and what is allowed."""


# ------------------------------------------------------------------------------------------------ measured trial
@dataclass
class MeasuredTrial:
    """One trial as measured on the arm, on the config's time grid ``t_k = k dt``, k = 0 .. N-1.

    ``q``, ``dq`` (N, n) joint positions [rad or m] and velocities of every joint (URDF order, passive joints
    included); ``ddq`` (N, n) accelerations, optional when ``y`` gives y''; ``u`` (N, m) the total input applied
    [N m or N] (feedforward plus feedback), ``u_ff`` (N, m) the feedforward ``w_j`` that was applied; ``y`` (N, p, 3)
    the measured output and its first and second derivatives, optional: any order given as NaN (or ``y`` None) is
    computed from q, q', q'' through the controller's output map (``y = h(q)``, ``y' = J q'``, ``y'' = J q'' + J' q'``).
    """

    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    u: np.ndarray
    u_ff: np.ndarray
    ddq: np.ndarray | None = None
    y: np.ndarray | None = None
    source: str = "measured trial"
    fields: dict = field(default_factory=dict)   # field -> name used in messages (CSV columns)

    @classmethod
    def from_csv(cls, path: str | Path, learner: "Learner") -> "MeasuredTrial":
        """Read a CSV of measured signals (columns in :func:`csv_columns`; the arm's joint names from the learner's
        URDF)."""
        return read_trial_csv(path, learner)

    @classmethod
    def from_run(cls, path: str | Path, trial: int | None = None) -> tuple["MeasuredTrial", int]:
        """Trial ``trial`` (default: the last learning trial) of an ilcrun run file, as a measured trial: the stored
        q, q', q'', u, u_ff and the output the law saw (the true y plus the stored measurement noise). Returns
        (trial, its index)."""
        return read_trial_run(path, trial)


def csv_columns(exp) -> dict:
    """The CSV columns of a measured trial for this experiment: ``required``, ``optional`` (names) and ``units``."""
    ctrl = exp.ctrl
    joints, act = ctrl.joint_names, ctrl.actuated
    unit_q = {nm: ("m" if _prismatic(ctrl, nm) else "rad") for nm in joints}
    unit_u = {nm: ("N" if _prismatic(ctrl, nm) else "N m") for nm in act}
    req = ["t"] + [f"q_{j}" for j in joints] + [f"dq_{j}" for j in joints] + [f"u_{a}" for a in act] + \
        [f"u_ff_{a}" for a in act]
    p = exp.output.p
    opt = [f"ddq_{j}" for j in joints] + [f"{pre}y_{i}" for pre in ("", "d", "dd") for i in range(p)]
    units = {"t": "s"}
    for j in joints:
        units[f"q_{j}"], units[f"dq_{j}"], units[f"ddq_{j}"] = unit_q[j], f"{unit_q[j]}/s", f"{unit_q[j]}/s^2"
    for a in act:
        units[f"u_{a}"] = units[f"u_ff_{a}"] = unit_u[a]
    for i in range(p):
        units[f"y_{i}"], units[f"dy_{i}"], units[f"ddy_{i}"] = "output unit", "output unit/s", "output unit/s^2"
    return {"required": req, "optional": opt, "units": units}


def _prismatic(arm, name: str) -> bool:
    """A prismatic joint (positions in m, inputs in N); Pinocchio names them JointModelP{X,Y,Z} or
    JointModelPrismaticUnaligned."""
    sn = arm.model.joints[arm.model.getJointId(name)].shortname()
    return sn.startswith("JointModelP") and not sn.startswith("JointModelPlanar")


# ------------------------------------------------------------------------------------------------ the controller
class FeedbackController:
    """The feedback term of law (4) for a real-time loop: ``compute_input(t, q, dq) -> u``.

    At the sample ``k`` nearest to ``t`` (the core holds ``w_k`` and the reference over the step, so the loop should
    run at the config's dt) the input is the core's (:meth:`ilcrun.loop.closed_loop.ClosedLoop.step`, items 1-3,
    ``integrate=False``, on a one-lane loop whose plant *is* the controller's model, so nothing but the controller's
    model enters)::

        e_fb = sum_i Ups^fb_i (y_d^(i)(t_k) - y^(i)),   y = h(q), y' = J q', y'' = L_f^2 h(x) (model) or y''_{k-1}
        u    = P (w_k + Gamma Ups_r D^-1(x) Ups_r^-1 e_fb)

    ``loop: previous_step`` needs the output's measured second derivative of the previous sample: pass
    ``ddy_prev`` (p,) or ``ddq_prev`` (n,) (then y''_{k-1} = J(q_{k-1}) q''_{k-1} + J'(x_{k-1}) q'_{k-1} with the
    previous call's J); after :meth:`reset` the first call uses 0, as the core does at k = 0.
    """

    def __init__(self, exp, w: np.ndarray):
        from ilcrun.loop.closed_loop import ClosedLoop
        from ilcrun.loop.lanes import Lane

        lane = Lane(exp.ctrl, exp.ctrl, exp.output, exp.law, exp.y_d, exp.q0, exp.dt, exp.cfg.divergence.q_max,
                    exp.cfg.divergence.dq_max, backend="pinocchio", u_lim=getattr(exp, "u_lim", None))
        self.loop = ClosedLoop([lane], backend="pinocchio")
        self.exp = exp
        self.dt = float(exp.dt)
        self.N = int(exp.N)
        self.n, self.m, self.p = self.loop.n, self.loop.m, self.loop.p
        self._K = self.loop.consts.one()
        self._c = [np.ascontiguousarray(r) for r in self.loop.reference_terms(0)]
        self.needs_ddy = bool(self._K.fb_any and not self._K.all_model)
        self.set_feedforward(w)
        self.reset()

    def set_feedforward(self, w: np.ndarray) -> None:
        """The feedforward ``w`` (N, m) of the coming trial, on the config's grid."""
        w = np.asarray(w, dtype=float)
        if w.shape != (self.N, self.m):
            raise TrialError(f"feedforward: shape {list(w.shape)}; the config's grid needs ({self.N}, {self.m}) "
                             f"(horizon / dt + 1 samples, one column per actuated joint)")
        if not np.all(np.isfinite(w)):
            k = int(np.flatnonzero(~np.isfinite(w).all(axis=1))[0])
            raise TrialError(f"feedforward: not finite at sample {k} (t = {k * self.dt:g} s)")
        self._w = [np.ascontiguousarray(r) for r in w]

    def reset(self) -> None:
        """Start a trial: no previous sample (y''_{k-1} = 0 at the first call)."""
        self._y2 = np.zeros(self.p)
        self._prev: tuple | None = None     # (J, J' q') of the previous call, for ddq_prev
        self._calls = 0

    def sample(self, t: float) -> int:
        """The sample index k of time t (nearest grid point; t within [-dt/2, T + dt/2])."""
        if not math.isfinite(t):
            raise ValueError(f"t = {t!r} s is not a finite time")
        k = int(math.floor(t / self.dt + 0.5))
        if not 0 <= k < self.N:
            raise ValueError(f"t = {t!r} s is outside the trial [0, {(self.N - 1) * self.dt:g}] s")
        return k

    def compute_input(self, t: float, q: np.ndarray, dq: np.ndarray, ddy_prev: np.ndarray | None = None,
                      ddq_prev: np.ndarray | None = None) -> np.ndarray:
        """u (m,) at time t for the measured state (q, q') (see the class docstring)."""
        k = self.sample(t)
        if self.needs_ddy:
            if ddy_prev is not None:
                self._y2 = np.asarray(ddy_prev, dtype=float).reshape(self.p)
            elif ddq_prev is not None:
                if self._prev is None:
                    raise ValueError("ddq_prev given at the first call after reset(): there is no previous sample")
                J, Jdv = self._prev
                y2 = J @ np.asarray(ddq_prev, dtype=float)
                self._y2 = y2 if Jdv is None else y2 + Jdv
            elif self._calls:
                raise ValueError("loop previous_step needs the measured y'' of the previous sample: pass ddy_prev (p,) "
                                 "or ddq_prev (n,)")
        X = np.concatenate((q, dq)).astype(float, copy=False)
        if X.shape != (2 * self.exp.plant.n,) or not np.isfinite(X).all():
            raise ValueError(f"compute_input: q and dq must be {self.exp.plant.n} finite numbers each, got q = "
                             f"{np.asarray(q).tolist()}, dq = {np.asarray(dq).tolist()}")
        s = self.loop.step(X, self._y2, self._w[k], self._c[k], self._K, integrate=False)
        if self.needs_ddy:
            self._prev = (s.J, s.Jdv)
        self._calls += 1
        u = s.u
        return u.copy() if u is self._w[k] else u   # feedback off: u = w_k, never the controller's own row

    def step_out(self, k: int, q: np.ndarray, dq: np.ndarray, y2_prev: np.ndarray, c: np.ndarray | None = None):
        """The core's StepOut at sample k (u, D, J, J' q', h(q)) for state (q, q'), previous y'' and reference term c
        (default: the noise-free c_k)."""
        X = np.concatenate((q, dq)).astype(float, copy=False)
        return self.loop.step(X, np.asarray(y2_prev, dtype=float), self._w[k], self._c[k] if c is None else c,
                              self._K, integrate=False)


# ------------------------------------------------------------------------------------------------ the learner
class Learner:
    """The learning update of an experiment applied to measured trials."""

    def __init__(self, exp):
        self.exp = exp

    @classmethod
    def from_config(cls, path: str | Path, overrides: Sequence[str] | None = None) -> "Learner":
        """Build the experiment of a config file as ``ilcrun run`` does (:func:`ilcrun.config.load_config`,
        :class:`ilcrun.experiment.experiment.Experiment`); ``overrides`` are ``--set`` assignments."""
        from ilcrun.config import load_config
        from ilcrun.experiment.experiment import Experiment

        return cls(Experiment(load_config(path, list(overrides or []))))

    # -------------------------------------------------------------- grid and names
    @property
    def t(self) -> np.ndarray:
        return self.exp.t

    @property
    def joint_names(self) -> list[str]:
        return list(self.exp.ctrl.joint_names)

    @property
    def actuated(self) -> list[str]:
        return list(self.exp.ctrl.actuated)

    def initial_feedforward(self) -> np.ndarray:
        """w_0 (N, m): the config's u0 (a constant or the quasi-static input)."""
        return self.exp.initial_feedforward()

    def controller(self, w: np.ndarray) -> FeedbackController:
        """The feedback term with feedforward ``w`` (N, m) for the coming trial."""
        return FeedbackController(self.exp, w)

    # -------------------------------------------------------------- measured trial -> Rollout
    def check(self, trial: MeasuredTrial) -> None:
        """Shapes, finiteness and the time grid of a measured trial against the experiment (TrialError)."""
        exp = self.exp
        N, n, m, p = exp.N, exp.ctrl.n, exp.ctrl.m, exp.output.p
        src, names = trial.source, trial.fields
        t = np.asarray(trial.t, dtype=float)

        def nm(key: str) -> str:
            return names.get(key, key)

        if t.ndim != 1:
            raise TrialError(f"{src}: {nm('t')}: shape {list(t.shape)}; must be one time per sample")
        _check_finite(src, nm("t"), t[:, None], t)
        if len(t) >= 2:
            d = np.diff(t)
            bad = np.flatnonzero(d <= 0)
            if bad.size:
                k = int(bad[0])
                raise TrialError(f"{src}: {nm('t')}: not increasing at sample {k + 1} (t = {float(t[k])!r} then "
                                 f"{float(t[k + 1])!r} s); "
                                 "the samples must be in time order, one per step")
            step = float(np.median(d))
            off = np.flatnonzero(np.abs(d - step) > 1e-3 * step)
            if off.size:
                k = int(off[0])
                raise TrialError(f"{src}: {nm('t')}: not uniform: step {float(d[k]):.9g} s at sample {k + 1} (t = "
                                 f"{float(t[k + 1]):.9g} s) "
                                 f"where the others are {step:g} s; resample the log onto a uniform grid")
            if abs(step - exp.dt) > T_TOL * exp.dt:
                raise TrialError(f"{src}: {nm('t')}: step {step:g} s but the config's dt is {exp.dt:g} s; resample the "
                                 f"log onto t_k = k dt, or --set dt={step:g}")
        if len(t) != N:
            raise TrialError(f"{src}: {nm('t')}: {len(t)} samples from {t[0]:g} to {t[-1]:g} s; the config's grid has "
                             f"{N} (0 to horizon {exp.cfg.horizon:g} s in steps of dt = {exp.dt:g} s)")
        off = np.flatnonzero(np.abs(t - exp.t) > T_TOL * exp.dt)
        if off.size:
            k = int(off[0])
            raise TrialError(f"{src}: {nm('t')}: t = {float(t[k])!r} s at sample {k}; the config's grid has "
                             f"{float(exp.t[k])!r} s there (t_k = k dt from 0, dt = {exp.dt:g} s)")
        for key, cols in (("q", n), ("dq", n), ("u", m), ("u_ff", m)) + (
            (("ddq", n),) if trial.ddq is not None else ()
        ):
            a = np.asarray(getattr(trial, key), dtype=float)
            if a.shape != (N, cols):
                raise TrialError(f"{src}: {nm(key)}: shape {list(a.shape)}; needs ({N}, {cols}) (samples x "
                                 f"{'joints' if cols == n else 'actuated joints'})")
            _check_finite(src, nm(key), a, t)
        if trial.y is not None:
            y = np.asarray(trial.y, dtype=float)
            if y.shape != (N, p, exp.r + 1):
                raise TrialError(f"{src}: {nm('y')}: shape {list(y.shape)}; needs ({N}, {p}, {exp.r + 1}) "
                                 "(samples x outputs x [y, y', y''])")
            for i in range(exp.r + 1):
                blk = y[:, :, i]
                given = ~np.isnan(blk).all(axis=0)
                if given.any():
                    _check_finite(src, nm(f"y{i}"), blk[:, given], t)
        missing_y2 = trial.y is None or np.isnan(np.asarray(trial.y, dtype=float)[:, :, exp.r]).all(axis=0).any()
        if trial.ddq is None and missing_y2:
            raise TrialError(f"{src}: needs the accelerations ddq (or the output's second derivative ddy): the law's "
                             f"composite errors (5) weigh y'' (Ups_{exp.r} is invertible)")

    def rollout(self, trial: MeasuredTrial) -> Rollout:
        """The :class:`ilcrun.loop.rollout.Rollout` of a measured trial, as the core records a simulated one:
        D(x_k) of
        the controller's model from the core's step at each measured state, y from the output map where not measured,
        the composite errors (5) ``e`` (Ups_ff) and ``e_fb`` (Ups_fb) from the measured outputs."""
        from ilcrun.law.mixed import MixedILCLaw
        from ilcrun.loop.checks import check_decoupling
        from ilcrun.loop.rollout import Rollout, StepOut

        self.check(trial)
        exp = self.exp
        N, n, m, p, r = exp.N, exp.ctrl.n, exp.ctrl.m, exp.output.p, exp.r
        q = np.ascontiguousarray(trial.q, dtype=float)
        dq = np.ascontiguousarray(trial.dq, dtype=float)
        ddq = None if trial.ddq is None else np.ascontiguousarray(trial.ddq, dtype=float)
        fc = FeedbackController(exp, np.asarray(trial.u_ff, dtype=float))
        D = np.empty((N, m, m))
        ymod = np.empty((N, p, r + 1))
        zero = np.zeros(p)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for k in range(N):
                s = fc.step_out(k, q[k], dq[k], zero)
                D[k] = s.D
                a = ddq[k] if ddq is not None else np.zeros(n)
                ymod[k] = StepOut(
                    s.x_in, s.u, a, s.D, None, s.J, s.Jdv, s.y0
                ).y  # the core's [h(q), J q', J q'' + J' q']
        if ddq is None:
            ymod[:, :, 2] = np.nan
        dv = exp.cfg.divergence   # Assumption 1 along the measured states, as the core checks every trial
        check_decoupling(D, exp.t, dv.d_min, dv.d_cond_max, trial.source)
        y = ymod.copy()
        if trial.y is not None:
            given = np.asarray(trial.y, dtype=float)
            mask = ~np.isnan(given).all(axis=0)                                   # (p, r+1): this output's order given
            y[:, mask] = given[:, mask]
        law = exp.law
        u = np.ascontiguousarray(trial.u, dtype=float)
        u_ff = np.ascontiguousarray(trial.u_ff, dtype=float)
        err = exp.y_d[:, :, 0] - y[:, :, 0]
        return Rollout(t=exp.t.copy(), q=q, dq=dq, ddq=ddq if ddq is not None else np.full((N, n), np.nan), u=u,
                       u_ff=u_ff, u_fb=u - u_ff, y=y, y_d=exp.y_d, D=D,
                       e=MixedILCLaw.composite_error(law.ups_ff, exp.y_d, y),
                       e_fb=MixedILCLaw.composite_error(law.ups_fb, exp.y_d, y),
                       rms=float(np.sqrt(np.mean(err ** 2))), diverged=False)

    def law_input(self, trial: MeasuredTrial) -> np.ndarray:
        """The input (N, m) the law computes at the logged states: :class:`FeedbackController` with the logged
        feedforward ``u_ff`` along the trial (for ``previous_step`` with the logged y''_{k-1}, or J q''_{k-1} + J'
        q'_{k-1}
        from the logged accelerations). Compared with the logged ``u`` it shows whether the arm's loop applied law (4):
        equal to rounding for a noise-free simulated trial; measurement noise in a simulated trial entered the core's
        feedback through y (not through q), so there the two differ by the noise's effect."""
        self.check(trial)
        ctrl = self.controller(np.asarray(trial.u_ff, dtype=float))
        ctrl.reset()
        N, r = self.exp.N, self.exp.r
        y2 = None
        if trial.y is not None:
            g = np.asarray(trial.y, dtype=float)[:, :, r]
            y2 = None if np.isnan(g).all(axis=0).any() else g
        u = np.empty((N, self.exp.ctrl.m))
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for k in range(N):
                prev = {}
                if k and ctrl.needs_ddy:
                    prev = {"ddy_prev": y2[k - 1]} if y2 is not None else {"ddq_prev": np.asarray(trial.ddq)[k - 1]}
                u[k] = ctrl.compute_input(float(self.exp.t[k]), np.asarray(trial.q[k], dtype=float),
                                          np.asarray(trial.dq[k], dtype=float), **prev)
        return u

    # -------------------------------------------------------------- the update
    def next_feedforward(self, trial: MeasuredTrial, j: int = 0) -> np.ndarray:
        """w_{j+1} (N, m) after the measured trial j, through the experiment's learning seam
        :meth:`ilcrun.experiment.experiment.Experiment.next_feedforward`."""
        return self.update(self.rollout(trial), j, trial.source)

    def update(self, ro: Rollout, j: int = 0, source: str = "measured trial") -> np.ndarray:
        """w_{j+1} from the Rollout of a measured trial (:meth:`rollout`), through the experiment's learning seam."""
        self._check_rule()
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            w = np.asarray(self.exp.next_feedforward(ro, int(j)), dtype=float)
        if w.shape != (self.exp.N, self.exp.ctrl.m) or not np.all(np.isfinite(w)):
            bad = np.flatnonzero(~np.isfinite(w).all(axis=-1)) if w.ndim == 2 else [0]
            k = int(bad[0]) if len(bad) else 0
            raise TrialError(f"{source}: the learning update is not finite at t = {k * self.exp.dt:g} s "
                             "(D(x) of the controller's model singular at the measured state?)")
        return w

    def _check_rule(self) -> None:
        """A rule that needs rollouts a single measured trial cannot give (extra trials per update) is refused."""
        hit = next(((path, r) for path, r in _rules(self.exp.cfg.controller.model_dump()) if r in EXTRA_ROLLOUT_RULES),
                   None)
        if hit is not None:
            raise TrialError(f"{hit[0]} = {hit[1]}: estimates its gradient from extra rollouts per "
                             "update, which one measured trial does not give; run those rollouts on the arm and use a "
                             "rule that learns from one trial (paper, arimoto, ...)")

    def certify(self, trial: MeasuredTrial, ro: Rollout | None = None) -> Certificate:
        """The convergence certificate (:func:`ilcrun.analysis.certificate.certify`) linearised about the measured
        trial: the
        controller's model's trial map about the measured states and the applied feedforward, with the stability
        report at the final equilibrium, as ``ilcrun certify`` does about trial 0."""
        from ilcrun.analysis.certificate import certify
        from ilcrun.analysis.run import NUMERIC_ERRORS, numeric_problem
        from ilcrun.analysis.stability import analyze

        ro = self.rollout(trial) if ro is None else ro
        problems = []
        try:
            rep = analyze(self.exp, None)
        except IlcrunError as exc:
            rep, problems = None, [f"stability report: {exc}"]
        except NUMERIC_ERRORS as exc:
            rep, problems = None, [numeric_problem("stability report", exc)]
        try:
            return certify(self.exp, ro, np.asarray(trial.u_ff, dtype=float), rep, about=trial.source,
                           equilibrium_problem="; ".join(problems))
        except NUMERIC_ERRORS as exc:
            raise IlcrunError(numeric_problem("certificate", exc)) from None

    # -------------------------------------------------------------- files
    def write_feedforward(self, w: np.ndarray, path: str | Path) -> None:
        """``w`` as CSV text at ``path`` (overwrites; the CLI places it without clobbering)."""
        Path(path).write_text(feedforward_csv(self.exp.t, w, self.actuated))

    def read_feedforward(self, path: str | Path) -> np.ndarray:
        """A feedforward CSV written by :meth:`write_feedforward` (``ilcrun learn``), checked against the grid."""
        cols, data = _read_csv(Path(path))
        need = ["t"] + [f"u_ff_{a}" for a in self.actuated]
        for c in need:
            if c not in cols:
                raise TrialError(
                    f"{path}: column '{c}' is missing (a feedforward file has the columns {', '.join(need)})"
                )
        tr = MeasuredTrial(t=data[:, cols.index("t")], q=np.zeros((len(data), self.exp.ctrl.n)),
                           dq=np.zeros((len(data), self.exp.ctrl.n)), u=np.zeros((len(data), self.exp.ctrl.m)),
                           u_ff=data[:, [cols.index(c) for c in need[1:]]], ddq=np.zeros((len(data), self.exp.ctrl.n)),
                           source=str(path), fields={"t": "column 't'", "u_ff": "columns u_ff_*"})
        self.check(tr)
        return np.ascontiguousarray(tr.u_ff)


def _rules(d, prefix: str = "controller") -> list[tuple[str, str]]:
    """(field path, value) of every key named ``rule`` in the controller section (wherever a learning rule is
    selected)."""
    out: list[tuple[str, str]] = []
    if isinstance(d, dict):
        for k, v in d.items():
            if k == "rule" and isinstance(v, str):
                out.append((f"{prefix}.{k}", v))
            else:
                out += _rules(v, f"{prefix}.{k}")
    elif isinstance(d, list):
        for i, v in enumerate(d):
            out += _rules(v, f"{prefix}.{i}")
    return out


def feedforward_csv(t: np.ndarray, w: np.ndarray, actuated: Sequence[str]) -> str:
    """The CSV text of a feedforward: ``t`` then ``u_ff_<joint>`` per actuated joint, every number in ``repr`` (the
    shortest text that reads back as the same double)."""
    lines = [",".join(["t"] + [f"u_ff_{a}" for a in actuated])]
    for tk, row in zip(np.asarray(t, dtype=float), np.asarray(w, dtype=float)):
        lines.append(",".join([repr(float(tk))] + [repr(float(x)) for x in row]))
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------------ readers
def _check_finite(src: str, name: str, a: np.ndarray, t: np.ndarray) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        k, i = (int(x[0]) for x in np.nonzero(bad))
        at = f"t = {float(t[k])!r} s" if np.isfinite(t[k]) else "its time is not finite either"
        raise TrialError(
            f"{src}: {name}: value {float(a[k, i])!r} at sample {k} ({at}); every value must be a finite number"
        )


def _read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    """(header, data) of a CSV: '#' lines are comments, the first other line names the columns, then one row of
    numbers per sample (commas; spaces around values allowed)."""
    import os
    import stat

    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise TrialError(f"{path}: file not found") from None
    except OSError as exc:
        raise TrialError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise TrialError(f"{path}: not a regular file")
    if st.st_size > MAX_CSV_BYTES:
        raise TrialError(f"{path}: {st.st_size} bytes; at most {MAX_CSV_BYTES} are read")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise TrialError(f"{path}: not a text file (byte {exc.start} is not UTF-8)") from None
    except OSError as exc:
        raise TrialError(f"{path}: cannot read ({exc.strerror or exc})") from None
    header, rows, lines = None, [], []
    text = text.removeprefix("\ufeff")   # a byte-order mark written by spreadsheet programs
    for ln, raw in enumerate(text.splitlines(), 1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        cells = [c.strip() for c in s.split(",")]
        if header is None:
            header = cells
            seen = set()
            for c in header:
                if not c:
                    raise TrialError(f"{path}: line {ln}: an empty column name in the header")
                if c in seen:
                    raise TrialError(f"{path}: line {ln}: column '{c}' appears twice in the header")
                seen.add(c)
            continue
        if len(cells) != len(header):
            raise TrialError(f"{path}: line {ln}: {len(cells)} values; the header has {len(header)} columns")
        vals = []
        for c, name in zip(cells, header):
            try:
                vals.append(float(c))
            except ValueError:
                raise TrialError(f"{path}: line {ln}: column '{name}': '{c[:40]}' is not a number") from None
        rows.append(vals)
        lines.append(ln)
    if header is None:
        raise TrialError(f"{path}: no header line (the first line that is not a '#' comment names the columns)")
    if not rows:
        raise TrialError(f"{path}: no data rows after the header")
    data = np.array(rows, dtype=float)
    for i, name in enumerate(header):   # NaN or inf spelled out: named with its line
        bad = np.flatnonzero(~np.isfinite(data[:, i]))
        if bad.size:
            raise TrialError(
                f"{path}: line {lines[bad[0]]}: column '{name}': value {float(data[bad[0], i])!r}; every value "
                "must be a finite number"
            )
    return header, data


def read_trial_csv(path: str | Path, learner: Learner) -> MeasuredTrial:
    """A measured trial from a CSV (columns of :func:`csv_columns`): every required column, no unknown one."""
    path = Path(path)
    exp = learner.exp
    cols, data = _read_csv(path)
    spec = csv_columns(exp)
    known = set(spec["required"]) | set(spec["optional"])
    joints, act = exp.ctrl.joint_names, exp.ctrl.actuated
    for c in cols:
        if c in known:
            continue
        for pre, names, what in (
            ("u_ff_", act, "an actuated joint"),
            ("ddq_", joints, "a joint"),
            ("dq_", joints, "a joint"),
            ("q_", joints, "a joint"),
            ("u_", act, "an actuated joint"),
        ):
            if c.startswith(pre):
                name = c[len(pre):]
                extra = " (a passive joint has no input)" if what == "an actuated joint" and name in joints else ""
                raise TrialError(f"{path}: column '{c}': '{name}' is not {what} of the URDF{extra} (its "
                                 f"{what.split(' ', 1)[1]}s: {', '.join(names)})")
        raise TrialError(f"{path}: column '{c}' is not a column of a measured trial (required: "
                         f"{', '.join(spec['required'])}; optional: {', '.join(spec['optional'])})")
    for c in spec["required"]:
        if c not in cols:
            raise TrialError(f"{path}: column '{c}' [{spec['units'][c]}] is missing (required: "
                             f"{', '.join(spec['required'])})")

    def block(names: list[str], optional: bool, label: str):
        have = [nm in cols for nm in names]
        if optional and not any(have):
            return None
        if not all(have):
            miss = names[have.index(False)]
            raise TrialError(f"{path}: column '{miss}' is missing: {label} are given for all or none of "
                             f"{', '.join(names)}")
        return data[:, [cols.index(nm) for nm in names]]

    p = exp.output.p
    y = None
    ys = [block([f"{pre}y_{i}" for i in range(p)], True, f"{pre}y columns") for pre in ("", "d", "dd")]
    if any(b is not None for b in ys):
        y = np.full((len(data), p, exp.r + 1), np.nan)
        for i, b in enumerate(ys):
            if b is not None:
                y[:, :, i] = b
    fields = {"t": "column 't'", "q": "columns q_*", "dq": "columns dq_*", "ddq": "columns ddq_*", "u": "columns u_*",
              "u_ff": "columns u_ff_*", "y": "columns y_*", "y0": "columns y_*", "y1": "columns dy_*",
              "y2": "columns ddy_*"}
    return MeasuredTrial(t=data[:, cols.index("t")], q=block([f"q_{j}" for j in joints], False, "positions"),
                         dq=block([f"dq_{j}" for j in joints], False, "velocities"),
                         ddq=block([f"ddq_{j}" for j in joints], True, "accelerations"),
                         u=block([f"u_{a}" for a in act], False, "inputs"),
                         u_ff=block([f"u_ff_{a}" for a in act], False, "feedforward inputs"),
                         y=y, source=str(path), fields=fields)


def write_trial_csv(path: str | Path, ro, joints: Sequence[str], actuated: Sequence[str], with_y: bool = True) -> None:
    """A rollout as a measured-trial CSV (for tests and examples: what a lab would log)."""
    head = ["t"] + [f"q_{j}" for j in joints] + [f"dq_{j}" for j in joints] + [f"ddq_{j}" for j in joints] + \
        [f"u_{a}" for a in actuated] + [f"u_ff_{a}" for a in actuated]
    y = None
    if with_y:
        y = ro.y if getattr(ro, "noise", None) is None else ro.y + ro.noise
        p = y.shape[1]
        head += [f"{pre}y_{i}" for pre in ("", "d", "dd") for i in range(p)]
    lines = [",".join(head)]
    for k in range(len(ro.t)):
        vals = [ro.t[k], *ro.q[k], *ro.dq[k], *ro.ddq[k], *ro.u[k], *ro.u_ff[k]]
        if y is not None:
            vals += [*y[k, :, 0], *y[k, :, 1], *y[k, :, 2]]
        lines.append(",".join(repr(float(v)) for v in vals))
    Path(path).write_text("\n".join(lines) + "\n")


def read_trial_run(path: str | Path, trial: int | None = None) -> tuple[MeasuredTrial, int]:
    """Trial ``trial`` of a run file as a measured trial (see :meth:`MeasuredTrial.from_run`)."""
    from ilcrun.results.check import DamagedFileError, check_run_file
    from ilcrun.results.readers import open_h5, read_rollout_data, root_kind

    path = Path(path)
    if not path.is_file():
        raise TrialError(f"{path}: file not found" if not path.exists() else f"{path}: not a regular file")
    try:
        f = open_h5(path)
    except OSError as exc:
        raise TrialError(f"{path}: not a readable HDF5 file ({' '.join(str(exc).split())[:160]})") from None
    with f:
        kind = root_kind(f)
        if kind != "run":
            what = f"a {kind} file" if isinstance(kind, str) and kind else "not a file written by ilcrun run"
            raise TrialError(f"{path}: {what}; learn needs the result file of one `ilcrun run` (root attr kind = run) "
                             "or a CSV of measured signals")
        try:
            check_run_file(f, str(path))
        except DamagedFileError as exc:
            raise TrialError(str(exc)) from None
        its = sorted(f["iterations"].keys()) if "iterations" in f else []
        if not its:
            raise TrialError(f"{path}: no learning trial in the file (/iterations is empty)")
        if trial is None:
            trial = len(its) - 1
        if not 0 <= trial < len(its):
            raise TrialError(f"{path}: --trial {trial}: out of range; the file has learning trials 0 .. {len(its) - 1}")
        g = f["iterations"][its[trial]]
        if bool(g.attrs.get("diverged", False)):
            raise TrialError(f"{path}: trial {trial} diverged at t = {float(g.attrs['diverged_at']):.3f} s "
                             f"({g.attrs.get('reason', '')}); a diverged trial has no next feedforward")
        ro = read_rollout_data(g, trial, keys=("t", "q", "dq", "ddq", "u", "u_ff", "y", "noise"))
    arr, noise = ro.arrays, ro.noise
    y = arr["y"] if noise is None else arr["y"] + noise
    return MeasuredTrial(t=arr["t"], q=arr["q"], dq=arr["dq"], ddq=arr["ddq"], u=arr["u"], u_ff=arr["u_ff"], y=y,
                         source=f"{path}:/iterations/{its[trial]}"), trial


def run_config_differences(path: str | Path, exp) -> list[str]:
    """Fields of the run file's /config_resolved that differ from the experiment's (robot.urdf and output_path,
    which name files, are not compared)."""
    from ilcrun.experiment.replay import json_paths
    from ilcrun.results.readers import open_h5

    try:
        with open_h5(path) as f:
            stored = json.loads(f["config_resolved"][()])
    except Exception:  # noqa: BLE001 - checked by read_trial_run already; nothing to compare
        return []
    mine = json.loads(exp.loaded.resolved_json())
    for d in (stored, mine):
        d.get("robot", {}).pop("urdf", None)
        d.pop("output_path", None)
    return json_paths(stored, mine)
