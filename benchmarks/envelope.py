"""Wall time, boxes and peak memory of whole envelopes (prints a table).

Every example of ``examples/`` whose controllers are all attitude laws (not the filter and
quadrotor examples), N = 40 slices, delta = 1e-3, every controller, ``--jobs`` worker processes,
in one or more modes (examples with ``[[barriers]]``, e.g. the tilt limit, are sliced by level and
run the direct algorithm only; several barriers give one envelope each, summed here):

* ``early``  -- early clip (the default): a slice first proves only what the monotone clip keeps;
* ``full``   -- ``clip_early=False``: every slice's own limit bracketed within delta;
* ``numpy``  -- early clip on the numpy reference evaluator (``GEBC_KERNEL=numpy``: no compiled
  kernel, see gebc.kernel);
* ``before`` -- the gebc found under ``--before SRC`` (e.g. ``git archive OLD src examples``
  unpacked somewhere), run with its own defaults on its own ``SRC/../examples`` if present.

Each measurement runs in a fresh Python process (so that peak memory is its own), and the
1-minute load average of the machine is printed before and after it: on a shared machine compare
times only at similar load, and alternate the modes (``--repeat``). ``clipped`` is the boxes
spent in slices whose value is not their own result: their own bracket lies above the clipped
value (precision the clip throws away), or early clip decided them (limit ``clip``, what is left
of that work);
``vs docs`` the largest difference to the committed ``docs/<example>/envelope.json`` values, and
how many of the values are identical, when the settings are the committed ones (N = 40,
delta = 1e-3, direct). ``--delta-table`` adds the gains-reordered reading at N = 10, 20 and 40 and
delta = 1e-2 ... 1e-5; ``--scaling`` runs every configuration with ``--jobs 1`` and ``--jobs 2``
and prints the speed-up.

    python benchmarks/envelope.py [--jobs 2] [--modes early,full] [--algorithms direct,paper] [--slices 40] [--delta 1e-3]
                                  [--before /tmp/old/src] [--repeat 2] [--delta-table] [--scaling] [--files paper.toml,...]
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import resource
import subprocess
import sys
import time
from dataclasses import fields, replace

HERE = os.path.dirname(os.path.abspath(__file__))
EXAMPLES = os.path.join(HERE, "..", "examples")
DOCS = os.path.join(HERE, "..", "docs")
#: examples that are not attitude-envelope benchmarks (a quadrotor with position CBFs; a filter study)
SKIP = {"quadrotor-filter.toml", "attitude-filter.toml"}
ORDER = ["paper.toml", "paper-gains-reordered.toml", "paper-acceleration.toml", "geometric-pd.toml"]


def attitude_examples() -> list[str]:
    files = sorted(os.path.basename(f) for f in glob.glob(os.path.join(EXAMPLES, "*.toml")) if os.path.basename(f) not in SKIP)
    return sorted(files, key=lambda f: (ORDER.index(f) if f in ORDER else len(ORDER), f))


def peak_mb() -> tuple[float, float]:
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return own / 1024.0, kids / 1024.0


def single(file: str, algorithm: str, mode: str, slices: int, delta: float, jobs: int, group: int | None = None) -> dict:
    """One envelope in this process; returns the figures as a dict."""
    import gebc
    from gebc.config import load_scenario
    from gebc.envelope import EnvelopeSettings, compute_envelope

    sc = load_scenario(os.path.join(os.environ.get("GEBC_BENCH_EXAMPLES", EXAMPLES), file))
    changes = {"slices": slices, "delta": delta, "algorithm": algorithm}
    has_mode = "clip_early" in {f.name for f in fields(EnvelopeSettings)}
    if mode in ("early", "full", "numpy"):
        if not has_mode:
            raise SystemExit(f"{gebc.__file__}: this gebc has no clip_early; use mode 'before'")
        changes["clip_early"] = mode != "full"
    if group is not None:
        if "group" not in {f.name for f in fields(EnvelopeSettings)}:
            raise SystemExit(f"{gebc.__file__}: this gebc has no group setting")
        changes["group"] = group
    settings = replace(sc.settings, **changes)
    load0 = os.getloadavg()[0]
    t = time.perf_counter()
    barriers = getattr(sc, "barriers", [sc.barrier])  # several [[barriers]]: one envelope each, on where the others hold
    runs = [compute_envelope(sc.system, b, sc.controllers, settings, jobs=jobs, progress=False,
                             **({"others": [o for o in barriers if o is not b]} if len(barriers) > 1 else {})) for b in barriers]
    wall = time.perf_counter() - t
    load1 = os.getloadavg()[0]
    res = runs[0]
    if len(runs) > 1:
        res.envelopes = [replace_name(e, f"{e.name}@{r.barrier['name']}") for r in runs for e in r.envelopes]
    slices_all = [s for e in res.envelopes for s in e.slices]
    own, kids = peak_mb()
    return {
        "file": file, "algorithm": algorithm, "mode": mode, "slices": slices, "delta": delta, "jobs": jobs, "group": group,
        "gebc": os.path.dirname(gebc.__file__), "wall": wall, "load": [load0, load1],
        "boxes": sum(s.boxes for s in slices_all),
        "clipped_boxes": sum(s.boxes for s in slices_all if s.v_lo > s.value or s.limit == "clip"),
        "clip_boxes": sum(s.boxes for s in slices_all if s.limit == "clip"),
        "work_seconds": sum(s.seconds for s in slices_all),
        "peak_mb": max(own, kids), "peak_mb_parent": own, "peak_mb_worker": kids,
        "max_bracket": max([s.v_hi - s.v_lo for s in slices_all if s.v_hi is not None and s.limit != "clip"], default=0.0),
        "limits": {k: sum(s.limit == k for s in slices_all) for k in sorted({s.limit for s in slices_all})},
        "values": {e.name: [float(s.value) for s in e.slices] for e in res.envelopes},
        "theta_hi_deg": [s.theta_hi * 57.29577951308232 for s in res.envelopes[0].slices],
    }


def replace_name(envelope, name: str):
    envelope.name = name
    return envelope


def is_paper_barrier(file: str) -> bool:
    """Algorithm 1 slices the paper's barrier only ([barrier]); [[barriers]] examples run direct."""
    import tomllib

    with open(os.path.join(EXAMPLES, file), "rb") as f:
        return "barrier" in tomllib.load(f)


def measure(args: argparse.Namespace, file: str, algorithm: str, mode: str, slices: int, delta: float, jobs: int | None = None) -> dict:
    env = dict(os.environ)
    if mode == "numpy":
        env["GEBC_KERNEL"] = "numpy"
    if mode == "before":
        env["PYTHONPATH"] = args.before + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        examples = os.path.join(args.before, "..", "examples")  # the scenario files of that version, if it has them
        if os.path.isdir(examples):
            env["GEBC_BENCH_EXAMPLES"] = examples
    cmd = [sys.executable, os.path.abspath(__file__), "--single", json.dumps([file, algorithm, mode, slices, delta, jobs or args.jobs, args.group])]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def docs_difference(r: dict) -> str:
    path = os.path.join(DOCS, r["file"][:-5], "envelope.json")
    if not os.path.exists(path) or (r["slices"], r["delta"], r["algorithm"]) != (40, 1e-3, "direct"):
        return ""
    doc = {c["name"]: [s["value"] for s in c["slices"]] for c in json.load(open(path))["controllers"]}
    pairs = [(a, b) for name, vals in r["values"].items() for a, b in zip(vals, doc.get(name, []))]
    if len(pairs) != sum(len(v) for v in r["values"].values()):
        return "docs differ in shape"
    worst = max(abs(a - b) for a, b in pairs)
    return f"{worst:.1e} ({sum(a == b for a, b in pairs)}/{len(pairs)} equal)"


def picks(r: dict) -> str:
    out = []
    for name, vals in r["values"].items():
        chosen = [vals[min(range(len(vals)), key=lambda i: abs(r["theta_hi_deg"][i] - deg))] for deg in (5, 20, 35)]
        out.append(f"{name}: {'/'.join(f'{v:.3f}' for v in chosen)}")
    return "; ".join(out)


HEAD = (f"{'scenario':28} {'alg':6} {'N':>3} {'delta':>7} {'mode':6} {'wall s':>7} {'load':>9} {'boxes':>9} {'clipped':>9} "
        f"{'peak MB':>7} {'max bracket':>11} {'vs docs':>20}  values at theta = 5, 20, 35 deg")


def row(r: dict) -> str:
    mode = r["mode"] + (f"/g{r['group']}" if r.get("group") else "") + (f"/j{r['jobs']}" if r["jobs"] != 2 else "")
    return (f"{r['file']:28} {r['algorithm']:6} {r['slices']:3d} {r['delta']:7.0e} {mode:6} {r['wall']:7.2f} "
            f"{r['load'][0]:4.2f}/{r['load'][1]:4.2f} {r['boxes']:9d} {r['clipped_boxes']:9d} {r['peak_mb']:7.0f} "
            f"{r['max_bracket']:11.2e} {docs_difference(r):>20}  {picks(r)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--slices", type=int, default=40)
    ap.add_argument("--delta", type=float, default=1e-3)
    ap.add_argument("--algorithms", default="direct,paper")
    ap.add_argument("--modes", default="early,full", help="comma list of early, full, numpy, before")
    ap.add_argument("--scaling", action="store_true", help="every configuration with --jobs 1 and 2: the speed-up")
    ap.add_argument("--before", help="src directory of the gebc to measure as mode 'before'")
    ap.add_argument("--files", help="comma list of example files (default: every attitude example)")
    ap.add_argument("--repeat", type=int, default=1, help="run every configuration this many times, alternating the modes")
    ap.add_argument("--delta-table", action="store_true", help="also: gains reordered at N = 10, 20, 40 and delta = 1e-2 ... 1e-5")
    ap.add_argument("--no-main", action="store_true", help="only the delta table")
    ap.add_argument("--save", help="append every measurement as a JSON line to this file")
    ap.add_argument("--group", type=int, help="slices decided together per task (EnvelopeSettings.group; default: gebc's)")
    ap.add_argument("--single", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.single:
        print(json.dumps(single(*json.loads(args.single))))
        return
    modes = args.modes.split(",")
    if "before" in modes and not args.before:
        ap.error("mode 'before' needs --before SRC")
    configs = []
    if not args.no_main:
        files = args.files.split(",") if args.files else attitude_examples()
        configs += [(f, a, args.slices, args.delta) for f in files for a in args.algorithms.split(",") if a == "direct" or is_paper_barrier(f)]
    if args.delta_table:
        configs += [c for c in (("paper-gains-reordered.toml", "direct", n, d) for n in (10, 20, 40) for d in (1e-2, 1e-3, 1e-4, 1e-5)) if c not in configs]
    print(f"uptime: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}; {os.cpu_count()} cores; --jobs {args.jobs}")
    print(HEAD, flush=True)
    for cfg in configs:
        results = []
        for rep in range(args.repeat):
            for mode in (modes if rep % 2 == 0 else modes[::-1]):
                r = measure(args, *cfg[:2], mode, *cfg[2:])
                results.append(r)
                print(row(r), flush=True)
                if args.save:
                    with open(args.save, "a") as f:
                        f.write(json.dumps(r) + "\n")
        if args.scaling:
            one = measure(args, *cfg[:2], modes[0], *cfg[2:], jobs=1)
            print(row(one), flush=True)
            two = [r["wall"] for r in results if r["mode"] == modes[0]]
            print(f"{'':28} --jobs 1 -> 2: {one['wall']:.2f} s -> {min(two):.2f} s, speed-up {one['wall'] / min(two):.2f}x", flush=True)
            results.append(one)
        ref = results[0]["values"]
        diff = max(abs(a - b) for r in results for name in ref for a, b in zip(ref[name], r["values"][name]))
        print(f"{'':28} clipped values of all runs above: largest difference {diff:.1e}", flush=True)


if __name__ == "__main__":
    main()
