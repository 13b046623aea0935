"""The ILC problem: everything a trial needs, built once from a config (:func:`ilcrun.experiment.build.build_problem`)
and frozen.

An :class:`ILCProblem` holds the plant (the simulated arm), the controller's model ``ctrl`` (the plant itself unless
a model error is configured), the output map y = h(q), the law (4)-(6) with its gains already chosen, the reference
y_d on the grid ``t_k = k dt`` (k = 0 .. N-1), the start q0, the initial feedforward (a constant u0 or the
quasi-static input), the input limits, the divergence and decoupling bounds, the safety envelope (checked at every
sample of every trial of the plant, :class:`ilcrun.loop.checks.Envelope`), the disturbance schedule and the
measurement-noise streams. It is passed down to the closed-loop core, the analysis, the learning rules and the
writers; none of them reads the config. A different law is a different problem (:meth:`ILCProblem.with_law`).

Randomness is a function of the problem alone: the measurement noise of learning trial j is stream ``(seed, j + 1)``
of ``numpy.random.default_rng``, the evaluation rollout's stream ``(seed, 0)``, extra rollout k after trial j
``(seed, j + 1, k + 1)``; each is ``std_i * N(0, 1)`` on the i-th derivative of every output at every sample.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from ilcrun.law.basis import BSplineBasis
from ilcrun.law.feedback import feedback_target
from ilcrun.law.mixed import MixedILCLaw
from ilcrun.loop.checks import Envelope, check_trial_decoupling, displacement_samples
from ilcrun.loop.closed_loop import ClosedLoop
from ilcrun.loop.lanes import Lane
from ilcrun.loop.rollout import Disturbance, Rollout
from ilcrun.model.arm import ArmModel
from ilcrun.model.equilibrium import QuasiStaticPath, cached_quasi_static_input, quasi_static_input, quasi_static_path
from ilcrun.model.outputs import FrameOutput, LinearOutput
from ilcrun.reference.base import Reference


@dataclass(frozen=True)
class Bounds:
    """Divergence bounds of a trial (``|q_i| <= q_max``, ``|q'_i| <= dq_max``) and Assumption 1's thresholds on
    D(x): smallest singular value ``>= d_min``, condition number ``<= d_cond_max``."""

    q_max: float = 100.0
    dq_max: float = 1e4
    d_min: float = 0.0
    d_cond_max: float = float("inf")


@dataclass(frozen=True)
class ScheduledDisturbance:
    """A disturbance and when it acts: ``apply`` is ``every`` (every rollout), ``evaluation`` (the evaluation
    rollout only) or ``iterations`` (the learning trials listed in ``iterations``)."""

    disturbance: Disturbance
    apply: str
    iterations: tuple[int, ...] = ()

    def acts_in(self, j: int | None) -> bool:
        """Whether it acts in learning trial ``j`` (``None``: the evaluation rollout)."""
        return (self.apply == "every" or (j is None and self.apply == "evaluation")
                or (j is not None and self.apply == "iterations" and j in self.iterations))


@dataclass(frozen=True)
class Noise:
    """Measurement noise: standard deviation per derivative order (y, y', y'', ...) and the seed of its streams."""

    std: tuple[float, ...]
    seed: int

    def draw(self, shape: tuple[int, int, int], stream: list[int]) -> np.ndarray:
        """``std * N(0, 1)`` of shape (N, p, r + 1) from ``numpy.random.default_rng(stream)``."""
        rng = np.random.default_rng(stream)
        return rng.standard_normal(shape) * np.asarray(self.std)[None, None, :]


@dataclass(frozen=True, eq=False)
class ILCProblem:
    """One ILC problem (see the module docstring). Arrays are shared, never changed in place."""

    plant: ArmModel
    ctrl: ArmModel
    output: LinearOutput | FrameOutput
    law: MixedILCLaw
    reference: Reference
    dt: float
    q0: np.ndarray
    u0: np.ndarray | None                    # constant initial feedforward (None: the quasi-static input)
    u_lim: np.ndarray | None = None          # |u_i| <= u_lim_i (robot.effort_limits; None: no limits)
    bounds: Bounds = Bounds()
    iterations: int = 1                      # learning trials J
    evaluation: bool = False                 # an evaluation rollout after them
    evaluation_feedforward: str = "last_update"  # last_update (w_J) | last_trial (w_{J-1})
    kappa: float = float("inf")              # the stiffness bound ||K - K_fb|| <= kappa
    backend_asked: str = "auto"              # simulation.backend: auto | pinocchio | casadi
    jit: bool = False                        # simulation.jit
    disturbances: tuple[ScheduledDisturbance, ...] = ()
    noise: Noise | None = None
    reference_tf: float | None = None        # min_jerk: the motion's duration (the quasi-static input's instants)
    basis: BSplineBasis | None = None        # controller.learning.basis: w = Phi theta (None: w free per sample)
    envelope: Envelope | None = None         # the safety envelope of every trial (safety:; None: not checked)

    # ------------------------------------------------------------------ sizes and grid
    @property
    def y_d(self) -> np.ndarray:
        """The reference and its derivatives on the grid, (N, p, r + 1)."""
        return self.reference.y_d

    @property
    def N(self) -> int:
        return int(self.reference.y_d.shape[0])

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.N) * self.dt

    @property
    def r(self) -> int:
        """The output's relative degree (2 for y = h(q))."""
        return int(self.output.relative_degree)

    def with_law(self, law: MixedILCLaw) -> "ILCProblem":
        """The same problem under another law (e.g. another feedback scale)."""
        return replace(self, law=law)

    # ------------------------------------------------------------------ schedules
    def disturbances_for(self, j: int | None) -> list[Disturbance]:
        """Disturbances of learning iteration j, or of the evaluation rollout (j = None)."""
        return [s.disturbance for s in self.disturbances if s.acts_in(j)]

    def noise_for(self, j: int | None) -> np.ndarray | None:
        """Measurement noise of trial j (stream (seed, j + 1)) or of the evaluation rollout (stream (seed, 0))."""
        if self.noise is None:
            return None
        return self.noise.draw((self.N, self.output.p, self.r + 1), [self.noise.seed, 0 if j is None else j + 1])

    def probe_noise(self, j: int, k: int) -> np.ndarray | None:
        """Measurement noise of extra rollout k (0, 1, ...) after learning trial j: stream (seed, j + 1, k + 1)."""
        if self.noise is None:
            return None
        return self.noise.draw((self.N, self.output.p, self.r + 1), [self.noise.seed, j + 1, k + 1])

    # ------------------------------------------------------------------ the closed loop
    def lane(self, model: bool = False) -> Lane:
        """This problem as one lane of the core; with ``model`` the controller's model as the plant (what a
        model-based learning rule linearises: the controller cannot know the plant's error)."""
        b = self.bounds
        return Lane(self.ctrl if model else self.plant, self.ctrl, self.output, self.law, self.y_d, self.q0, self.dt,
                    b.q_max, b.dq_max, self.backend_asked, self.jit, self.u_lim, self.feedback_target(),
                    envelope=None if model else self.envelope)

    def feedback_target(self) -> np.ndarray | None:
        """x*(t) (N, 2n) a pd or state feedback tracks: the quasi-static path of the controller's model on the grid
        (:func:`ilcrun.law.feedback.feedback_target`, cached per process); None for the paper's feedback."""
        if self.law.state_gain is None:
            return None
        return feedback_target(self.ctrl, self.output, self.reference, self.t, self.q0, self.reference_tf)

    def closed_loop(self) -> ClosedLoop:
        """The one-lane closed loop of this problem (a new one each call: the problem keeps no state; the compiled
        functions a loop uses are built once per process by :mod:`ilcrun.loop.casadi_step`)."""
        return ClosedLoop([self.lane()])

    def model_loop(self) -> ClosedLoop:
        """The one-lane closed loop with the controller's model as the plant: what the model-based rules of
        :mod:`ilcrun.rules.base` linearise. Its Jacobians are the compiled step's exact ones whenever that step
        passes its check against Pinocchio, whatever ``simulation.backend`` chose for the trials (central
        differences of the Pinocchio step only where it does not), so that a learned update is the same on both
        backends: a difference step straddling a saturation limit, where the constrained rule puts the input,
        would give a slope of 1/2."""
        return ClosedLoop([self.lane(model=True)], backend="casadi" if self.backend_asked == "casadi" else "auto")

    @property
    def backend(self) -> str:
        """The backend its trials run on (``casadi`` or ``pinocchio``; ``simulation.backend`` resolved)."""
        return self.closed_loop().backend

    def simulate(self, w: np.ndarray, disturbances: list[Disturbance], where: str,
                 noise_of: int | Literal["evaluation"] | None = None, check: bool = True,
                 noise: np.ndarray | None = None) -> Rollout:
        """One rollout through the closed-loop core. ``noise_of``: whose measurement noise the law sees (trial j's
        stream, ``"evaluation"``'s, or None: no noise), unless ``noise`` gives it. With ``check`` a decoupling
        failure raises :class:`ilcrun.errors.RelativeDegreeError` where the law uses D^-1 (else the crossings are
        recorded on the rollout, :func:`ilcrun.loop.checks.check_trial_decoupling`)."""
        if noise is None and noise_of is not None:
            noise = self.noise_for(None if noise_of == "evaluation" else int(noise_of))
        ro = self.closed_loop().trial([w], [disturbances], [noise])[0]
        if check:
            b = self.bounds
            check_trial_decoupling(ro, self.law, b.d_min, b.d_cond_max, where, displacement_samples(disturbances))
        return ro

    # ------------------------------------------------------------------ the initial feedforward
    def quasi_static_input(self, points: int = 401) -> np.ndarray:
        """u_qs(t) of the controller's model along the reference
        (:func:`ilcrun.model.equilibrium.quasi_static_input`)."""
        return quasi_static_input(self.ctrl, self.output, self.reference, self.t, self.q0, self.reference_tf, points)

    def quasi_static_path(self, points: int = 401) -> QuasiStaticPath:
        """The quasi-static equilibria of the controller's model along the reference
        (:func:`ilcrun.model.equilibrium.quasi_static_path`)."""
        return quasi_static_path(self.ctrl, self.output, self.reference, self.t, self.q0, self.reference_tf, points)

    def initial_feedforward(self) -> np.ndarray:
        """w_0 (N, m): the configured constant u0, or the quasi-static input, computed once per process for each
        distinct controller model, output map, reference and grid (the points of a gain sweep share it;
        :func:`ilcrun.model.equilibrium.cached_quasi_static_input`). With a basis (``controller.learning.basis``)
        its least-squares projection onto the span, ``w_0 = Phi theta_0``, ``theta_0 = (Phi^T Phi)^-1 Phi^T u_0``
        (:mod:`ilcrun.law.basis`; :meth:`initial_projection_residual` is what the projection changed)."""
        w = self.initial_input()
        return w if self.basis is None else self.basis.project(w)

    def initial_input(self) -> np.ndarray:
        """u_0 (N, m) before any projection: the constant u0 or the (cached) quasi-static input."""
        if self.u0 is None:
            return cached_quasi_static_input(self.ctrl, self.output, self.reference, self.t, self.q0,
                                             self.reference_tf).copy()
        return np.tile(self.u0, (self.N, 1))

    def initial_projection_residual(self) -> np.ndarray | None:
        """Per input, the largest |u_0(t_k) - w_0(t_k)| [N m] of the projection onto the basis (None without one;
        0 up to rounding for a constant u0: constants are in the span)."""
        if self.basis is None:
            return None
        u = self.initial_input()
        return np.abs(u - self.basis.project(u)).max(axis=0)
