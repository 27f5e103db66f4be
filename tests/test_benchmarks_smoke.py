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
