"""The whole experiment file: :class:`ExperimentConfig`, its sections and the checks that span them.

The checks across sections (after every field is valid):

* dt divides the horizon, horizon / dt <= :data:`~ilcrun.config.budget.MAX_STEPS`;
* min_jerk reference: tf <= horizon;
* periodic reference: horizon = repetitions x period (derived when omitted), dt divides the period; point_to_point:
  each move spans at least :data:`~ilcrun.config.budget.MIN_MOVE_SAMPLES` steps; sines: the highest harmonic K / period
  is below the Nyquist frequency 1/(2 dt) and K x rows x samples <= :data:`~ilcrun.config.budget.MAX_SINE_TERMS`;
* Q-filter: cut-off below 1/(2 dt), more than 3 (order + 1) samples per trial (filtfilt's padding);
* learning basis: only with the optimisation-based rules, knot spacing between dt and the horizon;
* disturbances: t within the horizon, their iterations within 0 .. iterations - 1 (listed once, only with
  ``apply: iterations``).
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import Field, StrictBool, ValidationError, field_validator, model_validator

from ilcrun.config.budget import MAX_SINE_TERMS, MAX_STEPS, MIN_MOVE_SAMPLES
from ilcrun.config.numbers import Int, Num, NumList, integral, parse_number
from ilcrun.config.references import AnyReference, PeriodicReference, ReferenceConfig, without_reference_tags
from ilcrun.config.sections import (
    ControllerConfig,
    DisturbanceConfig,
    DivergenceConfig,
    NoiseConfig,
    OutputConfig,
    PlantConfig,
    RobotConfig,
    SafetyConfig,
    SimulationConfig,
    Strict,
)


class ExperimentConfig(Strict):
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
    evaluation: StrictBool = Field(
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
    safety: SafetyConfig = Field(
        default_factory=SafetyConfig, description="The safety envelope of every trial (joint position, velocity and "
        "input bounds; by default the URDF's limits capped at one turn and 30 rad/s, and robot.effort_limits).")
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
            clean = without_reference_tags(err)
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
                reps = integral(raw["reference"].get("repetitions"))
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
        basis = self.controller.learning.basis
        if basis is not None:
            h = basis.knot_spacing
            if self.controller.feedforward.rule in ("paper", "arimoto"):
                raise ValueError(f"controller.learning.basis: the {self.controller.feedforward.rule} rule learns per "
                                 "sample; a basis is for the rules norm_optimal, gradient, model_free, constrained "
                                 "(or remove the basis)")
            if h > self.horizon * (1 + 1e-12):
                raise ValueError(f"controller.learning.basis.knot_spacing = {h:g}: longer than the horizon "
                                 f"{self.horizon:g} s; allowed: dt = {self.dt:g} .. horizon = {self.horizon:g} s")
            if h < self.dt * (1 - 1e-12):
                raise ValueError(f"controller.learning.basis.knot_spacing = {h:g}: shorter than the step dt = "
                                 f"{self.dt:g} s (coefficients without samples); allowed: dt = {self.dt:g} .. "
                                 f"horizon = {self.horizon:g} s")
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

