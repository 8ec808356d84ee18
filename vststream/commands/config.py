"""``vststream config --show``: print the effective configuration (file < environment < options)."""

from __future__ import annotations

import argparse

from vststream.commands.serve import add_config_arguments, load_config
from vststream.config import render_toml

NAME = "config"
HELP = "check the configuration and print the effective values (--show)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--show", action="store_true", help="print the effective configuration as TOML")
    parser.add_argument("--show-secrets", action="store_true", help="do not mask the token")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args)
    if args.show or args.show_secrets:
        print(render_toml(cfg, show_secrets=args.show_secrets), end="")
    else:
        print("configuration is valid")
    return 0
