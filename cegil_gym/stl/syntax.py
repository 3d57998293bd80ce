"""STL/PSTL formula trees: immutable typed nodes and the text they print as.

A formula is a tree of frozen dataclasses, so two formulas compare with ``==`` and can be
dictionary keys. ``str(formula)`` prints text that :func:`cegil_gym.stl.parse` reads back to
an equal tree; it parenthesises only where precedence requires, except that the argument of
a unary operator is parenthesised unless it is itself unary (``always(y <= 15)``).

Names: an arithmetic :class:`Var` is a signal or a parameter, decided at evaluation time (a
name bound in ``params`` is a parameter, any other is a signal). A name used as an interval
bound is always a parameter. A parameter may be a threshold (``y <= s_ov``) or the
coefficient of a linear term (``d_rel - t_gap * v_ego >= d_default``); :func:`nonlinear_terms`
finds where a formula leaves that PSTL fragment.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Collection, Iterator, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

from cegil_gym.errors import SpecificationError

if TYPE_CHECKING:
    pass

#: Words the parser reserves; none of them can name a signal or a parameter.
KEYWORDS = frozenset(
    {"always", "G", "eventually", "F", "until", "U", "not", "and", "or", "implies", "abs", "inf"}
)

#: An interval bound in seconds: a number or a parameter name.
Bound = float | str


def check_name(name: str) -> str:
    """Return ``name`` if it can be printed and parsed back as a name.

    :param name: a signal or parameter name.
    :raises SpecificationError: not a name, or a reserved word.
    """
    if not (isinstance(name, str) and name.isascii() and name.isidentifier()):
        raise SpecificationError(
            f"{name!r} is not a valid name (letters, digits, '_', not first digit)"
        )
    if name in KEYWORDS:
        raise SpecificationError(f"{name!r} is a reserved word and cannot be a name")
    return name


def format_number(value: float) -> str:
    """Shortest text that parses back to exactly ``value`` (``15`` rather than ``15.0``)."""
    if value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    return repr(value)


def _format_bound(bound: Bound) -> str:
    return bound if isinstance(bound, str) else format_number(bound)


def _check_bound(bound: Bound) -> Bound:
    if isinstance(bound, str):
        return check_name(bound)
    value = float(bound)
    if not value >= 0.0:
        raise SpecificationError(f"interval bounds must be non-negative, got {value}")
    return value


# --------------------------------------------------------------------------------------------
# Arithmetic expressions


class Expr:
    """Base of arithmetic expressions over signals, parameters and constants."""

    precedence = 4

    def __str__(self) -> str:
        return self._text()

    def _text(self) -> str:
        raise NotImplementedError

    def _wrapped(self, min_precedence: int) -> str:
        text = self._text()
        return f"({text})" if self.precedence < min_precedence else text


@dataclass(frozen=True)
class Const(Expr):
    """A finite number."""

    value: float

    def __post_init__(self) -> None:
        value = float(self.value)
        if not math.isfinite(value):
            raise SpecificationError(f"constants must be finite, got {value}")
        object.__setattr__(self, "value", value)

    def _text(self) -> str:
        return format_number(self.value)


@dataclass(frozen=True)
class Var(Expr):
    """A signal or a parameter, by name (see the module docstring for which)."""

    name: str

    def __post_init__(self) -> None:
        check_name(self.name)

    def _text(self) -> str:
        return self.name


@dataclass(frozen=True)
class Neg(Expr):
    """Arithmetic negation ``-arg``."""

    arg: Expr
    precedence = 3

    def _text(self) -> str:
        # A bare ``-3`` parses as the constant -3, so the negation of a constant keeps parens.
        if isinstance(self.arg, Const):
            return f"-({self.arg._text()})"
        return "-" + self.arg._wrapped(self.precedence)


@dataclass(frozen=True)
class Abs(Expr):
    """Absolute value ``abs(arg)``."""

    arg: Expr

    def _text(self) -> str:
        return f"abs({self.arg._text()})"


_ARITHMETIC_PRECEDENCE = {"+": 1, "-": 1, "*": 2}


@dataclass(frozen=True)
class BinOp(Expr):
    """``left op right`` with ``op`` one of ``+ - *`` (left associative, ``*`` binds tighter)."""

    op: str
    left: Expr
    right: Expr

    def __post_init__(self) -> None:
        if self.op not in _ARITHMETIC_PRECEDENCE:
            raise SpecificationError(f"unknown arithmetic operator {self.op!r}")

    @property
    def precedence(self) -> int:  # type: ignore[override]
        return _ARITHMETIC_PRECEDENCE[self.op]

    def _text(self) -> str:
        p = self.precedence
        return f"{self.left._wrapped(p)} {self.op} {self.right._wrapped(p + 1)}"


# --------------------------------------------------------------------------------------------
# Formulas

# Binding strength, loosest first. Unary operators (not, always, eventually) share one level.
IMPLIES, OR, AND, UNTIL, UNARY, ATOM = range(1, 7)


@dataclass(frozen=True)
class Interval:
    """A closed time interval ``[lo, hi]`` in seconds; ``hi=None`` means ``[lo, inf)``.

    :param lo: lower bound, a number >= 0 or a parameter name.
    :param hi: upper bound, a number >= lo, a parameter name, or None for infinity.
    """

    lo: Bound = 0.0
    hi: Bound | None = None

    def __post_init__(self) -> None:
        hi = None if self.hi is None or self.hi == math.inf else _check_bound(self.hi)
        lo = _check_bound(self.lo)
        if lo == math.inf:
            raise SpecificationError("the lower bound of an interval must be finite")
        if isinstance(lo, float) and isinstance(hi, float) and hi < lo:
            raise SpecificationError(f"empty interval [{format_number(lo)}, {format_number(hi)}]")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @property
    def is_default(self) -> bool:
        """True for ``[0, inf)``, which prints as no interval at all."""
        return self.lo == 0.0 and self.hi is None

    def __str__(self) -> str:
        if self.is_default:
            return ""
        if self.hi is None:
            return f"[{_format_bound(self.lo)}, inf)"
        return f"[{_format_bound(self.lo)}, {_format_bound(self.hi)}]"


class Formula:
    """Base of STL/PSTL formulas; see :mod:`cegil_gym.stl.semantics` for the semantics."""

    precedence = ATOM

    def __str__(self) -> str:
        return self._text()

    def _text(self) -> str:
        raise NotImplementedError

    def _wrapped(self, min_precedence: int) -> str:
        text = self._text()
        return f"({text})" if self.precedence < min_precedence else text

    @property
    def names(self) -> frozenset[str]:
        """Every name in the formula: signals, parameters and interval-bound parameters."""
        return frozenset(_names(self))

    @property
    def interval_names(self) -> frozenset[str]:
        """Names used as interval bounds (these are always parameters)."""
        return frozenset(_names(self, intervals_only=True))

    def substitute(self, values: Mapping[str, float]) -> Formula:
        """Replace the named parameters by constants, e.g. to print ``Phi(p_bar)``.

        :param values: parameter name -> number; names not in the formula are ignored.
        """
        return _substitute(self, values)


#: Comparison operators; ``<`` has the robustness of ``<=`` and ``>`` that of ``>=``.
COMPARISONS = ("<", "<=", ">", ">=")


@dataclass(frozen=True)
class Predicate(Formula):
    """``left op right``; robustness ``right - left`` for ``<``/``<=``, else ``left - right``."""

    left: Expr
    op: str
    right: Expr

    def __post_init__(self) -> None:
        if self.op not in COMPARISONS:
            raise SpecificationError(
                f"unknown comparison {self.op!r}, expected one of {COMPARISONS}"
            )

    def _text(self) -> str:
        return f"{self.left} {self.op} {self.right}"


def _unary_text(keyword: str, arg: Formula) -> str:
    if arg.precedence == UNARY:
        return f"{keyword} {arg._text()}"
    return f"{keyword}({arg._text()})"


@dataclass(frozen=True)
class Not(Formula):
    """Negation: rho = -rho(arg)."""

    arg: Formula
    precedence = UNARY

    def _text(self) -> str:
        return _unary_text("not", self.arg)


@dataclass(frozen=True)
class Always(Formula):
    """``always[lo, hi] arg``: the minimum of rho(arg) over the window."""

    arg: Formula
    interval: Interval = Interval()
    precedence = UNARY

    def _text(self) -> str:
        return _unary_text(f"always{self.interval}", self.arg)


@dataclass(frozen=True)
class Eventually(Formula):
    """``eventually[lo, hi] arg``: the maximum of rho(arg) over the window."""

    arg: Formula
    interval: Interval = Interval()
    precedence = UNARY

    def _text(self) -> str:
        return _unary_text(f"eventually{self.interval}", self.arg)


@dataclass(frozen=True)
class And(Formula):
    """Conjunction: the minimum (left associative)."""

    left: Formula
    right: Formula
    precedence = AND

    def _text(self) -> str:
        return f"{self.left._wrapped(AND)} and {self.right._wrapped(AND + 1)}"


@dataclass(frozen=True)
class Or(Formula):
    """Disjunction: the maximum (left associative)."""

    left: Formula
    right: Formula
    precedence = OR

    def _text(self) -> str:
        return f"{self.left._wrapped(OR)} or {self.right._wrapped(OR + 1)}"


@dataclass(frozen=True)
class Implies(Formula):
    """Implication: max(-rho(left), rho(right)) (right associative)."""

    left: Formula
    right: Formula
    precedence = IMPLIES

    def _text(self) -> str:
        return f"{self.left._wrapped(IMPLIES + 1)} -> {self.right._wrapped(IMPLIES)}"


@dataclass(frozen=True)
class Until(Formula):
    """``left until[lo, hi] right`` (right associative), with rtamt's discrete convention.

    rho(t) = max over t' in t + [lo, hi] of min(rho_right(t'), min_{t <= t'' < t'} rho_left(t'')):
    ``left`` must hold from t up to but *excluding* t'.
    """

    left: Formula
    right: Formula
    interval: Interval = Interval()
    precedence = UNTIL

    def _text(self) -> str:
        left = self.left._wrapped(UNTIL + 1)
        return f"{left} until{self.interval} {self.right._wrapped(UNTIL)}"


Node = Formula | Expr | Interval


def _children(node: Node) -> Iterator[object]:
    return (getattr(node, field.name) for field in dataclasses.fields(node))


def _names(node: Node, intervals_only: bool = False) -> Iterator[str]:
    if isinstance(node, Interval):
        yield from (b for b in (node.lo, node.hi) if isinstance(b, str))
    elif isinstance(node, Var):
        if not intervals_only:
            yield node.name
    else:
        for child in _children(node):
            if isinstance(child, (Formula, Expr, Interval)):
                yield from _names(child, intervals_only)


def nonlinear_terms(formula: Formula, parameters: Collection[str]) -> tuple[Expr, ...]:
    """The subexpressions of ``formula`` that are not linear in ``parameters``.

    A product both of whose factors contain a parameter (``p * q``, ``p * (x + p)``) or the
    absolute value of a parameter-dependent expression is reported (outermost first);
    thresholds, sums and products of a parameter-free factor with a linear one are the
    linear terms of PSTL, in which each predicate's robustness is affine in every parameter.

    :param formula: the formula.
    :param parameters: the names that are parameters (the others are signals).
    """
    found: list[Expr] = []

    def depends(expr: Expr) -> bool:
        return not frozenset(_names(expr)).isdisjoint(parameters)

    def visit(node: Node) -> None:
        if isinstance(node, Abs) and depends(node.arg):
            found.append(node)
        elif isinstance(node, BinOp) and node.op == "*" and depends(node.left):
            if depends(node.right):
                found.append(node)
            else:
                visit(node.left)
        else:
            for child in _children(node):
                if isinstance(child, (Formula, Expr)):
                    visit(child)

    visit(formula)
    return tuple(found)


def _substitute(node: Node, values: Mapping[str, float]) -> Node:
    if isinstance(node, Interval):
        lo, hi = (values.get(b, b) if isinstance(b, str) else b for b in (node.lo, node.hi))
        return Interval(lo, hi)
    if isinstance(node, Var):
        return Const(values[node.name]) if node.name in values else node
    changes = {
        field.name: _substitute(value, values)
        for field in dataclasses.fields(node)
        if isinstance(value := getattr(node, field.name), (Formula, Expr, Interval))
    }
    return dataclasses.replace(node, **changes)
