"""The checks of a trial: Assumption 1 along the recorded trial (:func:`check_decoupling`), the divergence bounds
(:func:`divergence_reason`), the safety envelope (:class:`Envelope`, :func:`envelope_violation`) and the
disturbances that move the state at once (:func:`apply_jump`, :func:`displacement_samples`). Both backends of the core
use them, so that a lane stops for the same reason, at the same sample, on each.

Safety envelope. At every sample t_k of a trial (the state after a disturbance's jump included) the plant must keep::

    q_lo_i <= q_i(t_k) <= q_hi_i,   |q'_i(t_k)| <= dq_max_i   (every joint i),
    |u_a(t_k)| <= u_max_a                                       (every input a: the input the plant receives)

The first sample that breaks one of them stops the trial there (its samples from t_k on are NaN, as after a
divergence); :class:`Violation` names the joint, the time, the value and the limit. The input the plant receives is
already saturated to ``robot.effort_limits``, so ``u_max`` is a check, not a second saturation: with its default (the
effort limits) a saturated input never breaks it, a smaller ``u_max`` (or one without effort limits) stops the trial
at the first sample whose received input exceeds it.
"""

from __future__ import annotations

from dataclasses import dataclass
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


def state_reason(x: np.ndarray, n: int, q_max: float, dq_max: float, envelope: "Envelope | None",
                 t: float) -> tuple[str, "Violation | None"]:
    """Why the state ``x = (q, q', ...)`` at time t stops its trial ('' and None if it does not): a non-finite state
    (divergence), else outside the safety envelope (its :class:`Violation`), else outside the divergence bounds."""
    q, v = x[:n], x[n:2 * n]
    qa, va = float(np.abs(q).max()), float(np.abs(v).max())
    if not (np.isfinite(qa) and np.isfinite(va)):
        return "non-finite state", None
    if envelope is not None:
        viol = envelope.state_violation(q, v, t)
        if viol is not None:
            return viol.line(), viol
    return divergence_reason(qa, va, q_max, dq_max), None


def displacement_samples(disturbances: Sequence[Disturbance]) -> list[int]:
    """Samples at which a displacement disturbance moves q (D(x) may jump there)."""
    return [d.k for d in disturbances if d.kind == "displacement"]




# ---------------------------------------------------------------------------------------------------- envelope
@dataclass(frozen=True, eq=False)
class Envelope:
    """The safety envelope of every trial (module docstring): joint position bounds ``q_lo <= q <= q_hi`` (n,),
    velocity bounds ``|q'| <= dq_max`` (n,), input bounds ``|u| <= u_max`` (m,; inf: not checked), and the names the
    verdict uses: ``joints`` (the URDF's joint names), ``inputs`` (the actuated joints') and ``units`` (rad or m per
    joint)."""

    q_lo: np.ndarray
    q_hi: np.ndarray
    dq_max: np.ndarray
    u_max: np.ndarray
    joints: tuple[str, ...]
    inputs: tuple[str, ...]
    units: tuple[str, ...] = ()

    def unit(self, i: int) -> str:
        return self.units[i] if i < len(self.units) else "rad"

    def state_violation(self, q: np.ndarray, v: np.ndarray, t: float) -> "Violation | None":
        """The envelope's verdict on one finite state (None: inside). Position before velocity; among the joints the
        one furthest outside relative to its bound (the first such joint on a tie)."""
        over = np.maximum(q - self.q_hi, self.q_lo - q)
        if np.any(over > 0):
            span = np.maximum(np.maximum(np.abs(self.q_hi), np.abs(self.q_lo)), 1e-300)
            i = int(np.argmax(np.where(over > 0, over / span, -np.inf)))
            low = q[i] < self.q_lo[i]
            return Violation(self.joints[i], i, float(t), "q", float(q[i]),
                             float(self.q_lo[i] if low else self.q_hi[i]), "q_min" if low else "q_max",
                             self.unit(i))
        av = np.abs(v)
        if np.any(av > self.dq_max):
            i = int(np.argmax(np.where(av > self.dq_max, av / self.dq_max, -np.inf)))
            return Violation(self.joints[i], i, float(t), "q'", float(v[i]), float(self.dq_max[i]), "dq_max",
                             self.unit(i) + "/s")
        return None

    def input_violation(self, u: np.ndarray, t: float) -> "Violation | None":
        """The envelope's verdict on the input the plant receives at one sample (None: inside)."""
        au = np.abs(u)
        if np.any(au > self.u_max):
            a = int(np.argmax(np.where(au > self.u_max, au / self.u_max, -np.inf)))
            unit = "N" if self.unit(self.input_joint(a)) == "m" else "N m"
            return Violation(self.inputs[a], a, float(t), "u", float(u[a]), float(self.u_max[a]), "u_max", unit)
        return None

    def input_joint(self, a: int) -> int:
        name = self.inputs[a]
        return self.joints.index(name) if name in self.joints else 0

    def describe(self) -> dict:
        """The envelope as plain numbers (the result file's ``/safety`` attributes)."""
        return {"q_min": self.q_lo.tolist(), "q_max": self.q_hi.tolist(), "dq_max": self.dq_max.tolist(),
                "u_max": [float(x) if np.isfinite(x) else None for x in self.u_max], "joints": list(self.joints),
                "inputs": list(self.inputs)}


@dataclass(frozen=True)
class Violation:
    """Where a trial left the safety envelope: ``joint`` (URDF name; for an input, its actuated joint's), its index
    (joint index, or input index for ``quantity = "u"``), the sample's time ``t`` [s], the ``quantity`` (``q``, ``q'``
    or ``u``), its ``value``, the ``limit`` it broke and which bound (``q_max``, ``q_min``, ``dq_max``, ``u_max``)."""

    joint: str
    index: int
    t: float
    quantity: str
    value: float
    limit: float
    bound: str
    unit: str = "rad"

    def line(self) -> str:
        """One line: ``left the safety envelope: joint <name> at t = <t> s, q = <value> rad > q_max = <limit> rad``
        (``|q'|``, ``|u|`` with their units for the velocity and input bounds, ``<`` for ``q_min``)."""
        rel = "<" if self.bound == "q_min" else ">"
        value = abs(self.value) if self.quantity != "q" else self.value
        what = f"|{self.quantity}|" if self.quantity != "q" else "q"
        return (f"left the safety envelope: joint {self.joint} at t = {self.t:.3f} s, {what} = {value:.3g} "
                f"{self.unit} {rel} {self.bound} = {self.limit:.3g} {self.unit}")

    def as_dict(self) -> dict:
        return {"joint": self.joint, "index": self.index, "t": self.t, "quantity": self.quantity,
                "value": self.value, "limit": self.limit, "bound": self.bound, "unit": self.unit}
