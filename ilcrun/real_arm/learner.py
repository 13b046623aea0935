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

from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from ilcrun.errors import IlcrunError
from ilcrun.real_arm.controller import FeedbackController
from ilcrun.real_arm.trial import T_TOL, MeasuredTrial, TrialError, check_finite, feedforward_csv, read_csv

if TYPE_CHECKING:
    from ilcrun.analysis.certificate import Certificate
    from ilcrun.loop.rollout import Rollout

#: learning rules whose update needs rollouts beyond the one trial measured (refused by Learner.next_feedforward)
EXTRA_ROLLOUT_RULES = ("model_free",)
#: a logged output column that departs from the output map at the logged states (h(q), J q', J q'' + J' q') by more
#: than this fraction of the map's range over the trial is more than measurement noise: the logged-input check names
#: it (its deviation widens the check's threshold, and the update learns from it)
NOISE_PLAUSIBLE = 0.1
_OUTPUT_COLUMNS = ("y", "dy", "ddy")
_OUTPUT_MAPS = ("h(q)", "J q'", "J q'' + J' q'")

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
        """w_0 (N, m): the config's u0 (a constant or the quasi-static input; projected onto the basis when
        ``controller.learning.basis`` is configured)."""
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
        check_finite(src, nm("t"), t[:, None], t)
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
            check_finite(src, nm(key), a, t)
        dv = exp.cfg.divergence
        for key, bound, name in (("q", float(dv.q_max), "divergence.q_max"),
                                 ("dq", float(dv.dq_max), "divergence.dq_max")):
            a = np.asarray(getattr(trial, key), dtype=float)
            over = np.argwhere(np.abs(a) > bound)
            if over.size:
                k, i = (int(x) for x in over[0])
                raise TrialError(f"{src}: {nm(key)}: |{key}| = {abs(float(a[k, i])):.6g} of joint "
                                 f"{exp.ctrl.joint_names[i]} at sample {k} (t = {float(t[k])!r} s), beyond {name} = "
                                 f"{bound:g}: the trial diverged there (or the log is damaged); no update is learned "
                                 "from it")
        if trial.y is not None:
            y = np.asarray(trial.y, dtype=float)
            if y.shape != (N, p, exp.r + 1):
                raise TrialError(f"{src}: {nm('y')}: shape {list(y.shape)}; needs ({N}, {p}, {exp.r + 1}) "
                                 "(samples x outputs x [y, y', y''])")
            for i in range(exp.r + 1):
                blk = y[:, :, i]
                given = ~np.isnan(blk).all(axis=0)
                if given.any():
                    check_finite(src, nm(f"y{i}"), blk[:, given], t)
        missing_y2 = trial.y is None or np.isnan(np.asarray(trial.y, dtype=float)[:, :, exp.r]).all(axis=0).any()
        if trial.ddq is None and missing_y2:
            raise TrialError(f"{src}: needs the accelerations ddq (or the output's second derivative ddy): the law's "
                             f"composite errors (5) weigh y'' (Ups_{exp.r} is invertible)")

    def rollout(self, trial: MeasuredTrial) -> Rollout:
        """The :class:`ilcrun.loop.rollout.Rollout` of a measured trial, as the core records a simulated one:
        D(x_k) of
        the controller's model from the core's step at each measured state, y from the output map where not measured,
        the composite errors (5) ``e`` (Ups_ff) and ``e_fb`` (Ups_fb) from the measured outputs."""
        from ilcrun.law.feedback import law_uses_D_inverse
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
        if law_uses_D_inverse(exp.law):  # a law without D^-1 (pd / state feedback, rules) meets D = 0 unharmed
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

    def law_input(self, trial: MeasuredTrial, logged_outputs: bool = False) -> np.ndarray:
        """The input (N, m) the law computes at the logged states: :class:`FeedbackController` with the logged
        feedforward ``u_ff`` along the trial (for ``previous_step`` with the logged y''_{k-1}, or J q''_{k-1} + J'
        q'_{k-1}
        from the logged accelerations). Compared with the logged ``u`` it shows whether the arm's loop applied law (4):
        equal to rounding for a noise-free simulated trial; measurement noise in a simulated trial entered the core's
        feedback through y (not through q), so there the two differ by the noise's effect. With ``logged_outputs`` the
        feedback sees the logged outputs y, y' (where the trial gives them) instead of h(q), J q', as the core's
        feedback sees y + noise: their difference from the input at h(q), J q' is what the logged outputs' deviation
        from the output map (measurement noise) does to the input (:meth:`logged_input_check`)."""
        self.check(trial)
        ctrl = self.controller(np.asarray(trial.u_ff, dtype=float))
        ctrl.reset()
        N, r = self.exp.N, self.exp.r
        if logged_outputs and trial.y is not None:
            dev = self.output_deviation(trial)
            ctrl._c = [np.ascontiguousarray(row) for row in ctrl.loop.reference_terms(0, dev)]
        y2 = None
        if trial.y is not None:
            g = np.asarray(trial.y, dtype=float)[:, :, r]
            y2 = None if np.isnan(g).all(axis=0).any() else g
            if logged_outputs and trial.ddq is not None:
                y2 = None   # y''_{k-1} of the output map; the logged y'' deviation is in the reference terms
        u = np.empty((N, self.exp.ctrl.m))
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for k in range(N):
                prev = {}
                if k and ctrl.needs_ddy:
                    prev = {"ddy_prev": y2[k - 1]} if y2 is not None else {"ddq_prev": np.asarray(trial.ddq)[k - 1]}
                u[k] = ctrl.input_at(float(self.exp.t[k]), np.asarray(trial.q[k], dtype=float),
                                     np.asarray(trial.dq[k], dtype=float), checked=False, **prev)
        return u

    def output_deviation(self, trial: MeasuredTrial) -> np.ndarray:
        """(N, p, r+1): the logged outputs y, y', y'' minus h(q), J q', J q'' + J' q' of the controller's model at the
        logged states (0 where not logged; y'' only with logged accelerations q'')."""
        exp = self.exp
        N, p, r = exp.N, exp.output.p, exp.r
        dev = np.zeros((N, p, r + 1))
        if trial.y is None:
            return dev
        given = np.asarray(trial.y, dtype=float)
        q, dq = np.asarray(trial.q, dtype=float), np.asarray(trial.dq, dtype=float)
        ddq = None if trial.ddq is None else np.asarray(trial.ddq, dtype=float)
        for k in range(N):
            y0, J, Jdv = exp.output.evaluate(exp.ctrl, q[k], dq[k])
            dev[k, :, 0] = given[k, :, 0] - y0
            if r >= 2:
                dev[k, :, 1] = given[k, :, 1] - J @ dq[k]
            if ddq is not None:
                dev[k, :, r] = given[k, :, r] - (J @ ddq[k] + Jdv)
        return np.where(np.isnan(dev), 0.0, dev)

    def logged_input_check(self, trial: MeasuredTrial) -> dict:
        """How far the logged input ``u`` is from the law's input (4) at the logged states, and when that matters.

        ``difference``: ``max |u_law - u|`` with the law's feedback at h(q), J q' (:meth:`law_input`); ``u_max``:
        ``max |u|``;
        ``noise_effect``: ``max |u_law(logged y, y') - u_law(h(q), J q')|``, what the logged outputs' deviation from the
        output map (measurement noise, sensor offsets) moves the input by; ``rounding``: ``1e-9 max(1, max |u|)``;
        ``threshold`` = noise_effect + rounding. A difference above the threshold means the arm's loop did not apply
        law (4) with this config (other gains, dt, controller model, saturation or delays), and the learning update,
        which uses the logged u, then learns from a different law; ``matters`` says so. ``implausible``: the logged
        output columns too far from the output map to be measurement noise (:meth:`implausible_outputs`): the noise
        effect counts their deviation too, so the threshold can hide a loop that did not apply law (4), and the
        update learns from them (a damaged column, or a model whose output map is far from the arm's)."""
        u = np.asarray(trial.u, dtype=float)
        at_q = self.law_input(trial)
        diff = float(np.max(np.abs(at_q - u)))
        u_max = float(np.max(np.abs(u)))
        noise = 0.0
        if trial.y is not None:
            noise = float(np.max(np.abs(self.law_input(trial, logged_outputs=True) - at_q)))
        rounding = 1e-9 * max(1.0, u_max)
        k, i = np.unravel_index(int(np.argmax(np.abs(at_q - u))), u.shape)
        return {"difference": diff, "u_max": u_max, "noise_effect": noise, "rounding": rounding,
                "threshold": noise + rounding, "matters": bool(diff > noise + rounding), "at": float(self.exp.t[k]),
                "joint": self.actuated[int(i)],
                "implausible": self.implausible_outputs(trial) if trial.y is not None else []}

    def implausible_outputs(self, trial: MeasuredTrial) -> list[dict]:
        """The logged output columns that depart from the output map at the logged states (:meth:`output_deviation`)
        by more than :data:`NOISE_PLAUSIBLE` of the map's range over the trial (at least 1e-9 of its largest
        magnitude), e.g. a ``ddy_0`` column that is not y'' of the logged accelerations: more than measurement noise.
        Each as {"column", "deviation" (the largest), "range", "map", "order"}."""
        dev = self.output_deviation(trial)
        given = np.asarray(trial.y, dtype=float)
        out = []
        for order in range(dev.shape[2]):
            for c in range(dev.shape[1]):
                d = dev[:, c, order]
                if not np.any(d):
                    continue
                model = given[:, c, order] - d
                model = model[np.isfinite(model)]
                rng = float(np.ptp(model)) if model.size else 0.0
                big = float(np.max(np.abs(d)))
                scale = max(rng, 1e-9 * max(1.0, float(np.max(np.abs(model), initial=0.0))))
                if big > NOISE_PLAUSIBLE * scale:
                    name = _OUTPUT_COLUMNS[min(order, 2)]
                    out.append({"column": f"{name}_{c}", "deviation": big, "range": rng,
                                "map": _OUTPUT_MAPS[min(order, 2)], "order": order})
        return out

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
            rep = analyze(self.exp.problem, None)
        except IlcrunError as exc:
            rep, problems = None, [f"stability report: {exc}"]
        except NUMERIC_ERRORS as exc:
            rep, problems = None, [numeric_problem("stability report", exc)]
        try:
            return certify(self.exp.problem, ro, np.asarray(trial.u_ff, dtype=float), rep, about=trial.source,
                           equilibrium_problem="; ".join(problems), rule=self.exp.rule)
        except NUMERIC_ERRORS as exc:  # a verdict about this trial (exit 1), not bad input
            from ilcrun.analysis.certificate import not_computable

            return not_computable(self.exp.problem, ro, trial.source, " ".join(f"{type(exc).__name__}: {exc}".split()))

    # -------------------------------------------------------------- files
    def write_feedforward(self, w: np.ndarray, path: str | Path) -> None:
        """``w`` as CSV text at ``path`` (overwrites; the CLI places it without clobbering)."""
        Path(path).write_text(feedforward_csv(self.exp.t, w, self.actuated))

    def read_feedforward(self, path: str | Path) -> np.ndarray:
        """A feedforward CSV written by :meth:`write_feedforward` (``ilcrun learn``), checked against the grid."""
        cols, data = read_csv(Path(path))
        need = ["t"] + [f"u_ff_{a}" for a in self.actuated]
        from ilcrun.reference.csv_text import kind_hint

        for c in cols:
            if c not in need:
                raise TrialError(f"{path}: column '{c}' is not a column of a feedforward file (its columns: "
                                 f"{', '.join(need)}){kind_hint(cols, 'feedforward')}")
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
