"""The WebSocket output in JSON (PROTOCOLS.md section 2): hello, frame, subscribe, errors.

Sans-I/O: builds and parses messages, never touches a socket. A frame is encoded once per
distinct subscription (``FrameEncoder`` caches per frame), with orjson (≈ 7 µs per frame against
≈ 150 µs for ``json``, notes/fanout.md).

Additive extensions to PROTOCOLS.md v1 (a v1 client ignores them):

- hello subjects carry ``marker_positions``: ``{marker: {"segment": name, "position": [x, y, z]}}``,
  the marker's position in its segment's frame (mm), so ``p + R(q) · position`` is the model's marker.
- with the ``local`` field subscribed, every segment object also carries
  ``"local": {"p": [...], "q": [...]}``: its pose relative to its parent (roots: relative to world).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson

from vststream import __version__
from vststream.frames import PoseFrame, SubjectPose
from vststream.geometry.rotations import matrix_to_quat

PROTOCOL_VERSION = 1
#: What the hello's ``server`` field says, live and in recordings.
SERVER_NAME = f"vststream {__version__}"
#: Fields a client may subscribe to.
FIELDS = ("segments", "markers", "unlabeled", "local")
#: Fields sent when a client does not subscribe (``local`` is opt-in: it doubles the frame size).
DEFAULT_FIELDS = frozenset({"segments", "markers", "unlabeled"})
#: Largest frame divisor a client may ask for.
MAX_DIVISOR = 10_000
#: Largest number of subject names in one subscribe message.
MAX_SUBSCRIBE_SUBJECTS = 256

FORMAT_JSON = "json"
FORMAT_BINARY = "binary"


@dataclass(frozen=True, slots=True, kw_only=True)
class MarkerPlacement:
    """Where the model puts one marker: its segment and its position in that segment's frame (mm)."""

    segment: str
    position: tuple[float, float, float]


@dataclass(frozen=True, slots=True, kw_only=True)
class Subscription:
    """What one client asked for. ``subjects`` None = every subject.

    rate: ``"all"`` (every frame; the server may skip and says so), ``"latest"`` (whatever is newest
    when the client is ready, no drop notices) or ``"divisor"`` (every ``divisor``-th frame).
    """

    subjects: frozenset[str] | None = None
    fields: frozenset[str] = DEFAULT_FIELDS
    rate: str = "all"
    divisor: int = 1
    format: str = FORMAT_JSON

    @property
    def encoding_key(self) -> tuple[frozenset[str] | None, frozenset[str], str]:
        """Clients with the same key get the same bytes for a frame."""
        return (self.subjects, self.fields, self.format)


DEFAULT_SUBSCRIPTION = Subscription()


class ClientMessageError(ValueError):
    """A client message that is not valid; the text goes back to the client as an error message."""


def parse_client_message(data: str | bytes) -> Subscription:
    """Parse one client message (today only ``subscribe``); raise ``ClientMessageError``."""
    try:
        msg = orjson.loads(data)
    except orjson.JSONDecodeError as exc:
        raise ClientMessageError(f"not JSON: {exc}") from None
    if not isinstance(msg, dict):
        raise ClientMessageError("a message must be a JSON object")
    kind = msg.get("type")
    if kind != "subscribe":
        raise ClientMessageError(f"unknown message type {kind!r} (expected 'subscribe')")
    problems: list[str] = []
    subjects: frozenset[str] | None = None
    if "subjects" in msg and msg["subjects"] is not None:
        raw = msg["subjects"]
        if not isinstance(raw, list) or not all(isinstance(s, str) for s in raw):
            problems.append("'subjects' must be a list of subject names")
        elif len(raw) > MAX_SUBSCRIBE_SUBJECTS:
            problems.append(f"'subjects' has {len(raw)} names, the limit is {MAX_SUBSCRIBE_SUBJECTS}")
        else:
            subjects = frozenset(raw)
    fields = DEFAULT_FIELDS
    if "fields" in msg and msg["fields"] is not None:
        raw = msg["fields"]
        if not isinstance(raw, list) or not all(isinstance(s, str) for s in raw):
            problems.append("'fields' must be a list of field names")
        else:
            unknown = sorted(set(raw) - set(FIELDS))
            if unknown:
                problems.append(f"unknown field(s) {unknown} (known: {list(FIELDS)})")
            else:
                fields = frozenset(raw)
    rate, divisor = "all", 1
    if "rate" in msg and msg["rate"] is not None:
        raw = msg["rate"]
        if raw in ("all", "latest"):
            rate = raw
        elif isinstance(raw, dict) and set(raw) == {"divisor"}:
            d = raw["divisor"]
            if isinstance(d, int) and not isinstance(d, bool) and 1 <= d <= MAX_DIVISOR:
                rate, divisor = "divisor", d
            else:
                problems.append(f"'rate.divisor' must be an integer from 1 to {MAX_DIVISOR}")
        else:
            problems.append('\'rate\' must be "all", "latest" or {"divisor": n}')
    fmt = FORMAT_JSON
    if "format" in msg and msg["format"] is not None:
        if msg["format"] in (FORMAT_JSON, FORMAT_BINARY):
            fmt = msg["format"]
        else:
            problems.append('\'format\' must be "json" or "binary"')
    unknown_keys = sorted(set(msg) - {"type", "subjects", "fields", "rate", "format"})
    if unknown_keys:
        problems.append(f"unknown key(s) {unknown_keys}")
    if problems:
        raise ClientMessageError("subscribe: " + "; ".join(problems))
    return Subscription(subjects=subjects, fields=fields, rate=rate, divisor=divisor, format=fmt)


def encode_hello(
    *,
    server: str,
    subjects: Sequence[Mapping[str, Any]],
) -> bytes:
    """The hello message; ``subjects`` are ready-made subject objects (see ``topology_object``)."""
    return orjson.dumps(
        {"type": "hello", "version": PROTOCOL_VERSION, "server": server, "subjects": list(subjects)}
    )


def topology_object(
    *,
    name: str,
    segments: Sequence[tuple[str, str | None]],
    markers: Sequence[str],
    sticks: Sequence[tuple[str, str]],
    marker_positions: Mapping[str, MarkerPlacement] | None = None,
) -> dict[str, Any]:
    """One subject object of the hello."""
    obj: dict[str, Any] = {
        "name": name,
        "segments": [{"name": s, "parent": p} for s, p in segments],
        "markers": list(markers),
        "sticks": [[a, b] for a, b in sticks],
    }
    if marker_positions is not None:
        obj["marker_positions"] = {
            m: {"segment": mp.segment, "position": list(mp.position)} for m, mp in marker_positions.items()
        }
    return obj


def encode_error(message: str) -> bytes:
    return orjson.dumps({"type": "error", "message": message})


def encode_dropped(count: int) -> bytes:
    return orjson.dumps({"type": "dropped", "count": int(count)})


def _nan_rows_to_none(arr: np.ndarray) -> list[list[float] | None]:
    rows: list[list[float]] = arr.tolist()
    ok = np.isfinite(arr).all(axis=1).tolist()
    return [r if k else None for r, k in zip(rows, ok)]


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


class _SubjectParts:
    """Per-frame, per-subject pieces shared by every subscription (computed at most once)."""

    __slots__ = ("local", "markers", "pose", "segments")

    def __init__(self, pose: SubjectPose) -> None:
        self.pose = pose
        self.segments: dict[str, dict[str, Any]] | None = None
        self.local: list[dict[str, Any]] | None = None
        self.markers: dict[str, list[float] | None] | None = None

    def get_segments(self) -> dict[str, dict[str, Any]]:
        if self.segments is None:
            pose = self.pose
            p = pose.seg2world_t.tolist()
            q = matrix_to_quat(pose.seg2world_R).tolist() if len(pose.segment_names) else []
            occ = pose.occluded.tolist()
            self.segments = {
                name: {"p": p[i], "q": q[i], "occluded": bool(occ[i])}
                for i, name in enumerate(pose.segment_names)
            }
        return self.segments

    def get_local(self) -> list[dict[str, Any]]:
        if self.local is None:
            pose = self.pose
            p = pose.seg2parent_t.tolist()
            q = matrix_to_quat(pose.seg2parent_R).tolist() if len(pose.segment_names) else []
            self.local = [{"p": p[i], "q": q[i]} for i in range(len(pose.segment_names))]
        return self.local

    def get_markers(self) -> dict[str, list[float] | None]:
        if self.markers is None:
            pose = self.pose
            self.markers = dict(zip(pose.marker_names, _nan_rows_to_none(pose.markers)))
        return self.markers

    def build(self, fields: frozenset[str]) -> dict[str, Any]:
        pose = self.pose
        obj: dict[str, Any] = {"name": pose.name, "quality": float(pose.quality)}
        if "segments" in fields or "local" in fields:
            segs = self.get_segments()
            if "local" in fields:
                local = self.get_local()
                segs = {name: {**seg, "local": local[i]} for i, (name, seg) in enumerate(segs.items())}
            obj["segments"] = segs
        if "markers" in fields:
            obj["markers"] = self.get_markers()
        obj["residual_mm"] = _finite_or_none(float(pose.residual_mm))
        return obj


class FrameEncoder:
    """Encodes one ``PoseFrame`` for many subscriptions; each distinct subscription costs one encode."""

    __slots__ = ("_cache", "_parts", "_unlabeled", "frame", "last_framed", "last_sub", "t_publish_us")

    def __init__(self, frame: PoseFrame, *, t_publish_us: int) -> None:
        self.frame = frame
        self.t_publish_us = t_publish_us
        #: the subscription whose complete WebSocket frame was built last, and those bytes (the
        #: fan-out's shortcut: most clients share one subscription object)
        self.last_sub: Subscription | None = None
        self.last_framed = b""
        self._parts = [_SubjectParts(s) for s in frame.subjects]
        self._unlabeled: list[list[float]] | None = None
        self._cache: dict[tuple[frozenset[str] | None, frozenset[str], str], bytes] = {}

    def json(self, sub: Subscription = DEFAULT_SUBSCRIPTION) -> bytes:
        key = (sub.subjects, sub.fields, FORMAT_JSON)
        cached = self._cache.get(key)
        if cached is not None:
            return cached
        out = orjson.dumps(self.message(sub))
        self._cache[key] = out
        return out

    def message(self, sub: Subscription = DEFAULT_SUBSCRIPTION) -> dict[str, Any]:
        """The frame message as a dict (the schema of PROTOCOLS.md section 2)."""
        f = self.frame
        msg: dict[str, Any] = {
            "type": "frame",
            "frame": f.frame,
            "t_capture_us": f.t_capture_us,
            "t_publish_us": self.t_publish_us,
            "latency_us": f.latency_us,
            "subjects": [
                p.build(sub.fields)
                for p in self._parts
                if sub.subjects is None or p.pose.name in sub.subjects
            ],
        }
        if "unlabeled" in sub.fields:
            if self._unlabeled is None:
                self._unlabeled = f.unlabeled.tolist()
            msg["unlabeled"] = self._unlabeled
        return msg

    def cached(self, key: tuple[frozenset[str] | None, frozenset[str], str]) -> bytes | None:
        return self._cache.get(key)

    def store(self, key: tuple[frozenset[str] | None, frozenset[str], str], data: bytes) -> None:
        self._cache[key] = data


def decode_message(data: str | bytes) -> dict[str, Any]:
    """Parse one server text message (a client helper); raise ``ValueError`` if it is not an object."""
    msg = orjson.loads(data)
    if not isinstance(msg, dict):
        raise ValueError("server message is not a JSON object")
    return msg
