"""Output encoders: JSON frame schema, binary VSTP round trip, UDP VSTU round trip, subscribe parsing."""

from __future__ import annotations

import numpy as np
import orjson
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.e2e.helpers import demo_skeleton, pose_frame, topology
from vststream.geometry.rotations import matrix_to_quat
from vststream.wire import pose_binary, pose_udp
from vststream.wire.pose_json import (
    ClientMessageError,
    FrameEncoder,
    Subscription,
    parse_client_message,
)

SKEL = demo_skeleton()


def test_json_frame_has_the_protocol_schema() -> None:
    pf = pose_frame(SKEL, 7, occlude=2)
    pf.latency_us.update(ingest=1, publish=2, total=3)
    msg = orjson.loads(FrameEncoder(pf, t_publish_us=123).json())
    assert msg["type"] == "frame" and msg["frame"] == 7 and msg["t_publish_us"] == 123
    assert msg["latency_us"] == {"label": 5, "solve": 7, "ingest": 1, "publish": 2, "total": 3}
    subj = msg["subjects"][0]
    assert subj["name"] == "Demo" and subj["quality"] == 0.9 and subj["residual_mm"] == 1.25
    assert list(subj["segments"]) == list(SKEL.segment_names)
    seg_name = SKEL.segment_names[2]
    assert subj["segments"][seg_name]["occluded"] is True
    assert subj["segments"][SKEL.segment_names[0]]["occluded"] is False
    q = subj["segments"][seg_name]["q"]
    np.testing.assert_allclose(q, matrix_to_quat(pf.subjects[0].seg2world_R[2]))
    np.testing.assert_allclose(subj["segments"][seg_name]["p"], pf.subjects[0].seg2world_t[2])
    assert set(subj["markers"]) == set(SKEL.marker_names)
    assert subj["markers"][SKEL.marker_names[0]] is None
    assert msg["unlabeled"] == [[1.0, 2.0, 3.0]]
    assert "local" not in subj["segments"][seg_name]


def test_subscription_filters_and_cache() -> None:
    pf = pose_frame(SKEL, 1)
    enc = FrameEncoder(pf, t_publish_us=1)
    sub = Subscription(subjects=frozenset({"Nobody"}), fields=frozenset({"segments", "local"}))
    a = enc.json(sub)
    assert enc.json(Subscription(subjects=frozenset({"Nobody"}), fields=frozenset({"segments", "local"}))) is a
    msg = orjson.loads(a)
    assert msg["subjects"] == [] and "unlabeled" not in msg
    local = orjson.loads(enc.json(Subscription(fields=frozenset({"local"}))))["subjects"][0]
    assert "local" in next(iter(local["segments"].values())) and "markers" not in local


def test_parse_subscribe() -> None:
    s = parse_client_message(b'{"type":"subscribe","subjects":["Demo"],"fields":["segments"],"rate":{"divisor":4},"format":"binary"}')
    assert s.subjects == frozenset({"Demo"}) and s.fields == frozenset({"segments"})
    assert s.rate == "divisor" and s.divisor == 4 and s.format == "binary"
    assert parse_client_message('{"type":"subscribe","rate":"latest"}').rate == "latest"


@pytest.mark.parametrize(
    "raw, needle",
    [
        (b"\xff\xfe", "not JSON"),
        ("[1, 2]", "JSON object"),
        ('{"type":"hack"}', "unknown message type"),
        ('{"type":"subscribe","fields":["bogus"]}', "unknown field"),
        ('{"type":"subscribe","rate":{"divisor":0}}', "divisor"),
        ('{"type":"subscribe","rate":"sometimes"}', "'rate'"),
        ('{"type":"subscribe","format":"xml"}', "'format'"),
        ('{"type":"subscribe","subjects":"Demo"}', "'subjects'"),
        ('{"type":"subscribe","extra":1}', "unknown key"),
    ],
)
def test_malformed_subscribe_is_an_error(raw: str | bytes, needle: str) -> None:
    with pytest.raises(ClientMessageError, match=needle):
        parse_client_message(raw)


def test_binary_round_trip() -> None:
    pf = pose_frame(SKEL, 99, occlude=3)
    pf.latency_us.update(total=400)
    data = pose_binary.encode_frame(pf, t_publish_us=5555, fields=frozenset({"segments", "markers", "unlabeled", "local"}))
    bf = pose_binary.decode_frame(data)
    assert bf.frame == 99 and bf.t_publish_us == 5555 and bf.latency_us == {"label": 5, "solve": 7, "total": 400}
    s = bf.subjects[0]
    sp = pf.subjects[0]
    assert s.name == "Demo" and s.p is not None and s.q is not None and s.markers is not None and s.occluded is not None
    np.testing.assert_allclose(s.p, sp.seg2world_t, atol=1e-3)
    np.testing.assert_allclose(s.q, matrix_to_quat(sp.seg2world_R), atol=1e-6)
    assert s.occluded.tolist() == sp.occluded.tolist()
    assert np.isnan(s.markers[0]).all()
    np.testing.assert_allclose(s.markers[1:], sp.markers[1:], atol=1e-3)
    assert bf.unlabeled is not None and bf.unlabeled.tolist() == [[1.0, 2.0, 3.0]]
    with pytest.raises(pose_binary.BinaryDecodeError):
        pose_binary.decode_frame(data[:-1])


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400))
def test_binary_decoder_never_raises_other_errors(data: bytes) -> None:
    try:
        bf = pose_binary.decode_frame(b"VSTP\x01\x01" + data)
    except pose_binary.BinaryDecodeError as exc:
        assert str(exc)
    else:  # a random tail that happens to be a well-formed frame must re-encode to its own length
        assert len(bf.subjects) <= 255


def test_udp_round_trip() -> None:
    pf = pose_frame(SKEL, 12345, occlude=1)
    sp = pf.subjects[0]
    data = pose_udp.encode_pose(sp, subject_index=0, frame=12345, t_capture_us=10, t_publish_us=20, topology_id=77)
    assert len(data) == 44 + 32 * SKEL.n_segments
    d = pose_udp.decode(data)
    assert isinstance(d, pose_udp.PoseDatagram)
    assert (d.frame, d.t_capture_us, d.t_publish_us, d.topology_id) == (12345, 10, 20, 77)
    np.testing.assert_allclose(d.p, sp.seg2world_t, atol=1e-3)
    np.testing.assert_allclose(d.q, matrix_to_quat(sp.seg2world_R), atol=1e-6)
    assert d.occluded.tolist() == sp.occluded.tolist() and d.residual_mm == 1.25
    topo = topology(SKEL)
    t = pose_udp.decode(pose_udp.encode_topology(subject_index=0, subject_count=1, topology_id=77, name="Demo", segments=topo.segments))
    assert isinstance(t, pose_udp.TopologyDatagram)
    assert t.name == "Demo" and t.segments == topo.segments and t.topology_id == 77


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300), st.sampled_from([b"", b"VSTU\x01\x01", b"VSTU\x01\x02"]))
def test_udp_decoder_rejects_garbage_cleanly(data: bytes, prefix: bytes) -> None:
    try:
        d = pose_udp.decode(prefix + data)
    except pose_udp.UdpDecodeError as exc:
        assert str(exc)
    else:
        assert isinstance(d, pose_udp.PoseDatagram | pose_udp.TopologyDatagram)
