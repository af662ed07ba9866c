"""Envelope results: JSON (full provenance) and CSV on disk, a summary table, and a plot."""

from __future__ import annotations

import csv
import datetime as _dt
import json
import math
import os
import platform
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


FORMAT = "gebc-envelope/1"


def provenance() -> dict[str, Any]:
    """Package and dependency versions of this run."""
    from importlib import metadata

    versions = {}
    for dist in ("gebc", "numpy", "scipy", "sympy", "mpmath", "matplotlib"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    return {
        "versions": versions,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }


@dataclass
class SliceResult:
    """One slice: the raw bracket [v_lo, v_hi] of the certifiable |Omega| and how it was decided.

    ``v_lo`` is proven (all three conditions hold for |Omega| <= v_lo); ``v_hi`` is the |Omega|
    of a proven counterexample (``None`` when none was found below the slice's limit);
    ``limit`` says what bounds the slice: ``y2``, ``cap`` (forward invariance), ``v_max`` or
    ``budget`` (the box budget ran out before the bracket reached delta).
    """

    index: int
    theta_lo: float
    theta_hi: float
    v_lo: float
    v_hi: float | None
    cap: float
    limit: str
    boxes: int
    seconds: float
    queries: int = 0
    inconclusive: int = 0
    witness: dict | None = None
    value: float | None = None  # after the monotone clip, filled in by the envelope

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class ControllerEnvelope:
    """The envelope of one controller: its slices in order, with clipped values."""

    name: str
    output: str
    parameters: dict
    slices: list[SliceResult]

    @property
    def theta_edges(self) -> np.ndarray:
        return np.array([self.slices[0].theta_lo] + [s.theta_hi for s in self.slices])

    @property
    def values(self) -> np.ndarray:
        return np.array([s.value for s in self.slices], dtype=float)

    @property
    def boxes(self) -> int:
        return sum(s.boxes for s in self.slices)

    @property
    def seconds(self) -> float:
        return sum(s.seconds for s in self.slices)

    def as_dict(self) -> dict:
        return {"name": self.name, "output": self.output, "parameters": self.parameters, "boxes": self.boxes,
                "seconds": self.seconds, "slices": [s.as_dict() for s in self.slices]}


@dataclass
class EnvelopeResult:
    """Certified safe flight envelopes of one or more controllers for one scenario."""

    scenario: dict
    settings: dict
    barrier: dict
    envelopes: list[ControllerEnvelope]
    provenance: dict = field(default_factory=provenance)
    wall_seconds: float | None = None

    def __getitem__(self, name: str) -> ControllerEnvelope:
        for env in self.envelopes:
            if env.name == name:
                return env
        raise KeyError(f"no controller named {name!r}; have {[e.name for e in self.envelopes]}")

    # --- text -----------------------------------------------------------------------------
    def summary(self, every: int | None = None) -> str:
        """A table of theta (deg) vs certified |Omega| (rad/s) per controller, and totals."""
        names = [e.name for e in self.envelopes]
        n = len(self.envelopes[0].slices)
        step = every or max(1, n // 10)
        rows = [i for i in range(n) if (i + 1) % step == 0 or i == 0 or i == n - 1]
        head = f"{'theta (deg)':>12} " + " ".join(f"{name:>12}" for name in names) + f" {'cap':>10}"
        lines = [head, "-" * len(head)]
        for i in rows:
            s0 = self.envelopes[0].slices[i]
            vals = " ".join(f"{e.slices[i].value:12.4f}" for e in self.envelopes)
            lines.append(f"{math.degrees(s0.theta_hi):12.2f} {vals} {s0.cap:10.4f}")
        lines.append("")
        for e in self.envelopes:
            limits = {k: sum(s.limit == k for s in e.slices) for k in sorted({s.limit for s in e.slices})}
            worst = max((s.v_hi - s.v_lo) for s in e.slices if s.v_hi is not None) if any(s.v_hi is not None for s in e.slices) else 0.0
            lines.append(f"{e.name}: {e.boxes} boxes, {e.seconds:.2f} s of work, slices limited by {limits}, widest bracket {worst:.2e}")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.summary()

    # --- files ----------------------------------------------------------------------------
    def as_dict(self) -> dict:
        return {"format": FORMAT, "provenance": self.provenance, "scenario": self.scenario, "settings": self.settings,
                "barrier": self.barrier, "wall_seconds": self.wall_seconds,
                "controllers": [e.as_dict() for e in self.envelopes]}

    def save(self, directory: str | os.PathLike) -> tuple[Path, Path]:
        """Write ``envelope.json`` and ``envelope.csv`` into ``directory``."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        js, cs = d / "envelope.json", d / "envelope.csv"
        atomic_write(js, json.dumps(self.as_dict(), indent=1))
        with open(cs.with_suffix(".csv.tmp"), "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["controller", "slice", "theta_lo_rad", "theta_hi_rad", "theta_hi_deg", "v_lo", "v_hi", "cap", "envelope", "limit", "boxes", "seconds"])
            for e in self.envelopes:
                for s in e.slices:
                    w.writerow([e.name, s.index, repr(s.theta_lo), repr(s.theta_hi), f"{math.degrees(s.theta_hi):.6f}", repr(s.v_lo),
                                "" if s.v_hi is None else repr(s.v_hi), repr(s.cap), repr(s.value), s.limit, s.boxes, f"{s.seconds:.4f}"])
        os.replace(cs.with_suffix(".csv.tmp"), cs)
        return js, cs

    @classmethod
    def load(cls, path: str | os.PathLike) -> "EnvelopeResult":
        """Read an ``envelope.json`` (or a directory holding one)."""
        p = Path(path)
        if p.is_dir():
            p = p / "envelope.json"
        data = json.loads(p.read_text())
        if data.get("format") != FORMAT:
            raise ValueError(f"{p}: not a gebc envelope file (format {data.get('format')!r}, expected {FORMAT!r})")
        envs = [ControllerEnvelope(c["name"], c["output"], c["parameters"], [SliceResult(**s) for s in c["slices"]]) for c in data["controllers"]]
        return cls(data["scenario"], data["settings"], data["barrier"], envs, data["provenance"], data.get("wall_seconds"))

    def plot(self, path: str | os.PathLike | None = None, *, ax: Any = None, title: str | None = None):
        """Fig. 1 of the paper; saves PNG and SVG when ``path`` (without or with suffix) is given."""
        from .plot import plot_envelopes

        return plot_envelopes(self, path=path, ax=ax, title=title)


def atomic_write(path: Path, text: str) -> None:
    """Write via a temporary file and rename, so a killed run never leaves half a file."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
