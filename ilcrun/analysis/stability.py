"""Final equilibrium, linearisation (10), closed-loop eigenvalues and the stiffness bound.

Equilibrium. For the final output value y_f, find q~ with::

    C q~ = y_f                                           (p = m equations)
    [G(q~) + K (q~ - q_rest)]_i = 0   for passive i       (n - m equations: static balance)
    u~ = [G(q~) + K (q~ - q_rest)]_actuated               (the actuated rows of (1) at rest)

solved by damped Newton with the analytical Jacobian ``[C; (dG/dq + K)_passive]`` (``dG/dq`` from
:func:`pinocchio.computeGeneralizedGravityDerivatives`), scipy's root solvers as the fallback
(:func:`ilcrun.model.equilibrium.find_equilibrium`).
Several equilibria can exist; the one returned is the one the solver reaches from the
guess (the end state of the last trial when there is one), and the report says so.

Open loop, eq. (10), at x~ = [q~, 0], u~::

    A = [[0, I], [-A21, -A22]],  A21 = M^-1 (dG/dq + K),  A22 = M^-1 H,  B = [0; M^-1 S],  C = [C1, 0]

Closed loop as implemented, from the core. The closed loop that runs is the discrete-time step map of
:class:`ilcrun.loop.closed_loop.ClosedLoop` (law at the sample, input held, RK4): ``s_{k+1} = F(s_k; w, y_d)`` with
``s = (q, q', y''_prev)`` (the last part only with ``loop: previous_step``: its one-step delay is a state). At the
rest point (``q~, 0, 0``, ``w = u~``, ``y_d = (y_f, 0, 0)``) the report linearises F by central differences of the
core's own step (:meth:`ClosedLoop.jacobians`)::

    Phi = dF/ds   (discrete, per step dt),   eigenvalues z_i,   continuous equivalents lambda_i = log(z_i) / dt

The closed loop is stable iff every |z_i| < 1. ``A_closed`` is Phi; ``eig_closed`` the continuous equivalents,
``eig_closed_discrete`` the z_i. The paper's "linear counterpart" (Proposition 1) is
``u_fb = -(I + Gamma Ups_r)^-1 Lfb(x~) sum_i Ups_i C A^i z`` with ``A``, ``C`` of (10); it describes the ``model``
loop in continuous time, whose step's log(z)/dt must agree with it to the RK4 error (``closed_loop_agreement``, the
largest eigenvalue distance). The delayed loop has p more states and is not expected to agree.

Stiffness. Linearising the law's input at the rest point as ``u ~ u~ + F_q dq + F_v dq' + F_y dy''_prev``
(``F = du/ds`` from the same core step), the torque ``S u`` acts on a static displacement (q' = 0, y'' = 0) as a
spring ``-S F_q``, so the closed-loop stiffness is::

    K_fb = K - S F_q,        stiffness_distance = ||K - K_fb||_2 = ||S F_q||_2   (<= kappa ?)

``K`` is the joint spring matrix of (1) (gravity is not counted as stiffness). For the feedback kinds of
:mod:`ilcrun.law.feedback` this is ``Gamma max_i kp_i`` (pd) and ``||S Gamma K_s[:, :n]||_2`` (state), and their linear
counterpart is ``A - B Gamma K_s``; the target x* of their held-reference loop is the controller's model's
equilibrium at y_f.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ilcrun.errors import EquilibriumError
from ilcrun.law.mixed import MixedILCLaw
from ilcrun.loop.closed_loop import ClosedLoop
from ilcrun.loop.lanes import Lane
from ilcrun.loop.problem import ILCProblem
from ilcrun.model.arm import ArmModel
from ilcrun.model.equilibrium import Equilibrium, find_equilibrium, newton, open_loop

UNSTABLE_TOL = 1e-9  # an eigenvalue with real part above this counts as unstable


@dataclass
class Linearisation:
    """The core's step linearised at one rest point: ``Phi = dF/ds`` (d x d), ``F = du/ds`` (m x d), the rest
    point's step residual |F(s) - s|, the state dimension split (2n, plus p for the delayed loop)."""

    Phi: np.ndarray
    du_ds: np.ndarray
    D: np.ndarray
    residual: float
    n: int
    dt: float
    eig: np.ndarray | None = None  # Phi's eigenvalues when computed already (a batch of linearisations)

    @property
    def eig_discrete(self) -> np.ndarray:
        return _sort(np.linalg.eigvals(self.Phi) if self.eig is None else self.eig)

    @property
    def eig_continuous(self) -> np.ndarray:
        return _continuous(self.eig_discrete, self.dt)


def _continuous(zd: np.ndarray, dt: float) -> np.ndarray:
    """lambda_i = log(z_i) / dt of the sorted discrete eigenvalues ``zd``, sorted (z = 0, a deadbeat mode: -inf)."""
    z = zd.astype(complex)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.log(z) / dt
    lam = np.where(z == 0, complex(-np.inf, 0.0), lam)
    return _sort(np.where(np.abs(lam.imag) < 1e-9, lam.real + 0j, lam))


def _held_reference_loop(plant, ctrl, output, laws, y_f, q, dt, backend: str = "pinocchio", x_ref=None):
    """A one-sample closed loop of the core with the reference held at (y_f, 0, 0), one lane per law, on ``backend``;
    a pd / state feedback targets ``x_ref`` (1, 2n), by default the controller's model's equilibrium at y_f found
    from ``q``."""
    laws = laws if isinstance(laws, (list, tuple)) else [laws]
    yd = np.zeros((1, len(y_f), laws[0].r + 1))
    yd[0, :, 0] = y_f
    q = np.asarray(q, dtype=float)
    if x_ref is None and any(law.state_gain is not None for law in laws):  # pd / state: the model's pose at y_f
        qs = q if ctrl is plant else find_equilibrium(ctrl, output, np.asarray(y_f, float), q,
                                                      "the closed loop's rest point").q
        x_ref = np.concatenate([qs, np.zeros_like(qs)])[None]
    return ClosedLoop([Lane(plant, ctrl, output, law, yd, q, dt, backend=backend, x_ref=x_ref) for law in laws])


def linearise_rest(plant, ctrl, output, law, q: np.ndarray, w: np.ndarray, y_f: np.ndarray, dt: float,
                   backend: str = "pinocchio") -> Linearisation:
    """Linearise the closed-loop core's step at the rest point (q, 0, y''_prev = 0) with constant feedforward w and
    the reference held at y_f (module docstring)."""
    return linearise_rest_many(plant, ctrl, output, [law], q, w, y_f, dt, backend)[0]


def linearise_rest_many(plant, ctrl, output, laws, q: np.ndarray, w: np.ndarray, y_f: np.ndarray, dt: float,
                        backend: str = "pinocchio") -> list[Linearisation]:
    """:func:`linearise_rest` for several laws (of one loop resolution) at once: one lane per law, every Jacobian
    in one batched call of the core."""
    p, n, R = len(y_f), plant.n, len(laws)
    q = np.asarray(q, dtype=float)
    loop = _held_reference_loop(plant, ctrl, output, list(laws), y_f, q, dt, backend)
    X = np.repeat(np.concatenate([q, np.zeros(n)])[None], R, axis=0)
    jac = loop.jacobians(X, np.zeros((R, p)), np.repeat(np.asarray(w, dtype=float)[None], R, axis=0), loop.c[0],
                         lane_of=np.arange(R))
    d = loop.state_dim()
    s_val, s_jac = jac["s"]
    u_val, u_jac = jac["u"]
    s0 = np.concatenate([X[0], np.zeros(d - 2 * n)])
    eig = np.linalg.eigvals(s_jac[:, :, :d]) if R > 1 else [None]  # one batched call for all laws
    return [Linearisation(Phi=s_jac[i, :, :d], du_ds=u_jac[i, :, :d], D=jac["D"][0][i],
                          residual=float(np.abs(s_val[i] - s0).max()), n=n, dt=dt, eig=eig[i]) for i in range(R)]


def linear_counterpart(A: np.ndarray, Cx: np.ndarray, law: MixedILCLaw, D: np.ndarray) -> np.ndarray:
    """Feedback gain of Proposition 1: u_fb = -(I + Gamma Ups_r)^-1 Lfb sum_i Ups_i C A^i z (m x 2n); of a pd or
    state feedback (:mod:`ilcrun.law.feedback`) u_fb = -Gamma K_s z."""
    if not law.feedback:
        return np.zeros((D.shape[0], A.shape[0]))
    if law.state_gain is not None:
        return -law.state_gain
    S = sum(law.ups_fb[i] @ Cx @ np.linalg.matrix_power(A, i) for i in range(law.r + 1))
    return -law.loop_inv @ law.L_fb(D) @ S


def n_unstable(eigs: np.ndarray) -> int:
    return int(np.sum(eigs.real > UNSTABLE_TOL))


@dataclass
class StabilityReport:
    q_eq: np.ndarray
    u_eq: np.ndarray
    residual: float
    guess_source: str
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    eig_open: np.ndarray
    n_unstable: int
    stabilizable: bool           # Proposition 1: n_unstable <= r m
    A_closed: np.ndarray
    eig_closed: np.ndarray
    eig_closed_linear_counterpart: np.ndarray
    closed_loop_agreement: float  # max |A_cl - A_lc| entry
    n_unstable_closed: int
    stable_closed: bool
    K_open: np.ndarray
    K_closed: np.ndarray
    stiffness_distance: float
    kappa: float
    stiffness_ok: bool
    feedback_scale: float
    eig_closed_discrete: np.ndarray | None = None   # z per step of the core's step map
    loop: str = "model"
    dt: float = 0.0
    feedforward_at_end: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)

    def datasets(self) -> dict:
        keys = [
            "q_eq",
            "u_eq",
            "residual",
            "A",
            "B",
            "C",
            "eig_open",
            "n_unstable",
            "stabilizable",
            "A_closed",
            "eig_closed",
            "eig_closed_discrete",
            "eig_closed_linear_counterpart",
            "closed_loop_agreement",
            "n_unstable_closed",
            "stable_closed",
            "K_open",
            "K_closed",
            "stiffness_distance",
            "kappa",
            "stiffness_ok",
            "feedback_scale",
        ]
        return {k: getattr(self, k) for k in keys}


def _sort(e: np.ndarray) -> np.ndarray:
    return e[np.lexsort((e.imag, e.real))]


def analyze_law(plant: ArmModel, ctrl: ArmModel, C, law: MixedILCLaw, eq: Equilibrium,
                y_f: np.ndarray, kappa: float, r: int, dt: float, w: np.ndarray | None = None,
                q_cl: np.ndarray | None = None, backend: str = "pinocchio", lin: Linearisation | None = None,
                open_loop_at: tuple | None = None, eig_open: np.ndarray | None = None) -> StabilityReport:
    """Open loop (10) at the equilibrium, the implemented closed loop (the core's step, linearised at its rest point
    ``q_cl`` with feedforward ``w``; default the equilibrium and u_eq) and its linear counterpart, stiffness.
    ``open_loop_at`` (A, B, Cx) and ``eig_open`` (A's sorted eigenvalues): given when several laws share them."""
    n, m = plant.n, plant.m
    A, B, Cx = open_loop(plant, C, eq.q) if open_loop_at is None else open_loop_at
    eig_open = _sort(np.linalg.eigvals(A)) if eig_open is None else eig_open
    nu = n_unstable(eig_open)
    w = eq.u if w is None else w
    qc = eq.q if q_cl is None else q_cl
    lin = linearise_rest(plant, ctrl, C, law, qc, w, y_f, dt, backend) if lin is None else lin
    zd = lin.eig_discrete
    eig_cl = _continuous(zd, lin.dt)
    Klc = linear_counterpart(A, Cx, law, lin.D)
    A_lc = A + B @ Klc
    eig_lc = _sort(np.linalg.eigvals(A_lc))
    delayed = lin.Phi.shape[0] > 2 * n
    agree = float("nan") if delayed else float(np.max(np.abs(eig_cl - eig_lc)))
    F_q = lin.du_ds[:, :n]
    K_open = np.diag(plant.K)
    K_closed = K_open - plant.S @ F_q
    dist = float(np.linalg.norm(K_open - K_closed, 2))
    n_bad = int(np.sum(np.abs(zd) >= 1.0 - 1e-12))
    notes = [f"equilibrium reached by the solver from {eq.guess_source}; other equilibria with the same y_f may exist",
             f"closed loop linearised as implemented: the core's {dt:g} s step with loop '{law.loop}'"
             + (f" (state q, q', y''_prev: {2 * n} + {lin.Phi.shape[0] - 2 * n} modes, eigenvalues z per step, "
                "continuous equivalents log(z)/dt)" if delayed else " (eigenvalues log(z)/dt of the step)")
             + f"; rest-point step residual {lin.residual:.1e}"]
    if delayed:
        notes.append("the linear counterpart (Prop. 1) describes the model loop in continuous time; the delayed loop "
                     "has more modes and is not expected to agree with it")
    return StabilityReport(
        q_eq=eq.q, u_eq=eq.u, residual=eq.residual, guess_source=eq.guess_source, A=A, B=B, C=Cx,
        eig_open=eig_open, n_unstable=nu, stabilizable=nu <= r * m, A_closed=lin.Phi, eig_closed=eig_cl,
        eig_closed_discrete=zd, eig_closed_linear_counterpart=eig_lc, closed_loop_agreement=agree,
        n_unstable_closed=n_bad, stable_closed=n_bad == 0,
        K_open=K_open, K_closed=K_closed, stiffness_distance=dist, kappa=float(kappa), stiffness_ok=dist <= kappa,
        feedback_scale=law.scale_fb if law.feedback else 0.0, loop=law.loop, dt=float(dt), notes=notes,
    )


def final_guess(problem: ILCProblem, result=None) -> tuple[np.ndarray, str]:
    """The trial end state if there is a finite one, else the least-squares solution of C q = y_f."""
    if result is not None:
        for ro in ([result.evaluation] if result.evaluation is not None else []) + result.iterations[::-1]:
            if ro is not None and np.all(np.isfinite(ro.q[-1])):
                return ro.q[-1].copy(), "the end state of the " + (
                    "evaluation rollout" if ro is result.evaluation else "last finite trial"
                )
    yf = problem.y_d[-1, :, 0]
    y0, J, _ = problem.output.evaluate(problem.ctrl, problem.q0, np.zeros(problem.plant.n))
    guess = problem.q0 + np.linalg.lstsq(J, yf - y0, rcond=None)[0]
    return guess, "the least-squares solution of h(q) = y_f linearised at q0 (no finite trial)"


def closed_loop_equilibrium(problem: ILCProblem, w: np.ndarray, guess: np.ndarray) -> np.ndarray:
    """The rest point q of the implemented closed loop (the core's step: plant + law on the controller's model) for a
    constant feedforward w and the reference held at y_f: the plant's acceleration ``a(q) = q''(q, 0, y''_prev = 0)``
    is zero. Damped Newton (:func:`ilcrun.model.equilibrium.newton`) with the Jacobian ``da/dq`` by central
    differences of the same step (``(a(q + h_i e_i) - a(q - h_i e_i)) / 2 h_i``, ``h_i = 1e-6 (1 + |q_i|)``, the 2n
    points as lanes of one call); when it fails, scipy root (hybr with its own difference Jacobian)."""
    n, p = problem.plant.n, problem.output.p
    xr = problem.feedback_target()
    y_f = problem.y_d[-1, :, 0]
    x_ref = None if xr is None else xr[-1:]
    loop = _held_reference_loop(problem.plant, problem.ctrl, problem.output, problem.law, y_f, problem.q0,
                                problem.dt, x_ref=x_ref)
    W, c, Y2 = np.asarray(w, dtype=float)[None], loop.c[0], np.zeros((1, p))

    def fun(q):
        return loop.step(np.concatenate([q, np.zeros(n)])[None], Y2, W, c, integrate=False).a[0]

    lanes = _held_reference_loop(problem.plant, problem.ctrl, problem.output, [problem.law] * (2 * n), y_f,
                                 problem.q0, problem.dt, x_ref=x_ref)
    ar = np.arange(n)
    W2, c2, Y22 = np.repeat(W, 2 * n, axis=0), np.repeat(c, 2 * n, axis=0), np.zeros((2 * n, p))

    def fun_jac(q):
        h = 1e-6 * (1.0 + np.abs(q))
        Q = np.repeat(q[None], 2 * n, axis=0)
        Q[2 * ar, ar] += h
        Q[2 * ar + 1, ar] -= h
        a = lanes.step(np.concatenate([Q, np.zeros((2 * n, n))], axis=1), Y22, W2, c2, integrate=False).a
        return fun(q), ((a[0::2] - a[1::2]) / (2.0 * h)[:, None]).T

    g0 = np.asarray(guess, dtype=float)
    with np.errstate(all="ignore"):
        q = newton(fun_jac, g0)
        res = float(np.abs(fun(q)).max()) if q is not None else np.inf
    if q is not None and np.isfinite(res) and res <= 1e-8:
        return q
    from scipy import optimize  # only when Newton fails: a plain run does without scipy.optimize

    sol = optimize.root(fun, g0, method="hybr", options={"xtol": 1e-14})
    res = float(np.abs(fun(sol.x)).max())
    if not np.all(np.isfinite(sol.x)) or res > 1e-8:
        raise EquilibriumError(f"no rest point of the closed loop with the final feedforward {np.round(w, 4).tolist()} "
                               f"found from q = {np.round(guess, 4).tolist()}: residual {res:.3g} "
                               f"({' '.join(str(sol.message).split())})")
    return sol.x


def analyze(problem: ILCProblem, result=None) -> StabilityReport:
    """:func:`analyze_at_end`, with a note when the reference does not end at rest (a periodic sum of sines): its
    final equilibrium is the rest point of holding y_d(T), not a linearisation along the motion."""
    rep = analyze_at_end(problem, result)
    ref = getattr(problem, "reference", None)
    if ref is not None and not ref.ends_at_rest:
        d = np.abs(problem.y_d[-1, :, 1:]).max()
        rep.notes.append(f"the {ref.kind} reference does not end at rest (|y_d^(i)(T)| up to {d:.3g} for i >= 1): the "
                         "final equilibrium is the static equilibrium holding y_d(T) = "
                         f"{np.round(problem.y_d[-1, :, 0], 4).tolist()}, whose stability says nothing about the "
                         f"{'periodic ' if ref.kind == 'periodic' else ''}motion itself")
    return rep


def analyze_at_end(problem: ILCProblem, result=None) -> StabilityReport:
    """The stability report of an experiment (after a run: about the end state it reached).

    With a model error (plant != controller's model) the plant's static equilibrium for y_f is not a rest point of
    the implemented closed loop (the law acts on the model's prediction of y''). Then the closed loop is linearised
    at its own rest point for the last trial's final feedforward (or u_eq of the model when there is no trial), the
    open loop (10) at the plant's static equilibrium, and the report says so.
    """
    guess, source = final_guess(problem, result)
    y_f = problem.y_d[-1, :, 0]
    eq = find_equilibrium(problem.plant, problem.output, y_f, guess, source)
    kappa = problem.kappa
    if problem.ctrl is problem.plant:
        return _with_end(
            analyze_law(
                problem.plant,
                problem.ctrl,
                problem.output,
                problem.law,
                eq,
                y_f,
                kappa,
                problem.r,
                problem.dt,
                backend=problem.backend_asked,
            ),
            result,
        )
    w_end = None
    if result is not None and result.iterations and np.all(np.isfinite(result.iterations[-1].u_ff[-1])):
        w_end = result.iterations[-1].u_ff[-1]
    if w_end is None:
        w_end = find_equilibrium(problem.ctrl, problem.output, y_f, guess, source).u
    try:
        q_cl = closed_loop_equilibrium(problem, w_end, eq.q)
    except EquilibriumError as exc:
        rep = analyze_law(
            problem.plant, problem.ctrl, problem.output, problem.law, eq, y_f, kappa, problem.r, problem.dt,
            backend=problem.backend_asked,
        )
        rep.notes.append(f"model error: {exc}; the closed loop is linearised at the plant's static equilibrium with "
                         "w = u_eq, which is only approximately a rest point of the implemented loop")
        return _with_end(rep, result)
    rep = analyze_law(problem.plant, problem.ctrl, problem.output, problem.law, eq, y_f, kappa, problem.r, problem.dt,
                      w=w_end, q_cl=q_cl, backend=problem.backend_asked)
    rep.closed_loop_agreement = float("nan")
    rep.notes.append(
        f"model error: closed loop linearised at its rest point q = {np.round(q_cl, 4).tolist()} with the final "
        f"feedforward {np.round(w_end, 4).tolist()} (y = "
        f"{np.round(problem.output.evaluate(problem.plant, q_cl, 0 * q_cl)[0], 4).tolist()}, not exactly "
        f"y_f); the linear counterpart is at the plant's static equilibrium and is not expected to agree"
    )
    return _with_end(rep, result)


def _with_end(rep: StabilityReport, result) -> StabilityReport:
    if result is not None and result.iterations:
        last = result.iterations[-1]
        rep.feedforward_at_end = last.u_ff[-1] if np.all(np.isfinite(last.u_ff[-1])) else None
    return rep


#: the stiffness along a rollout is evaluated at about this many samples (every k-th, k = ceil(N / this)), then at
#: every sample within k of the largest one (so a peak between coarse samples is found)
PATH_STIFFNESS_SAMPLES = 1000
PATH_REFINE = 5


def stiffness_at(problem: ILCProblem, ro, idx: np.ndarray, disturbances=(), loop: ClosedLoop | None = None
                 ) -> np.ndarray:
    """||K - K_fb(t_k)||_2 = ||S F_q(t_k)||_2 at the samples ``idx`` of rollout ``ro``, ``F_q = du/dq`` of the core's
    input (:meth:`ClosedLoop.input_jacobian_q`, the q block of :meth:`ClosedLoop.jacobians`) at the recorded state,
    feedforward and previous y'' of each sample (with the rollout's torque disturbances; a displacement is in the
    recorded state already)."""
    loop = problem.closed_loop() if loop is None else loop
    n, p = loop.n, loop.p
    idx = np.asarray(idx, dtype=int)
    X = np.concatenate([ro.q, ro.dq], axis=1)[idx]
    Y2 = np.zeros((len(ro.t), p))
    Y2[1:] = ro.y[:-1, :, 2]
    c = loop.reference_terms(0, ro.noise)[idx]
    tau = None
    for dist in disturbances:
        if dist.kind == "torque":
            tau = np.zeros((len(ro.t), n)) if tau is None else tau
            tau[dist.k:dist.k_end, dist.idx] += dist.delta
    F_q = loop.input_jacobian_q(X, Y2[idx], np.asarray(ro.u_ff, dtype=float)[idx], c,
                                None if tau is None else tau[idx])  # (R, m, n)
    return np.linalg.norm(problem.plant.S[None] @ F_q, 2, axis=(1, 2))


#: values of ||K - K_fb|| this close (relative) to the path's maximum count as reaching it (a plateau's first sample)
STIFFNESS_TIE = 1e-9


def path_stiffness(problem: ILCProblem, ro, disturbances=(), samples: int = PATH_STIFFNESS_SAMPLES) -> dict:
    """The largest ||K - K_fb|| along rollout ``ro`` (:func:`stiffness_at`): ``stiffness_max``, the time
    ``stiffness_max_t`` where it is reached (the earliest evaluated sample within :data:`STIFFNESS_TIE` (relative) of
    the maximum: on a plateau, e.g. at rest, rounding then cannot move it) and ``stiffness_every`` (the coarse sampling
    step k, 1: every sample).
    Evaluated at every k-th sample and at every sample of the 2 k after each disturbance's onset (a kick's peak is
    narrow), then at every sample within k of the PATH_REFINE largest coarse values. A diverged rollout is evaluated
    up to its last finite sample."""
    ok = np.flatnonzero(np.isfinite(ro.q).all(axis=1) & np.isfinite(ro.u_ff).all(axis=1))
    if not len(ok):
        return dict(stiffness_max=float("nan"), stiffness_max_t=float("nan"), stiffness_every=1)
    last = int(ok[-1])
    k = max(1, int(np.ceil((last + 1) / samples)))
    loop = problem.closed_loop()
    idx = [np.arange(0, last + 1, k)] + [np.arange(d.k, min(d.k + 2 * k, last + 1)) for d in disturbances
                                         if 0 <= d.k <= last]
    coarse = np.unique(np.concatenate(idx))
    vals = stiffness_at(problem, ro, coarse, disturbances, loop)
    if k > 1:
        top = coarse[np.argsort(np.nan_to_num(vals, nan=-np.inf))[-PATH_REFINE:]]
        fine = np.unique(np.concatenate([np.arange(max(0, a - k + 1), min(last, a + k - 1) + 1) for a in top]))
        fine = np.setdiff1d(fine, coarse)
        if len(fine):
            coarse = np.concatenate([coarse, fine])
            vals = np.concatenate([vals, stiffness_at(problem, ro, fine, disturbances, loop)])
    vmax = float(np.nanmax(vals))
    near = np.flatnonzero(vals >= vmax - STIFFNESS_TIE * max(1.0, abs(vmax)))  # a plateau: its first sample
    i = int(near[np.argmin(coarse[near])])
    return dict(stiffness_max=vmax, stiffness_max_t=float(ro.t[coarse[i]]), stiffness_every=k)
