"""The daemon's processor is warmed up before the stream starts: in a fresh interpreter, no numba
kernel is loaded (or compiled) while the first real frames of a simulated walk are labeled and
solved. A kernel loaded then costs tens of ms on the event loop, on the first tracked frame.

The check runs in a subprocess: in the test process other tests have long loaded every kernel.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent(
    """
    import importlib, json, pkgutil, sys
    from numba.core.registry import CPUDispatcher
    import vststream
    from vststream import daemon
    from vststream.sim import Simulator, preset

    dispatchers = {}
    for info in pkgutil.walk_packages(vststream.__path__, "vststream."):
        if info.name.endswith("__main__"):
            continue
        mod = importlib.import_module(info.name)
        for name, obj in vars(mod).items():
            if isinstance(obj, CPUDispatcher):
                dispatchers[obj.py_func.__module__ + "." + name] = obj

    def loaded():
        return {k: len(d.overloads) for k, d in dispatchers.items()}

    subjects = daemon.load_subjects(["demo"])
    proc = daemon.default_processor_factory(subjects)
    after_warm_up = loaded()
    sim = Simulator(subjects[0].skeleton, preset(sys.argv[1], frames=400, seed=7))
    late = {}
    for i in range(400):
        proc.process(sim.frame(i).to_marker_frame())
        for k, n in loaded().items():
            if n != after_warm_up[k] and k not in late:
                late[k] = i
    print(json.dumps({"dispatchers": len(dispatchers), "used": sorted(k for k, n in after_warm_up.items() if n),
                      "late": late}))
    """
)


def _run(preset_name: str) -> dict[str, object]:
    out = subprocess.run([sys.executable, "-c", SCRIPT, preset_name], cwd=ROOT, capture_output=True, text=True,
                         timeout=300, check=True)
    result: dict[str, object] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def test_no_kernel_is_loaded_while_the_first_frames_stream() -> None:
    res = _run("stress-occlusion")
    assert isinstance(res["dispatchers"], int) and res["dispatchers"] > 20  # the scan found the kernels
    used = res["used"]
    assert isinstance(used, list)
    # the warm-up ran the solver, the assignment and the tracking searches (the scan sees them)
    assert {"vststream.solving.kernels.nb_fit", "vststream.labeling.assign._assign_dense",
            "vststream.labeling.kernels.nb_search_lost_segments", "vststream.labeling.kernels.nb_update_state"} <= set(used)
    assert res["late"] == {}, f"kernels first loaded during the stream (name: frame): {res['late']}"


def test_the_warm_up_leaves_no_count_behind() -> None:
    """The warm-up's own boots and re-initialisations (a neutral pose, then a walk elsewhere) are
    not the stream's: the daemon's processor starts with every counter at zero, so
    ``/metrics``' ``vststream_subject_*`` count the stream's (before: the demo's warm-up left 2 boots
    and a re-initialisation in them on every start)."""
    from vststream import daemon
    from vststream.labeling.labeler import SUBJECT_EVENTS

    proc = daemon.default_processor_factory(daemon.load_subjects(["demo"]))
    stats = proc.subject_stats()  # type: ignore[attr-defined]
    assert list(stats) == ["Demo"]
    assert stats["Demo"] == {**dict.fromkeys(SUBJECT_EVENTS, 0), "tracking": 0, "quality": 0.0}
    assert all(v == 0 for v in proc.stats.values()), proc.stats  # type: ignore[attr-defined]
