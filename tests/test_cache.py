"""The disk cache of compiled conditions (gebc.cache): hits give the same programs, any change to
the condition or to the compiler misses, a damaged entry is rebuilt, GEBC_CACHE=0 writes nothing."""

import os
import numpy as np
import pytest

from gebc import cache, prover
from gebc.conditions import Conditions
from gebc.config import load_scenario
from gebc.controllers import EulerPD
from gebc.intervals import Interval

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")


@pytest.fixture
def scenario():
    return load_scenario(os.path.join(EXAMPLES, "paper-gains-reordered.toml"))


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("GEBC_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("GEBC_CACHE", raising=False)
    return tmp_path / "compiled"


def _values(compiled) -> np.ndarray:
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(0, 1, 50), rng.uniform(0, 3, 50), rng.uniform(-3, 3, 50), rng.normal(size=(50, 3))])
    out = compiled.point_program.interpret(prover.intervals, [Interval(x[:, i]) for i in range(6)])[0]
    return np.concatenate([np.broadcast_to(out.lo, (50,)), np.broadcast_to(out.hi, (50,))])


def test_a_hit_skips_the_compiler_and_gives_the_same_programs(scenario, cache_dir, monkeypatch):
    cond = Conditions(scenario.system, scenario.controllers[0], scenario.barrier)
    first = prover.compile_condition(cond)
    assert len(list(cache_dir.glob("*.pickle"))) == 1

    def refuse(expr):
        raise AssertionError("compiled again despite a cache entry")

    monkeypatch.setattr(prover, "quadratic_programs", refuse)
    second = prover.compile_condition(Conditions(scenario.system, scenario.controllers[0], scenario.barrier))
    assert isinstance(second, prover.QuadraticCondition)
    np.testing.assert_array_equal(_values(first), _values(second))
    assert second.expression == first.expression


def test_any_change_misses(scenario, cache_dir, monkeypatch):
    prover.compile_condition(Conditions(scenario.system, scenario.controllers[0], scenario.barrier))
    # another controller, another condition, an edited gain: new entries
    prover.compile_condition(Conditions(scenario.system, scenario.controllers[1], scenario.barrier))
    prover.compile_condition(Conditions(scenario.system, scenario.controllers[0], scenario.barrier), "y1")
    kp, kd = [1.0, 2.0, 3.0], [0.5, 0.5, 0.5]
    prover.compile_condition(Conditions(scenario.system, EulerPD(kp, kd), scenario.barrier))
    prover.compile_condition(Conditions(scenario.system, EulerPD([1.0, 2.0, 3.0000001], kd), scenario.barrier))
    assert len(list(cache_dir.glob("*.pickle"))) == 5
    # a changed compiler (its source hash): every key changes
    old = cache.key("quadratic", "x")
    monkeypatch.setattr(cache, "_source_digest", "another compiler")
    assert cache.key("quadratic", "x") != old


def test_a_damaged_entry_is_rebuilt_and_caching_can_be_off(scenario, cache_dir, monkeypatch):
    cond = Conditions(scenario.system, scenario.controllers[0], scenario.barrier)
    reference = _values(prover.compile_condition(cond))
    (entry,) = cache_dir.glob("*.pickle")
    entry.write_bytes(entry.read_bytes()[:100])  # truncated
    again = prover.compile_condition(Conditions(scenario.system, scenario.controllers[0], scenario.barrier))
    np.testing.assert_array_equal(_values(again), reference)
    assert entry.stat().st_size > 100  # rewritten whole
    monkeypatch.setenv("GEBC_CACHE", "0")
    for f in cache_dir.glob("*"):
        f.unlink()
    prover.compile_condition(Conditions(scenario.system, scenario.controllers[1], scenario.barrier))
    assert not list(cache_dir.glob("*"))
