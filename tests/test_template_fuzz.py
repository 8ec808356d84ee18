"""Hypothesis mutations of the real files: nothing but TemplateError ever escapes the parser or compile."""

from __future__ import annotations

import re

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.conftest import shared_data
from vststream.errors import TemplateError
from vststream.kinematics import compile
from vststream.template import parse_bytes

FILES = ["cadop-pyCGM/Sample_SM.vsk", "pyCGM2-official/PlugInGait_LowerBody_Ai.vst", "dartsim-dart/Nick01.vsk"]
_ATTR = re.compile(rb'="[^"]*"')
NASTY = [b"", b"1e999", b"-", b"* *", b"nan", b"inf", b"( (", b"0 0", b"1 2 3 4 5 6 7", b"'", b"&amp;", b"Nope",
         b"-0.000000", b"1.79769e+308", b"x / 0", b"sqrt( -1 )", b"\xff\xfe", b"<", b"Pelvis", b"LASI"]


def _check(data: bytes, name: str) -> None:
    try:
        model = parse_bytes(data, name)
        if model.segments:
            compile(model)
    except TemplateError:
        pass


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(FILES), st.lists(st.tuples(st.floats(0, 1), st.sampled_from(NASTY)), min_size=1, max_size=4))
def test_attribute_value_mutations(rel: str, edits: list[tuple[float, bytes]]) -> None:
    data = shared_data(f"vst/{rel}").read_bytes()
    spans = [m.span() for m in _ATTR.finditer(data)]
    for where, value in edits:
        a, b = spans[min(int(where * len(spans)), len(spans) - 1)]
        data = data[: a + 2] + value + data[b - 1 :]
        spans = [m.span() for m in _ATTR.finditer(data)]
    _check(data, rel)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(FILES), st.lists(st.tuples(st.floats(0, 1), st.binary(max_size=8), st.integers(0, 16)),
                                        min_size=1, max_size=5))
def test_byte_mutations(rel: str, edits: list[tuple[float, bytes, int]]) -> None:
    data = shared_data(f"vst/{rel}").read_bytes()
    for where, insert, delete in edits:
        i = int(where * len(data))
        data = data[:i] + insert + data[i + delete :]
    _check(data, rel)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(FILES), st.floats(0, 1), st.floats(0, 1))
def test_element_swaps(rel: str, a: float, b: float) -> None:
    """Move one element's start tag somewhere else (breaks nesting, references, order)."""
    data = shared_data(f"vst/{rel}").read_bytes()
    tags = [m.span() for m in re.finditer(rb"<[A-Za-z][^<>]*/?>", data)]
    s1 = tags[int(a * (len(tags) - 1))]
    piece = data[s1[0] : s1[1]]
    rest = data[: s1[0]] + data[s1[1] :]
    j = int(b * len(rest))
    _check(rest[:j] + piece + rest[j:], rel)
