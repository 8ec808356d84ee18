"""VSTM over CAN: round trips, lost / duplicated / reordered / foreign CAN frames, the DBC file."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from vststream.frames import NO_ID
from vststream.wire import can_frames as cf

DBC = Path(__file__).resolve().parent.parent / "docs" / "vststream.dbc"

coord = st.floats(min_value=-cf.RANGE_MM, max_value=cf.RANGE_MM, allow_nan=False)


def _pts(i: int, n: int = 6) -> np.ndarray:
    rng = np.random.default_rng(i)
    return rng.uniform(-10_000, 10_000, (n, 3))


def _feed(asm: cf.CanFrameAssembler, msgs: list[tuple[int, bytes]]) -> list[cf.CanAssembled]:
    out: list[cf.CanAssembled] = []
    for aid, data in msgs:
        out += asm.feed(aid, data, True)
    return out


def test_resolution_and_range_meet_the_contract() -> None:
    assert cf.RESOLUTION_MM <= 0.1
    assert cf.RANGE_MM >= 10_000.0


@given(
    hnp.arrays(np.float64, st.tuples(st.integers(0, 50), st.just(3)), elements=coord),
    st.integers(0, 2**32 - 1),
    st.integers(0, 2**64 - 1),
    st.booleans(),
)
def test_random_frames_round_trip_within_quantisation(
    pts: np.ndarray, frame: int, t: int, with_ids: bool
) -> None:
    ids = np.arange(len(pts)) * 3 if with_ids else None
    msgs = cf.encode_can(pts, frame=frame, t_capture_us=t, ids=ids)
    assert all(len(d) == 8 and aid < 2**29 for aid, d in msgs)
    out = _feed(cf.CanFrameAssembler(), msgs)
    assert len(out) == 1
    got = out[0]
    assert got.frame == frame and got.t_capture_us == t
    assert np.abs(got.points - pts).max(initial=0.0) <= cf.RESOLUTION_MM / 2 + 1e-9
    np.testing.assert_array_equal(got.points, cf.quantise(pts))
    if with_ids:
        assert got.ids is not None and got.ids.tolist() == (np.arange(len(pts)) * 3).tolist()
    else:
        assert got.ids is None


def test_lost_can_frame_drops_that_capture_frame_and_the_next_is_clean() -> None:
    asm = cf.CanFrameAssembler()
    f1 = cf.encode_can(_pts(1), frame=1)
    f2 = cf.encode_can(_pts(2), frame=2)
    f3 = cf.encode_can(_pts(3), frame=3)
    del f2[4]  # one point of frame 2 lost
    out = _feed(asm, f1 + f2 + f3)
    assert [o.frame for o in out] == [1, 3]
    assert asm.counters.lost == 1
    np.testing.assert_array_equal(out[1].points, cf.quantise(_pts(3)))


def test_lost_header_is_detected() -> None:
    asm = cf.CanFrameAssembler()
    f2 = cf.encode_can(_pts(2), frame=2)[1:]
    out = _feed(asm, f2 + cf.encode_can(_pts(3), frame=3))
    assert [o.frame for o in out] == [3]
    assert asm.counters.lost == 1


def test_duplicates_are_ignored_and_counted() -> None:
    asm = cf.CanFrameAssembler()
    f1 = cf.encode_can(_pts(1), frame=1, ids=range(6))
    dup = [*f1[:3], f1[2], f1[0], *f1[3:], f1[5], f1[-1]]
    out = _feed(asm, dup + cf.encode_can(_pts(2), frame=2))
    assert [o.frame for o in out] == [1, 2]
    assert asm.counters.duplicates == 2 and asm.counters.stale == 2 and asm.counters.lost == 0


def test_out_of_order_within_and_across_frames() -> None:
    rng = random.Random(5)
    asm = cf.CanFrameAssembler()
    f1 = cf.encode_can(_pts(1), frame=1)
    f2 = cf.encode_can(_pts(2), frame=2)
    rng.shuffle(f1)
    rng.shuffle(f2)
    # a late point of frame 1 arrives after frame 2 began: still assembled, frame 1 first
    mixed = f1[:-1] + f2[:3] + f1[-1:] + f2[3:]
    out = _feed(asm, mixed)
    assert [o.frame for o in out] == [1, 2]
    np.testing.assert_array_equal(out[0].points, cf.quantise(_pts(1)))


def test_points_from_another_frame_never_mix() -> None:
    asm = cf.CanFrameAssembler()
    f1 = cf.encode_can(_pts(1), frame=1)
    f2 = cf.encode_can(_pts(2), frame=2)
    # frame 2's point 0 replaces frame 1's point 0: frame 1 can never complete with it
    spliced = [f1[0], f1[1], f2[2], *f1[3:]]
    out = _feed(asm, spliced + f2)
    assert [o.frame for o in out] == [2]
    np.testing.assert_array_equal(out[0].points, cf.quantise(_pts(2)))
    assert asm.counters.lost == 1


def test_foreign_and_short_frames_are_counted() -> None:
    asm = cf.CanFrameAssembler()
    assert asm.feed(0x123, b"\x00" * 8, False) == []
    assert asm.feed(0x0100_0000, b"\x00" * 8, True) == []
    aid, data = cf.encode_can(_pts(1), frame=1)[0]
    assert asm.feed(aid, data[:5], True) == []
    assert asm.counters.foreign == 2 and asm.counters.corrupt == 1


def test_a_stray_piece_never_turns_the_next_real_frame_away() -> None:
    """A corrupt HEADER opens no slot; a stray POINT opens one that, dropped, does not mark its
    frame10 as done: the real frame that later uses that frame10 is assembled. (Found by the
    property test below: a zero HEADER for frame10 673 made frame 100 001 stale.)"""
    asm = cf.CanFrameAssembler()
    corrupt_header = (cf.CAN_ID_PREFIX << 24) | (673 << 12)  # frame number 0 in the payload: corrupt
    assert asm.feed(corrupt_header, b"\x00" * 8, True) == []
    assert asm.open_frames == 0 and asm.counters.corrupt == 1
    stray_point = cf.make_id(cf.Kind.POINT, 100_002, 0)  # frame10 of 100 002, nothing else follows
    assert asm.feed(stray_point, b"\x00" * 8, True) == []
    out = _feed(asm, cf.encode_can(_pts(9), frame=100_000))
    out += _feed(asm, cf.encode_can(_pts(10), frame=100_001))
    out += _feed(asm, cf.encode_can(_pts(11), frame=100_002))
    assert [o.frame for o in out] == [100_000, 100_001, 100_002]
    assert asm.counters.lost == 1  # the stray piece's slot


@settings(max_examples=200)
@given(st.lists(st.tuples(st.integers(0, 2**29 - 1), st.binary(max_size=8), st.booleans()), max_size=300))
def test_random_can_frames_never_raise_and_stay_bounded(msgs: list[tuple[int, bytes, bool]]) -> None:
    asm = cf.CanFrameAssembler()
    # bias toward our prefix so the assembler's state machine is exercised
    for aid, data, ext in msgs:
        asm.feed((cf.CAN_ID_PREFIX << 24) | (aid & 0xFFFFFF) if ext else aid, data, ext)
        assert asm.open_frames <= cf.MAX_OPEN_FRAMES
    out = _feed(asm, cf.encode_can(_pts(9), frame=100_000))
    out += _feed(asm, cf.encode_can(_pts(10), frame=100_001))
    assert out[-1].frame == 100_001


def test_zero_points_and_no_id_padding() -> None:
    out = _feed(cf.CanFrameAssembler(), cf.encode_can(np.zeros((0, 3)), frame=7, t_capture_us=5))
    assert len(out) == 1 and out[0].points.shape == (0, 3)
    out = _feed(cf.CanFrameAssembler(), cf.encode_can(_pts(1, 5), frame=7, ids=[1, 2, 3, 4, NO_ID]))
    assert out[0].ids is not None and out[0].ids.tolist() == [1, 2, 3, 4, NO_ID]


def test_out_of_range_points_are_left_out_by_the_sender() -> None:
    msgs = cf.encode_can([[0, 0, 0], [1e6, 0, 0], [np.nan, 0, 0]], frame=1)
    out = _feed(cf.CanFrameAssembler(), msgs)
    assert out[0].points.shape == (1, 3)


def test_dbc_loads_in_cantools_and_decodes_our_frames() -> None:
    import cantools

    db = cantools.database.load_file(str(DBC), frame_id_mask=0x1FC00000)
    pts = np.array([[1234.55, -9876.5, 0.05]])
    msgs = cf.encode_can(pts, frame=70_001, t_capture_us=1_765_000_000_000_000, ids=[42])
    decoded = {}
    for aid, data in msgs:
        m = db.get_message_by_frame_id(aid)
        decoded[m.name] = m.decode(data)
    assert decoded["VSTM_HEADER"]["frame"] == 70_001 and decoded["VSTM_HEADER"]["n_points"] == 1
    assert decoded["VSTM_TIME"]["t_capture_us"] == 1_765_000_000_000_000
    p = decoded["VSTM_POINT"]
    np.testing.assert_allclose([p["x"], p["y"], p["z"]], cf.quantise(pts)[0], atol=1e-9)
    assert decoded["VSTM_IDS"]["id0"] == 42 and decoded["VSTM_IDS"]["id1"] == NO_ID
