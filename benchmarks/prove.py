"""Time and boxes to decide representative regions with gebc's prover (prints a table).

For the paper's K1 and K2 in the three readings of MATH.md: the slice theta in [0.3, 0.37] with
|Omega| up to just below and just above its certifiable limit (found first with the direct
bracket), plus the reference region theta in [0, 0.05] x |Omega| <= 1.5.

    python benchmarks/prove.py
"""

from __future__ import annotations

import os
import sys
import time

from gebc.conditions import Conditions
from gebc.config import load_scenario
from gebc.envelope import bracket_slice
from gebc.prover import Region, compile_condition, prove

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")
READINGS = {"printed (torque)": "paper.toml", "gains reordered": "paper-gains-reordered.toml", "acceleration": "paper-acceleration.toml"}


def main() -> None:
    a, b = 0.3, 0.37
    print(f"{'reading':18} {'ctrl':4} {'region':34} {'status':13} {'boxes':>8} {'seconds':>8}")
    for reading, file in READINGS.items():
        sc = load_scenario(os.path.join(EXAMPLES, file))
        for ctrl in sc.controllers:
            cond = Conditions(sc.system, ctrl, sc.barrier)
            t = time.perf_counter()
            compiled = compile_condition(cond)
            compile_s = time.perf_counter() - t
            t = time.perf_counter()
            v_lo, v_hi, boxes, _ = bracket_slice(compiled, a, b, 10.0, 1e-3)
            limit_s = time.perf_counter() - t
            print(f"{reading:18} {ctrl.name:4} limit on theta in [{a}, {b}]: V in [{v_lo:.4f}, {v_hi:.4f}]  ({boxes} boxes, {limit_s:.2f} s; compile {compile_s:.2f} s)")
            for label, region in (("below", Region(a, b, 0.0, 0.99 * v_lo)), ("above", Region(a, b, 0.0, 1.01 * v_hi)), ("reference", Region(0.0, 0.05, 0.0, 1.5))):
                t = time.perf_counter()
                proof = prove(cond, region, compiled=compiled, keep_leaves=False)
                dt = time.perf_counter() - t
                desc = f"{label}: th[{region.theta_lo},{region.theta_hi}] |W|<={region.omega_hi:.4f}"
                print(f"{reading:18} {ctrl.name:4} {desc:34} {str(proof.status):13} {proof.statistics.boxes:8d} {dt:8.3f}")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
