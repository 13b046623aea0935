"""The one CSV text format of ilcrun's files (references, measured trials, feedforwards): how a line splits into
cells, what a number is, how a header is written, and which kind of file a header belongs to.

* Lines split as RFC 4180 CSV (:mod:`csv`): a cell in double quotes may hold commas (a joint name ``"a,b"``); ASCII
  spaces and tabs around cells are dropped (a no-break or other Unicode space is part of the cell, so a number with
  one is refused); ``#`` lines and blank lines are comments.
* A number is plain ASCII decimal text: ``[+-]`` digits, an optional ``.`` and fraction, an optional exponent
  (``1.5e-3``), or ``nan`` / ``inf`` (refused later as not finite). Python's ``float`` also reads ``1_0`` as 10 and
  Arabic-Indic digits as numbers; those are refused here, the same way in every reader.
* The kind of a file by its header (:func:`csv_kind`): a measured trial has ``q_<joint>`` columns, a feedforward only
  ``t`` and ``u_ff_<joint>``, a reference ``y``/``y0``.
"""

from __future__ import annotations

import csv
import io
import re
from typing import Sequence

_NUMBER = re.compile(r"[+-]?(([0-9]+(\.[0-9]*)?|\.[0-9]+)([eE][+-]?[0-9]+)?|nan|inf|infinity)", re.IGNORECASE)
#: the spaces dropped around a cell: ASCII ones only (str.strip() also drops a no-break space U+00A0 and the other
#: Unicode spaces, which then passed inside a number cell as if they were not there)
SPACES = " \t\r\n\f\v"


def is_number(cell: str) -> bool:
    """``cell`` (spaces around it allowed) is a number of the format (module docstring)."""
    return _NUMBER.fullmatch(cell.strip(SPACES)) is not None


def number(cell: str) -> float:
    """The number in ``cell``; ``ValueError`` when it is not one of the format (``1_0``, ``١``, ``0x1``, ``1,0``)."""
    s = cell.strip(SPACES)
    if _NUMBER.fullmatch(s) is None:
        raise ValueError(f"{s[:40]!r} is not a number")
    return float(s)


def cells(line: str) -> list[str]:
    """The cells of one CSV line (quotes as RFC 4180, spaces around cells dropped); ``ValueError`` on a broken quote."""
    try:
        rows = list(csv.reader([line], skipinitialspace=True, strict=True))
    except csv.Error as exc:
        raise ValueError(f"not a CSV line ({exc})") from None
    return [c.strip(SPACES) for c in rows[0]] if rows else []


def header_line(names: Sequence[str]) -> str:
    """A header line naming ``names``: a name with a comma or a quote is quoted (RFC 4180), so that :func:`cells`
    reads back exactly ``names``."""
    buf = io.StringIO()
    csv.writer(buf, lineterminator="", quoting=csv.QUOTE_MINIMAL).writerow(list(names))
    return buf.getvalue()


def csv_kind(header: Sequence[str]) -> str | None:
    """Which kind of ilcrun CSV a header belongs to: ``"measured trial"``, ``"feedforward"``, ``"reference"`` or
    None."""
    h = list(header)
    if any(c.startswith(("q_", "dq_")) for c in h):
        return "measured trial"
    if h and all(c == "t" or c.startswith("u_ff_") for c in h) and any(c.startswith("u_ff_") for c in h):
        return "feedforward"
    if any(c in ("y", "y0", "dy", "ddy") for c in h):
        return "reference"
    return None


def kind_hint(header: Sequence[str], expected: str) -> str:
    """`` (this is a <kind> CSV, ...)`` when the header is another kind than ``expected``, else ''."""
    kind = csv_kind(header)
    if kind is None or kind == expected:
        return ""
    made_by = {"measured trial": "written by `ilcrun export` or the arm's logger; read by `ilcrun learn`",
               "feedforward": "written by `ilcrun learn`", "reference": "read by reference.path"}[kind]
    return f" (its header is the one of a {kind} CSV, {made_by}; a {expected} CSV was expected here)"
