"""Time per query of every available backend next to gebc's prover (prints a table).

Regions: the false reference theta in [0, 0.05] x |Omega| <= 2.5, the true reference
theta in [0, 0.05] x |Omega| <= 1.5, and a near-boundary region theta in [0.2, 0.21] just below
the certifiable limit. Controllers: the paper's K1 (gains reordered, Euler angles: not
polynomial, so z3 does not apply) and a geometric PD (polynomial: every backend applies).

    python benchmarks/backends.py [--timeout 30]
"""

from __future__ import annotations

import argparse
import os
import time

from gebc.backends import decide
from gebc.backends.dreal import dreal_available
from gebc.conditions import Conditions
from gebc.config import load_scenario
from gebc.envelope import bracket_slice
from gebc.errors import InputError
from gebc.prover import Region, compile_condition, prove

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--timeout", type=float, default=30.0)
    args = ap.parse_args()
    cases = [(load_scenario(os.path.join(EXAMPLES, "paper-gains-reordered.toml")), "K1"), (load_scenario(os.path.join(EXAMPLES, "geometric-pd.toml")), "geometric")]
    backends = ["z3", "codac"] + (["dreal"] if dreal_available() else [])
    print(f"dReal {'available' if dreal_available() else 'not installed: skipped'}; per-query timeout {args.timeout} s")
    print(f"{'controller':10} {'region':40} {'gebc':>22} " + " ".join(f"{b:>22}" for b in backends))
    for sc, name in cases:
        cond = Conditions(sc.system, sc.controller(name), sc.barrier)
        compiled = compile_condition(cond)
        v_lo, _, _, _ = bracket_slice(compiled, 0.2, 0.21, 10.0, 1e-3)
        regions = [("false: th[0,0.05] |W|<=2.5", Region(0, 0.05, 0, 2.5)), ("true: th[0,0.05] |W|<=1.5", Region(0, 0.05, 0, 1.5)),
                   (f"near: th[0.2,0.21] |W|<={0.999 * v_lo:.4f}", Region(0.2, 0.21, 0, 0.999 * v_lo))]
        for label, region in regions:
            t = time.perf_counter()
            proof = prove(cond, region, compiled=compiled, keep_leaves=False)
            cells = [f"{proof.status} {time.perf_counter() - t:7.3f}s"]
            for b in backends:
                try:
                    r = decide(b, cond, region, timeout=args.timeout)
                    cells.append(f"{r.status} {r.seconds:7.3f}s")
                except InputError as err:
                    cells.append("n/a (" + ("not polynomial" if "polynomial" in str(err) else "not installed" if "not installed" in str(err) else "error") + ")")
            print(f"{name:10} {label:40} " + " ".join(f"{c:>22}" for c in cells), flush=True)


if __name__ == "__main__":
    main()
