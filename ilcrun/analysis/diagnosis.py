"""The diagnosis along the path: what the model says about a problem before any trial, and why a law cannot work.

:func:`diagnose` (cached per problem) computes, on the controller's model (the plant is unknown to the controller):

* the quasi-static equilibria along the reference (:func:`ilcrun.model.equilibrium.cached_quasi_static_path`, the
  path the quasi-static feedforward comes from; :data:`PATH_POINTS` of its instants): poses q_k with h(q_k) = y_d(t_k)
  and the passive rows of G + K (q - q_rest) = 0,
  static inputs u_k;
* the decoupling matrix at rest along them, ``D(q_k) = J(q_k) M^-1(q_k) S`` (y'' = L_f^2 h + D u), and every zero
  crossing of det D: where det D changes sign between path points k and k+1, the crossing is placed by linear
  interpolation, ``s = det_k / (det_k - det_{k+1})``, ``t = t_k + s (t_{k+1} - t_k)``, ``y = y_k + s (y_{k+1} - y_k)``;
* the open-loop linearisation (10) at each q_k (:func:`ilcrun.model.equilibrium.open_loop`: A, B, C) and

  - its eigenvalues (open-loop stability; the final pose's largest real part),
  - the output's transmission zeros (p = m): the finite generalised eigenvalues s of the Rosenbrock pencil
    ``[[A, B], [C, 0]] - s [[I, 0], [0, 0]]`` (:func:`scipy.linalg.eig` with ``b``); floating point returns the
    pencil's infinite eigenvalues as huge finite ones, so |s| > :data:`ZERO_INF` 1/s (far above any sampling rate)
    counts as infinite. A zero with real part > 0 makes the output non-minimum phase there;
  - the static gain ``G_0 = -C A^-1 B`` (dy/du at rest); the static input u(y) is monotone where det G_0 keeps its
    sign; a sign change is placed like a D crossing, by interpolating ``du/dy`` (p = 1) or ``det G_0^-1`` (p > 1);

* for each feedback kind (paper, pd, state), whether a gain within the stiffness bound ||K - K_fb||_2 <= kappa (the
  stiffness the feedback adds, ``||S F_q||_2`` with F_q = du_fb/dq) stabilises the final equilibrium and every path
  point (frozen at each point: max Re eig < 0 of the closed linearisation; :mod:`ilcrun.analysis.path_feedback`
  says how each kind closes the loop), at :data:`KIND_POINTS` points of the path;
  and, when no gain within kappa stabilises the final equilibrium, the smallest ||K - K_fb|| of a stabilising gain
  found on a wider grid;
* the static holding input at the final pose and the path maximum against the input limits (robot.effort_limits);
* the largest reachable target: the last path value y_k before the first D crossing (for a law that uses D^-1), and
  the largest y_k up to which the configured kind stabilises each point within kappa.

Each problem found is one line (:attr:`Diagnosis.findings`) naming the cause with numbers and what to change; the
other lines (:attr:`Diagnosis.lines`) are context. Every number is computed; nothing is typed.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg as sl

from ilcrun.analysis.path_feedback import (
    STABLE_TOL,
    KindVerdict,
    first_false,
    max_re,
    paper_verdict,
    pd_verdict,
    state_verdict,
    vec,
)
from ilcrun.errors import IlcrunError
from ilcrun.model.equilibrium import cached_quasi_static_path, open_loop_many, quasi_static_key

if TYPE_CHECKING:
    from ilcrun.loop.problem import ILCProblem

PATH_POINTS = 201            # points of the 401-point quasi-static path the diagnosis looks at (the final one included)
KIND_POINTS = 25             # path points (spread evenly, the final one included) where the feedback kinds are tried
ZERO_INF = 1e6               # |s| above this [1/s] is an infinite zero of the pencil
ZERO_POINTS = 101            # path points (spread evenly, the final one included) where the zeros are computed
KINDS = ("paper", "pd", "state")
DEFAULT_SCALES = (-0.99, 1.0, 199)  # controller.kappa_search's defaults (scale_min, scale_max, num)


@dataclass
class Diagnosis:
    """The diagnosis of one problem (module docstring). Arrays along the path have P rows."""

    at: np.ndarray               # (P,) instants of the reference [s]
    y: np.ndarray                # (P, p) y_d there
    q: np.ndarray                # (P, n) quasi-static poses
    u: np.ndarray                # (P, m) static inputs
    det_D: np.ndarray            # (P,) det D(q_k) at rest
    crossings: np.ndarray        # (c, 1 + p): t, y of each zero crossing of det D
    max_re_open: np.ndarray      # (P,) largest real part of eig(A) [1/s]
    max_re_zero: np.ndarray      # (P,) largest real part of a finite transmission zero (nan: none / not square),
    #                              computed at ZERO_POINTS of them and interpolated between
    zeros_final: np.ndarray      # finite transmission zeros at the final pose [1/s] (complex)
    eig_open_final: np.ndarray   # eig(A) at the final pose [1/s] (complex)
    static_gain_det: np.ndarray  # (P,) det G_0, G_0 = -C A^-1 B
    gain_changes: np.ndarray     # (g, 1 + p): t, y where the static gain changes sign
    u_hold: np.ndarray           # (m,) static input at the final pose
    u_path_max: np.ndarray       # (m,) max |u_k| along the path
    u_lim: np.ndarray | None
    kinds: dict[str, KindVerdict]
    configured: str              # the configured feedback kind ("off": feedback disabled)
    uses_D_inverse: bool
    lines: list[str] = field(default_factory=list)
    findings: list[str] = field(default_factory=list)
    blocking: list[str] = field(default_factory=list)   # findings no law of the configured kind can get past
    impossible: list[str] = field(default_factory=list)  # findings no law of any kind can get past (physics)
    error: str = ""              # why the path could not be computed ("" when it was)
    #: the configured pd / state gain Gamma K_s along the path: (largest real part at the final pose [1/s], first
    #: instant where it does not stabilise [s] or None, ||K - K_fb||_2); None for the paper kind
    configured_gain: tuple[float, float | None, float] | None = None

    @property
    def stabilizable(self) -> bool:
        """The configured law (its kind, a gain within kappa) stabilises the final equilibrium."""
        v = self.kinds.get(self.configured)
        return bool(v is not None and v.final)

    def datasets(self) -> dict:
        """The arrays of the result file's group ``/diagnosis`` (names in :mod:`ilcrun.results.names`)."""
        ks = list(KINDS)
        return {
            "t": self.at, "y": self.y, "q": self.q, "u": self.u, "det_D": self.det_D,
            "D_crossings": self.crossings, "max_re_open": self.max_re_open, "max_re_zero": self.max_re_zero,
            "zeros_final": self.zeros_final.astype(complex), "static_gain_det": self.static_gain_det,
            "gain_sign_changes": self.gain_changes,
            "kind_final": np.array([self.kinds[k].final for k in ks if k in self.kinds]),
            "kind_path": np.array([self.kinds[k].path for k in ks if k in self.kinds]),
            "kind_min_distance": np.array([self.kinds[k].min_distance for k in ks if k in self.kinds]),
        }


_CACHE: dict[tuple, Diagnosis] = {}
_CACHE_SIZE = 16


def configured_kind(law) -> str:
    """The law's feedback kind (``controller.feedback.kind``: paper, pd or state); ``off`` with the feedback
    disabled."""
    if not law.feedback:
        return "off"
    return str(getattr(law, "fb_kind", None) or "paper")


def uses_D_inverse(law) -> bool:
    """Whether the law needs D^-1 (:func:`ilcrun.law.feedback.law_uses_D_inverse`)."""
    from ilcrun.law.feedback import law_uses_D_inverse

    return bool(law_uses_D_inverse(law))


def transmission_zeros(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Finite transmission zeros of (A, B, C, 0): the finite generalised eigenvalues of the Rosenbrock pencil (module
    docstring), sorted by real part (to 1e-9: the two of a complex pair, whose real parts the QZ algorithm gives
    equal only to rounding, then by imaginary part); empty unless p = m."""
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    if p != m:
        return np.zeros(0, complex)
    Mp = np.block([[A, B], [C, np.zeros((p, m))]])
    Np = np.zeros_like(Mp)
    Np[:n, :n] = np.eye(n)
    w = sl.eig(Mp, Np, right=False)
    w = w[np.isfinite(w) & (np.abs(w) < ZERO_INF)]
    w = np.where(np.abs(w.imag) < 1e-9 * np.maximum(1.0, np.abs(w)), w.real + 0j, w)
    return w[np.lexsort((w.imag, np.round(w.real, 9)))]


def _crossings(at: np.ndarray, y: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(t, y...) rows where ``f`` changes sign between consecutive points (linear interpolation)."""
    rows = []
    for k in range(len(f) - 1):
        a, b = f[k], f[k + 1]
        if not (np.isfinite(a) and np.isfinite(b)) or a == 0 or np.sign(a) == np.sign(b):
            continue
        s = a / (a - b)
        rows.append(np.concatenate([[at[k] + s * (at[k + 1] - at[k])], y[k] + s * (y[k + 1] - y[k])]))
    return np.array(rows).reshape(-1, 1 + y.shape[1])


def _failed(problem: ILCProblem, why: str) -> Diagnosis:
    z = np.zeros(0)
    d = Diagnosis(at=z, y=np.zeros((0, problem.output.p)), q=np.zeros((0, problem.ctrl.n)),
                  u=np.zeros((0, problem.ctrl.m)), det_D=z, crossings=np.zeros((0, 1 + problem.output.p)),
                  max_re_open=z, max_re_zero=z, zeros_final=np.zeros(0, complex), eig_open_final=np.zeros(0, complex),
                  static_gain_det=z, gain_changes=np.zeros((0, 1 + problem.output.p)), u_hold=np.zeros(0),
                  u_path_max=np.zeros(0), u_lim=problem.u_lim, kinds={}, configured=configured_kind(problem.law),
                  uses_D_inverse=uses_D_inverse(problem.law), error=why)
    d.findings.append(f"no diagnosis along the path: {why}; check the target, the springs and the gains")
    return d


def diagnose(problem: ILCProblem, scales=None, final_table=None) -> Diagnosis:
    """The diagnosis of ``problem`` (module docstring), computed once per process for each distinct problem (its
    controller model, output, reference, grid, law and kappa). ``scales``: the feedback scales the paper's law may
    take (default controller.kappa_search's default grid); ``final_table``: the kappa rule's (scale, stable,
    ||K - K_fb||) rows when the build ran it (the implemented loop at the final point)."""
    if scales is None:
        scales = np.linspace(*DEFAULT_SCALES[:2], DEFAULT_SCALES[2])
    scales = np.asarray(scales, dtype=float)
    law = problem.law
    key = (quasi_static_key(problem.ctrl, problem.output, problem.reference, problem.t, problem.q0,
                            problem.reference_tf), repr(law.describe()), float(problem.kappa),
           None if problem.u_lim is None else np.asarray(problem.u_lim).tobytes(), scales.tobytes(),
           None if final_table is None else tuple((float(g), bool(s), float(d)) for g, s, d in final_table))
    if key not in _CACHE:
        if len(_CACHE) >= _CACHE_SIZE:
            _CACHE.pop(next(iter(_CACHE)))
        try:
            _CACHE[key] = _diagnose(problem, scales, final_table)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:  # non-finite numbers (absurd inputs)
            _CACHE[key] = _failed(problem, f"the linearisation along it is not finite ({exc})")
    return _CACHE[key]


def _diagnose(problem: ILCProblem, scales: np.ndarray, final_table) -> Diagnosis:
    arm, out = problem.ctrl, problem.output
    n, m, p = arm.n, arm.m, out.p
    try:
        path = cached_quasi_static_path(arm, out, problem.reference, problem.t, problem.q0, problem.reference_tf)
    except IlcrunError as exc:
        return _failed(problem, "no quasi-static path: " + " ".join(str(exc).split()))
    keep = np.unique(np.round(np.linspace(0, len(path.at) - 1, min(PATH_POINTS, len(path.at)))).astype(int))
    path = replace(path, at=path.at[keep], y=path.y[keep], q=path.q[keep], u=path.u[keep],
                   index=None if path.index is None else path.index[keep])
    P = len(path.at)
    As, Bs, Cs = open_loop_many(arm, out, path.q)
    lins = list(zip(As, Bs, Cs))
    Ds = np.einsum("pij,pjk->pik", Cs[:, :, :n], Bs[:, n:, :])
    detD = np.linalg.det(Ds) if p == m else np.linalg.svd(Ds, compute_uv=False).min(axis=1)
    crossings = _crossings(path.at, path.y, detD) if p == m else np.zeros((0, 1 + p))
    max_re_open = max_re(As)
    zsub = np.unique(np.round(np.linspace(0, P - 1, min(ZERO_POINTS, P))).astype(int))
    zeros = {int(k): transmission_zeros(*lins[k]) for k in zsub}
    max_re_zero = np.interp(np.arange(P), zsub, [z.real.max() if z.size else np.nan for z in zeros.values()])
    eig_final = np.linalg.eigvals(As[-1])
    eig_final = eig_final[np.lexsort((eig_final.imag, eig_final.real))]
    with np.errstate(all="ignore"):
        G0 = np.stack([-c @ np.linalg.lstsq(a, b, rcond=None)[0] for a, b, c in lins])
        g_det = np.linalg.det(G0) if p == m else np.full(P, np.nan)
        if p == 1 and m == 1:
            dudy = np.gradient(path.u[:, 0], path.y[:, 0])
            g_changes = _crossings(path.at, path.y, dudy)
        elif p == m:
            g_changes = _crossings(path.at, path.y, 1.0 / g_det)
        else:
            g_changes = np.zeros((0, 1 + p))
    kappa = float(problem.kappa)
    sub = np.unique(np.round(np.linspace(0, P - 1, min(KIND_POINTS, P))).astype(int))
    kinds: dict[str, KindVerdict] = {}
    tries = {"paper": (lambda: paper_verdict(problem.law, arm.S, path.at[sub], path.y[sub], As[sub], Bs[sub], Cs[sub],
                                             Ds[sub], scales, kappa, final_table)) if p == m else None,  # D square
             "pd": lambda: pd_verdict(As[sub], Bs[sub], arm.S, kappa),
             "state": lambda: state_verdict(As[sub], Bs[sub], arm.S, kappa)}
    for name, fn in tries.items():
        if fn is None:
            continue
        try:
            kinds[name] = fn()
        except (np.linalg.LinAlgError, ValueError):  # D exactly singular at a path point: the kind is not judged
            continue
    pd_v, st_v = kinds.get("pd"), kinds.get("state")
    if pd_v is not None and st_v is not None and ((pd_v.path and not st_v.path) or (pd_v.final and not st_v.final)):
        # a pd gain is a state gain K_s = [Kp S^T, Kd S^T] (ilcrun.law.feedback.pd_gain): state reaches what pd does
        kinds["state"] = replace(pd_v, kind="state", gain=f"K_s = [kp S^T, kd S^T] with {pd_v.gain}",
                                 min_distance=min(pd_v.min_distance, st_v.min_distance))
    for kv in kinds.values():  # the first failing point of the subsample -> one past the last good point of the path
        kv.reach = 0 if kv.reach == 0 else P if kv.reach >= len(sub) else int(sub[kv.reach - 1]) + 1
    configured_gain = None
    try:
        Ks = problem.law.state_gain  # scale_fb K_s of a pd / state law (None for the paper kind)
    except (AttributeError, ValueError):
        Ks = None
    if Ks is not None:  # the configured gain itself, frozen at every path point: A - B Gamma K_s
        mr = max_re(As - np.einsum("pij,jk->pik", Bs, Ks))
        k_bad = first_false(mr < -STABLE_TOL)
        configured_gain = (float(mr[-1]), None if k_bad == P else float(path.at[k_bad]),
                           float(np.linalg.norm(arm.S @ Ks[:, :n], 2)))
    u_hold = path.u[-1]
    d = Diagnosis(at=path.at, y=path.y, q=path.q, u=path.u, det_D=detD, crossings=crossings, max_re_open=max_re_open,
                  max_re_zero=max_re_zero, zeros_final=zeros[P - 1], eig_open_final=eig_final, static_gain_det=g_det,
                  gain_changes=g_changes, u_hold=u_hold, u_path_max=np.abs(path.u).max(axis=0),
                  u_lim=None if problem.u_lim is None else np.asarray(problem.u_lim, dtype=float), kinds=kinds,
                  configured=configured_kind(problem.law), uses_D_inverse=uses_D_inverse(problem.law),
                  configured_gain=configured_gain)
    _words(d, problem, kappa)
    return d


def _runs(at: np.ndarray, flag: np.ndarray, what: str) -> str:
    """``what for t in [a, b] s, ...``: the time spans of the runs of consecutive True in ``flag``."""
    spans, k = [], 0
    while k < len(flag):
        if flag[k]:
            j = k
            while j + 1 < len(flag) and flag[j + 1]:
                j += 1
            spans.append(f"[{at[k]:.3g}, {at[j]:.3g}]")
            k = j + 1
        else:
            k += 1
    return f"{what} for t in " + ", ".join(spans[:3]) + (" ..." if len(spans) > 3 else "") + " s"


#: D(x0) counts as singular when its smallest singular value is below this fraction of ||J|| ||M^-1|| ||S||
SINGULAR_D = 1e-12


def singular_start_D(problem: ILCProblem) -> str | None:
    """Why D(x0) = J M^-1 S of the controller's model at x0 = (q0, 0) is singular, or None (a square D only): its
    singular values, the smallest below :data:`SINGULAR_D` of ||J|| ||M^-1|| ||S|| (an output the input does not
    reach at the relative degree, e.g. the sum of two prismatic joints in series with only the first actuated,
    where D = 0 at every state)."""
    arm, out = problem.ctrl, problem.output
    if out.p != arm.m:
        return None
    q0 = np.asarray(problem.q0, dtype=float)
    _y, J, _ = out.evaluate(arm, q0, np.zeros(arm.n))
    J = np.asarray(J, dtype=float)
    try:
        Minv = np.linalg.inv(arm.mass_matrix(q0))
    except np.linalg.LinAlgError:
        return f"M(q0) is singular at q0 = {q0.tolist()}"
    D = J @ Minv @ arm.S
    sv = np.linalg.svd(D, compute_uv=False)
    scale = float(np.linalg.norm(J, 2) * np.linalg.norm(Minv, 2) * np.linalg.norm(arm.S, 2)) or 1.0
    if np.isfinite(sv).all() and sv.min() > SINGULAR_D * scale:
        return None
    return (f"D(x0) = J M^-1 S at q0 = {q0.tolist()} is singular (singular values "
            f"{', '.join(f'{v:.3g}' for v in sv)}): the input does not reach y'' there (the output's relative degree "
            f"is above {problem.r} at x0)")


def _yw(y) -> str:
    return f"y = {vec(y)}"


def _words(d: Diagnosis, problem: ILCProblem, kappa: float) -> None:
    """The context lines and the findings (one line each) of a diagnosis."""
    p = d.y.shape[1]
    yunit = "rad" if problem.output.linear else ""
    L, F = d.lines, d.findings
    yf = d.y[-1]
    # D along the path
    L.append(f"quasi-static path: {len(d.at)} equilibria for t in [0, {d.at[-1]:.3g}] s, y from {vec(d.y[0])} to "
             f"{vec(yf)}; det D(x) at rest in [{d.det_D.min():.3g}, {d.det_D.max():.3g}]"
             + (f", zero at {', '.join(f'{_yw(c[1:])} (t = {c[0]:.3g} s)' for c in d.crossings)}"
                if len(d.crossings) else ", no zero crossing"))
    # zeros and open loop
    z = d.zeros_final
    rhp = z[z.real > 0]
    nmp_path = bool(np.nanmax(d.max_re_zero) > 0) if np.isfinite(d.max_re_zero).any() else False
    pos = d.max_re_zero[d.max_re_zero > 0] if nmp_path else np.zeros(0)
    if p == problem.ctrl.m:
        zs = ", ".join(f"{x.real:+.3g}" if abs(x.imag) < 1e-9 else f"{x.real:+.3g}{x.imag:+.3g}i" for x in z) or "none"
        L.append(f"transmission zeros at the final pose [1/s]: {zs} ("
                 + ("non-minimum phase: right-half-plane zero" + ("s " if rhp.size > 1 else " ")
                    + ", ".join(f"{x.real:+.3g}" for x in rhp) if rhp.size else "minimum phase")
                 + "); along the path " + (_runs(d.at, d.max_re_zero > 0, "non-minimum phase")
                                           + f" (largest real part of a zero there {np.nanmin(pos):+.3g} to "
                                             f"{np.nanmax(pos):+.3g} 1/s)"
                                           if nmp_path else "minimum phase everywhere"))
    ure = float(d.eig_open_final.real.max())
    L.append("final pose open loop: " + (f"UNSTABLE (eigenvalue {ure:+.3g} 1/s)" if ure > STABLE_TOL
                                          else f"stable (largest real part {ure:+.3g} 1/s)")
             + "; along the path " + (_runs(d.at, d.max_re_open > STABLE_TOL, "unstable")
                                      if np.any(d.max_re_open > STABLE_TOL) else "stable everywhere"))
    # feedback kinds
    for k, v in d.kinds.items():
        tag = " (configured)" if k == d.configured else ""
        if v.path:
            L.append(f"feedback {k}{tag}: {v.gain} stabilises the final equilibrium and the whole path within kappa = "
                     f"{kappa:g} (||K - K_fb|| = {v.distance:.3g})")
        elif v.final:
            L.append(f"feedback {k}{tag}: {v.gain} stabilises the final equilibrium within kappa = {kappa:g} "
                     f"(||K - K_fb|| = {v.distance:.3g}), but no gain within kappa holds the whole path: {v.detail}")
        else:
            L.append(f"feedback {k}{tag}: no gain within kappa = {kappa:g} stabilises the final equilibrium "
                     + (f"(smallest ||K - K_fb|| of the stabilising gains tried: {v.min_distance:.3g})"
                        if np.isfinite(v.min_distance) else "(none found that stabilises it)"))
    if d.configured_gain is not None:
        re_f, t_bad, dist = d.configured_gain
        L.append(f"configured {d.configured} gain: " + ("stabilises" if re_f < -STABLE_TOL else "does NOT stabilise")
                 + f" the final equilibrium (largest real part {re_f:+.3g} 1/s), "
                 + ("and every path point" if t_bad is None else f"not the path point at t = {t_bad:.3g} s")
                 + f"; ||K - K_fb|| = {dist:.3g}")
    # static gain
    if len(d.gain_changes):
        L.append("static gain dy/du changes sign at " + ", ".join(f"{_yw(c[1:])} (t = {c[0]:.3g} s)"
                                                                    for c in d.gain_changes)
                 + f": the static input u(y) is not monotone (peak {vec(d.u_path_max)} N m on the path)")
    else:
        L.append("static gain: keeps its sign along the path (u(y) monotone)")
    L.append(f"static holding input at the final pose: {vec(d.u_hold)} N m (path maximum |u| {vec(d.u_path_max)})"
             + (f", input limits {vec(d.u_lim)}" if d.u_lim is not None else ", no input limits"))

    # ---------------------------------------------------------------- findings
    others = [k for k, v in d.kinds.items() if k != d.configured and v.path]
    better = "; ".join(f"controller.feedback.kind: {k} ({d.kinds[k].gain}) holds the whole path within kappa"
                       for k in others)

    def reach_of(k_bad: int) -> str:
        if k_bad < 1 or k_bad >= len(d.at):
            return ""
        return f"a smaller target (largest reachable: y_f = {vec(d.y[int(k_bad) - 1])} {yunit})".replace(" )", ")")

    if d.u_lim is not None and np.any(np.abs(d.u_hold) > d.u_lim):
        over = np.abs(d.u_hold) > d.u_lim
        ok = np.all(np.abs(d.u) <= d.u_lim[None], axis=1)
        kb = first_false(ok)
        msg = (f"the static input holding y_f = {vec(yf)} is {vec(np.abs(d.u_hold)[over])} N m but the input limit "
               f"(robot.effort_limits) is {vec(d.u_lim[over])} N m: no law can hold the target; raise the limit, "
               "stiffen the springs or choose " + (reach_of(kb) or "a smaller target"))
        F.append(msg)
        d.blocking.append(msg)
        d.impossible.append(msg)
    elif d.u_lim is not None and np.any(d.u_path_max > d.u_lim):
        kb = first_false(np.all(np.abs(d.u) <= d.u_lim[None], axis=1))
        F.append(f"the static input along the path reaches {vec(d.u_path_max)} N m, above the input limit "
                 f"{vec(d.u_lim)} N m (at {_yw(d.y[kb])}, t = {d.at[kb]:.3g} s): the motion cannot be followed "
                 "slowly; raise the limit or choose " + (reach_of(kb) or "another reference"))
    start = singular_start_D(problem)
    if start and d.uses_D_inverse:
        fb = d.configured == "paper"
        needs = " and ".join((["the feedback gain (6)"] if fb else [])
                             + (["the feedforward gain (6)"] if problem.law.feedforward
                                and problem.law.ff_rule == "paper" else []))
        msg = (f"Assumption 1 fails at the start: {start}; {needs} divide{'s' if ' and ' not in needs else ''} by "
               "D(x): use controller.feedback.kind pd or state with an optimisation rule (controller.feedforward."
               "rule norm_optimal or gradient), or an output the actuated joints move directly")
        F.append(msg)
        d.blocking.append(msg)
    elif start:
        L.append(f"{start}: not fatal for this law (it needs no D^-1)")
    if len(d.crossings):
        c = d.crossings[0]
        kb = int(np.searchsorted(d.at, c[0]))
        where = f"{_yw(c[1:])} {yunit} (t = {c[0]:.3g} s of the reference)".replace("  ", " ")
        if d.uses_D_inverse:
            fb = d.configured == "paper"
            ff = problem.law.feedforward and problem.law.ff_rule == "paper"
            needs = " and ".join((["the feedback gain (6)"] if fb else [])
                                 + (["the feedforward gain (6)"] if ff else []))
            change = ", ".join((["a feedback kind that needs none (controller.feedback.kind: pd or state)"] if fb
                                else []) + (["a learning rule that needs none (norm_optimal, gradient)"] if ff else []))
            F.append(f"det D(x) = 0 on the quasi-static path at {where}: the relative degree is lost and {needs} "
                     f"need{'s' if not (fb and ff) else ''} D^-1; use {change}, "
                     + (reach_of(kb) or "a smaller target") + ", stiffer springs or another output")
        else:
            L.append(f"det D(x) = 0 at {where}: not fatal for this law (it needs no D^-1)")
    cv = d.kinds.get(d.configured)
    if d.configured_gain is not None and d.configured_gain[0] >= -STABLE_TOL and cv is not None and cv.final:
        F.append(f"the configured {d.configured} gain does not stabilise the final equilibrium (largest real part "
                 f"{d.configured_gain[0]:+.3g} 1/s) but {cv.gain} does within kappa = {kappa:g}; set it, or "
                 "controller.gain_rule: kappa")
    if d.configured == "off" and ure > STABLE_TOL:
        F.append(f"the final pose is open-loop unstable ({ure:+.3g} 1/s) and the feedback is off: turn it on "
                 f"(controller.feedback.enabled){'; ' + better if better else ''}")
    elif cv is not None and not cv.final:
        alt = [k for k, w in d.kinds.items() if k != d.configured and w.final]
        why = ([f"open-loop unstable, {ure:+.3g} 1/s"] if ure > STABLE_TOL else []) + (
            [f"output non-minimum phase, zero{'s' if rhp.size > 1 else ''} "
             + ", ".join(f"{x.real:+.3g}" for x in rhp) + " 1/s"] if rhp.size else [])
        if alt:
            change = f"; use controller.feedback.kind: {alt[0]} ({d.kinds[alt[0]].gain})"
        elif any(np.isfinite(w.min_distance) for w in d.kinds.values()):
            change = f"; raise kappa to at least {min(w.min_distance for w in d.kinds.values()):.3g}"
        else:
            change = "; stiffer springs or another output"
        msg = (f"no gain of the configured feedback ({d.configured}) within kappa = {kappa:g} stabilises the final "
               "equilibrium" + (f" ({'; '.join(why)})" if why else "")
               + (f"; the smallest ||K - K_fb|| of the stabilising gains tried is {cv.min_distance:.3g}"
                  if np.isfinite(cv.min_distance) else "; no gain of this kind tried stabilises it")
               + change + (f", or {reach_of(cv.reach)}" if reach_of(cv.reach) else ""))
        F.append(msg)
        d.blocking.append(msg)
    elif cv is not None and not cv.path:
        F.append(f"no constant gain of the configured feedback ({d.configured}) within kappa = {kappa:g} stabilises "
                 f"the whole path ({cv.detail})"
                 + (f"; {better}" if better else "; no feedback kind holds it within kappa")
                 + (f", or {reach_of(cv.reach)}" if reach_of(cv.reach) else ""))
