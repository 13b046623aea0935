"""``ilcrun tune``: from an arm, an output and a trajectory to a law of the family (4)-(6) that provably learns.

The problem is the config without its ``controller`` section and ``u0``: robot, output, reference, horizon, dt,
iterations, ``controller.kappa``, disturbances, plant, noise, divergence, simulation and output_path are kept exactly
(the controller section given is only the starting point; it may be absent or the paper's literal gains).

Search (staged; every candidate is a real learning run of the configured iterations on the closed-loop core,
many candidates at a time as lockstep lanes, the evaluation rollout left out):

A. Feedback, for each loop resolution (``previous_step``, ``model``) and weights ``Ups_fb = [lam^2, 2 lam, 1]`` (the
   composite error's characteristic polynomial ``(s + lam)^2``; ``lam`` in :data:`FB_LAMBDAS`): the closed loop
   linearised as configured at the final equilibrium of the controller's model
   (:func:`ilcrun.analysis.kappa.kappa_table`)
   on the scale grid [-0.99, 1]; kept: the stable scale of largest magnitude with ``||K - K_fb|| <= kappa`` and half
   of it. No feedback at all stable within kappa: exit with the binding constraint.
B. Feedback screening: each kept feedback with a default feedforward (``[0, 0, 1]``, eps 0.4, 2 Hz Q-filter,
   quasi-static u0); the :data:`FB_KEEP` of lowest final RMS go on.
C. Feedforward: ``Ups_ff`` = ``[0, 0, I]`` (the acceleration error only) or ``[mu P, 0, I]`` with the *matched*
   position weight ``P = D(x_eq) G0^-1`` for mu in :data:`MATCHED` (m x m when m > 1): ``G0 = J (K + dG/dq)^-1 S``
   is the static gain from u to y at the final equilibrium, so that for slow errors (y'' ~ 0, y ~ G0 w) the update
   ``dw = eps D^-1 Ups_r^-1 mu P (y_d - G0 w)`` contracts the error by ``1 - eps mu`` per trial whatever the signs
   and couplings of D and G0 (a position weight of the wrong sign makes slow errors grow); eps in :data:`EPSILONS`,
   Q-filter none or order 2 at :data:`CUTOFFS` Hz (``apply: input``), u0
   quasi-static or the config's.
D. Confirmation: the laws that *learn* (complete, relative degree kept, final RMS at most :data:`LEARN_FACTOR`
   times trial 0's), lowest final RMS first (up to :data:`CONFIRM`, while the budget lasts), are certified
   (:func:`ilcrun.analysis.run.certify_config`: spectral radius and
   transient of the trial map, closed loop stable, ``||K - K_fb|| <= kappa``); the first with verdict ``converges`` is
   returned. None: exit with the reason.

E-I. Beyond the paper's law (:mod:`ilcrun.tuning.family`): when D(q*) crosses zero along the path (stages A-D are
   skipped: their gains need D^-1), or stages A-D give no law, or none that ends at or below
   :data:`ilcrun.tuning.family.TARGET_RMS`: feedback kinds pd / state within kappa, the optimisation-based rules
   (norm_optimal, gradient, constrained with input limits), arimoto, the B-spline basis; certified with the rule's own
   linearised update. Stages A-D then get half the budget. The law of lower final RMS is returned.

Every candidate's every trial is checked against the safety envelope
(:func:`ilcrun.tuning.candidates.envelope_violation`); a law with a trial outside it never learns in the sense above,
so it is never returned.

``--budget`` bounds the wall time: stage C stops starting new batches when it is spent and stage D certifies at most
:data:`CONFIRM_MIN` more laws (stages A and B always run). ``max_candidates`` (API only; default: no bound) bounds
stage C by a count instead: at most that many feedforward laws are run, whatever the machine's load.

Size: over 500 lines because the four stages of the paper's search (A-D), the orchestration with the wider family
and certify's likely fix share the candidates' bookkeeping (:mod:`ilcrun.tuning.candidates`); each stage is one
function below.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import yaml

from ilcrun.config import LoadedConfig, load_config
from ilcrun.errors import IlcrunError
from ilcrun.tuning.candidates import (  # noqa: F401 - LEARN_FACTOR, BATCH and TuneError are part of this module's API
    BATCH,
    LEARN_FACTOR,
    Candidate,
    TuneError,
    y_unit,
)
from ilcrun.tuning.candidates import loaded_config as _loaded
from ilcrun.tuning.candidates import problem_of as _problem
from ilcrun.tuning.candidates import run_candidates as _run
from ilcrun.tuning.candidates import with_controller as _with

FB_LAMBDAS = (3.0, 6.0, 10.0, 15.0)
LOOPS = ("previous_step", "model")
SCALE_GRID = np.linspace(-0.99, 1.0, 200)
FB_KEEP = 3
MATCHED = (0.25, 1.0, 4.0)
EPSILONS = (0.2, 0.4, 0.7)
CUTOFFS = (None, 1.0, 2.0, 4.0)
CONFIRM = 40         # at most this many learning laws are certified, best first (at least 6 even past the budget)
CONFIRM_MIN = 6


@dataclass
class TuneResult:
    """The tuned config (``raw``, ``yaml_text``), the chosen candidate and the best ones, what was searched."""

    raw: dict
    yaml_text: str
    chosen: Candidate
    table: list[Candidate]
    searched: list[str]
    runs: int
    elapsed: float
    start: Candidate | None = None
    unsafe: list[Candidate] = field(default_factory=list)  # the candidates run that left the safety envelope
    shortfall: str = ""  # '' or why the chosen law ends above ilcrun.tuning.family.TARGET_RMS (the cause, the best)
    cause: str = ""      # the problem's structural facts (ilcrun.tuning.family.facts_words), '' when none applies


def _fb_section(loop: str, lam: float, scale: float) -> dict:
    return {"enabled": True, "upsilon": [lam * lam, 2 * lam, 1.0], "scale": float(round(scale, 6)), "loop": loop}


def matched_position_weight(exp) -> np.ndarray | None:
    """``P = D(x_eq) G0^-1`` (m x m) at the final equilibrium of the controller's model, with the static gain
    ``G0 = J (K + dG/dq)^-1 S`` (module docstring, stage C); None when there is no equilibrium or G0 is singular."""
    from ilcrun.analysis.stability import final_guess
    from ilcrun.model.equilibrium import find_equilibrium, gravity_jacobian

    arm = exp.ctrl
    try:
        guess, src = final_guess(exp.problem, None)
        q = find_equilibrium(arm, exp.output, exp.y_d[-1, :, 0], guess, src).q
        _, J, _ = exp.output.evaluate(arm, q, np.zeros(arm.n))
        D = J @ np.linalg.solve(arm.mass_matrix(q), arm.S)
        G0 = J @ np.linalg.solve(np.diag(arm.K) + gravity_jacobian(arm, q), arm.S)
        P = D @ np.linalg.inv(G0)
    except (IlcrunError, np.linalg.LinAlgError):
        return None
    return P if np.all(np.isfinite(P)) else None


def _ff_weights(P: np.ndarray | None, m: int) -> list:
    """The feedforward weights of stage C: [0, 0, I] and [mu P, 0, I] (scalars when m = 1, else m x m lists)."""
    out: list = [[0.0, 0.0, 1.0]]
    for mu in MATCHED if P is not None else ():
        W = mu * np.asarray(P)
        if m == 1:
            out.append([float(round(W[0, 0], 6)), 0.0, 1.0])
        else:
            out.append([np.round(W, 6).tolist(), np.zeros((m, m)).tolist(), np.eye(m).tolist()])
    return out


def _controller(fb: dict, ff, eps: float, cutoff: float | None) -> dict:
    c = {"epsilon": eps, "gain_rule": "paper", "feedback": fb,
         "feedforward": {"enabled": True, "upsilon": list(ff), "scale": 1.0}}
    if cutoff is not None:
        c["qfilter"] = {"order": 2, "cutoff": float(cutoff), "apply": "input"}
    return c


def _label(c: dict, u0) -> str:
    fb, ff = c["feedback"], c["feedforward"]
    q = c.get("qfilter")
    def r(v):
        return np.round(np.asarray(v, dtype=float), 3).tolist()
    return (
        f"{fb['loop']}, Ups_fb {[r(x) for x in fb['upsilon']]} x {fb['scale']:g}, Ups_ff "
        f"{[r(x) for x in ff['upsilon']]}, eps {c['epsilon']:g}, Q "
        f"{'none' if q is None else str(q['cutoff']) + ' Hz'}, "
        f"u0 {u0 if isinstance(u0, str) else 'config'}"
    )


def _feedback_candidates(lc: LoadedConfig, kappa: float, searched: list[str]) -> list[dict]:
    from ilcrun.analysis.kappa import kappa_table
    from ilcrun.experiment.experiment import Experiment

    out, stable_dists = [], []
    for loop in LOOPS:
        for lam in FB_LAMBDAS:
            c = _controller(_fb_section(loop, lam, 1.0), (0.0, 0.0, 1.0), 0.4, None)
            try:
                exp = Experiment(_loaded(lc, _with(_problem(lc.raw), c, "quasi_static"), evaluation=False))
                rows = kappa_table(exp.problem, SCALE_GRID.tolist())
            except IlcrunError:
                continue
            ok = [(g, d) for g, st, d, _ in rows if st and d <= kappa]
            stable_dists += [d for g, st, d, _ in rows if st]
            if not ok:
                continue
            g = max(ok, key=lambda t: abs(t[0]))[0]
            for s in {g, g / 2} if abs(g) > 0.04 else {g}:
                out.append(_fb_section(loop, lam, s))
    searched.append(
        f"feedback: loops {list(LOOPS)}, Ups_fb = [lam^2, 2 lam, 1] for lam in {list(FB_LAMBDAS)}, scale: "
        f"the stable one of largest |scale| within kappa = {kappa:g} on [-0.99, 1] (200 points), and half of it"
    )
    if not out:
        if stable_dists:
            raise TuneError(
                f"no stable feedback within kappa = {kappa:g}: the smallest ||K - K_fb|| of a stabilising "
                f"scale is {min(stable_dists):.3g} (loops {', '.join(LOOPS)}, Ups_fb = [lam^2, 2 lam, 1], "
                f"lam in {list(FB_LAMBDAS)}, scales in [-0.99, 1]); raise controller.kappa or change the arm"
            )
        raise TuneError("no feedback scale in [-0.99, 1] makes the final equilibrium stable (loops "
                        f"{', '.join(LOOPS)}, Ups_fb = [lam^2, 2 lam, 1], lam in {list(FB_LAMBDAS)})")
    return out


def _ticker(progress):
    """``tick_for(stage, total)``: a counter of stage ``stage`` that reports ``(stage, done, total)`` to ``progress``
    (or nothing when it is None) each time it is called with the number of units just finished."""
    def tick_for(stage, total):
        done = [0]

        def tick(k):
            done[0] += k
            if progress:
                progress(stage, done[0], total)
        return tick
    return tick_for



def tune(config: str | Path | LoadedConfig, overrides: list[str] | None = None, budget: float = 300.0,
         threads: int = 1, progress: Callable[[str, int, int], None] | None = None,
         max_candidates: int | None = None) -> TuneResult:
    """Tune the controller of ``config`` (module docstring). ``progress(stage, done, total)`` after each batch;
    ``max_candidates``: at most this many feedforward laws in stage C (with ``budget=math.inf``, a search that does
    not depend on the wall time).

    The paper's family first (stages A-D, with half the budget) unless D(q*) crosses zero along the path; when it
    gives no law, or none that ends at or below :data:`ilcrun.tuning.family.TARGET_RMS`, the wider family
    (:func:`ilcrun.tuning.family.family_search`: feedback kinds pd / state, the optimisation-based rules, the basis)
    with the rest; the law of lower final RMS is returned. Every returned law stays inside the safety envelope in
    every trial it ran and certifies.
    Raises :class:`TuneError` when no candidate meets the constraints, with the binding one."""
    from ilcrun.experiment.experiment import Experiment
    from ilcrun.tuning import family as fam

    t0 = time.perf_counter()
    lc = config if isinstance(config, LoadedConfig) else load_config(config, overrides)
    wide = fam.has_feedback_kinds()
    facts = fam.PathFacts()
    if wide:
        try:
            probe = _controller({"enabled": False, "upsilon": [1.0, 1.0, 1.0], "scale": 1.0, "loop": "model"},
                                (1.0, 0.0, 0.0), 0.4, None)
            probe["feedforward"]["rule"] = "norm_optimal"
            facts = fam.path_facts(Experiment(_loaded(lc, _with(_problem(lc.raw), probe, "quasi_static"),
                                                      evaluation=False)))
        except IlcrunError:
            facts = fam.PathFacts()
    paper: TuneResult | None = None
    paper_err: TuneError | None = None
    if facts.paper_possible:
        try:
            paper = _paper_tune(lc, t0, budget / 2 if wide else budget, threads, progress, max_candidates)
        except TuneError as exc:
            paper_err = exc
    if not wide or (paper is not None and paper.chosen.final <= fam.TARGET_RMS):
        if paper is None:
            assert paper_err is not None
            raise paper_err
        return paper
    searched = list(paper.searched) if paper is not None else []
    if paper_err is not None:
        searched.append(f"the paper's family gave no law: {' '.join(str(paper_err).split())[:300]}")
    elif not facts.paper_possible:
        searched.append("the paper's family (4)-(6) skipped: its gains need D^-1")
    runs = paper.runs if paper is not None else 0
    start = paper.start if paper is not None else None

    tick_for = _ticker(progress)
    try:
        chosen, pool, n = fam.family_search(lc, facts, t0, budget, threads, tick_for, searched, max_candidates)
    except TuneError as exc:
        if paper is not None:
            paper.searched.append(f"beyond the paper: {' '.join(str(exc).split())[:300]}")
            return _with_shortfall(lc, paper, facts)
        if paper_err is not None:  # both families failed: the paper's binding constraint first, then the wider one
            raise TuneError(f"{' '.join(str(paper_err).split())}; beyond the paper's law: "
                            f"{' '.join(str(exc).split())}") from None
        raise
    runs += n
    if paper is not None and paper.chosen.final <= chosen.final:
        paper.searched = searched + [f"beyond the paper: best {chosen.final:.3g} {y_unit(lc)} ({chosen.label}); "
                                     "the paper's law is lower"]
        return _with_shortfall(lc, paper, facts)
    raw = _with(lc.raw, chosen.controller, chosen.u0)
    table = sorted([c for c in pool if c.final < math.inf] + (paper.table if paper is not None else []),
                   key=lambda c: c.final)[:10]
    res = TuneResult(raw=raw, yaml_text="", chosen=chosen, table=table, searched=searched, runs=runs,
                     elapsed=time.perf_counter() - t0, start=start,
                     unsafe=[c for c in pool if c.unsafe] + (paper.unsafe if paper is not None else []))
    return _with_shortfall(lc, res, facts)


def _with_shortfall(lc: LoadedConfig, res: TuneResult, facts) -> TuneResult:
    """``res`` with :attr:`TuneResult.shortfall` (when its law ends above the target) and its YAML."""
    from ilcrun.tuning import family as fam

    c = res.chosen
    fw = res.cause = fam.facts_words(facts)
    if c.final > fam.TARGET_RMS:
        res.shortfall = (f"{fw + ': ' if fw else ''}no law reached {fam.TARGET_RMS:g} {y_unit(lc)} in "
                         f"{lc.config.iterations} trials (best: RMS {c.rms[0]:.3g} -> {c.final:.3g} {y_unit(lc)} with "
                         f"{c.label})")
    res.yaml_text = tuned_yaml(lc, res)
    return res


def _paper_tune(lc: LoadedConfig, t0: float, budget: float, threads: int,
                progress: Callable[[str, int, int], None] | None, max_candidates: int | None) -> TuneResult:
    """Stages A-D (module docstring) within ``budget`` seconds from ``t0``."""
    from ilcrun.analysis.run import certify_config
    from ilcrun.errors import RelativeDegreeError
    from ilcrun.experiment.experiment import Experiment

    kappa = float(lc.config.controller.kappa)
    searched: list[str] = []
    u0s: list = ["quasi_static"]
    u0_cfg = lc.raw.get("u0")
    if u0_cfg is not None and u0_cfg != "quasi_static":
        u0s.append(u0_cfg)
    ny = 0.5 / float(lc.config.dt)
    samples = lc.config.n_steps + 1
    # a Q-filter needs a cut-off below Nyquist and more than 3 (order + 1) = 9 samples per trial (filtfilt's padding)
    cutoffs = [c for c in CUTOFFS if c is None or (c < 0.9 * ny and samples > 9)]
    runs = 0

    tick_for = _ticker(progress)

    def over() -> bool:
        return time.perf_counter() - t0 > budget

    # the starting point, as given (for the header's comparison; it may not even run)
    start = None
    if isinstance(lc.raw.get("controller"), dict):
        start = Candidate(lc.raw["controller"], lc.raw.get("u0", [0.0]), "the config's own controller")
        try:
            _run(lc, [start], threads, lambda k: None)
            runs += 1
        except IlcrunError as exc:
            start.status, start.message = "invalid", str(exc)

    fbs = _feedback_candidates(lc, kappa, searched)
    if progress:
        progress("feedback", 0, 0)
    q_screen = 2.0 if 2.0 in cutoffs else cutoffs[-1]
    screen = [Candidate(_controller(fb, (0.0, 0.0, 1.0), 0.4, q_screen), "quasi_static", "") for fb in fbs]
    for c in screen:
        c.label = _label(c.controller, c.u0)
    _run(lc, screen, threads, tick_for("screening feedback", len(screen)))
    runs += len(screen)
    screen.sort(key=lambda c: c.final)
    keep = [c.controller["feedback"] for c in screen[:FB_KEEP] if c.final < math.inf] or [
        screen[0].controller["feedback"]
    ]
    searched.append(f"feedback screening: {len(screen)} feedback laws with Ups_ff [0, 0, 1], eps 0.4, Q 2 Hz; kept the "
                    f"{len(keep)} of lowest RMS after {lc.config.iterations} trials")

    try:
        P = matched_position_weight(Experiment(_loaded(lc, _with(_problem(lc.raw), screen[0].controller,
                                                                 "quasi_static"), evaluation=False)))
    except IlcrunError:
        P = None
    ffs = _ff_weights(P, len(lc.config.robot.actuated))
    cands = []
    for fb in keep:
        for ff in ffs:
            for eps in EPSILONS:
                for q in cutoffs:
                    for u0 in u0s:
                        ctrl = _controller(fb, ff, eps, q)
                        cands.append(Candidate(ctrl, u0, _label(ctrl, u0)))
    searched.append(f"feedforward: Ups_ff [0, 0, I] and [mu P, 0, I] with the matched position weight P = D G0^-1 = "
                    f"{'none (no equilibrium)' if P is None else np.round(P, 3).tolist()} at the final equilibrium, "
                    f"mu in {list(MATCHED)}, eps in {list(EPSILONS)}, Q-filter "
                    f"{['none' if q is None else f'{q:g} Hz' for q in cutoffs]} (order 2, apply input), u0 in "
                    f"{['quasi_static' if isinstance(u, str) else 'the config' for u in u0s]}: {len(cands)} laws")
    tick = tick_for("feedforward", len(cands))
    done: list[Candidate] = []
    for k in range(0, len(cands), BATCH):
        if over() and done:
            searched.append(f"budget {budget:g} s spent after {len(done)} of {len(cands)} feedforward laws")
            break
        if max_candidates is not None and len(done) >= max_candidates:
            break
        part = cands[k:k + BATCH]
        if max_candidates is not None:
            part = part[:max_candidates - len(done)]
        _run(lc, part, threads, tick)
        done += part
    if max_candidates is not None and max_candidates <= len(done) < len(cands):
        searched.append(f"bound of {max_candidates} laws reached: ran {len(done)} of {len(cands)} feedforward laws")
    runs += len(done)
    pool = sorted(screen + done, key=lambda c: c.final)
    learners = [c for c in pool if c.learns]
    if not learners:
        best = pool[0]
        raise TuneError(f"no candidate learns: the best of {runs} runs ends at RMS {best.final:.3g} {y_unit(lc)} after "
                        f"{lc.config.iterations} trials ({best.status or 'not run'}; {best.label}); a candidate must "
                        f"end at or below {LEARN_FACTOR:g} x its trial-0 RMS")

    chosen = None
    if progress:
        progress("certifying", 0, min(CONFIRM, len(learners)))
    for i, c in enumerate(learners[:CONFIRM]):
        if i >= CONFIRM_MIN and over():
            searched.append(f"budget {budget:g} s spent after certifying {i} learning laws")
            break
        try:
            exp = Experiment(_loaded(lc, _with(_problem(lc.raw), c.controller, c.u0)))
            an, _ = certify_config(exp.problem, exp.rule)
        except RelativeDegreeError as exc:
            c.verdict = "relative degree lost"
            c.message = str(exc)
            continue
        except IlcrunError as exc:  # e.g. no equilibrium for this law's report: not certified, try the next one
            c.verdict = "not certified"
            c.message = str(exc)
            continue
        cert, rep = an.certificate, an.stability
        assert cert is not None  # certify_config always certifies (a failure raises)
        c.verdict, c.spectral_radius = cert.verdict, float(cert.spectral_radius)
        c.stiffness_distance = float(rep.stiffness_distance) if rep is not None else float("nan")
        if progress:
            progress("certifying", i + 1, min(CONFIRM, len(learners)))
        if cert.verdict.startswith("converges") and rep is not None and rep.stable_closed and rep.stiffness_ok:
            chosen = c
            break
    if chosen is None:
        tried = [c for c in learners[:CONFIRM] if c.verdict]
        raise TuneError(f"none of the {len(tried)} best learning laws certifies (verdicts: "
                        f"{', '.join(sorted({c.verdict or 'n/a' for c in tried}))}); the best learning run ends at RMS "
                        f"{tried[0].final:.3g} {y_unit(lc)} ({tried[0].label})")
    raw = _with(lc.raw, chosen.controller, chosen.u0)
    elapsed = time.perf_counter() - t0
    table = [c for c in pool if c.final < math.inf][:10]
    res = TuneResult(raw=raw, yaml_text="", chosen=chosen, table=table, searched=searched, runs=runs, elapsed=elapsed,
                     start=start, unsafe=[c for c in pool if c.unsafe])
    res.yaml_text = tuned_yaml(lc, res)
    return res


def tuned_yaml(lc: LoadedConfig, res: TuneResult) -> str:
    """The tuned config as YAML: the input with the new controller section and u0, and a header saying what was
    searched, what was chosen and why, with the certified numbers and the confirmed run."""
    c = res.chosen
    lines = [f"# tuned by ilcrun tune from {lc.source or lc.path} ({res.runs} learning runs, {res.elapsed:.0f} s)",
             "# searched:"]
    lines += [f"#   - {s}" for s in res.searched]
    lines += [
        f"# chosen: {c.label}",
        f"#   why: the lowest RMS after {len(c.rms)} trials among the laws that learn and certify",
        f"#   certificate: {c.verdict}, spectral radius {c.spectral_radius:.6g}",
        f"#   stiffness distance ||K - K_fb|| = {c.stiffness_distance:.4g} (kappa = {lc.config.controller.kappa:g})",
        "#   RMS per trial [rad]: " + ", ".join(f"{x:.4g}" for x in c.rms),
        "#   safety envelope: every sample of every trial run inside it (ilcrun.tuning.candidates.envelope_violation)",
    ]
    if res.shortfall:
        lines.append(f"#   short of the target: {res.shortfall}")
    if res.start is not None:
        s = res.start
        finite = [x for x in s.rms if np.isfinite(x)]
        why = f"({s.status}: {' '.join(s.message.split())[:160]})"
        unit = y_unit(lc)
        lines.append("#   the config's own controller: " + (
            f"{' '.join(s.message.split())[:160]} ({s.status})" if s.status == "unsafe" else
            f"RMS {s.rms[0]:.4g} -> {s.rms[-1]:.4g} {unit} ({s.status})" if s.status == "complete" and s.rms else
            f"stopped after {len(finite)} trials, RMS {finite[0]:.4g} -> {finite[-1]:.4g} {unit} {why}" if finite else
            f"did not run {why}"))
    return "\n".join(lines) + "\n" + yaml.safe_dump(res.raw, sort_keys=False)


def _set(raw: dict, path: str, value) -> dict:
    r = copy.deepcopy(raw)
    cur = r
    parts = path.split(".")
    for p in parts[:-1]:
        cur = cur.setdefault(p, {})
    if value is None:
        cur.pop(parts[-1], None)
    else:
        cur[parts[-1]] = value
    return r


def _verdict(lc: LoadedConfig, raw: dict) -> tuple[str, float, float]:
    """(verdict, spectral radius, transient growth) of the certificate about trial 0 ('relative degree lost' or
    'invalid' with inf, inf when there is none)."""
    from ilcrun.analysis.run import certify_config
    from ilcrun.errors import RelativeDegreeError
    from ilcrun.experiment.experiment import Experiment

    try:
        an, _ = certify_config(Experiment(_loaded(lc, raw)).problem)
    except RelativeDegreeError:
        return "relative degree lost", math.inf, math.inf
    except IlcrunError:
        return "invalid", math.inf, math.inf
    c = an.certificate
    assert c is not None

    def fin(x):
        return float(x) if x is not None and np.isfinite(x) else math.inf
    return c.verdict, fin(c.spectral_radius), fin(c.growth)


def _badness(v: tuple[str, float, float]) -> tuple:
    """Order of certificates: converging first (by spectral radius), then by spectral radius when it is >= 1, then
    by transient growth."""
    verdict, rho, growth = v
    if verdict.startswith("converges"):
        return (0, rho, growth)
    return (1, rho, growth) if rho >= 1 else (1, 1.0, growth)


@dataclass
class Fix:
    """A suggested change: the one line to print and the ``--set`` overrides that make it."""

    line: str
    sets: list[str]


def likely_fix(lc: LoadedConfig, current: tuple[str, float, float] | None = None) -> Fix | None:
    """One line naming the single change of the controller that improves the certificate the most (makes it
    converge if one does; else lowers the spectral radius, or the transient growth when the radius is below 1), with
    the numbers before and after; None when no single change improves it. Tried: the kappa rule for the feedback
    scale, the scale halved, epsilon halved, the Q-filter's cut-off halved (or a 2 Hz filter added), the
    feedforward error reduced to the acceleration term, the other loop resolution. The tuner confirms its candidates
    with the same certificate."""
    cfg = lc.config.controller
    raw = copy.deepcopy(lc.raw)
    raw.setdefault("controller", {})
    cur = _verdict(lc, raw) if current is None else current
    tries: list[tuple[str, str, Any]] = []  # (what, field, value)
    if cfg.feedback.enabled and cfg.gain_rule == "paper":
        tries.append(("set controller.gain_rule to kappa (the stable feedback scale of largest magnitude within kappa)",
                      "controller.gain_rule", "kappa"))
        s = float(cfg.feedback.scale)
        tries.append((f"halve controller.feedback.scale ({s:g} -> {s / 2:g})", "controller.feedback.scale", s / 2))
    eps = float(cfg.epsilon)
    tries.append((f"lower controller.epsilon ({eps:g} -> {eps / 2:g})", "controller.epsilon", eps / 2))
    q = cfg.qfilter
    if q is not None:
        tries.append((f"lower controller.qfilter.cutoff ({q.cutoff:g} -> {q.cutoff / 2:g} Hz)",
                      "controller.qfilter.cutoff", q.cutoff / 2))
    elif 2.0 < 0.45 / float(lc.config.dt):
        tries.append(("add controller.qfilter {order: 2, cutoff: 2 Hz, apply: input}", "controller.qfilter",
                      {"order": 2, "cutoff": 2.0, "apply": "input"}))
    ffc = lc.config.controller.feedforward
    ups = [np.asarray(x, dtype=float) for x in ffc.upsilon]

    def is_(a, v):  # a scalar, per-input diagonal or m x m weight equal to v I
        return bool(np.allclose(a, v)) if a.ndim < 2 else bool(np.allclose(a, v * np.eye(a.shape[0])))
    if ffc.rule != "arimoto" and not (len(ups) == 3 and all(is_(x, v) for x, v in zip(ups, (0, 0, 1)))):
        tries.append(("set controller.feedforward.upsilon to [0, 0, 1] (learn from the acceleration error only)",
                      "controller.feedforward.upsilon", [0, 0, 1]))
    other = "model" if cfg.feedback.loop == "previous_step" else "previous_step"
    tries.append((f"set controller.feedback.loop to {other}", "controller.feedback.loop", other))
    best = None
    for what, path, value in tries:
        v = _verdict(lc, _set(raw, path, value))
        if _badness(v) < _badness(cur) and (best is None or _badness(v) < _badness(best[1])):
            best = (
                what,
                v,
                f"{path}={yaml.safe_dump(value, default_flow_style=True).strip().removesuffix('...').strip()}",
            )
    if best is None:
        return None

    def show(v):
        verdict, rho, growth = v
        return f"{verdict}, spectral radius {rho:.3g}, growth {growth:.3g}x" if np.isfinite(rho) else verdict
    line = f"likely fix: {best[0]}: {show(cur)} -> {show(best[1])}" + (
        "" if best[1][0].startswith("converges") else " (still not converging: try `ilcrun tune`)")
    return Fix(line, [best[2]])
