"""The idle tail of lanes that refill (issue 16), from a finished study's ``steps_run``: a block
of C samples on L lanes ends when its last lane is done, and every lane steps until then
(held when it has no sample), so the lanes compute ``periods x L x D`` vehicle-steps for the
``sum(steps_run)`` the samples needed.  This replays the refill order of
``geoquad_jax._rollout.rollout_lanes`` (each lane takes the next sample of its block at the
period where its own is done) for several block sizes and lane counts, without running
anything; the study's own samples give the durations.

    python -m benchmarks.lane_tail --study DIR [--blocks 2048,4096,8192] [--lanes 256,512,1024]
                                   [--out benchmarks/lane_tail.json]

The JSON holds, per (block, lanes), the lanes' vehicle-steps over N x n_steps (``lane_steps``)
beside the samples' (``needed``) and their ratio (the tail's cost: 1.0 is no idle lane).
The blocks are consecutive samples of the study (as a device's share of a chunk is)."""

from __future__ import annotations

import argparse
import heapq
import json
import os
import sys


def lane_steps(periods, block: int, lanes: int) -> int:
    """Lane-periods the refill loop runs for samples needing ``periods`` (ints, >= 1 each) in
    blocks of ``block`` consecutive samples on ``lanes`` lanes (``min(lanes, block)``)."""
    total = 0
    for b0 in range(0, len(periods), block):
        need = periods[b0 : b0 + block]
        n_lanes = min(lanes, len(need))
        heap = [(int(need[j]), j) for j in range(n_lanes)]
        heapq.heapify(heap)
        nxt, end = n_lanes, 0
        while heap:
            t, j = heapq.heappop(heap)
            end = max(end, t)
            if nxt < len(need):
                heapq.heappush(heap, (t + int(need[nxt]), j))
                nxt += 1
        total += end * n_lanes
    return total


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.lane_tail", description=__doc__.split("\n\n")[0])
    ap.add_argument("--study", required=True, help="a study folder written with early decisions")
    ap.add_argument("--blocks", default="2048,4096,8192")
    ap.add_argument("--lanes", default="256,512,1024")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)

    import numpy as np

    from geoquad_jax._rollout import lane_period
    from geoquad_jax.basin import load_study

    res = load_study(a.study)
    if "steps_run" not in res.data:
        raise SystemExit(f"{a.study}: no steps_run field (a study written before early decisions)")
    cfg = res.config
    D = lane_period(cfg.n_steps, 1)
    sr = np.asarray(res.data["steps_run"], np.int64)
    periods = -(-sr // D)
    total = float(len(sr)) * cfg.n_steps
    out = {
        "command": "python -m benchmarks.lane_tail " + " ".join(argv if argv is not None else sys.argv[1:]),
        "study": {"mode": cfg.mode, "n_samples": len(sr), "t_final": cfg.t_final, "dt": cfg.dt},
        "period": D,
        "needed": float(sr.sum() / total),
        "rows": [],
    }
    for b in (int(x) for x in a.blocks.split(",")):
        for L in (int(x) for x in a.lanes.split(",")):
            f = lane_steps(periods, b, L) * D / total
            out["rows"].append({"block": b, "lanes": L, "lane_steps": f, "over_needed": f / out["needed"]})
            print(f"block {b:6d} lanes {L:5d}: lane-steps {f:.3f} of N x n_steps ({f / out['needed']:.3f}x needed)")
    if a.out:
        with open(a.out + ".tmp", "w") as fh:
            json.dump(out, fh, indent=1)
            fh.write("\n")
        os.replace(a.out + ".tmp", a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
