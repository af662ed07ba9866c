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

A campaign larger than one sitting runs in pieces: model ``i`` is drawn from ``(seed, i)`` alone,
so ``--first-model K`` starts a piece at model K, ``--save FILE`` appends every finished model as a
JSON line (a rerun with the same file skips the models already in it: an interrupted piece loses
nothing), and ``--report FILE`` prints the table of everything saved there so far. Each saved model
records the commit and the evaluator (``GEBC_KERNEL``: ``numba`` puts every box on the compiled
kernel of gebc.kernel, ``auto`` only after a worker's first 20,000 box evaluations).

    python benchmarks/soundness.py --regions 10000 --first-model 500 --save soundness-seed1.jsonl --seed 1
    python benchmarks/soundness.py --report soundness-seed1.jsonl soundness-seed2.jsonl
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import subprocess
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
    n = min(args.per_model, args.regions - (index - args.first_model) * args.per_model)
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


def report(results: list[dict], header: str) -> None:
    """The campaign's table over per-model results (fresh or saved)."""
    total: Counter = Counter()
    by_kind: dict[str, Counter] = {}
    problems: list[str] = []
    seconds: Counter = Counter()
    for res in results:
        total.update(res["counts"])
        by_kind.setdefault(res["kind"], Counter()).update(res["counts"])
        problems += res["problems"]
        seconds.update({k: res[k] for k in ("compile", "prove", "check")})
    tried = total["Verified"] + total["Refuted"] + total["Inconclusive"]
    print(f"soundness campaign: {header}, {len(results)} random models, {tried} regions ({total['random']} random, {total['near']} near the boundary)")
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


def load_saved(path: str) -> dict[tuple, dict]:
    """Saved per-model results by (seed, per-model, index)."""
    out = {}
    if path and os.path.exists(path):
        with open(path) as f:
            for line in f:
                if line.strip():
                    r = json.loads(line)
                    r["counts"] = Counter(r["counts"])
                    out[(r["seed"], r["per_model"], r["index"])] = r
    return out


def main() -> None:
    global _ARGS
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--regions", type=int, default=1000, help="regions to try in all (in this piece)")
    ap.add_argument("--per-model", type=int, default=20, help="regions per random model (compiling a model takes seconds)")
    ap.add_argument("--first-model", type=int, default=0, help="index of this piece's first model (pieces of one campaign: same seed)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-boxes", type=int, default=40_000, help="prover budget per region")
    ap.add_argument("--time-limit", type=float, default=2.0, help="prover time limit per region (s)")
    ap.add_argument("--samples", type=int, default=20_000, help="oracle samples per Verified region (then local minimisation)")
    ap.add_argument("--save", help="append each finished model's results to this JSON-lines file (and skip those already in it)")
    ap.add_argument("--report", nargs="+", metavar="FILE", help="only print the table of the results saved in these files (pieces of campaigns)")
    _ARGS = args = ap.parse_args()
    if args.report:
        saved = sorted((r for path in args.report for r in load_saved(path).values()), key=lambda r: (r["seed"], r["index"]))
        pieces = ", ".join(f"seed {seed} models {min(r['index'] for r in saved if r['seed'] == seed)}..{max(r['index'] for r in saved if r['seed'] == seed)}"
                           for seed in sorted({r["seed"] for r in saved}))
        report(saved, f"saved in {', '.join(args.report)}: {pieces}, {sum(r['wall'] for r in saved if 'wall' in r) / 3600:.1f} process-hours")
        return
    models = -(-args.regions // args.per_model)
    saved = load_saved(args.save)
    todo = [i for i in range(args.first_model, args.first_model + models) if (args.seed, args.per_model, i) not in saved]
    results = [saved[(args.seed, args.per_model, i)] for i in range(args.first_model, args.first_model + models) if (args.seed, args.per_model, i) in saved]
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip() or "unknown"
    start = time.perf_counter()
    ctx = multiprocessing.get_context("fork")
    with ctx.Pool(args.jobs) as pool:
        for i, res in enumerate(pool.imap_unordered(run_model, todo), 1):
            res.update(seed=args.seed, per_model=args.per_model, commit=commit, kernel=os.environ.get("GEBC_KERNEL", "auto"), wall=res["compile"] + res["prove"] + res["check"])
            results.append(res)
            if args.save:
                with open(args.save, "a") as f:
                    f.write(json.dumps(res) + "\n")
            print(f"\r{i}/{len(todo)} models, {sum(r['counts']['false Verified'] for r in results)} false Verified", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    wall = time.perf_counter() - start
    report(results, f"seed {args.seed}, models {args.first_model}..{args.first_model + models - 1}, {wall:.0f} s wall on {args.jobs} processes"
           + (f" ({len(results) - len(todo)} models read from {args.save})" if len(results) > len(todo) else ""))


if __name__ == "__main__":
    main()
