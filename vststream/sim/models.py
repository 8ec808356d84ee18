"""Models for the simulator: a .vst/.vsk path, several, or the bundled demo.

Reading the model file is the template layer's job (``vststream.template.load``); this is the
one call that turns "what the user named" into the (name, Skeleton) pairs a ``Simulator``
takes, so the sim source and ``simulators/emit.py`` resolve models the same way.
"""

from __future__ import annotations

from collections.abc import Sequence

from vststream.errors import TemplateError
from vststream.kinematics.compile import compile as compile_model
from vststream.kinematics.tree import Skeleton
from vststream.template import DEMO_SPEC as DEMO
from vststream.template import load_spec

#: The name that means the bundled demo model.


def load_model(paths: str | Sequence[str] | None = None) -> list[tuple[str, Skeleton]]:
    """(name, Skeleton) per model: ``None``/``"demo"`` = the bundled demo model; a path to a
    .vst/.vsk; several paths (a sequence, or one string separated by commas). A model named
    twice gets numbered names (``Demo``, ``Demo2``)."""
    if paths is None:
        items = [DEMO]
    elif isinstance(paths, str):
        items = [p.strip() for p in paths.split(",") if p.strip()] or [DEMO]
    else:
        items = [str(p) for p in paths] or [DEMO]
    out: list[tuple[str, Skeleton]] = []
    seen: dict[str, int] = {}
    for item in items:
        model = load_spec(item)
        skel = compile_model(model)
        if skel.n_segments == 0:
            raise TemplateError("the model has no segments: nothing to simulate", path=item)
        name = skel.name or "Subject"
        seen[name] = seen.get(name, 0) + 1
        out.append((name if seen[name] == 1 else f"{name}{seen[name]}", skel))
    return out
