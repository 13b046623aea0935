"""Experiment configuration: YAML file -> validated :class:`ExperimentConfig`.

Every field is validated by pydantic with unknown keys rejected. Numbers may be
written as plain YAML numbers or as short arithmetic strings using ``pi``
(``"pi/2"``, ``"-0.5*pi"``), evaluated by a tiny whitelist evaluator, never by
``eval``. Files are read with :func:`yaml.safe_load` only.

Errors are raised as :class:`ilcrun.errors.ConfigError` whose message is one
line: ``FILE: FIELD.PATH = VALUE: what is allowed``.
"""

from __future__ import annotations

import ast
import copy
import difflib
import json
import math
import operator
import os
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Callable, Literal, Union

import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    field_validator,
    model_validator,
)

from ilcrun.errors import ConfigError

if TYPE_CHECKING:
    from pydantic_core import InitErrorDetails

# --------------------------------------------------------------------------- numbers

_BINOPS = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
    ast.Pow: operator.pow,
}
_UNOPS: dict[type, Callable[[Any], Any]] = {ast.UAdd: operator.pos, ast.USub: operator.neg}
_NAMES = {"pi": math.pi, "e": math.e}


def _eval_node(node: ast.AST) -> float:
    if isinstance(node, ast.Expression):
        return _eval_node(node.body)
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) and not isinstance(node.value, bool):
        return float(node.value)
    if isinstance(node, ast.Name) and node.id in _NAMES:
        return _NAMES[node.id]
    if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
        return _BINOPS[type(node.op)](_eval_node(node.left), _eval_node(node.right))
    if isinstance(node, ast.UnaryOp) and type(node.op) in _UNOPS:
        return _UNOPS[type(node.op)](_eval_node(node.operand))
    raise ValueError("not a number")


def _expr_depth_ok(tree: ast.AST) -> bool:
    """The syntax tree is at most MAX_EXPR_DEPTH deep (checked without recursion)."""
    stack = [(tree, 1)]
    while stack:
        node, d = stack.pop()
        if d > MAX_EXPR_DEPTH:
            return False
        stack.extend((c, d + 1) for c in ast.iter_child_nodes(node))
    return True


def parse_number(value: Any) -> Any:
    """Turn ``"pi/2"``-style strings into floats; leave everything else to pydantic (booleans are not numbers).
    Expressions are at most :data:`MAX_EXPR_CHARS` characters and :data:`MAX_EXPR_DEPTH` levels deep."""
    if isinstance(value, bool):
        raise ValueError(f"must be a number, not {str(value).lower()}")
    if isinstance(value, str):
        if len(value) > MAX_EXPR_CHARS:
            raise ValueError(f"an arithmetic expression of {len(value)} characters; at most {MAX_EXPR_CHARS}")
        try:
            tree = ast.parse(value.strip(), mode="eval")
        except (SyntaxError, ValueError, MemoryError, RecursionError):
            raise ValueError(f"not a number or an arithmetic expression of numbers and pi: {value!r}") from None
        if not _expr_depth_ok(tree):
            raise ValueError(f"an arithmetic expression nested more than {MAX_EXPR_DEPTH} levels deep "
                             f"(e.g. more than {MAX_EXPR_DEPTH} terms in one sum); simplify it")
        try:
            out = _eval_node(tree)
        except (ValueError, ZeroDivisionError, OverflowError, TypeError, RecursionError):
            raise ValueError(f"not a number or an arithmetic expression of numbers and pi: {value!r}") from None
        return out
    return value


def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError("must be a finite number")
    return v


Num = Annotated[float, BeforeValidator(parse_number), AfterValidator(_finite)]


def _not_bool(value: Any) -> Any:
    if isinstance(value, bool):
        raise ValueError(f"must be an integer, not {str(value).lower()}")
    return value


Int = Annotated[int, BeforeValidator(_not_bool)]


def _integral(value: Any) -> int | None:
    """``value`` as the int field ``Int`` would take it (2, 2.0, "2"), or None."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value
    if isinstance(value, str):
        try:
            value = float(value.strip())
        except ValueError:
            return None
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        return int(value)
    return None

#: at most this many RK4 steps per rollout (every rollout's arrays are kept in memory and in the file)
#: a periodic point-to-point move spans at least this many steps; sines: harmonics x samples at most this
MIN_MOVE_SAMPLES = 10
MAX_SINE_TERMS = 5e7
MAX_STEPS = 10_000_000
#: default bound on the total work of one command, in simulated samples: rollouts x samples per rollout, summed over
#: the points of a sweep (`--max-work` raises it). 1e8 samples take about 50 minutes of a single run at 30 us per
#: step, and the arrays of a run of that size fill over 10 GB.
MAX_WORK = 100_000_000
#: every sweep point counts at least this many samples of work (validating a point and its stability report cost
#: about as much as simulating that many samples), so that a grid of millions of tiny points is refused up front
MIN_POINT_WORK = 1_000


def run_work(cfg: "ExperimentConfig") -> int:
    """Simulated samples of one run: (learning iterations + evaluation) x (horizon / dt + 1)."""
    return (cfg.iterations + int(cfg.evaluation)) * (cfg.n_steps + 1)


def check_work(work: float, max_work: float | None, source: str, what: str) -> None:
    """One ConfigError line when ``work`` simulated samples exceed the bound (default :data:`MAX_WORK`)."""
    bound = MAX_WORK if max_work is None else max_work
    if work > bound:
        raise ConfigError(f"{source}: {what} = {work:.3g} simulated samples; at most {bound:.3g} "
                          f"(raise the bound with --max-work N)")


def _num_list(value: Any) -> Any:
    if isinstance(value, (int, float, str)) and not isinstance(value, bool):
        return [value]
    return value


NumList = Annotated[list[Num], BeforeValidator(_num_list)]


def _nonneg_list(v: list[float]) -> list[float]:
    """Every entry finite and >= 0 (stiffness, damping, armature, noise levels)."""
    for x in v:
        _finite(x)
        if x < 0:
            raise ValueError(f"must be >= 0, got {x:g}")
    return v


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_default=True)


# --------------------------------------------------------------------------- sections


class RobotConfig(_Strict):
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


class OutputConfig(_Strict):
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


class ReferenceConfig(_Strict):
    """Minimum-jerk reference from y0 to yf in tf seconds, then held (``kind: min_jerk``, the default)."""

    kind: Literal["min_jerk"] = "min_jerk"
    y0: NumList = Field(default=[0.0], description="Initial output value(s) [rad].")
    yf: NumList = Field(description="Final output value(s) [rad].")
    tf: Num = Field(gt=0, description="Duration of the minimum-jerk motion [s]; the reference is held at yf after it.")


def _rows(value: Any) -> Any:
    """A flat list of numbers (one row for every output) or a list of per-output rows."""
    value = _num_list(value)
    if isinstance(value, list) and value and not any(isinstance(x, list) for x in value):
        return [value]
    return value


Rows = Annotated[list[NumList], BeforeValidator(_rows)]


class PeriodicReference(_Strict):
    """A periodic reference repeated ``repetitions`` times over the whole horizon (``kind: periodic``).

    * ``shape: point_to_point``: each period is a minimum-jerk move from y0 to yf, a rest of ``hold`` s at yf, the
      move back and a rest of ``hold`` s at y0 (each move lasts period / 2 - hold); it starts and ends at rest;
    * ``shape: sines``: ``y_d(t) = y0 + sum_k a_k sin(2 pi k t / period + phi_k)``, harmonics k = 1 .. K.

    The horizon is ``repetitions x period``: omit ``horizon`` to have it derived, or give exactly that value.
    """

    kind: Literal["periodic"]
    shape: Literal["point_to_point", "sines"] = Field(
        default="point_to_point", description="'point_to_point': minimum-jerk out and back in every period; 'sines': "
        "a sum of harmonics of 1/period.")
    period: Num = Field(gt=0, description="Period P [s]; dt must divide it.")
    repetitions: Int = Field(ge=1, le=100000, description="Number of periods R; the horizon is R x P.")
    y0: NumList = Field(default=[0.0], description="point_to_point: start and end of every period; sines: the offset "
                        "(mean) [rad].")
    yf: NumList | None = Field(default=None, description="point_to_point: the far point of every period [rad].")
    hold: Num = Field(default=0.0, ge=0, description="point_to_point: rest at yf and at y0 in every period [s]; "
                      "2 hold < period.")
    amplitude: Rows | None = Field(default=None, description="sines: amplitudes a_k [rad] of harmonics k = 1 .. K, one "
                                   "list for every output or one list per output.")
    phase: Rows | None = Field(default=None, description="sines: phases phi_k [rad], shaped like amplitude [0].")

    # field validators (they run on defaults too), so that an error names its field: reference.hold, not reference
    @field_validator("yf")
    @classmethod
    def _yf(cls, v, info):
        shape = info.data.get("shape")
        if shape == "point_to_point" and v is None:
            raise ValueError("shape point_to_point needs yf (the far point of every period)")
        if shape == "sines" and v is not None:
            raise ValueError("only used with shape: point_to_point (this reference has shape: sines)")
        return v

    @field_validator("hold")
    @classmethod
    def _hold(cls, v, info):
        shape, period = info.data.get("shape"), info.data.get("period")
        if shape == "sines" and v != 0:
            raise ValueError("only used with shape: point_to_point (this reference has shape: sines)")
        if period is not None and not 2 * v < period:
            raise ValueError(f"two rests must leave time for the moves: 2 hold < period = {period:g} s")
        return v

    @field_validator("amplitude")
    @classmethod
    def _amplitude(cls, v, info):
        shape = info.data.get("shape")
        if shape == "point_to_point" and v is not None:
            raise ValueError("only used with shape: sines (this reference has shape: point_to_point)")
        if shape == "sines":
            if v is None:
                raise ValueError("shape sines needs amplitude (a_k of harmonics k = 1 .. K)")
            if len({len(r) for r in v}) != 1 or not v[0]:
                raise ValueError("every row needs the same number K >= 1 of harmonics")
        return v

    @field_validator("phase")
    @classmethod
    def _phase(cls, v, info):
        shape, amp = info.data.get("shape"), info.data.get("amplitude")
        if shape == "point_to_point" and v is not None:
            raise ValueError("only used with shape: sines (this reference has shape: point_to_point)")
        if v is not None and amp and {len(r) for r in v} != {len(amp[0])}:
            raise ValueError(f"needs {len(amp[0])} value(s) per row, like amplitude")
        return v


class FileReference(_Strict):
    """A reference read from a CSV or NPZ file of t and y_d, resampled onto the experiment's grid (``kind: file``).

    The layout, the smoothing spline and the checks are in :mod:`ilcrun.reference`."""

    kind: Literal["file"]
    path: str = Field(description="CSV (header t, y or y0 .. y{p-1}, optional dy.., ddy..) or NPZ (t and y_d of shape "
                      "(N, p, k), or y, dy, ddy) file, relative to the config file's folder (or absolute).")
    smoothing: Literal["gcv"] | Num = Field(
        default=0.0, description="Without derivative columns: the smoothing parameter lam >= 0 of scipy's "
        "make_smoothing_spline (0: the interpolating cubic spline, for exact samples; 'gcv': lam chosen by generalised "
        "cross-validation, for noisy samples).")

    @field_validator("smoothing")
    @classmethod
    def _lam(cls, v: Any) -> Any:
        if v != "gcv" and v < 0:
            raise ValueError(f"must be >= 0 or 'gcv', got {v:g}")
        return v


def _reference_kind(value: Any) -> str:
    """The member of the reference union: by ``kind`` (default min_jerk), of a mapping or of a validated model."""
    if isinstance(value, BaseModel):
        return str(getattr(value, "kind", "invalid"))
    if isinstance(value, dict):
        kind = value.get("kind", "min_jerk")
        return kind if kind in ("min_jerk", "periodic", "file") else "invalid"
    return "min_jerk"  # not a mapping: the min_jerk model says so


class _InvalidReference(BaseModel):
    model_config = ConfigDict(extra="ignore")
    kind: Literal["min_jerk", "periodic", "file"]


_REFERENCE_TAGS = {"[min_jerk]": ReferenceConfig, "[periodic]": PeriodicReference, "[file]": FileReference,
                   "[invalid]": _InvalidReference}


def _without_reference_tags(err: ValidationError) -> ValidationError:
    """The same errors with the reference union's member tags left out of every location (``reference.period``, not
    ``reference.[periodic].period``), so that messages, --set and sweep axes name the field as written."""
    errs = err.errors()
    if not any(x in _REFERENCE_TAGS for e in errs for x in e["loc"]):
        return err
    details: list[InitErrorDetails] = []
    for e in errs:
        d: InitErrorDetails = {"type": e["type"], "loc": tuple(x for x in e["loc"] if x not in _REFERENCE_TAGS),
                               "input": e.get("input")}
        if "ctx" in e:
            d["ctx"] = e["ctx"]
        details.append(d)
    try:
        clean = ValidationError.from_exception_data(err.title, details)
    except Exception:  # noqa: BLE001 - an error type that cannot be rebuilt: keep the original
        return err
    tags = [x for x in errs[0]["loc"] if x in _REFERENCE_TAGS]
    if tags:  # which member the first error is in (its field names for 'did you mean')
        _REFERENCE_KIND_OF[id(clean)] = _REFERENCE_TAGS[tags[0]]
    if len(_REFERENCE_KIND_OF) > 64:
        _REFERENCE_KIND_OF.pop(next(iter(_REFERENCE_KIND_OF)))
    return clean


_REFERENCE_KIND_OF: dict[int, type] = {}


AnyReference = Annotated[
    Union[Annotated[ReferenceConfig, Tag("[min_jerk]")], Annotated[PeriodicReference, Tag("[periodic]")],
          Annotated[FileReference, Tag("[file]")], Annotated[_InvalidReference, Tag("[invalid]")]],
    Discriminator(lambda v: f"[{_reference_kind(v)}]"),
]


class TermConfig(_Strict):
    upsilon: list[Any] = Field(
        description="Control gains [Ups_0, ..., Ups_r] of the composite error (5); each a scalar, "
        "a list of m diagonal entries, or an m x m matrix."
    )
    scale: Num = Field(
        default=1.0, description="Scale of this term's learning gain (1 = the paper's rule (6); negative allowed)."
    )


class FeedbackConfig(TermConfig):
    enabled: bool = Field(default=True, description="Apply the current-iteration feedback term of (4).")
    loop: Literal["model", "previous_step"] = Field(
        default="model",
        description="How the algebraic loop y^(r)(u) is resolved: 'model' solves it exactly with the controller's "
                    "model "
        "(y^(r) = L_f^r h + D u); 'previous_step' uses the output derivative measured at the previous step.",
    )


#: the learning rules of controller.feedforward.rule (ilcrun.rules.base holds the four beside the paper's and arimoto)
RULES = ("paper", "arimoto", "norm_optimal", "gradient", "model_free", "constrained")


class FeedforwardConfig(TermConfig):
    enabled: bool = Field(default=True, description="Learn the feedforward term of (4) from iteration to iteration.")
    rule: Literal["paper", "arimoto", "norm_optimal", "gradient", "model_free", "constrained"] = Field(
        default="paper",
        description="'paper': Lff = scale eps D^-1 Ups_r^-1 on the composite error (5) (eq. 6); 'arimoto': the PD-type "
        "baseline w_{j+1} = u_j + scale (Kp (y_d - y) + Kd (y_d' - y')) with upsilon = [Kp, Kd] (no model, no eps); "
        "'norm_optimal', 'gradient', 'model_free', 'constrained': the optimisation-based rules of ilcrun.rules on the "
        "composite error (5) with this upsilon, weights in controller.learning.",
    )


Weight = Annotated[Any, Field(description="A scalar, a list of m diagonal entries, or an m x m matrix.")]


class LearningConfig(_Strict):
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

    @field_validator("beta")
    @classmethod
    def _beta(cls, v):
        if v != "auto" and not v > 0:
            raise ValueError(f"must be > 0 or 'auto', got {v:g}")
        return v


class QFilterConfig(_Strict):
    """Zero-phase low-pass Q-filter (Butterworth, applied forwards and backwards with scipy.signal.filtfilt)."""

    order: int = Field(
        default=2, ge=1, le=8, description="Butterworth order (the zero-phase filter has twice the attenuation)."
    )
    cutoff: Num = Field(gt=0, description="Cut-off frequency [Hz]; must be below the Nyquist frequency 1/(2 dt).")
    apply: Literal["input", "increment"] = Field(
        default="input",
        description="'input': w_{j+1} = Q[u_j + Lff e_j]; 'increment': w_{j+1} = u_j + Q[Lff e_j].",
    )


class KappaSearchConfig(_Strict):
    """Grid of feedback scales Gamma_fb searched by gain_rule: kappa."""

    scale_min: Num = Field(default=-0.99, description="Smallest Gamma_fb tried.")
    scale_max: Num = Field(default=1.0, description="Largest Gamma_fb tried.")
    num: int = Field(default=199, ge=2, le=100000, description="Number of grid points.")

    @model_validator(mode="after")
    def _order(self) -> "KappaSearchConfig":
        if not self.scale_min < self.scale_max:
            raise ValueError(f"scale_min = {self.scale_min:g} must be < scale_max = {self.scale_max:g}")
        return self


class ControllerConfig(_Strict):
    epsilon: Num = Field(description="Learning rate epsilon of (6); must be in (0, 1).")
    gain_rule: Literal["paper", "kappa"] = Field(
        default="paper",
        description="'paper': the gains of eq. (6) with the configured scales; 'kappa': eq. (6) with the feedback "
                    "scale "
        "Gamma_fb chosen as the one of largest magnitude on kappa_search's grid that makes the final equilibrium "
        "stable "
        "with ||K - K_fb|| <= kappa (the run stops with a message if none does).",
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


class DisturbanceConfig(_Strict):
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


class PlantScaleConfig(_Strict):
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
            _finite(x)
            if x <= 0:
                raise ValueError(f"scale factors must be > 0, got {x:g}")
        return v


class PlantConfig(_Strict):
    """The simulated plant = the robot of the config with these changes (the controller keeps the nominal model)."""

    scale: PlantScaleConfig = Field(default_factory=PlantScaleConfig)
    random: Num = Field(default=0.0, ge=0, lt=1,
                        description="Relative uniform perturbation of every factor, e.g. 0.2 for +-20 % (seeded).")
    seed: int = Field(default=0, ge=0, description="Seed of the random perturbation (recorded in the result file).")


class NoiseConfig(_Strict):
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


class DivergenceConfig(_Strict):
    q_max: Num = Field(default=100.0, gt=0, description="A rollout diverges when any |q_i| exceeds this [rad].")
    dq_max: Num = Field(
        default=1.0e4, gt=0, description="... or any |q'_i| exceeds this [rad/s] (or a value is not finite)."
    )
    d_min: Num = Field(
        default=1.0e-9, gt=0,
        description="Relative-degree check: the run stops if the smallest singular value of D(x) falls below this.",
    )
    d_cond_max: Num = Field(default=1.0e8, gt=1, description="... or if the condition number of D(x) exceeds this.")


class SimulationConfig(_Strict):
    """How the closed-loop core computes trials (the results agree between backends to 1e-9 of each array's scale)."""

    backend: Literal["auto", "pinocchio", "casadi"] = Field(
        default="auto",
        description="auto: the compiled CasADi step where its self-check against Pinocchio passes, else Pinocchio; "
        "pinocchio: Pinocchio's ABA from Python per step; casadi: the compiled step (falls back to Pinocchio with a "
        "warning when its self-check fails).")
    jit: bool = Field(
        default=False,
        description="casadi backend: compile the step to machine code with the system C compiler (cc) before the first "
        "trial (about 0.3 s per distinct arm, output and loop; about 2.5x faster steps); without a compiler the step "
        "runs in CasADi's virtual machine with a one-line warning.")


class ExperimentConfig(_Strict):
    """One ILC experiment (the whole YAML file)."""

    name: str | None = Field(default=None, description="Experiment name used in titles; default: the config file stem.")
    robot: RobotConfig
    output: OutputConfig = Field(default_factory=OutputConfig)
    reference: AnyReference
    horizon: Num = Field(gt=0, description="Length T of every rollout [s].")
    dt: Num = Field(gt=0, description="Fixed RK4 step [s]; must divide the horizon.")
    controller: ControllerConfig
    iterations: Int = Field(
        ge=1, le=100000, description="Number of learning iterations (rollouts j = 0 .. iterations-1)."
    )
    u0: Literal["quasi_static"] | NumList = Field(
        default=[0.0],
        description="Initial feedforward guess u_0: constant value(s), one per input, or 'quasi_static': the static "
        "input that holds the controller's model at y_d(t) (gravity and springs balanced, passive joints at rest) "
        "at every t.",
    )
    q0: NumList = Field(default=[0.0], description="Initial joint angles x(0) of every rollout [rad].")
    evaluation: bool = Field(
        default=True, description="Run an evaluation rollout after the last iteration (with its disturbances)."
    )
    evaluation_feedforward: Literal["last_update", "last_trial"] = Field(
        default="last_update",
        description="Feedforward of the evaluation rollout: 'last_update' applies w_J, the update computed from the "
                    "last "
        "learning trial J-1 (the newest learned input, the paper's 'learned control actions at j = J'); 'last_trial' "
        "replays w_{J-1}, the feedforward of the last learning trial (the behaviour of files without this field).",
    )
    disturbances: list[DisturbanceConfig] = Field(default_factory=list)
    plant: PlantConfig | None = Field(
        default=None,
        description="Model error: the simulated plant differs from the controller's model (the config's robot).",
    )
    noise: NoiseConfig | None = Field(
        default=None, description="Seeded measurement noise on the measured output and its derivatives."
    )
    divergence: DivergenceConfig = Field(default_factory=DivergenceConfig)
    simulation: SimulationConfig = Field(default_factory=SimulationConfig)
    output_path: str | None = Field(default=None, description="Result file, relative to the config file's folder (or "
                                    "absolute); default (not set): results/<config stem>.h5 relative to the working "
                                    "directory, like -o.")

    @field_validator("output_path")
    @classmethod
    def _output_path(cls, v: Any) -> Any:
        if v is not None and not str(v).strip():
            raise ValueError("an empty path; give a file name (or omit output_path for results/<config stem>.h5)")
        return v

    @classmethod
    def model_validate(cls, obj: Any, *args, **kw) -> "ExperimentConfig":
        try:
            return super().model_validate(obj, *args, **kw)
        except ValidationError as err:
            clean = _without_reference_tags(err)
            if clean is err:
                raise
            raise clean from None

    @model_validator(mode="before")
    @classmethod
    def _derive_horizon(cls, raw: Any) -> Any:
        """A periodic reference without ``horizon``: the horizon is repetitions x period (both must be valid numbers;
        if they are not, their own error is reported)."""
        if isinstance(raw, dict) and "horizon" not in raw and isinstance(raw.get("reference"), dict) \
                and raw["reference"].get("kind") == "periodic":
            try:
                period = float(parse_number(raw["reference"].get("period")))
                reps = _integral(raw["reference"].get("repetitions"))
            except (TypeError, ValueError, OverflowError):
                reps = None
            if reps is not None and reps >= 1 and math.isfinite(period) and period > 0:
                if not math.isfinite(reps * period):
                    raise ValueError(f"reference.repetitions x reference.period = {reps} x {period:g} s: the derived "
                                     "horizon is not a finite number (give a shorter period)")
                raw = dict(raw)
                raw["horizon"] = reps * period
        return raw

    @model_validator(mode="after")
    def _check(self) -> "ExperimentConfig":
        ref = self.reference
        if ref.kind == "periodic":
            assert isinstance(ref, PeriodicReference)  # the kind tag selects the member
            span = ref.repetitions * ref.period
            if abs(self.horizon - span) > 1e-9 * max(1.0, span):
                raise ValueError(
                    f"horizon = {self.horizon:g} must equal reference.repetitions x reference.period = "
                    f"{ref.repetitions} x {ref.period:g} = {span:g} s for a periodic reference (omit horizon "
                    "to derive it)"
                )
            per = ref.period / self.dt
            if not per <= MAX_STEPS:  # also inf and nan: round() would overflow
                raise ValueError(f"reference.period / dt = {ref.period:g} / {self.dt:g} = {per:.3g} steps per period; "
                                 f"at most {MAX_STEPS:.0e}")
            if abs(per - round(per)) > 1e-6 * max(1.0, per):
                raise ValueError(f"reference.period = {ref.period:g}: dt = {self.dt:g} does not divide it (every "
                                 "repetition must be sampled at the same phases)")
            if ref.shape == "point_to_point":
                move = ref.period / 2 - ref.hold
                if move < MIN_MOVE_SAMPLES * self.dt * (1 - 1e-9):
                    raise ValueError(f"reference.hold = {ref.hold:g}, reference.period = {ref.period:g}: each "
                                     f"move lasts period / 2 - hold = {move:g} s; at least {MIN_MOVE_SAMPLES} steps "
                                     f"of dt = {self.dt:g} ({MIN_MOVE_SAMPLES * self.dt:g} s) so that the grid "
                                     "resolves it")
            elif ref.amplitude:
                k = len(ref.amplitude[0])
                if not k < ref.period / (2 * self.dt):
                    raise ValueError(f"reference.amplitude: harmonic {k} has {k / ref.period:g} Hz, not below "
                                     f"the Nyquist frequency 1/(2 dt) = {0.5 / self.dt:g} Hz; at most harmonic "
                                     f"{math.ceil(ref.period / (2 * self.dt)) - 1} with period {ref.period:g} s")
                work = (self.horizon / self.dt + 1) * k * len(ref.amplitude)
                if not work <= MAX_SINE_TERMS:
                    raise ValueError(f"reference.amplitude: {k} harmonics x {len(ref.amplitude)} row(s) x "
                                     f"{self.horizon / self.dt + 1:.3g} samples = {work:.3g} terms; at most "
                                     f"{MAX_SINE_TERMS:.0e} (fewer harmonics or repetitions)")
        steps = self.horizon / self.dt
        if not steps <= MAX_STEPS:
            raise ValueError(
                f"horizon / dt = {self.horizon:g} / {self.dt:g} = {steps:.3g} steps; at most {MAX_STEPS:.0e} per "
                f"rollout"
            )
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            raise ValueError(f"dt = {self.dt:g} does not divide horizon = {self.horizon:g}")
        if isinstance(self.reference, ReferenceConfig) and self.reference.tf > self.horizon:  # kind min_jerk
            raise ValueError(f"reference.tf = {self.reference.tf:g} is longer than horizon = {self.horizon:g}")
        qf = self.controller.qfilter
        if qf is not None and qf.cutoff >= 0.5 / self.dt:
            raise ValueError(
                f"controller.qfilter.cutoff = {qf.cutoff:g} Hz must be below the Nyquist frequency 1/(2 dt) = "
                f"{0.5 / self.dt:g} Hz"
            )
        if qf is not None and int(round(steps)) + 1 <= 3 * (
            qf.order + 1
        ):  # scipy filtfilt's padding: 3 max(len(a), len(b))
            raise ValueError(
                f"controller.qfilter.order = {qf.order}: the zero-phase filter needs more than {3 * (qf.order + 1)} "
                f"samples per trial, the horizon has {int(round(steps)) + 1} (horizon {self.horizon:g} / dt "
                f"{self.dt:g} + 1)"
            )
        for i, d in enumerate(self.disturbances):
            if d.t > self.horizon:
                raise ValueError(f"disturbances.{i}.t = {d.t:g} is after the horizon {self.horizon:g}")
            if d.apply == "iterations":
                if not d.iterations:
                    raise ValueError(
                        f"disturbances.{i}.iterations = []: apply: iterations needs the learning iterations "
                        f"it acts in (indices 0 .. {self.iterations - 1})"
                    )
                bad = [j for j in d.iterations if not 0 <= j < self.iterations]
                if bad:
                    raise ValueError(
                        f"disturbances.{i}.iterations = {d.iterations}: index {bad[0]} is out of range; the "
                        f"learning iterations are 0 .. {self.iterations - 1} (iterations = {self.iterations})"
                    )
                if len(set(d.iterations)) != len(d.iterations):
                    raise ValueError(f"disturbances.{i}.iterations = {d.iterations}: an index is listed twice")
            elif d.iterations:
                raise ValueError(f"disturbances.{i}.iterations = {d.iterations}: only used with apply: iterations "
                                 f"(this disturbance has apply: {d.apply})")
        return self

    @property
    def n_steps(self) -> int:
        return int(round(self.horizon / self.dt))


# --------------------------------------------------------------------------- loading


def default_result_file(stem: str) -> Path:
    """The result file of a config (or sweep) named ``stem`` when neither ``-o`` nor ``output_path`` names one:
    ``results/<stem>.h5`` relative to the working directory."""
    return Path("results") / f"{stem}.h5"


class LoadedConfig:
    """A validated config with the file it came from and its original text."""

    overrides: list[str]  # the --set assignments applied, set by load_config

    def __init__(self, config: ExperimentConfig, path: Path | None, text: str, raw: dict, source: str | None = None):
        self.config = config
        self.path = path
        self.text = text
        self.raw = raw
        #: the file as the user named it; when set, errors found while building the Experiment start with it
        self.source = source

    @property
    def base_dir(self) -> Path:
        return self.path.parent if self.path is not None else Path.cwd()

    @property
    def stem(self) -> str:
        return self.path.stem if self.path is not None else "experiment"

    def output_file(self, cli_output: str | Path | None = None) -> Path:
        """Where ``ilcrun run`` writes: ``-o`` as given (relative to the working directory), else ``output_path``
        relative to the config file's folder (absolute paths and ``~`` as usual), else ``results/<stem>.h5`` relative
        to the working directory."""
        if cli_output is not None:
            return Path(cli_output)
        if self.config.output_path:
            p = Path(self.config.output_path).expanduser()
            return p if p.is_absolute() else self.base_dir / p
        return default_result_file(self.stem)

    @property
    def name(self) -> str:
        return self.config.name or self.stem

    def resolved_json(self) -> str:
        return json.dumps(dump_config(self.config), indent=2, sort_keys=True)


def dump_config(cfg: "ExperimentConfig") -> dict:
    """The validated config as JSON data (``/config_resolved``). The fields added with the learning rules and input
    limits (``robot.effort_limits``, ``controller.learning``) are left out while they have their defaults and
    do not matter (no limits; the paper's or the arimoto rule), so that the files of existing configs stay as they
    were and older files rerun identically."""
    d = cfg.model_dump(mode="json")
    if d["robot"].get("effort_limits") is None:
        d["robot"].pop("effort_limits", None)
    if cfg.controller.feedforward.rule in ("paper", "arimoto") and cfg.controller.learning == LearningConfig():
        d["controller"].pop("learning", None)
    return d


def _fmt_value(v: Any) -> str:
    s = json.dumps(v, default=str) if not isinstance(v, str) else repr(v)
    return s if len(s) <= 80 else s[:77] + "..."


def _field_names(model: type[BaseModel], loc: tuple, reference: type | None = None) -> list[str]:
    """Valid field names at the parent of ``loc`` (for 'did you mean'); ``reference``: the member of the reference
    union the error is in."""
    cur: Any = model
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        if not (isinstance(cur, type) and issubclass(cur, BaseModel)) or part not in cur.model_fields:
            return []
        ann = cur.model_fields[part].annotation
        cur = (
            reference
            if (cur is ExperimentConfig and part == "reference" and reference is not None)
            else _unwrap_model(ann)
        )
    if isinstance(cur, type) and issubclass(cur, BaseModel):
        return list(cur.model_fields)
    return []


def _unwrap_model(ann: Any) -> Any:
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return ann
    for a in getattr(ann, "__args__", ()) or ():
        m = _unwrap_model(a)
        if m is not None:
            return m
    return None


def _is_tag(x: Any) -> bool:
    """A pydantic schema tag in an error location (validator wrapper or union member), not a field name."""
    return isinstance(x, str) and (x.startswith("function-") or "[" in x)


def _union_error(errors: list, source: str) -> str | None:
    """A value that fits no member of a union (e.g. u0: 'quasi_static' or numbers): one line listing the members."""
    e = errors[0]
    cut = next((i for i, x in enumerate(e["loc"]) if _is_tag(x) and not x.startswith("function-")), None)
    if cut is None:
        return None
    prefix = e["loc"][:cut]
    group = [x for x in errors if tuple(x["loc"][:cut]) == tuple(prefix) and len(x["loc"]) > cut]
    if len({x["loc"][cut] for x in group}) < 2:
        return None
    value = next((x.get("input") for x in group if len(x["loc"]) == cut + 1), e.get("input"))
    alts = []
    for x in group:
        sub = ".".join(str(y) for y in x["loc"][cut + 1:] if not _is_tag(y))
        msg = x["msg"].removeprefix("Value error, ")
        alt = f"{msg} (at {sub})" if sub else msg
        if alt not in alts:
            alts.append(alt)
    path = ".".join(str(x) for x in prefix)
    return f"{source}: {path} = {_fmt_value(value)}: fits none of the allowed forms: " + "; or ".join(alts)


def format_validation_error(err: ValidationError, source: str, model: type[BaseModel] = ExperimentConfig) -> str:
    """One line for the first error of a pydantic ValidationError."""
    e = err.errors()[0]
    if e["type"] != "extra_forbidden":
        union = _union_error(err.errors(), source)
        if union is not None:
            return union
    loc = tuple(x for x in e["loc"] if not (isinstance(x, str) and x.startswith("function-")))
    path = ".".join(str(x) for x in loc) or "(top level)"
    msg = e["msg"]
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
    if e["type"] == "extra_forbidden":
        names = _field_names(model, loc, _REFERENCE_KIND_OF.get(id(err)))
        close = difflib.get_close_matches(str(loc[-1]), names, n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        allowed = ", ".join(names)
        return f"{source}: {path}: unknown key{hint} (allowed here: {allowed})"
    if e["type"] == "missing":
        return f"{source}: {path}: required field is missing"
    more = f" (+{len(err.errors()) - 1} more)" if len(err.errors()) > 1 else ""
    if loc:
        return f"{source}: {path} = {_fmt_value(e.get('input'))}: {msg}{more}"
    return f"{source}: {msg}{more}"


#: limits on what a config, sweep file or --set value may hold (a config is a few kB)
MAX_FILE_BYTES = 1 << 20         # bytes of a config or sweep file
MAX_YAML_NODES = 200_000         # YAML nodes after alias expansion (an alias bomb expands to billions)
MAX_YAML_DEPTH = 64              # nesting of mappings and lists
MAX_EXPR_CHARS = 1000            # characters of one arithmetic expression ("pi/2")
MAX_EXPR_DEPTH = 200             # nesting of one expression's syntax tree (a 1,000-term sum is 1,000 deep)


def _check_nodes(root: yaml.Node, source: str, loader: yaml.SafeLoader) -> None:
    """Duplicate keys (both lines named), recursive aliases, nesting depth and the size after alias expansion.

    Works on the composed node graph (aliases are shared node objects), iteratively, in time linear in the
    number of distinct nodes, before anything is constructed or validated."""
    size: dict[int, int] = {}
    stack: list[tuple[yaml.Node, int, str, bool]] = [(root, 1, "", False)]
    on_path: set[int] = set()
    while stack:
        node, depth, path, leaving = stack.pop()
        nid = id(node)
        if leaving:
            on_path.discard(nid)
            kids = _children(node)
            size[nid] = 1 + sum(size[id(c)] for c in kids)
            if size[nid] > MAX_YAML_NODES:
                raise ConfigError(
                    f"{source}: {_short(path) or '(top level)'}: expands (through aliases) to more than "
                    f"{MAX_YAML_NODES} "
                    "YAML values; a file holds at most that many"
                )
            continue
        if nid in size:
            continue
        if nid in on_path:
            raise ConfigError(
                f"{source}: {_short(path) or '(top level)'}: a recursive alias (the value contains itself) at "
                f"line {node.start_mark.line + 1}"
            )
        if depth > MAX_YAML_DEPTH:
            raise ConfigError(f"{source}: {_short(path)}: nested more than {MAX_YAML_DEPTH} levels deep (line "
                              f"{node.start_mark.line + 1})")
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, int] = {}
            for k, _ in node.value:
                if not isinstance(k, yaml.ScalarNode) or k.tag == "tag:yaml.org,2002:merge":
                    continue
                key = _scalar_key(k, loader)
                line = k.start_mark.line + 1
                if key in seen:
                    where = f"{path}.{k.value}" if path else str(k.value)
                    raise ConfigError(f"{source}: {where}: duplicate key at line {line} (first at line {seen[key]}); "
                                      "each key may appear once in a mapping")
                seen[key] = line
        on_path.add(nid)
        stack.append((node, depth, path, True))
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                kp = str(k.value) if isinstance(k, yaml.ScalarNode) else "?"
                stack.append((k, depth + 1, path, False))
                stack.append((v, depth + 1, f"{path}.{kp}" if path else kp, False))
        elif isinstance(node, yaml.SequenceNode):
            for i, v in enumerate(node.value):
                stack.append((v, depth + 1, f"{path}.{i}" if path else str(i), False))


def _short(path: str) -> str:
    return path if len(path) <= 60 else path[:57] + "..."


def _children(node: yaml.Node) -> list:
    if isinstance(node, yaml.MappingNode):
        return [x for kv in node.value for x in kv]
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    return []


def _scalar_key(k: yaml.ScalarNode, loader: yaml.SafeLoader) -> Any:
    """What a scalar key constructs to (1 and 1.0 are the same key of a mapping), else its text."""
    try:
        v = loader.construct_object(k)
        hash(v)
        return v
    except Exception:  # noqa: BLE001 - an unusual scalar: compare by tag and text
        return (k.tag, k.value)


def parse_yaml(text: str, source: str) -> Any:
    """``yaml.safe_load`` with one-line errors and limits: duplicate keys rejected (both lines named), aliases may
    not expand beyond :data:`MAX_YAML_NODES` values, nesting beyond :data:`MAX_YAML_DEPTH` levels."""
    try:
        loader = yaml.SafeLoader(text)
        try:
            node = loader.get_single_node()
            if node is None:
                return None
            _check_nodes(node, source, loader)
            return loader.construct_document(node)
        finally:
            loader.dispose()
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark is not None else "unknown position"
        problem = " ".join(str(exc.problem or exc.context or exc.__class__.__name__).split())
        raise ConfigError(f"{source}: YAML syntax error at {where}: {problem}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: YAML error: {' '.join(str(exc).split())}") from None
    except RecursionError:
        raise ConfigError(f"{source}: YAML nested too deeply (at most {MAX_YAML_DEPTH} levels)") from None


def _clip(text: str, n: int = 100) -> str:
    """A --set as the error line names it: at most n characters."""
    return text if len(text) <= n else text[: n - 3] + "..."


def apply_override(raw: dict, assignment: str, source: str = "--set") -> None:
    """Apply ``key.path=value`` to the raw (unvalidated) mapping; list items by index."""
    if "=" not in assignment:
        raise ConfigError(f"{source}: {assignment!r}: expected key.path=value")
    key, _, value_text = assignment.partition("=")
    key = key.strip()
    if not key:
        raise ConfigError(f"{source}: {assignment!r}: empty key path")
    value = parse_yaml(value_text, f"{source} {key}")
    parts = key.split(".")
    cur: Any = raw
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        where = ".".join(parts[: i + 1])
        if isinstance(cur, list):
            try:
                idx = int(part)
            except ValueError:
                raise ConfigError(f"{source}: {where}: '{part}' is not a list index") from None
            if not -len(cur) <= idx < len(cur):
                raise ConfigError(f"{source}: {where}: index {idx} out of range (list has {len(cur)} items)")
            if last:
                cur[idx] = value
            else:
                cur = cur[idx]
        elif isinstance(cur, dict):
            if last:
                cur[part] = value
            else:
                if part not in cur or cur[part] is None:
                    cur[part] = {}
                cur = cur[part]
        else:
            raise ConfigError(f"{source}: {where}: cannot set a field inside a {type(cur).__name__} value")


def _override_for(err: ValidationError | list, overrides: list[str]) -> str | None:
    """The last --set whose key path is the failing field (a ValidationError or a path), inside it, or contains it."""
    loc = err if isinstance(err, list) else err.errors()[0]["loc"]
    loc = [str(x) for x in loc if not (isinstance(x, str) and x.startswith("function-"))]
    for ov in reversed(overrides):
        key = ov.partition("=")[0].strip().split(".")
        n = min(len(key), len(loc))
        if n and key[:n] == loc[:n]:
            return ov
    return None


def validate_raw(raw: Any, source: str, overrides: list[str] | None = None) -> ExperimentConfig:
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: the file must be a YAML mapping of fields, got {type(raw).__name__}")
    try:
        return ExperimentConfig.model_validate(raw)
    except ValidationError as err:
        ov = _override_for(err, overrides or [])
        # the key only: the value is in the message (and '[...]' would read as console markup)
        raise ConfigError(
            format_validation_error(err, f"{source} (--set {_clip(ov.partition('=')[0].strip())})" if ov else source)
        ) from None


def read_text_file(path: str | Path, limit: int | None = None) -> str:
    """The text of a config or sweep file, or one ConfigError line saying why it cannot be read: only regular files
    (a device, FIFO or socket is refused before it is opened) of at most ``limit`` bytes (:data:`MAX_FILE_BYTES`)."""
    import stat

    source = str(path)
    limit = MAX_FILE_BYTES if limit is None else limit
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ConfigError(f"{source}: file not found") from None
    except (PermissionError, NotADirectoryError, OSError) as exc:
        raise ConfigError(f"{source}: cannot read: {exc.__class__.__name__}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ConfigError(f"{source}: cannot read: IsADirectoryError")
    if not stat.S_ISREG(st.st_mode):
        kind = ("character device" if stat.S_ISCHR(st.st_mode) else "block device" if stat.S_ISBLK(st.st_mode)
                else "FIFO" if stat.S_ISFIFO(st.st_mode) else "socket" if stat.S_ISSOCK(st.st_mode) else "special file")
        raise ConfigError(f"{source}: is a {kind}, not a regular file")
    if st.st_size > limit:
        raise ConfigError(f"{source}: the file has {st.st_size} bytes; at most {limit} are read")
    try:
        with open(path, "rb") as fh:
            data = fh.read(limit + 1)
    except (IsADirectoryError, PermissionError, OSError) as exc:
        raise ConfigError(f"{source}: cannot read: {exc.__class__.__name__}") from None
    if len(data) > limit:  # grew while being read
        raise ConfigError(f"{source}: the file has more than {limit} bytes; at most {limit} are read")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{source}: cannot read: UnicodeDecodeError") from None


def load_config(path: str | Path, overrides: list[str] | None = None) -> LoadedConfig:
    """Read, override (``--set``) and validate an experiment file."""
    p = Path(path)
    source = str(path)
    text = read_text_file(p)
    raw = parse_yaml(text, source)
    if raw is None:
        raw = {}
    raw = copy.deepcopy(raw)
    for ov in overrides or []:
        if not isinstance(raw, dict):
            break
        apply_override(raw, ov, f"{source} (--set {_clip(ov)})")
    cfg = validate_raw(raw, source, overrides)
    lc = LoadedConfig(cfg, p.resolve(), text, raw, source=source)
    lc.overrides = list(overrides or [])
    return lc


def error_source(loaded: LoadedConfig, message: str) -> str | None:
    """How an error found after validation names its origin: the file, and the --set that gave the field it starts
    with."""
    src = getattr(loaded, "source", None)
    if not src:
        return None
    field = message.split(" ", 1)[0].rstrip(":")
    ov = _override_for(field.split("."), getattr(loaded, "overrides", [])) if field else None
    return f"{src} (--set {_clip(ov.partition('=')[0].strip())})" if ov else src


def config_from_dict(raw: dict, base_dir: str | Path | None = None, name: str = "experiment") -> LoadedConfig:
    """Validate a mapping built in Python (paths resolve against ``base_dir``)."""
    cfg = validate_raw(copy.deepcopy(raw), name)
    path = (Path(base_dir) / f"{name}.yaml").resolve() if base_dir is not None else None
    return LoadedConfig(cfg, path, yaml.safe_dump(raw, sort_keys=False), raw)
