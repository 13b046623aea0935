"""The kappa gain rule (``controller.gain_rule: kappa``): choose the feedback scale Gamma_fb of law (6) from the
closed loop's stability at the final equilibrium and the stiffness bound ||K - K_fb|| <= kappa. With a pd or state
feedback (:mod:`ilcrun.law.feedback`) Gamma is the scale of its gain, ``u_fb = -Gamma K_s (x - x*)`` (pd: Gamma Kp,
Gamma Kd; state: Gamma K_s), on the positive part of the same grid, so that ||K - K_fb|| = Gamma max kp (pd) or
Gamma ||S K_s[:, :n]||_2 (state).

For each scale g on the grid ``linspace(scale_min, scale_max, num)`` (those where ``I + g Ups_r`` is invertible),
the law with Gamma_fb = g is linearised as configured at the final equilibrium of the controller's model
(:func:`ilcrun.analysis.stability.analyze_law`); the rule picks the g of largest |g| whose closed loop is stable
with ``||K - K_fb||_2 <= kappa`` (``K_fb = K - S F_q``, see :mod:`ilcrun.analysis.stability`). It is a step of
building a problem (:func:`ilcrun.experiment.build.build_problem`), not a side effect of running one.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np

from ilcrun.analysis.stability import StabilityReport, analyze_law, final_guess, linearise_rest_many
from ilcrun.errors import VerdictError
from ilcrun.model.equilibrium import find_equilibrium, open_loop

if TYPE_CHECKING:
    from ilcrun.loop.problem import ILCProblem


def kappa_table(problem: ILCProblem, scales: Sequence[float] | np.ndarray,
                law=None) -> list[tuple[float, bool, float, "StabilityReport"]]:
    """(scale, stable, ||K - K_fb||, report) of ``law`` (default the experiment's) with each feedback scale, the
    closed loop linearised as configured at the final equilibrium of the controller's model (the plant is unknown to
    the controller). Scales where ``I + Gamma Ups_r`` is singular are left out; for a pd or state feedback
    (:mod:`ilcrun.law.feedback`) the scale is the generic gain scale Gamma of ``u_fb = -Gamma K_s (x - x*)`` and the
    scales <= 0 are left out."""
    law = problem.law if law is None else law
    kappa = problem.kappa
    guess, source = final_guess(problem, None)
    y_f = problem.y_d[-1, :, 0]
    ctrl = problem.ctrl  # the controller can only tune on its own model
    eq = find_equilibrium(ctrl, problem.output, y_f, guess, source)
    Ur = law.ups_fb[problem.r]
    if law.fb_kind == "paper":
        gs = [float(g) for g in scales if abs(np.linalg.det(np.eye(problem.plant.m) + g * Ur)) >= 1e-9]
    else:  # pd / state: the scale multiplies Kp, Kd or K_s; zero is no feedback, a negative one reverses its sign
        gs = [float(g) for g in scales if g > 0]
    if not gs:
        return []
    laws = [law.with_feedback_scale(g) for g in gs]
    lins = linearise_rest_many(ctrl, ctrl, problem.output, laws, eq.q, eq.u, y_f, problem.dt, problem.backend_asked)
    ol = open_loop(ctrl, problem.output, eq.q)
    eig_open = np.linalg.eigvals(ol[0])
    eig_open = eig_open[np.lexsort((eig_open.imag, eig_open.real))]  # one open loop for every scale
    rows = []
    for g, lw, lin in zip(gs, laws, lins):
        rep = analyze_law(ctrl, ctrl, problem.output, lw, eq, y_f, kappa, problem.r, problem.dt,
                          backend=problem.backend_asked, lin=lin, open_loop_at=ol, eig_open=eig_open)
        rows.append((g, bool(rep.stable_closed), float(rep.stiffness_distance), rep))
    return rows


def kappa_rule(problem: ILCProblem, scale_min: float, scale_max: float,
               num: int) -> tuple[float, StabilityReport, list[tuple[float, bool, float]]]:
    """gain_rule 'kappa': the Gamma_fb of largest |Gamma| on the grid whose closed loop, linearised as configured
    (the core's step with the configured loop resolution, Q-filter aside, at dt), is stable at the final
    equilibrium with ||K - K_fb|| <= kappa (:func:`kappa_table`).

    Returns (scale, report at that scale, [(scale, stable, distance) for every grid point]).
    Raises :class:`ilcrun.errors.VerdictError` (a verdict, exit 1: no scale of the paper's law can do it) if no grid
    point qualifies, with the problem and the table.
    """
    kappa = problem.kappa
    rows = kappa_table(problem, np.linspace(scale_min, scale_max, num))
    best = None
    for g, stable, _dist, rep in rows:
        if stable and rep.stiffness_ok and (best is None or abs(g) > abs(best[0])):
            best = (g, rep)
    if best is None:
        stable_d = [d for _g, st, d, _ in rows if st]
        table = [(g, st, d) for g, st, d, _ in rows]
        kind = problem.law.fb_kind
        if kind != "paper":
            extra = (f"; the smallest ||K - K_fb|| of a stabilising scale is {min(stable_d):.3g}" if stable_d
                     else "; no scale on the grid stabilises it")
            raise VerdictError(
                f"controller.gain_rule = 'kappa': no {kind} feedback scale in ({max(scale_min, 0):g}, {scale_max:g}] "
                f"({num} points) makes the final equilibrium stable with ||K - K_fb|| <= kappa = {kappa:g}{extra}",
                problem=problem, table=table)
        raise VerdictError(
            f"controller.gain_rule = 'kappa': no feedback scale in [{scale_min:g}, {scale_max:g}] ({num} "
            f"points) makes the final equilibrium of the loop '{problem.law.loop}' stable with ||K - K_fb|| <= "
            f"kappa = {kappa:g} ("
            + (f"the smallest ||K - K_fb|| of a stabilising scale is {min(stable_d):.3g}" if stable_d
               else "no scale on the grid stabilises it") + ")",
            problem=problem, table=table,
        )
    return best[0], best[1], [(g, st, d) for g, st, d, _ in rows]
