"""The template parser on every real file (counts pinned) and on bad input (each a TemplateError)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import shared_data
from vststream.errors import ExpressionError, TemplateError
from vststream.kinematics import JointType, compile
from vststream.template import Layout, load, parse_bytes
from vststream.template.parser import MAX_TEMPLATE_BYTES

FIXTURES = Path(__file__).parent / "fixtures" / "templates"

# file, layout, parameters, segments, markers, sticks, joint types
REAL_FILES = [
    ("cadop-pyCGM/59993_Frame_SM.vsk", "nexus1", 112, 19, 35, 54, {"BALL": 10, "DUMMY": 2, "FREE": 3, "HARDYSPICER": 4}),
    ("cadop-pyCGM/RoboSM.vsk", "nexus1", 112, 19, 35, 54, {"BALL": 10, "DUMMY": 2, "FREE": 3, "HARDYSPICER": 4}),
    ("cadop-pyCGM/Sample_SM.vsk", "nexus1", 112, 19, 35, 54, {"BALL": 10, "DUMMY": 2, "FREE": 3, "HARDYSPICER": 4}),
    ("dartsim-dart/Nick01.vsk", "legacy", 169, 30, 53, 73, {"BALL": 18, "DUMMY": 5, "FREE": 1, "HINGE": 6}),
    ("dartsim-dart/empty.vsk", "empty", 0, 0, 0, 0, {}),
    ("dartsim-dart/inertia_mass.vsk", "legacy", 0, 2, 0, 0, {"FREE": 1, "HINGE": 1}),
    ("pyCGM2-official/PlugInGait_LowerBody_Ai.vst", "nexus2", 69, 9, 16, 26, {"BALL": 4, "DUMMY": 2, "FREE": 1, "HINGE": 2}),
    ("pyCGM2/pyCGM2-FullBody_CGM1_KADmed.vst", "nexus2", 160, 22, 47, 64, {"BALL": 10, "DUMMY": 5, "FREE": 1, "HARDYSPICER": 2, "HINGE": 4}),
    ("pyCGM2/pyCGM2-FullBody_CGM1_medial.vst", "nexus2", 148, 22, 43, 62, {"BALL": 10, "DUMMY": 5, "FREE": 1, "HARDYSPICER": 2, "HINGE": 4}),
    ("pyCGM2/pyCGM2-FullBody_CGM21.vst", "nexus2", 148, 22, 43, 62, {"BALL": 10, "DUMMY": 5, "FREE": 1, "HARDYSPICER": 2, "HINGE": 4}),
    ("pyCGM2/pyCGM2-FullBody_CGM22.vst", "nexus2", 148, 22, 43, 62, {"BALL": 10, "DUMMY": 5, "FREE": 1, "HARDYSPICER": 2, "HINGE": 4}),
    ("pyCGM2/pyCGM2-FullBody_CGM23.vst", "nexus2", 172, 22, 51, 71, {"BALL": 10, "DUMMY": 5, "FREE": 1, "HARDYSPICER": 2, "HINGE": 4}),
    ("pyCGM2/pyCGM2-FullBody_CGM24.vst", "nexus2", 190, 22, 57, 89, {"BALL": 10, "DUMMY": 5, "FREE": 1, "HARDYSPICER": 2, "HINGE": 4}),
    ("pyCGM2/pyCGM2-FullBody_CGM25.vst", "nexus2", 202, 22, 55, 83, {"BALL": 10, "DUMMY": 5, "FREE": 1, "HARDYSPICER": 2, "HINGE": 4}),
    ("pyCGM2/pyCGM2-FullBody_CGM25_PIG.vst", "nexus2", 202, 22, 61, 98, {"BALL": 10, "DUMMY": 5, "FREE": 1, "HARDYSPICER": 2, "HINGE": 4}),
    ("pyCGM2/pyCGM2-LowerLimb_CGM1_KADmed.vst", "nexus2", 94, 9, 24, 36, {"BALL": 4, "DUMMY": 2, "FREE": 1, "HINGE": 2}),
    ("pyCGM2/pyCGM2-LowerLimb_CGM1_medial.vst", "nexus2", 81, 9, 20, 34, {"BALL": 4, "DUMMY": 2, "FREE": 1, "HINGE": 2}),
    ("pyCGM2/pyCGM2-LowerLimb_CGM21.vst", "nexus2", 81, 9, 20, 34, {"BALL": 4, "DUMMY": 2, "FREE": 1, "HINGE": 2}),
    ("pyCGM2/pyCGM2-LowerLimb_CGM22.vst", "nexus2", 81, 9, 20, 34, {"BALL": 4, "DUMMY": 2, "FREE": 1, "HINGE": 2}),
    ("pyCGM2/pyCGM2-LowerLimb_CGM23.vst", "nexus2", 105, 9, 28, 44, {"BALL": 4, "DUMMY": 2, "FREE": 1, "HINGE": 2}),
    ("pyCGM2/pyCGM2-LowerLimb_CGM24.vst", "nexus2", 123, 9, 34, 62, {"BALL": 4, "DUMMY": 2, "FREE": 1, "HINGE": 2}),
]


@pytest.mark.parametrize(("rel", "layout", "n_par", "n_seg", "n_mark", "n_stick", "joints"), REAL_FILES,
                         ids=[r[0] for r in REAL_FILES])
def test_real_file_counts(rel: str, layout: str, n_par: int, n_seg: int, n_mark: int, n_stick: int,
                          joints: dict[str, int]) -> None:
    m = load(shared_data(f"vst/{rel}"))
    assert m.layout == Layout(layout)
    assert (len(m.parameters), len(m.segments), len(m.markers), len(m.sticks)) == (n_par, n_seg, n_mark, n_stick)
    assert dict(Counter(s.joint.type.name for s in m.segments)) == joints
    values = m.parameter_values()
    assert len(values) == n_par
    if n_seg:
        skel = compile(m)
        assert skel.n_segments == n_seg and skel.n_markers == n_mark
        assert skel.n_dof == sum(JointType[k].dof * v for k, v in joints.items())
        assert np.isfinite(skel.marker_local).all()


def test_every_real_file_is_pinned() -> None:
    root = shared_data("vst")
    found = sorted(str(p.relative_to(root)) for p in root.rglob("*.vs[tk]"))
    assert found == sorted(r[0] for r in REAL_FILES)


def test_empty_model_parses_and_refuses_to_compile() -> None:
    m = load(shared_data("vst/dartsim-dart/empty.vsk"))
    assert m.layout is Layout.EMPTY and m.segments == ()
    assert any("no segments" in w for w in m.warnings)
    with pytest.raises(TemplateError, match="no segments"):
        compile(m)


def test_nexus1_expression_chain_and_stale_values() -> None:
    m = load(shared_data("vst/cadop-pyCGM/59993_Frame_SM.vsk"))
    v = m.parameter_values()
    assert v["MeanLegLength"] == pytest.approx((v["LeftLegLength"] + v["RightLegLength"]) / 2)
    assert v["C"] == pytest.approx(v["MeanLegLength"] * 0.115 - 15.3)
    assert v["HJCy"] == pytest.approx(v["InterAsisDistance"] / 2 - v["C"] * np.sin(v["Theta"]))
    assert any("'MeanLegLength' stores VALUE=0" in w for w in m.warnings)
    # overrides re-resolve the chain
    v2 = m.parameter_values({"LeftLegLength": v["LeftLegLength"] + 100})
    assert v2["MeanLegLength"] == pytest.approx(v["MeanLegLength"] + 50)


def test_nexus1_symbolic_marker_positions_follow_parameters() -> None:
    m = load(shared_data("vst/cadop-pyCGM/Sample_SM.vsk"))
    lfhd = m.marker("LFHD")
    assert str(lfhd.position[1]) == "HEADy"  # the <MarkerTemplate> form was kept
    skel = compile(m, {"HEADy": 80.0})
    np.testing.assert_allclose(skel.marker_local[skel.marker_index("LFHD")], [0.0, 80.0, 0.0])
    np.testing.assert_allclose(skel.marker_local[skel.marker_index("RFHD")], [0.0, -80.0, 0.0])
    head = m.segment("Head").joint
    assert "PRE-POSITION" in head.symbolic_from_template
    thorax = m.segment("Thorax")
    assert thorax.parent == "Pelvis" and thorax.joint.type is JointType.FREE
    clav = m.segment("LeftClavicle").joint
    assert clav.locks == (0.0, 0.0, None)


def test_nexus2_targets_quoted_names_and_stale_joint_warning() -> None:
    m = load(shared_data("vst/pyCGM2/pyCGM2-FullBody_CGM1_KADmed.vst"))
    quoted = [mk for mk in m.markers if any("_x" in str(e) for e in mk.position)]
    assert quoted, "quoted parameter names in TargetSet positions"
    off = load(shared_data("vst/pyCGM2-official/PlugInGait_LowerBody_Ai.vst"))
    assert any("Root_L_Femur" in w and "stored value is used" in w for w in off.warnings)
    skel = compile(off)
    # the stored (calibrated) number is used where the template disagrees
    np.testing.assert_allclose(skel.pre_t[skel.segment_index("L_Femur")], [95.412747943752848, 0, 0])
    assert set(skel.marker_status) == {"required"}
    assert off.sticks[0].rgb1 == (0, 0, 255)


def test_legacy_sentinel_bounds_and_negated_names() -> None:
    m = load(shared_data("vst/dartsim-dart/Nick01.vsk"))
    assert m.segment("L_Toe_End").bounds is None
    assert m.segment("Hips").bounds is not None
    skel = compile(m)
    v = m.parameter_values()
    np.testing.assert_allclose(skel.pre_t[skel.segment_index("RightUpLeg")], [-v["HipWidth"], 0, 0])


def test_description_layout_fixture() -> None:
    m = load(FIXTURES / "description_layout.vst")
    assert m.layout is Layout.DESCRIPTION
    assert [s.name for s in m.segments] == ["Pelvis", "RThigh", "RShank", "RFoot"]
    assert m.segment("Pelvis").bounds is None
    skel = compile(m)
    np.testing.assert_allclose(skel.marker_local[skel.marker_index("RANK")], [20.0, -50.0, -400.0])
    np.testing.assert_allclose(skel.marker_local[skel.marker_index("RTOE")], [130.0, 0.0, -60.0])
    np.testing.assert_allclose(skel.pre_t[skel.segment_index("RShank")], [0, 0, -420.0])  # PRIOR when no VALUE
    assert skel.marker_status == ("required", "required", "optional", "", "constraint", "")
    foot = skel.segment_index("RFoot")
    d0 = int(skel.dof_start[foot])
    assert skel.dof_locked[d0] and not skel.dof_locked[d0 + 1]
    np.testing.assert_allclose(skel.covariance[d0 : d0 + 2, d0 : d0 + 2], [[0.2, 0.0], [0.0, 0.1]])
    np.testing.assert_allclose(skel.marker_covariance[skel.marker_index("LASI")], np.eye(3))
    np.testing.assert_array_equal(skel.sticks, [[0, 1], [3, 4]])


# ------------------------------------------------------------------ bad input

PASSWD = Path("/etc/passwd").read_text(errors="replace") if Path("/etc/passwd").exists() else "root:x:0:0"


@pytest.mark.parametrize("name", ["billion_laughs.vsk", "xxe.vsk", "xxe_parameter.vsk"])
def test_entities_are_refused(name: str) -> None:
    with pytest.raises(TemplateError, match="entit") as info:
        load(FIXTURES / name)
    assert "root:" not in str(info.value)
    assert name in str(info.value)


def test_external_dtd_is_refused_unread() -> None:
    with pytest.raises(TemplateError, match="DOCTYPE") as info:
        load(FIXTURES / "xxe_dtd.vsk")
    for line in PASSWD.splitlines()[:5]:
        if line.strip():
            assert line not in str(info.value)


def _doc(skeleton: str, markers: str = "", params: str = "") -> bytes:
    return (
        f'<?xml version="1.0"?>\n<KinematicModel>\n<Parameters>{params}</Parameters>\n'
        f"<Skeleton>\n{skeleton}\n</Skeleton>\n<MarkerSet><Markers>\n{markers}\n</Markers></MarkerSet>\n</KinematicModel>\n"
    ).encode()


ROOT = '<Segment NAME="Root" POSITION="0 0 0" ORIENTATION="0 0 0"><JointFree/>{}</Segment>'


@pytest.mark.parametrize(
    ("data", "message", "line"),
    [
        (b"<KinematicModel><Skeleton>", "malformed XML", 1),
        (b"", "empty file", None),
        (b"<Other/>", "root element is <Other>", 1),
        (_doc(ROOT.format(""), '<Marker NAME="M" SEGMENT="Pelvs" POSITION="0 0 0"/>'),
         "marker 'M' refers to unknown segment 'Pelvs'", 8),
        (_doc(ROOT.format('<Segment NAME="A" POSITION="0 0 0"><JointBall COVARIANCE="1 0 0 0 1"/></Segment>')),
         "COVARIANCE: expected 9 values, found 5", 5),
        (_doc(ROOT.format('<Segment NAME="Root" POSITION="0 0 0"><JointDummy/></Segment>')),
         "duplicate segment 'Root'", 5),
        (_doc(ROOT.format(""), '<Marker NAME="M" SEGMENT="Root" POSITION="0 0 0"/>\n<Marker NAME="M" SEGMENT="Root" POSITION="1 0 0"/>'),
         "duplicate marker 'M'", 9),
        (_doc(ROOT.format(""), params='<Parameter NAME="A" VALUE="1"/><Parameter NAME="A" VALUE="2"/>'),
         "duplicate parameter 'A'", 3),
        (_doc(ROOT.format(""), '<Marker NAME="M" SEGMENT="Root" POSITION="0 Nope 0"/>'),
         "unknown parameter 'Nope'", 8),
        (_doc(ROOT.format(""), params='<StaticParameter NAME="A" EXPRESSION="B + 1"/><StaticParameter NAME="B" EXPRESSION="2 * A"/>'),
         "cyclic expression A -> B -> A", 3),
        (_doc(ROOT.format(""), params='<StaticParameter NAME="A" EXPRESSION="( 1 + "/>'), "EXPRESSION", 3),
        (_doc(ROOT.format('<Segment NAME="A" POSITION="0 0 0"><JointHinge/></Segment>')), "without AXIS", 5),
        (_doc(ROOT.format('<Segment NAME="A" POSITION="0 0 0"><JointBall T="* *"/></Segment>')),
         "T: expected 3 entries, found 2", 5),
        (_doc(ROOT.format('<Segment NAME="A" POSITION="0 0 0"><JointHinge AXIS="0 0 0"/></Segment>')),
         "AXIS is zero", 5),
        (_doc(ROOT.format('<Segment NAME="A" POSITION="0 0 0"><JointSlider/></Segment>')),
         "unknown joint type <JointSlider>", 5),
        (_doc('<Segment NAME="A" PARENT="B"><JointBall/></Segment><Segment NAME="B" PARENT="A"><JointBall/></Segment>'),
         "cycle in the segment tree", None),
        (_doc(ROOT.format(""), '<Marker NAME="M" SEGMENT="Root" POSITION="0 0 0" STATUS="maybe"/>'), "STATUS 'maybe'", 8),
    ],
)
def test_bad_input_names_file_line_and_element(data: bytes, message: str, line: int | None) -> None:
    with pytest.raises(TemplateError) as info:
        parse_bytes(data, "Bad.vsk")
    text = str(info.value)
    assert text.startswith("Bad.vsk"), text
    assert message in text, text
    if line is not None:
        assert f"line {line}" in text, text


def test_cycle_is_an_expression_error() -> None:
    with pytest.raises(ExpressionError):
        parse_bytes(_doc(ROOT.format(""), params='<StaticParameter NAME="A" EXPRESSION="A"/>'), "Self.vsk")


def test_size_limit_checked_before_parsing(tmp_path: Path) -> None:
    big = tmp_path / "big.vsk"
    with big.open("wb") as f:
        f.truncate(MAX_TEMPLATE_BYTES + 1)
    with pytest.raises(TemplateError, match="limit"):
        load(big)
    with pytest.raises(TemplateError, match="cannot read"):
        load(tmp_path / "missing.vsk")


@pytest.mark.parametrize("rel", ["cadop-pyCGM/Sample_SM.vsk", "pyCGM2/pyCGM2-FullBody_CGM25_PIG.vst", "dartsim-dart/Nick01.vsk"])
def test_truncated_real_files(rel: str) -> None:
    data = shared_data(f"vst/{rel}").read_bytes()
    for frac in (0.05, 0.3, 0.5, 0.77, 0.999):
        with pytest.raises(TemplateError, match="malformed XML"):
            parse_bytes(data[: int(len(data) * frac)], rel)
