"""``vststream serve``: run the streaming daemon (defaults: demo model, simulator, ws://127.0.0.1:8765)."""

from __future__ import annotations

import argparse
import os
from typing import Any

from vststream import config as cfgmod
from vststream.config import Config

NAME = "serve"
HELP = "run the streaming daemon (no arguments: demo model, simulated subject, WebSocket on 127.0.0.1:8765)"


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """The options shared by ``serve`` and ``config`` (they override the file and the environment)."""
    parser.add_argument("--config", metavar="FILE", help="TOML config file (default: $VSTSTREAM_CONFIG if set)")
    parser.add_argument("--model", action="append", metavar="FILE",
                        help="subject file .vsk/.vst, or 'demo' (repeatable; replaces 'models')")
    parser.add_argument("--source", action="append", metavar="URL",
                        help="source URL, e.g. udp://:9000, sim://, file://take.vstm (repeatable)")
    parser.add_argument("--ws", metavar="HOST:PORT", help="WebSocket listen address (default 127.0.0.1:8765)")
    parser.add_argument("--no-ws", action="store_true", help="do not serve WebSocket / HTTP")
    parser.add_argument("--udp-out", action="append", metavar="HOST:PORT", help="send UDP pose datagrams (repeatable)")
    parser.add_argument("--token", help="require this bearer token from WebSocket clients")
    parser.add_argument("--record", metavar="DIR", help="record raw input (.vstm) and solved output (.jsonl)")
    parser.add_argument("--calibrate", type=float, metavar="SECONDS",
                        help="collect SECONDS of live input with the subject standing still, calibrate, save "
                        "<subject>.vsk (calibration.output_dir) and switch to it without a restart")
    parser.add_argument("--log-format", choices=["text", "json"], help="log format (json for services)")
    parser.add_argument("--log-level", choices=["debug", "info", "warning", "error"], help="log level")


def cli_overrides(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}

    def put(section: str, key: str, value: Any) -> None:
        out.setdefault(section, {})[key] = value

    if args.model:
        put("", "models", list(args.model))
    if args.source:
        put("", "sources", list(args.source))
    if args.ws:
        put("websocket", "listen", args.ws)
    if args.no_ws:
        put("websocket", "enabled", False)
    if args.udp_out:
        put("udp", "targets", list(args.udp_out))
    if args.token is not None:
        put("websocket", "token", args.token)
    if args.record:
        put("record", "directory", args.record)
    if args.calibrate is not None:
        put("calibration", "seconds", args.calibrate)
    if args.log_format:
        put("", "log_format", args.log_format)
    if args.log_level:
        put("", "log_level", args.log_level)
    return out


def load_config(args: argparse.Namespace, *, check_files: bool = True) -> Config:
    path = args.config or os.environ.get("VSTSTREAM_CONFIG") or None
    file_values = cfgmod.read_toml(path) if path else None
    return cfgmod.build(
        file_values=file_values, file_name=path or "", cli=cli_overrides(args), check_files=check_files
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from vststream import logs
    from vststream.daemon import run_daemon

    cfg = load_config(args)
    logs.configure(cfg.get("", "log_format"), cfg.get("", "log_level"))
    return run_daemon(cfg)
