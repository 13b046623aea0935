"""The compiled backend of the closed-loop core: the step of :mod:`ilcrun.loop.closed_loop` as one CasADi SX function,
a whole trial as one ``mapaccum`` call (no Python per step), lanes through ``map``, and exact Jacobians of the step.

The step is the core's (module docstring of :mod:`ilcrun.loop.closed_loop`, the paper's (4)-(6)), written symbolically:

1. controller's model at ``x_k = (q, q')``: ``M_c(q)``, ``b_c = C_c q' + G_c`` (:mod:`ilcrun.model.symbolic`, RNEA), the
   passive torque ``tau_c = K_c (q_rest - q) - H_c q'``, one Cholesky factorisation and
   ``[a0, B] = M_c^-1 [tau_c - b_c, S]``; the output ``y = h(q)``, ``J``, ``J' q'``; ``D = J B``;
2. the law: ``e_fb = c - U0 y - U1 J q' - U2 L2`` with ``L2 = J a0 + J' q'`` (``model``) or ``y''_{k-1}``
   (``previous_step``), ``u = P (w + Gamma Ups_r D^-1 Ups_r^-1 e_fb)`` (``u = w`` with the feedback off), then
   ``u = w + c - Gamma K_s x`` for a pd or state feedback (:mod:`ilcrun.law.feedback`; ``c = Gamma K_s x*(t_k)``,
   ``Gamma K_s`` in ``par``), then ``u = min(max(u, -limit), limit)`` with ``robot.effort_limits`` (the limits
   are the last entries of ``par``; a lane without limits has no clip in its function);
3. the plant's ``q''_k`` (``a0 + B u`` when the plant is the controller's model and no torque acts, else the plant's
   own factorisation with ``S u + tau_ext``), the measured ``y''_k = J q''_k + J' q'_k``;
4. RK4 with ``u_k`` (and ``tau_ext,k``) held.

Inputs of the step: the accumulated state ``s = (q, q'[, y''_{k-1}])``, per sample ``w_k``, ``c_k`` (noise folded in,
as in the core) and ``tau_ext,k`` (only when a torque disturbance acts), and the lane's constants ``par`` (K, H,
K q_rest of plant and controller, Ups^fb_0..2, Gamma Ups_r, Ups_r^-1, P, and C of a linear output), so that all
points of a sweep that share the arm's inertial model share one compiled function. The arm's model (inertias,
placements, gravity, armature), the output kind, the loop resolution and dt are built in (the function's key).

Displacement and impulse disturbances split the trial into segments (the jump is applied between them, as the core
does at the start of the sample); the divergence bounds are applied to the computed states afterwards (a lane's
samples from the first state outside them on are NaN, as in the core, which stops the lane there), and so is the
safety envelope (:class:`ilcrun.loop.checks.Envelope`: the state, then the input the step gives at that state).

Trust: every function is built only after :func:`ilcrun.model.symbolic.self_check` (M, C q' + G, ABA and the frame
output
against Pinocchio to 1e-10) *and* a check of the compiled step against the Pinocchio step of the core at random
states; on any mismatch the loop falls back to the Pinocchio backend with a one-line warning.

Size: over 500 lines because the transcription, its compiled functions, the check against the Pinocchio step,
the mapped trials and the exact Jacobians must be read together: they share one layout of the compiled state.
"""

from __future__ import annotations

import os
import sys
import threading
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from ilcrun.loop.checks import apply_jump, state_reason
from ilcrun.loop.hold import signals_held
from ilcrun.loop.recorder import TrialRecord
from ilcrun.model.arm import dynamics_key, minverse

try:  # casadi is a dependency; a broken install only loses this backend
    import casadi as ca
except Exception:  # pragma: no cover
    ca = None  # type: ignore[assignment]  # the backend reports itself unavailable

STEP_CHECK_TOL = 1e-10
_CACHE: dict = {}       # key -> _Compiled (the key's functions, built once), or why the key's model is unsupported
#: (key, a lane's constants) -> the _Compiled when the step check passed with them, else why it failed (str); at most
#: CHECKED_SIZE kept (oldest dropped)
_CHECKED: dict = {}
CHECKED_SIZE = 256
_WARNED: set = set()
_LOCK = threading.RLock()


def _call(f, args) -> list[np.ndarray]:
    """Evaluate a CasADi function on numpy arrays, with SIGINT and SIGTERM held during the call
    (:func:`signals_held`; one call is one trial of the lanes, a fraction of a second)."""
    with signals_held():  # the conversions too: a KeyboardInterrupt raised inside CasADi's SWIG code is lost there
        res = f.call([ca.DM(np.ascontiguousarray(a, dtype=float)) if np.ndim(a) else ca.DM(float(a)) for a in args])
        out = [r.full() for r in res]
    if any(o is None for o in out):  # CasADi returned no value without raising: never go on with it
        raise RuntimeError(f"CasADi function {f.name()} returned no output")
    return out



def _rowmajor(M):
    """The entries of an SX matrix in row-major order (numpy's reshape of the result gives M back)."""
    return ca.vec(M.T)


def output_key(output) -> tuple:
    if output.linear:
        return ("linear", output.p)
    if output.kind == "angle":
        return ("angle", output.fid, tuple(output.axis.tolist()), tuple(np.asarray(output.R0).ravel().tolist()))
    return ("position", output.fid, tuple(output.idx.tolist()))


def lane_key(lane, has_tau: bool, carry_y2: bool = False) -> tuple:

    same = lane.plant is lane.ctrl
    fb = bool(lane.law.feedback and lane.law.scale_fb != 0.0)
    kind = lane.law.fb_kind
    key = (dynamics_key(lane.ctrl), None if same else dynamics_key(lane.plant), output_key(lane.output),
           ("state" if kind != "paper" else lane.law.loop) if fb else "off", has_tau, float(lane.dt), lane.law.r,
           bool(getattr(lane, "jit", False)), bool(carry_y2))
    return key + ("saturated",) if _limited(lane) else key


def _state_fb(lane) -> bool:
    """The lane's law has a pd or state feedback (ilcrun.law.feedback) that is on: u = w + c - Gamma K_s x."""
    return lane.law.state_gain is not None and lane.law.scale_fb != 0.0


def _limited(lane) -> bool:
    """The lane saturates its input (robot.effort_limits): the step clips u, the limits are constants of ``par``."""
    return getattr(lane, "u_lim", None) is not None


def lane_params(lane) -> np.ndarray:
    """The lane's constants in the order :class:`_Compiled` unpacks them."""
    law, pl, ct = lane.law, lane.plant, lane.ctrl
    g = law.scale_fb if law.feedback and law.fb_kind == "paper" else 0.0
    parts = [pl.K, pl.H, pl.K * pl.q_rest, ct.K, ct.H, ct.K * ct.q_rest,
             law.ups_fb[0], law.ups_fb[1], law.ups_fb[2], g * law.ups_fb[law.r], law.Ur_fb_inv, law.input_map]
    if _state_fb(lane):  # pd / state feedback: Gamma K_s (m x 2n)
        parts.append(law.state_gain)
    if lane.output.linear:
        parts.append(lane.output.C)
    if _limited(lane):
        parts.append(lane.u_lim)
    return np.concatenate([np.asarray(a, dtype=float).ravel() for a in parts])


@dataclass
class _Layout:
    n: int
    m: int
    p: int
    ns: int          # accumulated state: 2n (+ p when the law reads y''_{k-1})
    rec: dict        # name -> slice of the per-sample record


class _Compiled:
    """The compiled step, trial and Jacobian functions of one key."""

    dynamics_error: float  # set by compiled() after the self-check
    step_error: float

    def __init__(self, lane, has_tau: bool, carry_y2: bool = False):
        from ilcrun.model.symbolic import SymbolicArm, chol_solve, cholesky, frame_output, solve_small

        self.has_tau = has_tau
        plant, ctrl, out, law = lane.plant, lane.ctrl, lane.output, lane.law
        n, m, p = ctrl.n, ctrl.m, out.p
        sfb = _state_fb(lane)
        fb = bool(law.feedback and law.scale_fb != 0.0) and not sfb
        model_loop = law.loop == "model"
        # the state carries y''_{k-1} when this law reads it, or when another lane of the loop does (so that every
        # lane of a closed loop has the state of ClosedLoop.state_dim)
        need_y2 = (fb and not model_loop) or carry_y2
        ns = 2 * n + (p if need_y2 else 0)
        same = plant is ctrl
        dt = float(lane.dt)
        SX = ca.SX
        s, w, c = SX.sym("s", ns), SX.sym("w", m), SX.sym("c", m)
        tau = SX.sym("tau", n) if has_tau else None
        npar = lane_params(lane).size
        par = SX.sym("par", npar)
        # unpack the constants
        sizes = [n, n, n, n, n, n, m * p, m * p, m * p, m * m, m * m, m * m] + ([m * 2 * n] if sfb else []) \
            + ([p * n] if out.linear else []) + ([m] if _limited(lane) else [])
        off = np.concatenate([[0], np.cumsum(sizes)])
        blk = [par[int(off[i]):int(off[i + 1])] for i in range(len(sizes))]

        def mat(v, r, cc):  # row-major vector -> r x cc
            return ca.reshape(v, cc, r).T

        Kp, Hp, Kqrp, Kc, Hc, Kqrc = blk[:6]
        U0, U1, U2 = (mat(b, m, p) for b in blk[6:9])
        gUr, Urinv, Pin = (mat(b, m, m) for b in blk[9:12])
        Ksg = mat(blk[12], m, 2 * n) if sfb else None
        C = mat(blk[12 + int(sfb)], p, n) if out.linear else None
        ulim = blk[-1] if _limited(lane) else None

        sc = SymbolicArm(ctrl)
        sp = sc if same else SymbolicArm(plant)
        Sm = ca.DM(ctrl.S)
        q, v = s[:n], s[n:2 * n]
        liMi = sc.placements_of(q)
        Lc = cholesky(sc.mass_matrix(q, liMi))
        bc = sc.bias(q, v, liMi)
        sol = chol_solve(Lc, ca.horzcat(Kqrc - Kc * q - Hc * v - bc, Sm))
        a0, B = sol[:, 0], sol[:, 1:]
        if out.linear:
            assert C is not None  # unpacked above for a linear output
            y0, J, Jdv = C @ q, C, SX.zeros(p, 1)
        else:
            y0, J, Jdv = frame_output(sc, out, q, v, sc.world_placements(q, liMi))
        D = J @ B
        y1 = J @ v
        if fb:
            L2 = (J @ a0 + Jdv) if model_loop else s[2 * n:2 * n + p]
            e_fb = c - U0 @ y0 - U1 @ y1 - U2 @ L2
            u = w + gUr @ solve_small(D, Urinv @ e_fb)
            if model_loop:
                u = Pin @ u
        elif sfb:  # pd / state feedback: u = w + c - Gamma K_s x, c = Gamma K_s x*(t_k) (no D^-1)
            u = w + c - Ksg @ s[:2 * n]  # type: ignore[operator]  # sfb: Ksg unpacked above
        else:
            u = w
        if ulim is not None:  # robot.effort_limits: the plant receives clip(u, -limit, limit), as in the core's step
            u = ca.fmin(ca.fmax(u, -ulim), ulim)
        tau_u = Sm @ u + (tau if has_tau else 0)

        def accel(qq, vv, arm_s, Kq, Kk, Hh):
            lm = arm_s.placements_of(qq)
            L = cholesky(arm_s.mass_matrix(qq, lm))
            return chol_solve(L, tau_u + Kq - Kk * qq - Hh * vv - arm_s.bias(qq, vv, lm))

        Dp = None
        if same and not has_tau:
            a = a0 + B @ u
        elif same:
            a = a0 + chol_solve(Lc, tau_u)
        else:
            lp = sp.placements_of(q)
            Lp = cholesky(sp.mass_matrix(q, lp))
            solp = chol_solve(Lp, ca.horzcat(tau_u + Kqrp - Kp * q - Hp * v - sp.bias(q, v, lp), Sm))
            a, Dp = solp[:, 0], J @ solp[:, 1:]
        y2 = J @ a + Jdv
        # RK4 with u (and tau_ext) held
        h2 = 0.5 * dt
        k1q, k1v = v, a
        q2, v2 = q + h2 * k1q, v + h2 * k1v
        k2v = accel(q2, v2, sp, Kqrp, Kp, Hp)
        q3, v3 = q + h2 * v2, v + h2 * k2v
        k3v = accel(q3, v3, sp, Kqrp, Kp, Hp)
        q4, v4 = q + dt * v3, v + dt * k3v
        k4v = accel(q4, v4, sp, Kqrp, Kp, Hp)
        qn = q + (dt / 6.0) * (k1q + v4) + (dt / 3.0) * (v2 + v3)
        vn = v + (dt / 6.0) * (k1v + k4v) + (dt / 3.0) * (k2v + k3v)
        s_next = ca.vertcat(qn, vn, y2) if need_y2 else ca.vertcat(qn, vn)
        y_all = _rowmajor(ca.horzcat(y0, y1, y2))                     # (p, 3) row-major
        rec = [("a", a), ("u", u), ("D", _rowmajor(D))]
        if not out.linear:
            rec.append(("y", y_all))
        if Dp is not None:
            rec.append(("Dp", _rowmajor(Dp)))
        slices, o = {}, 0
        for name, e in rec:
            slices[name] = slice(o, o + e.numel())
            o += e.numel()
        self.layout = _Layout(n, m, p, ns, slices)
        ins = [s, w, c] + ([tau] if has_tau else []) + [par]
        z = ca.vertcat(s, w)
        outs = ca.vertcat(s_next, u, y_all, _rowmajor(D))
        self.jac_sizes = (ns, m, 3 * p, m * m)
        self.jit = False
        opts: dict = {}
        if getattr(lane, "jit", False):
            import shutil

            if shutil.which("cc") or shutil.which("gcc"):
                import tempfile

                tmp = tempfile.gettempdir()  # the generated C file and the library go there, never into the cwd
                opts = {"jit": True, "compiler": "shell", "jit_name": "ilcrun_jit",
                        "jit_options": {"flags": ["-O2"], "verbose": False, "directory": os.path.join(tmp, "")}}
                self.jit = True
            else:
                warn_fallback_jit("no C compiler (cc) found")
        self._opts = opts
        self.step = self._function("ilc_step", ins, [s_next, ca.vertcat(*[e for _, e in rec])])
        # the step's Jacobian in z = (s, w) of (s_next, u, y, D), exact (forward mode); built when first asked for
        self._jac_expr = (ins, [outs, ca.jacobian(outs, z)])
        self._jac = None
        self.npar = npar
        self._trials: dict = {}
        self._jacs: dict = {}

    # ------------------------------------------------------------------------------------------ calls
    def _function(self, name, ins, outs):
        """A CasADi function of the expressions, compiled with ``cc`` when ``simulation.jit`` asks for it and
        the compiler works (else, with a one-line warning, run in CasADi's virtual machine)."""
        if self._opts:
            try:
                return ca.Function(name, ins, outs, self._opts)
            except RuntimeError as exc:
                warn_fallback_jit(str(exc).strip().splitlines()[-1] if str(exc).strip() else "compiler failed")
                self._opts, self.jit = {}, False
        return ca.Function(name, ins, outs)

    @property
    def jac(self):
        if self._jac is None:
            self._jac = self._function("ilc_step_jac", *self._jac_expr)
        return self._jac

    @staticmethod
    def trial_width(L: int) -> tuple[int, int]:
        """A trial of L samples runs as K blocks of Lc steps (Lc K >= L, Lc ~ sqrt(L)): two nested ``mapaccum``
        calls build in milliseconds where one of 10,000 steps takes 0.2 s; the up to Lc - 1 padded steps at the end
        are computed and dropped."""
        Lc = max(1, int(np.ceil(np.sqrt(L))))
        return Lc, int(np.ceil(L / Lc))

    def trial_fn(self, L: int, lanes: int, threads: int = 1):
        """(s0 (ns, P), W (m, Lp P), c (m, Lp P)[, tau (n, Lp P)], par (npar, P)) -> (states (ns, Lp P),
        rec (nrec, Lp P)) with ``Lp = Lc K`` of :meth:`trial_width` (inputs padded, outputs trimmed by the caller)."""
        Lc, K = self.trial_width(L)
        key = (Lc, K, lanes, threads)
        f = self._trials.get(key)
        if f is None:
            MX = ca.MX
            names = self.step.name_in()
            last = len(names) - 1

            def syms(width):
                return [MX.sym(nm, self.step.size1_in(i), 1 if i in (0, last) else width) for i, nm in enumerate(names)]

            ins = syms(Lc)  # one block: Lc steps, returning (final state, states, records)
            states, rec = self.step.mapaccum(Lc)(*ins[:-1], ca.repmat(ins[-1], 1, Lc))
            block = ca.Function("ilc_block", ins, [states[:, -1], states, rec])
            ins = syms(Lc * K)
            _, states, rec = block.mapaccum(K)(*ins[:-1], ca.repmat(ins[-1], 1, K))
            one = ca.Function("ilc_trial", ins, [states, rec])
            f = one if lanes == 1 else (one.map(lanes, "thread", threads) if threads > 1 else one.map(lanes))
            self._trials[key] = f
        return f

    def jac_fn(self, R: int, threads: int = 1):
        key = (R, threads)
        f = self._jacs.get(key)
        if f is None:
            f = self.jac if R == 1 else (self.jac.map(R, "thread", threads) if threads > 1 else self.jac.map(R))
            self._jacs[key] = f
        return f


def compiled_for(lane, has_tau: bool, carry_y2: bool = False, reference: Callable[[Sequence], Any] | None = None):
    """The compiled functions for ``lane``'s key (built once per process), or a string saying why the compiled
    backend is not used for it. ``reference(lanes)`` builds the Pinocchio closed loop of those lanes that the compiled
    step is checked against (the core passes its own; this module never imports it).

    What is decided once for what: the symbolic model's check (:func:`ilcrun.model.symbolic.self_check`) and the
    functions depend on the key's model and structure only, so they are made once per key (an unsupported model is
    refused once per key); the step check (:func:`_check_step`) compares the compiled and the Pinocchio step with the
    lane's constants (gains, springs, limits; a few ms), so its verdict is kept per key and constants: a lane whose
    gains overflow at the check's states runs on Pinocchio without taking the compiled step away from the key's other
    lanes in the process (a test suite, a sweep's worker), and which backend a lane runs on does not depend on what
    the process ran before."""
    if ca is None:
        return "casadi is not importable"
    key = lane_key(lane, has_tau, carry_y2)
    consts = (key, lane_params(lane).tobytes())
    got = _CHECKED.get(consts)
    if got is None and isinstance(_CACHE.get(key), str):
        got = _CACHE[key]
    if got is not None:
        return got
    from ilcrun.model.symbolic import SymbolicArm, UnsupportedModel, self_check

    errors = (UnsupportedModel, RuntimeError, ValueError, np.linalg.LinAlgError)
    with _LOCK, signals_held() as held:  # threads of one process (Dask workers) build each function once
        got = _CHECKED.get(consts) or _CACHE.get(key)
        if isinstance(got, str) or (got is not None and consts in _CHECKED):
            return got
        comp = got
        if comp is None:
            try:
                worst = self_check(SymbolicArm(lane.ctrl), lane.output)
                if lane.plant is not lane.ctrl:
                    worst = max(worst, self_check(SymbolicArm(lane.plant), lane.output))
                comp = _Compiled(lane, has_tau, carry_y2)
                comp.dynamics_error = worst
            except errors as exc:
                why = f"{exc}".splitlines()[0] if str(exc) else exc.__class__.__name__
                if not held:  # an interrupted build is not a verdict on the model: nothing is cached
                    _CACHE[key] = why
                return why
            if not held:
                _CACHE[key] = comp
        if reference is None:
            raise ValueError("compiled_for needs the Pinocchio closed loop to check the compiled step against")
        try:
            err = _check_step(comp, lane, has_tau, reference)
            if not err <= STEP_CHECK_TOL:
                raise UnsupportedModel(f"compiled step differs from the Pinocchio step by {err:.3g}")
            comp.step_error = max(getattr(comp, "step_error", 0.0), err)
            got = comp
        except errors as exc:
            got = f"{exc}".splitlines()[0] if str(exc) else exc.__class__.__name__
        if not held:
            if len(_CHECKED) >= CHECKED_SIZE:
                _CHECKED.pop(next(iter(_CHECKED)))
            _CHECKED[consts] = got
    return got


def warn_fallback(reason: str, explicit: bool) -> None:
    msg = (f"warning: simulation.backend = {'casadi' if explicit else 'auto'}: the compiled step is not used "
           f"({reason}); using pinocchio")
    if msg not in _WARNED:
        _WARNED.add(msg)
        print(msg, file=sys.stderr)


def warn_fallback_jit(reason: str) -> None:
    msg = (f"warning: simulation.jit = true: the step is not compiled to machine code ({reason}); using CasADi's "
           "virtual machine")
    if msg not in _WARNED:
        _WARNED.add(msg)
        print(msg, file=sys.stderr)


#: the largest input magnitude [N m or N] at which the compiled step is checked against the Pinocchio step
CHECK_INPUT_MAX = 1e3


def _check_step(comp: _Compiled, lane, has_tau: bool, reference: Callable[[Sequence], Any], samples: int = 4,
                seed: int = 1) -> float:
    """Largest difference (relative to each quantity's scale) between the compiled step and the Pinocchio step of
    the core (``reference(lanes).step``, :meth:`ilcrun.loop.closed_loop.ClosedLoop.step`) at random states, inputs and
    reference terms of this lane."""
    lay = comp.layout
    n, m, p, ns = lay.n, lay.m, lay.p, lay.ns
    rng = np.random.default_rng(seed)
    loop = reference([lane] * samples)
    q0 = np.asarray(lane.q0, dtype=float)
    X = np.concatenate([q0 + rng.uniform(-0.3, 0.3, (samples, n)), rng.uniform(-1, 1, (samples, n))], axis=1)
    Y2 = rng.uniform(-1, 1, (samples, p))
    W = rng.uniform(-0.5, 0.5, (samples, m))
    if _limited(lane):  # inputs on both sides of the limits, so that the clip itself is checked; a limit above
        # CHECK_INPUT_MAX is no bound on any input a trial reaches: inputs of 1.5e300 (effort_limits: [1e300])
        # overflowed both steps and disabled the compiled step for a limit that never binds
        lim = np.minimum(np.asarray(lane.u_lim, dtype=float), CHECK_INPUT_MAX)
        W = rng.uniform(-1.5, 1.5, (samples, m)) * lim[None, :]
    c = lane_c0(lane)[None] + rng.uniform(-0.1, 0.1, (samples, m))
    tau = rng.uniform(-0.2, 0.2, (samples, n)) if has_tau else None
    with np.errstate(all="ignore"):
        ref = loop.step(X, Y2, W, c, tau_ext=tau, plant_D=lane.plant is not lane.ctrl)
    par = lane_params(lane)
    worst = 0.0
    for i in range(samples):
        S0 = np.concatenate([X[i], Y2[i]])[:ns]
        args = [S0, W[i], c[i]] + ([tau[i]] if tau is not None else []) + [par]  # tau is drawn iff has_tau
        sn, rec = (r.ravel() for r in _call(comp.step, args))
        pairs = [(sn[:2 * n], ref.x_next[i]), (rec[lay.rec["a"]], ref.a[i]), (rec[lay.rec["u"]], ref.u[i]),
                 (rec[lay.rec["D"]], ref.D[i].ravel())]
        if ns > 2 * n:
            pairs.append((sn[2 * n:], ref.y2[i]))
        if "y" in lay.rec:
            pairs.append((rec[lay.rec["y"]], ref.y[i].ravel()))
        if "Dp" in lay.rec:
            pairs.append((rec[lay.rec["Dp"]], ref.Dp[i].ravel()))
        for got, want in pairs:
            if not (np.all(np.isfinite(got)) and np.all(np.isfinite(want))):
                return float("inf")
            worst = max(worst, float(np.max(np.abs(got - want))) / max(1.0, float(np.max(np.abs(want)))))
    return worst


def lane_c0(lane) -> np.ndarray:
    """c at t = 0 of a lane (a representative reference term for the step check)."""
    G = lane.law.state_gain
    if G is not None and lane.x_ref is not None:
        return np.asarray(lane.x_ref, dtype=float)[0] @ G.T
    return np.einsum("iab,bi->a", lane.law.ups_fb, lane.y_d[0])


class CompiledTrials:
    """Trials of a :class:`ilcrun.loop.closed_loop.ClosedLoop` on the compiled step: lanes grouped by key, one mapped
    ``mapaccum`` call per group and segment."""

    def __init__(self, loop, groups: dict, threads: int = 1):
        self.loop = loop
        self.groups = groups            # key -> (compiled, [lane indices])
        self.threads = threads
        self.params = [lane_params(l) for l in loop.lanes]

    def run(self, Wall, c_all, tau_all, jumps, t, record: TrialRecord) -> None:
        """Fill ``record`` (:class:`ilcrun.loop.recorder.TrialRecord`, the core's): the samples every lane reaches,
        and the divergence time and reason of the lanes that stop."""
        loop = self.loop
        N, n, m, p = loop.N, loop.n, loop.m, loop.p
        Xr, Ar, Ur, Dr, Yr, Dpr = record.X, record.A, record.U, record.D, record.Y, record.Dp
        cuts = sorted(k for k in jumps if 0 < k < N)
        bounds = [0] + cuts + [N]
        for (comp, idx) in self.groups.values():
            lay = comp.layout
            ns = lay.ns
            S = np.zeros((len(idx), ns))
            S[:, :n] = np.array([loop.lanes[i].q0 for i in idx], dtype=float)
            alive = list(range(len(idx)))
            for a, b in zip(bounds[:-1], bounds[1:]):
                if a in jumps:
                    _apply_jumps(loop, S, idx, alive, jumps[a])
                if not alive:
                    break
                L = b - a
                li = [idx[j] for j in alive]
                G = len(li)
                f = comp.trial_fn(L, G, self.threads if G > 1 else 1)
                Lc, K = comp.trial_width(L)
                Lp = Lc * K

                def per_step(arr, rows, G=G, Lp=Lp, L=L, a=a, b=b, li=li):
                    """(N, P, rows) -> (rows, G Lp) lane-major, zero-padded to Lp samples."""
                    out = np.zeros((rows, G, Lp))
                    out[:, :, :L] = arr[a:b][:, li].transpose(2, 1, 0)
                    return out.reshape(rows, G * Lp)

                args = [S[alive].T, per_step(Wall, m), per_step(c_all, m)]
                if comp.has_tau:
                    args.append(per_step(tau_all, n) if tau_all is not None else np.zeros((n, G * Lp)))
                args.append(np.stack([self.params[i] for i in li], axis=1))
                states, rec = _call(f, args)
                states = states.reshape(ns, G, Lp)[:, :, :L].transpose(2, 1, 0)  # (L, G, ns): state after each step
                rec = rec.reshape(-1, G, Lp)[:, :, :L].transpose(2, 1, 0)  # (L, G, nrec)
                Xin = np.concatenate(
                    [S[alive][None, :, : 2 * n], states[:-1, :, : 2 * n]], axis=0
                )  # state at each sample
                still = []
                for g, j in enumerate(alive):
                    i = idx[j]
                    lane = loop.lanes[i]
                    xs = Xin[:, g]
                    qa = np.abs(xs[:, :n]).max(axis=1)
                    va = np.abs(xs[:, n:]).max(axis=1)
                    bad = ~(np.isfinite(qa) & np.isfinite(va)) | (qa > lane.q_max) | (va > lane.dq_max)
                    env = lane.envelope
                    if env is not None:  # the safety envelope on the state and on the input the plant receives
                        q_, v_ = xs[:, :n], xs[:, n:]
                        bad |= ((q_ < env.q_lo) | (q_ > env.q_hi) | (np.abs(v_) > env.dq_max)).any(axis=1)
                        bad_u = (np.abs(rec[:, g, lay.rec["u"]]) > env.u_max).any(axis=1)
                        bad |= bad_u
                    kk = int(np.argmax(bad)) if bad.any() else L
                    sl = slice(a, a + kk)
                    Xr[sl, i] = xs[:kk]
                    Ar[sl, i] = rec[:kk, g, lay.rec["a"]]
                    Ur[sl, i] = rec[:kk, g, lay.rec["u"]]
                    Dr[sl, i] = rec[:kk, g, lay.rec["D"]].reshape(kk, m, m)
                    if Yr is not None:
                        Yr[sl, i] = rec[:kk, g, lay.rec["y"]].reshape(kk, p, 3)
                    if Dpr is not None:  # a lane whose plant is the controller's model: D_plant = D
                        Dpr[sl, i] = rec[:kk, g, lay.rec["Dp"]].reshape(kk, m, m) if "Dp" in lay.rec else Dr[sl, i]
                    if kk < L:
                        reason, viol = state_reason(xs[kk], n, lane.q_max, lane.dq_max, env, t[a + kk])
                        if not reason and env is not None:  # the state is inside: the input broke the envelope
                            viol = env.input_violation(rec[kk, g, lay.rec["u"]], t[a + kk])
                            reason = viol.line() if viol is not None else ""
                        record.stop(i, t[a + kk], reason, viol)
                    else:
                        S[j] = states[-1, g]
                        still.append(j)
                alive = still


def _apply_jumps(loop, S, idx, alive, events) -> None:
    """The core's displacement and impulse disturbances (:func:`ilcrun.loop.checks.apply_jump`) at the start of a
    sample, on the accumulated states S of the alive lanes."""
    pos = {idx[j]: j for j in alive}
    for i, d in events:
        if i in pos:
            plant = loop.lanes[i].plant
            apply_jump(S[pos[i]], d, loop.n, lambda q, plant=plant: minverse(plant.model, plant.model.createData(), q))


def jacobians(comp: _Compiled, lanes, X, Y2, W, c, tau_ext, threads: int = 1) -> dict:
    """Exact Jacobians of the compiled step at R points, point r with the constants of ``lanes[r]`` (all of one key),
    in the format of :meth:`ClosedLoop.jacobians`."""
    lay = comp.layout
    n, m, p, ns = lay.n, lay.m, lay.p, lay.ns
    R = X.shape[0]
    S0 = np.concatenate([X, Y2[:, :ns - 2 * n]], axis=1)
    f = comp.jac_fn(R, threads)
    args = [S0.T, W.T, c.T]
    if comp.has_tau:
        args.append((tau_ext if tau_ext is not None else np.zeros((R, n))).T)
    uniq = {id(ln): ln for ln in lanes}
    if len(uniq) == 1:   # one column is broadcast to every point (the usual case: all points on one lane)
        P = lane_params(lanes[0])[:, None]
    else:
        pars = {k: lane_params(ln) for k, ln in uniq.items()}
        P = np.stack([pars[id(ln)] for ln in lanes], axis=1)
    args.append(P)
    val, jac = _call(f, args)
    nz = ns + m
    val = val.T                                   # (R, nout)
    jac = jac.reshape(-1, R, nz).transpose(1, 0, 2)  # (R, nout, nz)
    o = np.concatenate([[0], np.cumsum(comp.jac_sizes)])
    shapes = [(ns,), (m,), (p, 3), (m, m)]
    res = {}
    for name, a, b, sh in zip(("s", "u", "y", "D"), o[:-1], o[1:], shapes):
        res[name] = (val[:, a:b].reshape((R,) + sh), jac[:, a:b].reshape((R,) + sh + (nz,)))
    return res


def build_groups(loop, backend: str, has_tau: bool):
    """{key: (compiled, [lane indices])} for every lane of ``loop``, or None when any lane cannot use the compiled
    step (the whole loop then runs on Pinocchio, so that lanes of one batch are computed one way). Every function's
    state is the loop's (``ClosedLoop.state_dim``)."""
    groups: dict = {}
    carry = loop.state_dim() > 2 * loop.n
    for i, lane in enumerate(loop.lanes):
        key = lane_key(lane, has_tau, carry)
        if key not in groups:
            got = compiled_for(lane, has_tau, carry, loop.pinocchio_twin)
            if isinstance(got, str):
                warn_fallback(got, backend == "casadi")
                return None
            groups[key] = (got, [])
        groups[key][1].append(i)
    return groups
