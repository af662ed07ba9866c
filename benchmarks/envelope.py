"""Wall time, boxes and peak memory of whole envelopes (prints a table).

The three readings of the paper's example, N = 40 slices, delta = 1e-3, both controllers, with
the direct envelope and with Algorithm 1 (the paper's bisection), ``--jobs`` worker processes.

    python benchmarks/envelope.py [--jobs 2] [--algorithms direct,paper] [--slices 40]
"""

from __future__ import annotations

import argparse
import os
import resource
import time
from dataclasses import replace

from gebc.config import load_scenario
from gebc.envelope import compute_envelope

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")
FILES = ["paper.toml", "paper-gains-reordered.toml", "paper-acceleration.toml"]


def peak_mb() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, kids) / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--slices", type=int, default=40)
    ap.add_argument("--delta", type=float, default=1e-3)
    ap.add_argument("--algorithms", default="direct,paper")
    args = ap.parse_args()
    print(f"{'scenario':28} {'algorithm':9} {'wall s':>8} {'boxes':>10} {'peak MB':>8} {'max bracket':>12}  values at theta = 5, 20, 35 deg")
    for file in FILES:
        sc = load_scenario(os.path.join(EXAMPLES, file))
        for algorithm in args.algorithms.split(","):
            settings = replace(sc.settings, slices=args.slices, delta=args.delta, algorithm=algorithm)
            t = time.perf_counter()
            res = compute_envelope(sc.system, sc.barrier, sc.controllers, settings, jobs=args.jobs, progress=False)
            wall = time.perf_counter() - t
            boxes = sum(e.boxes for e in res.envelopes)
            widths = [s.v_hi - s.v_lo for e in res.envelopes for s in e.slices if s.v_hi is not None]
            picks = []
            for e in res.envelopes:
                vals = []
                for deg in (5, 20, 35):
                    s = min(e.slices, key=lambda s: abs(s.theta_hi * 57.29577951308232 - deg))
                    vals.append(f"{s.value:.3f}")
                picks.append(f"{e.name}: {'/'.join(vals)}")
            print(f"{file:28} {algorithm:9} {wall:8.2f} {boxes:10d} {peak_mb():8.0f} {max(widths, default=0.0):12.2e}  {'; '.join(picks)}", flush=True)


if __name__ == "__main__":
    main()
