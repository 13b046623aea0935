"""Numbers as a config writes them: plain YAML numbers or short arithmetic strings, evaluated safely.

A number field takes an int or float (never a boolean) or a string such as ``"pi/2"`` or ``"-0.5*pi"``. The string is
parsed with :func:`ast.parse` and evaluated by a whitelist walk of its syntax tree, never by ``eval``:

* literals: int and float constants, the names ``pi`` and ``e``;
* operators: unary ``+ -``, binary ``+ - * / **``.

Anything else (names, calls, attributes, comparisons, ...) is "not a number". An expression is at most
:data:`MAX_EXPR_CHARS` characters and its syntax tree at most :data:`MAX_EXPR_DEPTH` levels deep (checked without
recursion before it is evaluated). The field types :data:`Num` (a finite float), :data:`Int` and :data:`NumList` (one
number or a list) use these rules.
"""

from __future__ import annotations

import ast
import math
import operator
from typing import Annotated, Any, Callable

from pydantic import AfterValidator, BeforeValidator

MAX_EXPR_CHARS = 1000            # characters of one arithmetic expression ("pi/2")
MAX_EXPR_DEPTH = 200             # nesting of one expression's syntax tree (a 1,000-term sum is 1,000 deep)

_BINOPS = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
    ast.Pow: operator.pow,
}
_UNOPS: dict[type, Callable[[Any], Any]] = {ast.UAdd: operator.pos, ast.USub: operator.neg}
_NAMES = {"pi": math.pi, "e": math.e}


def _eval_node(node: ast.AST) -> float:
    if isinstance(node, ast.Expression):
        return _eval_node(node.body)
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) and not isinstance(node.value, bool):
        return float(node.value)
    if isinstance(node, ast.Name) and node.id in _NAMES:
        return _NAMES[node.id]
    if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
        return _BINOPS[type(node.op)](_eval_node(node.left), _eval_node(node.right))
    if isinstance(node, ast.UnaryOp) and type(node.op) in _UNOPS:
        return _UNOPS[type(node.op)](_eval_node(node.operand))
    raise ValueError("not a number")


def _expr_depth_ok(tree: ast.AST) -> bool:
    """The syntax tree is at most MAX_EXPR_DEPTH deep (checked without recursion)."""
    stack = [(tree, 1)]
    while stack:
        node, d = stack.pop()
        if d > MAX_EXPR_DEPTH:
            return False
        stack.extend((c, d + 1) for c in ast.iter_child_nodes(node))
    return True


def parse_number(value: Any) -> Any:
    """Turn ``"pi/2"``-style strings into floats; leave everything else to pydantic (booleans are not numbers).
    Expressions are at most :data:`MAX_EXPR_CHARS` characters and :data:`MAX_EXPR_DEPTH` levels deep."""
    if isinstance(value, bool):
        raise ValueError(f"must be a number, not {str(value).lower()}")
    if isinstance(value, str):
        if len(value) > MAX_EXPR_CHARS:
            raise ValueError(f"an arithmetic expression of {len(value)} characters; at most {MAX_EXPR_CHARS}")
        try:
            tree = ast.parse(value.strip(), mode="eval")
        except (SyntaxError, ValueError, MemoryError, RecursionError):
            raise ValueError(f"not a number or an arithmetic expression of numbers and pi: {value!r}") from None
        if not _expr_depth_ok(tree):
            raise ValueError(f"an arithmetic expression nested more than {MAX_EXPR_DEPTH} levels deep "
                             f"(e.g. more than {MAX_EXPR_DEPTH} terms in one sum); simplify it")
        try:
            out = _eval_node(tree)
        except (ValueError, ZeroDivisionError, OverflowError, TypeError, RecursionError):
            raise ValueError(f"not a number or an arithmetic expression of numbers and pi: {value!r}") from None
        return out
    return value


def finite(v: float) -> float:
    """``v`` itself, or ValueError when it is not finite."""
    if not math.isfinite(v):
        raise ValueError("must be a finite number")
    return v


Num = Annotated[float, BeforeValidator(parse_number), AfterValidator(finite)]


def _not_bool(value: Any) -> Any:
    if isinstance(value, bool):
        raise ValueError(f"must be an integer, not {str(value).lower()}")
    return value


Int = Annotated[int, BeforeValidator(_not_bool)]


def integral(value: Any) -> int | None:
    """``value`` as the int field ``Int`` would take it (2, 2.0, "2"), or None."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value
    if isinstance(value, str):
        try:
            value = float(value.strip())
        except ValueError:
            return None
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        return int(value)
    return None


def num_list(value: Any) -> Any:
    """One number (or number string) as a list of one; anything else as it is."""
    if isinstance(value, (int, float, str)) and not isinstance(value, bool):
        return [value]
    return value


NumList = Annotated[list[Num], BeforeValidator(num_list)]
