"""An ILC experiment: config -> (plant, controller model, output, law, reference) -> iterations.

Iteration j = 0 .. J-1 applies ``u_j = w_j + u_fb`` (law (4), see :mod:`ilcrun.law.mixed`) from
``x_j(0) = x0``; ``w_0 = u0``; after trial j the feedforward of the next trial is
``w_{j+1} = u_j + Lff_j e_j``. The evaluation rollout, when configured, applies the newest learned
feedforward ``w_J`` (``evaluation_feedforward: last_update``, the default) or replays the last learning
trial's ``w_{J-1}`` (``last_trial``), with the feedback active and with the disturbances marked
``apply: evaluation`` or ``every``.

The controller's model ``ctrl`` is the config's robot; the simulated ``plant`` is the same object
unless ``plant:`` configures a model error (then the controller keeps computing D(x), L_f^i h, the
gains, the kappa rule and the quasi-static guess from ``ctrl`` only).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Literal

import numpy as np

from ilcrun.config import LoadedConfig
from ilcrun.experiment.build import build
from ilcrun.experiment.trials import ExperimentResult, run_trials
from ilcrun.law.mixed import MixedILCLaw
from ilcrun.loop.closed_loop import ClosedLoop
from ilcrun.loop.problem import ILCProblem
from ilcrun.loop.rollout import Disturbance, Rollout
from ilcrun.model.arm import ArmModel
from ilcrun.model.outputs import FrameOutput, LinearOutput
from ilcrun.reference.base import Reference
from ilcrun.rules.base import Rule

if TYPE_CHECKING:  # the result files (h5py) are imported by the commands that write one
    from ilcrun.results.run_writer import Provenance

__all__ = ["Experiment", "ExperimentResult"]


class Experiment:
    """An ILC experiment: the frozen :class:`ilcrun.loop.problem.ILCProblem` built from a validated config
    (:func:`ilcrun.experiment.build.build`), its learning rule, and the config it came from (provenance for the
    writers). It holds no analysis and no cache; its numbers are the problem's, read through the properties below.
    """

    loaded: LoadedConfig
    problem: ILCProblem
    rule: Rule | None

    def __init__(self, loaded: LoadedConfig):
        built = build(loaded)  # errors: one line naming the config file (ilcrun.experiment.build.build)
        self.loaded = loaded
        self.cfg = loaded.config  # provenance (what the writers store); the numerics read self.problem
        self.problem = built.problem
        self.rule = built.rule
        self.kappa_table = built.kappa_table  # (scale, stable, ||K - K_fb||) rows of the kappa rule, None without it

    def diagnosis(self):
        """The diagnosis along the path of this experiment (:func:`config_diagnosis`; cached per problem)."""
        return config_diagnosis(self.loaded, self.problem, self.kappa_table)

    @property
    def provenance(self) -> Provenance:
        """The run's name and its config as written and resolved, for the result file's header."""
        lc = self.loaded
        from ilcrun.results.run_writer import Provenance

        return Provenance(lc.name, lc.text, lc.resolved_json())

    # ------------------------------------------------------------------ the problem's parts
    @property
    def plant(self) -> ArmModel:
        return self.problem.plant

    @property
    def ctrl(self) -> ArmModel:
        return self.problem.ctrl

    @property
    def output(self) -> LinearOutput | FrameOutput:
        return self.problem.output

    @property
    def law(self) -> MixedILCLaw:
        return self.problem.law

    @property
    def reference(self) -> Reference:
        return self.problem.reference

    @property
    def r(self) -> int:
        return self.problem.r

    @property
    def dt(self) -> float:
        return self.problem.dt

    @property
    def N(self) -> int:
        return self.problem.N

    @property
    def t(self) -> np.ndarray:
        return self.problem.t

    @property
    def y_d(self) -> np.ndarray:
        return self.problem.y_d

    @property
    def q0(self) -> np.ndarray:
        return self.problem.q0

    @property
    def u0(self) -> np.ndarray | None:
        return self.problem.u0

    @property
    def u_lim(self) -> np.ndarray | None:
        return self.problem.u_lim

    @property
    def kappa(self) -> float:
        return self.problem.kappa

    @property
    def iterations(self) -> int:
        return self.problem.iterations

    @property
    def backend_asked(self) -> str:
        return self.problem.backend_asked

    @property
    def backend(self) -> str:
        """The backend its trials run on (``casadi`` or ``pinocchio``; ``simulation.backend`` resolved)."""
        return self.problem.backend

    def disturbances_for(self, j: int | None) -> list[Disturbance]:
        return self.problem.disturbances_for(j)

    def noise_for(self, j: int | None) -> np.ndarray | None:
        return self.problem.noise_for(j)

    def probe_noise(self, j: int, k: int) -> np.ndarray | None:
        return self.problem.probe_noise(j, k)

    def closed_loop(self) -> ClosedLoop:
        return self.problem.closed_loop()

    def model_loop(self) -> ClosedLoop:
        return self.problem.model_loop()

    def simulate(self, w: np.ndarray, disturbances: list[Disturbance], where: str,
                 noise_of: int | Literal["evaluation"] | None = None, check: bool = True,
                 noise: np.ndarray | None = None) -> Rollout:
        return self.problem.simulate(w, disturbances, where, noise_of, check, noise)

    def initial_feedforward(self) -> np.ndarray:
        return self.problem.initial_feedforward()

    def quasi_static_input(self, points: int = 401) -> np.ndarray:
        return self.problem.quasi_static_input(points)

    # ------------------------------------------------------------------ learning and running
    def next_feedforward(self, ro: Rollout, j: int) -> np.ndarray:
        """The learning update after trial ``j``: ``w_{j+1}`` from the recorded trial ``ro`` (its feedforward
        ``ro.u_ff`` is ``w_j``). Every learning rule enters the trial loop here: the paper's and the arimoto rule
        (law (4): ``w_{j+1} = u_j + Lff_j e_j``, :meth:`MixedILCLaw.next_feedforward`), and ``norm_optimal``,
        ``gradient``, ``model_free``, ``constrained`` (:class:`ilcrun.rules.base.Rule`: from the recorded trial and the
        controller's model; ``model_free`` runs its two extra rollouts through the core here)."""
        if self.rule is None:
            return self.law.next_feedforward(ro.u, ro.u_ff, ro.e, ro.D)
        return self.rule.update(self.problem, ro, j)

    @property
    def extra_rollouts(self) -> int:
        """Plant rollouts each learning update runs besides the trial (model_free: 2, the other rules 0)."""
        return 0 if self.rule is None else self.rule.extra_rollouts

    def run(self, on_rollout: Callable[[str, int | None, Rollout], None] | None = None,
            start: list[Rollout] | None = None) -> ExperimentResult:
        """Run the learning iterations and the evaluation (:func:`ilcrun.experiment.trials.run_trials` with one lane);
        ``on_rollout(kind, j, rollout)`` after each. ``start``: finished trials of an interrupted run to continue
        from."""
        cb = None if on_rollout is None else (lambda i, kind, j, ro: on_rollout(kind, j, ro))
        return run_trials([self], on_rollout=cb, start=[start] if start else None)[0]


def config_diagnosis(loaded: LoadedConfig, problem: ILCProblem, table=None):
    """:func:`ilcrun.analysis.diagnosis.diagnose` of ``problem`` with the config's kappa search grid (the scales the
    paper's law may take) and the kappa rule's ``table`` when the build ran it."""
    from ilcrun.analysis.diagnosis import diagnose

    ks = loaded.config.controller.kappa_search
    return diagnose(problem, np.linspace(ks.scale_min, ks.scale_max, ks.num), table)
