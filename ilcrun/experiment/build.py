"""Config -> problem: every adapter from the validated config to the frozen :class:`ilcrun.loop.problem.ILCProblem`.

``build_problem(loaded)`` is the only place that reads the config's numbers for the numerics. In order:

1. the controller's model ``ctrl`` from ``robot`` (URDF, springs, dampers) and the simulated ``plant`` (``ctrl``
   itself, or ``ctrl`` with the parameter errors of ``plant:``, :func:`perturbed_plant`);
2. the output map y = h(q) (``output``), its relative degree r, the law (4)-(6) (``controller``), the input limits
   (``robot.effort_limits``), the reference on the grid ``t_k = k dt`` (``reference``), q0 and u0, the safety
   envelope (``safety``, :func:`safety_envelope`; q0 must lie inside it);
3. scale checks: finite but extreme numbers are refused where they first matter, before any trial
   (:func:`check_scales`);
4. the kappa gain rule (``controller.gain_rule: kappa`` with the feedback on): an explicit step that replaces the
   law by the law with the chosen Gamma_fb (:func:`ilcrun.analysis.kappa.kappa_rule`), its table kept as the
   build's record;
5. the disturbance schedule and the noise streams.

The learning rule of ``controller.feedforward.rule`` is built beside it (:func:`build`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ilcrun.analysis.kappa import kappa_rule
from ilcrun.analysis.stability import final_guess
from ilcrun.config import LoadedConfig, ReferenceConfig, error_source
from ilcrun.config.sections import DQ_CAP
from ilcrun.errors import ConfigError, IlcrunError
from ilcrun.experiment.adapters import (
    arm_from_config,
    law_from_config,
    output_from_config,
    reference_from_config,
    rule_from_config,
)
from ilcrun.law.basis import BasisError, BSplineBasis
from ilcrun.law.feedback import resolve_gain
from ilcrun.loop.checks import Envelope
from ilcrun.loop.problem import Bounds, ILCProblem, Noise, ScheduledDisturbance
from ilcrun.loop.rollout import Disturbance
from ilcrun.model.arm import NUMERIC_BOUND, ArmModel
from ilcrun.rules.base import Rule


def broadcast(values: list[float], size: int, field_name: str) -> np.ndarray:
    """One value for all (``[v]``) or exactly ``size`` values, as a float array; else a ConfigError naming the
    field."""
    if len(values) == 1:
        return np.full(size, float(values[0]))
    if len(values) != size:
        raise ConfigError(f"{field_name} = {values}: needs {size} values (or one for all)")
    return np.asarray(values, dtype=float)


@dataclass(frozen=True)
class Built:
    """What building from a config gives: the problem, its learning rule (None: the paper's or the arimoto rule,
    which the law computes), and the kappa rule's table (None when the rule did not run)."""

    problem: ILCProblem
    rule: Rule | None
    kappa_table: list[tuple[float, bool, float]] | None


def perturbed_plant(nominal: ArmModel, pc: Any) -> ArmModel:
    """The plant of a model-error study: nominal parameters times ``plant.scale`` times ``1 + U(-random, random)``.

    The random factors are drawn in the order mass, inertia, com, stiffness, damping (n each) from
    ``numpy.random.default_rng(plant.seed)``.
    """
    n = nominal.n
    rng = np.random.default_rng(pc.seed)
    factors = {}
    for name in ("mass", "inertia", "com", "stiffness", "damping"):
        base = broadcast(getattr(pc.scale, name), n, f"plant.scale.{name}")
        factors[name] = base * (1.0 + rng.uniform(-pc.random, pc.random, n)) if pc.random > 0 else base
    return nominal.scaled(**factors)


def effort_limits(el: Any, plant: ArmModel) -> np.ndarray | None:
    """robot.effort_limits as one limit [N m] per input (None: no limits): the configured numbers, or the URDF's
    ``<limit effort>`` of each actuated joint (Pinocchio's ``model.effortLimit``) with ``urdf``."""
    m = plant.m
    if el is None:
        return None
    if el == "urdf":
        lim = np.asarray(plant.model.effortLimit, dtype=float)[plant.actuated_idx]
        for name, v in zip(plant.actuated, lim):
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"robot.effort_limits = 'urdf': actuated joint '{name}' has no usable <limit "
                                  f"effort> in the URDF (effort = {v:g}); give the limits as numbers")
        return lim
    lim = broadcast(el, m, "robot.effort_limits")
    bad = np.flatnonzero(~(lim > 0))
    if bad.size:
        raise ConfigError(
            f"robot.effort_limits = {list(el)}: limit {bad[0]} is {lim[bad[0]]:g}; every limit must be "
            f"> 0 [N m] (|u_i| <= limit_i)"
        )
    return lim


def basis_from_config(bc: Any, t: np.ndarray) -> BSplineBasis | None:
    """``controller.learning.basis`` on the trial's grid (:class:`ilcrun.law.basis.BSplineBasis`; None: per sample)."""
    if bc is None:
        return None
    try:
        return BSplineBasis(t, float(bc.knot_spacing), int(bc.degree))
    except BasisError as exc:
        raise ConfigError(f"controller.learning.basis.knot_spacing = {bc.knot_spacing:g}: {exc}") from None


#: the default position bound of a revolute joint in the safety envelope: one turn, |q| <= 2 pi [rad]
ONE_TURN = 2.0 * np.pi


def _prismatic(plant: ArmModel, i: int) -> bool:
    return "Prismatic" in plant.model.joints[i + 1].shortname()


def safety_envelope(sc: Any, plant: ArmModel, u_lim: np.ndarray | None) -> Envelope | None:
    """The ``safety:`` section as the :class:`ilcrun.loop.checks.Envelope` of every trial (None: ``enabled: false``).

    Defaults (a field not given): positions ``max(lower, -2 pi) <= q_i <= min(upper, 2 pi)`` from the URDF's
    ``<limit lower upper>`` (Pinocchio's ``lowerPositionLimit``, ``upperPositionLimit``) for a revolute joint, the
    URDF's own limits for a prismatic one, and -2 pi .. 2 pi (revolute) or no bound (prismatic) where the URDF gives no
    range (lower >= upper, urdfdom's 0, 0 for a missing limit); velocities ``min(velocity, DQ_CAP)`` from ``<limit
    velocity>`` (``velocityLimit``), DQ_CAP where it is missing or not positive; inputs ``robot.effort_limits`` (no
    bound without them). Given bounds are symmetric: ``|q_i| <= q_max_i``."""
    if not sc.enabled:
        return None
    n, m, mdl = plant.n, plant.m, plant.model
    prism = np.array([_prismatic(plant, i) for i in range(n)])
    if sc.q_max is not None:
        b = broadcast(sc.q_max, n, "safety.q_max")
        lo, hi = -b, b
    else:
        lo = np.asarray(mdl.lowerPositionLimit, dtype=float).copy()
        hi = np.asarray(mdl.upperPositionLimit, dtype=float).copy()
        none = ~(lo < hi)  # no usable range in the URDF
        lo[none], hi[none] = -np.inf, np.inf
        lo = np.where(prism, lo, np.maximum(lo, -ONE_TURN))
        hi = np.where(prism, hi, np.minimum(hi, ONE_TURN))
    if sc.dq_max is not None:
        dq = broadcast(sc.dq_max, n, "safety.dq_max")
    else:
        v = np.asarray(mdl.velocityLimit, dtype=float)
        dq = np.where(np.isfinite(v) & (v > 0), np.minimum(v, DQ_CAP), DQ_CAP)
    if sc.u_max is not None:
        um = broadcast(sc.u_max, m, "safety.u_max")
    else:
        um = np.full(m, np.inf) if u_lim is None else np.asarray(u_lim, dtype=float).copy()
    return Envelope(lo, hi, dq, um, tuple(plant.joint_names), tuple(plant.actuated),
                    tuple("m" if p else "rad" for p in prism))


def check_envelope_start(envelope: Envelope | None, q0: np.ndarray, given: bool) -> None:
    """q0 inside the safety envelope (else every trial would stop at t = 0: bad input, a ConfigError)."""
    if envelope is None:
        return
    viol = envelope.state_violation(q0, np.zeros_like(q0), 0.0)
    if viol is not None:
        src = "safety.q_max" if given else "the envelope's default (the URDF's limits capped at one turn, 2 pi)"
        raise ConfigError(f"q0 = {q0.tolist()}: joint '{viol.joint}' starts at {viol.value:g} {viol.unit}, outside "
                          f"the safety envelope ({viol.bound} = {viol.limit:.4g} {viol.unit}, {src}): every trial "
                          "would stop at t = 0; change q0 or set safety.q_max")


def check_scales(problem: ILCProblem, cfg: Any) -> None:
    """Finite but extreme numbers caught where they first matter, before any trial: the reference and its
    derivatives representable, x(0) inside the divergence bounds, D(x0) = J M^-1 S of a representable size."""
    y_d, q0, plant, ctrl, output = problem.y_d, problem.q0, problem.plant, problem.ctrl, problem.output
    with np.errstate(all="ignore"):
        if not np.all(np.isfinite(y_d)) or np.max(np.abs(y_d)) > NUMERIC_BOUND:
            k = int(
                np.argmax(
                    [
                        not np.all(np.isfinite(y_d[..., i])) or np.max(np.abs(y_d[..., i])) > NUMERIC_BOUND
                        for i in range(y_d.shape[-1])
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
        bad = np.flatnonzero(np.abs(q0) > cfg.divergence.q_max)
        if bad.size:
            raise ConfigError(f"q0 = {q0.tolist()}: |q0| of joint '{plant.joint_names[bad[0]]}' exceeds "
                              f"divergence.q_max = {cfg.divergence.q_max:g}: every trial would diverge at t = 0")
        for mdl in (ctrl,) if plant is ctrl else (ctrl, plant):
            _, J, _ = output.evaluate(mdl, q0, np.zeros(mdl.n))
            D = np.asarray(J, float) @ np.linalg.solve(mdl.mass_matrix(q0), mdl.S)
            worst = float(np.max(np.abs(D))) if np.all(np.isfinite(D)) else float("inf")
            if not worst <= NUMERIC_BOUND:
                field = "output.C" if output.linear else "output"
                raise ConfigError(
                    f"{field}: D(x0) = J M^-1 S at q0 reaches {worst:.3g} (at most {NUMERIC_BOUND:.0e}): the "
                    "output's scale is not representable in the law's D^-1"
                )


def disturbance_schedule(cfg: Any, plant: ArmModel, dt: float) -> tuple[ScheduledDisturbance, ...]:
    """``disturbances:`` as events on the grid: joint names to indices, times to samples ``k = round(t / dt)``."""
    out = []
    for i, d in enumerate(cfg.disturbances):
        idx = []
        for name in d.joints:
            if name not in plant.joint_names:
                raise ConfigError(
                    f"disturbances.{i}.joints: '{name}' is not a joint of the URDF (its joints: "
                    f"{plant.joint_names})"
                )
            idx.append(plant.joint_names.index(name))
        delta = broadcast(d.delta, len(idx), f"disturbances.{i}.delta")
        k0 = int(round(d.t / dt))
        k1 = int(round((d.t + d.duration) / dt)) if d.kind == "torque" else None
        if d.kind == "torque" and k1 is not None and k1 <= k0:  # k1 is set for a torque pulse
            raise ConfigError(
                f"disturbances.{i}.duration = {d.duration:g}: a torque pulse must last at least one step dt = "
                f"{dt:g}"
            )
        out.append(ScheduledDisturbance(Disturbance(k=k0, idx=np.array(idx), delta=delta, kind=d.kind, k_end=k1),
                                        d.apply, tuple(d.iterations)))
    return tuple(out)


#: numbers of a config whose magnitude is this far from 1 (above EXTREME or below 1/EXTREME, nonzero) are named when the
#: experiment's linear algebra fails
EXTREME = 1e8


def extreme_fields(raw: dict, limit: int = 3) -> list[tuple[str, float]]:
    """The (dotted path, value) of the config's numbers farthest from 1 in magnitude (beyond :data:`EXTREME`), at
    most ``limit``, most extreme first: what to name when finite numbers break the build's linear algebra."""
    import math

    from ilcrun.config.numbers import parse_number

    found: list[tuple[float, str, float]] = []

    def walk(obj, path: str) -> None:
        if isinstance(obj, dict):
            for k, v in obj.items():
                walk(v, f"{path}.{k}" if path else str(k))
        elif isinstance(obj, list):
            for i, v in enumerate(obj):
                walk(v, f"{path}.{i}")
        else:
            if isinstance(obj, str):  # "1e300" or "pi/2" (YAML reads 1e300 without a dot as a string)
                try:
                    obj = parse_number(obj)
                except ValueError:
                    return
            if isinstance(obj, (int, float)) and not isinstance(obj, bool) and obj != 0 and math.isfinite(obj):
                size = abs(math.log10(abs(float(obj))))
                if size > math.log10(EXTREME):
                    found.append((size, path, float(obj)))

    walk(raw, "")
    return [(p, v) for _s, p, v in sorted(found, key=lambda x: -x[0])[:limit]]


def build(loaded: LoadedConfig) -> Built:
    """The frozen problem of a validated config, its learning rule and the kappa rule's table; see the module
    docstring for the steps (errors are raised in the order of the config's sections as the steps meet them).

    Every error is one :class:`ilcrun.errors.IlcrunError` line of the same type, prefixed with the config file that
    holds the field (:func:`ilcrun.config.error_source`); finite but extreme numbers whose linear algebra fails (the
    kappa rule's, the quasi-static guess's) are a :class:`ilcrun.errors.ConfigError` saying so."""
    try:
        try:
            return _build(loaded)
        except (np.linalg.LinAlgError, FloatingPointError, OverflowError, ZeroDivisionError) as exc:
            why = " ".join(f"{exc.__class__.__name__}: {exc}".split())
            extreme = extreme_fields(getattr(loaded, "raw", None) or {})
            named = ("; the most extreme: " + ", ".join(f"{k} = {v:g}" for k, v in extreme)) if extreme else ""
            raise ConfigError(
                f"the experiment cannot be built, its linear algebra fails ({why[:200]}): the model's "
                "or the law's numbers are too extreme (stiffness, damping, armature, output.C, gains, "
                f"reference){named}"
            ) from None
    except IlcrunError as exc:  # one line naming the config file (load_config sets loaded.source), same type
        if exc.args:
            msg = " ".join(str(exc.args[0]).split())  # e.g. a solver's message with line breaks
            src = error_source(loaded, msg)
            if src and not msg.startswith(getattr(loaded, "source", None) or src):
                msg = f"{src}: {msg}"
            exc.args = (msg,) + exc.args[1:]
        raise


def _build(loaded: LoadedConfig) -> Built:
    cfg = loaded.config
    ctrl = arm_from_config(cfg.robot, loaded.base_dir)  # the controller's (nominal) model
    plant = ctrl if cfg.plant is None else perturbed_plant(ctrl, cfg.plant)
    n, m = plant.n, plant.m
    q0 = broadcast(cfg.q0, n, "q0")
    output = output_from_config(cfg.output, ctrl, q0)
    r = output.relative_degree
    law = law_from_config(cfg.controller, m, r, cfg.dt, cfg.n_steps + 1)
    u_lim = effort_limits(cfg.robot.effort_limits, plant)
    rule = rule_from_config(cfg, m, u_lim)
    dt = cfg.dt
    N = cfg.n_steps + 1
    t = np.arange(N) * dt
    # min_jerk, periodic or file (ilcrun.reference.base); an extreme tf or yf overflows: check_scales says so
    reference = reference_from_config(cfg.reference, t, output.p, r, loaded.base_dir, cfg.horizon, dt)
    u0 = None if cfg.u0 == "quasi_static" else broadcast(cfg.u0, m, "u0")
    dv = cfg.divergence
    nc = cfg.noise
    problem = ILCProblem(
        plant=plant, ctrl=ctrl, output=output, law=law, reference=reference, dt=dt, q0=q0, u0=u0, u_lim=u_lim,
        bounds=Bounds(dv.q_max, dv.dq_max, dv.d_min, dv.d_cond_max), iterations=cfg.iterations,
        evaluation=bool(cfg.evaluation), evaluation_feedforward=cfg.evaluation_feedforward,
        kappa=cfg.controller.kappa, backend_asked=cfg.simulation.backend, jit=cfg.simulation.jit,
        noise=None if nc is None or not any(nc.std) else Noise(tuple(float(s) for s in nc.std), nc.seed),
        reference_tf=cfg.reference.tf if isinstance(cfg.reference, ReferenceConfig) else None,
        basis=basis_from_config(cfg.controller.learning.basis, t),
        envelope=safety_envelope(cfg.safety, plant, u_lim),
    )
    if law.fb_kind != "paper":  # pd / state: K_s on the controller's model (LQR at its final equilibrium)
        problem = problem.with_law(resolve_gain(law, ctrl, output, reference.y_d[-1, :, 0], final_guess(problem)[0]))
    check_scales(problem, cfg)
    check_envelope_start(problem.envelope, q0, cfg.safety.q_max is not None)
    table = None
    if cfg.controller.gain_rule == "kappa" and cfg.controller.feedback.enabled:  # no feedback: nothing to choose
        check_decoupling_at_start(problem, cfg)
        ks = cfg.controller.kappa_search
        scale, _, table = kappa_rule(problem, ks.scale_min, ks.scale_max, ks.num)
        problem = problem.with_law(problem.law.with_feedback_scale(scale))
    problem = replace(problem, disturbances=disturbance_schedule(cfg, plant, dt))
    return Built(problem, rule, table)


def check_decoupling_at_start(problem: ILCProblem, cfg: Any) -> None:
    """Assumption 1 at the start, before the kappa rule linearises the paper's feedback (which divides by D(x)): a
    singular D(x0) (:func:`ilcrun.analysis.diagnosis.singular_start_D`) is a verdict, exit 1, naming the cause,
    instead of the kappa rule's linear algebra failing on D^-1 ("numbers too extreme", exit 2)."""
    from ilcrun.analysis.diagnosis import singular_start_D
    from ilcrun.errors import VerdictError

    if not (cfg.controller.feedback.enabled and problem.law.fb_kind == "paper"):
        return
    why = singular_start_D(problem)
    if why:
        raise VerdictError(f"Assumption 1 fails at the start: {why}, and the paper's feedback (controller.feedback, "
                           "kind paper, whose scale the kappa rule chooses) divides by D(x); use "
                           "controller.feedback.kind pd or state with an optimisation rule (controller.feedforward."
                           "rule norm_optimal or gradient), which do not, or an output the actuated joints move "
                           "directly", problem=problem)


def build_problem(loaded: LoadedConfig) -> ILCProblem:
    """The frozen problem of a validated config (:func:`build` without the rule and the table)."""
    return build(loaded).problem
