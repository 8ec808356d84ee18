"""The ``sim://`` source through the shared Source interface (registry, iteration, counters, end)."""

from __future__ import annotations

import asyncio
import itertools
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import shared_data
from vststream.errors import SourceError
from vststream.frames import NO_ID, MarkerFrame
from vststream.sim import Simulator, load_model
from vststream.sources.base import SourceUrl
from vststream.sources.registry import list_sources, open_source
from vststream.sources.sim import SimSource, config_from_url, simulate_served

N_FRAMES = 2000


async def read_all(url: str, limit: int = 100_000) -> tuple[list[MarkerFrame], dict[str, int], SimSource]:
    src = open_source(url)
    assert isinstance(src, SimSource)
    got: list[MarkerFrame] = []
    async with src:
        while len(got) < limit:
            try:
                f = await asyncio.wait_for(src.__anext__(), timeout=10.0)
            except StopAsyncIteration:
                break
            got.append(f)
        counters = src.counters.as_dict()
    return got, counters, src


async def test_contract_frames_in_order_equal_to_the_simulator_and_the_end() -> None:
    url = f"sim://?scenario=walk&frames={N_FRAMES}&realtime=0&seed=11&noise=1&occlusion=0.1&ghosts=3&ghosts_near=2"
    got, counters, src = await read_all(url)
    assert len(got) == N_FRAMES
    assert counters["frames"] == N_FRAMES and counters["dropped"] == 0 and counters["corrupt_bytes"] == 0
    numbers = [f.frame for f in got]
    assert numbers == list(range(N_FRAMES))
    assert all(b.t_capture_us > a.t_capture_us for a, b in itertools.pairwise(got))
    ref = Simulator(load_model(None), config_from_url(SourceUrl.parse(url)))
    for f in got[:: N_FRAMES // 50] + got[-3:]:
        np.testing.assert_array_equal(f.points, ref.frame(f.frame).points)
        assert f.points.dtype == np.float64 and f.ids is None
        assert f.source_id == url and f.t_receive_us > 0
    # the capture clock starts when the source opens and ticks at the rate
    assert got[240].t_capture_us - got[0].t_capture_us == 1_000_000
    assert src.info.kind == "sim" and src.info.rate_hz == 240.0 and src.info.extra["frames"] == str(N_FRAMES)
    # once ended, it stays ended
    with pytest.raises(StopAsyncIteration):
        await src.__anext__()


async def test_realtime_pacing_to_absolute_deadlines() -> None:
    got, counters, _ = await read_all("sim://?rate=1000&frames=30&realtime=1&scenario=neutral")
    assert [f.frame for f in got] == list(range(30)) and counters["dropped"] == 0
    assert [b.t_capture_us - a.t_capture_us for a, b in itertools.pairwise(got)] == [1000] * 29
    # paced, not bursted: the last frame is not handed over before its deadline (the capture
    # clock starts before the pacing clock; 1 ms of slack for wall-clock vs monotonic)
    assert got[-1].t_receive_us - got[0].t_capture_us >= 29_000 - 1000


async def test_a_slow_realtime_reader_skips_what_it_missed_and_counts_it() -> None:
    src = open_source("sim://?rate=1000&realtime=1&scenario=neutral")
    async with src:
        first = await src.__anext__()
        await asyncio.sleep(0.8)  # more than MAX_LAG_S behind
        second = await src.__anext__()
        assert second.frame - first.frame >= 300
        assert src.counters.dropped == second.frame - first.frame - 1
        third = await src.__anext__()
        assert third.frame == second.frame + 1


async def test_ids_two_subjects_and_a_preset() -> None:
    got, _, src = await read_all("sim://?preset=stress-two&frames=5&realtime=0&ids=1")
    assert src.info.extra["subjects"] == "Demo1,Demo2"
    for f in got:
        assert f.ids is not None and f.labels is not None and len(f.labels) == 2 * 39
        assert int((f.ids == NO_ID).sum()) == 5
        assert {name.split(":")[0] for name in f.labels} == {"Demo1", "Demo2"}


async def test_a_real_subject_file_as_the_model() -> None:
    path = shared_data("vst/cadop-pyCGM/RoboSM.vsk")
    got, _, src = await read_all(f"sim://?model={path},{path}&frames=3&realtime=0&scenario=boot&ghosts=0&occlusion=0")
    assert src.info.extra["markers"] == str(2 * 35)
    assert all(f.points.shape == (70, 3) for f in got)


@pytest.mark.parametrize(
    ("query", "what"),
    [
        ("scenario=dance", "sim.scenario"),
        ("occlusion=2", "sim.occlusion"),
        ("noise=loud", "noise"),
        ("preset=bogus", "preset"),
        ("colour=red", "unknown key"),
        ("frames=-3", "sim.frames"),
        ("realtime=maybe", "realtime"),
    ],
)
def test_bad_urls_say_what_is_wrong(query: str, what: str) -> None:
    with pytest.raises(SourceError) as ei:
        open_source(f"sim://?{query}")
    assert what in str(ei.value)


async def test_a_missing_model_file_is_a_source_error(tmp_path: object) -> None:
    src = open_source("sim://?model=/nonexistent/x.vsk&frames=1")
    with pytest.raises(SourceError) as ei:
        async with src:
            pass
    assert "x.vsk" in str(ei.value)


def test_registered_with_url_forms() -> None:
    names = dict(list_sources())
    assert names["sim"] is SimSource
    assert SimSource.URL_FORMS and all(u.startswith("sim://") for u in SimSource.URL_FORMS)
    assert SimSource.DESCRIPTION


async def test_dropped_camera_frames_leave_gaps_in_the_frame_numbers() -> None:
    got, counters, _ = await read_all("sim://?frames=500&realtime=0&drop=0.1&seed=4")
    numbers = [f.frame for f in got]
    assert 400 < len(got) < 480 and numbers == sorted(set(numbers)) and numbers[-1] < 500
    assert counters["dropped"] == 0  # not the source's own drops


# ------------------------------------------------- a sim:// source simulates the served models


@pytest.mark.parametrize(("url", "models", "want"), [
    ("sim://", ["/m/X.vsk"], "sim://?model=/m/X.vsk"),
    ("sim://?ghosts=2", ["/m/X.vsk", "demo"], "sim://?ghosts=2&model=/m/X.vsk,demo"),
    ("sim://?", ["/m/a b.vsk"], "sim://?model=/m/a%20b.vsk"),
    ("sim://?model=demo", ["/m/X.vsk"], "sim://?model=demo"),  # the URL's own model stands
    ("sim://", ["demo"], "sim://"),
    ("sim://", ["DEMO", "demo"], "sim://"),
    ("sim://", ["/m/a,b.vsk"], "sim://"),  # a comma cannot be said in the key
    ("udp://127.0.0.1:9000", ["/m/X.vsk"], "udp://127.0.0.1:9000"),
])
def test_simulate_served(url: str, models: list[str], want: str) -> None:
    assert simulate_served(url, models) == want


def test_serve_with_a_model_simulates_that_model(tmp_path: Path) -> None:
    """``vststream serve --model Other.vst`` with the default source: the simulator walks Other, the
    subject the daemon tracks, not the demo model (which it would never find); with
    ``merge = "per-subject"`` each sim source walks its own subject's model."""
    from vststream import config
    from vststream.daemon import Daemon, load_subjects
    from vststream.template import demo_bytes

    other = tmp_path / "Other.vst"
    other.write_bytes(demo_bytes())
    cfg = config.build(environ={}, cli={"": {"models": [str(other)]}})
    daemon = Daemon(cfg)
    (url,) = daemon.source_urls(load_subjects([str(other)]))
    assert url == f"sim://?model={other}"

    async def subjects_of(u: str) -> tuple[str, ...]:
        src = open_source(u)
        await src.open()
        try:
            assert isinstance(src, SimSource)
            return src.sim.subject_names if src.sim is not None else ()
        finally:
            await src.close()

    assert asyncio.run(subjects_of(url)) == ("Other",)
    two = config.build(environ={}, cli={"": {"models": [str(other), "demo"], "sources": ["sim://", "sim://?x=900"]},
                                        "pipeline": {"merge": "per-subject"}})
    urls = Daemon(two).source_urls(load_subjects([str(other), "demo"]))
    assert urls == [f"sim://?model={other}", "sim://?x=900"]
