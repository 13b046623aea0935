"""Controller gains and weights as a config writes them -> matrices.

A gain (an entry ``Ups_i`` of ``controller.feedback.upsilon`` / ``controller.feedforward.upsilon``, or a weight
``Q``, ``S``, ``R`` of ``controller.learning``) is written for m inputs as

* a scalar ``g``: the matrix ``g I`` (m x m);
* a list of m numbers ``[g_1 .. g_m]``: the diagonal matrix ``diag(g_1 .. g_m)``;
* an m x m matrix (a list of m rows of m numbers).

Every number may be a ``"pi/2"``-style string (:func:`ilcrun.config.numbers.parse_number`); booleans, nulls and
mappings are not numbers; every entry must be finite. The schema keeps these fields as written (they are stored so
in ``/config_resolved``) because their shape depends on m and the relative degree r, known only once the arm's model
and output map are built; :func:`controller_gains` turns them into the (r+1, m, m) arrays the law
(:class:`ilcrun.law.mixed.MixedILCLaw`) takes, with one ConfigError line naming the field when they do not fit.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from ilcrun.config.numbers import parse_number
from ilcrun.errors import ConfigError

if TYPE_CHECKING:
    import numpy as np

    from ilcrun.config.sections import ControllerConfig


def gain_numbers(g: Any) -> Any:
    """Nested lists of numbers, 'pi/2'-style strings evaluated as in the config (bool and None are not numbers)."""
    if isinstance(g, (list, tuple)):
        return [gain_numbers(x) for x in g]
    if g is None or isinstance(g, (bool, dict)):
        raise TypeError("not a number")
    return parse_number(g)


def gain_matrix(g: Any, m: int, field: str) -> np.ndarray:
    """One gain or weight ``g`` (a scalar, m diagonal entries, or m x m) as an m x m matrix, else one ConfigError line
    naming ``field``."""
    import numpy as np

    try:
        a = np.asarray(gain_numbers(g), dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{field} = {g!r}: must be a number, a list of {m} numbers or an {m} x {m} matrix") from None
    if a.ndim == 0:
        out = a * np.eye(m)
    elif a.shape == (m,):
        out = np.diag(a)
    elif a.shape == (m, m):
        out = a
    else:
        raise ConfigError(f"{field} = {g!r}: shape {list(a.shape)} is not scalar, ({m},) or ({m}, {m})")
    if not np.all(np.isfinite(out)):
        raise ConfigError(f"{field} = {g!r}: must be finite")
    return out


def gain_matrices(upsilon: list, m: int, r: int, field: str, arimoto: bool = False,
                  invertible: bool = True) -> np.ndarray:
    """Parse [Ups_0 .. Ups_r] (each scalar, m diagonal entries, or m x m) into an (r+1, m, m) array.

    With ``arimoto``, ``upsilon`` is [Kp, Kd]; the entries above the first derivative are zero. ``invertible``: Ups_r
    must be invertible (the gains (6) use Ups_r^-1; the rules of :mod:`ilcrun.rules.base` do not).
    """
    import numpy as np

    need = 2 if arimoto else r + 1
    if len(upsilon) != need:
        what = "the arimoto rule needs [Kp, Kd]" if arimoto else f"needs r + 1 = {r + 1} gains [Ups_0, ..., Ups_{r}]"
        raise ConfigError(f"{field} = {upsilon}: {what}")
    out = np.zeros((r + 1, m, m))
    for i, g in enumerate(upsilon):
        out[i] = gain_matrix(g, m, f"{field}.{i}")
    if not arimoto and invertible and abs(np.linalg.det(out[r])) < 1e-12:
        raise ConfigError(f"{field}.{r} = {upsilon[r]!r}: Ups_r must be invertible (the gains (6) use Ups_r^-1)")
    return out


def controller_gains(ctrl: ControllerConfig, m: int, r: int) -> tuple[np.ndarray, np.ndarray]:
    """``(Ups_fb, Ups_ff)`` of a controller section for m inputs and relative degree r, each (r+1, m, m): the
    feedback term's weights, then the feedforward term's (``[Kp, Kd]`` padded with zeros for the arimoto rule; Ups_r
    need not be invertible for the optimisation-based rules)."""
    fb, ff = ctrl.feedback, ctrl.feedforward
    ups_fb = gain_matrices(fb.upsilon, m, r, "controller.feedback.upsilon")
    ups_ff = gain_matrices(ff.upsilon, m, r, "controller.feedforward.upsilon", arimoto=ff.rule == "arimoto",
                           invertible=ff.rule == "paper")
    return ups_fb, ups_ff
