"""Which feedback kind stabilises the quasi-static path: the part of :mod:`ilcrun.analysis.diagnosis` that closes
the open-loop linearisation (10) at each path point with a gain of each kind and asks for max Re eig < 0 (each
point frozen), with the stiffness the feedback adds, ||K - K_fb||_2 = ||S F_q||_2 (F_q = du_fb/dq), within kappa:

* ``paper`` (law (6)): the model loop's linear counterpart of Prop. 1 (:func:`ilcrun.analysis.stability.
  linear_counterpart`), ``A + B K_lc(Gamma)``, ``K_lc = -(I + Gamma Ups_r)^-1 Gamma Ups_r D^-1 Ups_r^-1 sum_i Ups_i
  C A^i``, for every Gamma of the kappa search grid; at the final point the kappa rule's table (the implemented loop
  as configured, :func:`ilcrun.analysis.kappa.kappa_table`) replaces it when given; one constant Gamma must
  stabilise every point;
* ``pd`` (``u_fb = Kp (q*_a - q_a) + Kd (q*'_a - q'_a)``, one kp and one kd on every actuated joint):
  ``A - B [kp S^T, kd S^T]``, ||K - K_fb|| = kp; kp on a grid up to kappa (beyond it, up to 1e4, for the smallest
  stabilising one), kd on :data:`PD_KD`;
* ``state`` (``u_fb = -K_s (x - x*)``): K_s by LQR at the final equilibrium (:func:`scipy.linalg.
  solve_continuous_are` on (10), Q = I_2n, R = rho I_m, rho on :data:`LQR_RHO`), ``A - B K_s`` at every path point,
  ||K - K_fb|| = ||S K_s[:, :n]||_2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sl

STABLE_TOL = 1e-9            # max Re eig below -STABLE_TOL counts as stable
PD_KD = (0.0, 0.01, 0.1, 0.3, 1.0)                 # kd [N m s/rad] tried with every kp
LQR_RHO = (1e-2, 1.0, 1e2, 1e4, 1e6)  # R = rho I of the LQR designs tried


@dataclass
class KindVerdict:
    """Whether feedback of one kind, with a gain within kappa, stabilises the final equilibrium and the whole path."""

    kind: str
    final: bool                  # some gain within kappa stabilises the final equilibrium
    path: bool                   # one gain within kappa stabilises every path point
    gain: str                    # the gain found (words), "" if none
    distance: float              # ||K - K_fb|| of that gain (final or path one), nan if none
    min_distance: float          # smallest ||K - K_fb|| of a gain stabilising the final equilibrium (inf: none found)
    reach: int                   # one past the last path point up to which every point is stabilisable (P: all)
    detail: str = ""             # why the path fails (words)



def _fmt(x: float, d: int = 3) -> str:
    return f"{x:.{d}g}"


def vec(v) -> str:
    v = np.atleast_1d(np.asarray(v, dtype=float))
    return ", ".join(_fmt(x) for x in v) if v.size > 1 else _fmt(float(v[0]))


def max_re(mats: np.ndarray) -> np.ndarray:
    """Largest real part of the eigenvalues of a stack of square matrices (..., d, d)."""
    return np.linalg.eigvals(mats).real.max(axis=-1)


def first_false(ok: np.ndarray) -> int:
    """Index of the first False (len when all True)."""
    bad = np.flatnonzero(~ok)
    return int(bad[0]) if bad.size else len(ok)


def paper_verdict(law, S: np.ndarray, at: np.ndarray, problem_y: np.ndarray, As, Bs, Cs, Ds, scales, kappa,
                   final_table) -> KindVerdict:
    """The paper's law (6) along the path (module docstring)."""
    n, m = S.shape
    Ur = law.ups_fb[law.r]
    Urinv = np.linalg.inv(Ur)
    gs = np.array([g for g in scales if abs(np.linalg.det(np.eye(m) + g * Ur)) >= 1e-9])
    P = len(As)
    # sum_i Ups_i C A^i at every point (P, m, 2n)
    Apow = np.broadcast_to(np.eye(2 * n), As.shape).copy()
    Ssum = np.zeros((P, m, 2 * n))
    for i in range(law.r + 1):
        Ssum += law.ups_fb[i] @ Cs @ Apow
        Apow = Apow @ As
    base = Ur @ np.linalg.solve(Ds, np.broadcast_to(Urinv, Ds.shape)) @ Ssum     # Ups_r D^-1 Ups_r^-1 Ssum (P, m, 2n)
    loops = np.stack([np.linalg.inv(np.eye(m) + g * Ur) * g for g in gs])        # (G, m, m): g (I + g Ur)^-1
    K = -np.einsum("gij,pjk->pgik", loops, base)                                 # (P, G, m, 2n)
    Acl = As[:, None] + np.einsum("pij,pgjk->pgik", Bs, K)
    stable = max_re(Acl) < -STABLE_TOL                                          # (P, G)
    dist = np.linalg.norm(np.einsum("ij,pgjk->pgik", S, K[..., :n]), ord=2, axis=(-2, -1))
    within = dist <= kappa
    ok = stable & within
    if final_table:  # the implemented loop as configured decides at the final point
        tab = {round(g, 12): (st, d) for g, st, d in final_table}
        fin = np.array([tab.get(round(float(g), 12), (ok[-1, i], dist[-1, i])) for i, g in enumerate(gs)], dtype=float)
        ok[-1] = (fin[:, 0] > 0) & (fin[:, 1] <= kappa)
        stable[-1], dist[-1] = fin[:, 0] > 0, fin[:, 1]
    final = bool(ok[-1].any())
    on_path = ok.all(axis=0)
    stab_final = dist[-1][stable[-1]]
    min_d = float(stab_final.min()) if stab_final.size else float("inf")
    reach_ok = ok.any(axis=1)
    k_bad = first_false(reach_ok)
    if on_path.any():
        i = int(np.argmax(np.where(on_path, np.abs(gs), -1.0)))
        return KindVerdict("paper", final, True, f"Gamma_fb = {gs[i]:.3g}", float(dist[-1, i]), min_d, P)
    # why: the signs of Gamma that stabilise each point
    neg = (ok & (gs < 0)[None]).any(axis=1)
    pos = (ok & (gs > 0)[None]).any(axis=1)
    only_neg, only_pos, none = neg & ~pos, pos & ~neg, ~(neg | pos)
    detail = ""
    if only_neg.any() and only_pos.any():
        kn, kp = np.flatnonzero(only_neg), np.flatnonzero(only_pos)
        first, second = ("< 0", "> 0") if kn[0] < kp[0] else ("> 0", "< 0")
        k2 = kp[0] if kn[0] < kp[0] else kn[0]
        k1 = max(k for k in (kn if kn[0] < kp[0] else kp) if k < k2)
        detail = (f"only Gamma_fb {first} stabilises at t = {at[k1]:.3g} s (y = {vec(problem_y[k1])}), only Gamma_fb "
                  f"{second} at t = {at[k2]:.3g} s (y = {vec(problem_y[k2])})")
    elif none.any():
        k = int(np.flatnonzero(none)[0])
        detail = f"no scale within kappa stabilises the point at t = {at[k]:.3g} s (y = {vec(problem_y[k])})"
    if not detail:
        detail = "the scales stabilising one point do not stabilise the others"
    i = int(np.argmax(np.where(ok[-1], np.abs(gs), -1.0))) if final else -1
    return KindVerdict("paper", final, False, f"Gamma_fb = {gs[i]:.3g}" if final else "",
                       float(dist[-1, i]) if final else float("nan"), min_d,
                       k_bad, detail)


def pd_verdict(As, Bs, S, kappa) -> KindVerdict:
    cap = kappa if np.isfinite(kappa) else 100.0
    kps = np.linspace(cap / 20, cap, 20)
    wide = np.geomspace(max(cap, 1e-3), 1e4, 60)

    def grid(kp_list):
        pairs = [(kp, kd) for kp in kp_list for kd in PD_KD]
        F = np.stack([np.hstack([kp * S.T, kd * S.T]) for kp, kd in pairs])            # (G, m, 2n)
        Acl = As[:, None] - np.einsum("pij,gjk->pgik", Bs, F)
        return pairs, max_re(Acl) < -STABLE_TOL

    pairs, st = grid(kps)
    dist = np.array([kp for kp, _ in pairs])
    final = bool(st[-1].any())
    on_path = st.all(axis=0)
    reach = st.any(axis=1)
    k_bad = first_false(reach)
    if final:
        min_d = float(dist[st[-1]].min())
    else:
        pw, sw = grid(wide)
        dw = np.array([kp for kp, _ in pw])
        min_d = float(dw[sw[-1]].min()) if sw[-1].any() else float("inf")
    if on_path.any():
        i = int(np.flatnonzero(on_path)[0])  # the smallest kp that holds the whole path
        return KindVerdict("pd", final, True, f"kp = {pairs[i][0]:.3g}, kd = {pairs[i][1]:.3g}", float(dist[i]),
                           min_d, len(As))
    i = int(np.flatnonzero(st[-1])[0]) if final else -1
    return KindVerdict("pd", final, False, f"kp = {pairs[i][0]:.3g}, kd = {pairs[i][1]:.3g}" if final else "",
                       float(dist[i]) if final else float("nan"), min_d,
                       k_bad, "no (kp, kd) on the grid holds every path point")


def state_verdict(As, Bs, S, kappa) -> KindVerdict:
    n, m = S.shape
    A, B = As[-1], Bs[-1]
    gains, dists = [], []
    for rho in LQR_RHO:
        try:
            X = sl.solve_continuous_are(A, B, np.eye(2 * n), rho * np.eye(m))
        except (np.linalg.LinAlgError, ValueError):
            continue
        Ks = np.linalg.solve(rho * np.eye(m), B.T @ X)
        gains.append((rho, Ks))
        dists.append(float(np.linalg.norm(S @ Ks[:, :n], 2)))
    if not gains:
        return KindVerdict("state", False, False, "", float("nan"), float("inf"), 0,
                           "no LQR design at the final equilibrium ((A, B) not stabilisable)")
    Ks = np.stack([k for _, k in gains])
    d = np.array(dists)
    Acl = As[:, None] - np.einsum("pij,gjk->pgik", Bs, Ks)
    st = max_re(Acl) < -STABLE_TOL
    within = d <= kappa
    ok = st & within[None]
    final = bool(ok[-1].any())
    min_d = float(d[st[-1]].min()) if st[-1].any() else float("inf")
    on_path = ok.all(axis=0)
    k_bad = first_false(ok.any(axis=1))
    if on_path.any():
        i = int(np.argmax(np.where(on_path, d, -1.0)))
        return KindVerdict("state", final, True, f"LQR R = {gains[i][0]:.3g} I (Q = I)", float(d[i]), min_d, len(As))
    i = int(np.argmax(np.where(ok[-1], d, -1.0))) if final else -1
    return KindVerdict("state", final, False, f"LQR R = {gains[i][0]:.3g} I (Q = I)" if final else "",
                       float(d[i]) if final else float("nan"), min_d, k_bad,
                       "the gain designed at the final equilibrium does not hold every path point")

