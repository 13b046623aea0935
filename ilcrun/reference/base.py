"""The reference y_d(t) of an experiment and its derivatives up to the output's relative degree r, on the trial grid.

Three kinds (``reference.kind``):

* ``min_jerk`` (default): :func:`ilcrun.reference.min_jerk.min_jerk`, unchanged.
* ``periodic``: ``repetitions`` periods of length P over the whole horizon (T = R P; ``horizon`` omitted is derived,
  a given one must equal it; dt must divide P so that every repetition is sampled at the same phases).

  - ``shape: point_to_point``: with the phase ``tau = t mod P`` and the move time ``m = P/2 - hold``::

        y_d(t) = mj(tau; y0 -> yf, m)            for tau <  P/2   (move out, then rest at yf for `hold`)
        y_d(t) = mj(tau - P/2; yf -> y0, m)      for tau >= P/2   (move back, then rest at y0)

    where ``mj`` is the minimum-jerk move of :mod:`ilcrun.reference.min_jerk` (held after its end). Every move starts
    and
    ends with zero velocity and acceleration, so y_d is C^2 (its third derivative jumps at the move ends), and the
    reference ends at rest at y0.
  - ``shape: sines``: ``y_d(t) = y0 + sum_k a_k sin(w_k t + phi_k)``, ``w_k = 2 pi k / P``, with the exact
    derivatives ``y_d^(i)(t) = sum_k a_k w_k^i sin(w_k t + phi_k + i pi / 2)``; it is smooth and ends where it
    started, generally in motion.

* ``file``: samples of t and y (and optionally every derivative up to r) from a CSV or NPZ file, path relative to
  the config file's folder (:func:`load_samples` for the layout). The samples are resampled onto the grid
  ``t_k = k dt``:

  - derivatives given: the piecewise quintic Hermite interpolant through the values and derivatives at the samples
    (:meth:`scipy.interpolate.BPoly.from_derivatives`): exact at the samples, C^r between them. The given columns
    must be each other's derivatives: the cumulative trapezoid integral of y^(i+1) stays within 1 % of the range of
    y^(i) (plus 1e-9) of ``y^(i) - y^(i)(t_0)``;
  - no derivatives: a cubic smoothing spline per output (:func:`scipy.interpolate.make_smoothing_spline`), which
    minimises ``sum_j (y_j - s(t_j))^2 + lam int s''(t)^2 dt`` (``reference.smoothing`` = lam, default 0: the
    natural interpolating cubic spline, s'' = 0 at both ends; ``gcv``: lam by generalised cross-validation, for noisy
    samples). A cubic spline is C^2, enough for r = 2; y_d^(i) = s^(i)(t_k). Accuracy on min_jerk (0 -> pi/2 in 3 s)
    sampled every 10 ms, lam = 0: 5e-10 rad, 2e-7 rad/s, 7e-5 rad/s^2 (tests/test_references.py); GCV over-smooths
    such exact samples (1.7e-2 rad/s^2).

  Continuity up to order r is checked on the data before fitting: a value column (and a given derivative column, or
  with computed derivatives the first divided difference of y, which shows a kink) may not jump: a step between two
  samples whose slope is more than 10 times that of both neighbouring steps and whose size is more than 5 % of the
  column's range is a discontinuity (named with its time). With smoothing (``gcv`` or lam > 0) the divided
  differences are those of the smoothing spline at the sample times (the raw ones of a noisy log are noise). A single
  sample above (or below) both neighbours by more than 5 % of the column's range and 10 times the deviation from
  the line through the neighbours of the samples two steps away is an outlier. The samples must be finite, at least
  5, strictly increasing in t (consecutive times at least 1e-6 of the median spacing apart) and cover [0, horizon];
  CSV numbers are plain decimals (no ``1_0``).

The final equilibrium of the stability report, the kappa rule and tune is the static equilibrium at the reference's
last value y_d(T) held (y_d(T), 0, 0). For a reference that ends at rest (min_jerk, periodic point_to_point, a file
ending at rest) that is where the arm settles; for one that ends in motion (sines) it is the rest point of holding
y_d(T), not a linearisation along the periodic motion, and the report says so in a note.

Size: over 500 lines because it holds the three reference kinds with their checks (sampling, continuity,
smoothing of recorded files); the kinds share the grid checks and the :class:`Reference` record.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ilcrun.errors import ConfigError
from ilcrun.reference import csv_text
from ilcrun.reference.min_jerk import min_jerk

#: a reference file is read only up to this size
MAX_REFERENCE_BYTES = 64 << 20
#: at least this many samples in a reference file
MIN_SAMPLES = 5
#: continuity detector: slope ratio to both neighbouring steps, and step size relative to the column's range
JUMP_RATIO = 10.0
JUMP_FRACTION = 0.05
#: a single sample off the line through its neighbours by more than this fraction of the column's range and this
#: ratio times the same deviation two samples either side is an outlier
SPIKE_FRACTION = 0.05
SPIKE_RATIO = 10.0
#: consecutive sample times at least this fraction of the median spacing apart
MIN_SPACING = 1e-6
#: given derivative columns integrate to the lower ones within this fraction of the lower one's range
CONSISTENCY = 0.01

_ORDER_NAMES = ("y", "dy", "ddy", "dddy")
#: a file whose t runs past this many horizons, and to 1000 horizons, has its time column in milliseconds
MS_SUSPECT = 100.0


@dataclass
class Reference:
    """The reference on the grid and what the rest of ilcrun needs to know about it."""

    y_d: np.ndarray                  # (N, p, r + 1)
    kind: str
    ends_at_rest: bool               # every derivative at T (practically) zero
    period_samples: int | None = None  # periodic: samples per period (the quasi-static input repeats with it)
    source: dict | None = None       # file: {'path', 'resolved', 'sha256', 'bytes', 'derivatives'}


#: a file's samples past the horizon by more than this fraction of it are named (only [0, horizon] is used)
BEYOND_HORIZON = 1e-6


def unused_samples_note(source: dict | None) -> str | None:
    """One line when a file reference's samples run past the horizon: only t in [0, horizon] is used, the rest of
    the file is left out (a file of a longer recording, or a horizon shorter than intended); None otherwise."""
    if not source or "t_last" not in source:
        return None
    last, horizon = float(source["t_last"]), float(source["horizon"])
    if last <= horizon * (1.0 + BEYOND_HORIZON):
        return None
    return (f"reference.path = '{source['path']}': its samples run to t = {last:g} s, past the horizon "
            f"{horizon:g} s; only t in [0, {horizon:g}] s is used ({last / horizon:.3g} horizons in the file; set "
            "horizon to use more of it)")


def broadcast_rows(rows: list[list[float]], p: int, field: str) -> np.ndarray:
    a = np.asarray(rows, dtype=float)
    if a.shape[0] == 1:
        return np.repeat(a, p, axis=0)
    if a.shape[0] != p:
        raise ConfigError(f"{field} = {rows}: has {a.shape[0]} rows for p = {p} outputs (give one row for all or one "
                          "per output)")
    return a


def vector(values: list[float], p: int, field: str) -> np.ndarray:
    if len(values) == 1:
        return np.full(p, float(values[0]))
    if len(values) != p:
        raise ConfigError(f"{field} = {values}: needs {p} values (or one for all)")
    return np.asarray(values, dtype=float)


def periodic_point_to_point(t: np.ndarray, y0, yf, period: float, hold: float = 0.0, order: int = 2) -> np.ndarray:
    """Minimum-jerk out and back in every period (module docstring); shape (len(t), p, order + 1)."""
    t = np.asarray(t, dtype=float)
    y0 = np.atleast_1d(np.asarray(y0, dtype=float))
    yf = np.atleast_1d(np.asarray(yf, dtype=float))
    tau = np.mod(t, period)
    tau = np.where(period - tau <= 1e-12 * period, 0.0, tau)  # t = k P up to rounding: the start of a period
    move = period / 2.0 - hold
    out = min_jerk(tau, y0, yf, move, order=order)
    back = tau >= period / 2.0
    if back.any():
        out[back] = min_jerk(tau[back] - period / 2.0, yf, y0, move, order=order)
    return out


def periodic_sines(
    t: np.ndarray, y0, amplitude: np.ndarray, phase: np.ndarray, period: float, order: int = 2
) -> np.ndarray:
    """``y0 + sum_k a_k sin(2 pi k t / P + phi_k)`` and its exact derivatives; amplitude, phase (p, K)."""
    t = np.asarray(t, dtype=float)
    a = np.atleast_2d(np.asarray(amplitude, dtype=float))
    ph = np.atleast_2d(np.asarray(phase, dtype=float))
    y0 = np.broadcast_to(np.atleast_1d(np.asarray(y0, dtype=float)), (a.shape[0],))
    w = 2.0 * np.pi * np.arange(1, a.shape[1] + 1) / period               # (K,)
    out = np.empty((t.size, a.shape[0], order + 1))
    step = max(1, int(1e6 // a.size))  # in chunks of samples: the (n, p, K) terms stay at a few MB
    for s in range(0, t.size, step):
        arg = t[s:s + step, None, None] * w[None, None, :] + ph[None, :, :]   # (n, p, K)
        for i in range(order + 1):
            out[s:s + step, :, i] = np.sum(a[None] * w[None, None, :] ** i * np.sin(arg + i * np.pi / 2.0), axis=2)
    out[:, :, 0] += y0[None, :]
    return out


# ------------------------------------------------------------------------------------------------ files

def resolve_reference_path(spec: str, base_dir: Path) -> Path:
    """``reference.path`` relative to the config file's folder (absolute paths and ``~`` as usual)."""
    p = Path(spec).expanduser()
    return p if p.is_absolute() else Path(base_dir) / p


def _column_names(p: int, order: int) -> list[str]:
    return [_ORDER_NAMES[order]] if p == 1 else [f"{_ORDER_NAMES[order]}{i}" for i in range(p)]


def _read_csv(data: bytes, where: str, p: int, r: int) -> tuple[np.ndarray, list[np.ndarray | None]]:
    try:
        text = data.decode("utf-8-sig")  # a byte order mark (spreadsheet export) is not part of the header
    except UnicodeDecodeError:
        raise ConfigError(f"{where}: not a UTF-8 text file (a CSV with a header line t, y, ...)") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise ConfigError(f"{where}: empty file; a CSV needs a header line (t, y or y0 .. y{p - 1}, optional dy, ddy)")
    try:
        header = csv_text.cells(lines[0])
    except ValueError as exc:
        raise ConfigError(f"{where}: header line: {exc}") from None
    if header and all(csv_text.is_number(c) for c in header):
        raise ConfigError(f"{where}: no header line: the first line {lines[0].strip()[:60]!r} holds numbers; a "
                          f"reference CSV starts with a line naming its columns (t, y or y0 .. y{p - 1}, optional dy, "
                          "ddy)")
    if any(not c for c in header):
        raise ConfigError(f"{where}: header {header}: an empty column name (a trailing comma?)")
    if len(set(header)) != len(header):
        raise ConfigError(f"{where}: header {header}: a column name appears twice")
    rows = []
    for i, ln in enumerate(lines[1:], start=2):
        try:
            cells = csv_text.cells(ln)
        except ValueError as exc:
            raise ConfigError(f"{where}: data line {i - 1}: {exc}") from None
        if len(cells) != len(header):
            raise ConfigError(f"{where}: data line {i - 1} has {len(cells)} values, the header {len(header)} columns")
        bad = next((c for c in cells if not csv_text.is_number(c)), None)
        if bad is not None:
            raise ConfigError(f"{where}: data line {i - 1}: {bad.strip(csv_text.SPACES)!r} is not a number (ASCII "
                              "digits, '.', an "
                              "exponent)")
        rows.append([csv_text.number(c) for c in cells])
    arr = np.asarray(rows, dtype=float).reshape(len(rows), len(header))
    cols = {h: arr[:, j] for j, h in enumerate(header)}
    if "t" not in cols:
        raise ConfigError(f"{where}: no column 't' (header: {', '.join(header)})"
                          f"{csv_text.kind_hint(header, 'reference')}")
    if p == 1:
        for name in _ORDER_NAMES:
            if name in cols and f"{name}0" in cols:
                raise ConfigError(f"{where}: columns {name!r} and '{name}0' both given; for p = 1 they are the same "
                                  "output, give one of them")

    def take(order: int) -> np.ndarray | None:
        names = _column_names(p, order)
        if p == 1 and names[0] not in cols and f"{_ORDER_NAMES[order]}0" in cols:
            names = [f"{_ORDER_NAMES[order]}0"]
        have = [n for n in names if n in cols]
        if not have:
            return None
        if len(have) != len(names):
            raise ConfigError(
                f"{where}: columns {', '.join(have)} given but not {', '.join(n for n in names if n not in cols)} "
                f"(the output has p = {p} component{'s' if p > 1 else ''})"
            )
        return np.column_stack([cols[n] for n in names])

    allowed = ["t"] + [n for i in range(len(_ORDER_NAMES)) for n in _column_names(p, i)]
    if p == 1:
        allowed += [f"{n}0" for n in _ORDER_NAMES]
    base = _ORDER_NAMES[0]
    unknown = [h for h in header if h not in allowed
               and not (h.startswith(base) and h[len(base):].isdigit())]  # y<k> beyond p: the output-count message
    if unknown:
        names = ", ".join(["t"] + [n for i in range(r + 1) for n in _column_names(p, i)])
        raise ConfigError(f"{where}: unknown column {unknown[0]!r} in the header; the columns are {names}"
                          + (" (y0, dy0, ... also for y, dy, ...)" if p == 1 else "")
                          + csv_text.kind_hint(header, "reference"))
    y = take(0)
    extra = sorted(h for h in cols if h.startswith(base) and h[len(base):].isdigit() and int(h[len(base):]) >= p)
    if y is None or extra:
        found = sorted(h for h in cols if h == base or (h.startswith(base) and h[len(base):].isdigit()))
        raise ConfigError(f"{where}: output columns {found or 'none'}: the output has p = {p} component"
                          f"{'s' if p > 1 else ''}, expected {', '.join(_column_names(p, 0))}"
                          + (" (or y0)" if p == 1 else ""))
    return cols["t"], [y] + [take(i) for i in range(1, r + 1)]


def _check_npz_headers(data: bytes, where: str) -> None:
    """Every member's shape and dtype from its .npy header, before anything is decompressed in full: real numbers
    only, and at most MAX_REFERENCE_BYTES decompressed in all (a small compressed file may expand enormously)."""
    import io
    import zipfile

    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        raise ConfigError(f"{where}: not a readable NPZ file ({exc.__class__.__name__})") from None
    total = 0
    with zf:
        for info in zf.infolist():
            name = info.filename.removesuffix(".npy")
            total += info.file_size
            if total > MAX_REFERENCE_BYTES:
                raise ConfigError(f"{where}: the arrays expand to more than {MAX_REFERENCE_BYTES} bytes (at '{name}'); "
                                  f"at most {MAX_REFERENCE_BYTES} are read")
            try:
                with zf.open(info) as fh:
                    version = np.lib.format.read_magic(fh)
                    read = {(1, 0): np.lib.format.read_array_header_1_0,
                            (2, 0): np.lib.format.read_array_header_2_0}.get(version)
                    if read is None:
                        raise ValueError(f"npy format version {version}")
                    shape, _, dtype = read(fh)
            except (ValueError, OSError, EOFError, zipfile.BadZipFile, RuntimeError) as exc:
                raise ConfigError(f"{where}: array '{name}' is not a readable .npy member "
                                  f"({exc.__class__.__name__})") from None
            if dtype.kind not in "fiu":
                raise ConfigError(f"{where}: array '{name}' has dtype {dtype}; real numbers (float or int) only")
            if math.prod(shape) * dtype.itemsize > MAX_REFERENCE_BYTES:
                raise ConfigError(f"{where}: array '{name}' has shape {list(shape)} ({dtype}): more than "
                                  f"{MAX_REFERENCE_BYTES} bytes; at most {MAX_REFERENCE_BYTES} are read")


def _read_npz(data: bytes, where: str, p: int, r: int) -> tuple[np.ndarray, list[np.ndarray | None]]:
    import io
    import zipfile

    _check_npz_headers(data, where)
    try:
        z = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
        raise ConfigError(f"{where}: not a readable NPZ file ({exc.__class__.__name__})") from None
    with z:
        keys = set(z.files)
        if "t" not in keys:
            raise ConfigError(f"{where}: no array 't' (arrays: {', '.join(sorted(keys)) or 'none'})")
        try:
            t = np.asarray(z["t"], dtype=float)
            if "y_d" in keys:
                yd = np.asarray(z["y_d"], dtype=float)
                if yd.ndim == 2:
                    yd = yd[:, :, None]
                if yd.ndim != 3 or yd.shape[-1] < 1:
                    raise ConfigError(
                        f"{where}: y_d has shape {list(yd.shape)}; expected (N, p, k) with k = 1 .. {r + 1} "
                        "(y_d and its derivatives, as /reference/y_d of a result file)"
                    )
                if yd.shape[-1] > r + 1:
                    yd = yd[:, :, : r + 1]
                arrays = [yd[:, :, i] for i in range(yd.shape[-1])] + [None] * (r + 1 - yd.shape[-1])
            else:
                if "y" not in keys:
                    raise ConfigError(f"{where}: no array 'y_d' or 'y' (arrays: {', '.join(sorted(keys))})")
                arrays = []
                for i in range(r + 1):
                    name = _ORDER_NAMES[i]
                    a = np.asarray(z[name], dtype=float) if name in keys else None
                    arrays.append(a[:, None] if a is not None and a.ndim == 1 else a)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: an array is not numeric ({exc.__class__.__name__})") from None
    if t.ndim != 1:
        raise ConfigError(f"{where}: t has shape {list(t.shape)}; expected one dimension (N)")
    for i, a in enumerate(arrays):
        if a is None:
            continue
        if a.ndim != 2 or a.shape[0] != t.size:
            raise ConfigError(
                f"{where}: {_ORDER_NAMES[i]} has shape {list(a.shape)}; expected (N, p) = ({t.size}, {p})"
            )
        if a.shape[1] != p:
            raise ConfigError(f"{where}: {_ORDER_NAMES[i]} has {a.shape[1]} output column(s); the output has p = {p}")
    return t, arrays


def load_samples(path: Path, where: str, p: int, r: int) -> tuple[np.ndarray, list[np.ndarray | None], bytes]:
    """(t, [y, y', ..., y^(r)] with None for an order not given, the file's bytes) of a reference file.

    CSV: a header line, comma-separated numbers, ``#`` comment lines ignored; columns ``t`` and, for p = 1, ``y``
    (or ``y0``), optional ``dy``, ``ddy``; for p > 1 ``y0 .. y{p-1}``, ``dy0 ..``, ``ddy0 ..``. NPZ: arrays ``t`` (N)
    and either ``y_d`` (N, p, k), the layout of a result file's ``/reference/y_d`` (k = 1 .. r + 1 orders), or
    ``y``, optional ``dy``, ``ddy`` ((N) or (N, p))."""
    import stat

    try:
        st = path.stat()
    except FileNotFoundError:
        raise ConfigError(f"{where}: file not found ({path})") from None
    except OSError as exc:
        raise ConfigError(f"{where}: cannot read ({exc.__class__.__name__})") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"{where}: not a regular file ({path})")
    if st.st_size > MAX_REFERENCE_BYTES:
        raise ConfigError(f"{where}: the file has {st.st_size} bytes; at most {MAX_REFERENCE_BYTES} are read")
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".npz"):
        raise ConfigError(f"{where}: must be a .csv or .npz file (got '{path.suffix}')")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{where}: cannot read ({exc.__class__.__name__})") from None
    t, arrays = (_read_csv if suffix == ".csv" else _read_npz)(data, where, p, r)
    return t, arrays, data


def find_jump(x: np.ndarray, t: np.ndarray) -> int | None:
    """Index k of the first step x[k] -> x[k+1] that looks like a discontinuity (module docstring), or None."""
    x = np.asarray(x, dtype=float)
    if x.size < 3:
        return None
    d = np.diff(x)
    s = np.abs(d / np.diff(t))
    rng = float(np.ptp(x))
    if rng == 0.0:
        return None
    left = np.concatenate([[0.0], s[:-1]])
    right = np.concatenate([s[1:], [0.0]])
    bad = (np.abs(d) > JUMP_FRACTION * rng) & (s > JUMP_RATIO * np.maximum(left, right))
    idx = np.flatnonzero(bad)
    return int(idx[0]) if idx.size else None


def find_spike(x: np.ndarray, t: np.ndarray) -> int | None:
    """Index k of the first sample that is an outlier (module docstring): far from the line through its neighbours
    relative to the column's range and to the same deviation of the samples two steps away, or None."""
    x = np.asarray(x, dtype=float)
    if x.size < 3:
        return None
    rng = float(np.ptp(x))
    if rng == 0.0:
        return None
    w = (t[1:-1] - t[:-2]) / (t[2:] - t[:-2])
    e = np.abs(x[1:-1] - ((1.0 - w) * x[:-2] + w * x[2:]))        # deviation of samples 1 .. N-2
    pad = np.concatenate([[0.0, 0.0], e, [0.0, 0.0]])
    around = np.maximum(pad[:-4], pad[4:])
    same_side = (x[1:-1] - x[:-2]) * (x[1:-1] - x[2:]) > 0                # above (or below) both neighbours
    bad = same_side & (e > SPIKE_FRACTION * rng) & (e > SPIKE_RATIO * around)
    idx = np.flatnonzero(bad)
    return int(idx[0]) + 1 if idx.size else None


def _check_samples(t: np.ndarray, arrays: list, where: str, horizon: float, r: int, smoothing) -> None:
    if t.size < MIN_SAMPLES:
        raise ConfigError(f"{where}: too few samples: {t.size}; at least {MIN_SAMPLES}")
    for i, a in enumerate([t[:, None]] + [a for a in arrays if a is not None]):
        bad = np.argwhere(~np.isfinite(a))
        if bad.size:
            name = "t" if i == 0 else "a y column"
            raise ConfigError(
                f"{where}: sample {int(bad[0, 0])} (t = {t[bad[0, 0]]:g}): {name} is not finite (NaN or inf)"
            )
    dt = np.diff(t)
    if np.any(dt <= 0):
        k = int(np.flatnonzero(dt <= 0)[0])
        raise ConfigError(
            f"{where}: t is not strictly increasing: sample {k + 1} has t = {t[k + 1]:g} after t = {t[k]:g}"
        )
    tiny = dt <= MIN_SPACING * np.median(dt)
    if np.any(tiny):
        k = int(np.flatnonzero(tiny)[0])
        raise ConfigError(f"{where}: samples {k} and {k + 1} are {dt[k]:.3g} s apart (t = {t[k]:.17g}); at least "
                          f"{MIN_SPACING:g} of the median spacing {np.median(dt):.3g} s")
    tol = 1e-9 * max(1.0, horizon)
    step = float(np.median(dt))
    if t[-1] > MS_SUSPECT * horizon and t[-1] / 1000.0 >= horizon - tol:
        raise ConfigError(f"{where}: column t runs to {t[-1]:g} but the horizon is {horizon:g} s: a time column in "
                          "milliseconds? t is in seconds (divide it by 1000)")
    if step >= 0.5 and t[-1] >= 1000.0:
        raise ConfigError(f"{where}: column t: median step {step:g} s over {t[-1]:g} s (horizon {horizon:g} s): a time "
                          "column in milliseconds? t, horizon and dt are in seconds (an arm's reference is sampled "
                          "in ms, not s)")
    if t[0] > tol or t[-1] < horizon - tol:
        raise ConfigError(f"{where}: the samples cover t = [{t[0]:g}, {t[-1]:g}] s, not the horizon [0, {horizon:g}] s")
    given = [a is not None for a in arrays[1:]]
    if any(given) and not all(given):
        missing = [_ORDER_NAMES[i + 1] for i, g in enumerate(given) if not g]
        raise ConfigError(f"{where}: derivatives given up to order {given.index(False)} but not {', '.join(missing)}: "
                          f"give every derivative up to the relative degree r = {r}, or none (a smoothing spline "
                          "computes them)")
    if all(given) and smoothing != 0:
        raise ConfigError(f"{where}: reference.smoothing = {smoothing}: is only used when the file has no derivative "
                          "columns (this one has them)")


def _check_continuity(t: np.ndarray, arrays: list, where: str, r: int, smoothed: np.ndarray | None = None) -> None:
    """``smoothed``: the smoothing spline at the sample times; the kink check then runs on its divided differences
    (those of noisy raw samples are noise)."""
    given = arrays[1] is not None
    base = arrays[0] if smoothed is None else smoothed
    what = "y' (the divided differences of y)" if smoothed is None else \
        "y' (the divided differences of the smoothed y)"
    series = [(f"{_ORDER_NAMES[i]}", a) for i, a in enumerate(arrays)] if given else \
        [("y", arrays[0]), (what, np.diff(base, axis=0) / np.diff(t)[:, None])]
    for name, a in series:
        tt = t if a.shape[0] == t.size else 0.5 * (t[1:] + t[:-1])
        for c in range(a.shape[1]):
            k = find_jump(a[:, c], tt)
            if k is not None:
                comp = f" (output {c})" if a.shape[1] > 1 else ""
                raise ConfigError(f"{where}: {name}{comp} jumps from {a[k, c]:.6g} to {a[k + 1, c]:.6g} between t = "
                                  f"{tt[k]:g} and {tt[k + 1]:g} s: the reference must be continuous with continuous "
                                  f"derivatives up to the relative degree r = {r}")
    for i, a in enumerate(arrays if given else arrays[:1]):
        for c in range(a.shape[1]):
            k = find_spike(a[:, c], t)
            if k is not None:
                comp = f" (output {c})" if a.shape[1] > 1 else ""
                raise ConfigError(f"{where}: {_ORDER_NAMES[i]}{comp} = {a[k, c]:.6g} at t = {t[k]:g} s is an outlier: "
                                  f"far from its neighbours {a[k - 1, c]:.6g} and {a[k + 1, c]:.6g} (more than "
                                  f"{SPIKE_FRACTION:.0%} of the column's range); the reference must be continuous "
                                  f"with continuous derivatives up to the relative degree r = {r}")
    if given:
        for i in range(r):
            lo, hi = arrays[i], arrays[i + 1]
            integral = np.concatenate([np.zeros((1, lo.shape[1])),
                                       np.cumsum(0.5 * (hi[1:] + hi[:-1]) * np.diff(t)[:, None], axis=0)])
            dev = np.abs(lo - lo[0] - integral)
            allowed = CONSISTENCY * np.ptp(lo, axis=0) + 1e-9
            worst = np.argmax((dev / allowed).max(axis=1))
            c = int(np.argmax(dev[worst] / allowed))
            if dev[worst, c] > allowed[c]:
                raise ConfigError(f"{where}: {_ORDER_NAMES[i + 1]} is not the derivative of {_ORDER_NAMES[i]}: its "
                                  f"trapezoid integral departs from {_ORDER_NAMES[i]} by {dev[worst, c]:.3g} at t = "
                                  f"{t[worst]:g} s (more than {CONSISTENCY:.0%} of its range, {np.ptp(lo[:, c]):.3g})")


def resample(
    t: np.ndarray, arrays: list, grid: np.ndarray, r: int, smoothing: float | str = 0.0
) -> tuple[np.ndarray, str]:
    """(y_d on ``grid`` (N, p, r + 1), how the derivatives were obtained) from checked samples."""
    from scipy.interpolate import BPoly, make_smoothing_spline

    p = arrays[0].shape[1]
    out = np.empty((grid.size, p, r + 1))
    if arrays[1] is not None:
        for c in range(p):
            bp = BPoly.from_derivatives(t, np.stack([a[:, c] for a in arrays], axis=1))
            for i in range(r + 1):
                out[:, c, i] = bp(grid, nu=i) if i else bp(grid)
        return out, "given (quintic Hermite interpolation)"
    for c in range(p):
        spl = make_smoothing_spline(t, arrays[0][:, c], lam=None if smoothing == "gcv" else float(smoothing))
        for i in range(r + 1):
            out[:, c, i] = spl(grid, nu=i) if i else spl(grid)
    how = (
        "cubic smoothing spline, lam chosen by GCV"
        if smoothing == "gcv"
        else f"cubic smoothing spline, lam = {float(smoothing):g}"
    )
    return out, how


def file_reference(ref_path: str, smoothing: Any, grid: np.ndarray, p: int, r: int, base_dir: Path,
                   horizon: float) -> Reference:
    """A ``kind: file`` reference on the grid from the file ``ref_path`` (``reference.path``, relative to
    ``base_dir``) with ``smoothing`` (``reference.smoothing``: 0, a number lam > 0 or ``gcv``; module docstring)."""
    path = resolve_reference_path(ref_path, base_dir)
    where = f"reference.path = '{ref_path}'"
    if r > 3:
        raise ConfigError(f"{where}: relative degree r = {r}: a file reference supports r <= 3")
    t, arrays, data = load_samples(path, where, p, r)
    _check_samples(t, arrays, where, horizon, r, smoothing)
    if arrays[1] is None and r > 2:
        raise ConfigError(f"{where}: relative degree r = {r} needs the derivatives in the file (a cubic spline is C^2)")
    smoothed = arrays[1] is None and smoothing != 0
    if not smoothed:
        _check_continuity(t, arrays, where, r)
    try:
        with np.errstate(all="ignore"):
            # smoothed: the fit at the sample times too, for the kink check on the smoothed values
            both, how = resample(t, arrays, np.concatenate([grid, t]) if smoothed else grid, r, smoothing)
            y_d, at_samples = both[:grid.size], both[grid.size:, :, 0]
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
        detail = " ".join(str(exc).split())[:120] or exc.__class__.__name__
        fit = "the quintic Hermite interpolation" if arrays[1] is not None else \
            f"the smoothing spline (reference.smoothing = {smoothing})"
        raise ConfigError(f"{where}: {fit} failed on these {t.size} samples ({exc.__class__.__name__}: {detail}); "
                          "use reference.smoothing: 0 (interpolation) or a number lam > 0") from None
    if smoothed:
        _check_continuity(t, arrays, where, r, at_samples)
    if not np.all(np.isfinite(y_d)):
        raise ConfigError(f"{where}: the resampled reference is not finite (the smoothing spline failed)")
    source = {"path": ref_path, "resolved": str(path.resolve()), "sha256": hashlib.sha256(data).hexdigest(),
              "bytes": data, "derivatives": how, "samples": int(t.size), "t_first": float(t[0]),
              "t_last": float(t[-1]), "horizon": float(horizon)}
    return Reference(y_d=y_d, kind="file", ends_at_rest=at_rest(y_d, AT_REST_FILE), source=source)


#: ends at rest: every derivative at T at most this fraction of its largest magnitude (a file's samples are
#: measured or rounded: its spline's end slope is not exactly zero)
AT_REST = 1e-6
AT_REST_FILE = 1e-3


def at_rest(y_d: np.ndarray, rel: float = AT_REST) -> bool:
    """Every derivative at the last sample at most ``rel`` of its largest magnitude over the horizon (or 1e-12)."""
    if y_d.shape[-1] < 2:
        return True
    end = np.abs(y_d[-1, :, 1:])
    scale = np.max(np.abs(y_d[:, :, 1:]), axis=0)
    return bool(np.all(end <= rel * scale + 1e-12))
