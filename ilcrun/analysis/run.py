"""After (or before) a run: stability report, per-trial diagnostics and the convergence certificate."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ilcrun.analysis.certificate import Certificate, certify, pointwise_factors
from ilcrun.analysis.stability import StabilityReport, analyze, path_stiffness
from ilcrun.errors import IlcrunError
from ilcrun.loop.problem import ILCProblem

#: what numpy and scipy raise when a model's numbers are finite but extreme (a matrix with inf or NaN entries after
#: an overflow, a singular linear system): caught where the analysis first meets them and reported in one line
NUMERIC_ERRORS = (np.linalg.LinAlgError, FloatingPointError, OverflowError, ZeroDivisionError, ValueError)


def numeric_problem(what: str, exc: BaseException) -> str:
    why = " ".join(f"{exc.__class__.__name__}: {exc}".split())
    return (f"{what}: not computable, the linearised closed loop is not finite or singular ({why[:200]}); the model's "
            "or the law's numbers are too extreme (stiffness, damping, armature, output.C, gains)")


@dataclass
class RunAnalysis:
    stability: StabilityReport | None
    certificate: Certificate | None
    diagnostics: list[dict] = field(default_factory=list)  # one per learning iteration
    problems: list[str] = field(default_factory=list)      # what could not be computed, and why
    evaluation_stiffness: dict | None = None               # path_stiffness of the evaluation rollout
    kappa: float = float("nan")

    def stiffness_exceeded(self) -> list[str]:
        """One line per place where ||K - K_fb|| exceeds kappa: the final equilibrium, a trial's path, the
        evaluation's path (empty when the bound holds everywhere it was evaluated)."""
        out = []
        k = self.kappa if np.isfinite(self.kappa) else (self.stability.kappa if self.stability is not None else np.nan)
        if self.stability is not None and not self.stability.stiffness_ok:
            out.append(f"||K - K_fb|| = {self.stability.stiffness_distance:.4g} > kappa = {k:g} at the final "
                       "equilibrium")
        bad = [(j, d) for j, d in enumerate(self.diagnostics) if d.get("stiffness_max", 0.0) > k]
        if bad:
            j, d = max(bad, key=lambda x: x[1]["stiffness_max"])
            out.append(f"||K - K_fb|| along the path exceeds kappa = {k:g} in {len(bad)} of {len(self.diagnostics)} "
                       f"trial(s), largest {d['stiffness_max']:.4g} in trial {j} at t = {d['stiffness_max_t']:.3f} s")
        ev = self.evaluation_stiffness
        if ev is not None and ev["stiffness_max"] > k:
            out.append(f"||K - K_fb|| along the evaluation rollout (with its disturbance) reaches "
                       f"{ev['stiffness_max']:.4g} > kappa = {k:g} at t = {ev['stiffness_max_t']:.3f} s")
        return out


def analyze_run(problem: ILCProblem, result, rule=None, updates: int | None = None) -> RunAnalysis:
    """Stability at the final equilibrium (solver started from the trials' end state), diagnostics, certificate
    about the last learning trial (``rule``: the experiment's learning rule, None for the law's own update; the
    prediction "after" iterates ``updates`` more updates, default the configured iterations: what ``ilcrun continue``
    by that many would reach)."""
    problems = []
    try:
        rep = analyze(problem, result)
    except IlcrunError as exc:
        rep, problems = None, [f"stability report: {exc}"]
    except NUMERIC_ERRORS as exc:
        rep, problems = None, [numeric_problem("stability report", exc)]
    diags = [pointwise_factors(problem.law, ro.D, ro.D_plant) for ro in result.iterations]
    ev_stiff = None
    try:
        for j, (d, ro) in enumerate(zip(diags, result.iterations)):
            d.update(path_stiffness(problem, ro, problem.disturbances_for(j)))
        if result.evaluation is not None:
            ev_stiff = path_stiffness(problem, result.evaluation, problem.disturbances_for(None))
    except NUMERIC_ERRORS as exc:
        problems.append(numeric_problem("stiffness along the path", exc))
        for d in diags:
            d.pop("stiffness_max", None), d.pop("stiffness_max_t", None), d.pop("stiffness_every", None)
    cert = None
    if result.iterations:
        last = result.iterations[-1]
        j = len(result.iterations) - 1
        try:
            cert = certify(problem, last, np.nan_to_num(last.u_ff) if last.diverged else last.u_ff, rep,
                           about=f"iteration {j}", noise=last.noise, disturbances=problem.disturbances_for(j),
                           equilibrium_problem="; ".join(problems), rule=rule, j=j,
                           updates=problem.iterations if updates is None else updates,
                           rms_reference=float(result.iterations[0].rms))
        except NUMERIC_ERRORS as exc:
            problems.append(numeric_problem("certificate", exc))
    return RunAnalysis(rep, cert, diags, problems, ev_stiff, problem.kappa)


def certify_config(problem: ILCProblem, rule=None,
                   tolerance: float | None = None) -> tuple[RunAnalysis, object]:
    """Before running: simulate trial 0 (u0, with the disturbances of iteration 0) and certify about it (``rule``: the
    experiment's learning rule, None for the law's own update)."""
    w = problem.initial_feedforward()
    ro = problem.simulate(w, problem.disturbances_for(0), "trial 0", 0)
    problems = []
    try:
        rep = analyze(problem, None)
    except IlcrunError as exc:
        rep, problems = None, [f"stability report: {exc}"]
    except NUMERIC_ERRORS as exc:
        rep, problems = None, [numeric_problem("stability report", exc)]
    try:
        cert = _certify_trial0(problem, ro, w, rep, problems, rule, tolerance)
    except NUMERIC_ERRORS as exc:  # a verdict about trial 0 (exit 1), not bad input
        from ilcrun.analysis.certificate import not_computable

        cert = not_computable(problem, ro, "trial 0", " ".join(f"{type(exc).__name__}: {exc}".split()))
    diag = pointwise_factors(problem.law, ro.D, ro.D_plant)
    try:
        diag.update(path_stiffness(problem, ro, problem.disturbances_for(0)))
    except NUMERIC_ERRORS as exc:
        problems.append(numeric_problem("stiffness along the path", exc))
    return RunAnalysis(rep, cert, [diag], problems, None, problem.kappa), ro


def _certify_trial0(problem: ILCProblem, ro, w, rep, problems, rule=None, tolerance: float | None = None):
    return certify(problem, ro, w, rep, about="trial 0", noise=ro.noise, disturbances=problem.disturbances_for(0),
                   equilibrium_problem="; ".join(problems), rule=rule, j=0, tolerance=tolerance)
