"""Smoke test of the benchmark suite: the tiny configuration in-process, in a temp dir.

Asserts only that the figures are finite and the files are written -- never a speed.
"""

import json
import math
import os

import pytest

from benchmarks.__main__ import main


def _numbers(obj):
    if isinstance(obj, bool):
        return
    if isinstance(obj, (int, float)):
        yield float(obj)
    elif isinstance(obj, dict):
        for k, v in obj.items():
            if k not in ("value",):
                yield from _numbers(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from _numbers(v)


@pytest.mark.slow
def test_tiny_suite_writes_finite_figures(tmp_path):
    out = tmp_path / "bench"
    assert main(["tiny", "--out", str(out)]) == 0
    for name in ("RESULTS.md", "results.json", "rate_vs_batch.png"):
        assert (out / name).is_file() and os.path.getsize(out / name) > 0, name
    res = json.loads((out / "results.json").read_text())["results"]
    nums = list(_numbers({k: v for k, v in res.items() if k != "rotorpy"}))
    assert nums and all(math.isfinite(x) for x in nums)
    rates = [r["rate"] for r in res["throughput"]["rows"]] + [r["rate"] for r in res["numpy"]["rows"]]
    assert rates and all(r > 0 for r in rates)
    assert all(r["finite"] for r in res["throughput"]["rows"])
    assert res["limits"]["costs"][0]["flops_per_vehicle_step"] > 0
    assert "Summary" in (out / "RESULTS.md").read_text()


def test_lane_tail_replays_the_refill_order():
    """benchmarks/lane_tail.py: lanes take the next sample when theirs is done; a block ends
    with its last lane; blocks are independent (counts in lane-periods, by hand)."""
    from benchmarks.lane_tail import lane_steps

    assert lane_steps([1, 1, 1, 1], 4, 2) == 2 * 2  # two rounds on two lanes
    assert lane_steps([3, 1, 1, 1], 4, 2) == 3 * 2  # lane 1 serves three samples while lane 0 one
    assert lane_steps([1, 1, 1, 3], 4, 2) == 4 * 2  # the long one taken last: a tail of 2
    assert lane_steps([2, 2, 5], 2, 4) == 2 * 2 + 5 * 1  # blocks of 2: (2, 2) on 2 lanes, (5) on 1
    assert lane_steps([1, 2, 3], 8, 8) == 3 * 3  # more lanes than samples: min(lanes, block)


def test_lanes_round_ratios_pair_neighbouring_runs():
    """benchmarks/lanes.py --repeat: each row over its own round's first row (by hand), the
    median over complete rounds; an incomplete last round is left out."""
    from benchmarks.lanes import round_ratios

    rows = [{"run_s": t} for t in (10.0, 7.0, 20.0, 15.0, 12.0, 8.4, 99.0)]
    r = round_ratios(rows, 2)
    assert r[0]["per_round"] == [1.0, 1.0, 1.0]
    assert r[1]["per_round"] == [0.7, 0.75, 0.7] and abs(r[1]["median"] - 0.7) < 1e-12
