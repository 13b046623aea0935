"""``ilcrun tune`` beyond the paper's law: feedback kinds, learning rules and the feedforward basis, within kappa and
the safety envelope, certified.

Where the paper's family (4)-(6) cannot work (its feedback and its feedforward gain need D^-1, and D(x) crosses zero
along the motion; or no feedback scale of the family stabilises the final pose within kappa; or its laws leave the
safety envelope), :func:`family_search` searches the wider family:

E. Path facts (:func:`path_facts`): the quasi-static poses q*(t) of the controller's model along the reference
   (:func:`ilcrun.model.equilibrium.quasi_static_path`) and ``det D(q*)`` with ``D = J M^-1 S`` there; a sign change
   is a D crossing: the laws that use D^-1 (feedback kind ``paper``, feedforward rule ``paper``) are left out. The
   one-line findings of :func:`ilcrun.analysis.diagnosis.diagnose` (when present) explain a failure.
F. Feedback (:func:`feedback_candidates`): none (kept only if the final pose is open-loop stable), ``pd`` with
   ``kp = f kappa`` (``||K - K_fb|| = max kp``, f in :data:`PD_FRACTIONS`) and ``kd = c kp`` (c in :data:`PD_KD`
   [s]), ``state`` by LQR at the final equilibrium (q = 1, r in :data:`LQR_R`); each linearised at the final
   equilibrium of the controller's model (:func:`ilcrun.analysis.stability.analyze`); kept: stable closed loop with
   ``||K - K_fb|| <= kappa``. None kept: exit with the binding constraint (the smallest ``||K - K_fb||`` of a
   stabilising gain of each kind, the grid running past kappa to find it).
G. Screening: each kept feedback with norm-optimal learning on the position error (``Ups_ff = [1, 0, 0]``,
   Q = 1, S = 1e-2, per sample); the :data:`FB_KEEP` best that stay in the envelope go on.
H. Learning rules over the kept feedback: norm-optimal with the B-spline basis (knot spacing
   ``T_ref / KNOTS_PER_MOTION``, T_ref the reference's time scale: the min-jerk tf, else the horizon / 5), norm-optimal
   with S = 0.1, gradient (beta auto), constrained (when input limits are given), arimoto (``Kp = 0.5 / G0`` from the
   static gain G0 at the final equilibrium, 2 Hz Q-filter) and, without a D crossing, the paper's rule (6) on the
   acceleration error; in batches while the budget lasts, stopping as soon as a law ends at or below
   :data:`TARGET_RMS`.
I. Confirmation: the laws that learn (complete, every trial inside the safety envelope, final RMS at most
   LEARN_FACTOR x trial 0's), best first, are certified (:func:`ilcrun.analysis.run.certify_config` with the rule:
   spectral radius and transient growth of the trial map, closed loop stable, ``||K - K_fb|| <= kappa``); the first
   that converges is returned.

Safety envelope: every recorded trial is checked at every sample
(:func:`ilcrun.tuning.candidates.envelope_violation`) against the problem's envelope (``safety:``, the URDF's limits
capped at one turn by default; the core stops a trial that leaves it, status ``unsafe``). A law with any trial outside
is never returned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ilcrun.errors import IlcrunError
from ilcrun.tuning.candidates import envelope, envelope_violation  # noqa: F401 - the envelope of stage I, re-exported

#: the acceptance tolerance [rad]: a search stops looking further once a law ends at or below it
TARGET_RMS = 2e-3
PD_FRACTIONS = (1.0, 0.5)
PD_KD = (0.05, 0.2, 1.0)
#: pd gains past kappa, tried only to name the binding constraint when none within kappa stabilises
PD_BEYOND = (1.5, 2.0, 3.0, 5.0, 8.0)
LQR_R = (1.0, 100.0)
LQR_BEYOND = (0.1, 0.01, 0.001)
#: relative accuracy of the smallest stabilising pd gain named when none within kappa stabilises
BISECT_REL = 0.02
FB_KEEP = 2
#: conjugate-gradient iterations and tolerance of the norm-optimal solves of the candidates (the rule's defaults are
#: 60 and 1e-8: a search of many laws cannot afford them, and a trial's update needs no more)
CG_ITERATIONS = 20
CG_TOL = 1e-6
KNOTS_PER_MOTION = 60
FAMILY_BATCH = 6
#: share of the budget after which no new batch of learning runs starts (the rest is kept for certifying)
RUN_SHARE = 0.8
CONFIRM = 4


@dataclass
class PathFacts:
    """What the search needs to know of the path before running anything."""

    d_crossing: tuple[float, float] | None = None   # (time [s], y) of the first sign change of det D along the path
    findings: list[str] = field(default_factory=list)  # the diagnosis's one-line causes (when the module is present)
    open_loop_growth: float | None = None   # largest real part of the final pose's open-loop eigenvalues [1/s]
    rhp_zero: float | None = None           # largest real part of a finite transmission zero at the final pose [1/s]

    @property
    def paper_possible(self) -> bool:
        return self.d_crossing is None


def path_facts(exp) -> PathFacts:
    """det D(q*(t)) along the quasi-static path of the controller's model (module docstring, E) and the diagnosis
    lines."""
    from ilcrun.model.equilibrium import quasi_static_path

    facts = PathFacts()
    pb = exp.problem
    arm = exp.ctrl
    tf = getattr(exp.cfg.reference, "tf", None) if exp.cfg.reference.kind == "min_jerk" else None
    try:
        path = quasi_static_path(arm, exp.output, pb.reference, pb.t, pb.q0, tf, points=201)
        dets = []
        for q in path.q:
            _, J, _ = exp.output.evaluate(arm, q, np.zeros(arm.n))
            D = J @ np.linalg.solve(arm.mass_matrix(q), arm.S)
            dets.append(float(np.linalg.det(D)) if D.shape[0] == D.shape[1] else float("nan"))
        d = np.asarray(dets)
        s = np.sign(d)
        ch = np.nonzero((s[:-1] * s[1:]) < 0)[0]
        if len(ch):
            i = int(ch[0])
            facts.d_crossing = (float(path.at[i + 1]), float(np.ravel(path.y[i + 1])[0]))
    except (IlcrunError, np.linalg.LinAlgError, ValueError):
        pass
    try:
        from ilcrun.analysis import diagnosis

        dg = diagnosis.diagnose(pb)
        facts.findings = [str(f) for f in dg.findings]
        if len(dg.crossings) and facts.d_crossing is None:
            facts.d_crossing = (float(dg.crossings[0][0]), float(dg.crossings[0][1]))
        if len(dg.eig_open_final):
            facts.open_loop_growth = float(np.max(np.real(dg.eig_open_final)))
        z = np.asarray(dg.zeros_final)
        if z.size and np.isfinite(z).any():
            facts.rhp_zero = float(np.max(np.real(z[np.isfinite(z)])))
    except (ImportError, AttributeError, IlcrunError, np.linalg.LinAlgError, ValueError):
        pass
    return facts


def facts_words(facts: PathFacts) -> str:
    """'the output is non-minimum phase with a zero at +6.35 1/s, the final pose is open-loop unstable (+3.3 1/s),
    D crosses zero at t = 2.49 s' (what applies), or ''."""
    parts = []
    if facts.rhp_zero is not None and facts.rhp_zero > 0:
        parts.append(f"the output is non-minimum phase with a zero at +{facts.rhp_zero:.3g} 1/s at the final pose")
    if facts.open_loop_growth is not None and facts.open_loop_growth > 0:
        parts.append(f"the final pose is open-loop unstable (+{facts.open_loop_growth:.3g} 1/s)")
    if facts.d_crossing is not None:
        parts.append(f"D(q*) crosses zero at t = {facts.d_crossing[0]:.3g} s (y = {facts.d_crossing[1]:.3g})")
    return ", ".join(parts)


# ---------------------------------------------------------------------------------------------------- candidates
def _pd(kp: float, kd: float) -> dict:
    return {"enabled": True, "kind": "pd", "kp": float(round(kp, 6)), "kd": float(round(kd, 6)),
            "upsilon": [1.0, 1.0, 1.0], "scale": 1.0, "loop": "model"}


def _state(r: float) -> dict:
    return {"enabled": True, "kind": "state", "lqr": {"q": 1.0, "r": float(r)}, "upsilon": [1.0, 1.0, 1.0],
            "scale": 1.0, "loop": "model"}


NO_FEEDBACK = {"enabled": False, "upsilon": [1.0, 1.0, 1.0], "scale": 1.0, "loop": "model"}


def fb_label(fb: dict) -> str:
    if not fb.get("enabled", True):
        return "no feedback"
    kind = fb.get("kind", "paper")
    if kind == "pd":
        return f"pd kp {fb['kp']:g} kd {fb['kd']:g}"
    if kind == "state":
        return f"state LQR q {fb['lqr']['q']:g} r {fb['lqr']['r']:g}"
    return f"paper {fb.get('loop')}, Ups_fb {fb.get('upsilon')} x {fb.get('scale')}"


def ff_label(c: dict) -> str:
    ff = c["feedforward"]
    rule = ff.get("rule", "paper")
    basis = (c.get("learning") or {}).get("basis")
    extra = ""
    if rule in ("norm_optimal", "constrained"):
        extra = f" S {(c.get('learning') or {}).get('S', 1e-2):g}"
    q = c.get("qfilter")
    return (f"{rule} on Ups_ff {ff['upsilon']}{extra}, basis "
            f"{'none' if basis is None else 'bspline ' + format(basis['knot_spacing'], 'g') + ' s'}"
            f"{'' if q is None else ', Q ' + format(q['cutoff'], 'g') + ' Hz'}")


def controller(fb: dict, rule: str, upsilon: list, S: float | None = None, basis: dict | None = None,
               cutoff: float | None = None, eps: float = 0.4, scale: float = 1.0) -> dict:
    c: dict[str, Any] = {"epsilon": eps, "gain_rule": "paper", "feedback": dict(fb),
                         "feedforward": {"enabled": True, "rule": rule, "upsilon": list(upsilon),
                                         "scale": float(scale)}}
    learning: dict[str, Any] = {}
    if rule in ("norm_optimal", "constrained"):
        learning.update(cg_iterations=CG_ITERATIONS, cg_tol=CG_TOL)
    if S is not None:
        learning["S"] = S
    if basis is not None:
        learning["basis"] = basis
    if learning:
        c["learning"] = learning
    if cutoff is not None:
        c["qfilter"] = {"order": 2, "cutoff": float(cutoff), "apply": "input"}
    return c


def feedback_candidates(build: Callable[[dict], Any], kappa: float, searched: list[str],
                        open_loop_stable: bool | None) -> list[tuple[dict, float]]:
    """The stabilising feedback laws within kappa (module docstring, F): [(section, ||K - K_fb||)], best margin first.

    ``build(fb)`` returns the Experiment of the problem with feedback ``fb`` (and a default feedforward).
    Raises TuneErrorLike (IlcrunError) naming the binding constraint when none qualifies."""
    from ilcrun.analysis.stability import analyze

    rows: list[tuple[str, dict, bool, float]] = []   # (kind, fb, stable, distance)

    def check(kind: str, fb: dict) -> None:
        try:
            rep = analyze(build(fb).problem, None)
        except (IlcrunError, np.linalg.LinAlgError, ValueError, FloatingPointError):
            return
        rows.append((kind, fb, bool(rep.stable_closed), float(rep.stiffness_distance)))

    check("none", NO_FEEDBACK)
    for f in PD_FRACTIONS:
        for c in PD_KD:
            check("pd", _pd(f * kappa, c * f * kappa))
    for r in LQR_R:
        check("state", _state(r))
    ok = [(fb, d) for kind, fb, st, d in rows if st and d <= kappa * (1 + 1e-9)]
    searched.append(
        f"feedback: none, pd kp = f kappa (f in {list(PD_FRACTIONS)}) with kd = c kp (c in {list(PD_KD)} s), state "
        f"by LQR at the final equilibrium (q = 1, r in {list(LQR_R)}); {len(ok)} of {len(rows)} stable at the final "
        f"equilibrium with ||K - K_fb|| <= kappa = {kappa:g}")
    if ok:
        return ok
    # nothing within kappa: look past it for the binding constraint
    base = max(kappa, 0.1)
    for f in PD_BEYOND:
        for c in PD_KD:
            check("pd", _pd(f * base, c * f * base))
    for r in LQR_BEYOND:
        check("state", _state(r))
    # the pd threshold by bisection on kp (kd = c kp of the smallest stabilising grid gain): the stiffness the
    # feedback must add at least, to BISECT_REL of it
    pd_ok = [(dd, fb) for k, fb, st, dd in rows if k == "pd" and st]
    if pd_ok:
        hi, fb_hi = min(pd_ok, key=lambda t: t[0])
        c = fb_hi["kd"] / fb_hi["kp"] if fb_hi["kp"] else 0.0
        lo = max([dd for k, fb, st, dd in rows if k == "pd" and not st and dd < hi] + [0.0])
        while hi - lo > BISECT_REL * hi:
            mid = 0.5 * (lo + hi)
            n_before = len(rows)
            check("pd", _pd(mid, c * mid))
            if len(rows) == n_before:  # not computable: stop at what is known
                break
            if rows[-1][2]:
                hi = rows[-1][3]
            else:
                lo = mid
    parts = []
    for kind, what in (("pd", "pd"), ("state", "state (LQR)")):
        d = [dd for k, _, st, dd in rows if k == kind and st]
        if d:
            parts.append(f"the smallest ||K - K_fb|| of a stabilising {what} gain is {min(d):.3g}")
        else:
            parts.append(f"no {what} gain tried stabilises it")
    none_row = [st for k, _, st, _ in rows if k == "none"]
    ol = ("the final pose is open-loop unstable" if (none_row and not none_row[0]) or open_loop_stable is False
          else "without feedback the final pose is not stable")
    raise IlcrunError(f"no stabilising feedback within kappa = {kappa:g}: {ol}, and {'; '.join(parts)} (pd kp up to "
                      f"{PD_BEYOND[-1] * base:g}, state LQR r down to {LQR_BEYOND[-1]:g}); raise controller.kappa, "
                      "stiffen the springs or choose a smaller motion")


def rule_variants(fb: dict, facts: PathFacts, u_lim, basis_ok: bool, knot: float, G0: float | None,
                  cutoff_ok: bool) -> list[dict]:
    """The learning laws of stage H for one feedback, in the order they are tried."""
    out = []
    if basis_ok:
        out.append(controller(fb, "norm_optimal", [1.0, 0.0, 0.0], basis={"kind": "bspline",
                                                                           "knot_spacing": knot, "degree": 3}))
    out.append(controller(fb, "norm_optimal", [1.0, 0.0, 0.0], S=0.1))
    out.append(controller(fb, "gradient", [1.0, 0.0, 0.0]))
    if u_lim is not None:
        out.append(controller(fb, "constrained", [1.0, 0.0, 0.0]))
        if basis_ok:
            out.append(controller(fb, "constrained", [1.0, 0.0, 0.0], basis={"kind": "bspline",
                                                                              "knot_spacing": knot, "degree": 3}))
    if G0 is not None and np.isfinite(G0) and abs(G0) > 1e-9:
        out.append(controller(fb, "arimoto", [float(round(0.5 / G0, 6)), 0.0], cutoff=2.0 if cutoff_ok else None))
    if facts.paper_possible:
        out.append(controller(fb, "paper", [0.0, 0.0, 1.0], cutoff=2.0 if cutoff_ok else None))
    return out


def static_gain(exp) -> float | None:
    """G0 = J (K + dG/dq)^-1 S at the final equilibrium of the controller's model (m = p = 1 only; else None)."""
    from ilcrun.analysis.stability import final_guess
    from ilcrun.model.equilibrium import find_equilibrium, gravity_jacobian

    arm = exp.ctrl
    if arm.m != 1:
        return None
    try:
        guess, src = final_guess(exp.problem, None)
        q = find_equilibrium(arm, exp.output, exp.y_d[-1, :, 0], guess, src).q
        _, J, _ = exp.output.evaluate(arm, q, np.zeros(arm.n))
        G0 = J @ np.linalg.solve(np.diag(arm.K) + gravity_jacobian(arm, q), arm.S)
    except (IlcrunError, np.linalg.LinAlgError, ValueError):
        return None
    return float(G0[0, 0])


def reference_time_scale(cfg) -> float:
    """T_ref: the min-jerk motion's tf, else the horizon / 5."""
    ref = cfg.reference
    if ref.kind == "min_jerk" and getattr(ref, "tf", None):
        return float(ref.tf)
    return float(cfg.horizon) / 5.0


def knot_spacing(cfg) -> float:
    """The B-spline knot spacing of stage H: T_ref / KNOTS_PER_MOTION, at least 5 dt."""
    return float(round(max(reference_time_scale(cfg) / KNOTS_PER_MOTION, 5 * float(cfg.dt)), 6))


# ---------------------------------------------------------------------------------------------------- the search
def family_search(lc, facts: PathFacts, t0: float, budget: float, threads: int, tick_for, searched: list[str],
                  max_candidates: int | None = None):
    """Stages F-I of the module docstring; returns (chosen Candidate, pool of run candidates, runs).
    Raises :class:`ilcrun.tuning.search.TuneError` naming the binding constraint when no law qualifies."""
    import time

    from ilcrun.analysis.run import certify_config
    from ilcrun.experiment.experiment import Experiment
    from ilcrun.tuning import candidates as S

    kappa = float(lc.config.controller.kappa)
    problem = S.problem_of(lc.raw)

    def over(share: float = 1.0) -> bool:
        return time.perf_counter() - t0 > share * budget

    def build(ctrl: dict, u0: Any = "quasi_static", evaluation: bool | None = False):
        return Experiment(S.loaded_config(lc, S.with_controller(problem, ctrl, u0), evaluation=evaluation))

    default = lambda fb: controller(fb, "norm_optimal", [1.0, 0.0, 0.0])  # noqa: E731
    if facts.d_crossing is not None:
        searched.append(f"D(q*) of the controller's model crosses zero along the quasi-static path at t = "
                        f"{facts.d_crossing[0]:.3g} s (y = {facts.d_crossing[1]:.3g}): laws that use D^-1 (feedback "
                        "kind paper, feedforward rule paper) left out")
    try:
        fbs = feedback_candidates(lambda fb: build(default(fb)), kappa, searched, None)
    except IlcrunError as exc:
        raise S.TuneError(_with_findings(str(exc), facts)) from None
    fbs.sort(key=lambda t: -t[1])  # the stiffest feedback within kappa first (more margin along the path)
    if any(not fb.get("enabled", True) for fb, _ in fbs) and len(fbs) > 1:
        fbs = [t for t in fbs if t[0].get("enabled", True)] + [t for t in fbs if not t[0].get("enabled", True)]
    runs = 0
    screen = []
    for fb, dist in fbs:
        c = S.Candidate(default(fb), "quasi_static", "")
        c.label = f"{fb_label(fb)}; {ff_label(c.controller)}; u0 quasi_static"
        c.stiffness_distance = dist
        screen.append(c)
    S.run_candidates(lc, screen, threads, tick_for("beyond the paper: screening feedback", len(screen)))
    runs += len(screen)
    screen.sort(key=lambda c: (bool(c.unsafe), c.final))
    keep = [c for c in screen if not c.unsafe and c.final < math.inf][:FB_KEEP]
    searched.append(f"feedback screening: {len(screen)} stabilising feedback laws with norm-optimal learning on the "
                    f"position error (Ups_ff [1, 0, 0], Q 1, S 0.01, per sample); "
                    f"{sum(1 for c in screen if c.unsafe)} left the safety envelope; kept {len(keep)}")
    pool = list(screen)
    best = min((c.final for c in pool if c.learns), default=math.inf)
    cands: list = []
    if best > TARGET_RMS:
        basis_ok = _has_basis()
        knot = knot_spacing(lc.config)
        G0 = static_gain(build(default(fbs[0][0])))
        ny = 0.5 / float(lc.config.dt)
        cutoff_ok = 2.0 < 0.9 * ny and lc.config.n_steps + 1 > 9
        u_lim = build(default(fbs[0][0])).u_lim
        for k in keep or screen[:1]:
            for ctrl in rule_variants(k.controller["feedback"], facts, u_lim, basis_ok, knot, G0, cutoff_ok):
                c = S.Candidate(ctrl, "quasi_static", f"{fb_label(ctrl['feedback'])}; {ff_label(ctrl)}; u0 "
                                "quasi_static")
                c.stiffness_distance = k.stiffness_distance
                cands.append(c)
        if max_candidates is not None:
            cands = cands[:max_candidates]
        searched.append(f"learning rules over the kept feedback: norm_optimal (B-spline basis, knot spacing {knot:g} s "
                        f"= T_ref / {KNOTS_PER_MOTION}{'' if basis_ok else ': not available'}; S 0.1), gradient "
                        f"(beta auto), {'constrained, ' if u_lim is not None else ''}"
                        f"{'arimoto (Kp = 0.5 / G0), ' if G0 else ''}"
                        f"{'paper (6) on [0, 0, 1], ' if facts.paper_possible else ''}{len(cands)} laws")
        tick = tick_for("beyond the paper: learning rules", len(cands))
        done: list = []
        for i in range(0, len(cands), FAMILY_BATCH):
            if over(RUN_SHARE) and done:
                searched.append(f"{RUN_SHARE:.0%} of the budget {budget:g} s spent after {len(done)} of {len(cands)} "
                                "laws (the rest is for certifying)")
                break
            part = cands[i:i + FAMILY_BATCH]
            S.run_candidates(lc, part, threads, tick)
            done += part
            runs += len(part)
            if min((c.final for c in part if c.learns), default=math.inf) <= TARGET_RMS:
                if i + FAMILY_BATCH < len(cands):
                    searched.append(f"stopped after {len(done)} of {len(cands)} laws: one ends at or below "
                                    f"{TARGET_RMS:g} {S.y_unit(lc)}")
                break
        pool += done
    pool.sort(key=lambda c: c.final)
    learners = [c for c in pool if c.learns]
    if not learners:
        safe = [c for c in pool if not c.unsafe and c.final < math.inf]
        b = safe[0] if safe else (pool[0] if pool else None)
        unsafe = sum(1 for c in pool if c.unsafe)
        fw = facts_words(facts)
        what = (f"{fw + ' and ' if fw else ''}no law of {runs} reached {TARGET_RMS:g} {S.y_unit(lc)} or learnt in "
                f"{lc.config.iterations} trials" + ("" if b is None else
                f" (best: RMS {b.final:.3g} {S.y_unit(lc)}, {b.status or 'not run'}, with {b.label})"))
        if unsafe:
            first = next(c for c in pool if c.unsafe)
            what += f"; {unsafe} of {len(pool)} left the safety envelope (e.g. {first.unsafe})"
        raise S.TuneError(_with_findings(what + f"; a law must end at or below {S.LEARN_FACTOR:g} x its trial-0 RMS",
                                         facts))
    chosen = None
    tried = []
    tick = tick_for("certifying", min(CONFIRM, len(learners)))
    for i, c in enumerate(learners[:CONFIRM]):
        if i >= 1 and over():
            searched.append(f"budget {budget:g} s spent after certifying {i} laws")
            break
        tried.append(c)
        try:
            exp = build(c.controller, c.u0, evaluation=None)
            an, _ = certify_config(exp.problem, exp.rule)
        except IlcrunError as exc:
            c.verdict, c.message = "not certified", str(exc)
            tick(1)
            continue
        cert, rep = an.certificate, an.stability
        tick(1)
        if cert is None:
            c.verdict = "not certified"
            continue
        c.verdict, c.spectral_radius = cert.verdict, float(cert.spectral_radius)
        if rep is not None:
            c.stiffness_distance = float(rep.stiffness_distance)
        if cert.verdict.startswith("converges") and rep is not None and rep.stable_closed and rep.stiffness_ok:
            chosen = c
            break
    if chosen is None:
        raise S.TuneError(_with_findings(
            f"none of the {len(tried)} best learning laws certifies (verdicts: "
            f"{', '.join(sorted({c.verdict or 'n/a' for c in tried}))}); the best learning run ends at RMS "
            f"{tried[0].final:.3g} {S.y_unit(lc)} ({tried[0].label})", facts))
    return chosen, pool, runs


def _has_basis() -> bool:
    from ilcrun.config.sections import LearningConfig

    return "basis" in LearningConfig.model_fields


def has_feedback_kinds() -> bool:
    from ilcrun.config.sections import FeedbackConfig

    return "kind" in FeedbackConfig.model_fields


def _with_findings(msg: str, facts: PathFacts) -> str:
    """The message as it is: the structural facts are in it (:func:`facts_words`), and the CLI prints the
    diagnosis of the configured problem before the verdict (``facts.findings`` are those of the search's probe
    law, not the user's)."""
    return msg
