"""After (or before) a run: stability report, per-trial diagnostics and the convergence certificate."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ilcrun.analysis.certificate import Certificate, certify, pointwise_factors
from ilcrun.analysis.stability import StabilityReport, analyze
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


def analyze_run(problem: ILCProblem, result, rule=None) -> RunAnalysis:
    """Stability at the final equilibrium (solver started from the trials' end state), diagnostics, certificate
    about the last learning trial (``rule``: the experiment's optimisation-based rule, if any, see
    :func:`ilcrun.analysis.certificate.certify`)."""
    problems = []
    try:
        rep = analyze(problem, result)
    except IlcrunError as exc:
        rep, problems = None, [f"stability report: {exc}"]
    except NUMERIC_ERRORS as exc:
        rep, problems = None, [numeric_problem("stability report", exc)]
    diags = [pointwise_factors(problem.law, ro.D, ro.D_plant) for ro in result.iterations]
    cert = None
    if result.iterations:
        last = result.iterations[-1]
        j = len(result.iterations) - 1
        try:
            cert = certify(problem, last, np.nan_to_num(last.u_ff) if last.diverged else last.u_ff, rep,
                           about=f"iteration {j}", noise=last.noise, disturbances=problem.disturbances_for(j),
                           equilibrium_problem="; ".join(problems), rule=rule)
        except NUMERIC_ERRORS as exc:
            problems.append(numeric_problem("certificate", exc))
    return RunAnalysis(rep, cert, diags, problems)


def certify_config(problem: ILCProblem, rule=None) -> tuple[RunAnalysis, object]:
    """Before running: simulate trial 0 (u0, with the disturbances of iteration 0) and certify about it (``rule``: the
    experiment's optimisation-based rule, if any)."""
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
        cert = _certify_trial0(problem, ro, w, rep, problems, rule)
    except NUMERIC_ERRORS as exc:
        raise IlcrunError(numeric_problem("certificate", exc)) from None
    return RunAnalysis(rep, cert, [pointwise_factors(problem.law, ro.D, ro.D_plant)], problems), ro


def _certify_trial0(problem: ILCProblem, ro, w, rep, problems, rule=None):
    return certify(problem, ro, w, rep, about="trial 0", noise=ro.noise, disturbances=problem.disturbances_for(0),
                   equilibrium_problem="; ".join(problems), rule=rule)
