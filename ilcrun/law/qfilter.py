"""The Q-filter's numerics: digital Butterworth design, IIR filtering and zero-phase filtfilt along time (axis 0).

Written without ``scipy.signal`` (whose import alone costs most of a second: ``python -X importtime -c 'import
scipy.signal'``); the results equal ``scipy.signal.butter(order, cutoff, fs=1/dt)``, ``lfilter``, ``lfilter_zi`` and
``filtfilt(b, a, x, axis=0)`` with its default odd padding to rounding (tests/test_qfilter.py checks them against
scipy.signal).

Butterworth design (:func:`butter`). The analog prototype of order n with cut-off 1 rad/s has its n poles on the left
half of the unit circle, ``s_k = -exp(i pi (2k - n - 1) / (2n))``, k = 1 .. n, no zeros and gain 1 at DC:
``H(s) = prod_k (-s_k) / (s - s_k)``. The bilinear transform ``s = (2/dt) (z - 1) / (z + 1)`` maps the analog
frequency Omega to the digital one omega with ``Omega = (2/dt) tan(omega dt / 2)``, so the analog cut-off is pre-warped
to ``Omega_c = (2/dt) tan(pi fc dt)`` (then the digital filter has its -3 dB point exactly at fc). With
``w = Omega_c dt / 2 = tan(pi fc dt)`` the analog poles ``Omega_c s_k`` map to

    p_k = (1 + w s_k) / (1 - w s_k)            (inside the unit circle for 0 < fc < 1/(2 dt))

and the n zeros at s = infinity to z = -1. Hence, in powers of z^-1,

    a(z) = prod_k (1 - p_k z^-1)   (real: the p_k come in conjugate pairs),   b(z) = g (1 + z^-1)^n,

with g fixed by the DC gain H(z = 1) = b(1) / a(1) = 1 (the analog prototype's, which the bilinear map keeps at
z = 1): ``g = a(1) / 2^n = prod_k ((1 - p_k) / 2) = prod_k (-w s_k) / (1 - w s_k)`` (the last form from the analog
poles: both the sum of the coefficients of a and the differences 1 - p_k cancel badly for fc << 1/dt).

IIR filtering (:func:`lfilter`). With a normalised to a_0 = 1 and K = max(len(a), len(b)) - 1 state entries zi,
scipy's transposed direct form II gives for n = 0 .. N-1 (x and y zero before n = 0, zi_n = 0 for n >= K)

    y_n + sum_{k=1}^{K} a_k y_{n-k} = sum_{k=0}^{K} b_k x_{n-k} + zi_n,

that is ``T_a y = T_b x + zi`` with T_a, T_b the N x N lower triangular banded Toeplitz matrices of a and b: T_b x is
the causal convolution (numpy's convolve, column by column), and T_a is unit lower triangular with bandwidth K, so y
is one call of LAPACK's banded triangular solve ``dtbtrs`` (forward substitution, the recursion itself, no Python
loop over time), for all columns at once. :func:`lfilter_zi` is the state for which a unit step gives a constant
output: ``zi = A zi + B`` with A the transposed companion matrix of a and ``B = b[1:] - a[1:] b_0``. The (b, a)
form, here as in scipy, loses digits for high orders at low cut-offs (poles clustered near z = 1; rounding grows with
the l1 norm of the impulse response of 1/a(z)).

Zero-phase filtering (:func:`filtfilt`): the odd extension by L = 3 max(len(a), len(b)) samples at each end,
``x_{-i} = 2 x_0 - x_i``, ``x_{N-1+i} = 2 x_{N-1} - x_{N-1-i}`` (i = 1 .. L), a forward pass from the state
``zi x_{-L}``, a backward pass over the reversed result from ``zi y_last``, and the middle N samples.
"""

from __future__ import annotations

import functools

import numpy as np


def butter(order: int, cutoff: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(b, a) of the digital low-pass Butterworth filter of ``order`` with cut-off ``cutoff`` [Hz] at sample time
    ``dt`` (the module docstring's design; equal to ``scipy.signal.butter(order, cutoff, fs=1/dt)``)."""
    n = int(order)
    if n < 1 or n != order:
        raise ValueError(f"Butterworth order = {order}: must be a positive integer")
    if not 0.0 < cutoff * dt < 0.5:
        raise ValueError(f"Butterworth cut-off = {cutoff:g} Hz: must be in (0, 1/(2 dt)) = (0, {0.5 / dt:g}) Hz")
    s = -np.exp(1j * np.pi * np.arange(-n + 1, n, 2) / (2 * n))      # analog prototype poles (the middle one real)
    w = np.tan(np.pi * cutoff * dt)                                  # pre-warped cut-off Omega_c dt / 2
    p = (1.0 + w * s) / (1.0 - w * s)                                # bilinear transform of Omega_c s_k
    a = np.poly(p).real
    g = np.prod(-w * s / (1.0 - w * s)).real                         # a(1) / 2^n = prod (1 - p_k) / 2: DC gain 1
    from math import comb

    b = g * np.array([comb(n, k) for k in range(n + 1)], dtype=float)
    return b, a


def _normalised(b, a) -> tuple[np.ndarray, np.ndarray]:
    """b and a divided by a_0 and zero-padded to the same length K + 1."""
    b = np.atleast_1d(np.asarray(b, dtype=float))
    a = np.atleast_1d(np.asarray(a, dtype=float))
    if b.ndim != 1 or a.ndim != 1 or a.size == 0 or b.size == 0 or a[0] == 0.0:
        raise ValueError("filter coefficients: b and a must be non-empty 1-D arrays with a[0] != 0")
    n = max(a.size, b.size)
    bn, an = np.zeros(n), np.zeros(n)
    bn[:b.size], an[:a.size] = b / a[0], a / a[0]
    return bn, an


class IIR:
    """One filter (b, a), normalised to a_0 = 1, with its steady-state initial state :attr:`zi` (module docstring).

    Internally signals are (R, N): the R columns of an (N, ...) array, time last (each column contiguous, the layout
    LAPACK's banded solve reads without a copy)."""

    def __init__(self, b, a):
        self.b, self.a = _normalised(b, a)
        self.K = self.a.size - 1
        self.padlen = 3 * self.a.size
        K = self.K
        A = np.zeros((K, K))
        A[:, 0] = -self.a[1:]
        A[np.arange(K - 1), np.arange(1, K)] = 1.0
        self.zi = np.linalg.solve(np.eye(K) - A, self.b[1:] - self.a[1:] * self.b[0])
        for v in (self.b, self.a, self.zi):
            v.flags.writeable = False                    # an IIR is shared (cached per coefficients)
        self._ab: dict[int, np.ndarray] = {}
        self._h: dict[int, np.ndarray] = {}

    def _band(self, N: int) -> np.ndarray:
        """LAPACK band storage of T_a (N x N): ab[k, c] = T_a[c + k, c] = a_k (row 0, the unit diagonal, not read)."""
        ab = self._ab.get(N)
        if ab is None:
            kd = min(self.K, N - 1)
            ab = np.tile(self.a[:kd + 1], (N, 1)).T        # Fortran-ordered (kd + 1, N)
            if len(self._ab) > 8:
                self._ab.clear()
            self._ab[N] = ab
        return ab

    def _run(self, X: np.ndarray, Z: np.ndarray | None, rhs: np.ndarray | None = None) -> np.ndarray:
        """Y (R, N) with ``T_a y = T_b x + z`` for each row x of X (R, N) and z of Z (R, K) (None: zero state).
        ``rhs``: a C-contiguous (R, N) work array not overlapping X (None: a new one), which then holds Y (a large
        work array is reused rather than allocated for each pass: a fresh one costs its page faults)."""
        from scipy.linalg import lapack

        R, N = X.shape
        b, K = self.b, self.K
        if rhs is None:
            rhs = np.empty((R, N))
        if N == 0 or R == 0:
            return rhs
        for r in range(R):                               # T_b x: the causal convolution, row by row
            rhs[r] = np.convolve(X[r], b)[:N]
        if Z is not None:
            rhs[:, :min(K, N)] += Z[:, :N]
        y, info = lapack.dtbtrs(self._band(N), rhs.T, uplo="L", trans="N", diag="U", overwrite_b=1)
        if info != 0:  # pragma: no cover - a unit-diagonal triangular system is never singular
            raise np.linalg.LinAlgError(f"dtbtrs info = {info}")
        return y.T

    def lfilter(self, x, zi=None) -> np.ndarray:
        """The IIR filter along axis 0 of x (N, ...) from the state zi ((K,) + x.shape[1:] or broadcastable to it;
        None: zero state); y only (not the final state)."""
        x = np.asarray(x, dtype=float)
        N = x.shape[0]
        X = x.reshape(N, -1).T
        Z = None
        if zi is not None:
            Z = np.broadcast_to(np.asarray(zi, dtype=float), (self.K,) + x.shape[1:]).reshape(self.K, -1).T
        return np.ascontiguousarray(self._run(X, Z).T).reshape(x.shape)

    def filtfilt(self, x) -> np.ndarray:
        """Zero-phase filtering along axis 0 of x (N, ...) with the odd extension by :attr:`padlen` samples at each
        end (module docstring); N > padlen (refused otherwise, as scipy.signal.filtfilt does)."""
        x = np.asarray(x, dtype=float)
        L, N = self.padlen, x.shape[0]
        if N <= L:
            raise ValueError(f"zero-phase filter: the signal has {N} samples along time, the odd extension needs "
                             f"more than padlen = 3 max(len(a), len(b)) = {L}")
        X = x.reshape(N, -1).T
        ext = np.empty((X.shape[0], N + 2 * L))
        ext[:, L:L + N] = X
        ext[:, :L] = 2.0 * X[:, :1] - X[:, L:0:-1]
        ext[:, L + N:] = 2.0 * X[:, -1:] - X[:, -2:-L - 2:-1]
        zi = self.zi[None, :]
        y = self._run(ext, zi * ext[:, :1])               # forward pass from zi x_{-L}
        y = self._run(y[:, ::-1], zi * y[:, -1:], ext)    # backward pass over the reversed y from zi y_last
        return y[:, L + N - 1:L - 1:-1].T.reshape(x.shape)


    def _free(self, M: int) -> np.ndarray:
        """h (M,): the response of the filter to its initial state zi alone (zero input)."""
        h = self._h.get(M)
        if h is None:
            h = self._run(np.zeros((1, M)), self.zi[None, :])[0]
            if len(self._h) > 8:
                self._h.clear()
            self._h[M] = h
        return h

    def filtfilt_adjoint(self, y) -> np.ndarray:
        """Q^T y for the linear operator Q = :meth:`filtfilt` along axis 0 (y of shape (N, ...), N > padlen).

        filtfilt is ``Crop Rev A2 A1 E`` with E the odd extension by L samples at each end, A1 the forward pass
        ``F + h e_0^T`` (F: the zero-state filter, T_a^-1 T_b; h: the response to the initial state zi; the state is
        zi times the first sample), Rev the time reversal and ``A2 = F Rev + h e_last^T`` the backward pass. Hence
        ``Q^T = E^T A1^T A2^T Rev Crop^T`` with ``F^T = Rev F Rev`` (a causal convolution's transpose is the
        anti-causal one): with G = Crop^T y (y zero-padded by L at each end),

            g2 = F G,        g2_last += h . Rev G                         (A2^T Rev G)
            g1 = Rev F Rev g2,  g1_0 += h . g2                            (A1^T g2)
            x  = E^T g1:  the middle N samples, plus from each extension (x_{-i} = 2 x_0 - x_i, i = 1 .. L)
                 2 sum(left) onto x_0 and -left_i onto x_i, and the same at the right end.

        Two filter passes, as for Q itself. Checked against Q's dense transpose and <Q x, y> = <x, Q^T y>."""
        y = np.asarray(y, dtype=float)
        L, N = self.padlen, y.shape[0]
        if N <= L:
            raise ValueError(f"zero-phase filter: the signal has {N} samples along time, the odd extension needs "
                             f"more than padlen = 3 max(len(a), len(b)) = {L}")
        M = N + 2 * L
        h = self._free(M)
        Y = y.reshape(N, -1).T
        G = np.zeros((Y.shape[0], M))
        G[:, L:L + N] = Y
        g2 = self._run(G, None)
        g2[:, -1] += (G[:, ::-1] * h).sum(axis=1)   # elementwise: a BLAS product here measured slower
        g1r = self._run(g2[:, ::-1], None, G)              # Rev g1 (G's memory reused)
        g1r[:, -1] += (g2 * h).sum(axis=1)
        g1 = g1r[:, ::-1]
        x = g1[:, L:L + N].copy()
        left, right = g1[:, :L], g1[:, L + N:]
        x[:, 0] += 2.0 * left.sum(axis=1)
        x[:, L:0:-1] -= left
        x[:, -1] += 2.0 * right.sum(axis=1)
        x[:, N - 1 - L:N - 1][:, ::-1] -= right            # x_{N-2} .. x_{N-1-L} (down to x_0 at N = L + 1)
        return np.ascontiguousarray(x.T).reshape(y.shape)

@functools.lru_cache(maxsize=32)
def _cached(b: bytes, a: bytes) -> IIR:
    return IIR(np.frombuffer(b), np.frombuffer(a))


def _iir(b, a) -> IIR:
    """The IIR of (b, a), built once per coefficient values (its steady state and band storage are reused)."""
    b, a = np.asarray(b, dtype=float), np.asarray(a, dtype=float)
    if b.ndim != 1 or a.ndim != 1:
        return IIR(b, a)                                 # refuses them
    return _cached(b.tobytes(), a.tobytes())


def lfilter_zi(b, a) -> np.ndarray:
    """The initial state (K,) of :func:`lfilter` whose response to a unit step is constant: ``(I - A) zi = B`` with
    A = companion(a)^T (first column -a[1:], ones above the diagonal) and ``B = b[1:] - a[1:] b_0``."""
    return _iir(b, a).zi.copy()


def lfilter(b, a, x, zi=None) -> np.ndarray:
    """The IIR filter along axis 0 (``T_a y = T_b x + zi``, module docstring), from the state ``zi`` (shape (K,) +
    x.shape[1:] or broadcastable to it; None: zero state). Returns y only (not the final state)."""
    return _iir(b, a).lfilter(x, zi)


def padlen(b, a) -> int:
    """The length L = 3 max(len(a), len(b)) of filtfilt's odd extension at each end (scipy's default)."""
    return 3 * max(len(a), len(b))


def filtfilt(b, a, x) -> np.ndarray:
    """Zero-phase filtering along axis 0 with the odd extension of :func:`padlen` samples (module docstring); x of
    shape (N, ...) with N > padlen (refused otherwise, as scipy.signal.filtfilt does)."""
    return _iir(b, a).filtfilt(x)


#: largest error of the zero-phase filter on a constant signal (its DC gain is 1 exactly) that a Q-filter may have:
#: above it the (b, a) form has lost the digits the learning needs (high orders at low cut-offs)
DC_TOL = 1e-6


def dc_error(order: int, cutoff: float, dt: float, samples: int) -> float:
    """max |filtfilt(ones) - 1| of the Butterworth Q-filter on ``samples`` samples: rounding in the (b, a) form (module
    docstring), about 1e-12 for order 2 at 2 Hz and 1 kHz, 1e23 for order 8 there (poles pushed outside the unit
    circle by the rounding of a's coefficients); NaN or inf count as infinite."""
    b, a = butter(order, cutoff, dt)
    n = max(int(samples), padlen(b, a) + 1)
    with np.errstate(all="ignore"):
        err = float(np.max(np.abs(filtfilt(b, a, np.ones(n)) - 1.0)))
    return err if np.isfinite(err) else float("inf")
