"""Left/right marker pairs that a subject file places the other way round.

A full-body model is mirror-symmetric: ``RKNE`` on ``RightFemur`` sits where the mirror image of
``LKNE`` on ``LeftFemur`` does, up to the subject's own asymmetry (a few mm; PiG's thigh and
tibia wands differ on purpose). Two markers of one segment that are each other's mirror partner's
place instead (``RWRA`` where the mirror of ``LWRB`` is, ``RWRB`` where the mirror of ``LWRA``
is) are most likely exchanged in the file: the labeler follows the file, so a trial labeled the
anatomical way disagrees with it on every frame. Sample_SM.vsk (cadop-pyCGM) places its right
wrist pair so (docs/labeling-real.md).

The mirror plane is the one most pairs of the model agree on: x = 0 in the segment frames of some
files (pyCGM2's templates), y = 0 in others (the cadop subject files, the demo). Pure: numbers in,
messages out.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping, Sequence

from vststream.template.model import TemplateModel

#: (left prefix, right prefix) of marker and segment names, longest first.
SIDE_PREFIXES = (("Left", "Right"), ("L", "R"), ("l", "r"))
#: A marker pair matches its mirror partner within this (mm).
MATCH_MM = 15.0
#: The exchanged placement must fit this much better than the file's own (ratio of summed distances).
EXCHANGE_RATIO = 0.25
#: Pairs that must agree on a mirror plane before anything is judged.
MIN_MIRRORED = 3

Vec3 = tuple[float, float, float]


def _right_of(name: str, names: Iterable[str]) -> str | None:
    pool = set(names)
    for left, right in SIDE_PREFIXES:
        if name.startswith(left) and len(name) > len(left):
            other = right + name[len(left):]
            if other in pool:
                return other
    return None


def _dist(a: Sequence[float], b: Sequence[float]) -> float:
    return math.sqrt(sum((x - y) ** 2 for x, y in zip(a, b, strict=True)))


def _flip(p: Sequence[float], axis: int) -> Vec3:
    return (-p[0] if axis == 0 else p[0], -p[1] if axis == 1 else p[1], -p[2] if axis == 2 else p[2])


def exchanged_pairs(
    positions: Mapping[str, Vec3], segment_of: Mapping[str, str], segments: Iterable[str]
) -> list[tuple[str, str, str, str, float, float]]:
    """Left/right marker pairs of one segment placed as each other's mirror partner.

    positions: marker -> position in its segment's frame (mm); segment_of: marker -> segment.
    Returns (left a, left b, right a, right b, summed distance as placed, as exchanged), where
    the mirror of ``left a`` sits at ``right b`` and that of ``left b`` at ``right a``.
    """
    segs = list(segments)
    pairs: list[tuple[str, str]] = []
    for a in sorted(positions):
        b = _right_of(a, positions)
        if b is None:
            continue
        sa, sb = segment_of[a], segment_of[b]
        if sa == sb or _right_of(sa, segs) == sb:
            pairs.append((a, b))
    counts = [sum(_dist(_flip(positions[a], k), positions[b]) < MATCH_MM for a, b in pairs) for k in range(3)]
    axis = max(range(3), key=lambda k: counts[k])
    if counts[axis] < MIN_MIRRORED or sorted(counts)[1] == counts[axis]:
        return []  # no mirror plane the model agrees on
    out = []
    for (a, ra), (b, rb) in itertools.combinations(pairs, 2):
        if segment_of[a] != segment_of[b]:
            continue
        ma, mb = _flip(positions[a], axis), _flip(positions[b], axis)
        placed = _dist(ma, positions[ra]) + _dist(mb, positions[rb])
        e1, e2 = _dist(ma, positions[rb]), _dist(mb, positions[ra])
        if max(e1, e2) < MATCH_MM and e1 + e2 < EXCHANGE_RATIO * placed:
            out.append((a, b, ra, rb, placed, e1 + e2))
    return out


def exchanged_pair_warnings(
    positions: Mapping[str, Vec3], segment_of: Mapping[str, str], segments: Iterable[str],
    lines: Mapping[str, int | None] | None = None,
) -> list[str]:
    """``exchanged_pairs`` as the parser's warnings, one per pair."""
    msgs = []
    for a, b, ra, rb, placed, swapped in exchanged_pairs(positions, segment_of, segments):
        line = (lines or {}).get(ra)
        where = f"line {line}: " if line else ""
        msgs.append(
            f"{where}markers {ra!r} and {rb!r} (segment {segment_of[ra]!r}) sit at the mirror images of "
            f"{b!r} and {a!r} ({swapped:.0f} mm off in all), not of {a!r} and {b!r} ({placed:.0f} mm off): "
            f"the pair may be exchanged in this file. The labeler follows the file, so a trial labeled the "
            f"other way disagrees with it on both markers"
        )
    return msgs


def model_pair_warnings(model: TemplateModel, values: Mapping[str, float] | None = None) -> list[str]:
    """``exchanged_pair_warnings`` of a parsed model, positions resolved with ``values`` (default:
    the model's own parameter values)."""
    vals = model.parameter_values() if values is None else values
    pos: dict[str, Vec3] = {}
    for m in model.markers:
        x, y, z = model.resolve(m.position, vals, what=f"marker {m.name!r} POSITION", line=m.line)
        pos[m.name] = (x, y, z)
    return exchanged_pair_warnings(pos, {m.name: m.segment for m in model.markers}, [s.name for s in model.segments],
                                   {m.name: m.line for m in model.markers})
