"""The sections of an experiment file: one strict pydantic model per mapping (robot, output, controller, ...).

Every model rejects unknown keys (:class:`Strict`) and validates its defaults. Numbers are :data:`Num` fields
(``"pi/2"`` allowed, see :mod:`ilcrun.config.numbers`); the checks here are those one section can make alone. The
reference section's three kinds are in :mod:`ilcrun.config.references`, the whole file and its cross-section checks
in :mod:`ilcrun.config.schema`.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, field_validator, model_validator

from ilcrun.config.numbers import Int, Num, NumList, finite


def _nonneg_list(v: list[float]) -> list[float]:
    """Every entry finite and >= 0 (stiffness, damping, armature, noise levels)."""
    for x in v:
        finite(x)
        if x < 0:
            raise ValueError(f"must be >= 0, got {x:g}")
    return v


class Strict(BaseModel):
    """Base of every section: unknown keys are rejected and defaults are validated too."""

    model_config = ConfigDict(extra="forbid", validate_default=True)


class RobotConfig(Strict):
    """The arm: a serial URDF with revolute/prismatic joints plus joint springs and dampers."""

    urdf: str = Field(
        description="URDF file: a path relative to the config file, a file name in the repository's robots/ folder, "
        "an absolute path, or 'example-robot-data:<path under robots/>' for a file shipped by example-robot-data."
    )
    actuated: list[str] = Field(
        min_length=1, description="Names of the actuated joints (the columns of S), in input order."
    )
    stiffness: NumList = Field(description="Diagonal of K [N m/rad], one per joint (or one value for all).")
    damping: NumList = Field(description="Diagonal of H [N m s/rad], one per joint (or one value for all).")
    rest: NumList = Field(
        default=[0.0], description="Spring rest angles q_rest [rad]; the spring torque is -K (q - q_rest)."
    )
    gravity: list[Num] = Field(
        default=[0.0, 0.0, -9.81],
        min_length=3,
        max_length=3,
        description="Gravity vector [m/s^2] in the URDF base frame.",
    )
    armature: NumList = Field(default=[0.0], description="Rotor inertia added to the diagonal of M(q) [kg m^2].")
    effort_limits: Literal["urdf"] | NumList | None = Field(
        default=None, description="Input limits |u_i| <= limit_i [N m] that saturate the plant's input inside the "
        "closed-loop step (one per actuated joint or one for all, > 0), or 'urdf': the <limit effort> of each actuated "
        "joint (Pinocchio's model.effortLimit); default: no limits.")

    @field_validator("stiffness", "damping", "armature")
    @classmethod
    def _nonneg(cls, v: list[float]) -> list[float]:
        return _nonneg_list(v)

    @field_validator("actuated")
    @classmethod
    def _unique(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError(f"joint names must be unique, got {v}")
        return v


class OutputConfig(Strict):
    """Output map: linear y = C q, or a frame's orientation angle / position (relative degree 2)."""

    kind: Literal["linear", "frame_angle", "frame_position"] = Field(
        default="linear", description="'linear': y = C q; 'frame_angle': the frame's rotation about 'axis' from its "
        "orientation at q0; 'frame_position': the listed components of the frame's position (base frame).")
    C: list[list[Num]] | None = Field(
        default=None, description="p x n output matrix (linear); default: the tip orientation [1, ..., 1] (p = 1)."
    )
    frame: str | None = Field(default=None, description="URDF frame (link or joint name) of a frame output.")
    axis: list[Num] = Field(default=[0.0, 1.0, 0.0], min_length=3, max_length=3,
                            description="Rotation axis (base frame) of frame_angle: the normal of the plane of motion.")
    components: list[Literal["x", "y", "z"]] = Field(default=["x", "z"], min_length=1, max_length=3,
                                                     description="Position components of frame_position.")


class TermConfig(Strict):
    upsilon: list[Any] = Field(
        description="Control gains [Ups_0, ..., Ups_r] of the composite error (5); each a scalar, "
        "a list of m diagonal entries, or an m x m matrix."
    )
    scale: Num = Field(
        default=1.0, description="Scale of this term's learning gain (1 = the paper's rule (6); negative allowed)."
    )


class LqrConfig(Strict):
    """Weights of the LQR design of ``controller.feedback.kind: state`` (ilcrun.law.feedback.lqr_gain)."""

    q: Num | NumList = Field(default=1.0, description="State weight: a scalar or 2n diagonal entries for x = [q; q'] "
                             "(all >= 0).")
    r: Num | NumList = Field(default=1.0, description="Input weight: a scalar or m diagonal entries (all > 0).")


class FeedbackConfig(TermConfig):
    enabled: StrictBool = Field(default=True, description="Apply the current-iteration feedback term of (4).")
    loop: Literal["model", "previous_step"] = Field(
        default="model",
        description="How the algebraic loop y^(r)(u) is resolved: 'model' solves it exactly with the controller's "
                    "model "
        "(y^(r) = L_f^r h + D u); 'previous_step' uses the output derivative measured at the previous step.",
    )
    kind: Literal["paper", "pd", "state"] = Field(
        default="paper",
        description="'paper': the output feedback (4)-(6), Lfb = scale Ups_r D^-1 Ups_r^-1 (needs D^-1); 'pd': "
        "u_fb = scale (Kp (q*_a - q_a) + Kd (q*'_a - q'_a)) on the actuated joints about the quasi-static path q*(t) "
        "of the controller's model; 'state': u_fb = -scale K_s (x - x*(t)), x = [q; q'], K_s given (gains) or "
        "designed by LQR at the final equilibrium (lqr). pd and state need no D^-1 (ilcrun.law.feedback).",
    )
    kp: Num | NumList | None = Field(
        default=None, description="kind pd: proportional gains [N m/rad], a scalar or one per input (required).")
    kd: Num | NumList = Field(
        default=0.0, description="kind pd: derivative gains [N m s/rad], a scalar or one per input.")
    gains: list[NumList] | None = Field(
        default=None, description="kind state: the gain K_s, m rows of 2n entries (x = [q; q']); default: the "
        "LQR design from lqr.")
    lqr: LqrConfig | None = Field(
        default=None, description="kind state: LQR weights (scipy.linalg.solve_continuous_are on the open-loop "
        "linearisation (10) at the final equilibrium of the controller's model); default q = 1, r = 1 when no "
        "gains are given.")


#: the learning rules of controller.feedforward.rule (ilcrun.rules.base holds the four beside the paper's and arimoto)
RULES = ("paper", "arimoto", "norm_optimal", "gradient", "model_free", "constrained")


class FeedforwardConfig(TermConfig):
    enabled: StrictBool = Field(default=True,
                                description="Learn the feedforward term of (4) from iteration to iteration.")
    rule: Literal["paper", "arimoto", "norm_optimal", "gradient", "model_free", "constrained"] = Field(
        default="paper",
        description="'paper': Lff = scale eps D^-1 Ups_r^-1 on the composite error (5) (eq. 6); 'arimoto': the PD-type "
        "baseline w_{j+1} = u_j + scale (Kp (y_d - y) + Kd (y_d' - y')) with upsilon = [Kp, Kd] (no model, no eps); "
        "'norm_optimal', 'gradient', 'model_free', 'constrained': the optimisation-based rules of ilcrun.rules on the "
        "composite error (5) with this upsilon, weights in controller.learning.",
    )


Weight = Annotated[Any, Field(description="A scalar, a list of m diagonal entries, or an m x m matrix.")]


class BasisConfig(Strict):
    """The feedforward's basis (ilcrun.law.basis): w = Phi theta, clamped uniform B-splines on the trial's grid, one
    block per input; the optimisation-based rules then update the coefficients theta."""

    kind: Literal["bspline"] = Field(default="bspline", description="'bspline': B-splines of the given degree.")
    knot_spacing: Num = Field(
        gt=0, description="Spacing of the knots [s], at least dt and at most the horizon; the spacing used is "
        "T / ceil(T / knot_spacing) <= knot_spacing, so that the knots divide the trial.")
    degree: int = Field(default=3, ge=0, le=5, description="Degree of the B-splines (3: cubic).")


class LearningConfig(Strict):
    """Weights of the optimisation-based rules (ilcrun.rules.base); the paper's and the arimoto rule ignore them.

    Costs are sums over the trial's samples: ||e||_Q^2 = sum_k e_k^T Q e_k."""

    Q: Weight = Field(default=1.0, description="Weight of the composite error e_{j+1} (symmetric positive definite).")
    S: Weight = Field(default=1.0e-2, description="Weight of the change w_{j+1} - w_j (symmetric positive definite).")
    R: Weight = Field(
        default=0.0, description="Weight of the feedforward w_{j+1} itself (symmetric positive semidefinite)."
    )
    beta: Literal["auto"] | Num = Field(
        default="auto", description="Step of gradient (w + beta G^T Q e) and model_free; 'auto' (gradient only): "
        "1 / ||Q^1/2 G||^2 from a power iteration with the tangent and adjoint rollouts.")
    alpha: Num = Field(
        default=0.05,
        gt=0,
        description="model_free: size [N m] (largest entry) of the probe perturbation "
        "alpha * Rev(Q e) / max|Q e| of the third rollout.",
    )
    cg_iterations: int = Field(
        default=60,
        ge=1,
        le=10000,
        description="Largest number of conjugate-gradient iterations "
        "(norm_optimal) or projected-gradient iterations (constrained) per update.",
    )
    cg_tol: Num = Field(default=1.0e-8, ge=1e-15, lt=1,
                        description="Relative residual at which conjugate gradients stop (1e-15 .. 1).")
    basis: BasisConfig | None = Field(
        default=None, description="Feedforward basis of the optimisation-based rules (norm_optimal, gradient, "
        "model_free, constrained): w = Phi theta and the rule updates theta; none (the default): w free at every "
        "sample. The initial feedforward u0 is projected onto the basis (least squares).")

    @field_validator("beta")
    @classmethod
    def _beta(cls, v):
        if v != "auto" and not v > 0:
            raise ValueError(f"must be > 0 or 'auto', got {v:g}")
        return v


class QFilterConfig(Strict):
    """Zero-phase low-pass Q-filter (Butterworth, applied forwards and backwards as scipy.signal.filtfilt does, with its
    default odd padding; ilcrun.law.qfilter)."""

    order: int = Field(
        default=2, ge=1, le=8, description="Butterworth order (the zero-phase filter has twice the attenuation)."
    )
    cutoff: Num = Field(gt=0, description="Cut-off frequency [Hz]; must be below the Nyquist frequency 1/(2 dt).")
    apply: Literal["input", "increment"] = Field(
        default="input",
        description="'input': w_{j+1} = Q[u_j + Lff e_j]; 'increment': w_{j+1} = u_j + Q[Lff e_j].",
    )


class KappaSearchConfig(Strict):
    """Grid of feedback scales Gamma_fb searched by gain_rule: kappa."""

    scale_min: Num = Field(default=-0.99, description="Smallest Gamma_fb tried.")
    scale_max: Num = Field(default=1.0, description="Largest Gamma_fb tried.")
    num: int = Field(default=199, ge=2, le=100000, description="Number of grid points.")

    @model_validator(mode="after")
    def _order(self) -> "KappaSearchConfig":
        if not self.scale_min < self.scale_max:
            raise ValueError(f"scale_min = {self.scale_min:g} must be < scale_max = {self.scale_max:g}")
        return self


class ControllerConfig(Strict):
    epsilon: Num = Field(description="Learning rate epsilon of (6); must be in (0, 1).")
    gain_rule: Literal["paper", "kappa"] = Field(
        default="paper",
        description="'paper': the gains of eq. (6) with the configured scales; 'kappa': eq. (6) with the feedback "
                    "scale "
        "Gamma_fb chosen as the one of largest magnitude on kappa_search's grid that makes the final equilibrium "
        "stable "
        "with ||K - K_fb|| <= kappa (the run stops with a message if none does); with feedback.kind pd or state "
        "the scale multiplies Kp, Kd or K_s (grid points <= 0 skipped).",
    )
    kappa: Num = Field(
        default=2.0, ge=0, description="Bound on ||K - K_fb||_2 (Theorem 1), checked by the stability report."
    )
    kappa_search: KappaSearchConfig = Field(default_factory=KappaSearchConfig)
    feedback: FeedbackConfig
    feedforward: FeedforwardConfig
    qfilter: QFilterConfig | None = Field(
        default=None, description="Optional zero-phase Q-filter on the learning update."
    )
    learning: LearningConfig = Field(
        default_factory=LearningConfig,
        description="Weights of the rules norm_optimal, gradient, model_free, constrained.",
    )

    @field_validator("epsilon")
    @classmethod
    def _eps(cls, v: float) -> float:
        if not (0.0 < v < 1.0):
            raise ValueError(f"must be in the open interval (0, 1), got {v:g}")
        return v


class DisturbanceConfig(Strict):
    """A disturbance of the listed joints at time t.

    * ``displacement``: ``q[joints] += delta`` [rad] at t;
    * ``impulse``: a generalized impulse ``p`` (``delta`` [N m s] on the listed joints) at t, so ``q' += M(q)^-1 p``;
    * ``torque``: an external torque ``delta`` [N m] on the listed joints during ``[t, t + duration)``.
    """

    kind: Literal["displacement", "impulse", "torque"] = "displacement"
    t: Num = Field(ge=0, description="Time of the disturbance [s].")
    joints: list[str] = Field(min_length=1, description="Disturbed joints.")
    delta: NumList = Field(description="Per listed joint: displacement [rad], impulse [N m s] or torque [N m].")
    duration: Num = Field(default=0.0, ge=0, description="With kind: torque, how long the torque acts [s].")
    apply: Literal["evaluation", "every", "iterations"] = Field(
        default="evaluation",
        description="'evaluation': only in the evaluation rollout; 'every': every learning iteration and the "
                    "evaluation; "
        "'iterations': only in the learning iterations listed in 'iterations'.",
    )
    iterations: list[Int] = Field(default_factory=list, description="With apply: iterations, the learning iteration "
                                  "indices (0 .. iterations - 1) it acts in.")

    @field_validator("delta")
    @classmethod
    def _lengths(cls, v: list[float], info) -> list[float]:
        joints = info.data.get("joints")
        if joints is not None and len(v) not in (1, len(joints)):
            raise ValueError(
                f"has {len(v)} values for {len(joints)} joints {joints} (give one per joint or one for all)"
            )
        return v


class PlantScaleConfig(Strict):
    """Multiplicative factors: per link (mass, inertia about the CoM, CoM distance) and per joint (K, H)."""

    mass: NumList = Field(default=[1.0], description="Link mass factors, one per link (= per joint) or one for all.")
    inertia: NumList = Field(default=[1.0], description="Factors of the rotational inertia about the CoM.")
    com: NumList = Field(
        default=[1.0], description="Factors of the CoM position in the link frame (its distance from the joint)."
    )
    stiffness: NumList = Field(default=[1.0], description="Factors of the joint stiffness K.")
    damping: NumList = Field(default=[1.0], description="Factors of the joint damping H.")

    @field_validator("mass", "inertia", "com", "stiffness", "damping")
    @classmethod
    def _positive(cls, v: list[float]) -> list[float]:
        for x in v:
            finite(x)
            if x <= 0:
                raise ValueError(f"scale factors must be > 0, got {x:g}")
        return v


class PlantConfig(Strict):
    """The simulated plant = the robot of the config with these changes (the controller keeps the nominal model)."""

    scale: PlantScaleConfig = Field(default_factory=PlantScaleConfig)
    random: Num = Field(default=0.0, ge=0, lt=1,
                        description="Relative uniform perturbation of every factor, e.g. 0.2 for +-20 % (seeded).")
    seed: int = Field(default=0, ge=0, description="Seed of the random perturbation (recorded in the result file).")


class NoiseConfig(Strict):
    """Gaussian white noise on the measured y, y', y'' (what the law sees), independent per sample and trial."""

    std: list[Num] = Field(
        min_length=3, max_length=3, description="Standard deviations for [y, y', y''] [rad, rad/s, rad/s^2]."
    )
    seed: int = Field(
        default=0, ge=0, description="Seed; trial j uses numpy's stream (seed, j + 1), the evaluation (seed, 0)."
    )

    @field_validator("std")
    @classmethod
    def _nonneg(cls, v: list[float]) -> list[float]:
        return _nonneg_list(v)


class DivergenceConfig(Strict):
    q_max: Num = Field(default=100.0, gt=0, description="A rollout diverges when any |q_i| exceeds this [rad].")
    dq_max: Num = Field(
        default=1.0e4, gt=0, description="... or any |q'_i| exceeds this [rad/s] (or a value is not finite)."
    )
    d_min: Num = Field(
        default=1.0e-9, gt=0,
        description="Relative-degree check: the run stops if the smallest singular value of D(x) falls below this.",
    )
    d_cond_max: Num = Field(default=1.0e8, gt=1, description="... or if the condition number of D(x) exceeds this.")


#: the default velocity bound of the safety envelope [rad/s] where the URDF gives none or a larger one (see
#: SafetyConfig.dq_max)
DQ_CAP = 30.0


class SafetyConfig(Strict):
    """The safety envelope checked at every sample of every trial (learning trials and the evaluation rollout, on
    either backend): a trial whose state or input leaves it stops there with a one-line verdict naming the joint, the
    time, the value and the limit; the run ends with status ``unsafe`` (exit 1), the trials before it kept in the
    result file."""

    enabled: StrictBool = Field(default=True, description="Check the envelope (false: no envelope, only the divergence "
                          "bounds stop a trial).")
    q_max: NumList | None = Field(
        default=None, description="Joint position bound |q_i| <= q_max [rad] (m for a prismatic joint), one per "
        "joint or one for all, > 0. Default: the URDF's <limit lower upper> of each joint, capped at one turn, "
        "-2 pi <= q_i <= 2 pi for a revolute joint (the shipped URDFs give +-1000 only to keep their joints "
        "revolute).")
    dq_max: NumList | None = Field(
        default=None, description="Joint velocity bound |q'_i| <= dq_max [rad/s] (m/s for a prismatic joint), one "
        "per joint or one for all, > 0. "
        "Default: the URDF's <limit velocity> of each joint, capped at 30 rad/s; a joint without a usable velocity "
        "limit gets 30 rad/s. The cap: about 5 turns per second, above the rated speed of arm joint drives and more "
        "than 10x the fastest joint (2.4 rad/s) in the trials and evaluation kicks of every shipped config that "
        "learns (benchmarks/envelope_margins.py); a trial faster than that is a runaway, not a motion (the literal "
        "paper law of configs/two_link_literal.yaml passes 30 rad/s 0.58 s into trial 0).")
    u_max: NumList | None = Field(
        default=None, description="Input bound |u_a| <= u_max_a [N m] on the input the plant receives, one per "
        "actuated joint or one for all, > 0. It is a check, not a saturation: robot.effort_limits saturates the "
        "input first, so with the default (robot.effort_limits when configured, else no bound) a saturated input "
        "never breaks it; a u_max below the effort limits (or without them) stops the trial at the first sample "
        "whose input exceeds it.")

    @field_validator("q_max", "dq_max", "u_max")
    @classmethod
    def _positive(cls, v: list[float] | None) -> list[float] | None:
        for x in v or []:
            finite(x)
            if not x > 0:
                raise ValueError(f"every bound must be > 0, got {x:g}")
        return v

    @model_validator(mode="after")
    def _unused_bounds(self) -> "SafetyConfig":
        if not self.enabled:
            for name in ("q_max", "dq_max", "u_max"):
                if getattr(self, name) is not None:
                    raise ValueError(f"safety.{name} = {getattr(self, name)}: a bound with safety.enabled = false is "
                                     "never checked; remove it or set safety.enabled: true")
        return self


class SimulationConfig(Strict):
    """How the closed-loop core computes trials (the results agree between backends to 1e-9 of each array's scale)."""

    backend: Literal["auto", "pinocchio", "casadi"] = Field(
        default="auto",
        description="auto: the compiled CasADi step where its self-check against Pinocchio passes, else Pinocchio; "
        "pinocchio: Pinocchio's ABA from Python per step; casadi: the compiled step (falls back to Pinocchio with a "
        "warning when its self-check fails).")
    jit: StrictBool = Field(
        default=False,
        description="casadi backend: compile the step to machine code with the system C compiler (cc) before the first "
        "trial (about 0.3 s per distinct arm, output and loop; about 2.5x faster steps); without a compiler the step "
        "runs in CasADi's virtual machine with a one-line warning.")

