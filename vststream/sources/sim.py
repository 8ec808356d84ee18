"""The simulator as a source: ``sim://?scenario=walk&rate=240&noise=1&occlusion=0.1&ghosts=3``.

Query keys (all optional): ``model`` (path of a .vst/.vsk, several separated by commas, or
``demo``, the default), ``preset`` (a ``vststream.sim.PRESETS`` name the other keys then
override), ``scenario``, ``rate`` (Hz), ``frames`` (end after N; default endless), ``noise``
(mm, sd per axis), ``soft_tissue`` (mm), ``occlusion`` (fraction), ``occlusion_mode``
(``random`` | ``bursty``), ``burst_ms``, ``ghosts``, ``ghosts_near``, ``ghost_persist_ms``,
``reflections``, ``shuffle``, ``seed``,
``subjects``, ``spacing`` (mm), ``heading`` (deg), ``x``/``y`` (mm, where to stand),
``drop`` (fraction of frames the simulated camera system drops), ``realtime`` (1 = paced to the rate, the default; 0 = as fast as the reader takes them),
``ids`` (1 = send marker ids, as a labeled source would).

A ``sim://`` source that names no model simulates the models the daemon serves
(``simulate_served``): ``vststream serve --model X.vsk`` with the default source walks X, not the
demo model.

Real-time pacing sleeps to absolute deadlines (start + i / rate), so the rate does not drift;
a reader that falls more than ``MAX_LAG_S`` behind skips the frames it missed, as it would
with a live camera system, and they are counted as dropped.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Sequence
from typing import Any, ClassVar
from urllib.parse import quote

from vststream.errors import ConfigError, SourceError, TemplateError
from vststream.frames import MarkerFrame, now_us
from vststream.sim import PRESETS, SimConfig, Simulator
from vststream.sim.models import load_model
from vststream.sources.base import Source, SourceInfo, SourceUrl
from vststream.template import DEMO_SPEC

log = logging.getLogger(__name__)

#: How far (s) a real-time reader may fall behind before missed frames are skipped.
MAX_LAG_S = 0.5

_FLOAT_KEYS = {
    "rate": "rate_hz",
    "noise": "noise_mm",
    "soft_tissue": "soft_tissue_mm",
    "occlusion": "occlusion",
    "burst_ms": "burst_ms",
    "spacing": "subject_spacing_mm",
    "heading": "heading_deg",
    "speed": "walk_speed_mm_s",
    "kick_speed": "kick_speed",
    "drop": "drop_frames",
    "ghost_persist_ms": "ghost_persist_ms",
}
_INT_KEYS = {"ghosts": "ghosts", "ghosts_near": "ghosts_near", "reflections": "reflections", "seed": "seed", "frames": "frames", "subjects": "subjects"}
_KNOWN = {*_FLOAT_KEYS, *_INT_KEYS, "model", "preset", "scenario", "occlusion_mode", "shuffle", "realtime", "ids", "x", "y"}


def simulate_served(url: str, models: Sequence[str]) -> str:
    """``url`` with ``model=`` the served ``models`` when it is a ``sim://`` URL naming none.

    Other URLs, a ``sim://`` URL with its own ``model`` and the demo model alone come back as they
    are, and so does a model path with a comma in it (the key separates models by commas)."""
    if not url.strip().lower().startswith("sim:"):
        return url
    try:
        parsed = SourceUrl.parse(url)
    except SourceError:
        return url  # the source reports it when it opens
    if "model" in parsed.query or not models or any("," in m for m in models):
        return url
    if all(m.strip().lower() == DEMO_SPEC for m in models):
        return url
    base, sep, query = url.partition("?")
    value = quote(",".join(models), safe="/,:")
    return f"{base}?{query}&model={value}" if sep and query else f"{base}?model={value}"


def config_from_url(url: SourceUrl) -> SimConfig:
    """The ``SimConfig`` a ``sim://`` URL asks for (``SourceError`` naming the bad key)."""
    unknown = sorted(set(url.query) - _KNOWN)
    if unknown:
        raise SourceError(f"source URL {url.raw!r}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(_KNOWN))}")
    name = url.query.get("preset")
    if name is not None and name not in PRESETS:
        raise SourceError(f"source URL {url.raw!r}: preset={name!r} is not one of {', '.join(PRESETS)}")
    base = PRESETS[name].replace(frames=None) if name is not None else SimConfig()
    changes: dict[str, Any] = {}
    for key, field in _FLOAT_KEYS.items():
        if key in url.query:
            changes[field] = url.get_float(key, 0.0)
    for key, field in _INT_KEYS.items():
        if key in url.query:
            changes[field] = url.get_int(key, 0)
    if "scenario" in url.query:
        changes["scenario"] = url.query["scenario"].strip().lower()
    if "occlusion_mode" in url.query:
        changes["occlusion_mode"] = url.query["occlusion_mode"].strip().lower()
    if "shuffle" in url.query:
        changes["shuffle"] = url.get_bool("shuffle", True)
    if "x" in url.query or "y" in url.query:
        changes["start_xy_mm"] = (url.get_float("x", 0.0), url.get_float("y", 0.0))
    try:
        return base.replace(**changes)
    except ConfigError as exc:
        raise SourceError(f"source URL {url.raw!r}: {exc}") from None


class SimSource(Source):
    """Simulated subjects as a live marker source (see the module docstring)."""

    URL_FORMS: ClassVar[tuple[str, ...]] = (
        "sim://?model=PATH&scenario=walk&rate=240&noise=1&occlusion=0.1&ghosts=3&seed=1&frames=N&subjects=2&realtime=1",
        "sim://?preset=target&seed=3&realtime=0",
    )
    DESCRIPTION: ClassVar[str] = "simulated subjects walking, kicking, standing (vststream.sim), with noise, occlusion and ghosts"

    def __init__(self, url: SourceUrl) -> None:
        super().__init__(url)
        self.config = config_from_url(url)
        self.model = url.query.get("model", "").strip() or None
        self.realtime = url.get_bool("realtime", True)
        self.with_ids = url.get_bool("ids", False)
        self.sim: Simulator | None = None
        self._subjects: tuple[str, ...] = ()
        self._n_markers = 0
        self._i = 0
        self._t0_mono = 0.0

    @property
    def info(self) -> SourceInfo:
        cfg = self.config
        extra = {
            "scenario": cfg.scenario,
            "model": self.model or "demo",
            "noise_mm": f"{cfg.noise_mm:g}",
            "occlusion": f"{cfg.occlusion:g} {cfg.occlusion_mode}",
            "ghosts": f"{cfg.ghosts}+{cfg.ghosts_near} near",
            "seed": str(cfg.seed),
            "frames": "endless" if cfg.frames is None else str(cfg.frames),
            "realtime": "1" if self.realtime else "0",
        }
        if self._subjects:
            extra["subjects"] = ",".join(self._subjects)
            extra["markers"] = str(self._n_markers)
        return SourceInfo(
            url=self.url.raw,
            kind="sim",
            description=f"simulated {cfg.scenario} ({self.model or 'demo model'})",
            rate_hz=cfg.rate_hz,
            extra=extra,
        )

    async def open(self) -> None:
        def build() -> Simulator:
            try:
                pairs = load_model(self.model)
            except (TemplateError, OSError) as exc:
                raise SourceError(f"source URL {self.url.raw!r}: cannot load model {self.model or 'demo'!r}: {exc}") from exc
            return Simulator(pairs, self.config.replace(t0_us=now_us()))

        self.sim = await asyncio.to_thread(build)
        self._subjects = self.sim.subject_names
        self._n_markers = self.sim.n_markers_total
        self._i = 0
        self._t0_mono = time.monotonic()
        log.info(
            "simulator: %s, %s at %.1f Hz, %d markers, %s",
            self.config.scenario,
            ", ".join(self.sim.subject_names),
            self.config.rate_hz,
            self.sim.n_markers_total,
            "real time" if self.realtime else "as fast as read",
        )

    async def read(self) -> MarkerFrame | None:
        sim = self.sim
        if sim is None or self._closed:
            return None
        cfg = self.config
        end = cfg.frames
        if self.realtime:
            due = math.floor((time.monotonic() - self._t0_mono) * cfg.rate_hz)
            if due - self._i > MAX_LAG_S * cfg.rate_hz:  # the reader fell behind: skip, count
                skip = due - self._i if end is None else min(due - self._i, max(end - self._i, 0))
                self.counters.dropped += skip
                self._i += skip
        while (end is None or self._i < end) and not sim.delivered(self._i):
            self._i += 1  # the simulated camera system dropped it
        if end is not None and self._i >= end:
            return None
        if self.realtime:
            delay = self._t0_mono + self._i / cfg.rate_hz - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
        else:
            await asyncio.sleep(0)
        f = sim.frame(self._i)
        self._i += 1
        return f.to_marker_frame(with_ids=self.with_ids, source_id=self.url.raw)

    async def close(self) -> None:
        self.sim = None
