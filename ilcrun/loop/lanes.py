"""Lanes of the closed-loop core: :class:`Lane` (one closed loop: plant, controller's model, output map, law,
reference, start and bounds) and :class:`LaneConstants`, the per-lane constants of the step stacked over a leading
lane axis (matrices as :class:`LaneMatrix`, whose product is one 2-D matmul when every lane holds the same matrix).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ilcrun.law.mixed import MixedILCLaw
from ilcrun.loop.checks import Envelope
from ilcrun.model.arm import ArmModel
from ilcrun.model.outputs import FrameOutput, LinearOutput


# ---------------------------------------------------------------------------------------------------- lanes
class LaneMatrix:
    """A matrix per lane, (P, a, b); ``mv(v)`` is the product with a vector per lane, v (P, b) -> (P, a).
    When every lane holds the same matrix the product is one 2-D ``v @ M^T`` (the common case, and faster)."""

    def __init__(self, M: np.ndarray):
        self.M = M
        self.shared = bool(len(M)) and bool(np.all(M == M[:1]))
        self.MT = np.ascontiguousarray(M[0].T) if self.shared else None

    def mv(self, v: np.ndarray) -> np.ndarray:
        if self.shared:
            return v @ self.MT
        return np.matmul(self.M, v[..., None])[..., 0]

    def take(self, keep) -> "LaneMatrix":
        return LaneMatrix(self.M[keep])

    def repeat(self, R: int) -> "LaneMatrix":
        return LaneMatrix(np.repeat(self.M[:1], R, axis=0))


@dataclass
class Lane:
    """One lane's closed loop: plant, controller's model, output map, law, reference, start and bounds."""

    plant: ArmModel
    ctrl: ArmModel
    output: LinearOutput | FrameOutput
    law: MixedILCLaw
    y_d: np.ndarray          # (N, p, r+1)
    q0: np.ndarray
    dt: float
    q_max: float = 100.0
    dq_max: float = 1e4
    backend: str = "pinocchio"   # auto | pinocchio | casadi (simulation.backend)
    jit: bool = False  # simulation.jit
    u_lim: np.ndarray | None = (
        None  # (m,) input limits |u_i| <= u_lim_i saturating the plant's input (robot.effort_limits)
    )
    x_ref: np.ndarray | None = None  # (N, 2n) x*(t) a pd / state feedback tracks (ilcrun.law.feedback); (1, 2n) held
    envelope: Envelope | None = None  # the safety envelope checked at every sample (None: not checked)


class LaneConstants:
    """Per-lane constants as arrays over lanes (first axis); matrices as :class:`LaneMatrix`."""

    C: np.ndarray | None
    GX: LaneMatrix | None
    G2C: LaneMatrix | None
    Cm: LaneMatrix | None
    env_lo: np.ndarray | None
    env_hi: np.ndarray | None
    env_dq: np.ndarray | None
    env_u: np.ndarray | None

    PER_LANE = ("Kqrp", "Kqrc", "model_loop", "q_max", "dq_max", "same", "C", "GX", "G2C", "Cm", "KHpm", "KHcm",
                "U0m", "U1m", "U2m", "Ur_invm", "gUrm", "Pinm", "gUr_s", "ulim", "Ksm", "sf_lane", "env_lo", "env_hi",
                "env_dq", "env_u")

    def __init__(self, lanes: Sequence[Lane]):
        self.Kqrp = np.array([l.plant.K * l.plant.q_rest for l in lanes])
        self.Kqrc = np.array([l.ctrl.K * l.ctrl.q_rest for l in lanes])
        U = np.array([l.law.ups_fb for l in lanes])                            # (P, r+1, m, m)
        gUr = np.array([(l.law.scale_fb if l.law.feedback and l.law.fb_kind == "paper" else 0.0)
                        * l.law.ups_fb[l.law.r] for l in lanes])
        Ur_inv = np.array([l.law.Ur_fb_inv for l in lanes])
        self.model_loop = np.array([l.law.loop == "model" for l in lanes])
        self.q_max = np.array([float(l.q_max) for l in lanes])
        self.dq_max = np.array([float(l.dq_max) for l in lanes])
        self.same = np.array([l.plant is l.ctrl for l in lanes])
        self.C = np.array([l.output.C for l in lanes]) if all(l.output.linear for l in lanes) else None
        self.SpT = np.ascontiguousarray(lanes[0].plant.S.T)
        if self.C is not None:  # linear output: e_fb = c - [U0 C, U1 C] x - U2 L2, L2 = C a0 (model) or y''_prev
            self.GX = LaneMatrix(np.concatenate([U[:, 0] @ self.C, U[:, 1] @ self.C], axis=2))
            self.G2C = LaneMatrix(U[:, 2] @ self.C)
            self.Cm = LaneMatrix(self.C)
        else:
            self.GX = self.G2C = self.Cm = None
        # tau_p = Kqr - [K, H] x as one product with the stacked state x = [q; q'] (n x 2n per lane)
        self.KHpm = LaneMatrix(np.array([np.hstack([np.diag(l.plant.K), np.diag(l.plant.H)]) for l in lanes]))
        self.KHcm = LaneMatrix(np.array([np.hstack([np.diag(l.ctrl.K), np.diag(l.ctrl.H)]) for l in lanes]))
        self.U0m, self.U1m, self.U2m = LaneMatrix(U[:, 0]), LaneMatrix(U[:, 1]), LaneMatrix(U[:, 2])
        self.Ur_invm, self.gUrm = LaneMatrix(Ur_inv), LaneMatrix(gUr)
        self.Pinm = LaneMatrix(np.array([l.law.input_map for l in lanes]))
        self.gUr_s = (
            gUr[:, :, 0] * Ur_inv[:, :, 0] if gUr.shape[1] == 1 else None
        )  # m = 1: Gamma Ups_r Ups_r^-1, (P, 1)
        # input limits (P, m): inf for a lane without; None when no lane has any (the step then does not clip)
        m = lanes[0].plant.m
        self.ulim = None if all(getattr(l, "u_lim", None) is None for l in lanes) else np.array(
            [np.full(m, np.inf) if getattr(l, "u_lim", None) is None else np.asarray(l.u_lim, float) for l in lanes])
        # pd / state feedback (ilcrun.law.feedback): u = w + c - Gamma K_s x with c_k = Gamma K_s x*(t_k); Ksm the
        # per-lane Gamma K_s (P, m, 2n), zero for a paper lane; sf_lane which lanes have it
        n = lanes[0].plant.n
        Ks = [l.law.state_gain for l in lanes]
        self.sf_lane = np.array([g is not None for g in Ks])
        self.Ksm = LaneMatrix(np.array([np.zeros((m, 2 * n)) if g is None else g for g in Ks]))
        # the safety envelope (P, n) / (P, m), +-inf for a lane without; None when no lane has one
        self.env_lo = self.env_hi = self.env_dq = self.env_u = None
        if any(getattr(l, "envelope", None) is not None for l in lanes):
            n = lanes[0].plant.n
            inf = np.inf
            envs = [getattr(l, "envelope", None) for l in lanes]
            self.env_lo = np.array([np.full(n, -inf) if e is None else e.q_lo for e in envs], dtype=float)
            self.env_hi = np.array([np.full(n, inf) if e is None else e.q_hi for e in envs], dtype=float)
            self.env_dq = np.array([np.full(n, inf) if e is None else e.dq_max for e in envs], dtype=float)
            self.env_u = np.array([np.full(m, inf) if e is None else e.u_max for e in envs], dtype=float)
        self.P = len(lanes)
        self._derive()

    def _derive(self):
        self.all_same = bool(self.same.all())
        self.all_model = bool(self.model_loop.all())
        self.no_model = not self.model_loop.any()
        self.fb_any = bool(np.any(self.gUrm.M != 0))
        self.sf_any = bool(np.any(self.sf_lane))
        self.sf_all = bool(np.all(self.sf_lane))
        self.env_on = self.env_lo is not None
        self.env_u_on = self.env_u is not None and bool(np.isfinite(self.env_u).any())

    def env_bound(self) -> float:
        """A bound b with: every |x_i| <= b implies the state is inside every lane's envelope (0 when none is)."""
        lo, hi, dq = self.env_lo, self.env_hi, self.env_dq
        if lo is None or hi is None or dq is None:
            return np.inf
        return float(max(0.0, min(np.min(-lo), np.min(hi), np.min(dq))))

    def one(self) -> "LaneConstants":
        """The constants of a one-lane set without the lane axis (for the 1-D single-lane step)."""
        new = object.__new__(LaneConstants)
        new.__dict__.update(self.__dict__)
        for name in self.PER_LANE:
            v = getattr(self, name)
            if v is not None and not isinstance(v, LaneMatrix):
                setattr(new, name, v[0])
        return new

    def repeat(self, R: int) -> "LaneConstants":
        """The constants of a one-lane set repeated for R lanes."""
        new = object.__new__(LaneConstants)
        new.__dict__.update(self.__dict__)
        for name in self.PER_LANE:
            v = getattr(self, name)
            if isinstance(v, LaneMatrix):
                setattr(new, name, v.repeat(R))
            elif v is not None:
                setattr(new, name, np.repeat(v[:1], R, axis=0))
        new.P = R
        new._derive()
        return new

    def take(self, keep: np.ndarray) -> "LaneConstants":
        new = object.__new__(LaneConstants)
        new.__dict__.update(self.__dict__)
        for name in self.PER_LANE:
            v = getattr(self, name)
            if v is not None:
                setattr(new, name, v.take(keep) if isinstance(v, LaneMatrix) else v[keep])
        new.P = int(np.sum(keep)) if np.asarray(keep).dtype == bool else len(keep)  # a mask or lane indices
        new._derive()
        return new
