"""Counters, gauges and latency histograms, rendered in the Prometheus text format (0.0.4).

A record-layer module: no I/O, no asyncio. The daemon owns one ``Registry``; stages increment
their counters; the WebSocket port's ``GET /metrics`` renders it.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Iterable

#: Bucket upper bounds for stage latencies, in µs (Prometheus histograms are cumulative).
LATENCY_BUCKETS_US: tuple[float, ...] = (
    25, 50, 100, 200, 300, 500, 750, 1000, 1500, 2000, 3000, 5000, 7500, 10000, 20000, 50000, 100000,
)


def _fmt_labels(labels: dict[str, str]) -> str:
    if not labels:
        return ""
    inner = ",".join(f'{k}="{_escape(v)}"' for k, v in sorted(labels.items()))
    return "{" + inner + "}"


def _escape(v: str) -> str:
    return v.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _num(v: float) -> str:
    if math.isinf(v):
        return "+Inf" if v > 0 else "-Inf"
    if v == int(v) and abs(v) < 1e15:
        return str(int(v))
    return repr(float(v))


class Histogram:
    """A fixed-bucket histogram (values in µs) with a bucket-interpolated quantile estimate."""

    __slots__ = ("bounds", "count", "counts", "sum")

    def __init__(self, bounds: Iterable[float] = LATENCY_BUCKETS_US) -> None:
        self.bounds = tuple(sorted(bounds))
        self.counts = [0] * (len(self.bounds) + 1)
        self.count = 0
        self.sum = 0.0

    def observe(self, value: float) -> None:
        self.counts[bisect.bisect_left(self.bounds, value)] += 1
        self.count += 1
        self.sum += value

    def quantile(self, q: float) -> float:
        """Estimate of the q-quantile (linear within a bucket); NaN when empty."""
        if self.count == 0:
            return math.nan
        rank = q * self.count
        acc = 0
        lo = 0.0
        for i, c in enumerate(self.counts):
            hi = self.bounds[i] if i < len(self.bounds) else self.bounds[-1] * 2
            if acc + c >= rank and c > 0:
                return lo + (hi - lo) * (rank - acc) / c
            acc += c
            lo = hi
        return lo


class Registry:
    """Named metrics; families are declared once with their help text and type."""

    def __init__(self) -> None:
        self._help: dict[str, tuple[str, str]] = {}
        self._values: dict[str, dict[tuple[tuple[str, str], ...], float]] = {}
        self._hists: dict[str, dict[tuple[tuple[str, str], ...], Histogram]] = {}
        self._collectors: list[Callable[[], None]] = []

    def declare(self, name: str, kind: str, help_text: str) -> None:
        self._help[name] = (kind, help_text)
        if kind == "histogram":
            self._hists.setdefault(name, {})
        else:
            self._values.setdefault(name, {})

    def inc(self, name: str, amount: float = 1.0, **labels: str) -> None:
        key = tuple(sorted(labels.items()))
        fam = self._values[name]
        fam[key] = fam.get(key, 0.0) + amount

    def set(self, name: str, value: float, **labels: str) -> None:
        self._values[name][tuple(sorted(labels.items()))] = value

    def get(self, name: str, **labels: str) -> float:
        """The current value (the collectors run first, as for ``render``)."""
        for fn in self._collectors:
            fn()
        return self._values[name].get(tuple(sorted(labels.items())), 0.0)

    def histogram(self, name: str, **labels: str) -> Histogram:
        key = tuple(sorted(labels.items()))
        fam = self._hists[name]
        h = fam.get(key)
        if h is None:
            h = fam[key] = Histogram()
        return h

    def add_collector(self, fn: Callable[[], None]) -> None:
        """``fn`` runs before every render (to copy counters kept elsewhere into gauges)."""
        self._collectors.append(fn)

    def render(self) -> str:
        for fn in self._collectors:
            fn()
        lines: list[str] = []
        for name, (kind, help_text) in self._help.items():
            lines.append(f"# HELP {name} {help_text}")
            lines.append(f"# TYPE {name} {kind}")
            if kind == "histogram":
                for key, h in self._hists[name].items():
                    labels = dict(key)
                    acc = 0
                    for bound, c in zip(h.bounds, h.counts):
                        acc += c
                        lines.append(f"{name}_bucket{_fmt_labels({**labels, 'le': _num(bound)})} {acc}")
                    lines.append(f"{name}_bucket{_fmt_labels({**labels, 'le': '+Inf'})} {h.count}")
                    lines.append(f"{name}_sum{_fmt_labels(labels)} {_num(h.sum)}")
                    lines.append(f"{name}_count{_fmt_labels(labels)} {h.count}")
            else:
                for key, v in self._values[name].items():
                    lines.append(f"{name}{_fmt_labels(dict(key))} {_num(v)}")
        return "\n".join(lines) + "\n"
