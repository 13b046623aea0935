"""The checks of a trial: Assumption 1 along the recorded trial (:func:`check_decoupling`), the divergence bounds
(:func:`divergence_reason`) and the disturbances that move the state at once (:func:`apply_jump`,
:func:`displacement_samples`). Both backends of the core use them, so that a lane stops for the same reason on each.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from ilcrun.errors import RelativeDegreeError
from ilcrun.loop.rollout import Disturbance


def check_decoupling(D: np.ndarray, t: np.ndarray, d_min: float, d_cond_max: float, where: str,
                     jumps: Sequence[int] = ()) -> None:
    """Raise RelativeDegreeError at the first sample where D is (nearly) singular, or where det D changes sign
    between two consecutive finite samples (D lost rank between them). ``jumps`` are samples where a displacement
    disturbance moved q at once: a sign change from the sample before to such a sample is the jump's, not a rank loss
    along the motion, and is not counted."""
    finite = np.isfinite(D).all(axis=(1, 2))
    if not finite.any():
        return
    idx = np.flatnonzero(finite)
    Df = D[finite]
    m = D.shape[1]
    if m == 1:
        d = Df[:, 0, 0]
        smin, smax, det = np.abs(d), np.abs(d), d
    else:
        sv = np.linalg.svd(Df, compute_uv=False)
        smin, smax, det = sv[:, -1], sv[:, 0], np.linalg.det(Df)
    with np.errstate(divide="ignore"):
        cond = np.where(smin > 0, smax / np.where(smin > 0, smin, 1.0), np.inf)
    bad = (smin < d_min) | (cond > d_cond_max)
    contiguous = np.diff(idx) == 1
    if len(jumps):
        contiguous &= ~np.isin(idx[1:], np.asarray(list(jumps), dtype=int))
    flip = np.flatnonzero(contiguous & (np.sign(det[:-1]) * np.sign(det[1:]) < 0))
    k_bad = int(idx[np.flatnonzero(bad)[0]]) if bad.any() else None
    k_flip = int(idx[flip[0]]) if len(flip) else None
    if k_flip is not None and (k_bad is None or k_flip < k_bad):
        i = int(flip[0])
        n_flip = len(flip)
        raise RelativeDegreeError(
            f"{where}: relative degree lost between t = {t[k_flip]:.4f} and {t[k_flip + 1]:.4f} s: det D(x) of the "
            f"decoupling matrix D = J M^-1 S changes sign ({det[i]:.3g} -> {det[i + 1]:.3g}; {n_flip} sign change"
            f"{'s' if n_flip > 1 else ''} in the trial), so D is singular in between although every sampled value "
            f"passes divergence.d_min = {d_min:g}; Assumption 1 fails, the gains (6) need D^-1")
    if k_bad is not None:
        i = int(np.flatnonzero(bad)[0])
        raise RelativeDegreeError(
            f"{where}: relative degree lost at t = {t[k_bad]:.4f} s: decoupling matrix D(x) = J M^-1 S has smallest "
            f"singular value {smin[i]:.3g} (threshold divergence.d_min = {d_min:g}) and condition number "
            f"{cond[i]:.3g} (threshold divergence.d_cond_max = {d_cond_max:g}); Assumption 1 fails, the gains (6) need "
            f"D^-1"
        )


def decoupling_crossings(D: np.ndarray, t: np.ndarray, jumps: Sequence[int] = ()) -> list[tuple[int, float]]:
    """The D(x) crossings of a trial whose law needs no D^-1 (:func:`ilcrun.law.feedback.law_uses_D_inverse` false):
    ``(k, t_k)`` for every pair of consecutive finite samples k, k + 1 between which det D changes sign, or where
    D is exactly singular at k (samples ``jumps`` of a displacement disturbance not counted, as in
    :func:`check_decoupling`). Recorded on the rollout, not fatal."""
    finite = np.isfinite(D).all(axis=(1, 2))
    if not finite.any():
        return []
    idx = np.flatnonzero(finite)
    det = D[finite][:, 0, 0] if D.shape[1] == 1 else np.linalg.det(D[finite])
    contiguous = np.diff(idx) == 1
    if len(jumps):
        contiguous &= ~np.isin(idx[1:], np.asarray(list(jumps), dtype=int))
    flip = contiguous & (np.sign(det[:-1]) * np.sign(det[1:]) < 0)
    ks = sorted(set(idx[:-1][flip].tolist()) | set(idx[det == 0].tolist()))
    return [(int(k), float(t[k])) for k in ks]


def check_trial_decoupling(ro, law, d_min: float, d_cond_max: float, where: str, jumps: Sequence[int] = ()) -> None:
    """The relative-degree rule of a trial: where the law uses D^-1 (:func:`ilcrun.law.feedback.law_uses_D_inverse`)
    Assumption 1 must hold (:func:`check_decoupling`, a :class:`RelativeDegreeError` otherwise); elsewhere the D(x)
    crossings are recorded on the rollout (``ro.d_crossings``, :func:`decoupling_crossings`) and the trial stands."""
    from ilcrun.law.feedback import law_uses_D_inverse

    if law_uses_D_inverse(law):
        check_decoupling(ro.D, ro.t, d_min, d_cond_max, where, jumps)
    else:
        ro.d_crossings = decoupling_crossings(ro.D, ro.t, jumps)


def apply_jump(x: np.ndarray, d: Disturbance, n: int, minv: Callable) -> None:
    """A displacement (``q[idx] += delta``) or impulse (``q' += M(q)^-1 p`` with ``p[idx] = delta``, ``minv(q)`` the
    plant's M^-1) disturbance on one lane's state ``x = (q, q', ...)``, in place, at the start of its sample."""
    if d.kind == "impulse":
        imp = np.zeros(n)
        imp[d.idx] = d.delta
        x[n:2 * n] += minv(x[:n]) @ imp
    else:
        x[d.idx] += d.delta


def divergence_reason(qa: float, va: float, q_max: float, dq_max: float) -> str:
    """Why a state with ``max |q_i| = qa`` and ``max |q'_i| = va`` is outside the divergence bounds ('' if it is
    not)."""
    if not (np.isfinite(qa) and np.isfinite(va)):
        return "non-finite state"
    if qa > q_max:
        return f"|q| = {qa:.3g} > divergence.q_max = {q_max:g}"
    if va > dq_max:
        return f"|q'| = {va:.3g} > divergence.dq_max = {dq_max:g}"
    return ""


def displacement_samples(disturbances: Sequence[Disturbance]) -> list[int]:
    """Samples at which a displacement disturbance moves q (D(x) may jump there)."""
    return [d.k for d in disturbances if d.kind == "displacement"]


