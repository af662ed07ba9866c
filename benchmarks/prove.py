"""Time and boxes to decide representative regions with gebc's prover (prints a table).

For the paper's K1 and K2 in the three readings of MATH.md: the slice theta in [0.3, 0.37] with
|Omega| up to just below and just above its certifiable limit (found first with the direct
bracket), plus the reference region theta in [0, 0.05] x |Omega| <= 1.5 and the easy query of
issue 11 (K1 of the reordered reading, theta in [0.30, 0.37], |Omega| <= 0.5); then the process
wall time of ``gebc verify`` on that easy query (start-up, imports, compilation, proof) with a
fresh compiled-condition cache: the first run, which compiles the condition (SymPy), and the best
of ``--repeat`` later runs, which find it in the cache and never import SymPy.

    python benchmarks/prove.py [--kernel numba|numpy|auto] [--repeat 5]

``--kernel``: the evaluator of the in-process queries (GEBC_KERNEL, see gebc.kernel; default
numba, the compiled kernel from the first box).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

from gebc.conditions import Conditions
from gebc.config import load_scenario
from gebc.envelope import bracket_slice
from gebc.prover import Region, compile_condition, prove

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")
READINGS = {"printed (torque)": "paper.toml", "gains reordered": "paper-gains-reordered.toml", "acceleration": "paper-acceleration.toml"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kernel", default="numba", choices=["numba", "numpy", "auto"])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    os.environ["GEBC_KERNEL"] = args.kernel
    print(f"uptime: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}; GEBC_KERNEL={args.kernel}")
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
            queries = [("below", Region(a, b, 0.0, 0.99 * v_lo)), ("above", Region(a, b, 0.0, 1.01 * v_hi)), ("reference", Region(0.0, 0.05, 0.0, 1.5))]
            if file == "paper-gains-reordered.toml" and ctrl.name == "K1":
                queries.append(("easy", Region(a, b, 0.0, 0.5)))
            for label, region in queries:
                t = time.perf_counter()
                proof = prove(cond, region, compiled=compiled, keep_leaves=False)
                dt = time.perf_counter() - t
                desc = f"{label}: th[{region.theta_lo},{region.theta_hi}] |W|<={region.omega_hi:.4f}"
                print(f"{reading:18} {ctrl.name:4} {desc:34} {str(proof.status):13} {proof.statistics.boxes:8d} {dt:8.3f}")
        sys.stdout.flush()
    command = ["gebc", "verify", os.path.join(EXAMPLES, "paper-gains-reordered.toml"), "--controller", "K1", "--theta", "0.30", "0.37", "--omega", "0", "0.5"]
    with tempfile.TemporaryDirectory() as folder:  # a fresh disk cache: the first run compiles, the others find it
        env = {**os.environ, "GEBC_KERNEL": "auto", "GEBC_CACHE_DIR": folder}
        walls = []
        for _ in range(args.repeat + 1):
            t = time.perf_counter()
            out = subprocess.run(command, capture_output=True, text=True, env=env)
            walls.append(time.perf_counter() - t)
    status = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else out.stderr.strip()[-200:]
    print(f"process: {' '.join(command[:2])} ... (easy query), exit {out.returncode}: first run {walls[0]:.2f} s (compiles the condition, "
          f"imports SymPy); cached: wall {min(walls[1:]):.2f} s best of {args.repeat} (all: {', '.join(f'{w:.2f}' for w in walls[1:])}); {status}")

if __name__ == "__main__":
    main()
