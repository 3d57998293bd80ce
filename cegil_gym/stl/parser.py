"""Text -> formula tree for STL/PSTL.

Grammar, loosest binding first (``a | b`` are synonyms)::

    formula    := or_ [ ("->" | "implies") formula ]                 right associative
    or_        := and_ { ("or" | "|") and_ }                           left associative
    and_       := until { ("and" | "&") until }                        left associative
    until      := unary [ ("until" | "U") [interval] until ]           right associative
    unary      := ("not" | "!") unary
                | ("always" | "G" | "eventually" | "F") [interval] unary
                | "(" formula ")" | comparison
    comparison := expr ("<" | "<=" | ">" | ">=") expr
    expr       := term { ("+" | "-") term }       term := factor { "*" factor }
    factor     := "-" factor | number | name | "abs" "(" expr ")" | "(" expr ")"
    interval   := "[" bound "," bound "]" | "[" bound "," "inf" (")" | "]")
    bound      := number | name                   (seconds; a name is a parameter)

So ``G a and b`` is ``(G a) and b``, ``not a U b`` is ``(not a) U b`` and ``a and b U c`` is
``a and (b U c)``. No interval means ``[0, inf)``. ``-`` directly before a number makes a
negative constant. Whether an arithmetic name is a signal or a parameter is decided when the
formula is evaluated (see :mod:`cegil_gym.stl.syntax`), so a parameter or a number can be the
coefficient of a signal, PSTL's linear terms: ``d_rel - t_gap * v_ego >= d_default``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from cegil_gym.errors import SpecificationError
from cegil_gym.stl.syntax import (
    COMPARISONS,
    KEYWORDS,
    Abs,
    Always,
    And,
    BinOp,
    Bound,
    Const,
    Eventually,
    Expr,
    Formula,
    Implies,
    Interval,
    Neg,
    Not,
    Or,
    Predicate,
    Until,
    Var,
)


class STLSyntaxError(SpecificationError):
    """A malformed formula; the message names line and column and points at the column.

    :param message: what is wrong.
    :param text: the whole formula text.
    :param position: offset of the offending character in ``text``.
    """

    def __init__(self, message: str, text: str, position: int) -> None:
        self.reason = message
        self.position = position
        self.line = text.count("\n", 0, position) + 1
        line_start = text.rfind("\n", 0, position) + 1
        line_end = text.find("\n", position)
        self.column = position - line_start + 1
        source_line = text[line_start : len(text) if line_end < 0 else line_end]
        caret = " " * (self.column - 1) + "^"
        super().__init__(
            f"{message} (line {self.line}, column {self.column})\n{source_line}\n{caret}"
        )


# Synonyms map to one canonical token kind, so the parser handles each operator once.
_CANONICAL = {"G": "always", "F": "eventually", "U": "until", "!": "not", "&": "and"}
_CANONICAL.update({"|": "or", "implies": "->"})

_TOKEN = re.compile(
    r"(?P<space>\s+)"
    r"|(?P<number>(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)"
    r"|(?P<name>[A-Za-z_][A-Za-z0-9_]*)"
    r"|(?P<op>->|<=|>=|[<>!&|()\[\],+\-*])"
)


@dataclass(frozen=True)
class _Token:
    kind: str  # "number", "name", "end", or the canonical keyword/operator itself
    text: str
    position: int


def _tokenize(text: str) -> list[_Token]:
    tokens = []
    position = 0
    while position < len(text):
        match = _TOKEN.match(text, position)
        if match is None:
            raise STLSyntaxError(f"unexpected character {text[position]!r}", text, position)
        kind, lexeme = match.lastgroup, match.group()
        if kind == "op" or (kind == "name" and lexeme in KEYWORDS):
            kind = _CANONICAL.get(lexeme, lexeme)
        if kind != "space":
            tokens.append(_Token(kind, lexeme, position))
        position = match.end()
    tokens.append(_Token("end", "", len(text)))
    return tokens


def _describe(token: _Token) -> str:
    return "the end of the formula" if token.kind == "end" else repr(token.text)


class _Parser:
    """Recursive descent over the token list; one method per grammar rule."""

    def __init__(self, text: str) -> None:
        self.text = text
        self.tokens = _tokenize(text)
        self.index = 0

    @property
    def peek(self) -> _Token:
        return self.tokens[self.index]

    def advance(self) -> _Token:
        token = self.tokens[self.index]
        self.index += 1
        return token

    def error(self, message: str, token: _Token | None = None) -> STLSyntaxError:
        return STLSyntaxError(message, self.text, (token or self.peek).position)

    def expect(self, kind: str, what: str) -> _Token:
        if self.peek.kind != kind:
            raise self.error(f"expected {what} but found {_describe(self.peek)}")
        return self.advance()

    def parse(self) -> Formula:
        if self.peek.kind == "end":
            raise self.error("expected a formula but the text is empty")
        formula = self.formula()
        if self.peek.kind != "end":
            raise self.error(f"unexpected {_describe(self.peek)} after a complete formula")
        return formula

    def formula(self) -> Formula:
        left = self.or_()
        if self.peek.kind == "->":
            self.advance()
            return Implies(left, self.formula())
        return left

    def or_(self) -> Formula:
        left = self.and_()
        while self.peek.kind == "or":
            self.advance()
            left = Or(left, self.and_())
        return left

    def and_(self) -> Formula:
        left = self.until()
        while self.peek.kind == "and":
            self.advance()
            left = And(left, self.until())
        return left

    def until(self) -> Formula:
        left = self.unary()
        if self.peek.kind == "until":
            self.advance()
            interval = self.interval()
            return Until(left, self.until(), interval)
        return left

    def unary(self) -> Formula:
        kind = self.peek.kind
        if kind == "not":
            self.advance()
            return Not(self.unary())
        if kind in ("always", "eventually"):
            self.advance()
            interval = self.interval()
            node = Always if kind == "always" else Eventually
            return node(self.unary(), interval)
        if kind == "(":
            return self.parenthesised()
        return self.comparison()

    def parenthesised(self) -> Formula:
        # "(" opens either a formula or an arithmetic expression, e.g. "(y + 1) <= 2": try the
        # formula, then the comparison, and report the error that got further into the text.
        start = self.index
        try:
            self.advance()
            formula = self.formula()
            self.expect(")", "')'")
            return formula
        except STLSyntaxError as as_formula:
            self.index = start
            try:
                return self.comparison()
            except STLSyntaxError as as_comparison:
                raise max(as_formula, as_comparison, key=lambda e: e.position) from None

    def comparison(self) -> Formula:
        left = self.expr()
        if self.peek.kind not in COMPARISONS:
            raise self.error(
                f"expected a comparison (<, <=, >, >=) but found {_describe(self.peek)}"
            )
        op = self.advance().kind
        return Predicate(left, op, self.expr())

    def expr(self) -> Expr:
        left = self.term()
        while self.peek.kind in ("+", "-"):
            op = self.advance().kind
            left = BinOp(op, left, self.term())
        return left

    def term(self) -> Expr:
        left = self.factor()
        while self.peek.kind == "*":
            self.advance()
            left = BinOp("*", left, self.factor())
        return left

    def factor(self) -> Expr:
        token = self.peek
        if token.kind == "-":
            self.advance()
            if self.peek.kind == "number":
                return Const(-float(self.advance().text))
            return Neg(self.factor())
        if token.kind == "number":
            return Const(float(self.advance().text))
        if token.kind == "name":
            return Var(self.advance().text)
        if token.kind == "abs":
            self.advance()
            self.expect("(", "'(' after abs")
            arg = self.expr()
            self.expect(")", "')'")
            return Abs(arg)
        if token.kind == "(":
            self.advance()
            inner = self.expr()
            self.expect(")", "')'")
            return inner
        raise self.error(f"expected a number, a name or '(' but found {_describe(token)}")

    def interval(self) -> Interval:
        if self.peek.kind != "[":
            return Interval()
        opening = self.advance()
        lo = self.bound(allow_inf=False)
        self.expect(",", "',' between the interval bounds")
        hi = self.bound(allow_inf=True)
        closers = (")", "]") if hi is None else ("]",)
        if self.peek.kind not in closers:
            what = "')' or ']'" if hi is None else "']' (intervals are closed)"
            raise self.error(f"expected {what} but found {_describe(self.peek)}")
        self.advance()
        try:
            return Interval(lo, hi)
        except SpecificationError as err:
            raise self.error(str(err), opening) from None

    def bound(self, allow_inf: bool) -> Bound | None:
        token = self.peek
        if token.kind == "number":
            return float(self.advance().text)
        if token.kind == "name":
            return self.advance().text
        if token.kind == "inf" and allow_inf:
            self.advance()
            return None
        what = "a number, a parameter name or inf" if allow_inf else "a number or a parameter name"
        raise self.error(f"expected {what} as interval bound but found {_describe(token)}")


def parse(text: str) -> Formula:
    """Parse an STL/PSTL formula (grammar in this module's docstring).

    :param text: the formula, e.g. ``"always(y <= s_ov) and eventually[0, tau] (y < 2)"``.
    :raises STLSyntaxError: with ``.line``, ``.column`` and a caret under the column.
    """
    return _Parser(text).parse()
