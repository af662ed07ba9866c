"""Safe flight envelopes: the paper's Algorithm 1 and a direct branch-and-bound bracket per slice.

A slice is theta in [theta_{n-1}, theta_n] with theta_n = n/N theta_max. Its envelope value is the
largest V, within delta, such that every state of the slice with |Omega| <= V satisfies the
conditions of Theorem 1: B >= 0, y1 >= 0 (the forward-invariance cap) and y2 >= 0. The paper's
monotone clip V_n = min(V_n, V_{n-1}) is applied at the end.

Early clip (``EnvelopeSettings.clip_early``, the default). Precision above the clipped value is
thrown away by the clip, so a slice whose controller's earlier slices are finished is asked first
only for its target P (``clip_value``): the smallest proven v_lo among those finished
predecessors, an upper bound of V_{n-1}. (a) If |Omega| <= P is proven on the slice, the slice is
done (limit ``clip``, v_lo = P) and the clip gives it V_{n-1}. (b) Otherwise the same branch and
bound goes on as the slice's bracket below P (with Algorithm 1: its bisection from P, the
paper's own start). The clipped values stay within delta of the full brackets': by induction,
both lie in [m_n - delta, m_n] where m_n is the smallest true limit (with the cap) of slices
1..n (exceptions, for both: a bracket out of budget or stalled on boxes narrower than
``box_width``, an Inconclusive query of Algorithm 1). Soundness is unchanged: every v_lo is
proven on its own slice.

Slices are still independent tasks (any number of processes, a Dask cluster, resume): they are
handed out per controller in theta order, the next slice of the controller with the fewest
running slices first, each with the P known at that moment. A slice that starts with all its
predecessors finished is decided the same way by every run (serial runs, resumed runs); with more
workers than controllers some slices start earlier, with an older, higher P: more work for them,
and values that can differ from another schedule's within delta. A finished slice's file is
valid whatever P it had, so a resumed run keeps every one.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
import threading
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal, Sequence

import numpy as np

from . import intervals
from .conditions import Conditions
from .errors import InputError
from .evaluators import Program
from .intervals import Interval
from .controllers import Controller
from .model import AttitudeSystem, Barrier, finite_number
from .parallel import check_scheduler, run_dynamic
from .prover import CompiledCondition, Region, Status, Witness, compile_condition, prove, split, split_axis
from .results import ControllerEnvelope, EnvelopeResult, SliceResult, atomic_write

Algorithm = Literal["direct", "paper"]
#: Deciders for Algorithm 1's queries: gebc's prover, or an independent backend.
BACKENDS = ("gebc", "z3", "dreal", "codac")


@dataclass(frozen=True)
class EnvelopeSettings:
    """Settings of an envelope computation (echoed in every result).

    ``theta_max``: physical attitude limit (default: the safe-set boundary acos(1 - D));
    ``v_max``: physical rate limit (rad/s); ``grid``: Proposition 2 decomposition of each
    Algorithm 1 query into (theta pieces, |Omega| pieces); ``max_boxes``: budget per query or
    per slice; ``box_width``: boxes narrower than this are not split further; ``clip_early``:
    prove only what the monotone clip keeps (see the module docstring; clipped values within
    delta of the full brackets'), ``False``: bracket every slice's own limit (the raw per-slice
    limits, ``gebc envelope --full-brackets``).
    """

    slices: int = 40
    delta: float = 1e-3
    algorithm: Algorithm = "direct"
    theta_max: float | None = None
    v_max: float = 10.0
    grid: tuple[int, int] = (1, 1)
    max_boxes: int = 2_000_000
    box_width: float = 1e-7
    backend: str = "gebc"
    dump_queries: str | None = None
    clip_early: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.slices, int) or isinstance(self.slices, bool) or self.slices < 1:
            raise InputError("algorithm.slices", f"must be a positive integer, got {self.slices!r}")
        finite_number(self.delta, "algorithm.delta", positive=True)
        finite_number(self.v_max, "algorithm.v_max", positive=True)
        if self.algorithm not in ("direct", "paper"):
            raise InputError("algorithm.name", f"unknown algorithm {self.algorithm!r}", "use 'direct' or 'paper'")
        if self.theta_max is not None:
            t = finite_number(self.theta_max, "algorithm.theta_max", positive=True)
            if t >= math.pi:
                raise InputError("algorithm.theta_max", f"must be < pi, got {t}")
        g = tuple(self.grid)
        if len(g) != 2 or any(not isinstance(k, int) or k < 1 for k in g):
            raise InputError("algorithm.grid", f"expected two positive integers, got {self.grid!r}")
        object.__setattr__(self, "grid", g)
        if not isinstance(self.max_boxes, int) or self.max_boxes < 1:
            raise InputError("algorithm.max_boxes", f"must be a positive integer, got {self.max_boxes!r}")
        finite_number(self.box_width, "algorithm.box_width", positive=True)
        if self.backend not in BACKENDS:
            raise InputError("algorithm.backend", f"unknown backend {self.backend!r}", f"choose one of {list(BACKENDS)}")
        if not isinstance(self.clip_early, bool):
            raise InputError("algorithm.clip_early", f"must be true or false, got {self.clip_early!r}")
        if self.backend != "gebc" and self.algorithm != "paper":
            raise InputError("algorithm.backend", f"backend {self.backend!r} decides single queries", "use it with algorithm 'paper' (Algorithm 1); the direct envelope is gebc's own")

    def theta_limit(self, barrier: Barrier) -> float:
        """theta_max, never beyond the safe set: acos(1 - D) (1 - 1e-9), so that B >= 0 is provable
        on the last slice despite rounding."""
        safe = barrier.theta_safe * (1 - 1e-9)
        return safe if self.theta_max is None else min(self.theta_max, safe)

    def slice_edges(self, barrier: Barrier) -> np.ndarray:
        t = self.theta_limit(barrier)
        return np.array([n / self.slices * t for n in range(self.slices + 1)])

    def as_dict(self) -> dict:
        d = asdict(self)
        d["grid"] = list(self.grid)
        return d


def cap_bounds(barrier: Barrier, theta_hi: float) -> tuple[float, float]:
    """Rigorous enclosure of the forward-invariance cap mu1 (D - 1 + cos b) / sin b at b = theta_hi.

    The cap decreases in theta, so its value at the slice's upper end bounds the whole slice.
    """
    if theta_hi <= 0:
        return math.inf, math.inf
    (mu1,) = Program([barrier.exact_mu1], []).run(intervals, [])
    b = Interval(theta_hi)
    value = mu1 * (intervals.const(barrier.exact_D) - 1.0 + intervals.cos(b)) / intervals.sin(b)
    return max(0.0, float(value.lo)), max(0.0, float(value.hi))


def barrier_holds(barrier: Barrier, theta_hi: float) -> bool:
    """Rigorously: B = D - 1 + cos theta >= 0 on [0, theta_hi]."""
    value = intervals.const(barrier.exact_D) - 1.0 + intervals.cos(Interval(theta_hi))
    return bool(value.lo >= 0)


def bracket_slice(cond: CompiledCondition, theta_lo: float, theta_hi: float, v_top: float, delta: float, *, max_boxes: int = 2_000_000, box_width: float = 1e-7, batch_size: int = 4096,
                  exact: bool = False, boxes: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[float, float | None, int, Witness | None]:
    """Direct envelope of one slice: one branch and bound over boxes keyed by a rigorous lower
    bound of their first failing |Omega|, always refining the boxes with the smallest key.

    Returns ``(v_lo, v_hi, boxes, witness)``: every state of the slice with |Omega| <= v_lo
    satisfies the condition; the witness (at |Omega| = v_hi) violates it; v_hi - v_lo <= delta
    unless the budget ran out. ``v_hi`` is None when nothing fails below ``v_top`` (then
    v_lo >= v_top - delta).

    ``exact=True`` (the early clip's target): prove |Omega| <= v_top itself, not only within
    delta of it: until a counterexample below v_top turns up it stops only when every box is
    proven up to v_top (then v_lo = v_top) or the budget runs out; after one, it brackets as
    usual below v_top.

    ``boxes``: the slice's initial covering, when it is not ``theta_lo <= theta <= theta_hi``
    (slices by barrier level, :mod:`gebc.levels`).
    """
    lo, hi = cond.initial_boxes(Region(theta_lo, theta_hi, 0.0, v_top)) if boxes is None else boxes
    key = np.zeros(len(lo))
    splittable = np.ones(cond.dim, bool)
    v_hi, witness, boxes = math.inf, None, 0
    stuck = math.inf  # smallest key among boxes that cannot be split further
    while True:
        ceiling = min(v_hi, v_top)
        v_lo = min(float(key.min()) if len(key) else ceiling, stuck, ceiling)
        if (ceiling - v_lo <= delta and (v_hi < v_top or not exact)) or not len(key) or boxes >= max_boxes:
            break
        if len(key) > batch_size:
            take = np.argpartition(key, batch_size - 1)[:batch_size]
            rest = np.ones(len(key), bool)
            rest[take] = False
            b_lo, b_hi = lo[take], hi[take]
            lo, hi, key = lo[rest], hi[rest], key[rest]
        else:
            b_lo, b_hi = lo, hi
            lo, hi, key = lo[:0], hi[:0], key[:0]
        boxes += len(b_lo)
        radius, smear, probe, value = cond.first_violation(b_lo, b_hi, v_top)
        bad = value.hi < 0
        if bad.any():
            r = cond.probe_radius(probe)
            i = int(np.argmin(np.where(bad, r, np.inf)))
            if r[i] < v_hi:
                v_hi = float(r[i])
                witness = Witness.from_probe(cond, probe[i], (value.lo[i], value.hi[i]))
        keep = radius < min(v_hi, v_top)
        b_lo, b_hi, radius, smear = b_lo[keep], b_hi[keep], radius[keep], smear[keep]
        if not len(b_lo):
            continue
        tiny = np.all((b_hi - b_lo <= box_width) | ~splittable, axis=1)
        if tiny.any():
            stuck = min(stuck, float(radius[tiny].min()))
            b_lo, b_hi, radius, smear = b_lo[~tiny], b_hi[~tiny], radius[~tiny], smear[~tiny]
        a_lo, a_hi, c_lo, c_hi = split(b_lo, b_hi, split_axis(b_lo, b_hi, smear, splittable, box_width))
        lo = np.concatenate([lo, a_lo, c_lo])
        hi = np.concatenate([hi, a_hi, c_hi])
        key = np.concatenate([key, radius, radius])
    return v_lo, (None if math.isinf(v_hi) else v_hi), boxes, witness


def decide_slice(conditions: Conditions, rc: CompiledCondition, settings: EnvelopeSettings, index: int, clip_value: float | None = None) -> SliceResult:
    """Decide slice ``index`` (1-based) with the configured algorithm; raw values, no clip.

    ``clip_value`` (early clip): an upper bound P of the clipped value V_{n-1} of the slice
    before, the smallest proven v_lo among finished predecessors. Below the slice's own cap and
    v_max it is the slice's target: proven, limit ``clip`` (v_lo = P); refuted, the slice is
    bracketed below P (Algorithm 1: bisected from P) instead of below its cap.

    The paper's barrier is sliced by theta; a barrier family of :mod:`gebc.barriers` by its level
    (:func:`gebc.levels.slice_setup` gives the slice's covering, cap and coordinates).
    """
    start = time.perf_counter()
    boxes0, extra = None, {}
    if isinstance(conditions.barrier, Barrier):
        edges = settings.slice_edges(conditions.barrier)
        a, b = float(edges[index - 1]), float(edges[index])
        cap_lo, _ = cap_bounds(conditions.barrier, b)
        holds = barrier_holds(conditions.barrier, b)
    else:
        from .levels import slice_setup

        setup = slice_setup(conditions, rc, settings, index)
        a, b, cap_lo, holds, rc, boxes0, extra = (setup[k] for k in ("coordinate_lo", "coordinate_hi", "cap", "holds", "compiled", "boxes", "extra"))
    if not holds:
        return SliceResult(index, a, b, 0.0, 0.0, cap_lo, "barrier", 0, time.perf_counter() - start, **extra)
    v_top = min(settings.v_max, cap_lo)
    target = clip_value if clip_value is not None and clip_value < v_top else None
    top = v_top if target is None else target
    if settings.algorithm == "direct":
        v_lo, v_hi, boxes, witness = bracket_slice(rc, a, b, top, settings.delta, max_boxes=settings.max_boxes, box_width=settings.box_width,
                                                   exact=target is not None, boxes=boxes0)
        queries, inconclusive = 1, 0
    else:
        v_lo, v_hi, boxes, witness, queries, inconclusive = bisect_slice(conditions, rc, a, b, top, settings)
    if target is not None and v_lo >= target:
        # the target is proven: the clip gives this slice its predecessor's value
        limit = "clip"
    elif target is None and v_hi is None and v_top - v_lo <= settings.delta * (1 + 1e-9):
        # nothing fails below the cap (or v_max) by more than delta: that limit binds
        limit = "cap" if cap_lo <= settings.v_max else "v_max"
    elif settings.algorithm == "paper":
        limit = "y2" if inconclusive == 0 else "inconclusive"
    else:
        limit = "y2" if v_hi is not None and v_hi - v_lo <= settings.delta * (1 + 1e-9) else "budget"
    return SliceResult(index, a, b, float(v_lo), v_hi, cap_lo, limit, boxes, time.perf_counter() - start, queries, inconclusive,
                       witness.as_dict() if witness is not None else None, target=target, **extra)


def check_region(conditions: Conditions, rc: CompiledCondition, region: Region, settings: EnvelopeSettings):
    """Algorithm 1's CheckSat, with Proposition 2's grid: the region holds iff every cell holds.

    Each cell is decided by ``settings.backend`` (gebc's prover, or z3 / dReal / codac); with
    ``settings.dump_queries`` every cell's query is also written there as a dReal-dialect
    SMT-LIB2 file. Returns the first failing cell's result (or the last one) and the boxes used.
    """
    n_theta, n_v = settings.grid
    th = np.linspace(region.theta_lo, region.theta_hi, n_theta + 1)
    vs = np.linspace(region.omega_lo, region.omega_hi, n_v + 1)
    boxes, last = 0, None
    for i in range(n_theta):
        for j in range(n_v):
            cell = Region(float(th[i]), float(th[i + 1]), float(vs[j]), float(vs[j + 1]))
            if settings.dump_queries:
                from .backends.smtlib import write_smt

                name = f"{_safe(rc.conditions.controller.name)}-theta{cell.theta_lo:.6f}-{cell.theta_hi:.6f}-omega{cell.omega_lo:.6f}-{cell.omega_hi:.6f}.smt2"
                write_smt(conditions, cell, Path(settings.dump_queries) / name, dialect="dreal")
            if settings.backend == "gebc":
                result = prove(conditions, cell, settings.box_width, compiled=rc, max_boxes=settings.max_boxes, keep_leaves=False)
                boxes += result.statistics.boxes
            else:
                from .backends import decide

                result = decide(settings.backend, conditions, cell)
            last = result
            if result.status is not Status.VERIFIED:
                return result, boxes
    return last, boxes


def bisect_slice(conditions: Conditions, rc: CompiledCondition, a: float, b: float, v_top: float, settings: EnvelopeSettings):
    """Algorithm 1 on one slice: bisection on V with the prover as CheckSat.

    Once [0, V_min] is proven only the shell [V_min, V] is checked. A failed check that was
    Refuted gives a proven upper bound; Inconclusive checks count as failures (conservative).
    """
    boxes = queries = inconclusive = 0
    v_min, v_fail, witness = 0.0, None, None
    proof, n = check_region(conditions, rc, Region(a, b, 0.0, v_top), settings)
    boxes, queries = boxes + n, queries + 1
    if proof.status is Status.VERIFIED:
        return v_top, None, boxes, None, queries, 0
    upper = v_top
    if proof.status is Status.REFUTED:
        v_fail, witness = proof.witness.omega_norm, proof.witness
    else:
        inconclusive += 1
    while upper - v_min > settings.delta:
        mid = 0.5 * (v_min + upper)
        proof, n = check_region(conditions, rc, Region(a, b, v_min, mid), settings)
        boxes, queries = boxes + n, queries + 1
        if proof.status is Status.VERIFIED:
            v_min = mid
        else:
            upper = mid
            if proof.status is Status.REFUTED:
                if v_fail is None or proof.witness.omega_norm < v_fail:
                    v_fail, witness = proof.witness.omega_norm, proof.witness
            else:
                inconclusive += 1
    return v_min, v_fail, boxes, witness, queries, inconclusive


def apply_monotone_clip(slices: list[SliceResult], v_max: float) -> None:
    """The paper's clip: V_n = min(v_lo_n, V_{n-1}) with V_0 = v_max (in place)."""
    last = v_max
    for s in sorted(slices, key=lambda s: s.index):
        s.value = min(s.v_lo, last)
        last = s.value


@dataclass
class EnvelopeJob:
    """Everything one controller's slices need; compiled once, shared by forked workers.

    A Dask cluster gets it as a :class:`PackedJob` (:meth:`packed`) instead: its bytes, pickled
    once, travel with every task, and each worker process unpickles them once.
    """

    conditions: Conditions
    settings: EnvelopeSettings
    others: tuple = ()  # further barriers: this one's slices are restricted to where they hold

    def __post_init__(self) -> None:
        self.compiled = compile_condition(self.conditions, "y2")
        if not isinstance(self.conditions.barrier, Barrier):
            from .levels import filtered

            self.compiled = filtered(self.conditions, self.compiled, self.others)

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "_packed"}

    def packed(self) -> "PackedJob":
        """This job as a :class:`PackedJob`, serialized on the first call only."""
        packed = self.__dict__.get("_packed")
        if packed is None:
            try:
                import cloudpickle as pickler  # user controllers may be lambdas
            except ImportError:  # pragma: no cover - cloudpickle comes with dask
                import pickle as pickler
            payload = pickler.dumps((self.conditions, self.settings, self.compiled))
            packed = self._packed = PackedJob(hashlib.sha256(payload).hexdigest(), payload)
        return packed


@dataclass(frozen=True)
class PackedJob:
    """An :class:`EnvelopeJob` as bytes (conditions, settings and the compiled condition) and
    their SHA-256, for a Dask cluster: its scheduler unpickles and re-pickles every task's
    arguments, which for bytes is a copy, and a worker unpickles the job once (:meth:`load`,
    cached per process by digest) however many slices it decides. Measured on the paper's
    scenario (two local workers): 11 kB per task; through the cluster 2.9 ms per task, against
    7.2 ms for the EnvelopeJob itself (unpickled by the scheduler and by the worker each time,
    4 ms each) and 2.6 ms for a trivial task; compiling the condition again would take 0.2-0.35 s."""

    key: str
    payload: bytes

    def load(self) -> EnvelopeJob:
        with _LOADED_LOCK:
            job = _LOADED.get(self.key)
            if job is not None:
                _LOADED.move_to_end(self.key)
                return job
        conditions, settings, compiled = pickle.loads(self.payload)
        job = EnvelopeJob.__new__(EnvelopeJob)
        job.conditions, job.settings, job.compiled, job._packed = conditions, settings, compiled, self
        with _LOADED_LOCK:
            _LOADED[self.key] = job
            while len(_LOADED) > _LOADED_MAX:
                _LOADED.popitem(last=False)
        return job


_JOBS: dict[str, EnvelopeJob] = {}
#: a Dask worker's unpickled jobs, by digest (the most recently used few: workers outlive runs)
_LOADED: "OrderedDict[str, EnvelopeJob]" = OrderedDict()
_LOADED_LOCK = threading.Lock()
_LOADED_MAX = 16


def _slice_task(name: str, index: int, clip_value: float | None = None, job: EnvelopeJob | PackedJob | None = None) -> SliceResult:
    """Decide one slice: of ``_JOBS[name]`` (inherited by forked workers) or of ``job``."""
    if isinstance(job, PackedJob):
        job = job.load()
    job = job if job is not None else _JOBS[name]
    return decide_slice(job.conditions, job.compiled, job.settings, index, clip_value)


class SliceQueue:
    """Hands out the slices still to decide, per controller in theta order: the next slice of the
    controller with the fewest running slices (ties: the first controller), with its
    ``clip_value`` -- the smallest proven v_lo among that controller's finished slices before it
    (``None`` when there is none, or without early clip)."""

    def __init__(self, names: Sequence[str], slices: int, done: dict[tuple[str, int], SliceResult], clip_early: bool):
        self.names, self.done, self.clip_early = list(names), done, clip_early
        self.todo = {name: [n for n in range(1, slices + 1) if (name, n) not in done] for name in self.names}
        self.running = dict.fromkeys(self.names, 0)

    def next(self) -> tuple[str, int, float | None] | None:
        waiting = [name for name in self.names if self.todo[name]]
        if not waiting:
            return None
        name = min(waiting, key=lambda nm: self.running[nm])
        index = self.todo[name].pop(0)
        self.running[name] += 1
        clip_value = None
        if self.clip_early:
            known = [self.done[(name, k)].v_lo for k in range(1, index) if (name, k) in self.done]
            clip_value = min(known, default=None)
        return name, index, clip_value

    def finished(self, name: str, result: SliceResult) -> None:
        self.running[name] -= 1
        self.done[(name, result.index)] = result


def compute_envelope(
    system: AttitudeSystem,
    barrier: Barrier,
    controllers: Sequence[Controller],
    settings: EnvelopeSettings = EnvelopeSettings(),
    *,
    out_dir: str | os.PathLike | None = None,
    jobs: int = 1,
    scheduler: str | None = None,
    progress: bool = True,
    scenario: dict | None = None,
    others: Sequence[object] = (),
) -> EnvelopeResult:
    """Safe flight envelopes of ``controllers``, one slice at a time, in parallel if ``jobs > 1``
    (local processes) or on a Dask cluster: ``scheduler`` is a scheduler address or
    ``"local[:N]"`` (see :mod:`gebc.parallel`; ``jobs`` is then unused).

    With ``out_dir`` every finished slice is written to ``out_dir/slices/`` at once, and a run
    started again with the same ``out_dir`` (and the same scenario and settings) resumes from
    the finished slices, whichever backend wrote them; ``envelope.json`` and ``envelope.csv`` are
    written at the end.

    ``barrier``: the paper's (sliced by theta) or any family of :mod:`gebc.barriers` (sliced by
    level, direct algorithm only); ``others``: further barriers of an intersection, every slice
    of this one is then restricted to where they hold.
    """
    from tqdm.auto import tqdm

    names = [c.name for c in controllers]
    if len(set(names)) != len(names):
        raise InputError("controllers", f"controller names must be unique, got {names}")
    if scheduler is not None:
        check_scheduler(scheduler)
    scenario = scenario or {}
    paper_barrier = isinstance(barrier, Barrier)
    if not paper_barrier or others:
        if others and paper_barrier:
            raise InputError("barriers", "several barriers: give the paper's cone as an AttitudeCone", "gebc.barriers.AttitudeCone(D, lambda1, lambda2)")
        if settings.algorithm != "direct":
            raise InputError("algorithm.name", f"Algorithm 1 slices the paper's barrier by theta only, not a {barrier.kind} barrier", "use name = 'direct'")
        if settings.theta_max is not None:
            raise InputError("algorithm.theta_max", "applies to the paper's barrier only", "a barrier family is sliced by its level down to 0")
        if others:
            from .levels import check_intersection

            check_intersection([barrier, *others])
    described = [barrier.D, barrier.lambda1, barrier.lambda2, barrier.cap_mu1] if paper_barrier else {"barrier": barrier.as_dict(), "others": [b.as_dict() for b in others]}
    fingerprint = json.dumps({"scenario": scenario, "settings": settings.as_dict(), "controllers": [(c.name, c.output, c.parameters) for c in controllers],
                              "system": [system.J, system.uncertainty.kind, system.uncertainty.values],
                              "barrier": described}, sort_keys=True, default=str)
    # slices of a directory written without early clip (or by a gebc before it) are full
    # brackets, valid under early clip too: such a directory is continued, the other way refused
    full_fingerprint = json.dumps(dict(json.loads(fingerprint), settings={**settings.as_dict(), "clip_early": False}), sort_keys=True, default=str)
    legacy_settings = {k: v for k, v in settings.as_dict().items() if k != "clip_early"}
    legacy_fingerprint = json.dumps(dict(json.loads(fingerprint), settings=legacy_settings), sort_keys=True, default=str)
    done: dict[tuple[str, int], SliceResult] = {}
    slice_dir = None
    if out_dir is not None:
        slice_dir = Path(out_dir) / "slices"
        slice_dir.mkdir(parents=True, exist_ok=True)
        stamp = Path(out_dir) / "run.json"
        continuable = {_canonical(f) for f in [fingerprint] + ([full_fingerprint, legacy_fingerprint] if settings.clip_early else [])}
        if stamp.exists() and _canonical(stamp.read_text()) not in continuable:
            raise InputError("out", f"{out_dir} holds slices of a different scenario or settings", "choose another --out directory or delete it")
        atomic_write(stamp, fingerprint)
        for f in slice_dir.glob("*.json"):
            d = json.loads(f.read_text())
            name = d.pop("controller")
            done[(name, d["index"])] = SliceResult(**d)
    start = time.perf_counter()
    for c in controllers:
        _JOBS[c.name] = EnvelopeJob(Conditions(system, c, barrier), settings, tuple(others))
    queue = SliceQueue(names, settings.slices, done, settings.clip_early)
    if scheduler is None:
        next_task = queue.next
    else:  # a cluster: each task takes its job along, packed (see PackedJob)
        packed = {name: _JOBS[name].packed() for name in names}
        next_task = lambda: None if (t := queue.next()) is None else (*t, packed[t[0]])  # noqa: E731
    bar = tqdm(total=len(names) * settings.slices, initial=len(done), desc="slices", unit="slice", disable=not progress)
    try:
        for args, result in run_dynamic(_slice_task, next_task, jobs=jobs, scheduler=scheduler):
            name = args[0]
            queue.finished(name, result)
            if slice_dir is not None:
                atomic_write(slice_dir / f"{_safe(name)}-{result.index:04d}.json", json.dumps({"controller": name, **result.as_dict()}))
            bar.update(1)
    finally:
        bar.close()
        for name in names:
            _JOBS.pop(name, None)
    envelopes = []
    for c in controllers:
        slices = [done[(c.name, n)] for n in range(1, settings.slices + 1)]
        apply_monotone_clip(slices, settings.v_max)
        envelopes.append(ControllerEnvelope(c.name, c.output, c.parameters, slices))
    if paper_barrier:
        barrier_info = {"D": barrier.D, "lambda1": barrier.lambda1, "lambda2": barrier.lambda2, "cap_mu1": barrier.cap_mu1,
                        "mu1": barrier.mu1, "mu2": barrier.mu2, "theta_safe": barrier.theta_safe}
    else:
        barrier_info = {**barrier.as_dict(), "others": [b.as_dict() for b in others]}
    result = EnvelopeResult(scenario, settings.as_dict(), barrier_info, envelopes, wall_seconds=time.perf_counter() - start)
    if out_dir is not None:
        result.save(out_dir)
    return result


def _canonical(text: str) -> str:
    """A stored fingerprint, re-serialized as :func:`compute_envelope` writes them (a file that
    is not JSON compares unequal to every fingerprint)."""
    try:
        return json.dumps(json.loads(text), sort_keys=True, default=str)
    except ValueError:
        return text


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name)
