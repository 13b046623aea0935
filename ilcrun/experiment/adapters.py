"""The config's sections as the numerics' objects: the only code that reads a validated config section to build
an arm, an output map, a reference or a learning rule (:mod:`ilcrun.experiment.build` calls them in order). The
modules below the experiment layer take numbers, arrays and paths, never a config section.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ilcrun.config import controller_gains, gain_matrix
from ilcrun.errors import ConfigError, ModelError
from ilcrun.law.feedback import design_from_config
from ilcrun.law.mixed import MixedILCLaw, QFilter
from ilcrun.model.arm import MAX_URDF_BYTES, ArmModel, resolve_urdf
from ilcrun.model.outputs import FrameOutput, LinearOutput
from ilcrun.reference.base import (
    Reference,
    at_rest,
    broadcast_rows,
    file_reference,
    periodic_point_to_point,
    periodic_sines,
    vector,
)
from ilcrun.reference.min_jerk import min_jerk
from ilcrun.rules.base import WEIGHT_MAX, WEIGHT_MIN, Rule


def arm_from_config(robot_cfg: Any, base_dir: Path) -> ArmModel:
    """``robot:`` -> the arm of eq. (1): the URDF (resolved against the config's folder, at most
    :data:`ilcrun.model.arm.MAX_URDF_BYTES` read), the actuated joints, springs K, dampers H, rest angles, gravity and
    armature."""
    path = resolve_urdf(robot_cfg.urdf, base_dir)
    try:
        size = path.stat().st_size
        if size > MAX_URDF_BYTES:
            raise ModelError(
                f"robot.urdf = '{robot_cfg.urdf}': {path} has {size} bytes; at most {MAX_URDF_BYTES} are read"
            )
        data = path.read_bytes()
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        from ilcrun.config.safe_yaml import not_text

        raise ModelError(f"robot.urdf = '{robot_cfg.urdf}': {path} {not_text(data, exc)}") from None
    except OSError as exc:
        raise ModelError(f"robot.urdf = '{robot_cfg.urdf}': cannot read {path}: {exc.__class__.__name__}") from None
    return ArmModel(text, robot_cfg.actuated, robot_cfg.stiffness, robot_cfg.damping, robot_cfg.rest,
                    robot_cfg.gravity, robot_cfg.armature, source=str(robot_cfg.urdf))


def linear_output_from_config(out_cfg: Any, n: int, m: int) -> LinearOutput:
    """``output.kind: linear`` -> y = C q with C p x n (default one row of ones), p = m, rows independent."""
    rows = out_cfg.C
    if rows is not None and len({len(r) for r in rows}) > 1:
        raise ConfigError(
            f"output.C = {rows}: rows of different lengths {[len(r) for r in rows]}; must be p x n with n = {n} "
            f"joints"
        )
    C = np.ones((1, n)) if rows is None else np.asarray(rows, dtype=float)
    if C.ndim != 2 or C.shape[1] != n:
        raise ConfigError(f"output.C has shape {list(np.shape(C))}; must be p x n with n = {n} joints")
    if C.shape[0] != m:
        raise ConfigError(
            f"output.C has p = {C.shape[0]} rows but robot.actuated has m = {m} joints; "
            "the law needs a square decoupling matrix (p = m)"
        )
    if not np.all(np.isfinite(C)) or np.linalg.matrix_rank(C) < C.shape[0]:
        raise ConfigError(
            f"output.C = {C.tolist()}: rows must be finite and linearly independent (rank p = {C.shape[0]}), "
            "else D(x) = C M^-1 S is singular"
        )
    return LinearOutput(C)


def output_from_config(out_cfg: Any, arm: ArmModel, q_ref: np.ndarray | None = None) -> LinearOutput | FrameOutput:
    """``output:`` -> the output map: ``linear`` (y = C q) or a frame's angle / position (measured from the
    orientation at ``q_ref``)."""
    if out_cfg.kind == "linear":
        return linear_output_from_config(out_cfg, arm.n, arm.m)
    if out_cfg.frame is None:
        raise ConfigError(f"output.frame: required with output.kind = {out_cfg.kind}")
    out = FrameOutput(arm, out_cfg.frame, "angle" if out_cfg.kind == "frame_angle" else "position",
                      out_cfg.axis, out_cfg.components, q_ref)
    if out.p != arm.m:
        raise ConfigError(f"output has p = {out.p} components but robot.actuated has m = {arm.m} joints; "
                          "the law needs a square decoupling matrix (p = m)")
    return out


def check_qfilter(order: int, cutoff: float, dt: float, samples: int) -> None:
    """Refuse a Q-filter whose (b, a) form cannot be computed at this cut-off and sample time
    (:func:`ilcrun.law.qfilter.dc_error` above :data:`ilcrun.law.qfilter.DC_TOL`), naming the highest order that can."""
    from ilcrun.law.qfilter import DC_TOL, dc_error

    err = dc_error(order, cutoff, dt, samples)
    if err <= DC_TOL:
        return
    ok = [n for n in range(order - 1, 0, -1) if dc_error(n, cutoff, dt, samples) <= DC_TOL]
    fix = f"order <= {ok[0]} at this cut-off" if ok else "a higher cut-off"
    raise ConfigError(f"controller.qfilter: order {order} at cutoff = {cutoff:g} Hz with dt = {dt:g} s cannot be "
                      f"computed in the filter's (b, a) form: it filters a constant with an error of {err:.3g} "
                      f"(at most {DC_TOL:g} allowed; its poles crowd z = 1); use {fix}")


def law_from_config(ctrl_cfg: Any, m: int, r: int, dt: float | None = None,
                    samples: int | None = None) -> MixedILCLaw:
    """``controller:`` -> the law (4)-(6) for m inputs and relative degree r: the gains as written parsed by the
    config (:func:`ilcrun.config.controller_gains`, (r+1, m, m) each), the scales, epsilon, the loop resolution and
    the Q-filter; the feedback kind with its configured gains (:mod:`ilcrun.law.feedback`; the state gain K_s is
    resolved on the arm by :func:`ilcrun.law.feedback.resolve_gain` when the problem is built)."""
    ups_fb, ups_ff = controller_gains(ctrl_cfg, m, r)
    fb, ff = ctrl_cfg.feedback, ctrl_cfg.feedforward
    q = ctrl_cfg.qfilter
    qf = None if q is None else QFilter(q.order, q.cutoff, q.apply)
    if q is not None and dt is not None and samples is not None:
        check_qfilter(q.order, float(q.cutoff), float(dt), int(samples))
    return MixedILCLaw(
        qfilter=qf, dt=dt, gain_rule=ctrl_cfg.gain_rule,
        ups_fb=ups_fb,
        ups_ff=ups_ff,
        ff_rule=ff.rule,
        epsilon=ctrl_cfg.epsilon, scale_fb=fb.scale, scale_ff=ff.scale,
        feedback=fb.enabled, feedforward=ff.enabled, loop=fb.loop,
        fb_kind=getattr(fb, "kind", "paper"), fb_design=design_from_config(fb, m),
    )


def reference_from_config(cfg: Any, grid: np.ndarray, p: int, r: int, base_dir: Path, horizon: float,
                          dt: float) -> Reference:
    """``reference:`` -> y_d and its r derivatives on ``grid`` (t_k = k dt), shape (N, p, r + 1)."""
    with np.errstate(all="ignore"):  # an extreme tf or yf overflows: the experiment's scale check says so in one line
        if cfg.kind == "min_jerk":
            y0 = vector(cfg.y0, p, "reference.y0")
            yf = vector(cfg.yf, p, "reference.yf")
            return Reference(min_jerk(grid, y0, yf, cfg.tf, order=r), "min_jerk", True)
        if cfg.kind == "periodic":
            n_per = int(round(cfg.period / dt))
            y0 = vector(cfg.y0, p, "reference.y0")
            if cfg.shape == "point_to_point":
                yf = vector(cfg.yf, p, "reference.yf")
                y_d = periodic_point_to_point(grid, y0, yf, cfg.period, cfg.hold, order=r)
                return Reference(y_d, "periodic", True, period_samples=n_per)
            a = broadcast_rows(cfg.amplitude, p, "reference.amplitude")
            ph = np.zeros_like(a) if cfg.phase is None else broadcast_rows(cfg.phase, p, "reference.phase")
            y_d = periodic_sines(grid, y0, a, ph, cfg.period, order=r)
            return Reference(y_d, "periodic", at_rest(y_d), period_samples=n_per)
    return file_reference(cfg.path, cfg.smoothing, grid, p, r, base_dir, horizon)


def weight_matrix(value, m: int, name: str, definite: bool) -> np.ndarray:
    """An m x m weight of ``controller.learning`` (a scalar, m diagonal entries, or m x m), symmetric and positive
    definite (``definite``) or semidefinite, else one ConfigError line."""
    W = gain_matrix(value, m, f"controller.learning.{name}")
    big = float(np.abs(W).max())
    nonzero = np.abs(W[W != 0])
    if big > WEIGHT_MAX or (nonzero.size and float(nonzero.min()) < WEIGHT_MIN):
        raise ConfigError(f"controller.learning.{name} = {value!r}: entries must be 0 or between {WEIGHT_MIN:g} and "
                          f"{WEIGHT_MAX:g} in magnitude (the costs' sums over the trial would overflow or underflow)")
    if not np.allclose(W, W.T, rtol=0, atol=1e-12 * max(1.0, float(np.abs(W).max()))):
        raise ConfigError(f"controller.learning.{name} = {value!r}: must be symmetric")
    lo = float(np.linalg.eigvalsh(0.5 * (W + W.T)).min())
    if definite and not lo > 0:
        raise ConfigError(f"controller.learning.{name} = {value!r}: must be positive definite (smallest eigenvalue "
                          f"{lo:g}; a scalar > 0, or m positive entries)")
    if not definite and lo < 0:
        raise ConfigError(f"controller.learning.{name} = {value!r}: must be positive semidefinite (smallest eigenvalue "
                          f"{lo:g}; a scalar >= 0, or m entries >= 0)")
    return 0.5 * (W + W.T)


def rule_from_config(cfg: Any, m: int, u_lim: np.ndarray | None) -> Rule | None:
    """``controller.feedforward.rule`` with ``controller.learning`` -> the learning rule (None for the paper's and
    the arimoto rule, which :class:`ilcrun.law.mixed.MixedILCLaw` computes)."""
    name = cfg.controller.feedforward.rule
    if name in ("paper", "arimoto") or not cfg.controller.feedforward.enabled:
        return None
    lc = cfg.controller.learning
    Q = weight_matrix(lc.Q, m, "Q", definite=True)
    S = weight_matrix(lc.S, m, "S", definite=name in ("norm_optimal", "constrained"))
    R = weight_matrix(lc.R, m, "R", definite=False)
    if name == "model_free" and lc.beta == "auto":
        raise ConfigError("controller.learning.beta = 'auto': the model_free rule has no model to size its step; "
                          "give a number > 0")
    if name == "constrained" and u_lim is None:
        raise ConfigError("controller.feedforward.rule = 'constrained': needs input limits robot.effort_limits "
                          "(numbers, one per actuated joint, or 'urdf')")
    beta = None if lc.beta == "auto" else float(lc.beta)
    return Rule(name, Q, S, R, beta, float(lc.alpha), int(lc.cg_iterations), float(lc.cg_tol), u_lim)
