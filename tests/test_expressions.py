"""The safe expression language: the value syntax of the real files, vectors, errors, never eval."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vststream.errors import ExpressionError
from vststream.template.expressions import (
    MAX_EXPRESSION_DEPTH,
    evaluate,
    names,
    parse_expression,
    parse_vector,
    split_vector,
)

ENV = {"A": 10.0, "C": 3.0, "Theta": 0.5, "HipWidth": 95.0, "R_Femur_RKAX_x": 7.5, "LeftTibiaLength": 400.0,
       "RANKx": 20.0, "Shin": 410.0, "LeftTibialTorsion": 0.2}


@pytest.mark.parametrize(
    ("text", "value"),
    [
        ("( A / 2 ) - ( C * sin( Theta ) )", 10.0 / 2 - 3.0 * math.sin(0.5)),
        ("-HipWidth", -95.0),
        ("'R_Femur_RKAX_x'", 7.5),
        ("-LeftTibiaLength/2", -200.0),
        ("1.6653345369377348e-016", 1.6653345369377348e-16),
        ("-0.000000", 0.0),
        ("1.79769e+308", 1.79769e308),
        ("2 * -3", -6.0),
        ("--A", 10.0),
        ("+A", 10.0),
        ("sqrt(abs(-16)) + cos(0) + tan(0)", 5.0),
        ("1 - 2 - 3", -4.0),
        ("8 / 4 / 2", 1.0),
        ("2 + 3 * 4", 14.0),
        (".5", 0.5),
        ("sin", None),  # a parameter named like a function, used as a name
    ],
)
def test_scalar_values(text: str, value: float | None) -> None:
    e = parse_expression(text)
    if value is None:
        assert evaluate(e, {"sin": 2.0}) == 2.0
    else:
        assert evaluate(e, ENV) == pytest.approx(value, rel=1e-15, abs=1e-300)


@pytest.mark.parametrize(
    ("text", "components"),
    [
        ("RANKx -50 -Shin", ["RANKx", "-50", "-Shin"]),
        ("0 0 -LeftTibialTorsion", ["0", "0", "-LeftTibialTorsion"]),
        ("  0   HipWidth  0  ", ["0", "HipWidth", "0"]),
        ("-40 -40 -LeftTibiaLength/2 40 40 0", ["-40", "-40", "-LeftTibiaLength/2", "40", "40", "0"]),
        ("( A / 2 ) - ( C * sin( Theta ) ) 0 1", ["( A / 2 ) - ( C * sin( Theta ) )", "0", "1"]),
        ("A + 1 B * 2 C", ["A + 1", "B * 2", "C"]),
        ("A+ 1 B", ["A+ 1", "B"]),
        ("'a b' 'c' 0", ["'a b'", "'c'", "0"]),
        ("0 0 0\r\r\n", ["0", "0", "0"]),
    ],
)
def test_vector_splitting(text: str, components: list[str]) -> None:
    assert split_vector(text) == components


def test_parse_vector_counts_components() -> None:
    v = parse_vector("RANKx -50 -Shin", 3)
    assert [evaluate(e, ENV) for e in v] == [20.0, -50.0, -410.0]
    with pytest.raises(ExpressionError, match="expected 9 values, found 5"):
        parse_vector("1 0 0 0 1", 9)


@pytest.mark.parametrize(
    "text",
    ["", "(", "( A", "A )", "1 +", "* 2", "2 ** 3", "__import__('os')", "A.b", "1e", "'unterminated", "''",
     "A; B", "exec(1)", "sin 1", "[1]", "1 2"],
)
def test_bad_syntax_is_expression_error(text: str) -> None:
    with pytest.raises(ExpressionError):
        evaluate(parse_expression(text), ENV)


def test_runtime_errors() -> None:
    with pytest.raises(ExpressionError, match="unknown parameter 'Nope'"):
        evaluate(parse_expression("Nope + 1"), ENV)
    with pytest.raises(ExpressionError, match="division by zero"):
        evaluate(parse_expression("A / (C - 3)"), ENV)
    with pytest.raises(ExpressionError, match="domain"):
        evaluate(parse_expression("sqrt(-1)"), ENV)


def test_depth_and_length_bounds() -> None:
    with pytest.raises(ExpressionError, match="nested deeper"):
        parse_expression("(" * (MAX_EXPRESSION_DEPTH + 1) + "1" + ")" * (MAX_EXPRESSION_DEPTH + 1))
    with pytest.raises(ExpressionError, match="nested deeper"):
        parse_expression("-" * 100 + "1")
    with pytest.raises(ExpressionError, match="longer than"):
        parse_expression("1+" * 5000 + "1")
    with pytest.raises(ExpressionError, match="more than 400 tokens"):
        parse_expression("1+" * 2000 + "1")  # would recurse 2000 deep in evaluate
    long_ok = parse_expression("1+" * 150 + "1")
    assert evaluate(long_ok, {}) == 151.0 and str(long_ok)


def test_names_and_printing_round_trip() -> None:
    e = parse_expression("( A / 2 ) - ( C * sin( Theta ) ) + 'odd name'")
    assert sorted(set(names(e))) == ["A", "C", "Theta", "odd name"]
    again = parse_expression(str(e))
    env = {**ENV, "odd name": 1.0}
    assert evaluate(again, env) == evaluate(e, env)


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet="0123456789.eE+-*/() 'abcAB_sinqrt\t\n", max_size=60))
def test_random_text_only_raises_expression_error(text: str) -> None:
    try:
        e = parse_expression(text)
        evaluate(e, lambda _name: 1.5)
    except ExpressionError:
        pass
