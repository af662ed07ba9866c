"""Cost of envelope certificates (``gebc envelope --certificate``): time and size against the
envelope itself, and the time of the arb re-check (``gebc check-certificate envelope.json``).

One fresh envelope (no resume) of ``--scenario`` at ``--slices`` / ``--delta`` with ``--jobs``
worker processes, then its certificates (same jobs), then the re-check (``--check-jobs``).
Prints the machine's cores and its load average before and after each phase: on a shared
machine the times move with the load, the sizes and leaf counts do not.

    python benchmarks/envelope_certificate.py [--scenario examples/paper-gains-reordered.toml] [--slices 40] [--delta 1e-3]
                                              [--jobs 2] [--check-jobs 2] [--out DIR] [--no-check]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
import zlib
from dataclasses import replace
from pathlib import Path

HERE = Path(__file__).resolve().parent


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load {one:.2f} / {five:.2f} / {fifteen:.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default=str(HERE.parent / "examples" / "paper-gains-reordered.toml"))
    ap.add_argument("--slices", type=int, default=40)
    ap.add_argument("--delta", type=float, default=1e-3)
    ap.add_argument("--jobs", type=int, default=2, help="worker processes of the envelope and the certificates")
    ap.add_argument("--check-jobs", type=int, default=2, help="worker processes of the re-check")
    ap.add_argument("--out", default=None, help="result directory (default: a temporary one, deleted at the end)")
    ap.add_argument("--no-check", action="store_true", help="skip the re-check")
    args = ap.parse_args(argv)

    from gebc.config import load_scenario
    from gebc.envelope import compute_envelope
    from gebc.envelope_certificate import certify_envelope, check_envelope

    sc = load_scenario(args.scenario)
    settings = replace(sc.settings, slices=args.slices, delta=args.delta)
    temporary = args.out is None
    out = Path(tempfile.mkdtemp(prefix="gebc-envcert-")) if temporary else Path(args.out)
    if (out / "slices").exists():
        shutil.rmtree(out)  # a fresh envelope, never a resumed one
    print(f"machine: {os.cpu_count()} cores; {load()}")
    print(f"scenario {args.scenario}: N = {settings.slices}, delta = {settings.delta:g}, {len(sc.controllers)} controllers, jobs {args.jobs}")
    try:
        t = time.perf_counter()
        result = compute_envelope(sc.system, sc.barrier, sc.controllers, settings, out_dir=out, jobs=args.jobs, progress=False,
                                  scenario={"name": sc.name, "path": args.scenario, **sc.source})
        envelope_s = time.perf_counter() - t
        plain = (out / "envelope.json").stat().st_size
        work = sum(e.seconds for e in result.envelopes)
        print(f"envelope:     {envelope_s:8.1f} s wall ({work:.1f} s of slice work); envelope.json {plain / 1e3:.0f} kB; {load()}")

        t = time.perf_counter()
        paths = certify_envelope(result, sc, out, jobs=args.jobs)
        certify_s = time.perf_counter() - t
        index = result.certificates
        by_kind: dict[str, list[int]] = {}
        packed = 0
        for p in paths:
            kind = p.stem.split("-", 2)[-1]
            data = p.read_bytes()
            by_kind.setdefault(kind, []).append(len(data))
            packed += len(zlib.compress(data, 6))
        work_c = sum(c["seconds"] for c in index["controllers"].values())
        print(f"certificates: {certify_s:8.1f} s wall ({work_c:.1f} s of work) = {100 * certify_s / envelope_s:.0f} % of the envelope's wall time "
              f"({100 * work_c / work:.0f} % of its work); {load()}")
        print(f"              {len(paths)} files, {index['leaves']} leaves, {index['bytes'] / 1e6:.1f} MB ({packed / 1e6:.1f} MB deflated); "
              f"envelope.json {plain / 1e3:.0f} -> {(out / 'envelope.json').stat().st_size / 1e3:.0f} kB")
        for kind in sorted(by_kind):
            sizes = by_kind[kind]
            print(f"              {kind:>12}: {len(sizes):3d} files, {sum(sizes) / 1e6:7.2f} MB (largest {max(sizes) / 1e3:.0f} kB)")
        if not args.no_check:
            t = time.perf_counter()
            report = check_envelope(out, jobs=args.check_jobs)
            check_s = time.perf_counter() - t
            print(f"check:        {check_s:8.1f} s wall with --jobs {args.check_jobs} ({sum(s.seconds for s in report.slices):.1f} s of checking); {load()}")
            print("\n".join("              " + line for line in str(report).splitlines()))
            if not report.ok:
                return 1
    finally:
        if temporary:
            shutil.rmtree(out, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
