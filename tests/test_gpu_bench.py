"""``rice bench`` off the CPU, without a GPU: the ``meta`` device stands in for ``cuda:0`` (a
tensor left on the CPU next to meta weights fails exactly as it would next to CUDA weights)."""

from __future__ import annotations

import argparse

import pytest
import torch

from rice_engine.commands.bench import _size, bench_scene, count_flops
from rice_engine.refiner import Refiner


@pytest.fixture(scope="module")
def meta_refiner() -> Refiner:
    cpu = Refiner.load(device="cpu")
    return Refiner(cpu.nets, torch.device("meta"), cpu.version, cpu.meta)


def test_count_flops_builds_its_inputs_on_the_refiners_device(meta_refiner) -> None:
    frame, _ = bench_scene(3, 0, 96, 128)
    f = count_flops(meta_refiner, frame, crops=10)  # CPU-built inputs: "not on the expected device"
    assert f["backbone_flops"] > 0 and f["crop_flops"] > 0
    assert f["total_flops"] == f["backbone_flops"] + 10 * f["crop_flops"]
    # the GEMM floor is measured on that device, not on the CPU beside it
    assert f["gemm_device"] == "meta" and f["gemm_size"] == 4096


def test_count_flops_on_the_cpu_keeps_its_figures() -> None:
    r = Refiner.load(device="cpu", threads=1)
    frame, _ = bench_scene(3, 0, 96, 128)
    f = count_flops(r, frame, crops=4)
    assert f["gemm_device"] == "cpu" and f["gemm_size"] == 1024 and f["gemm_flops_per_s"] > 1e8
    assert f["floor_s"] == pytest.approx(f["total_flops"] / f["gemm_flops_per_s"])


def test_frame_size_flag() -> None:
    assert _size("160x120") == (160, 120)
    for bad in ("160", "axb", "16x16"):
        with pytest.raises(argparse.ArgumentTypeError):
            _size(bad)
