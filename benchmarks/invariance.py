"""Size and cost of the certified forward-invariant sets S (gebc.invariance), prints a table.

The paper's K1 and K2 with their gains reordered {kp, kd} (examples/paper-gains-reordered.toml)
and their certified envelope (docs/paper-gains-reordered/envelope.json, N = 40, delta = 1e-3).
For each controller: the area of S's (theta, |Omega|) region against the envelope's, the same
weighted by the share of rate directions the end cap keeps, theta_S and the cap slope m, the
number of obligations and boxes, and the wall time to certify S (float search, then the proofs),
optionally a short Monte Carlo from S.

    python benchmarks/invariance.py [--coarsen 1] [--jobs 2] [--grow 0] [--monte-carlo 0] [--controllers K1 K2]
"""

from __future__ import annotations

import argparse
import math
import os
import time

from gebc.conditions import Conditions
from gebc.config import load_scenario
from gebc.invariance import InvariantSettings, certify_invariant, validate, validation_table
from gebc.results import EnvelopeResult
from gebc.safety_filter import CertifiedRegion

ROOT = os.path.join(os.path.dirname(__file__), "..")
SCENARIO = os.path.join(ROOT, "examples", "paper-gains-reordered.toml")
ENVELOPE = os.path.join(ROOT, "docs", "paper-gains-reordered", "envelope.json")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--coarsen", type=int, default=1, help="envelope slices per piece of W")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--grow", type=int, default=0)
    parser.add_argument("--margin", type=float, default=0.25)
    parser.add_argument("--monte-carlo", type=int, default=0, help="runs per start set of a validating simulation (0: none)")
    parser.add_argument("--controllers", nargs="+", default=["K1", "K2"])
    parser.add_argument("--quiet", action="store_true", help="do not print each proof")
    args = parser.parse_args()

    sc = load_scenario(SCENARIO)
    env = EnvelopeResult.load(ENVELOPE)
    settings = InvariantSettings(coarsen=args.coarsen, grow=args.grow, margin=args.margin)
    print(f"gains reordered, envelope {os.path.relpath(ENVELOPE, ROOT)}; coarsen {args.coarsen}, margin {args.margin}, grow {args.grow}, "
          f"jobs {args.jobs}; load average {os.getloadavg()[0]:.2f}")
    rows = []
    for name in args.controllers:
        cond = Conditions(sc.system, sc.controller(name), sc.barrier)
        region = CertifiedRegion.from_envelope(env, cond)
        t0 = time.perf_counter()
        inv = certify_invariant(cond, region, settings, jobs=args.jobs, progress=not args.quiet)
        wall = time.perf_counter() - t0
        rows.append((inv, wall))
        if args.monte_carlo and inv.verified:
            inv.validation = validate(inv, cond, region, runs=args.monte_carlo, duration=1.0)
    head = (f"{'ctrl':>4} {'status':>9} {'theta_S':>7} {'m 1/s':>6} {'area S':>7} {'area env':>8} {'S/env':>6} {'S/env dir':>9} "
            f"{'obligations':>11} {'boxes':>9} {'search s':>8} {'proofs s':>8} {'wall s':>7} {'refuted':>7}")
    print()
    print(head)
    print("-" * len(head))
    for inv, wall in rows:
        d = inv.as_dict()
        print(f"{inv.controller:>4} {inv.status:>9} {math.degrees(inv.theta_S):>6.1f}d {inv.cap_slope:>6.2f} {d['area']:>7.4f} {d['envelope_area']:>8.4f} "
              f"{100 * d['area_ratio']:>5.1f}% {100 * d['directional_area'] / d['envelope_area']:>8.1f}% {len(inv.proofs):>11d} {d['boxes']:>9d} "
              f"{inv.search_seconds:>8.1f} {inv.proof_seconds:>8.1f} {wall:>7.1f} {len(inv.refuted):>7d}")
    print("area: of the (theta, |Omega|) region (rad * rad/s); S/env dir: weighted by the share of rate directions S's end cap keeps; "
          f"load average after: {os.getloadavg()[0]:.2f}")
    for inv, _ in rows:
        if inv.validation:
            print(f"\n{inv.controller}:")
            print(validation_table(inv.validation))


if __name__ == "__main__":
    main()
