"""How large can an energy sublevel set be? An upper bound for issue 12's second family.

A sublevel set {1/2 j |Omega|^2 + k (1 - cos theta) <= c} (isotropic kinetic energy plus the
cone's potential) has the (theta, |Omega|) boundary W(theta) = sqrt(a - b (1 - cos theta)).
Before any invariance proof (which can only shrink c), it must fit under the certified
staircase V(theta): a <= min over theta of V(theta)^2 + b (1 - cos theta). This script finds, for
each controller of the gains-reordered envelope, the largest area of such a set over all b
(a scan) with a at its bound, and prints it next to the envelope's area: the best this family
could reach, to compare with the piecewise-linear family of gebc.invariance.

    python benchmarks/invariance_energy_bound.py [--envelope docs/paper-gains-reordered/envelope.json]
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from gebc.metrics import certified_value
from gebc.results import EnvelopeResult

ROOT = os.path.join(os.path.dirname(__file__), "..")


def best_energy_area(envelope, samples: int = 8001) -> tuple[float, float, float]:
    """(largest area, a, b) of sqrt(a - b (1 - cos theta)) under the staircase."""
    t = np.linspace(0.0, float(envelope.theta_edges[-1]), samples)
    V = certified_value(envelope, t)
    best = (0.0, 0.0, 0.0)
    for b in np.geomspace(1e-3, 1e5, 2000):
        a = float(np.min(V**2 + b * (1.0 - np.cos(t))))
        area = float(np.trapezoid(np.sqrt(np.maximum(a - b * (1.0 - np.cos(t)), 0.0)), t))
        best = max(best, (area, a, b))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envelope", default=os.path.join(ROOT, "docs", "paper-gains-reordered", "envelope.json"))
    args = parser.parse_args()
    result = EnvelopeResult.load(args.envelope)
    print(f"{'controller':>10} {'envelope area':>14} {'best energy set':>16} {'share':>7}")
    for env in result.envelopes:
        area = float(np.diff(env.theta_edges) @ env.values)
        best, a, b = best_energy_area(env)
        print(f"{env.name:>10} {area:14.4f} {best:16.4f} {best / area:7.1%}   (a = {a:.4g}, b = {b:.4g})")


if __name__ == "__main__":
    main()
