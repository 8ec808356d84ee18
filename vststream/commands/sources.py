"""``vststream sources``: the registered marker sources, their URL forms and what they are."""

from __future__ import annotations

import argparse

from vststream.sources.registry import list_sources, unavailable_sources

NAME = "sources"
HELP = "list the registered marker sources and their URL forms"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--all", action="store_true", help="also list sources that cannot be loaded here, with why"
    )


def run(args: argparse.Namespace) -> int:
    for name, cls in list_sources():
        print(f"{name:8s} {cls.DESCRIPTION}")
        for form in cls.URL_FORMS:
            print(f"         {form}")
    missing = unavailable_sources()
    if missing:
        if args.all:
            for name, why in missing.items():
                print(f"{name:8s} (unavailable: {why})")
        else:
            print(f"({len(missing)} more registered but not loadable here: {', '.join(missing)}; see --all)")
    return 0
