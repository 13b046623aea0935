"""The reference section: the union of its three kinds, chosen by ``kind``.

* ``min_jerk`` (:class:`ReferenceConfig`, the default): a minimum-jerk move from y0 to yf in tf seconds, then held;
* ``periodic`` (:class:`PeriodicReference`): point-to-point moves or a sum of sines repeated over the horizon;
* ``file`` (:class:`FileReference`): samples of t and y_d read from a CSV or NPZ file.

The union (:data:`AnyReference`) is a pydantic discriminated union whose member tags (``[periodic]``, ...) would show
in error locations; :func:`without_reference_tags` removes them so that messages name the field as written
(``reference.period``), and :func:`reference_member` tells which member an error was found in (for 'did you mean').
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any, Literal, Union

from pydantic import BaseModel, BeforeValidator, ConfigDict, Discriminator, Field, Tag, ValidationError, field_validator

from ilcrun.config.numbers import Int, Num, NumList, num_list
from ilcrun.config.sections import Strict

if TYPE_CHECKING:
    from pydantic_core import InitErrorDetails


class ReferenceConfig(Strict):
    """Minimum-jerk reference from y0 to yf in tf seconds, then held (``kind: min_jerk``, the default)."""

    kind: Literal["min_jerk"] = "min_jerk"
    y0: NumList = Field(default=[0.0], description="Initial output value(s) [rad].")
    yf: NumList = Field(description="Final output value(s) [rad].")
    tf: Num = Field(gt=0, description="Duration of the minimum-jerk motion [s]; the reference is held at yf after it.")


def _rows(value: Any) -> Any:
    """A flat list of numbers (one row for every output) or a list of per-output rows."""
    value = num_list(value)
    if isinstance(value, list) and value and not any(isinstance(x, list) for x in value):
        return [value]
    return value


Rows = Annotated[list[NumList], BeforeValidator(_rows)]


class PeriodicReference(Strict):
    """A periodic reference repeated ``repetitions`` times over the whole horizon (``kind: periodic``).

    * ``shape: point_to_point``: each period is a minimum-jerk move from y0 to yf, a rest of ``hold`` s at yf, the
      move back and a rest of ``hold`` s at y0 (each move lasts period / 2 - hold); it starts and ends at rest;
    * ``shape: sines``: ``y_d(t) = y0 + sum_k a_k sin(2 pi k t / period + phi_k)``, harmonics k = 1 .. K.

    The horizon is ``repetitions x period``: omit ``horizon`` to have it derived, or give exactly that value.
    """

    kind: Literal["periodic"]
    shape: Literal["point_to_point", "sines"] = Field(
        default="point_to_point", description="'point_to_point': minimum-jerk out and back in every period; 'sines': "
        "a sum of harmonics of 1/period.")
    period: Num = Field(gt=0, description="Period P [s]; dt must divide it.")
    repetitions: Int = Field(ge=1, le=100000, description="Number of periods R; the horizon is R x P.")
    y0: NumList = Field(default=[0.0], description="point_to_point: start and end of every period; sines: the offset "
                        "(mean) [rad].")
    yf: NumList | None = Field(default=None, description="point_to_point: the far point of every period [rad].")
    hold: Num = Field(default=0.0, ge=0, description="point_to_point: rest at yf and at y0 in every period [s]; "
                      "2 hold < period.")
    amplitude: Rows | None = Field(default=None, description="sines: amplitudes a_k [rad] of harmonics k = 1 .. K, one "
                                   "list for every output or one list per output.")
    phase: Rows | None = Field(default=None, description="sines: phases phi_k [rad], shaped like amplitude [0].")

    # field validators (they run on defaults too), so that an error names its field: reference.hold, not reference
    @field_validator("yf")
    @classmethod
    def _yf(cls, v, info):
        shape = info.data.get("shape")
        if shape == "point_to_point" and v is None:
            raise ValueError("shape point_to_point needs yf (the far point of every period)")
        if shape == "sines" and v is not None:
            raise ValueError("only used with shape: point_to_point (this reference has shape: sines)")
        return v

    @field_validator("hold")
    @classmethod
    def _hold(cls, v, info):
        shape, period = info.data.get("shape"), info.data.get("period")
        if shape == "sines" and v != 0:
            raise ValueError("only used with shape: point_to_point (this reference has shape: sines)")
        if period is not None and not 2 * v < period:
            raise ValueError(f"two rests must leave time for the moves: 2 hold < period = {period:g} s")
        return v

    @field_validator("amplitude")
    @classmethod
    def _amplitude(cls, v, info):
        shape = info.data.get("shape")
        if shape == "point_to_point" and v is not None:
            raise ValueError("only used with shape: sines (this reference has shape: point_to_point)")
        if shape == "sines":
            if v is None:
                raise ValueError("shape sines needs amplitude (a_k of harmonics k = 1 .. K)")
            if len({len(r) for r in v}) != 1 or not v[0]:
                raise ValueError("every row needs the same number K >= 1 of harmonics")
        return v

    @field_validator("phase")
    @classmethod
    def _phase(cls, v, info):
        shape, amp = info.data.get("shape"), info.data.get("amplitude")
        if shape == "point_to_point" and v is not None:
            raise ValueError("only used with shape: sines (this reference has shape: point_to_point)")
        if v is not None and amp and {len(r) for r in v} != {len(amp[0])}:
            raise ValueError(f"needs {len(amp[0])} value(s) per row, like amplitude")
        return v


class FileReference(Strict):
    """A reference read from a CSV or NPZ file of t and y_d, resampled onto the experiment's grid (``kind: file``).

    The layout, the smoothing spline and the checks are in :mod:`ilcrun.reference`."""

    kind: Literal["file"]
    path: str = Field(description="CSV (header t, y or y0 .. y{p-1}, optional dy.., ddy..) or NPZ (t and y_d of shape "
                      "(N, p, k), or y, dy, ddy) file, relative to the config file's folder (or absolute).")
    smoothing: Literal["gcv"] | Num = Field(
        default=0.0, description="Without derivative columns: the smoothing parameter lam >= 0 of scipy's "
        "make_smoothing_spline (0: the interpolating cubic spline, for exact samples; 'gcv': lam chosen by generalised "
        "cross-validation, for noisy samples).")

    @field_validator("smoothing")
    @classmethod
    def _lam(cls, v: Any) -> Any:
        if v != "gcv" and v < 0:
            raise ValueError(f"must be >= 0 or 'gcv', got {v:g}")
        return v


def _reference_kind(value: Any) -> str:
    """The member of the reference union: by ``kind`` (default min_jerk), of a mapping or of a validated model."""
    if isinstance(value, BaseModel):
        return str(getattr(value, "kind", "invalid"))
    if isinstance(value, dict):
        kind = value.get("kind", "min_jerk")
        return kind if kind in ("min_jerk", "periodic", "file") else "invalid"
    return "min_jerk"  # not a mapping: the min_jerk model says so


class _InvalidReference(BaseModel):
    model_config = ConfigDict(extra="ignore")
    kind: Literal["min_jerk", "periodic", "file"]


#: id of a ValidationError returned by without_reference_tags -> the union member its first error is in (the 64 newest)
_KIND_OF: dict[int, type] = {}

_REFERENCE_TAGS = {"[min_jerk]": ReferenceConfig, "[periodic]": PeriodicReference, "[file]": FileReference,
                   "[invalid]": _InvalidReference}


def without_reference_tags(err: ValidationError) -> ValidationError:
    """The same errors with the reference union's member tags left out of every location (``reference.period``, not
    ``reference.[periodic].period``), so that messages, --set and sweep axes name the field as written."""
    errs = err.errors()
    if not any(x in _REFERENCE_TAGS for e in errs for x in e["loc"]):
        return err
    details: list[InitErrorDetails] = []
    for e in errs:
        d: InitErrorDetails = {"type": e["type"], "loc": tuple(x for x in e["loc"] if x not in _REFERENCE_TAGS),
                               "input": e.get("input")}
        if "ctx" in e:
            d["ctx"] = e["ctx"]
        details.append(d)
    try:
        clean = ValidationError.from_exception_data(err.title, details)
    except Exception:  # noqa: BLE001 - an error type that cannot be rebuilt: keep the original
        return err
    tags = [x for x in errs[0]["loc"] if x in _REFERENCE_TAGS]
    if tags:  # which member the first error is in (its field names for 'did you mean')
        _KIND_OF[id(clean)] = _REFERENCE_TAGS[tags[0]]
    if len(_KIND_OF) > 64:
        _KIND_OF.pop(next(iter(_KIND_OF)))
    return clean


AnyReference = Annotated[
    Union[Annotated[ReferenceConfig, Tag("[min_jerk]")], Annotated[PeriodicReference, Tag("[periodic]")],
          Annotated[FileReference, Tag("[file]")], Annotated[_InvalidReference, Tag("[invalid]")]],
    Discriminator(lambda v: f"[{_reference_kind(v)}]"),
]


def reference_member(err: ValidationError) -> type | None:
    """The member of the reference union the first error of ``err`` (as returned by :func:`without_reference_tags`)
    was found in, or None."""
    return _KIND_OF.get(id(err))

