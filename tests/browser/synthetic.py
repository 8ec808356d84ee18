"""A synthetic recorded output file (.jsonl in the PROTOCOLS.md section 2 schema) for the viewer tests.

One subject "Test" with 15 segments walking in place near the origin (Z up, mm), its markers placed
on the segments (so the hello's ``marker_positions`` predict them exactly), and on purpose:
``RTOE`` never labeled (drawn as a predicted marker), ``LWRA`` labeled 25 mm off its model position
(residual above the viewer's default 10 mm threshold), segment ``RRadius`` occluded with its marker
``RWRA`` missing, and three unlabeled ghost points.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import orjson

Vec = tuple[float, float, float]
Quat = tuple[float, float, float, float]  # (x, y, z, w)

# segment -> (parent, joint centre in the parent's frame, mm)
SEGMENTS: dict[str, tuple[str | None, Vec]] = {
    "Pelvis": (None, (0.0, 0.0, 0.0)),
    "LFemur": ("Pelvis", (0.0, 90.0, -70.0)),
    "LTibia": ("LFemur", (0.0, 0.0, -420.0)),
    "LFoot": ("LTibia", (0.0, 0.0, -400.0)),
    "RFemur": ("Pelvis", (0.0, -90.0, -70.0)),
    "RTibia": ("RFemur", (0.0, 0.0, -420.0)),
    "RFoot": ("RTibia", (0.0, 0.0, -400.0)),
    "Thorax": ("Pelvis", (0.0, 0.0, 120.0)),
    "Head": ("Thorax", (0.0, 0.0, 420.0)),
    "LHumerus": ("Thorax", (0.0, 180.0, 340.0)),
    "LRadius": ("LHumerus", (0.0, 0.0, -290.0)),
    "RHumerus": ("Thorax", (0.0, -180.0, 340.0)),
    "RRadius": ("RHumerus", (0.0, 0.0, -290.0)),
    "LHand": ("LRadius", (0.0, 0.0, -260.0)),
    "RHand": ("RRadius", (0.0, 0.0, -260.0)),
}

# marker -> (segment, position in the segment's frame, mm)
MARKERS: dict[str, tuple[str, Vec]] = {
    "LASI": ("Pelvis", (60.0, 120.0, 0.0)), "RASI": ("Pelvis", (60.0, -120.0, 0.0)),
    "LPSI": ("Pelvis", (-90.0, 50.0, 20.0)), "RPSI": ("Pelvis", (-90.0, -50.0, 20.0)),
    "LTHI": ("LFemur", (20.0, 60.0, -200.0)), "LKNE": ("LFemur", (0.0, 60.0, -420.0)),
    "RTHI": ("RFemur", (20.0, -60.0, -200.0)), "RKNE": ("RFemur", (0.0, -60.0, -420.0)),
    "LTIB": ("LTibia", (20.0, 50.0, -200.0)), "LANK": ("LTibia", (0.0, 40.0, -400.0)),
    "RTIB": ("RTibia", (20.0, -50.0, -200.0)), "RANK": ("RTibia", (0.0, -40.0, -400.0)),
    "LTOE": ("LFoot", (140.0, 0.0, -50.0)), "LHEE": ("LFoot", (-60.0, 0.0, -40.0)),
    "RTOE": ("RFoot", (140.0, 0.0, -50.0)), "RHEE": ("RFoot", (-60.0, 0.0, -40.0)),
    "CLAV": ("Thorax", (80.0, 0.0, 330.0)), "STRN": ("Thorax", (100.0, 0.0, 150.0)),
    "C7": ("Thorax", (-80.0, 0.0, 380.0)),
    "LFHD": ("Head", (80.0, 70.0, 120.0)), "RFHD": ("Head", (80.0, -70.0, 120.0)),
    "LBHD": ("Head", (-80.0, 70.0, 110.0)), "RBHD": ("Head", (-80.0, -70.0, 110.0)),
    "LSHO": ("LHumerus", (0.0, 20.0, 40.0)), "LELB": ("LHumerus", (0.0, 40.0, -290.0)),
    "RSHO": ("RHumerus", (0.0, -20.0, 40.0)), "RELB": ("RHumerus", (0.0, -40.0, -290.0)),
    "LWRA": ("LRadius", (0.0, 40.0, -260.0)), "RWRA": ("RRadius", (0.0, -40.0, -260.0)),
    "LFIN": ("LHand", (0.0, 0.0, -80.0)), "RFIN": ("RHand", (0.0, 0.0, -80.0)),
}

STICKS = [
    ["LASI", "RASI"], ["LASI", "LPSI"], ["RASI", "RPSI"], ["LPSI", "RPSI"],
    ["LTHI", "LKNE"], ["LKNE", "LTIB"], ["LTIB", "LANK"], ["LANK", "LHEE"], ["LANK", "LTOE"], ["LHEE", "LTOE"],
    ["RTHI", "RKNE"], ["RKNE", "RTIB"], ["RTIB", "RANK"], ["RANK", "RHEE"], ["RANK", "RTOE"], ["RHEE", "RTOE"],
    ["CLAV", "STRN"], ["C7", "CLAV"], ["LFHD", "RFHD"], ["LBHD", "RBHD"], ["LFHD", "LBHD"], ["RFHD", "RBHD"],
    ["LSHO", "LELB"], ["LELB", "LWRA"], ["RSHO", "RELB"], ["RELB", "RWRA"], ["LWRA", "LFIN"], ["RWRA", "RFIN"],
]

NEVER_LABELED = "RTOE"
OFF_MODEL = "LWRA"
OFF_MODEL_MM = 25.0
OCCLUDED_SEGMENT = "RRadius"
GHOSTS: list[Vec] = [(1500.0, 900.0, 15.0), (-1200.0, 1600.0, 30.0), (900.0, -1700.0, 1200.0)]
PELVIS_HEIGHT_MM = 950.0
T0_US = 1_765_000_000_000_000


def qmul(a: Quat, b: Quat) -> Quat:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def axis_angle(axis: Vec, angle: float) -> Quat:
    s = math.sin(angle / 2)
    return (axis[0] * s, axis[1] * s, axis[2] * s, math.cos(angle / 2))


def rotate(q: Quat, v: Vec) -> Vec:
    x, y, z, w = q
    tx, ty, tz = 2 * (y * v[2] - z * v[1]), 2 * (z * v[0] - x * v[2]), 2 * (x * v[1] - y * v[0])
    return (v[0] + w * tx + (y * tz - z * ty), v[1] + w * ty + (z * tx - x * tz), v[2] + w * tz + (x * ty - y * tx))


def add(a: Vec, b: Vec) -> Vec:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def poses_at(t_s: float, *, origin: Vec = (0.0, 0.0, 0.0)) -> dict[str, tuple[Vec, Quat]]:
    """World pose (p, q) of every segment at time t: walking in place, turning slowly."""
    phase = 2 * math.pi * 0.8 * t_s
    joint: dict[str, Quat] = {
        "Pelvis": axis_angle((0.0, 0.0, 1.0), 0.15 * math.sin(0.3 * t_s)),
        "LFemur": axis_angle((0.0, 1.0, 0.0), -0.4 * math.sin(phase)),
        "RFemur": axis_angle((0.0, 1.0, 0.0), 0.4 * math.sin(phase)),
        "LTibia": axis_angle((0.0, 1.0, 0.0), 0.5 * max(0.0, math.sin(phase + 1.0))),
        "RTibia": axis_angle((0.0, 1.0, 0.0), 0.5 * max(0.0, -math.sin(phase + 1.0))),
        "LHumerus": axis_angle((0.0, 1.0, 0.0), 0.3 * math.sin(phase)),
        "RHumerus": axis_angle((0.0, 1.0, 0.0), -0.3 * math.sin(phase)),
        "LRadius": axis_angle((0.0, 1.0, 0.0), -0.3),
        "RRadius": axis_angle((0.0, 1.0, 0.0), -0.3),
    }
    out: dict[str, tuple[Vec, Quat]] = {}
    for name, (parent, offset) in SEGMENTS.items():
        q_joint = joint.get(name, (0.0, 0.0, 0.0, 1.0))
        if parent is None:
            p = add(origin, (0.0, 0.0, PELVIS_HEIGHT_MM + 15 * math.sin(2 * phase)))
            out[name] = (p, q_joint)
        else:
            pp, pq = out[parent]
            out[name] = (add(pp, rotate(pq, offset)), qmul(pq, q_joint))
    return out


def model_marker(poses: dict[str, tuple[Vec, Quat]], name: str) -> Vec:
    seg, local = MARKERS[name]
    p, q = poses[seg]
    return add(p, rotate(q, local))


SECOND_SUBJECT = "Test2"
SECOND_ORIGIN: Vec = (0.0, 1500.0, 0.0)


def hello(*, marker_positions: bool = True, subjects: int = 1) -> dict[str, Any]:
    out = []
    for name in ["Test", SECOND_SUBJECT][:subjects]:
        subject: dict[str, Any] = {
            "name": name,
            "segments": [{"name": n, "parent": parent} for n, (parent, _) in SEGMENTS.items()],
            "markers": list(MARKERS),
            "sticks": STICKS,
        }
        if marker_positions:
            subject["marker_positions"] = {n: {"segment": s, "position": list(p)} for n, (s, p) in MARKERS.items()}
        out.append(subject)
    return {"type": "hello", "version": 1, "server": "synthetic test recording", "subjects": out}


def frame(i: int, *, rate_hz: float, first_frame: int = 1000, subjects: int = 1) -> dict[str, Any]:
    t_s = i / rate_hz
    out = [_subject(i, t_s, "Test", (0.0, 0.0, 0.0))]
    if subjects > 1:
        out.append(_subject(i, t_s + 0.4, SECOND_SUBJECT, SECOND_ORIGIN))
    t_capture = T0_US + round(i * 1e6 / rate_hz)
    stages = {"ingest": 40 + i % 7, "label": 120 + (i * 13) % 40, "solve": 210 + (i * 29) % 90, "publish": 30}
    total = sum(stages.values())
    return {
        "type": "frame", "frame": first_frame + i, "t_capture_us": t_capture, "t_publish_us": t_capture + total,
        "latency_us": {**stages, "total": total}, "subjects": out, "unlabeled": [list(g) for g in GHOSTS],
    }


def _subject(i: int, t_s: float, subject: str, origin: Vec) -> dict[str, Any]:
    poses = poses_at(t_s, origin=origin)
    markers: dict[str, list[float] | None] = {}
    for k, name in enumerate(MARKERS):
        seg = MARKERS[name][0]
        if name == NEVER_LABELED or seg == OCCLUDED_SEGMENT:
            markers[name] = None
            continue
        m = model_marker(poses, name)
        jitter = 0.6 * math.sin(17.0 * t_s + k)   # deterministic sub-millimetre noise
        if name == OFF_MODEL:
            m = add(m, (OFF_MODEL_MM, 0.0, 0.0))
        markers[name] = [round(m[0] + jitter, 3), round(m[1] - jitter, 3), round(m[2] + jitter, 3)]
    segments = {n: {"p": [round(c, 3) for c in p], "q": [round(c, 6) for c in q], "occluded": n == OCCLUDED_SEGMENT}
                for n, (p, q) in poses.items()}
    quality = 0.97 if subject == "Test" else 0.55
    return {"name": subject, "quality": quality, "segments": segments, "markers": markers, "residual_mm": 1.3}


def write_recording(path: Path, *, frames: int = 600, rate_hz: float = 120.0, with_hello: bool = True,
                    marker_positions: bool = True, subjects: int = 1) -> Path:
    """Write a .jsonl recording of ``frames`` frames at ``rate_hz``; returns ``path``."""
    with path.open("wb") as f:
        if with_hello:
            f.write(orjson.dumps(hello(marker_positions=marker_positions, subjects=subjects)) + b"\n")
        for i in range(frames):
            f.write(orjson.dumps(frame(i, rate_hz=rate_hz, subjects=subjects)) + b"\n")
    return path
