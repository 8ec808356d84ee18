"""One parser for every VST/VSK layout (data/README.md, docs/conventions.md).

Hardened XML: lxml with entity resolution off, no DTD loading, no network, ``huge_tree`` off, and
a size limit checked before parsing (``MAX_TEMPLATE_BYTES``). A document that declares entities,
has a DOCTYPE or holds entity references is refused before or right after parsing (billion
laughs, XXE, external DTDs), so nothing outside the file is read or reaches the model or an
error message.

Layouts:

- Nexus 2 (VERSION 3.x): joint PRE-/INVERSE-POST- offsets, ``<JointTemplate>``, ``<TargetSet>``
  marker positions (COVARIANCE, WEIGHT), sticks with RGB1/RGB2.
- Nexus 1 (VERSION 2.x): joint PRE-/POST- offsets, ``<JointTemplate>``, markers with inline
  POSITION/SEGMENT plus ``<MarkerTemplate>``, StaticParameter EXPRESSIONs.
- Legacy / format description: ``<Segment NAME POSITION ORIENTATION BOUNDS>`` with a joint child,
  ``<MarkerSet><Markers><Marker NAME SEGMENT POSITION COVARIANCE/>``; ``<ScalingGroups>`` is
  accepted and ignored.

Symbolic preference: where a ``<JointTemplate>`` / ``<MarkerTemplate>`` gives a value with
parameter names and, with the file's own parameter values, it agrees with the number stored on
the element (within ``AGREE_ABS`` + ``AGREE_REL``·|v|), the symbolic form is kept so a calibration
can change parameters; when they disagree the stored number wins and a warning says so.

An empty ``<KinematicModel>`` (no skeleton) parses to an empty model with layout ``EMPTY`` and a
warning; ``kinematics.compile`` refuses it with "no segments".
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

from lxml import etree

from vststream.errors import ExpressionError, TemplateError
from vststream.kinematics.tree import JointType
from vststream.template.expressions import Expr, Num, evaluate, is_constant, parse_expression, parse_vector
from vststream.template.model import (
    BOUNDS_SENTINEL,
    Joint,
    Layout,
    Marker,
    Parameter,
    Segment,
    Stick,
    TemplateModel,
    Vec,
    check_model_names,
)
from vststream.template.symmetry import model_pair_warnings

#: Largest template accepted, checked before parsing (the largest real file is ~82 KB).
MAX_TEMPLATE_BYTES = 16 * 1024 * 1024
#: Most segments / markers / parameters accepted in one file (bounds on what we allocate).
MAX_SEGMENTS = 1000
MAX_MARKERS = 5000
MAX_PARAMETERS = 20000
#: Agreement tolerance between a template's symbolic value and the stored number.
AGREE_ABS = 1e-2
AGREE_REL = 1e-5

JOINT_TAGS = {
    "JointDummy": JointType.DUMMY,
    "JointHinge": JointType.HINGE,
    "JointHardySpicer": JointType.HARDYSPICER,
    "JointBall": JointType.BALL,
    "JointFree": JointType.FREE,
}
STATUSES = ("required", "optional", "constraint")

_ZERO3: Vec = (Num(0.0), Num(0.0), Num(0.0))


def load(path: str | os.PathLike[str]) -> TemplateModel:
    """Read and parse a .vst/.vsk file. Raises TemplateError naming the file."""
    p = Path(path)
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise TemplateError(f"cannot read: {exc.strerror or exc}", path=str(p)) from None
    if size > MAX_TEMPLATE_BYTES:
        raise TemplateError(f"file is {size} bytes, more than the limit of {MAX_TEMPLATE_BYTES}", path=str(p))
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise TemplateError(f"cannot read: {exc.strerror or exc}", path=str(p)) from None
    return parse_bytes(data, str(p))


def parse_bytes(data: bytes, name: str) -> TemplateModel:
    """Parse a template from bytes; ``name`` is the file name used in messages and as subject."""
    return _Parser(data, name).parse()


def _parser() -> etree.XMLParser:
    return etree.XMLParser(
        resolve_entities=False,
        no_network=True,
        load_dtd=False,
        dtd_validation=False,
        huge_tree=False,
        remove_comments=True,
        remove_pis=True,
        collect_ids=False,
    )


def _line(el: etree._Element | None) -> int | None:
    """The element's source line (lxml gives None when unknown)."""
    if el is None:
        return None
    n = el.sourceline
    return n if isinstance(n, int) else None


def _rgb(text: str | None) -> tuple[int, int, int] | None:
    if text is None:
        return None
    parts = text.split()
    if len(parts) != 3:
        return None
    try:
        vals = [round(float(v)) for v in parts]
    except ValueError:
        return None
    return (vals[0], vals[1], vals[2])


class _Parser:
    def __init__(self, data: bytes, path: str) -> None:
        self.data = data
        self.path = path
        self.warnings: list[str] = []
        self._pending: list[dict[str, tuple[Vec | None, Vec | None]]] = []
        self._marker_templates: dict[str, Vec] = {}

    # ---------------------------------------------------------- errors
    def err(self, msg: str, el: etree._Element | None = None) -> TemplateError:
        return TemplateError(msg, path=self.path, line=_line(el) if el is not None else None)

    def _where(self, el: etree._Element) -> str:
        name = el.get("NAME") or el.get("MARKER")
        return f"<{el.tag}{' ' + repr(name) if name else ''}>"

    # ---------------------------------------------------------- values
    def vec(self, el: etree._Element, attr: str, n: int | None) -> Vec | None:
        text = el.get(attr)
        if text is None:
            return None
        try:
            return parse_vector(text, n)
        except ExpressionError as exc:
            raise TemplateError(f"{self._where(el)} {attr}: {exc.detail}", path=self.path, line=_line(el)) from None

    def num(self, el: etree._Element, attr: str) -> float | None:
        text = el.get(attr)
        if text is None or not text.strip():
            return None
        try:
            e = parse_expression(text.strip())
            if not is_constant(e):
                raise ExpressionError(f"expected a number, found {text!r}")
            v = evaluate(e, {})
        except ExpressionError as exc:
            raise TemplateError(f"{self._where(el)} {attr}: {exc.detail}", path=self.path, line=_line(el)) from None
        if not math.isfinite(v):
            raise TemplateError(f"{self._where(el)} {attr}: not a finite number", path=self.path, line=_line(el))
        return v

    def need_name(self, el: etree._Element, attr: str = "NAME") -> str:
        v = (el.get(attr) or "").strip()
        if not v:
            raise self.err(f"<{el.tag}> without {attr}", el)
        return v

    # ---------------------------------------------------------- parse
    def parse(self) -> TemplateModel:
        if len(self.data) > MAX_TEMPLATE_BYTES:
            raise self.err(f"{len(self.data)} bytes, more than the limit of {MAX_TEMPLATE_BYTES}")
        if not self.data.strip():
            raise self.err("empty file")
        if b"<!ENTITY" in self.data:
            # refused before libxml2 sees it: no entity (internal, external or parameter) is ever expanded
            raise self.err("the document declares XML entities: refused (entity expansion is not allowed)")
        if b"<!DOCTYPE" in self.data:
            # libxml2 may still open a SYSTEM external subset (a local file) even with load_dtd off
            raise self.err("the document has a DOCTYPE: refused (no real template has one; DTDs are never loaded)")
        try:
            root = etree.fromstring(self.data, parser=_parser())
        except etree.XMLSyntaxError as exc:
            line = exc.lineno if isinstance(exc.lineno, int) and exc.lineno > 0 else None
            msg = str(exc.msg) if exc.msg else "malformed XML"
            raise TemplateError(f"malformed XML: {msg}", path=self.path, line=line) from None
        except (ValueError, etree.LxmlError) as exc:
            raise TemplateError(f"malformed XML: {exc}", path=self.path) from None
        self._refuse_entities(root)
        if root.tag not in ("KinematicModel", "KinematicModelTemplate"):
            raise self.err(f"root element is <{root.tag}>, expected <KinematicModel> or <KinematicModelTemplate>", root)

        params = self._parameters(root)
        segments = self._segments(root)
        markers = self._markers(root, {s.name for s in segments})
        sticks = self._sticks(root, {m.name for m in markers})
        version = (root.get("VERSION") or "").strip()
        layout = self._layout(root, version, segments)
        if not segments:
            self.warnings.append("the file has no segments (an empty model): it cannot be compiled or tracked")
        model = TemplateModel(
            name=Path(self.path).stem,
            path=self.path,
            layout=layout,
            model=(root.get("MODEL") or "").strip(),
            version=version,
            parameters=params,
            segments=segments,
            markers=markers,
            sticks=sticks,
        )
        check_model_names(model)
        values = model.parameter_values()
        self._stale_values(params, values)
        model = self._prefer_symbolic(model, values)
        self._check_resolves(model, values)
        self._check_symmetry(model, values)
        return dataclasses.replace(model, warnings=tuple(self.warnings))

    def _refuse_entities(self, root: etree._Element) -> None:
        docinfo = root.getroottree().docinfo
        dtd = docinfo.internalDTD
        if dtd is not None and any(True for _ in cast(Any, dtd).iterentities()):
            raise self.err("the document declares XML entities: refused (entity expansion is not allowed)")
        for el in root.iter():
            if isinstance(el, etree._Entity):
                raise self.err(f"entity reference {el.text!r}: refused (entity expansion is not allowed)", el)

    def _layout(self, root: etree._Element, version: str, segments: tuple[Segment, ...]) -> Layout:
        if root.tag == "KinematicModelTemplate":
            return Layout.DESCRIPTION
        if not segments:
            return Layout.EMPTY
        if version.startswith("3"):
            return Layout.NEXUS2
        if version.startswith("2"):
            return Layout.NEXUS1
        if any(s.joint.post_inverse for s in segments):
            return Layout.NEXUS2
        return Layout.LEGACY

    # ---------------------------------------------------------- parameters
    def _parameters(self, root: etree._Element) -> tuple[Parameter, ...]:
        out: list[Parameter] = []
        seen: dict[str, int | None] = {}
        for block in root.iterchildren("Parameters"):
            for el in block:
                if not isinstance(el.tag, str) or el.tag not in ("Parameter", "StaticParameter"):
                    continue
                name = self.need_name(el)
                if name in seen:
                    raise self.err(f"duplicate parameter {name!r} (first at line {seen[name]})", el)
                seen[name] = _line(el)
                if len(out) >= MAX_PARAMETERS:
                    raise self.err(f"more than {MAX_PARAMETERS} parameters", el)
                text = el.get("EXPRESSION")
                expr: Expr | None = None
                if text is not None and text.strip():
                    try:
                        expr = parse_expression(text.strip())
                    except ExpressionError as exc:
                        raise self.err(f"parameter {name!r} EXPRESSION: {exc.detail}", el) from None
                out.append(
                    Parameter(
                        name=name,
                        static=el.tag == "StaticParameter",
                        prior=self.num(el, "PRIOR"),
                        sd=self.num(el, "SD"),
                        value=self.num(el, "VALUE"),
                        expression=expr,
                        expression_text=text.strip() if expr is not None and text is not None else None,
                        quantity=(el.get("QUANTITY") or "").strip(),
                        line=_line(el),
                    )
                )
        return tuple(out)

    def _stale_values(self, params: tuple[Parameter, ...], values: dict[str, float]) -> None:
        for p in params:
            if p.expression is not None and p.value is not None:
                v = values[p.name]
                if not _agree(v, p.value):
                    self.warnings.append(
                        f"line {p.line}: parameter {p.name!r} stores VALUE={p.value:g} but its EXPRESSION "
                        f"{p.expression_text!r} gives {v:.6g}; the expression is used"
                    )

    # ---------------------------------------------------------- skeleton
    def _segments(self, root: etree._Element) -> tuple[Segment, ...]:
        out: list[Segment] = []
        seen: dict[str, int | None] = {}
        flat_parent: dict[str, tuple[str, etree._Element]] = {}
        for sk in root.iterchildren("Skeleton"):
            stack: list[tuple[etree._Element, str | None]] = [
                (c, None) for c in reversed(list(sk.iterchildren("Segment")))
            ]
            while stack:
                el, parent = stack.pop()
                name = self.need_name(el)
                if name in seen:
                    raise self.err(f"duplicate segment {name!r} (first at line {seen[name]})", el)
                seen[name] = _line(el)
                if len(out) >= MAX_SEGMENTS:
                    raise self.err(f"more than {MAX_SEGMENTS} segments", el)
                explicit = el.get("PARENT")
                if explicit is not None and explicit.strip():
                    if parent is not None:
                        raise self.err(f"segment {name!r} is nested in {parent!r} and names PARENT {explicit!r}", el)
                    flat_parent[name] = (explicit.strip(), el)
                out.append(self._segment(el, name, parent))
                stack.extend((c, name) for c in reversed(list(el.iterchildren("Segment"))))
        if flat_parent:
            out = self._resolve_flat(out, flat_parent)
        return tuple(out)

    def _resolve_flat(
        self, segs: list[Segment], flat_parent: dict[str, tuple[str, etree._Element]]
    ) -> list[Segment]:
        """Segments that name their PARENT instead of nesting: check references and cycles, sort."""
        by_name = {s.name: s for s in segs}
        for name, (par, el) in flat_parent.items():
            if par not in by_name:
                raise self.err(f"segment {name!r} names unknown PARENT {par!r}", el)
        parent_of = {s.name: (flat_parent[s.name][0] if s.name in flat_parent else s.parent) for s in segs}
        for name in parent_of:
            chain = [name]
            cur = parent_of[name]
            while cur is not None:
                if cur in chain:
                    where = flat_parent[name][1] if name in flat_parent else None
                    raise self.err(f"cycle in the segment tree: {' -> '.join([*chain, cur])}", where)
                chain.append(cur)
                cur = parent_of[cur]
        ordered: list[Segment] = []
        done: set[str] = set()

        def visit(n: str) -> None:
            if n in done:
                return
            p = parent_of[n]
            if p is not None:
                visit(p)
            s = by_name[n]
            if s.parent != p:
                s = Segment(name=s.name, parent=p, joint=s.joint, bounds=s.bounds, rgb=s.rgb, line=s.line)
            ordered.append(s)
            done.add(n)

        for s in segs:
            visit(s.name)
        return ordered

    def _segment(self, el: etree._Element, name: str, parent: str | None) -> Segment:
        joints = [c for c in el if isinstance(c.tag, str) and c.tag.startswith("Joint")]
        if not joints:
            raise self.err(f"segment {name!r} has no joint element", el)
        if len(joints) > 1:
            raise self.err(f"segment {name!r} has {len(joints)} joint elements", joints[1])
        jel = joints[0]
        if jel.tag not in JOINT_TAGS:
            raise self.err(f"segment {name!r}: unknown joint type <{jel.tag}>", jel)
        joint = self._joint(jel, el, name)
        bounds = self.vec(el, "BOUNDS", 6)
        if bounds is not None and all(is_constant(b) and abs(evaluate(b, {})) >= BOUNDS_SENTINEL for b in bounds):
            bounds = None
        return Segment(name=name, parent=parent, joint=joint, bounds=bounds, rgb=_rgb(el.get("RGB")), line=_line(el))

    def _joint(self, jel: etree._Element, seg_el: etree._Element, seg_name: str) -> Joint:
        jt = JOINT_TAGS[jel.tag]
        dof = jt.dof
        tmpl = next(jel.iterchildren("JointTemplate"), None)
        jname = (jel.get("NAME") or "").strip() or seg_name

        def pick(attr: str, n: int) -> tuple[Vec | None, Vec | None]:
            return self.vec(jel, attr, n), (self.vec(tmpl, attr, n) if tmpl is not None else None)

        # pre offset: joint PRE-*, else segment POSITION/ORIENTATION (legacy, description)
        pre_p, pre_p_t = pick("PRE-POSITION", 3)
        pre_o, pre_o_t = pick("PRE-ORIENTATION", 3)
        seg_p = self.vec(seg_el, "POSITION", 3)
        seg_o = self.vec(seg_el, "ORIENTATION", 3)
        if (pre_p is not None or pre_o is not None) and (seg_p is not None or seg_o is not None):
            raise self.err(
                f"segment {seg_name!r} has POSITION/ORIENTATION and its joint PRE-POSITION/PRE-ORIENTATION: "
                "give one of them",
                seg_el,
            )
        if pre_p is None and pre_p_t is None:
            pre_p = seg_p
        if pre_o is None and pre_o_t is None:
            pre_o = seg_o
        post_p, post_p_t = pick("POST-POSITION", 3)
        post_o, post_o_t = pick("POST-ORIENTATION", 3)
        ipost_p, ipost_p_t = pick("INVERSE-POST-POSITION", 3)
        ipost_o, ipost_o_t = pick("INVERSE-POST-ORIENTATION", 3)
        has_post = any(v is not None for v in (post_p, post_p_t, post_o, post_o_t))
        has_ipost = any(v is not None for v in (ipost_p, ipost_p_t, ipost_o, ipost_o_t))
        if has_post and has_ipost:
            raise self.err(f"joint {jname!r} has both POST- and INVERSE-POST- offsets", jel)
        if has_ipost:
            post_p, post_p_t, post_o, post_o_t = ipost_p, ipost_p_t, ipost_o, ipost_o_t

        axes: Vec = ()
        if jt == JointType.HINGE:
            a = self.vec(jel, "AXIS", 3)
            if a is None:
                raise self.err(f"JointHinge {jname!r} without AXIS", jel)
            axes = a
        elif jt == JointType.HARDYSPICER:
            a = self.vec(jel, "AXIS-PAIR", 6)
            if a is None:
                raise self.err(f"JointHardySpicer {jname!r} without AXIS-PAIR", jel)
            axes = a
        mean, mean_t = pick("MEAN", dof) if dof else (None, None)
        cov, cov_t = pick("COVARIANCE", dof * dof) if dof else (None, None)
        locks: tuple[float | None, ...] = (None,) * dof
        t_text = jel.get("T")
        has_t = t_text is not None
        if t_text is not None:
            toks = t_text.split()
            if len(toks) != dof:
                raise self.err(f"joint {jname!r} T: expected {dof} entries, found {len(toks)}", jel)
            lk: list[float | None] = []
            for tok in toks:
                if tok == "*":
                    lk.append(None)
                else:
                    try:
                        v = float(tok)
                    except ValueError:
                        raise self.err(f"joint {jname!r} T: {tok!r} is neither a number nor '*'", jel) from None
                    if not math.isfinite(v):
                        raise self.err(f"joint {jname!r} T: {tok!r} is not finite", jel)
                    lk.append(v)
            locks = tuple(lk)
        self._pending.append(
            {
                "PRE-POSITION": (pre_p, pre_p_t),
                "PRE-ORIENTATION": (pre_o, pre_o_t),
                "POST-POSITION": (post_p, post_p_t),
                "POST-ORIENTATION": (post_o, post_o_t),
            }
        )
        return Joint(
            name=jname,
            type=jt,
            pre_position=pre_p or pre_p_t or _ZERO3,
            pre_orientation=pre_o or pre_o_t or _ZERO3,
            post_position=post_p or post_p_t or _ZERO3,
            post_orientation=post_o or post_o_t or _ZERO3,
            post_inverse=has_ipost,
            axes=axes,
            mean=mean or mean_t or tuple(Num(0.0) for _ in range(dof)),
            covariance=cov or cov_t or (),
            locks=locks,
            has_t=has_t,
            symbolic_from_template=(),
            line=_line(jel),
        )

    # ---------------------------------------------------------- markers
    def _markers(self, root: etree._Element, segment_names: set[str]) -> tuple[Marker, ...]:
        out: list[Marker] = []
        seen: dict[str, int | None] = {}
        declared: dict[str, etree._Element] = {}
        for ms in root.iterchildren("MarkerSet"):
            for block in ms.iterchildren("Markers"):
                for el in block.iterchildren("Marker"):
                    name = self.need_name(el)
                    if name in seen:
                        raise self.err(f"duplicate marker {name!r} (first at line {seen[name]})", el)
                    seen[name] = _line(el)
                    if len(seen) > MAX_MARKERS:
                        raise self.err(f"more than {MAX_MARKERS} markers", el)
                    declared[name] = el
        targets: dict[str, etree._Element] = {}
        for t_el in self._iter_targets(root):
            mname = self.need_name(t_el, "MARKER")
            if mname not in declared:
                raise self.err(f"target refers to unknown marker {mname!r}", t_el)
            if mname in targets:
                raise self.err(f"duplicate target for marker {mname!r} (first at line {_line(targets[mname])})", t_el)
            targets[mname] = t_el
        for name, el in declared.items():
            tel: etree._Element | None = targets.get(name)
            src = tel if tel is not None else el
            seg = (src.get("SEGMENT") or "").strip()
            if tel is not None and not seg:
                seg = (el.get("SEGMENT") or "").strip()
            if not seg:
                raise self.err(f"marker {name!r} has no SEGMENT (neither inline nor in a <TargetSet>)", src)
            if seg not in segment_names:
                raise self.err(f"marker {name!r} refers to unknown segment {seg!r}", src)
            pos = self.vec(src, "POSITION", 3)
            if pos is None and tel is not None:
                pos = self.vec(el, "POSITION", 3)
            mt = next(el.iterchildren("MarkerTemplate"), None)
            pos_t = self.vec(mt, "POSITION", 3) if mt is not None else None
            if pos is None and pos_t is None:
                raise self.err(f"marker {name!r} has no POSITION", src)
            if pos is not None and pos_t is not None:
                self._marker_templates[name] = pos_t
            cov = self.vec(src, "COVARIANCE", 9)
            if cov is None and mt is not None:
                cov = self.vec(mt, "COVARIANCE", 9)
            weight = self.num(tel, "WEIGHT") if tel is not None else None
            status = (el.get("STATUS") or "").strip().lower()
            if status and status not in STATUSES:
                raise self.err(f"marker {name!r} STATUS {status!r} is not one of {', '.join(STATUSES)}", el)
            out.append(
                Marker(
                    name=name,
                    segment=seg,
                    position=pos if pos is not None else pos_t or _ZERO3,
                    covariance=cov or (),
                    weight=1.0 if weight is None else weight,
                    status=status,
                    radius=self.num(el, "RADIUS"),
                    rgb=_rgb(el.get("RGB")),
                    line=_line(src),
                )
            )
        return tuple(out)

    def _iter_targets(self, root: etree._Element) -> Iterator[etree._Element]:
        for ts in root.iter("TargetSet"):
            for block in ts.iterchildren("Targets"):
                yield from block.iterchildren("TargetLocalPointToWorldPoint")

    def _sticks(self, root: etree._Element, marker_names: set[str]) -> tuple[Stick, ...]:
        out: list[Stick] = []
        for ms in root.iterchildren("MarkerSet"):
            for block in ms.iterchildren("Sticks"):
                for el in block.iterchildren("Stick"):
                    m1 = self.need_name(el, "MARKER1")
                    m2 = self.need_name(el, "MARKER2")
                    for m in (m1, m2):
                        if m not in marker_names:
                            raise self.err(f"stick refers to unknown marker {m!r}", el)
                    rgb = _rgb(el.get("RGB"))
                    out.append(
                        Stick(
                            marker1=m1,
                            marker2=m2,
                            rgb1=_rgb(el.get("RGB1")) or rgb,
                            rgb2=_rgb(el.get("RGB2")) or rgb,
                            line=_line(el),
                        )
                    )
        return tuple(out)

    # ---------------------------------------------------------- symbolic preference
    def _prefer_symbolic(self, model: TemplateModel, values: dict[str, float]) -> TemplateModel:
        segs: list[Segment] = []
        for s, pend in zip(model.segments, self._pending, strict=True):
            j = s.joint
            chosen: dict[str, Vec] = {}
            taken: list[str] = []
            for attr, (stored, tmpl) in pend.items():
                if stored is None or tmpl is None or all(is_constant(e) for e in tmpl):
                    continue
                a = self._eval(model, tmpl, f"joint {j.name!r} <JointTemplate> {attr}", j.line, values)
                b = self._eval(model, stored, f"joint {j.name!r} {attr}", j.line, values)
                if all(_agree(x, y) for x, y in zip(a, b, strict=True)):
                    chosen[attr] = tmpl
                    taken.append(attr)
                else:
                    self.warnings.append(
                        f"line {j.line}: joint {j.name!r} {attr} is {_fmt(b)} but its <JointTemplate> gives "
                        f"{_fmt(a)} from the parameters; the stored value is used"
                    )
            if taken:
                j = Joint(
                    name=j.name,
                    type=j.type,
                    pre_position=chosen.get("PRE-POSITION", j.pre_position),
                    pre_orientation=chosen.get("PRE-ORIENTATION", j.pre_orientation),
                    post_position=chosen.get("POST-POSITION", j.post_position),
                    post_orientation=chosen.get("POST-ORIENTATION", j.post_orientation),
                    post_inverse=j.post_inverse,
                    axes=j.axes,
                    mean=j.mean,
                    covariance=j.covariance,
                    locks=j.locks,
                    has_t=j.has_t,
                    symbolic_from_template=tuple(taken),
                    line=j.line,
                )
                s = Segment(name=s.name, parent=s.parent, joint=j, bounds=s.bounds, rgb=s.rgb, line=s.line)
            segs.append(s)
        marks: list[Marker] = []
        for m in model.markers:
            tmpl = self._marker_templates.get(m.name)
            if tmpl is not None and not all(is_constant(e) for e in tmpl):
                a = self._eval(model, tmpl, f"marker {m.name!r} <MarkerTemplate> POSITION", m.line, values)
                b = self._eval(model, m.position, f"marker {m.name!r} POSITION", m.line, values)
                if all(_agree(x, y) for x, y in zip(a, b, strict=True)):
                    m = Marker(
                        name=m.name,
                        segment=m.segment,
                        position=tmpl,
                        covariance=m.covariance,
                        weight=m.weight,
                        status=m.status,
                        radius=m.radius,
                        rgb=m.rgb,
                        line=m.line,
                    )
                else:
                    self.warnings.append(
                        f"line {m.line}: marker {m.name!r} POSITION is {_fmt(b)} but its <MarkerTemplate> gives "
                        f"{_fmt(a)} from the parameters; the stored value is used"
                    )
            marks.append(m)
        return dataclasses.replace(model, segments=tuple(segs), markers=tuple(marks))

    def _check_symmetry(self, model: TemplateModel, values: dict[str, float]) -> None:
        """Warn about a left/right marker pair placed the other way round (``symmetry``)."""
        self.warnings.extend(model_pair_warnings(model, values))

    def _eval(self, model: TemplateModel, vec: Vec, what: str, line: int | None, values: dict[str, float]) -> tuple[float, ...]:
        return model.resolve(vec, values, what=what, line=line)

    def _check_resolves(self, model: TemplateModel, values: dict[str, float]) -> None:
        for s in model.segments:
            j = s.joint
            for attr, vec in (
                ("PRE-POSITION", j.pre_position),
                ("PRE-ORIENTATION", j.pre_orientation),
                ("POST-POSITION", j.post_position),
                ("POST-ORIENTATION", j.post_orientation),
                ("MEAN", j.mean),
                ("COVARIANCE", j.covariance),
            ):
                nums = model.resolve(vec, values, what=f"joint {j.name!r} {attr}", line=j.line)
                if not all(math.isfinite(x) for x in nums):
                    raise TemplateError(f"joint {j.name!r} {attr} is not finite", path=self.path, line=j.line)
            ax = model.resolve(j.axes, values, what=f"joint {j.name!r} AXIS", line=j.line)
            for k in range(0, len(ax), 3):
                n = math.sqrt(sum(x * x for x in ax[k : k + 3]))
                if not (math.isfinite(n) and n > 1e-9):
                    raise TemplateError(f"joint {j.name!r} AXIS is zero or not finite", path=self.path, line=j.line)
        for m in model.markers:
            nums = model.resolve(m.position, values, what=f"marker {m.name!r} POSITION", line=m.line)
            nums += model.resolve(m.covariance, values, what=f"marker {m.name!r} COVARIANCE", line=m.line)
            if not all(math.isfinite(x) for x in nums):
                raise TemplateError(f"marker {m.name!r} POSITION/COVARIANCE is not finite", path=self.path, line=m.line)


def _agree(a: float, b: float) -> bool:
    return abs(a - b) <= AGREE_ABS + AGREE_REL * max(abs(a), abs(b))


def _fmt(v: tuple[float, ...]) -> str:
    return "(" + ", ".join(f"{x:.6g}" for x in v) + ")"

