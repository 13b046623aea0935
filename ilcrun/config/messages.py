"""One line for a pydantic ValidationError: ``SOURCE: FIELD.PATH = VALUE: what is allowed``.

Only the first error is reported (``(+N more)`` counts the others). Special forms:

* an unknown key: ``SOURCE: PATH: unknown key; did you mean 'X'? (allowed here: ...)`` (the names of the mapping);
* a missing field: ``SOURCE: PATH: required field is missing``;
* a value that fits no member of a union: ``SOURCE: PATH = VALUE: fits none of the allowed forms: A; or B``.

Values longer than 80 characters are cut to 77 and ``...``; pydantic's ``Value error, `` prefix is dropped.
"""

from __future__ import annotations

import difflib
import json
from typing import Any

from pydantic import BaseModel, ValidationError

from ilcrun.config.references import reference_member
from ilcrun.config.schema import ExperimentConfig


def _fmt_value(v: Any) -> str:
    s = json.dumps(v, default=str) if not isinstance(v, str) else repr(v)
    return s if len(s) <= 80 else s[:77] + "..."


def field_names(model: type[BaseModel], loc: tuple, reference: type | None = None) -> list[str]:
    """Valid field names at the parent of ``loc`` (for 'did you mean'); ``reference``: the member of the reference
    union the error is in."""
    cur: Any = model
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        if not (isinstance(cur, type) and issubclass(cur, BaseModel)) or part not in cur.model_fields:
            return []
        ann = cur.model_fields[part].annotation
        cur = (
            reference
            if (cur is ExperimentConfig and part == "reference" and reference is not None)
            else _unwrap_model(ann)
        )
    if isinstance(cur, type) and issubclass(cur, BaseModel):
        return list(cur.model_fields)
    return []


def field_info(model: type[BaseModel], loc: tuple, reference: type | None = None) -> Any:
    """The schema's FieldInfo of the field at ``loc`` (None when the path leaves the models)."""
    cur: Any = model
    for i, part in enumerate(loc):
        if isinstance(part, int):
            continue
        if not (isinstance(cur, type) and issubclass(cur, BaseModel)) or part not in cur.model_fields:
            return None
        info = cur.model_fields[part]
        if i == len(loc) - 1:
            return info
        cur = (reference if (cur is ExperimentConfig and part == "reference" and reference is not None)
               else _unwrap_model(info.annotation))
    return None


def _unwrap_model(ann: Any) -> Any:
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return ann
    for a in getattr(ann, "__args__", ()) or ():
        m = _unwrap_model(a)
        if m is not None:
            return m
    return None


def _is_tag(x: Any) -> bool:
    """A pydantic schema tag in an error location (validator wrapper or union member), not a field name."""
    return isinstance(x, str) and (x.startswith("function-") or "[" in x)


def _union_error(errors: list, source: str) -> str | None:
    """A value that fits no member of a union (e.g. u0: 'quasi_static' or numbers): one line listing the members."""
    e = errors[0]
    cut = next((i for i, x in enumerate(e["loc"]) if _is_tag(x) and not x.startswith("function-")), None)
    if cut is None:
        return None
    prefix = e["loc"][:cut]
    group = [x for x in errors if tuple(x["loc"][:cut]) == tuple(prefix) and len(x["loc"]) > cut]
    if len({x["loc"][cut] for x in group}) < 2:
        return None
    value = next((x.get("input") for x in group if len(x["loc"]) == cut + 1), e.get("input"))
    alts = []
    for x in group:
        sub = ".".join(str(y) for y in x["loc"][cut + 1:] if not _is_tag(y))
        msg = x["msg"].removeprefix("Value error, ")
        alt = f"{msg} (at {sub})" if sub else msg
        if alt not in alts:
            alts.append(alt)
    path = ".".join(str(x) for x in prefix)
    return f"{source}: {path} = {_fmt_value(value)}: fits none of the allowed forms: " + "; or ".join(alts)


def format_validation_error(err: ValidationError, source: str, model: type[BaseModel] = ExperimentConfig) -> str:
    """One line for the first error of a pydantic ValidationError."""
    e = err.errors()[0]
    if e["type"] != "extra_forbidden":
        union = _union_error(err.errors(), source)
        if union is not None:
            return union
    loc = tuple(x for x in e["loc"] if not (isinstance(x, str) and x.startswith("function-")))
    path = ".".join(str(x) for x in loc) or "(top level)"
    msg = e["msg"]
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
    if e["type"] == "extra_forbidden":
        names = field_names(model, loc, reference_member(err))
        close = difflib.get_close_matches(str(loc[-1]), names, n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        allowed = ", ".join(names)
        return f"{source}: {path}: unknown key{hint} (allowed here: {allowed})"
    if e["type"] == "missing":
        return f"{source}: {path}: required field is missing"
    if e["type"] == "bool_type":  # StrictBool: a quoted 'yes' or 'no' is a string, not a boolean
        msg = "must be true or false (a YAML boolean, unquoted)"
    if e["type"] in ("too_short", "too_long"):  # pydantic's "List should have at least 3 items after validation"
        ctx = e.get("ctx") or {}
        lo, hi, got = ctx.get("min_length"), ctx.get("max_length"), ctx.get("actual_length")
        info = field_info(model, loc, reference_member(err))
        for m in (info.metadata if info is not None else ()):
            lo = lo if lo is not None else getattr(m, "min_length", None)
            hi = hi if hi is not None else getattr(m, "max_length", None)
        want = (f"exactly {lo}" if lo is not None and lo == hi else f"at least {lo}" if e["type"] == "too_short"
                and lo is not None else f"at most {hi}" if hi is not None else "another number of")
        desc = (info.description or "") if info is not None else ""
        msg = f"needs {want} values, {got if got is not None else 'another number'} given" + (
            f" ({desc.rstrip('.')})" if desc else "")
    more = f" (+{len(err.errors()) - 1} more)" if len(err.errors()) > 1 else ""
    if loc:
        return f"{source}: {path} = {_fmt_value(e.get('input'))}: {msg}{more}"
    return f"{source}: {msg}{more}"

