"""The layer rule of DESIGN.md section 2, checked on the import statements of every module."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "vststream"

# layer name -> rank; a module may import only from layers of lower or equal rank,
# except where ALLOWED says otherwise.
LAYER_OF = {
    "frames": 0, "errors": 0, "types": 0, "metrics": 0,
    "template": 1, "kinematics": 1, "geometry": 1, "wire": 1,
    "labeling": 2, "solving": 2, "calibration": 2, "sim": 2,
    "sources": 3, "publishers": 3,
    "pipeline": 4,
    "cli": 5, "commands": 5, "daemon": 5, "config": 5, "logs": 5, "client": 5, "__main__": 5,
    "cpu_latency": 5,
}


def _layer(modname: str) -> str:
    parts = modname.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append(node.module)
    return [m for m in out if m == "vststream" or m.startswith("vststream.")]


def test_imports_only_point_down() -> None:
    problems = []
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(PKG.parent).with_suffix("")
        mod = ".".join(rel.parts)
        if mod.endswith(".__init__"):
            mod = mod[: -len(".__init__")]
        own = _layer(mod)
        if own not in LAYER_OF:
            continue
        for imp in _imports(path):
            other = _layer(imp)
            if other == "__init__" or other not in LAYER_OF:
                continue
            if LAYER_OF[other] > LAYER_OF[own]:
                problems.append(f"{mod} imports {imp} (layer {other} above {own})")
            # sources and publishers never import each other
            if {own, other} == {"sources", "publishers"}:
                problems.append(f"{mod} imports {imp} (sources and publishers are independent)")
            # the pipeline sees only the interfaces of the I/O edges
            if own == "pipeline" and other in {"sources", "publishers"} and not imp.endswith(".base"):
                problems.append(f"{mod} imports concrete adapter {imp}")
    assert not problems, "\n".join(problems)


def test_package_never_imports_simulators() -> None:
    bad = []
    for path in PKG.rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            bad.extend(f"{path}: {n}" for n in names if n.split(".")[0] == "simulators")
    assert not bad, bad
