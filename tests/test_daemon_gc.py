"""The daemon's garbage-collector settings (``freeze_gc``), shared with benchmarks/bench_pipeline.py."""

from __future__ import annotations

import gc

from vststream.daemon import GC_GEN0_THRESHOLD, freeze_gc, unfreeze_gc


def test_freeze_gc_freezes_raises_the_young_threshold_and_is_undone() -> None:
    before = gc.get_threshold()
    saved = freeze_gc()
    try:
        assert saved == before
        assert gc.get_threshold() == (GC_GEN0_THRESHOLD, before[1], before[2])
        assert gc.get_freeze_count() > 0  # what was built so far is out of the collector's walks
    finally:
        unfreeze_gc(saved)
    assert gc.get_threshold() == before
    assert gc.get_freeze_count() == 0
