"""Property-based soundness campaign (Hypothesis), a small CI budget of the one
benchmarks/soundness.py runs at scale: random controllers (Euler PD and geometric PD, torque and
acceleration outputs, gains over wide ranges), random SPD inertias with off-diagonal terms,
random uncertainty of every kind, random D and lambdas with real roots, random regions. Every
Verified region survives dense sampling and local minimisation in state coordinates, and every
Refuted witness is negative in mpmath at 50 digits (tests/soundness_oracle.py)."""

import math
import zlib

import numpy as np
from hypothesis import HealthCheck, given, note, settings
from hypothesis import strategies as st

from soundness_oracle import CONDITIONS, Oracle, RngDraw, check_region, describe, near_boundary_region, random_conditions, random_region

CI = settings(max_examples=25, deadline=None, derandomize=True, database=None, print_blob=False,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
KINDS = [("euler_pd", "torque"), ("euler_pd", "acceleration"), ("geometric_pd", "torque"), ("geometric_pd", "acceleration")]


class HypothesisDraw:
    """The oracle's ``draw`` interface over Hypothesis data (so failures shrink and replay)."""

    def __init__(self, data):
        self.data = data

    def uniform(self, lo, hi):
        return self.data.draw(st.floats(lo, hi, allow_nan=False, allow_infinity=False))

    def log_uniform(self, lo, hi):
        return min(max(math.exp(self.data.draw(st.floats(math.log(lo), math.log(hi)))), lo), hi)

    def choice(self, options):
        return self.data.draw(st.sampled_from(options))

    def vector(self, lo, hi, log=False):
        f = self.log_uniform if log else self.uniform
        return (f(lo, hi), f(lo, hi), f(lo, hi))


_POOL: dict = {}


def pool_oracle(index: int) -> Oracle:
    """One compiled model per controller kind and output (compiling a model takes seconds of
    SymPy, so the region test draws regions over this pool; the model test draws models)."""
    if index not in _POOL:
        kind, output = KINDS[index % len(KINDS)]
        rng = np.random.default_rng(zlib.crc32(f"pool-{index}".encode()))
        _POOL[index] = Oracle(random_conditions(RngDraw(rng), kind, output), "y2")
    return _POOL[index]


def _check(oracle, region, seed):
    outcome = check_region(oracle, region, np.random.default_rng(seed), max_boxes=20_000, time_limit=1.0, samples=8_000)
    note(f"{region}: {outcome.status} ({outcome.detail})")
    assert not outcome.false_verified, f"false Verified: {describe(oracle.conditions)} {oracle.name} on {region}: {outcome.detail}"
    assert not outcome.bad_witness, f"unproven Refuted: {describe(oracle.conditions)} {oracle.name} on {region}: {outcome.detail}"
    return outcome


@settings(CI, max_examples=25)
@given(st.integers(0, 2 * len(KINDS) - 1), st.data())
def test_random_regions_over_random_models(index, data):
    oracle = pool_oracle(index)
    note(describe(oracle.conditions))
    draw = HypothesisDraw(data)
    near = draw.choice((False, True))
    region = near_boundary_region(oracle, draw, np.random.default_rng(index)) if near else random_region(draw)
    _check(oracle, region, index)


@settings(CI, max_examples=6)
@given(st.data())
def test_random_models(data):
    draw = HypothesisDraw(data)
    cond = random_conditions(draw)
    oracle = Oracle(cond, draw.choice(CONDITIONS))
    note(f"{describe(cond)}, condition {oracle.name}")
    _check(oracle, random_region(draw), 0)
    _check(oracle, near_boundary_region(oracle, draw, np.random.default_rng(1)), 1)
