"""Write a subject file (.vsk) in the Nexus 2 layout (VERSION 3.2), sans-I/O: bytes out.

``write_vsk(model, values, marker_local)`` turns a template model plus calibrated parameter
values and marker positions into the file ``vststream.template.load`` reads back to the same
skeleton. What is written (docs/calibration.md):

- ``<Parameters>``: every parameter in the template's order, ``StaticParameter`` or ``Parameter``
  as it was; ``VALUE`` is the calibrated (or resolved) number, ``EXPRESSION``, ``PRIOR``, ``SD``
  and ``QUANTITY`` are kept as in the template.
- ``<Skeleton>``: segments nested as in the template, each with one joint element. The joint
  carries the resolved numbers (``PRE-POSITION``, ``PRE-ORIENTATION``, ``INVERSE-POST-POSITION``,
  ``INVERSE-POST-ORIENTATION``, ``MEAN``, ``COVARIANCE``, ``T``, ``AXIS``/``AXIS-PAIR``) and a child
  ``<JointTemplate>`` with the symbolic form of the four offsets, so the parameters still drive
  them. A Nexus 1 ``POST-`` offset is written as its inverse (orientation negated, position
  ``-R^T t``, symbolic where the rotation is zero).
- ``<MarkerSet>``: ``<Marker NAME RADIUS RGB STATUS>`` and ``<Stick MARKER1 MARKER2 RGB1 RGB2>``.
- ``<TargetSet>``: one ``<TargetLocalPointToWorldPoint MARKER SEGMENT POSITION COVARIANCE WEIGHT>``
  per marker. A POSITION coordinate keeps the template's expression when it still gives the
  calibrated number, becomes a number where the template had a number, and becomes
  ``(expression + offset)`` where calibration moved a symbolic coordinate.

Stable and diffable: elements in the template's order, one per line, tab indentation, attributes
in a fixed order, numbers in their shortest exact form (``repr``), LF line endings, no time stamps.
"""

from __future__ import annotations

from collections.abc import Mapping
from xml.sax.saxutils import quoteattr

import numpy as np
import numpy.typing as npt

from vststream.template.expressions import BinOp, Call, Expr, Name, Neg, Num, evaluate, is_constant
from vststream.template.model import Joint, Segment, TemplateModel, Vec

FloatArray = npt.NDArray[np.float64]

#: VERSION attribute written (the Nexus 2 layout of data/README.md).
VSK_VERSION = "3.2"
#: Relative agreement under which a symbolic marker coordinate is kept unchanged.
KEEP_EXPRESSION_TOL = 1e-9

_JOINT_TAGS = {0: "JointDummy", 1: "JointHinge", 2: "JointHardySpicer", 3: "JointBall", 6: "JointFree"}


def format_number(v: float) -> str:
    """Shortest exact text of a float: ``0``, ``-12.5``, ``0.1``, ``1e-16``."""
    if v == 0.0:
        return "0"
    if v.is_integer() and abs(v) < 1e15:
        return str(int(v))
    return repr(float(v))


def format_expr(e: Expr, *, top: bool = True) -> str:
    """Text of an expression AST that ``parse_expression`` reads back to the same value.

    Compound expressions are parenthesised so that a vector component stays one component.
    """
    if isinstance(e, Num):
        return format_number(e.value)
    if isinstance(e, Name):
        return str(e)
    if isinstance(e, Neg):
        inner = e.operand
        if isinstance(inner, Num):
            return format_number(-inner.value)
        if isinstance(inner, Name | Call):
            return "-" + format_expr(inner, top=False)
        return "-(" + format_expr(inner, top=False) + ")"
    if isinstance(e, BinOp):
        return f"({format_expr(e.left, top=False)} {e.op} {format_expr(e.right, top=False)})"
    return f"{e.func}({format_expr(e.arg, top=False)})"


def format_vec(vec: Vec) -> str:
    return " ".join(format_expr(e) for e in vec)


def _nums(vec: Vec, values: Mapping[str, float]) -> str:
    return " ".join(format_number(evaluate(e, values)) for e in vec)


def _neg(e: Expr) -> Expr:
    if isinstance(e, Num):
        return Num(-e.value)
    if isinstance(e, Neg):
        return e.operand
    return Neg(e)


def _helical_matrix(h: FloatArray) -> FloatArray:
    from vststream.geometry.rotations import helical_to_matrix

    return np.asarray(helical_to_matrix(h), dtype=np.float64)


def inverse_post(joint: Joint, values: Mapping[str, float]) -> tuple[Vec, Vec]:
    """The joint's post offset in the INVERSE-POST form (position, orientation), symbolic if possible."""
    if joint.post_inverse:
        return joint.post_position, joint.post_orientation
    orient = tuple(_neg(e) for e in joint.post_orientation)
    h = np.array([evaluate(e, values) for e in joint.post_orientation])
    if not np.any(h):
        return tuple(_neg(e) for e in joint.post_position), orient
    t = np.array([evaluate(e, values) for e in joint.post_position])
    ti = -(_helical_matrix(h).T @ t)
    return tuple(Num(float(x)) for x in ti), orient


def _attrs(pairs: list[tuple[str, str | None]]) -> str:
    return "".join(f" {k}={quoteattr(v)}" for k, v in pairs if v is not None)


def _rgb(rgb: tuple[int, int, int] | None) -> str | None:
    return None if rgb is None else f"{rgb[0]} {rgb[1]} {rgb[2]}"


def marker_position_vec(model: TemplateModel, m: int, local: FloatArray, values: Mapping[str, float]) -> Vec:
    """The POSITION vector of marker m that gives ``local`` (3,) with ``values`` (see module doc)."""
    out: list[Expr] = []
    for a, e in enumerate(model.markers[m].position):
        x = float(local[a])
        v = evaluate(e, values)
        if abs(v - x) <= KEEP_EXPRESSION_TOL * max(1.0, abs(x)):
            out.append(e)
        elif is_constant(e):
            out.append(Num(x))
        else:
            out.append(BinOp("+", e, Num(x - v)))
    return tuple(out)


def write_vsk(
    model: TemplateModel,
    values: Mapping[str, float],
    marker_local: npt.ArrayLike | None = None,
    *,
    subject: str | None = None,
    note: str | None = None,
    joint_means: Mapping[str, npt.ArrayLike] | None = None,
) -> bytes:
    """The subject file for ``model`` with parameter ``values`` (every parameter, as from
    ``model.parameter_values(overrides)``) and ``marker_local`` (M, 3) mm in the model's marker
    order (None: the positions the template gives with ``values``). ``joint_means``: segment name
    -> new joint MEAN (the calibrated static pose); other joints keep the template's MEAN.
    Returns UTF-8 bytes."""
    full = dict(model.parameter_values({p.name: values[p.name] for p in model.parameters if p.expression is None and p.name in values}))
    locals_: FloatArray
    if marker_local is None:
        locals_ = np.array([[evaluate(e, full) for e in mk.position] for mk in model.markers]).reshape(-1, 3)
    else:
        locals_ = np.asarray(marker_local, dtype=np.float64).reshape(len(model.markers), 3)
    lines: list[str] = ['<?xml version="1.0" encoding="UTF-8" standalone="no"?>']
    head = f"subject {subject or model.name}: calibrated by vststream from {model.name}"
    if note:
        head += f"; {note}"
    lines.append("<!-- " + head.replace("--", "- -") + " -->")
    lines.append(f"<KinematicModel{_attrs([('MODEL', model.model or None), ('VERSION', VSK_VERSION)])}>")

    lines.append("\t<Parameters>")
    for p in model.parameters:
        tag = "StaticParameter" if p.static else "Parameter"
        pairs: list[tuple[str, str | None]] = [
            ("NAME", p.name),
            ("VALUE", format_number(full[p.name])),
            ("PRIOR", None if p.prior is None else format_number(p.prior)),
            ("SD", None if p.sd is None else format_number(p.sd)),
            ("EXPRESSION", p.expression_text if p.expression is not None else None),
            ("QUANTITY", p.quantity or None),
        ]
        lines.append(f"\t\t<{tag}{_attrs(pairs)}/>")
    lines.append("\t</Parameters>")

    lines.append("\t<Skeleton>")
    children: dict[str | None, list[Segment]] = {}
    for s in model.segments:
        children.setdefault(s.parent, []).append(s)

    def emit(s: Segment, depth: int) -> None:
        ind = "\t" * depth
        j = s.joint
        lines.append(
            f"{ind}<Segment{_attrs([('NAME', s.name), ('BOUNDS', None if s.bounds is None else format_vec(s.bounds)), ('RGB', _rgb(s.rgb))])}>"
        )
        ip_pos, ip_ori = inverse_post(j, full)
        tag = _JOINT_TAGS[int(j.type)]
        jp: list[tuple[str, str | None]] = [
            ("NAME", j.name),
            ("PRE-POSITION", _nums(j.pre_position, full)),
            ("PRE-ORIENTATION", _nums(j.pre_orientation, full)),
            ("INVERSE-POST-POSITION", _nums(ip_pos, full)),
            ("INVERSE-POST-ORIENTATION", _nums(ip_ori, full)),
        ]
        if j.type.dof:
            new_mean = None if joint_means is None else joint_means.get(s.name)
            if new_mean is None:
                jp.append(("MEAN", _nums(j.mean, full)))
            else:
                mv = np.asarray(new_mean, dtype=np.float64).reshape(-1)
                if mv.shape[0] != j.type.dof:
                    raise ValueError(f"joint {j.name!r}: MEAN needs {j.type.dof} numbers, got {mv.shape[0]}")
                jp.append(("MEAN", " ".join(format_number(float(x)) for x in mv)))
            if j.covariance:
                jp.append(("COVARIANCE", _nums(j.covariance, full)))
            if j.has_t:
                jp.append(("T", " ".join("*" if v is None else format_number(v) for v in j.locks)))
        if j.axes:
            jp.append(("AXIS-PAIR" if len(j.axes) == 6 else "AXIS", _nums(j.axes, full)))
        lines.append(f"{ind}\t<{tag}{_attrs(jp)}>")
        tp = [
            ("PRE-POSITION", format_vec(j.pre_position)),
            ("PRE-ORIENTATION", format_vec(j.pre_orientation)),
            ("INVERSE-POST-POSITION", format_vec(ip_pos)),
            ("INVERSE-POST-ORIENTATION", format_vec(ip_ori)),
        ]
        lines.append(f"{ind}\t\t<JointTemplate{_attrs(list(tp))}/>")
        lines.append(f"{ind}\t</{tag}>")
        for c in children.get(s.name, []):
            emit(c, depth + 1)
        lines.append(f"{ind}</Segment>")

    for root in children.get(None, []):
        emit(root, 2)
    lines.append("\t</Skeleton>")

    lines.append("\t<MarkerSet>")
    lines.append("\t\t<Markers>")
    for mk in model.markers:
        pairs = [
            ("NAME", mk.name),
            ("RADIUS", None if mk.radius is None else format_number(mk.radius)),
            ("RGB", _rgb(mk.rgb)),
            ("STATUS", mk.status or None),
        ]
        lines.append(f"\t\t\t<Marker{_attrs(pairs)}/>")
    lines.append("\t\t</Markers>")
    lines.append("\t\t<Sticks>")
    for st in model.sticks:
        pairs = [("MARKER1", st.marker1), ("MARKER2", st.marker2), ("RGB1", _rgb(st.rgb1)), ("RGB2", _rgb(st.rgb2))]
        lines.append(f"\t\t\t<Stick{_attrs(pairs)}/>")
    lines.append("\t\t</Sticks>")
    lines.append("\t</MarkerSet>")

    lines.append("\t<TargetSet>")
    lines.append("\t\t<Targets>")
    for m, mk in enumerate(model.markers):
        pairs = [
            ("MARKER", mk.name),
            ("SEGMENT", mk.segment),
            ("POSITION", format_vec(marker_position_vec(model, m, locals_[m], full))),
            ("COVARIANCE", format_vec(mk.covariance) if mk.covariance else None),
            ("WEIGHT", format_number(mk.weight)),
        ]
        lines.append(f"\t\t\t<TargetLocalPointToWorldPoint{_attrs(pairs)}/>")
    lines.append("\t\t</Targets>")
    lines.append("\t</TargetSet>")
    lines.append("</KinematicModel>")
    return ("\n".join(lines) + "\n").encode("utf-8")
