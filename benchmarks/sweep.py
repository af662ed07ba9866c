"""Points per minute of ``gebc sweep`` (prints a table).

A G x G grid over ``controllers.K2.kp.scale`` and ``controllers.K2.kd.scale`` (each log-spaced
0.5..2) of ``examples/paper-gains-reordered.toml`` at the sweep's default settings
(``SweepSettings()``: N = 20 slices, delta = 1e-2, nominal step response on), K2 decided at every
point, without the reference point: on ``--jobs`` local processes and, with ``--dask``, the same
grid through a Dask cluster (``--cluster``, default ``local:2``: a LocalCluster of 2 worker
processes started for the run, so its start-up is part of its time). Every run gets a fresh cache
directory (a temporary one), so every point is computed.

Columns: ``wall s`` the sweep's wall time; ``points/min``; ``wall s/pt`` wall time per point;
``work s/pt`` the mean time one point took where it ran (the rows' ``seconds``: the envelope and
the step response, without the transport); ``cpu s/pt`` CPU seconds per point of this process and
its workers together (hardly load-dependent; transport, imports and cluster start-up included);
``overhead s/pt`` (Dask rows) the Dask run's wall time per point minus the local run's, both on
the same number of workers (cluster start-up included; the time to start and close that cluster
with no work is measured separately and printed above the table); ``10x10 s`` the extrapolated
wall time of a 10 x 10 grid (100 points at this run's wall time per point; the issue's target:
under 600 s on 2 cores); ``idle 10x10`` the same from the CPU time, as if every core were free
for the sweep (what an unshared machine would take). The 1-minute load average is printed before
and after each run: on a shared machine compare times only at similar load.

    python benchmarks/sweep.py [--grid 4] [--jobs 2] [--dask] [--cluster local:2] [--slices 20] [--delta 1e-2] [--no-step]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import tempfile
import time
from dataclasses import replace

HERE = os.path.dirname(os.path.abspath(__file__))
SCENARIO = os.path.join(HERE, "..", "examples", "paper-gains-reordered.toml")
TARGET_S = 600.0  # issue 8: a 10 x 10 grid at the default settings under 10 minutes on 2 cores


def grid(g: int) -> list:
    from gebc.sweep import Parameter

    spec = f"0.5:2:{g}:log" if g > 1 else "1"
    return [Parameter.parse(f"controllers.K2.kp.scale={spec}"), Parameter.parse(f"controllers.K2.kd.scale={spec}")]


def cpu_seconds() -> float:
    """CPU time of this process and its finished children (forked pool workers, a local
    cluster's worker processes: reaped when the run ends)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def measure(label: str, args: argparse.Namespace, settings, **backend) -> dict:
    """One sweep of the grid into a fresh cache directory; its figures."""
    from gebc.sweep import run_sweep

    with tempfile.TemporaryDirectory(prefix="gebc-bench-sweep-") as tmp:
        load0, cpu0 = os.getloadavg()[0], cpu_seconds()
        t = time.perf_counter()
        result = run_sweep(args.scenario, grid(args.grid), settings=settings, controllers=["K2"], out_dir=tmp, progress=False,
                           reference=False, **backend)
        wall = time.perf_counter() - t
        load1, cpu = os.getloadavg()[0], cpu_seconds() - cpu0
    points = len({r["point"] for r in result.rows})
    failed = sum(r["status"] != "ok" for r in result.rows)
    if result.computed != points:
        raise SystemExit(f"{label}: {result.computed} of {points} points computed (the cache directory was not fresh?)")
    work = sum(r["seconds"] for r in result.rows) / points
    return {"label": label, "points": points, "failed": failed, "wall": wall, "work": work, "cpu": cpu / points, "load": (load0, load1),
            "areas": {r["point"]: r["area"] for r in result.rows}}


def cluster_start(spec: str) -> float:
    """Seconds to start a Dask cluster ``spec`` (``local:N``) and close it, no work."""
    from gebc.parallel import dask_client

    t = time.perf_counter()
    with dask_client(spec) as client:
        client.wait_for_workers(len(client.nthreads()) or 1)
    return time.perf_counter() - t


HEAD = (f"{'backend':16} {'points':>6} {'wall s':>8} {'points/min':>10} {'wall s/pt':>9} {'work s/pt':>9} {'cpu s/pt':>8} "
        f"{'overhead s/pt':>13} {'10x10 s':>8} {'idle 10x10':>10} {'load':>9}")


def row(r: dict, base: dict | None) -> str:
    per_point = r["wall"] / r["points"]
    overhead = f"{per_point - base['wall'] / base['points']:13.2f}" if base is not None else f"{'':13}"
    ten = 100 * per_point
    idle = 100 * r["cpu"] / (os.cpu_count() or 1)  # the same CPU time on an otherwise idle machine, every core busy
    return (f"{r['label']:16} {r['points']:6d} {r['wall']:8.1f} {60 * r['points'] / r['wall']:10.2f} {per_point:9.2f} {r['work']:9.2f} {r['cpu']:8.2f} "
            f"{overhead} {ten:8.0f} {idle:10.0f} {r['load'][0]:4.2f}/{r['load'][1]:4.2f}" + (f"  ({r['failed']} failed)" if r["failed"] else "")
            + ("  over the 600 s target" if ten > TARGET_S else ""))


def main() -> None:
    from gebc.parallel import local_cluster_size
    from gebc.sweep import SweepSettings

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", type=int, default=4, help="G: a G x G grid (default 4)")
    ap.add_argument("--jobs", type=int, default=2, help="local worker processes (default 2)")
    ap.add_argument("--dask", action="store_true", help="also run the grid through a Dask cluster (--cluster)")
    ap.add_argument("--cluster", default="local:2", help="local:N, or a scheduler address (default local:2)")
    ap.add_argument("--scenario", default=SCENARIO)
    ap.add_argument("--slices", type=int, help="override the sweep default (20)")
    ap.add_argument("--delta", type=float, help="override the sweep default (1e-2)")
    ap.add_argument("--no-step", action="store_true", help="without the step response")
    args = ap.parse_args()
    if args.grid < 1:
        ap.error("--grid must be at least 1")
    settings = SweepSettings()
    if args.slices is not None:
        settings = replace(settings, slices=args.slices)
    if args.delta is not None:
        settings = replace(settings, delta=args.delta)
    if args.no_step:
        settings = replace(settings, step=False)
    print(f"machine: {platform.machine()} {platform.processor() or ''}".rstrip() + f", {os.cpu_count()} cores; "
          f"load average {'/'.join(f'{x:.2f}' for x in os.getloadavg())} (1/5/15 min)")
    print(f"{os.path.basename(args.scenario)}: {args.grid} x {args.grid} grid, kp.scale and kd.scale log-spaced 0.5..2, K2; "
          f"slices {settings.slices}, delta {settings.delta:g}, step response {'on' if settings.step else 'off'}")
    start = None
    if args.dask and local_cluster_size(args.cluster) is not None:
        start = cluster_start(args.cluster)
        print(f"{args.cluster} cluster: {start:.1f} s to start and close with no work")
    print(HEAD, flush=True)
    local = measure(f"local --jobs {args.jobs}", args, settings, jobs=args.jobs)
    print(row(local, None), flush=True)
    if args.dask:
        remote = measure(f"dask {args.cluster}", args, settings, scheduler=args.cluster)
        print(row(remote, local), flush=True)
        same = remote["areas"] == local["areas"]
        print(f"areas of every point equal on both backends: {same}", flush=True)
        if start is not None:
            print(f"dask overhead: {(remote['wall'] - local['wall']):.1f} s in all, of which ~{start:.1f} s starting the cluster; "
                  f"{(remote['wall'] - local['wall'] - start) / remote['points']:.2f} s per point without it", flush=True)


if __name__ == "__main__":
    main()
