"""``vststream inspect MODEL [--json]`` / ``vststream inspect --demo``: print a skeleton model.

Text output: name, layout, parameters (resolved), the segment tree with joint type and DOF count,
markers with segment and resolved local position (mm, segment frame: ``p + R(q)·position`` is
the world marker for the published segment pose ``p``, ``q``), sticks and warnings.
``--json`` prints one object with ``segments: [{name, parent, joint, joint_name, dof}]``,
``markers: [{name, segment, position, status, weight}]``, ``sticks: [[m1, m2]]``,
``parameters: {name: value}`` and ``warnings``.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from vststream.errors import ConfigError
from vststream.kinematics import JointType, compile
from vststream.template import TemplateModel, load, load_demo

NAME = "inspect"
HELP = "print a skeleton template / subject file (.vst/.vsk): segments, markers, parameters"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", nargs="?", help="a .vst or .vsk file")
    parser.add_argument("--demo", action="store_true", help="inspect the bundled demo model")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def describe(model: TemplateModel) -> dict[str, Any]:
    """The model as plain data (what ``--json`` prints)."""
    values = model.parameter_values()
    segments = [
        {
            "name": s.name,
            "parent": s.parent,
            "joint": s.joint.type.name.capitalize() if s.joint.type != JointType.HARDYSPICER else "HardySpicer",
            "joint_name": s.joint.name,
            "dof": s.joint.dof,
        }
        for s in model.segments
    ]
    markers: list[dict[str, Any]] = []
    if model.segments:
        skel = compile(model)
        for i, m in enumerate(model.markers):
            markers.append(
                {
                    "name": m.name,
                    "segment": m.segment,
                    "position": [float(x) for x in skel.marker_local[i]],
                    "status": m.status,
                    "weight": m.weight,
                }
            )
    return {
        "name": model.name,
        "path": model.path,
        "layout": model.layout.value,
        "model": model.model,
        "version": model.version,
        "n_dof": model.n_dof,
        "parameters": values,
        "segments": segments,
        "markers": markers,
        "sticks": [[st.marker1, st.marker2] for st in model.sticks],
        "warnings": list(model.warnings),
    }


def _text(d: dict[str, Any]) -> str:
    out: list[str] = []
    w = out.append
    w(f"{d['name']}  ({d['path']})")
    w(f"layout {d['layout']}  MODEL={d['model'] or '-'}  VERSION={d['version'] or '-'}")
    w(f"{len(d['segments'])} segments, {d['n_dof']} joint-state entries, {len(d['markers'])} markers, "
      f"{len(d['sticks'])} sticks, {len(d['parameters'])} parameters")
    w("")
    w("segments:")
    children: dict[str | None, list[dict[str, Any]]] = {}
    for s in d["segments"]:
        children.setdefault(s["parent"], []).append(s)
    by_seg: dict[str, list[str]] = {}
    for m in d["markers"]:
        by_seg.setdefault(m["segment"], []).append(m["name"])

    def tree(parent: str | None, depth: int) -> None:
        for s in children.get(parent, []):
            marks = by_seg.get(s["name"], [])
            w(f"  {'  ' * depth}{s['name']}  [{s['joint']} {s['dof']} dof]  {len(marks)} markers")
            tree(s["name"], depth + 1)

    tree(None, 0)
    w("")
    w("markers (local position in the segment frame, mm):")
    for m in d["markers"]:
        x, y, z = m["position"]
        w(f"  {m['name']:<10s} {m['segment']:<22s} {x:9.2f} {y:9.2f} {z:9.2f}  {m['status'] or '-'}")
    w("")
    w("sticks:")
    if d["sticks"]:
        w("  " + ", ".join(f"{a}-{b}" for a, b in d["sticks"]))
    w("")
    w("parameters:")
    for k, v in d["parameters"].items():
        w(f"  {k:<32s} {v:.6g}")
    w("")
    w(f"warnings ({len(d['warnings'])}):")
    for msg in d["warnings"]:
        w(f"  {msg}")
    return "\n".join(out)


def run(args: argparse.Namespace) -> int:
    if args.demo and args.model:
        raise ConfigError(["inspect: give either MODEL or --demo, not both"])
    if args.demo:
        model = load_demo()
    elif args.model:
        model = load(args.model)
    else:
        raise ConfigError(["inspect: give a MODEL file (.vst/.vsk) or --demo"])
    d = describe(model)
    if args.json:
        print(json.dumps(d, indent=None, separators=(",", ":"), allow_nan=False))
    else:
        print(_text(d))
    return 0
