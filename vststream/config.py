"""The daemon's configuration: TOML file < ``VSTSTREAM_*`` environment < command line.

Every problem is collected and reported at once with its key path (``ConfigError.problems``),
unknown keys with a "did you mean" suggestion (as mopidy does). ``render_toml`` prints the
effective configuration for ``vststream config --show`` (the token masked).

Environment: ``VSTSTREAM_<SECTION>_<KEY>`` (``VSTSTREAM_WEBSOCKET_LISTEN=0.0.0.0:8765``), top-level
keys without a section (``VSTSTREAM_SOURCES=udp://:9000,sim://``); lists are comma separated,
booleans ``1/0/true/false/yes/no/on/off``.
"""

from __future__ import annotations

import difflib
import math
import os
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vststream.cpu_latency import MAX_US as CPU_LATENCY_MAX_US
from vststream.errors import ConfigError, SourceError, VstStreamError
from vststream.sources.base import SourceUrl

DEMO_MODEL = "demo"
DEFAULT_SOURCE = "sim://"
DEFAULT_WS = "127.0.0.1:8765"
#: Largest config file read (bytes).
MAX_CONFIG_BYTES = 1024 * 1024

#: ``VSTSTREAM_*`` variables that are not config keys.
ENV_NOT_KEYS = frozenset({"VSTSTREAM_CONFIG"})

Validator = Callable[[Any], str | None]


@dataclass(frozen=True, slots=True)
class Key:
    kind: type | tuple[type, ...]
    default: Any
    help: str
    check: Validator | None = None
    secret: bool = False


def _positive(v: Any) -> str | None:
    return None if v > 0 else "must be greater than 0"


def _non_negative(v: Any) -> str | None:
    return None if v >= 0 else "must be 0 or more"


def _one_of(*choices: str) -> Validator:
    def check(v: Any) -> str | None:
        return None if v in choices else f"must be one of {', '.join(repr(c) for c in choices)}"

    return check


def _host_port(v: Any) -> str | None:
    try:
        parse_host_port(v)
    except ValueError as exc:
        return str(exc)
    return None


def _host_ports(v: Any) -> str | None:
    for i, item in enumerate(v):
        err = _host_port(item)
        if not err and parse_host_port(item)[1] == 0:
            err = "port 0 is not a destination (give the receiver's port)"
        if err:
            return f"entry {i} ({item!r}): {err}"
    return None


def _port(v: Any) -> str | None:
    return None if 0 <= v <= 65535 else "must be a port from 0 to 65535"


def parse_host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``[v6]:PORT`` or ``:PORT`` (all interfaces) → (host, port); raise ``ValueError``."""
    t = str(text).strip()
    if t.startswith("["):
        host, sep, rest = t[1:].partition("]")
        if not sep or not rest.startswith(":"):
            raise ValueError(f"{text!r} is not HOST:PORT")
        port_s = rest[1:]
    else:
        host, sep, port_s = t.rpartition(":")
        if not sep:
            raise ValueError(f"{text!r} is not HOST:PORT")
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"{text!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"{text!r}: port {port} is out of range")
    return host or "0.0.0.0", port


SCHEMA: dict[str, dict[str, Key]] = {
    "": {
        "models": Key(list, [DEMO_MODEL], "subject files (.vsk/.vst), or \"demo\" for the bundled model"),
        "sources": Key(list, [DEFAULT_SOURCE], "source URLs (udp://, serial://, can://, file://, c3d://, sim://)"),
        "log_format": Key(str, "text", "text or json", _one_of("text", "json")),
        "log_level": Key(str, "info", "debug, info, warning or error", _one_of("debug", "info", "warning", "error")),
    },
    "pipeline": {
        "merge": Key(str, "time", "several sources: merged by capture time, or one source per subject (\"per-subject\")",
                     _one_of("time", "per-subject")),
        "merge_window_us": Key(int, 2000, "frames of different sources this close in capture time are merged", _positive),
        "processing": Key(str, "thread", "label + solve: \"thread\" on the event loop while frames are cheap and "
                          "in a worker thread while they are slow (a boot), \"process\" in a child process "
                          "(its own core), \"inline\" always on the loop", _one_of("thread", "process", "inline")),
        "queue_frames": Key(int, 2, "frames that may wait for label + solve; beyond it the oldest is dropped",
                            lambda v: None if 1 <= v <= 1000 else "must be from 1 to 1000"),
        "restart_sources": Key(bool, True, "reopen a source that fails or ends, with a capped backoff"),
        "stale_after_ms": Key((int, float), 20, "a frame this much further behind the stream's usual lag (ms) "
                              "is skipped unprocessed while a newer one waits (latest wins, counted as stale "
                              "drops); more keeps the frames of a short stall, published that much later",
                              _positive),
        "busy_poll": Key(bool, False, "spin the event loop between frames while input flows (one core stays "
                         "busy): a CPU that idles between frames runs label + solve 1.6-1.8x slower "
                         "(docs/latency.md)"),
        "busy_poll_above_hz": Key((int, float), 500, "spin the event loop between frames, as busy_poll does, "
                                  "while frames arrive at this rate or faster (Hz): at 1 kHz the daemon is "
                                  "most of a core busy anyway and idle gaps cost it the most; 0 = only "
                                  "with busy_poll", _non_negative),
        "cpu_latency_us": Key(int, -1, "hold a Linux CPU latency request (/dev/cpu_dma_latency, needs root or a "
                              "udev rule) while the daemon runs: idle CPUs wake within this many µs; 0 = "
                              "they poll instead of halting, so frames run nearly as fast as with busy_poll "
                              "while the daemon sleeps (the whole machine stays awake: more power); "
                              "-1 = off (docs/latency.md)",
                              lambda v: None if -1 <= v <= CPU_LATENCY_MAX_US else f"must be -1 (off) or 0 to {CPU_LATENCY_MAX_US}"),
    },
    "calibration": {
        "seconds": Key((int, float), 0, "calibrate every subject from this many seconds of live input at start "
                       "(the subject standing still), then switch to it; 0 = off", _non_negative),
        "output_dir": Key(str, ".", "where the calibrated subject files (<subject>.vsk) are written"),
    },
    "health": {
        "stale_after_s": Key((int, float), 2.0, "/healthz answers 503 when no frame arrived for this long", _positive),
    },
    "websocket": {
        "enabled": Key(bool, True, "serve the WebSocket API, /healthz, /metrics and the viewer"),
        "listen": Key(str, DEFAULT_WS, "HOST:PORT", _host_port),
        "token": Key(str, "", "bearer token required from clients (empty = none)", secret=True),
        "allowed_origins": Key(list, [], "Origin values accepted on the upgrade (empty = any)"),
        "tls_cert": Key(str, "", "PEM certificate for wss:// (with tls_key)"),
        "tls_key": Key(str, "", "PEM private key for wss://"),
        "compression": Key(bool, False, "permessage-deflate (costly: ~170 µs per client message)"),
        "max_message_bytes": Key(int, 65536, "largest client message accepted", _positive),
        "ping_interval_s": Key((int, float), 5.0, "keepalive ping period (0 = off)", _non_negative),
        "ping_timeout_s": Key((int, float), 5.0, "a client that does not answer a ping within this is dropped", _non_negative),
        "stall_timeout_s": Key((int, float), 3.0, "a client that stops reading this long is aborted", _positive),
        "max_clients": Key(int, 2000, "most simultaneous WebSocket clients", _positive),
    },
    "udp": {
        "targets": Key(list, [], "HOST:PORT receivers of the VSTU pose datagrams", _host_ports),
        "multicast": Key(bool, False, "allow multicast group targets"),
        "multicast_ttl": Key(int, 1, "multicast TTL / hop limit", _positive),
    },
    "record": {
        "directory": Key(str, "", "record into this directory (empty = off)"),
        "raw": Key(bool, True, "write the raw input as .vstm"),
        "solved": Key(bool, True, "write the solved output as .jsonl"),
        "rotate_mb": Key((int, float), 512, "start a new file past this size (MB)", _positive),
        "flush_interval_s": Key((int, float), 0.25, "write to disk at least this often (≤ 1 s)",
                                lambda v: None if 0 < v <= 1 else "must be greater than 0 and at most 1"),
    },
}


@dataclass(frozen=True, slots=True, kw_only=True)
class Config:
    """The validated configuration: ``values[section][key]`` with every default filled in."""

    values: dict[str, dict[str, Any]]
    origin: dict[str, str]  # "section.key" -> where the value came from

    def get(self, section: str, key: str) -> Any:
        return self.values[section][key]


def _path(section: str, key: str) -> str:
    return key if not section else f"{section}.{key}"


def _type_name(kind: type | tuple[type, ...]) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    names = {int: "an integer", float: "a number", str: "a string", bool: "true or false", list: "a list"}
    if set(kinds) == {int, float}:
        return "a number"
    return " or ".join(names.get(k, k.__name__) for k in kinds)


def _check_type(value: Any, key: Key) -> bool:
    kinds = key.kind if isinstance(key.kind, tuple) else (key.kind,)
    if isinstance(value, bool) and bool not in kinds:
        return False
    if not isinstance(value, kinds):
        return False
    return not (isinstance(value, float) and not math.isfinite(value))


def _parse_env_value(raw: str, key: Key) -> Any:
    kinds = key.kind if isinstance(key.kind, tuple) else (key.kind,)
    if list in kinds:
        return [item.strip() for item in raw.split(",") if item.strip()]
    if bool in kinds:
        v = raw.strip().lower()
        if v in {"1", "true", "yes", "on"}:
            return True
        if v in {"0", "false", "no", "off"}:
            return False
        return raw
    if int in kinds:
        try:
            return int(raw)
        except ValueError:
            if float not in kinds:
                return raw
    if float in kinds:
        try:
            return float(raw)
        except ValueError:
            return raw
    return raw


def read_toml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > MAX_CONFIG_BYTES:
            raise ConfigError([f"{p}: {size} bytes is over the config size limit of {MAX_CONFIG_BYTES}"])
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError([f"{p}: config file not found"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"{p}: cannot read: {exc}"]) from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"{p}: not valid TOML: {exc}"]) from exc
    return data


def env_overrides(environ: Mapping[str, str]) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """``VSTSTREAM_*`` variables → nested overrides, plus problems (unknown variables)."""
    out: dict[str, dict[str, Any]] = {}
    problems: list[str] = []
    names: dict[str, tuple[str, str]] = {}
    for section, keys in SCHEMA.items():
        for key in keys:
            env = "VSTSTREAM_" + (f"{section}_{key}" if section else key).upper()
            names[env] = (section, key)
    for env, raw in environ.items():
        if not env.startswith("VSTSTREAM_") or env in ENV_NOT_KEYS:
            continue
        if env not in names:
            near = difflib.get_close_matches(env, list(names), n=1)
            hint = f" (did you mean {near[0]}?)" if near else ""
            problems.append(f"environment {env}: unknown variable{hint}")
            continue
        section, key = names[env]
        out.setdefault(section, {})[key] = _parse_env_value(raw, SCHEMA[section][key])
    return out, problems


def build(
    *,
    file_values: Mapping[str, Any] | None = None,
    file_name: str = "",
    environ: Mapping[str, str] | None = None,
    cli: Mapping[str, Mapping[str, Any]] | None = None,
    check_files: bool = True,
) -> Config:
    """Merge defaults < file < environment < CLI, validate everything, raise one ``ConfigError``."""
    problems: list[str] = []
    values: dict[str, dict[str, Any]] = {s: {k: key.default for k, key in keys.items()} for s, keys in SCHEMA.items()}
    origin: dict[str, str] = {}
    where = f"{file_name}: " if file_name else ""

    def put(section: str, key: str, value: Any, src: str, prefix: str) -> None:
        spec = SCHEMA[section][key]
        path = _path(section, key)
        if not _check_type(value, spec):
            problems.append(f"{prefix}{path}: expected {_type_name(spec.kind)}, got {value!r}")
            return
        if spec.kind is list or (isinstance(spec.kind, tuple) and list in spec.kind):
            bad = [v for v in value if not isinstance(v, str)]
            if bad:
                problems.append(f"{prefix}{path}: every entry must be a string, got {bad[0]!r}")
                return
        if spec.check is not None:
            err = spec.check(value)
            if err:
                problems.append(f"{prefix}{path}: {err} (got {value!r})")
                return
        values[section][key] = value
        origin[path] = src

    # file
    for top, val in (file_values or {}).items():
        if top in SCHEMA[""]:
            put("", top, val, "file", where)
        elif top in SCHEMA and top != "":
            if not isinstance(val, dict):
                problems.append(f"{where}{top}: expected a table [{top}], got {val!r}")
                continue
            for key, v in val.items():
                if key not in SCHEMA[top]:
                    near = difflib.get_close_matches(key, list(SCHEMA[top]), n=1)
                    hint = f" (did you mean {top}.{near[0]}?)" if near else ""
                    problems.append(f"{where}{top}.{key}: unknown key{hint}")
                    continue
                put(top, key, v, "file", where)
        else:
            choices = [k for k in SCHEMA if k] + list(SCHEMA[""])
            near = difflib.get_close_matches(top, choices, n=1)
            hint = f" (did you mean {near[0]}?)" if near else ""
            problems.append(f"{where}{top}: unknown key{hint}")
    # environment
    env_vals, env_problems = env_overrides(environ if environ is not None else os.environ)
    problems.extend(env_problems)
    for section, keys in env_vals.items():
        for key, v in keys.items():
            env = "VSTSTREAM_" + (f"{section}_{key}" if section else key).upper()
            put(section, key, v, "environment", f"environment {env} → ")
    # command line
    for cli_section, cli_keys in (cli or {}).items():
        for key, v in cli_keys.items():
            put(cli_section, key, v, "command line", "command line → ")

    # cross-field checks
    if not values[""]["sources"]:
        problems.append("sources: at least one source is needed")
    for i, url in enumerate(values[""]["sources"]):
        try:
            parsed = SourceUrl.parse(url)
        except SourceError as exc:
            problems.append(f"sources[{i}]: {exc}")
            continue
        known = _known_schemes()
        if known and parsed.scheme not in known:
            problems.append(f"sources[{i}]: unknown scheme {parsed.scheme!r} in {url!r} (known: {', '.join(sorted(known))})")
            continue
        problem = _source_problem(url)
        if problem:
            problems.append(f"sources[{i}]: {problem}")
    if not values[""]["models"]:
        problems.append("models: at least one model is needed")
    if check_files:
        for i, m in enumerate(values[""]["models"]):
            if m != DEMO_MODEL and not Path(m).is_file():
                problems.append(f"models[{i}]: model file {m!r} not found")
    ws = values["websocket"]
    if bool(ws["tls_cert"]) != bool(ws["tls_key"]):
        problems.append("websocket.tls_cert / websocket.tls_key: give both or neither")
    if check_files:
        for k in ("tls_cert", "tls_key"):
            if ws[k] and not Path(ws[k]).is_file():
                problems.append(f"websocket.{k}: file {ws[k]!r} not found")
    if values["pipeline"]["merge"] == "per-subject":
        n_src, n_mod = len(values[""]["sources"]), len(values[""]["models"])
        if n_src != n_mod:
            problems.append(
                f"pipeline.merge: 'per-subject' needs one source per model, got {n_src} sources and {n_mod} models"
            )
    if problems:
        raise ConfigError(problems)
    return Config(values=values, origin=origin)


def _source_problem(url: str) -> str | None:
    """Build (never open) the source, so a bad port or parameter is reported with the rest."""
    from vststream.sources.registry import open_source

    try:
        open_source(url)
    except VstStreamError as exc:
        return str(exc)
    return None


def _known_schemes() -> set[str]:
    """Source schemes the registry knows (empty when the registry cannot be loaded)."""
    try:
        from importlib.metadata import entry_points

        names = {ep.name for ep in entry_points(group="vststream.sources")}
    except Exception:  # metadata missing: skip the check rather than guess
        return set()
    return names


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    s = str(v).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{s}"'


def render_toml(cfg: Config, *, show_secrets: bool = False) -> str:
    """The effective configuration as TOML, each value commented with where it came from."""
    lines: list[str] = ["# effective vststream configuration (defaults < file < environment < command line)"]
    for section, keys in SCHEMA.items():
        if section:
            lines.append("")
            lines.append(f"[{section}]")
        for key, spec in keys.items():
            v = cfg.values[section][key]
            if spec.secret and v and not show_secrets:
                v = "********"
            src = cfg.origin.get(_path(section, key), "default")
            lines.append(f"{key} = {_toml_value(v)}  # {src}: {spec.help}")
    return "\n".join(lines) + "\n"
