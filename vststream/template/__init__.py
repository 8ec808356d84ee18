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


#: The model name every command accepts for the bundled demo subject.
DEMO_SPEC = "demo"


def load_spec(spec: str) -> TemplateModel:
    """A model as users name it on a command line or in a config: ``demo`` (any case) is the
    bundled demo subject, anything else a path to a .vst/.vsk file."""
    return load_demo() if spec.strip().lower() == DEMO_SPEC else load(spec)


__all__ = [
    "DEMO_NAME",
    "DEMO_SPEC",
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
    "load_spec",
    "parse_bytes",
    "parse_expression",
    "parse_vector",
]
