"""An ILC experiment: config -> (plant, controller model, output, law, reference) -> iterations.

Iteration j = 0 .. J-1 applies ``u_j = w_j + u_fb`` (law (4), see :mod:`ilcrun.law.mixed`) from
``x_j(0) = x0``; ``w_0 = u0``; after trial j the feedforward of the next trial is
``w_{j+1} = u_j + Lff_j e_j``. The evaluation rollout, when configured, replays the
feedforward of the last learning iteration (``w_{J-1}``) with the feedback active and
with the disturbances marked ``apply: evaluation`` or ``every``; it is therefore the last
learning trial seen again under disturbance.

The controller's model ``ctrl`` is the config's robot; the simulated ``plant`` is the same object
unless ``plant:`` configures a model error (then the controller keeps computing D(x), L_f^i h, the
gains, the kappa rule and the quasi-static guess from ``ctrl`` only).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np

from ilcrun.config import LoadedConfig, ReferenceConfig, controller_gains, error_source
from ilcrun.errors import ConfigError, IlcrunError
from ilcrun.law.mixed import MixedILCLaw
from ilcrun.loop.closed_loop import (
    ClosedLoop,
    Disturbance,
    Lane,
    Rollout,
    check_decoupling,
    displacement_samples,
    run_trials,
)
from ilcrun.model.arm import ArmModel
from ilcrun.model.outputs import make_output
from ilcrun.reference.base import build_reference
from ilcrun.reference.min_jerk import min_jerk


def _broadcast(values: list[float], size: int, field_name: str) -> np.ndarray:
    if len(values) == 1:
        return np.full(size, float(values[0]))
    if len(values) != size:
        raise ConfigError(f"{field_name} = {values}: needs {size} values (or one for all)")
    return np.asarray(values, dtype=float)


@dataclass
class ExperimentResult:
    iterations: list[Rollout] = field(default_factory=list)
    evaluation: Rollout | None = None
    status: str = "complete"           # complete | diverged | incomplete
    message: str = ""
    extra_rollouts: list[int] = field(default_factory=list)  # per learning iteration: extra rollouts of its update
    u_lim: np.ndarray | None = None    # robot.effort_limits per input (None: no limits)

    @property
    def rms(self) -> np.ndarray:
        return np.array([r.rms for r in self.iterations])


_QUASI_STATIC: dict[tuple, np.ndarray] = {}  # quasi-static guesses of this process (at most 64, oldest dropped)


class Experiment:
    """Everything needed to run the iterations, built once from a validated config."""

    _loop: ClosedLoop   # built on first use by closed_loop()
    _mloop: ClosedLoop  # and by model_loop()

    def __init__(self, loaded: LoadedConfig):
        try:
            try:
                self._build(loaded)
            except (np.linalg.LinAlgError, FloatingPointError, OverflowError, ZeroDivisionError) as exc:
                # finite but extreme numbers (the kappa rule's or the quasi-static guess's linear algebra overflows)
                why = " ".join(f"{exc.__class__.__name__}: {exc}".split())
                raise ConfigError(
                    f"the experiment cannot be built, its linear algebra fails ({why[:200]}): the model's "
                    "or the law's numbers are too extreme (stiffness, damping, armature, output.C, gains, "
                    "reference)"
                ) from None
        except IlcrunError as exc:  # one line naming the config file (load_config sets loaded.source), same type
            if exc.args:
                msg = " ".join(str(exc.args[0]).split())  # e.g. a solver's message with line breaks
                src = error_source(loaded, msg)
                if src and not msg.startswith(getattr(loaded, "source", None) or src):
                    msg = f"{src}: {msg}"
                exc.args = (msg,) + exc.args[1:]
            raise

    def _build(self, loaded: LoadedConfig) -> None:
        cfg = loaded.config
        self.loaded = loaded
        self.cfg = cfg
        self.ctrl = ArmModel.from_config(cfg.robot, loaded.base_dir)  # the controller's (nominal) model
        self.plant = self.ctrl if cfg.plant is None else self.perturbed_plant(self.ctrl, cfg.plant)
        n, m = self.plant.n, self.plant.m
        self.output = make_output(cfg.output, self.ctrl, _broadcast(cfg.q0, n, "q0"))
        self.r = self.output.relative_degree
        ups_fb, ups_ff = controller_gains(cfg.controller, m, self.r)  # the gains as written -> (r+1, m, m)
        self.law = MixedILCLaw.from_config(cfg.controller, ups_fb, ups_ff, cfg.dt)
        self.u_lim = self._effort_limits()
        from ilcrun.rules.base import Rule

        self.rule = Rule.from_config(cfg, m, self.u_lim)
        p = self.output.p
        self.dt = cfg.dt
        self.N = cfg.n_steps + 1
        self.t = np.arange(self.N) * self.dt
        # min_jerk, periodic or file (ilcrun.reference.base); an extreme tf or yf overflows: _check_scales says so
        self.reference = build_reference(cfg.reference, self.t, p, self.r, loaded.base_dir, cfg.horizon, self.dt)
        self.y_d = self.reference.y_d
        self.u0 = None if cfg.u0 == "quasi_static" else _broadcast(cfg.u0, m, "u0")
        self.q0 = _broadcast(cfg.q0, n, "q0")
        self._check_scales()
        self.kappa_table = None
        if cfg.controller.gain_rule == "kappa" and cfg.controller.feedback.enabled:  # no feedback: nothing to choose
            from ilcrun.analysis.stability import kappa_rule

            scale, _, self.kappa_table = kappa_rule(self)
            self.law = self.law.with_feedback_scale(scale)
        self._dist = []
        for i, d in enumerate(cfg.disturbances):
            idx = []
            for name in d.joints:
                if name not in self.plant.joint_names:
                    raise ConfigError(
                        f"disturbances.{i}.joints: '{name}' is not a joint of the URDF (its joints: "
                        f"{self.plant.joint_names})"
                    )
                idx.append(self.plant.joint_names.index(name))
            delta = _broadcast(d.delta, len(idx), f"disturbances.{i}.delta")
            k0 = int(round(d.t / self.dt))
            k1 = int(round((d.t + d.duration) / self.dt)) if d.kind == "torque" else None
            if d.kind == "torque" and k1 is not None and k1 <= k0:  # k1 is set for a torque pulse
                raise ConfigError(
                    f"disturbances.{i}.duration = {d.duration:g}: a torque pulse must last at least one step dt = "
                    f"{self.dt:g}"
                )
            self._dist.append((d, Disturbance(k=k0, idx=np.array(idx), delta=delta, kind=d.kind, k_end=k1)))

    def _effort_limits(self) -> np.ndarray | None:
        """robot.effort_limits as one limit [N m] per input (None: no limits): the configured numbers, or the URDF's
        ``<limit effort>`` of each actuated joint (Pinocchio's ``model.effortLimit``) with ``urdf``."""
        el = self.cfg.robot.effort_limits
        m = self.plant.m
        if el is None:
            return None
        if el == "urdf":
            lim = np.asarray(self.plant.model.effortLimit, dtype=float)[self.plant.actuated_idx]
            for name, v in zip(self.plant.actuated, lim):
                if not (np.isfinite(v) and v > 0):
                    raise ConfigError(f"robot.effort_limits = 'urdf': actuated joint '{name}' has no usable <limit "
                                      f"effort> in the URDF (effort = {v:g}); give the limits as numbers")
            return lim
        lim = _broadcast(el, m, "robot.effort_limits")
        bad = np.flatnonzero(~(lim > 0))
        if bad.size:
            raise ConfigError(
                f"robot.effort_limits = {list(el)}: limit {bad[0]} is {lim[bad[0]]:g}; every limit must be "
                f"> 0 [N m] (|u_i| <= limit_i)"
            )
        return lim

    def _check_scales(self) -> None:
        """Finite but extreme numbers caught where they first matter, before any trial: the reference and its
        derivatives representable, x(0) inside the divergence bounds, D(x0) = J M^-1 S of a representable size."""
        from ilcrun.model.arm import NUMERIC_BOUND

        cfg = self.cfg
        with np.errstate(all="ignore"):
            if not np.all(np.isfinite(self.y_d)) or np.max(np.abs(self.y_d)) > NUMERIC_BOUND:
                k = int(
                    np.argmax(
                        [
                            not np.all(np.isfinite(self.y_d[..., i]))
                            or np.max(np.abs(self.y_d[..., i])) > NUMERIC_BOUND
                            for i in range(self.y_d.shape[-1])
                        ]
                    )
                )
                if cfg.reference.kind == "min_jerk":
                    assert isinstance(cfg.reference, ReferenceConfig)  # the kind tag selects the member
                    raise ConfigError(
                        f"reference: the minimum-jerk reference from y0 = {list(cfg.reference.y0)} to yf = "
                        f"{list(cfg.reference.yf)} in tf = {cfg.reference.tf:g} s has a derivative of order {k} "
                        f"beyond {NUMERIC_BOUND:.0e} (not representable); use a longer tf or a nearer yf"
                    )
                raise ConfigError(f"reference: the {cfg.reference.kind} reference has a derivative of order {k} beyond "
                                  f"{NUMERIC_BOUND:.0e} (not representable); use a longer period or smaller values")
            bad = np.flatnonzero(np.abs(self.q0) > cfg.divergence.q_max)
            if bad.size:
                raise ConfigError(f"q0 = {self.q0.tolist()}: |q0| of joint '{self.plant.joint_names[bad[0]]}' exceeds "
                                  f"divergence.q_max = {cfg.divergence.q_max:g}: every trial would diverge at t = 0")
            for mdl in (self.ctrl,) if self.plant is self.ctrl else (self.ctrl, self.plant):
                _, J, _ = self.output.evaluate(mdl, self.q0, np.zeros(n := mdl.n))
                D = np.asarray(J, float) @ np.linalg.solve(mdl.mass_matrix(self.q0), mdl.S)
                worst = float(np.max(np.abs(D))) if np.all(np.isfinite(D)) else float("inf")
                if not worst <= NUMERIC_BOUND:
                    field = "output.C" if self.output.linear else "output"
                    raise ConfigError(
                        f"{field}: D(x0) = J M^-1 S at q0 reaches {worst:.3g} (at most {NUMERIC_BOUND:.0e}): the "
                        "output's scale is not representable in the law's D^-1"
                    )
                del n

    # ------------------------------------------------------------------
    def disturbances_for(self, j: int | None) -> list[Disturbance]:
        """Disturbances of learning iteration j, or of the evaluation rollout (j = None)."""
        out = []
        for d, dist in self._dist:
            if (
                d.apply == "every"
                or (j is None and d.apply == "evaluation")
                or (j is not None and d.apply == "iterations" and j in d.iterations)
            ):
                out.append(dist)
        return out

    @staticmethod
    def perturbed_plant(nominal: ArmModel, pc) -> ArmModel:
        """The plant of a model-error study: nominal parameters times ``plant.scale`` times ``1 + U(-random, random)``.

        The random factors are drawn in the order mass, inertia, com, stiffness, damping (n each) from
        ``numpy.random.default_rng(plant.seed)``.
        """
        n = nominal.n
        rng = np.random.default_rng(pc.seed)
        factors = {}
        for name in ("mass", "inertia", "com", "stiffness", "damping"):
            base = _broadcast(getattr(pc.scale, name), n, f"plant.scale.{name}")
            factors[name] = base * (1.0 + rng.uniform(-pc.random, pc.random, n)) if pc.random > 0 else base
        return nominal.scaled(**factors)

    def noise_for(self, j: int | None) -> np.ndarray | None:
        """Measurement noise of trial j (stream (seed, j + 1)) or of the evaluation rollout (stream (seed, 0))."""
        nc = self.cfg.noise
        if nc is None or not any(nc.std):
            return None
        rng = np.random.default_rng([nc.seed, 0 if j is None else j + 1])
        return rng.standard_normal((self.N, self.output.p, self.r + 1)) * np.asarray(nc.std)[None, None, :]

    def probe_noise(self, j: int, k: int) -> np.ndarray | None:
        """Measurement noise of extra rollout k (0, 1, ...) after learning trial j: stream (seed, j + 1, k + 1)."""
        nc = self.cfg.noise
        if nc is None or not any(nc.std):
            return None
        rng = np.random.default_rng([nc.seed, j + 1, k + 1])
        return rng.standard_normal((self.N, self.output.p, self.r + 1)) * np.asarray(nc.std)[None, None, :]

    def simulate(self, w: np.ndarray, disturbances: list[Disturbance], where: str,
                 noise_of: int | Literal["evaluation"] | None = None, check: bool = True,
                 noise: np.ndarray | None = None) -> Rollout:
        """One rollout through the closed-loop core. ``noise_of``: whose measurement noise the law sees (trial j's
        stream, ``"evaluation"``'s, or None: no noise), unless ``noise`` gives it. With ``check`` a decoupling failure
        raises :class:`RelativeDegreeError`."""
        if noise is None and noise_of is not None:
            noise = self.noise_for(None if noise_of == "evaluation" else int(noise_of))
        ro = self.closed_loop().trial([w], [disturbances], [noise])[0]
        if check:
            dv = self.cfg.divergence
            check_decoupling(ro.D, ro.t, dv.d_min, dv.d_cond_max, where, displacement_samples(disturbances))
        return ro

    def closed_loop(self) -> ClosedLoop:
        """The one-lane closed loop of this experiment (built once)."""
        if getattr(self, "_loop", None) is None or self._loop.lanes[0].law is not self.law:
            self._loop = ClosedLoop([Lane.of(self)])
        return self._loop

    def model_loop(self) -> ClosedLoop:
        """The one-lane closed loop with the controller's model as the plant: what the model-based rules of
        :mod:`ilcrun.rules.base` linearise. Its Jacobians are the compiled step's exact ones whenever that step
        passes its
        check against Pinocchio, whatever ``simulation.backend`` chose for the trials (central differences of the
        Pinocchio step only where it does not), so that a learned update is the same on both backends: a difference
        step straddling a saturation limit, where the constrained rule puts the input, would give a slope of 1/2."""
        if getattr(self, "_mloop", None) is None or self._mloop.lanes[0].law is not self.law:
            asked = self.cfg.simulation.backend
            self._mloop = ClosedLoop([Lane.of(self, model=True)], backend="casadi" if asked == "casadi" else "auto")
        return self._mloop

    @property
    def backend(self) -> str:
        """The backend its trials run on (``casadi`` or ``pinocchio``; ``simulation.backend`` resolved)."""
        return self.closed_loop().backend

    def initial_feedforward(self) -> np.ndarray:
        """w_0: the configured constant, or the quasi-static input (see :meth:`quasi_static_input`), computed once per
        process for each distinct controller model, output map, reference and grid (the points of a gain sweep share
        it)."""
        if self.u0 is None:
            if not hasattr(self, "_u_qs"):
                key = self._quasi_static_key()
                if key not in _QUASI_STATIC:
                    if len(_QUASI_STATIC) >= 64:
                        _QUASI_STATIC.pop(next(iter(_QUASI_STATIC)))
                    qs = self.quasi_static_input()
                    qs.setflags(write=False)  # shared between experiments: never changed in place
                    _QUASI_STATIC[key] = qs
                self._u_qs = _QUASI_STATIC[key]
            return self._u_qs.copy()
        return np.tile(self.u0, (self.N, 1))

    def _quasi_static_key(self) -> tuple:
        """Everything the quasi-static input depends on: the controller's Pinocchio model, its springs and rest angles,
        the output map (a frame angle is measured from the orientation at q0), q0, the reference and the grid."""
        from ilcrun.loop.closed_loop import dynamics_key

        c = self.ctrl
        return (dynamics_key(c), c.K.tobytes(), c.q_rest.tobytes(), repr(self.output.describe()), self.q0.tobytes(),
                self.cfg.reference.model_dump_json(), hashlib.sha256(self.y_d.tobytes()).hexdigest(), float(self.dt),
                int(self.N))

    def quasi_static_input(self, points: int = 401) -> np.ndarray:
        """u_qs(t): the static input holding the controller's model at y_d(t).

        At ``points`` instants spread over [0, tf] (and at tf for the hold) solve
        ``C q = y_d(t)``, passive rows of ``G(q) + K (q - q_rest) = 0`` by continuation from q0
        (:func:`ilcrun.analysis.stability.find_equilibrium`), take ``u = [G(q) + K (q - q_rest)]_actuated``, and
        interpolate linearly in time (held at the final value after tf).

        Other references: the instants are ``points`` grid samples spread over one period (``kind: periodic``: the
        static map is time-invariant, so u_qs repeats with the reference; the continuation runs once through the
        period) or over the whole horizon (``kind: file``), with y_d there; u_qs is interpolated linearly in the
        sample index.
        """
        from ilcrun.analysis.stability import find_equilibrium

        if self.cfg.reference.kind != "min_jerk":
            span = self.reference.period_samples or (self.N - 1)
            idx = np.unique(np.round(np.linspace(0, span, points)).astype(int))
            q = self.q0.copy()
            us = np.empty((idx.size, self.plant.m))
            for i, k in enumerate(idx):
                eq = find_equilibrium(
                    self.ctrl, self.output, self.y_d[k, :, 0], q, "the previous point of the quasi-static path"
                )
                q, us[i] = eq.q, eq.u
            ks = np.arange(self.N)
            if self.reference.period_samples:
                ks = np.mod(ks, span)
            return np.column_stack([np.interp(ks, idx, us[:, c]) for c in range(self.plant.m)])
        assert isinstance(self.cfg.reference, ReferenceConfig)  # kind min_jerk here
        tf = self.cfg.reference.tf
        ts = np.linspace(0.0, tf, points)
        yd = min_jerk(ts, self.y_d[0, :, 0], self.y_d[-1, :, 0], tf, order=0)[:, :, 0]
        q = self.q0.copy()
        us = np.empty((points, self.plant.m))
        for i, y in enumerate(yd):
            eq = find_equilibrium(self.ctrl, self.output, y, q, "the previous point of the quasi-static path")
            q, us[i] = eq.q, eq.u
        return np.column_stack([np.interp(self.t, ts, us[:, k]) for k in range(self.plant.m)])

    def next_feedforward(self, ro: Rollout, j: int) -> np.ndarray:
        """The learning update after trial ``j``: ``w_{j+1}`` from the recorded trial ``ro`` (its feedforward
        ``ro.u_ff`` is ``w_j``). Every learning rule enters the trial loop here: the paper's and the arimoto rule
        (law (4): ``w_{j+1} = u_j + Lff_j e_j``, :meth:`MixedILCLaw.next_feedforward`), and ``norm_optimal``,
        ``gradient``, ``model_free``, ``constrained`` (:class:`ilcrun.rules.base.Rule`: from the recorded trial and the
        controller's model; ``model_free`` runs its two extra rollouts through the core here)."""
        if self.rule is None:
            return self.law.next_feedforward(ro.u, ro.u_ff, ro.e, ro.D)
        return self.rule.update(self, ro, j)

    @property
    def extra_rollouts(self) -> int:
        """Plant rollouts each learning update runs besides the trial (model_free: 2, the other rules 0)."""
        return 0 if self.rule is None else self.rule.extra_rollouts

    def run(self, on_rollout: Callable[[str, int | None, Rollout], None] | None = None,
            start: list[Rollout] | None = None) -> ExperimentResult:
        """Run the learning iterations and the evaluation (:func:`ilcrun.loop.closed_loop.run_trials` with one lane);
        ``on_rollout(kind, j, rollout)`` after each. ``start``: finished trials of an interrupted run to continue
        from."""
        cb = None if on_rollout is None else (lambda i, kind, j, ro: on_rollout(kind, j, ro))
        return run_trials([self], on_rollout=cb, start=[start] if start else None)[0]
