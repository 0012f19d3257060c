"""Settings: one object from RICE_* variables, the same names as `rice serve` flags."""

from __future__ import annotations

import argparse

import pytest
from pydantic import ValidationError

from service import serve_cli
from service.config import Settings


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers()
    serve_cli.register(sub)
    return p


def test_every_setting_is_a_flag_and_an_env_var(monkeypatch) -> None:
    p = parser()
    serve = p._subparsers._group_actions[0].choices["serve"]
    flags = {a.dest: a.option_strings for a in serve._actions if a.dest != "help"}
    for name in Settings.model_fields:
        assert flags.get(name, [None])[0] == "--" + name.replace("_", "-"), name
    required = {"host", "http_port", "grpc_port", "devices", "workers_per_device", "torch_threads", "queue_size",
                "max_image_pixels", "max_payload_bytes", "max_objects", "max_nodes", "max_edges", "max_deadline_ms",
                "default_deadline_ms", "weights", "engine", "log_level", "api_key", "heartbeat_interval_s",
                "stall_timeout_s", "drain_timeout_s", "grpc_max_connection_age_s"}
    assert required <= set(Settings.model_fields)


def test_env_then_flags(monkeypatch) -> None:
    monkeypatch.setenv("RICE_QUEUE_SIZE", "7")
    monkeypatch.setenv("RICE_DEVICES", "cuda:0,cuda:1")
    monkeypatch.setenv("RICE_PUBLIC_PROBES", "false")
    monkeypatch.setenv("RICE_LOG_LEVEL", "WARNING")
    s = Settings()
    assert s.queue_size == 7 and s.device_list() == ["cuda:0", "cuda:1"] and not s.public_probes
    assert s.log_level == "warning"
    args = parser().parse_args(["serve", "--queue-size", "3", "--workers-per-device", "2", "--public-probes"])
    s2 = serve_cli.settings_from_args(args)
    assert s2.queue_size == 3, "a flag wins over the environment"
    assert s2.slots() == ["cuda:0", "cuda:0", "cuda:1", "cuda:1"] and s2.public_probes
    assert s2.devices == "cuda:0,cuda:1", "an unset flag keeps the environment's value"


@pytest.mark.parametrize("kw", [{"devices": "gpu"}, {"devices": "cuda:x"}, {"queue_size": -1},
                                {"engine": "nocolon"}, {"log_level": "loud"}, {"http_port": 70000}])
def test_bad_settings_are_refused(kw) -> None:
    with pytest.raises(ValidationError):
        Settings(**kw)


def test_cpu_threads_split_the_cores(monkeypatch) -> None:
    monkeypatch.setattr("os.cpu_count", lambda: 16)
    s = Settings(devices="cpu", workers_per_device=4)
    assert s.slots() == ["cpu"] * 4 and s.threads_for("cpu", 4) == 4
    assert Settings(torch_threads=3).threads_for("cpu", 4) == 3
    assert s.min_ready(4) == 4 and Settings(ready_min_workers=2).min_ready(4) == 2
