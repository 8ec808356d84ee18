"""The ``vststream`` command line: a thin dispatcher over ``vststream.commands.*``.

Each module in ``vststream.commands`` defines ``NAME``, ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``. A user error (``VstStreamError``) prints one line and exits 2, never a
traceback.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Sequence
from types import ModuleType

from vststream import __version__
from vststream.errors import ConfigError, VstStreamError


def _command_modules() -> list[ModuleType]:
    import vststream.commands as pkg

    mods = []
    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        mods.append(importlib.import_module(f"vststream.commands.{info.name}"))
    return mods


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vststream",
        description="Live motion-capture streaming: label marker clouds against a Vicon "
        "skeleton, solve the pose, stream segment poses.",
    )
    parser.add_argument("--version", action="version", version=f"vststream {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _command_modules():
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    run = getattr(args, "_run", None)
    if run is None:
        parser.print_help()
        return 2
    try:
        return int(run(args))
    except ConfigError as exc:
        if len(exc.problems) > 1:
            # every problem on its own line, each with its key path
            print(f"vststream {args.command}: {len(exc.problems)} configuration errors:", file=sys.stderr)
            for problem in exc.problems:
                print(f"  {problem}", file=sys.stderr)
        else:
            print(f"vststream {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except VstStreamError as exc:
        print(f"vststream {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # the reader went away (e.g. `vststream inspect M | head`): not an error of ours
        _silence_stdout()
        return 0


def _silence_stdout() -> None:
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except OSError:
        pass


if __name__ == "__main__":
    sys.exit(main())
