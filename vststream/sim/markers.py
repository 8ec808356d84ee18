"""From true marker positions to a measured cloud: soft tissue, noise, occlusion, ghosts.

Everything is a function of (seed, frame index) only, vectorised over a block of frames, so a
frame can be computed on its own and frames computed in any order agree bit for bit.

Occlusion bursts (``BurstOcclusion``) are drawn per time slot: the bursts that *start* in slot
k depend only on (seed, k); a burst is at most ``burst_max_ms`` long and a slot at least twice
that, so the bursts covering a time come from its slot and the one before. Bursts start as a
Poisson process on each segment; a marker of the segment is in a burst with probability
``share``; with a rate of ``-ln(1 - p) / (share · E[L])`` per second the hidden fraction of
every marker is exactly ``p`` (the busy fraction of an M/G/∞ queue, ``1 - exp(-λ E[L])``).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

#: Slots of occlusion bursts kept in memory (each holds a few dozen bursts).
BURST_SLOT_CACHE = 8
#: Shortest occlusion slot (s); a slot is at least twice the longest burst.
MIN_SLOT_S = 1.0
#: Soft-tissue frequency band (Hz): skin moves with the gait, slower than noise.
SOFT_TISSUE_BAND_HZ = (0.2, 1.5)
#: Share of the soft-tissue variance common to all markers of a segment.
SOFT_TISSUE_SHARED = 0.6


@dataclass(frozen=True, slots=True)
class SoftTissue:
    """Slowly varying marker offsets in the segment frame: arrays (J, M, 3) of sines."""

    freq_hz: FloatArray
    amp: FloatArray
    phase: FloatArray

    @classmethod
    def create(cls, rng: np.random.Generator, marker_segment: IntArray, rms_mm: float, *, components: int = 3) -> SoftTissue:
        """``rms_mm`` per axis; ``marker_segment`` (M,) global segment index of each marker."""
        m = marker_segment.shape[0]
        n_seg = int(marker_segment.max()) + 1 if m else 0
        lo, hi = SOFT_TISSUE_BAND_HZ
        f_seg = rng.uniform(lo, hi, size=(components, n_seg, 3))
        p_seg = rng.uniform(0.0, 2.0 * math.pi, size=(components, n_seg, 3))
        f_own = rng.uniform(lo, hi, size=(components, m, 3))
        p_own = rng.uniform(0.0, 2.0 * math.pi, size=(components, m, 3))
        unit = rms_mm / math.sqrt(components / 2.0)  # J unit sines have RMS sqrt(J/2)
        a_seg = np.full((components, m, 3), unit * math.sqrt(SOFT_TISSUE_SHARED))
        a_own = np.full((components, m, 3), unit * math.sqrt(1.0 - SOFT_TISSUE_SHARED))
        freq = np.concatenate([f_seg[:, marker_segment], f_own], axis=0)
        phase = np.concatenate([p_seg[:, marker_segment], p_own], axis=0)
        return cls(freq_hz=freq, amp=np.concatenate([a_seg, a_own], axis=0), phase=phase)

    def __call__(self, t: FloatArray) -> FloatArray:
        """(B,) s -> (B, M, 3) mm offsets in each marker's segment frame."""
        arg = (2.0 * math.pi) * t[:, None, None, None] * self.freq_hz[None] + self.phase[None]
        out: FloatArray = np.einsum("bjmk,jmk->bmk", np.sin(arg), self.amp)
        return out


def clipped_lognormal_mean(median: float, sigma: float, lo: float, hi: float) -> float:
    """E[min(max(X, lo), hi)] for X log-normal with the given median and log-sd."""
    if sigma <= 0.0:
        return min(max(median, lo), hi)
    mu = math.log(median)

    def phi(x: float) -> float:
        return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))

    za, zb = (math.log(lo) - mu) / sigma, (math.log(hi) - mu) / sigma
    inside = math.exp(mu + 0.5 * sigma * sigma) * (phi(zb - sigma) - phi(za - sigma))
    return lo * phi(za) + inside + hi * (1.0 - phi(zb))


@dataclass(frozen=True, slots=True)
class Bursts:
    """Bursts of one slot, one row per (burst, hidden marker): start/end s, marker, segment, burst id."""

    start_s: FloatArray
    end_s: FloatArray
    marker: IntArray
    segment: IntArray
    burst: IntArray


class BurstOcclusion:
    """Segment-correlated occlusion bursts (see the module docstring)."""

    def __init__(
        self,
        seed: int,
        marker_segment: IntArray,
        fraction: float,
        *,
        median_ms: float,
        sigma: float,
        min_ms: float,
        max_ms: float,
        share: float,
    ) -> None:
        self.seed = int(seed)
        self.marker_segment = np.asarray(marker_segment, dtype=np.int64)
        self.fraction = float(fraction)
        self.median_s = median_ms / 1000.0
        self.sigma = float(sigma)
        self.min_s = min_ms / 1000.0
        self.max_s = max_ms / 1000.0
        self.share = float(share)
        self.slot_s = max(MIN_SLOT_S, 2.0 * self.max_s)
        self.mean_length_s = clipped_lognormal_mean(self.median_s, self.sigma, self.min_s, self.max_s)
        p = min(self.fraction, 0.95)
        #: bursts per second on each segment
        self.rate_hz = -math.log1p(-p) / (self.share * self.mean_length_s) if p > 0.0 else 0.0
        m = self.marker_segment.shape[0]
        self.segments = np.unique(self.marker_segment) if m else np.zeros(0, dtype=np.int64)
        self._members = [np.flatnonzero(self.marker_segment == s) for s in self.segments]
        self._cache: OrderedDict[int, Bursts] = OrderedDict()

    def slot(self, k: int) -> Bursts:
        """The bursts that start in slot k (cached)."""
        hit = self._cache.get(k)
        if hit is not None:
            self._cache.move_to_end(k)
            return hit
        rng = np.random.default_rng([self.seed, 4, k + (1 << 40)])
        t0 = k * self.slot_s
        starts: list[FloatArray] = []
        ends: list[FloatArray] = []
        marks: list[IntArray] = []
        segs: list[IntArray] = []
        ids: list[IntArray] = []
        next_id = 0
        counts = rng.poisson(self.rate_hz * self.slot_s, size=len(self.segments))
        for seg, members, cnt in zip(self.segments, self._members, counts, strict=True):
            c = int(cnt)
            if c == 0:
                continue
            st = t0 + rng.uniform(0.0, self.slot_s, size=c)
            ln = np.clip(self.median_s * np.exp(self.sigma * rng.standard_normal(c)), self.min_s, self.max_s)
            hide = rng.random((c, members.shape[0])) < self.share
            bi, mi = np.nonzero(hide)
            starts.append(st[bi])
            ends.append(st[bi] + ln[bi])
            marks.append(members[mi])
            segs.append(np.full(bi.shape[0], int(seg), dtype=np.int64))
            ids.append(bi.astype(np.int64) + next_id)
            next_id += c
        if starts:
            out = Bursts(
                start_s=np.concatenate(starts),
                end_s=np.concatenate(ends),
                marker=np.concatenate(marks),
                segment=np.concatenate(segs),
                burst=np.concatenate(ids),
            )
        else:
            z = np.zeros(0)
            zi = np.zeros(0, dtype=np.int64)
            out = Bursts(start_s=z, end_s=z, marker=zi, segment=zi, burst=zi)
        self._cache[k] = out
        while len(self._cache) > BURST_SLOT_CACHE:
            self._cache.popitem(last=False)
        return out

    def hidden(self, t: FloatArray) -> BoolArray:
        """(B,) s -> (B, M) True where a burst hides the marker. O(B·M + bursts·log B)."""
        m = self.marker_segment.shape[0]
        n = t.shape[0]
        if self.rate_hz == 0.0 or n == 0 or m == 0:
            return np.zeros((n, m), dtype=bool)
        order = None if n < 2 or bool(np.all(np.diff(t) >= 0)) else np.argsort(t, kind="stable")
        ts = t if order is None else t[order]
        k0 = math.floor(float(ts[0]) / self.slot_s) - 1
        k1 = math.floor(float(ts[-1]) / self.slot_s)
        # +1 where a burst starts covering a marker, -1 where it stops; covered where the sum > 0
        edges = np.zeros((n + 1, m), dtype=np.int32)
        for k in range(k0, k1 + 1):
            bs = self.slot(k)
            if bs.marker.shape[0] == 0:
                continue
            i0 = np.searchsorted(ts, bs.start_s, side="left")
            i1 = np.searchsorted(ts, bs.end_s, side="left")
            keep = i1 > i0
            np.add.at(edges, (i0[keep], bs.marker[keep]), 1)
            np.add.at(edges, (i1[keep], bs.marker[keep]), -1)
        covered = np.cumsum(edges[:n], axis=0) > 0
        if order is None:
            return covered
        out = np.empty_like(covered)
        out[order] = covered
        return out

    def bursts_between(self, t0_s: float, t1_s: float) -> Bursts:
        """All (burst, marker) rows of the bursts that start in [t0_s, t1_s) (for tests and reports)."""
        k0 = math.floor(t0_s / self.slot_s)
        k1 = math.floor(t1_s / self.slot_s)
        parts = [self.slot(k) for k in range(k0, k1 + 1)]
        offsets = np.cumsum([0] + [int(p.burst.max()) + 1 if p.burst.size else 0 for p in parts])
        start = np.concatenate([p.start_s for p in parts])
        keep = (start >= t0_s) & (start < t1_s)
        return Bursts(
            start_s=start[keep],
            end_s=np.concatenate([p.end_s for p in parts])[keep],
            marker=np.concatenate([p.marker for p in parts])[keep],
            segment=np.concatenate([p.segment for p in parts])[keep],
            burst=np.concatenate([p.burst + o for p, o in zip(parts, offsets[:-1], strict=True)])[keep],
        )


def uniform_ghosts(rng: np.random.Generator, shape: tuple[int, int], volume_mm: tuple[float, float, float]) -> FloatArray:
    """(B, G, 3) points uniform in the volume: x in ±X/2, y in ±Y/2, z in [0, Z]."""
    ext = np.asarray(volume_mm, dtype=np.float64)
    low = np.array([-0.5 * ext[0], -0.5 * ext[1], 0.0])
    out: FloatArray = low + rng.random((*shape, 3)) * ext
    return out


def near_ghosts(
    rng: np.random.Generator, seen: FloatArray, visible: BoolArray, count: int, distance_mm: tuple[float, float]
) -> FloatArray:
    """(B, count, 3) points at a distance in ``distance_mm`` from randomly chosen markers, visible
    ones first (a ghost near a hidden marker only when too few are visible)."""
    b, m = visible.shape
    keys = rng.random((b, m)) + (~visible)
    d = rng.standard_normal((b, count, 3))
    r = rng.uniform(distance_mm[0], distance_mm[1], size=(b, count))
    if m == 0 or count == 0:
        return np.zeros((b, count, 3))
    pick = np.argsort(keys, axis=1)[:, :count]
    if pick.shape[1] < count:  # fewer markers than near ghosts: reuse them
        pick = pick[:, np.arange(count) % pick.shape[1]]
    base = np.take_along_axis(seen, pick[:, :, None], axis=1)
    n = np.linalg.norm(d, axis=2, keepdims=True)
    n = np.where(n < 1e-12, 1.0, n)
    out: FloatArray = base + d / n * r[:, :, None]
    return out


class PersistentNearGhosts:
    """Ghosts that stay with one marker for ``persist_s`` (a reflection or a false ray crossing
    that follows it), at a fixed offset of ``distance_mm`` in the marker's segment frame, then
    jump to another marker. Each of the ``count`` ghosts has its own phase; what ghost g does in
    epoch e depends only on (seed, g, e), so frames agree in any order. A ghost keeps following
    its marker while the marker is hidden (the nastiest case for a labeler)."""

    def __init__(self, seed: int, count: int, n_markers: int, persist_s: float, distance_mm: tuple[float, float]) -> None:
        self.seed = int(seed)
        self.count = int(count)
        self.n_markers = int(n_markers)
        self.persist_s = float(persist_s)
        self.distance_mm = distance_mm
        self.phase_s = np.random.default_rng([self.seed, 7]).uniform(0.0, self.persist_s, size=self.count)
        self._cache: OrderedDict[tuple[int, int], tuple[int, FloatArray]] = OrderedDict()

    def _epoch(self, g: int, e: int) -> tuple[int, FloatArray]:
        hit = self._cache.get((g, e))
        if hit is not None:
            return hit
        rng = np.random.default_rng([self.seed, 7, g, e + (1 << 40)])
        m = int(rng.integers(self.n_markers))
        d = rng.standard_normal(3)
        d /= max(float(np.linalg.norm(d)), 1e-12)
        out = (m, d * rng.uniform(self.distance_mm[0], self.distance_mm[1]))
        self._cache[(g, e)] = out
        while len(self._cache) > 64 * max(self.count, 1):
            self._cache.popitem(last=False)
        return out

    def __call__(self, t: FloatArray, seen: FloatArray, marker_R: FloatArray) -> FloatArray:
        """(B,) s, markers (B, M, 3) world, each marker's segment rotation (B, M, 3, 3) -> (B, count, 3)."""
        b = t.shape[0]
        out = np.zeros((b, self.count, 3))
        if self.n_markers == 0:
            return out
        epochs = np.floor((t[:, None] + self.phase_s[None, :]) / self.persist_s).astype(np.int64)  # (B, G)
        mk = np.zeros((b, self.count), dtype=np.int64)
        off = np.zeros((b, self.count, 3))
        for g in range(self.count):
            for e in np.unique(epochs[:, g]).tolist():
                rows = epochs[:, g] == e
                m, o = self._epoch(g, int(e))
                mk[rows, g] = m
                off[rows, g] = o
        rows_b = np.arange(b)[:, None]
        placed: FloatArray = seen[rows_b, mk] + np.einsum("bgij,bgj->bgi", marker_R[rows_b, mk], off)
        return placed


def static_reflections(seed: int, count: int, volume_mm: tuple[float, float, float]) -> FloatArray:
    """(count, 3) fixed points in the volume: shiny things the cameras see all session."""
    out: FloatArray = uniform_ghosts(np.random.default_rng([seed, 8]), (1, count), volume_mm)[0]
    return out
