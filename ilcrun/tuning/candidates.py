"""The candidates of ``ilcrun tune``: one law's controller section and u0 with what its learning run gave, the
problem kept from a config, and the batched learning runs (lockstep lanes) with the safety-envelope check of every
trial (:func:`envelope_violation`). Shared by the paper's search (:mod:`ilcrun.tuning.search`)
and the wider one (:mod:`ilcrun.tuning.family`)."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import yaml

from ilcrun.config import LoadedConfig, validate_raw
from ilcrun.errors import IlcrunError

#: a law learns when its final RMS is at most this times its trial-0 RMS (complete, inside the envelope)
LEARN_FACTOR = 0.5
#: candidates per lockstep batch
BATCH = 24
ONE_TURN = 2 * math.pi


def y_unit(lc: LoadedConfig) -> str:
    """The output's unit in tune's messages: m for a frame position output, rad otherwise."""
    return "m" if lc.config.output.kind == "frame_position" else "rad"


class TuneError(IlcrunError):
    """No candidate meets the constraints (the message names the binding one)."""


@dataclass
class Candidate:
    """One law of the family: its controller section and u0, and what its learning run gave."""

    controller: dict
    u0: Any
    label: str
    rms: list[float] = field(default_factory=list)
    status: str = ""
    message: str = ""
    stiffness_distance: float = float("nan")
    verdict: str = ""
    spectral_radius: float = float("nan")
    unsafe: str = ""   # '' or the first sample of a trial outside the safety envelope (ilcrun.tuning.family)

    @property
    def final(self) -> float:
        if self.status != "complete" or not self.rms or not np.isfinite(self.rms[-1]):
            return math.inf
        return float(self.rms[-1])

    @property
    def learns(self) -> bool:
        return self.final < math.inf and self.final <= LEARN_FACTOR * self.rms[0] and not self.unsafe


def problem_of(raw: dict) -> dict:
    p = copy.deepcopy(raw)
    p.pop("u0", None)
    ctrl = p.get("controller") or {}
    p["controller"] = {"kappa": ctrl["kappa"]} if isinstance(ctrl, dict) and "kappa" in ctrl else {}
    return p


def with_controller(problem: dict, controller: dict, u0) -> dict:
    raw = copy.deepcopy(problem)
    c = dict(controller)
    if "kappa" in problem.get("controller", {}):
        c["kappa"] = problem["controller"]["kappa"]
    raw["controller"] = c
    raw["u0"] = u0
    return raw


def loaded_config(lc: LoadedConfig, raw: dict, evaluation: bool | None = None) -> LoadedConfig:
    r = copy.deepcopy(raw)
    if evaluation is not None:
        r["evaluation"] = evaluation
    cfg = validate_raw(r, f"{lc.source or lc.path or 'config'} (tuned candidate)")
    return LoadedConfig(cfg, lc.path, yaml.safe_dump(r, sort_keys=False), r, source=lc.source)


def run_candidates(lc: LoadedConfig, cands: list[Candidate], threads: int, tick: Callable[[int], None]) -> None:
    """Real learning runs of the candidates (lockstep lanes), results written into them."""
    from ilcrun.experiment.batch import run_batch
    from ilcrun.experiment.experiment import Experiment

    exps, idx = [], []
    for i, c in enumerate(cands):
        try:
            raw = with_controller(problem_of(lc.raw), c.controller, c.u0)
            exps.append(Experiment(loaded_config(lc, raw, evaluation=False)))
            idx.append(i)
        except IlcrunError as exc:
            c.status, c.message = "invalid", str(exc)
            tick(1)
    for k in range(0, len(exps), BATCH):
        part = exps[k:k + BATCH]
        res = run_batch(part, threads=threads)
        for exp, j, r in zip(part, idx[k:k + BATCH], res):
            cands[j].rms = [float(x) for x in r.rms]
            cands[j].status = r.status if r.status != "error" else "relative degree lost"
            cands[j].message = r.message
            cands[j].unsafe = envelope_violation(exp, r)
        tick(len(part))


def envelope(exp) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None] | None:
    """(q_lo, q_hi, dq_max (n,), u_max (m,) or None) of the experiment: the problem's safety envelope (``safety:``,
    :class:`ilcrun.loop.checks.Envelope`: the URDF's limits capped at one turn by default), or, for a problem built
    without one, |q| <= 2 pi and the input limits; None when the config switches the envelope off
    (``safety.enabled: false``)."""
    pb = exp.problem
    n, m = exp.ctrl.n, exp.ctrl.m
    cfg_safety = getattr(getattr(exp, "cfg", None), "safety", None)
    if cfg_safety is not None and not getattr(cfg_safety, "enabled", True):
        return None
    env = getattr(pb, "envelope", None)
    if env is not None:
        u = getattr(env, "u_max", None)
        u_max = None if u is None else np.broadcast_to(np.asarray(u, dtype=float), (m,)).copy()
        return (np.asarray(env.q_lo, dtype=float), np.asarray(env.q_hi, dtype=float),
                np.asarray(env.dq_max, dtype=float), u_max)
    u_max = None if pb.u_lim is None else np.asarray(pb.u_lim, dtype=float)
    return np.full(n, -ONE_TURN), np.full(n, ONE_TURN), np.full(n, np.inf), u_max


def envelope_violation(exp, result) -> str:
    """'' when every recorded trial of ``result`` (learning trials and the evaluation rollout) stays inside the
    envelope (:func:`envelope`) at every sample, else one line naming the trial, the joint (or input), the time, the
    value and the limit. A run the core stopped at the envelope (status ``unsafe``) gives its own verdict line."""
    if getattr(result, "status", "") == "unsafe" or "safety envelope" in (getattr(result, "message", "") or ""):
        return " ".join(result.message.split())[:200] or "a trial left the safety envelope"
    env = envelope(exp)
    if env is None:
        return ""
    q_lo, q_hi, dq_max, u_max = env
    names = list(getattr(exp.ctrl, "joint_names", [])) or [f"q{i + 1}" for i in range(exp.ctrl.n)]
    rollouts = list(result.iterations) + ([result.evaluation] if result.evaluation is not None else [])
    for j, ro in enumerate(rollouts):
        what = f"trial {j}" if j < len(result.iterations) else "the evaluation rollout"
        q = np.nan_to_num(ro.q, nan=0.0)
        checks = [("q", q, (q < q_lo[None, :]) | (q > q_hi[None, :]), "rad"),
                  ("q'", ro.dq, np.abs(np.nan_to_num(ro.dq, nan=0.0)) > dq_max[None, :], "rad/s")]
        if u_max is not None:
            checks.append(("u", ro.u, np.abs(np.nan_to_num(ro.u, nan=0.0)) > u_max[None, :] * (1 + 1e-9), "N m"))
        for label, X, over, unit in checks:
            if over.any():
                k, i = (int(a[0]) for a in np.nonzero(over))
                who = names[i] if label != "u" and i < len(names) else f"input {i}"
                return f"{what}: {label} of {who} reaches {X[k, i]:.3g} {unit} at t = {ro.t[k]:.3f} s"
    return ""
