"""Config: file < environment < command line, every problem reported at once with its key path."""

from __future__ import annotations

from pathlib import Path

import pytest

from vststream import config
from vststream.errors import ConfigError


def test_defaults() -> None:
    cfg = config.build(environ={})
    assert cfg.get("", "models") == ["demo"] and cfg.get("", "sources") == ["sim://"]
    assert cfg.get("websocket", "listen") == "127.0.0.1:8765" and cfg.get("websocket", "compression") is False


def test_layering_file_env_cli(tmp_path: Path) -> None:
    f = tmp_path / "v.toml"
    f.write_text('sources = ["udp://:9000"]\n[websocket]\nlisten = "0.0.0.0:9999"\nmax_clients = 10\n[udp]\ntargets = ["127.0.0.1:9100"]\n')
    cfg = config.build(
        file_values=config.read_toml(f), file_name=str(f),
        environ={"VSTSTREAM_WEBSOCKET_MAX_CLIENTS": "20", "VSTSTREAM_RECORD_RAW": "false"},
        cli={"websocket": {"listen": "127.0.0.1:1234"}},
    )
    assert cfg.get("", "sources") == ["udp://:9000"]
    assert cfg.get("websocket", "listen") == "127.0.0.1:1234"
    assert cfg.get("websocket", "max_clients") == 20
    assert cfg.get("record", "raw") is False
    assert cfg.origin["websocket.listen"] == "command line" and cfg.origin["websocket.max_clients"] == "environment"
    shown = config.render_toml(cfg)
    assert 'listen = "127.0.0.1:1234"  # command line' in shown


def test_five_mistakes_are_reported_together(tmp_path: Path) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(
        'sources = ["nosuch://x"]\n'
        'models = ["/nonexistent/subject.vsk"]\n'
        "[websocket]\nlisten = \"localhost\"\nstall_timeout_s = -1\nmax_clent = 3\n"
    )
    with pytest.raises(ConfigError) as info:
        config.build(file_values=config.read_toml(f), file_name=str(f), environ={})
    problems = info.value.problems
    assert len(problems) == 5, problems
    text = "\n".join(problems)
    for needle in ("sources[0]", "models[0]", "websocket.listen", "websocket.stall_timeout_s", "websocket.max_clent"):
        assert needle in text
    assert "did you mean websocket.max_clients" in text


def test_env_and_types_errors() -> None:
    with pytest.raises(ConfigError) as info:
        config.build(environ={"VSTSTREAM_WEBSOCKET_MAX_CLIENTS": "many", "VSTSTREAM_NOPE": "1"})
    text = "\n".join(info.value.problems)
    assert "VSTSTREAM_WEBSOCKET_MAX_CLIENTS" in text and "expected an integer" in text
    assert "VSTSTREAM_NOPE: unknown variable" in text


def test_bad_toml_names_the_file(tmp_path: Path) -> None:
    f = tmp_path / "broken.toml"
    f.write_text("[websocket\n")
    with pytest.raises(ConfigError, match=r"broken\.toml: not valid TOML"):
        config.read_toml(f)


def test_host_port() -> None:
    assert config.parse_host_port("[::1]:80") == ("::1", 80)
    assert config.parse_host_port(":9000") == ("0.0.0.0", 9000)
    with pytest.raises(ValueError):
        config.parse_host_port("nope")
