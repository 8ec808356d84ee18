"""``pipeline.cpu_latency_us``: a Linux PM QoS CPU latency request held while the daemon runs
(``vststream.cpu_latency``), against the machine's real ``/dev/cpu_dma_latency`` where this process may
write it (root on Linux), and its refusals everywhere."""

from __future__ import annotations

import logging
import os
import struct
from pathlib import Path

import pytest

from vststream import config, cpu_latency
from vststream.cpu_latency import DEVICE, MAX_US, CpuLatencyRequest, latency_in_force
from vststream.daemon import Daemon
from vststream.errors import ConfigError

writable = pytest.mark.skipif(not os.access(DEVICE, os.W_OK),
                              reason=f"needs write access to {DEVICE} (Linux, root or a udev rule)")


@writable
def test_a_request_is_in_force_while_open_and_gone_when_closed() -> None:
    before = latency_in_force()
    with CpuLatencyRequest(123) as req:
        assert req.held
        assert latency_in_force() == min(before, 123)   # the smallest open request wins
    assert not req.held
    assert latency_in_force() == before
    req.close()   # closing twice is harmless


def test_a_device_that_cannot_be_written_is_an_error_naming_it(tmp_path: Path) -> None:
    missing = tmp_path / "no-such-device"
    req = CpuLatencyRequest(0, device=str(missing))
    with pytest.raises(OSError, match=f"cannot open {missing}") as info:
        req.open()
    assert info.value.errno is not None
    assert not req.held
    with pytest.raises(OSError, match="cannot open"):
        CpuLatencyRequest(0, device=str(tmp_path)).open()   # a directory
    assert not req.held


@pytest.mark.parametrize("us", [-1, MAX_US + 1])
def test_a_request_out_of_the_kernels_range_is_refused(us: int) -> None:
    with pytest.raises(ValueError, match="from 0 to"):
        CpuLatencyRequest(us)


def test_config_key_defaults_off_and_rejects_out_of_range() -> None:
    assert config.build(environ={}).get("pipeline", "cpu_latency_us") == -1
    assert config.build(environ={"VSTSTREAM_PIPELINE_CPU_LATENCY_US": "0"}).get("pipeline", "cpu_latency_us") == 0
    with pytest.raises(ConfigError) as info:
        config.build(environ={"VSTSTREAM_PIPELINE_CPU_LATENCY_US": "-5"})
    assert any("pipeline.cpu_latency_us" in p for p in info.value.problems)


def test_the_daemon_warns_and_runs_on_when_the_request_cannot_be_placed(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    # no device here can refuse root, so a path that does not exist stands in for one
    monkeypatch.setattr(cpu_latency, "DEVICE", str(tmp_path / "cpu_dma_latency"))
    d = Daemon(config.build(environ={"VSTSTREAM_PIPELINE_CPU_LATENCY_US": "0"}))
    with caplog.at_level(logging.WARNING, logger="vststream"):
        d._request_cpu_latency()
    assert d._cpu_latency is None
    assert any("pipeline.cpu_latency_us = 0" in r.getMessage() and "cpu_dma_latency" in r.getMessage()
               and "running without it" in r.getMessage() for r in caplog.records)


def test_the_daemon_places_a_request_only_when_configured(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # a plain file takes any write: a request placed by mistake would show in it
    stand_in = tmp_path / "cpu_dma_latency"
    stand_in.write_bytes(b"")
    monkeypatch.setattr(cpu_latency, "DEVICE", str(stand_in))
    d = Daemon(config.build(environ={}))
    d._request_cpu_latency()
    assert d._cpu_latency is None and stand_in.read_bytes() == b""
    d = Daemon(config.build(environ={"VSTSTREAM_PIPELINE_CPU_LATENCY_US": "25"}))
    d._request_cpu_latency()
    try:
        assert d._cpu_latency is not None and d._cpu_latency.held
        assert stand_in.read_bytes() == struct.pack("=i", 25)
    finally:
        d._cpu_latency.close()
