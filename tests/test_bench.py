"""``rice bench`` (reference case only): runs with the shipped weights, cached and uncached agree."""

from __future__ import annotations

import json


def test_bench_reference_case_cached_equals_uncached_and_is_faster(tmp_path):
    from rice_engine.commands.bench import format_report, run_bench

    r = run_bench(repeats=1, sweep=False, threads=2)
    ref = r["reference"]
    assert ref["identical_labels"] is True
    # the uncached mode re-encodes every graph: many more crops, and slower
    assert ref["uncached"]["crops_encoded"] > 3 * ref["cached"]["crops_encoded"]
    assert ref["speedup"] > 1.5
    # one round = one cached and one uncached run, taken in turns
    assert len(ref["cached"]["totals"]) == len(ref["uncached"]["totals"]) == 1
    assert ref["speedup_rounds"]["min"] == ref["speedup_rounds"]["max"] > 1.5
    assert ref["cached"]["graphs"] == ref["uncached"]["graphs"] >= 2
    assert r["flops"]["floor_s"] > 0 and r["flops"]["times_floor"] > 1
    # the shipped checkpoint weighs unsupported seams: the same search with its seam term, timed beside
    assert ref["seams"]["seam_weight"] == 4.0 and len(ref["seams"]["totals"]) == 1
    text = format_report(r)
    assert "identical labels: True" in text and "seam term (weight 4)" in text
    json.dumps(r)  # what --json writes


def test_bench_refuses_zero_repeats():
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "service.cli", "bench", "--repeats", "0", "--no-sweep"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "--repeats: must be at least 1, got 0" in p.stderr
