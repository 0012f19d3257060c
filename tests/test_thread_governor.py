"""The CPU worker's thread governor (``ThreadGovernor`` in service/runtime/worker.py): one torch thread while another
process keeps the cores busy, the full team again after a probe finds them free; and in a real
server, a worker beside a CPU hog goes down to one thread."""

from __future__ import annotations

import pytest

from service.runtime.worker import ThreadGovernor


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_shared_cores_mean_one_thread_and_a_probe_brings_the_team_back():
    clock, applied = Clock(), []
    g = ThreadGovernor(2, applied.append, low=0.8, probe_after_s=30.0, clock=clock)
    assert g.observe(0.3, 0.55) is None and g.threads == 2  # 0.92 of two threads: the cores are ours
    assert g.observe(0.5, 0.65) == 1 and applied == [1]  # 0.65: shared
    clock.t = 10.0
    assert g.observe(0.35, 0.34) is None and g.threads == 1  # one thread: no verdict until the probe
    clock.t = 31.0
    assert g.observe(0.35, 0.34) == 2 and applied == [1, 2]  # probe
    assert g.observe(0.6, 0.7) == 1  # still shared: back to one thread, the next probe 30 s later
    clock.t = 50.0
    assert g.observe(0.35, 0.34) is None
    clock.t = 62.0
    assert g.observe(0.35, 0.34) == 2
    assert g.observe(0.24, 0.44) is None and g.threads == 2  # free again: stays
    assert g.reductions == 2


def test_short_requests_and_single_thread_workers_are_left_alone():
    applied = []
    g = ThreadGovernor(2, applied.append, min_wall_s=0.05)
    assert g.observe(0.01, 0.001) is None and g.threads == 2  # too short to judge
    one = ThreadGovernor(1, applied.append)
    assert not one.active and one.observe(1.0, 0.1) is None
    assert applied == []
    with pytest.raises(ValueError):
        ThreadGovernor(0, applied.append)


def test_the_worker_config_turns_it_on_for_cpu_slots_only():
    from types import SimpleNamespace

    from service.config import Settings
    from service.runtime.pool import WorkerPool

    def cfg(settings, device):
        return WorkerPool._worker_cfg(SimpleNamespace(settings=settings, _slots=[device]), device)

    assert cfg(Settings(devices="cpu"), "cpu")["thread_governor"] is True
    assert cfg(Settings(devices="cpu"), "cuda:0")["thread_governor"] is False
    assert cfg(Settings(devices="cpu", thread_governor=False), "cpu")["thread_governor"] is False
