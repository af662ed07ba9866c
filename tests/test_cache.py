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
    from dataclasses import replace

    from gebc.model import Uncertainty

    b = scenario.barrier
    prover.compile_condition(Conditions(scenario.system, scenario.controllers[0], replace(b, D=np.nextafter(b.D, 1.0))))
    system = replace(scenario.system, uncertainty=Uncertainty.box([0.3, 0.3, 0.30000000000000004]))
    prover.compile_condition(Conditions(system, scenario.controllers[0], b))
    assert len(list(cache_dir.glob("*.pickle"))) == 7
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


def test_fingerprints_are_exact_and_refuse_what_they_cannot_name():
    one = cache.fingerprint(EulerPD([1.0, 2.0, 3.0], [0.5, 0.5, 0.5]))
    assert one == cache.fingerprint(EulerPD([1.0, 2.0, 3.0], [0.5, 0.5, 0.5]))
    assert one != cache.fingerprint(EulerPD([1.0, 2.0, np.nextafter(3.0, 4.0)], [0.5, 0.5, 0.5]))  # one ulp
    assert one != cache.fingerprint(EulerPD([1.0, 2.0, 3.0], [0.5, 0.5, 0.5], output="acceleration"))
    from dataclasses import replace

    # the law's captured values count, not only the parameters recorded next to it
    same_record = [replace(EulerPD([1.0, 2.0, k], [0.5, 0.5, 0.5]), parameters={}) for k in (3.0, 4.0)]
    assert cache.fingerprint(same_record[0]) != cache.fingerprint(same_record[1])
    assert cache.fingerprint(np.array([1.0, 2.0])) != cache.fingerprint(np.array([[1.0, 2.0]]))
    assert cache.fingerprint([1, 2]) != cache.fingerprint((1, 2)) != cache.fingerprint([1.0, 2.0])
    with pytest.raises(cache.Unfingerprintable):
        cache.fingerprint(lambda R, W: W)  # a law written here: its source is not in the key
    import json

    with pytest.raises(cache.Unfingerprintable):
        cache.fingerprint([json])  # a module whose code the key does not cover
    loop: list = []
    loop.append(loop)
    with pytest.raises(cache.Unfingerprintable):
        cache.fingerprint(loop)


def test_a_law_written_outside_gebc_is_compiled_uncached(scenario, cache_dir):
    import sympy as sp

    from gebc.controllers import Controller

    law = Controller.from_function(lambda R, W: sp.Matrix([-W[0] - R[2, 1], -W[1] + R[2, 0], -W[2]]), output="acceleration", name="mine")
    compiled = prover.compile_condition(Conditions(scenario.system, law, scenario.barrier))
    assert isinstance(compiled, prover.QuadraticCondition)
    assert not list(cache_dir.glob("*.pickle"))


def test_the_source_digest_covers_every_module(tmp_path):
    import shutil

    package = tmp_path / "gebc"
    shutil.copytree(os.path.dirname(cache.__file__), package, ignore=shutil.ignore_patterns("__pycache__"))
    before = cache.source_digest(package, "1.13")
    assert cache.source_digest(package, "1.14") != before
    for name in ("conditions.py", "controllers.py", "model.py", "backends/__init__.py"):
        path = package / name
        text = path.read_bytes()
        path.write_bytes(text + b"\n# edited\n")
        assert cache.source_digest(package, "1.13") != before, name
        path.write_bytes(text)
    assert cache.source_digest(package, "1.13") == before


def test_a_cached_condition_pickles_without_sympy_objects_and_reads_back_its_expressions(scenario, cache_dir):
    import pickle

    compiled = prover.compile_condition(Conditions(scenario.system, scenario.controllers[0], scenario.barrier))
    kind, state = compiled.stored()
    data = pickle.dumps((kind, state))
    assert b"sympy" not in data  # no SymPy class referenced: unpickling does not import it
    again = prover.CompiledCondition.restored(pickle.loads(data), compiled.conditions, compiled.chart)
    assert again.expression == compiled.expression
    assert again.coefficient_program.expressions == compiled.coefficient_program.expressions
    assert again.point_program.variables == compiled.point_program.variables
    np.testing.assert_array_equal(_values(again), _values(compiled))
    generic = prover.GenericCondition(compiled.conditions, "y2")
    again = prover.CompiledCondition.restored(pickle.loads(pickle.dumps(generic.stored())), generic.conditions, generic.chart)
    assert isinstance(again, prover.GenericCondition) and again.expression == generic.expression
    x = np.array([[0.3, 1.0, 0.5, 0.7, 2.0, -1.0]])
    assert again.enclose_points(x).lo == generic.enclose_points(x).lo


def test_gebc_verify_on_a_cached_scenario_never_imports_sympy(tmp_path):
    import subprocess
    import sys

    env = {**os.environ, "GEBC_CACHE_DIR": str(tmp_path), "GEBC_KERNEL": "numpy"}
    script = ("import sys\n"
              "from gebc.cli import app\n"
              "sys.argv = ['gebc', 'verify', sys.argv[1], '--controller', 'K1', '--theta', '0.30', '0.37', '--omega', '0', '0.5']\n"
              "try:\n    app()\nexcept SystemExit as e:\n    code = e.code\n"
              "print('sympy loaded:', 'sympy.core' in sys.modules, 'exit', code)\n")
    for name, controller, region in (("paper-gains-reordered.toml", "K1", "'0.30', '0.37', '--omega', '0', '0.5'"),  # [barrier]
                                     ("quadrotor-tilt.toml", "geometric", "'0.1', '0.2', '--omega', '0', '0.3'")):  # [[barriers]]
        code = script.replace("'K1'", repr(controller)).replace("'0.30', '0.37', '--omega', '0', '0.5'", region)
        args = [sys.executable, "-c", code, os.path.join(EXAMPLES, name)]
        first = subprocess.run(args, env=env, capture_output=True, text=True, check=True).stdout
        second = subprocess.run(args, env=env, capture_output=True, text=True, check=True).stdout
        assert "Verified" in first and "sympy loaded: True exit 0" in first, (name, first)  # compiled: SymPy was needed
        assert "Verified" in second and "sympy loaded: False exit 0" in second, (name, second)
        assert first.split("(")[0] == second.split("(")[0]


def test_the_cache_keeps_the_most_recently_used_entries(cache_dir, monkeypatch):
    monkeypatch.setattr(cache, "MAX_ENTRIES", 8)
    for i in range(8):
        cache.store(f"k{i}", i)
        os.utime(cache_dir / f"k{i}.pickle", (1000 + i, 1000 + i))
    assert cache.load("k0") == 0  # used: now the most recent
    cache.store("k8", 8)  # the ninth: prune to 6, oldest first
    kept = sorted(p.stem for p in cache_dir.glob("*.pickle"))
    assert kept == ["k0", "k4", "k5", "k6", "k7", "k8"]


def test_fingerprint_details_that_mutation_testing_asked_for(monkeypatch):
    """Each assertion failed on a mutant of gebc.cache that the other tests let through."""
    import math

    from gebc import lazy

    # numpy scalars are their Python values; dicts with keys of mixed types are ordered by repr
    assert cache.fingerprint(np.int64(3)) == cache.fingerprint(3) and cache.fingerprint(np.float32(0.5)) == cache.fingerprint(0.5)
    assert cache.fingerprint({1: "a", "b": 2}) == cache.fingerprint({"b": 2, 1: "a"})
    # the modules a law may refer to are named, not refused (SymPy, deferred or not)
    assert cache.fingerprint([lazy.sympy, math]) == "list[module:sympy;module:math;]"
    # a gebc object that contains itself is refused, not followed forever
    chart = prover.Chart()
    chart.again = chart
    with pytest.raises(cache.Unfingerprintable):
        cache.fingerprint(chart)
    # the source digest is computed on first use, the same every time
    first = cache.key("x")
    monkeypatch.setattr(cache, "_source_digest", None)
    assert cache.key("x") == first


def test_fingerprints_tell_apart_what_a_false_hit_would_confuse():
    """Values that differ only in content the fingerprint might skip (run H of the mutation
    report: each line failed on a surviving mutant of gebc.cache)."""
    import enum
    import types

    import sympy as sp

    import gebc.prover
    from gebc.model import Barrier

    fp = cache.fingerprint
    assert fp(np.array([1.0, 2.0])) != fp(np.array([1.0, 3.0]))  # array contents, not only dtype and shape
    assert fp({"a": 1.0}) != fp({"b": 1.0})  # dict keys
    assert fp(sp.Rational(1, 3)) != fp(sp.Rational(1, 4)) and fp(sp.Rational(1, 3)).startswith("sympy:")  # SymPy by srepr
    Kind, Other = enum.Enum("Kind", "A B"), enum.Enum("Other", "A B")
    assert fp(Kind.A) != fp(Kind.B) and fp(Kind.A) != fp(Other.A)
    f = gebc.prover.prove

    def variant(defaults: tuple, kwdefaults: dict):
        g = types.FunctionType(f.__code__, f.__globals__, f.__name__, defaults, f.__closure__)
        g.__kwdefaults__, g.__module__, g.__qualname__ = kwdefaults, f.__module__, f.__qualname__
        return g

    assert fp(variant(f.__defaults__, f.__kwdefaults__)) == fp(f)
    assert fp(variant((2e-7, *f.__defaults__[1:]), f.__kwdefaults__)) != fp(f)  # defaults
    assert fp(variant(f.__defaults__, dict(f.__kwdefaults__, max_boxes=7))) != fp(f)  # keyword defaults
    assert fp(prover.Chart()).startswith("gebc.prover.Chart(")  # the class by module and name
    assert fp(Barrier(0.234, 20.0, 12.0)).startswith("gebc.model.Barrier(")
    assert fp([gebc.prover, np]) == "list[module:gebc.prover;module:numpy;]"


def test_the_cache_folder_defaults_and_nests(tmp_path, monkeypatch):
    monkeypatch.delenv("GEBC_CACHE_DIR", raising=False)
    monkeypatch.delenv("GEBC_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.directory() == tmp_path / "xdg" / "gebc" / "compiled"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache.directory() == tmp_path / "home" / ".cache" / "gebc" / "compiled"
    cache.store("k", 1)  # creates the nested folders
    assert cache.load("k") == 1
