"""Soundness campaign at scale: random models x random regions, every answer confronted with an
oracle that shares nothing with the prover's charts, evaluators or interval code (prints a table;
asserts nothing, but says FALSE VERIFIED loudly).

Models: random Euler PD / geometric PD controllers, torque or acceleration output, gains over
wide ranges; random SPD inertia with off-diagonal terms; random uncertainty (none, box, ball,
vector); random D, lambda1, lambda2 with real roots and any cap root; condition y2 (3/4) or y1.
Regions: half uniformly random (theta slab x |Omega| shell, degenerate ones included), half near
the boundary (|Omega| up to within +-3 % of where the condition starts to fail, estimated by the
oracle itself). See tests/soundness_oracle.py for the oracle.

    python benchmarks/soundness.py --regions 1000 [--per-model 20] [--jobs 2] [--seed 0]
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import time
from collections import Counter

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from soundness_oracle import CONDITIONS, Oracle, RngDraw, check_region, describe, near_boundary_region, random_conditions, random_region  # noqa: E402

_ARGS: argparse.Namespace | None = None


def run_model(index: int) -> dict:
    """Draw model ``index``, compile it, decide and check its regions."""
    args = _ARGS
    rng = np.random.default_rng([args.seed, index])
    draw = RngDraw(rng)
    start = time.perf_counter()
    cond = random_conditions(draw)
    oracle = Oracle(cond, draw.choice(CONDITIONS))
    compile_seconds = time.perf_counter() - start
    counts: Counter = Counter()
    problems: list[str] = []
    prove_seconds = check_seconds = 0.0
    n = min(args.per_model, args.regions - index * args.per_model)
    for k in range(n):
        region = near_boundary_region(oracle, draw, rng) if k % 2 else random_region(draw)
        t = time.perf_counter()
        outcome = check_region(oracle, region, rng, max_boxes=args.max_boxes, time_limit=args.time_limit, samples=args.samples)
        check_seconds += time.perf_counter() - t - outcome.seconds
        prove_seconds += outcome.seconds
        counts[outcome.status] += 1
        counts["near" if k % 2 else "random"] += 1
        if outcome.false_verified:
            counts["false Verified"] += 1
        if outcome.bad_witness:
            counts["unproven Refuted"] += 1
        if outcome.witness_outside_by_rounding:
            counts["outside: sphere" if region.omega_lo == region.omega_hi else "outside: shell"] += 1
        if outcome.false_verified or outcome.bad_witness:
            problems.append(f"{describe(cond)} {oracle.name} on {region}: {outcome.detail}")
    kind = f"{cond.controller.name} {cond.system.uncertainty.kind}"
    return {"index": index, "kind": kind, "counts": counts, "problems": problems, "compile": compile_seconds,
            "prove": prove_seconds, "check": check_seconds}


def main() -> None:
    global _ARGS
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--regions", type=int, default=1000, help="regions to try in all")
    ap.add_argument("--per-model", type=int, default=20, help="regions per random model (compiling a model takes seconds)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-boxes", type=int, default=40_000, help="prover budget per region")
    ap.add_argument("--time-limit", type=float, default=2.0, help="prover time limit per region (s)")
    ap.add_argument("--samples", type=int, default=20_000, help="oracle samples per Verified region (then local minimisation)")
    _ARGS = args = ap.parse_args()
    models = -(-args.regions // args.per_model)
    start = time.perf_counter()
    total: Counter = Counter()
    by_kind: dict[str, Counter] = {}
    problems: list[str] = []
    seconds = Counter()
    ctx = multiprocessing.get_context("fork")
    with ctx.Pool(args.jobs) as pool:
        for i, res in enumerate(pool.imap_unordered(run_model, range(models)), 1):
            total.update(res["counts"])
            by_kind.setdefault(res["kind"], Counter()).update(res["counts"])
            problems += res["problems"]
            seconds.update({k: res[k] for k in ("compile", "prove", "check")})
            tried = total["Verified"] + total["Refuted"] + total["Inconclusive"]
            print(f"\r{i}/{models} models, {tried} regions, {total['false Verified']} false Verified", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    wall = time.perf_counter() - start
    tried = total["Verified"] + total["Refuted"] + total["Inconclusive"]
    print(f"soundness campaign: seed {args.seed}, {models} random models, {tried} regions "
          f"({total['random']} random, {total['near']} near the boundary), {wall:.0f} s wall on {args.jobs} processes")
    print(f"  CPU: compiling models {seconds['compile']:.0f} s, proving {seconds['prove']:.0f} s, oracle {seconds['check']:.0f} s")
    print(f"{'':34} {'tried':>7} {'Verified':>9} {'Refuted':>8} {'Inconcl.':>8} {'false Verified':>15} {'unproven Refuted':>17}")

    def row(label: str, c: Counter) -> str:
        n = c["Verified"] + c["Refuted"] + c["Inconclusive"]
        return (f"{label:34} {n:>7} {c['Verified']:>9} {c['Refuted']:>8} {c['Inconclusive']:>8} {c['false Verified']:>15} "
                f"{c['unproven Refuted']:>17}")

    for kind in sorted(by_kind):
        print(row(kind, by_kind[kind]))
    print(row("all", total))
    outside = total["outside: sphere"] + total["outside: shell"]
    if outside:
        print(f"  {outside} Refuted witnesses lie outside their region by at most 1e-12 relative: {total['outside: sphere']} on spheres "
              f"(omega_lo = omega_hi: no float Omega has exactly that norm), {total['outside: shell']} in proper shells")
    if problems:
        print("FALSE VERIFIED / UNPROVEN REFUTED:")
        for p in problems:
            print("  " + p)
    else:
        print("no false Verified, no unproven Refuted")


if __name__ == "__main__":
    main()
