"""Vicon skeleton templates (.vst) and subject files (.vsk): parse every real layout into one model.

``load(path)``, ``parse_bytes(data, name)`` and ``load_demo()`` return a ``TemplateModel`` whose
values stay symbolic (expression ASTs); ``model.parameter_values(overrides)`` resolves them.
"""

from __future__ import annotations

from importlib import resources

from vststream.template.expressions import Expr, evaluate, parse_expression, parse_vector
from vststream.template.model import Joint, Layout, Marker, Parameter, Segment, Stick, TemplateModel, Vec
from vststream.template.parser import MAX_TEMPLATE_BYTES, load, parse_bytes

DEMO_NAME = "demo.vst"


def demo_bytes() -> bytes:
    """The bundled demo model's file content (``vststream/data/demo.vst``)."""
    return resources.files("vststream.data").joinpath(DEMO_NAME).read_bytes()


def load_demo() -> TemplateModel:
    """The bundled full-body demo subject "Demo" (Nexus 2 layout, Z up, mm)."""
    return parse_bytes(demo_bytes(), "Demo.vst")


__all__ = [
    "DEMO_NAME",
    "MAX_TEMPLATE_BYTES",
    "Expr",
    "Joint",
    "Layout",
    "Marker",
    "Parameter",
    "Segment",
    "Stick",
    "TemplateModel",
    "Vec",
    "demo_bytes",
    "evaluate",
    "load",
    "load_demo",
    "parse_bytes",
    "parse_expression",
    "parse_vector",
]
