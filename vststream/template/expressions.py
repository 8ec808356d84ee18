"""A small safe expression language for VST/VSK values (never ``eval``).

Grammar (recursive descent)::

    expr    := term (('+' | '-') term)*
    term    := unary (('*' | '/') unary)*
    unary   := ('-' | '+') unary | primary
    primary := NUMBER | NAME | QUOTED | FUNC '(' expr ')' | '(' expr ')'
    FUNC    := sin | cos | tan | sqrt | abs

Names are parameter names (``HipWidth``) or single-quoted names (``'R_Femur_RKAX_x'``, any
characters but the quote). Numbers are decimal floats with optional exponent
(``1.6653345369377348e-016``, ``-0.000000``, ``1.79769e+308``).

Vectors (``POSITION="RANKx -50 -Shin"``) are split into components by ``split_vector``:
whitespace at parenthesis depth 0 separates components, except around a free-standing binary
operator (``A - B`` is one component, ``A -B`` two), so ``( A / 2 ) - ( C * sin( Theta ) )`` stays
one component while ``0 0 -LeftTibialTorsion`` gives three.

Expressions are kept as small frozen ASTs; ``evaluate(expr, env)`` resolves names through a
mapping (or a callable) and raises ``ExpressionError`` for unknown names or non-finite results
of functions outside their domain.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass

from vststream.errors import ExpressionError

#: Longest expression text accepted (characters); a bound against pathological input.
MAX_EXPRESSION_CHARS = 4096
#: Deepest nesting accepted (parentheses and unary operators), a bound on recursion.
MAX_EXPRESSION_DEPTH = 64
#: Most tokens in one expression: bounds the AST depth (left-deep operator chains) that
#: ``evaluate`` and ``str`` recurse through. Real files use fewer than 40.
MAX_EXPRESSION_TOKENS = 400

FUNCTIONS: dict[str, Callable[[float], float]] = {
    "sin": math.sin,
    "cos": math.cos,
    "tan": math.tan,
    "sqrt": math.sqrt,
    "abs": abs,
}


@dataclass(frozen=True, slots=True)
class Num:
    value: float

    def __str__(self) -> str:
        return repr(self.value)


@dataclass(frozen=True, slots=True)
class Name:
    name: str

    def __str__(self) -> str:
        return self.name if _is_plain_name(self.name) else f"'{self.name}'"


@dataclass(frozen=True, slots=True)
class Neg:
    operand: Expr

    def __str__(self) -> str:
        return f"-{_paren(self.operand)}"


@dataclass(frozen=True, slots=True)
class BinOp:
    op: str  # one of + - * /
    left: Expr
    right: Expr

    def __str__(self) -> str:
        return f"({self.left} {self.op} {self.right})"


@dataclass(frozen=True, slots=True)
class Call:
    func: str  # a key of FUNCTIONS
    arg: Expr

    def __str__(self) -> str:
        return f"{self.func}({self.arg})"


Expr = Num | Name | Neg | BinOp | Call


def _is_plain_name(s: str) -> bool:
    return bool(s) and (s[0].isalpha() or s[0] == "_") and all(c.isalnum() or c == "_" for c in s)


def _paren(e: Expr) -> str:
    return str(e) if isinstance(e, Num | Name | Call) else f"({e})"


# ---------------------------------------------------------------- tokens

@dataclass(frozen=True, slots=True)
class _Tok:
    kind: str  # "num" | "name" | "op" | "(" | ")"
    text: str
    pos: int


def _tokens(text: str) -> list[_Tok]:
    out: list[_Tok] = []
    i = 0
    n = len(text)
    while i < n:
        c = text[i]
        if c.isspace():
            i += 1
        elif c in "+-*/":
            out.append(_Tok("op", c, i))
            i += 1
        elif c in "()":
            out.append(_Tok(c, c, i))
            i += 1
        elif c == "'":
            j = text.find("'", i + 1)
            if j < 0:
                raise ExpressionError(f"unterminated quoted name at column {i + 1} in {text!r}")
            name = text[i + 1 : j]
            if not name:
                raise ExpressionError(f"empty quoted name at column {i + 1} in {text!r}")
            out.append(_Tok("name", name, i))
            i = j + 1
        elif c.isdigit() or (c == "." and i + 1 < n and text[i + 1].isdigit()):
            j = i
            while j < n and (text[j].isdigit() or text[j] == "."):
                j += 1
            if j < n and text[j] in "eE":
                k = j + 1
                if k < n and text[k] in "+-":
                    k += 1
                if k < n and text[k].isdigit():
                    while k < n and text[k].isdigit():
                        k += 1
                    j = k
            lit = text[i:j]
            try:
                float(lit)
            except ValueError:
                raise ExpressionError(f"bad number {lit!r} at column {i + 1} in {text!r}") from None
            out.append(_Tok("num", lit, i))
            i = j
        elif c.isalpha() or c == "_":
            j = i
            while j < n and (text[j].isalnum() or text[j] == "_"):
                j += 1
            out.append(_Tok("name", text[i:j], i))
            i = j
        else:
            raise ExpressionError(f"unexpected character {c!r} at column {i + 1} in {text!r}")
    return out


class _Parser:
    def __init__(self, text: str) -> None:
        self.text = text
        self.toks = _tokens(text)
        if len(self.toks) > MAX_EXPRESSION_TOKENS:
            raise ExpressionError(f"expression has more than {MAX_EXPRESSION_TOKENS} tokens: {text[:80]!r}")
        self.i = 0
        self.depth = 0

    def _peek(self) -> _Tok | None:
        return self.toks[self.i] if self.i < len(self.toks) else None

    def _fail(self, what: str) -> ExpressionError:
        t = self._peek()
        where = f"column {t.pos + 1}" if t else "end"
        return ExpressionError(f"{what} at {where} in {self.text!r}")

    def parse(self) -> Expr:
        if not self.toks:
            raise ExpressionError("empty expression")
        e = self._expr()
        if self._peek() is not None:
            raise self._fail("unexpected token")
        return e

    def _enter(self) -> None:
        self.depth += 1
        if self.depth > MAX_EXPRESSION_DEPTH:
            raise ExpressionError(f"expression nested deeper than {MAX_EXPRESSION_DEPTH} in {self.text[:80]!r}")

    def _expr(self) -> Expr:
        e = self._term()
        while (t := self._peek()) is not None and t.kind == "op" and t.text in "+-":
            self.i += 1
            e = BinOp(t.text, e, self._term())
        return e

    def _term(self) -> Expr:
        e = self._unary()
        while (t := self._peek()) is not None and t.kind == "op" and t.text in "*/":
            self.i += 1
            e = BinOp(t.text, e, self._unary())
        return e

    def _unary(self) -> Expr:
        t = self._peek()
        if t is not None and t.kind == "op" and t.text in "+-":
            self.i += 1
            self._enter()
            inner = self._unary()
            self.depth -= 1
            if t.text == "+":
                return inner
            if isinstance(inner, Num):
                return Num(-inner.value)
            return Neg(inner)
        return self._primary()

    def _primary(self) -> Expr:
        t = self._peek()
        if t is None:
            raise self._fail("expected a value")
        if t.kind == "num":
            self.i += 1
            return Num(float(t.text))
        if t.kind == "name":
            self.i += 1
            nxt = self._peek()
            if t.text in FUNCTIONS and nxt is not None and nxt.kind == "(":
                self.i += 1
                self._enter()
                arg = self._expr()
                self.depth -= 1
                self._expect_close()
                return Call(t.text, arg)
            return Name(t.text)
        if t.kind == "(":
            self.i += 1
            self._enter()
            e = self._expr()
            self.depth -= 1
            self._expect_close()
            return e
        raise self._fail(f"unexpected {t.text!r}")

    def _expect_close(self) -> None:
        t = self._peek()
        if t is None or t.kind != ")":
            raise self._fail("expected ')'")
        self.i += 1


def parse_expression(text: str) -> Expr:
    """Parse one scalar expression. Raises ExpressionError (no location: callers add it)."""
    if len(text) > MAX_EXPRESSION_CHARS:
        raise ExpressionError(f"expression longer than {MAX_EXPRESSION_CHARS} characters")
    return _Parser(text).parse()


def _words(text: str) -> list[str]:
    """Split at whitespace on parenthesis depth 0 (quoted names kept whole)."""
    words: list[str] = []
    cur: list[str] = []
    depth = 0
    quoted = False
    for c in text:
        if quoted:
            cur.append(c)
            if c == "'":
                quoted = False
            continue
        if c == "'":
            quoted = True
        elif c == "(":
            depth += 1
        elif c == ")":
            depth -= 1
        if c.isspace() and depth <= 0:
            if cur:
                words.append("".join(cur))
                cur = []
            continue
        cur.append(c)
    if cur:
        words.append("".join(cur))
    return words


def split_vector(text: str) -> list[str]:
    """Split a vector attribute into component texts (see the module doc for the rule)."""
    words = _words(text)
    comps: list[str] = []
    join_next = False
    for w in words:
        standalone_op = w in ("+", "-", "*", "/")
        if comps and (join_next or standalone_op or w[0] in "*/"):
            comps[-1] = comps[-1] + " " + w
        else:
            comps.append(w)
        join_next = w[-1] in "+-*/" and not (len(w) == 1 and not standalone_op)
    return comps


def parse_vector(text: str, expected: int | None = None) -> tuple[Expr, ...]:
    """Parse a whitespace-separated vector; ``expected`` components or ExpressionError."""
    if len(text) > MAX_EXPRESSION_CHARS * 16:
        raise ExpressionError(f"vector longer than {MAX_EXPRESSION_CHARS * 16} characters")
    comps = split_vector(text)
    if expected is not None and len(comps) != expected:
        raise ExpressionError(f"expected {expected} values, found {len(comps)} in {_short(text)!r}")
    return tuple(parse_expression(c) for c in comps)


def _short(text: str) -> str:
    t = " ".join(text.split())
    return t if len(t) <= 80 else t[:77] + "..."


Env = Mapping[str, float] | Callable[[str], float]


def evaluate(expr: Expr, env: Env) -> float:
    """Evaluate with names looked up in ``env`` (a mapping or a callable raising KeyError)."""
    if isinstance(expr, Num):
        return expr.value
    if isinstance(expr, Name):
        try:
            return float(env[expr.name] if not callable(env) else env(expr.name))
        except KeyError:
            raise ExpressionError(f"unknown parameter {expr.name!r}") from None
    if isinstance(expr, Neg):
        return -evaluate(expr.operand, env)
    if isinstance(expr, BinOp):
        a = evaluate(expr.left, env)
        b = evaluate(expr.right, env)
        if expr.op == "+":
            return a + b
        if expr.op == "-":
            return a - b
        if expr.op == "*":
            return a * b
        if b == 0.0:
            raise ExpressionError(f"division by zero in {expr}")
        return a / b
    try:
        return float(FUNCTIONS[expr.func](evaluate(expr.arg, env)))
    except (ValueError, OverflowError) as exc:
        raise ExpressionError(f"{expr.func}() outside its domain in {expr}: {exc}") from None


def names(expr: Expr) -> Iterator[str]:
    """Every parameter name the expression refers to (with repeats)."""
    if isinstance(expr, Name):
        yield expr.name
    elif isinstance(expr, Neg):
        yield from names(expr.operand)
    elif isinstance(expr, BinOp):
        yield from names(expr.left)
        yield from names(expr.right)
    elif isinstance(expr, Call):
        yield from names(expr.arg)


def is_constant(expr: Expr) -> bool:
    return next(names(expr), None) is None
