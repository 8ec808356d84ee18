"""The template model: everything a VST/VSK file says, values kept symbolic.

A ``TemplateModel`` is what ``vststream.template.load`` returns. Every numeric value that a file
may write as an expression is a tuple of expression ASTs (``Vec``); numbers are resolved on demand
with ``model.parameter_values(overrides)`` and ``model.resolve(vec, values)``, so a calibration can
change parameters and re-resolve positions. ``vststream.kinematics.compile`` turns a model into
the index arrays of a ``Skeleton``.

Frames and units (docs/conventions.md): millimetres, radians, helical vectors for orientations.

Per joint, ``pre_position``/``pre_orientation`` take the parent segment frame to the joint frame,
``post_position``/``post_orientation`` are the offset *as written* in the file; ``post_inverse``
says whether the file gave the INVERSE-POST- form (Nexus 2) or the POST- form (Nexus 1). How
the post offset enters the composition is decided in ``kinematics.compile`` and documented there.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum

from vststream.errors import ExpressionError
from vststream.kinematics.tree import JointType
from vststream.template.expressions import Expr, Name, evaluate, names

Vec = tuple[Expr, ...]

#: The "no bounds" sentinel Vicon writes for segment BOUNDS (the largest double).
BOUNDS_SENTINEL = 1.79769e308


class Layout(StrEnum):
    """The file layouts the parser knows (data/README.md)."""

    NEXUS2 = "nexus2"  # VERSION 3.2: PRE-/INVERSE-POST- on the joint, <JointTemplate>, <TargetSet>
    NEXUS1 = "nexus1"  # VERSION 2.5: PRE-/POST- on the joint, inline markers + <MarkerTemplate>
    LEGACY = "legacy"  # Segment POSITION/ORIENTATION, <MarkerSet NAME>, no T
    DESCRIPTION = "description"  # <KinematicModelTemplate> root of the published format description
    EMPTY = "empty"  # a <KinematicModel> with no skeleton at all


@dataclass(frozen=True, slots=True, kw_only=True)
class Parameter:
    """A <Parameter> or <StaticParameter>. Its value: EXPRESSION if any, else VALUE, else PRIOR."""

    name: str
    static: bool
    prior: float | None
    sd: float | None
    value: float | None
    expression: Expr | None
    expression_text: str | None
    quantity: str
    line: int | None


@dataclass(frozen=True, slots=True, kw_only=True)
class Joint:
    name: str
    type: JointType
    pre_position: Vec
    pre_orientation: Vec
    post_position: Vec
    post_orientation: Vec
    post_inverse: bool
    axes: Vec  # Hinge: 3, HardySpicer: 6, others: ()
    mean: Vec  # dof entries
    covariance: Vec  # dof * dof entries, row-major
    locks: tuple[float | None, ...]  # from T: a number locks that entry, None ('*') frees it
    has_t: bool
    symbolic_from_template: tuple[str, ...]  # attributes taken from <JointTemplate>
    line: int | None

    @property
    def dof(self) -> int:
        return self.type.dof


@dataclass(frozen=True, slots=True, kw_only=True)
class Segment:
    name: str
    parent: str | None
    joint: Joint
    bounds: Vec | None  # 6 values (min xyz, max xyz) or None
    rgb: tuple[int, int, int] | None
    line: int | None


@dataclass(frozen=True, slots=True, kw_only=True)
class Marker:
    name: str
    segment: str
    position: Vec  # 3, mm in the segment frame
    covariance: Vec  # 9 (row-major), mm², or () when the file gives none
    weight: float
    status: str  # "required" | "optional" | "constraint" | ""
    radius: float | None
    rgb: tuple[int, int, int] | None
    line: int | None


@dataclass(frozen=True, slots=True, kw_only=True)
class Stick:
    marker1: str
    marker2: str
    rgb1: tuple[int, int, int] | None
    rgb2: tuple[int, int, int] | None
    line: int | None


@dataclass(frozen=True, slots=True, kw_only=True)
class TemplateModel:
    """One parsed VST/VSK file. Segments are in document (pre-)order: parents first."""

    name: str  # subject name: the file stem (Vicon names the subject after the file)
    path: str  # where it came from (for messages)
    layout: Layout
    model: str  # the MODEL attribute ('' when absent)
    version: str  # the VERSION attribute ('' when absent)
    parameters: tuple[Parameter, ...]
    segments: tuple[Segment, ...]
    markers: tuple[Marker, ...]
    sticks: tuple[Stick, ...]
    warnings: tuple[str, ...] = field(default=())

    # ------------------------------------------------------------ lookups
    def parameter(self, name: str) -> Parameter:
        for p in self.parameters:
            if p.name == name:
                return p
        raise KeyError(name)

    def segment(self, name: str) -> Segment:
        for s in self.segments:
            if s.name == name:
                return s
        raise KeyError(name)

    def marker(self, name: str) -> Marker:
        for m in self.markers:
            if m.name == name:
                return m
        raise KeyError(name)

    def children(self, name: str | None) -> list[Segment]:
        return [s for s in self.segments if s.parent == name]

    # ------------------------------------------------------------ resolution
    def parameter_values(self, overrides: Mapping[str, float] | None = None) -> dict[str, float]:
        """Every parameter's number: overrides first, then EXPRESSION, VALUE, PRIOR.

        Expression chains are resolved depth first; a cycle or an unknown name raises
        ExpressionError naming the file, line and parameter.
        """
        return resolve_parameters(self.parameters, overrides, path=self.path)

    def resolve(self, vec: Vec, values: Mapping[str, float], *, what: str = "", line: int | None = None) -> tuple[float, ...]:
        """Numbers of one symbolic vector with resolved ``values``."""
        try:
            return tuple(evaluate(e, values) for e in vec)
        except ExpressionError as exc:
            raise ExpressionError(f"{what}: {exc.detail}" if what else exc.detail, path=self.path, line=line) from None

    @property
    def n_dof(self) -> int:
        return sum(s.joint.dof for s in self.segments)


def resolve_parameters(
    parameters: tuple[Parameter, ...], overrides: Mapping[str, float] | None, *, path: str
) -> dict[str, float]:
    by_name = {p.name: p for p in parameters}
    over = dict(overrides or {})
    for k in over:
        if k not in by_name:
            raise ExpressionError(f"override of unknown parameter {k!r}", path=path)
    out: dict[str, float] = {}
    visiting: list[str] = []

    def value_of(name: str) -> float:
        if name in out:
            return out[name]
        if name in over:
            out[name] = float(over[name])
            return out[name]
        p = by_name.get(name)
        if p is None:
            raise KeyError(name)
        if name in visiting:
            cycle = " -> ".join([*visiting[visiting.index(name) :], name])
            raise ExpressionError(f"parameter {name!r}: cyclic expression {cycle}", path=path, line=p.line)
        if p.expression is not None:
            visiting.append(name)
            try:
                v = evaluate(p.expression, value_of)
            except ExpressionError as exc:
                if exc.path is not None:
                    raise
                raise ExpressionError(
                    f"parameter {name!r} EXPRESSION {p.expression_text!r}: {exc.detail}", path=path, line=p.line
                ) from None
            finally:
                visiting.pop()
        elif p.value is not None:
            v = p.value
        elif p.prior is not None:
            v = p.prior
        else:
            raise ExpressionError(f"parameter {name!r} has no EXPRESSION, VALUE or PRIOR", path=path, line=p.line)
        if not math.isfinite(v):
            raise ExpressionError(f"parameter {name!r} is not finite ({v})", path=path, line=p.line)
        out[name] = v
        return v

    for p in parameters:
        value_of(p.name)
    return out


def vec_names(vec: Vec) -> set[str]:
    return {n for e in vec for n in names(e)}


def is_name(e: Expr) -> bool:
    return isinstance(e, Name)


def check_model_names(model: TemplateModel) -> None:
    """Raise TemplateError for the first name in a vector that is not a parameter."""
    known = {p.name for p in model.parameters}

    def check(vec: Vec, what: str, line: int | None) -> None:
        unknown = sorted(vec_names(vec) - known)
        if unknown:
            raise ExpressionError(f"{what} refers to unknown parameter {unknown[0]!r}", path=model.path, line=line)

    for s in model.segments:
        j = s.joint
        if s.bounds is not None:
            check(s.bounds, f"segment {s.name!r} BOUNDS", s.line)
        for attr, vec in (
            ("PRE-POSITION", j.pre_position),
            ("PRE-ORIENTATION", j.pre_orientation),
            ("POST-POSITION", j.post_position),
            ("POST-ORIENTATION", j.post_orientation),
            ("AXIS", j.axes),
            ("MEAN", j.mean),
            ("COVARIANCE", j.covariance),
        ):
            check(vec, f"joint {j.name!r} {attr}", j.line)
    for m in model.markers:
        check(m.position, f"marker {m.name!r} POSITION", m.line)
        check(m.covariance, f"marker {m.name!r} COVARIANCE", m.line)
