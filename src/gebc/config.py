"""Scenario files (TOML) -> model objects, with errors that name the key and the file.

A scenario holds the system (inertia, uncertainty), the barrier, one or more controllers and
the envelope algorithm's settings. See ``examples/*.toml``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from .controllers import Controller, EulerPD, GeometricPD, paper_controller
from .envelope import BACKENDS, EnvelopeSettings
from .errors import InputError
from .model import AttitudeSystem, Barrier, Uncertainty
from .safety_filter import FilterSettings
from .simulate import InitialState, SimulationSettings


class ConfigError(InputError):
    """A scenario file is invalid; the message starts with the file and the key."""


_TOP = {"name", "description", "note", "system", "barrier", "barriers", "controllers", "algorithm", "simulation", "filter", "quadrotor"}
_SYSTEM = {"J", "uncertainty"}
_UNCERTAINTY = {"kind", "bounds", "radius", "vector"}
_BARRIER = {"D", "lambda1", "lambda2", "cap_mu1"}
_CONTROLLER = {
    "euler_pd": {"name", "type", "output", "preset", "reading", "kp", "kd"},
    "geometric_pd": {"name", "type", "output", "kR", "kW", "J"},
}
_SIMULATION = {"duration", "dt", "disturbance", "hold", "seed", "monte_carlo", "band", "keep", "initial"}
_INITIAL = {"theta", "theta_deg", "axis", "omega"}
_FILTER = {"torque_max", "solver", "margin", "envelope", "skip", "fallback"}
_ALGORITHM = {"name", "slices", "delta", "theta_max", "theta_max_deg", "v_max", "grid", "max_boxes", "box_width", "backend"}


@dataclass
class Scenario:
    """A complete verification scenario, from a TOML file or built in Python."""

    name: str
    system: AttitudeSystem
    barrier: Barrier
    controllers: list[Controller]
    settings: EnvelopeSettings = field(default_factory=EnvelopeSettings)
    source: dict = field(default_factory=dict)
    path: str | None = None
    simulation: SimulationSettings = field(default_factory=SimulationSettings)
    filter: FilterSettings = field(default_factory=FilterSettings)
    quadrotor: Any = None          # gebc.quadrotor.QuadrotorSetup of a [quadrotor] table
    note: str | None = None        # printed by gebc envelope after its table (``note = "..."``)
    barriers: list = field(default_factory=list)  # every barrier of [[barriers]] (the safe set is their intersection); [barrier] alone: [barrier]

    def __post_init__(self) -> None:
        if not self.barriers:
            self.barriers = [self.barrier]

    def barrier_named(self, name: str | None) -> Any:
        """The barrier called ``name`` ([[barriers]] name, or its kind); ``None``: the only one."""
        from .barriers import intersection_names

        names = intersection_names(self.barriers)
        if name is None:
            if len(self.barriers) > 1:
                raise InputError("barrier", f"the scenario has {len(names)} barriers {names}", "choose one with --barrier NAME")
            return self.barrier
        if name not in names:
            raise InputError("barrier", f"no barrier named {name!r}", f"choose one of {names}")
        return self.barriers[names.index(name)]

    def require_paper_barrier(self, what: str) -> None:
        """Refuse, naming the key, a command that supports only the paper's barrier ([barrier])."""
        from .model import Barrier

        if len(self.barriers) != 1 or not isinstance(self.barrier, Barrier):
            kinds = [getattr(b, "kind", "attitude_cone") for b in self.barriers]
            raise InputError("barriers", f"{what} supports the paper's barrier ([barrier], the cone about the identity) only; this scenario has {kinds}",
                             "gebc envelope computes envelopes of every barrier family; for this command use a scenario with a [barrier] table")

    def controller(self, name: str) -> Controller:
        for c in self.controllers:
            if c.name == name:
                return c
        raise InputError("controller", f"no controller named {name!r}", f"choose one of {[c.name for c in self.controllers]}")


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError("scenario", f"file {p} not found") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError("scenario", f"{p}: invalid TOML: {err}") from None
    try:
        return scenario_from_dict(data, path=str(p))
    except InputError as err:
        raise ConfigError(err.field, f"{p}: {err.problem}", err.fix) from None


def _table(data: Any, key: str, allowed: set[str], required: set[str] = frozenset()) -> dict:
    if not isinstance(data, dict):
        raise InputError(key, f"expected a table, got {type(data).__name__}")
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise InputError(f"{key}.{unknown[0]}", f"unknown key{'s' if len(unknown) > 1 else ''} {unknown}", f"allowed keys: {sorted(allowed)}")
    missing = sorted(set(required) - set(data))
    if missing:
        raise InputError(f"{key}.{missing[0]}", "required key is missing")
    return data


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(key, f"expected a number, got {value!r}")
    return float(value)


def _numbers(value: Any, key: str) -> list:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return [float(value)] * 3
    if not isinstance(value, list):
        raise InputError(key, f"expected a number or a list of numbers, got {value!r}")
    return [_numbers(v, f"{key}[{i}]") if isinstance(v, list) else _number(v, f"{key}[{i}]") for i, v in enumerate(value)]


def _string(value: Any, key: str, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(value, str):
        raise InputError(key, f"expected a string, got {value!r}")
    if choices and value not in choices:
        raise InputError(key, f"unknown value {value!r}", f"choose one of {list(choices)}")
    return value


def _uncertainty(data: dict | None) -> Uncertainty:
    if data is None:
        return Uncertainty.none()
    t = _table(data, "system.uncertainty", _UNCERTAINTY, {"kind"})
    kind = _string(t["kind"], "system.uncertainty.kind", ("none", "box", "ball", "vector"))
    needed = {"none": None, "box": "bounds", "ball": "radius", "vector": "vector"}[kind]
    extra = sorted(set(t) - {"kind", needed})
    if extra:
        raise InputError(f"system.uncertainty.{extra[0]}", f"not used by kind = '{kind}'", f"kind '{kind}' takes {needed or 'no other key'}")
    if needed and needed not in t:
        raise InputError(f"system.uncertainty.{needed}", f"required for kind = '{kind}'")
    if kind == "none":
        return Uncertainty.none()
    if kind == "box":
        return Uncertainty.box(_numbers(t["bounds"], "system.uncertainty.bounds"))
    if kind == "ball":
        return Uncertainty.ball(_number(t["radius"], "system.uncertainty.radius"))
    return Uncertainty.vector(_numbers(t["vector"], "system.uncertainty.vector"))


def _controller(data: Any, i: int, J: Any) -> Controller:
    key = f"controllers[{i}]"
    if not isinstance(data, dict):
        raise InputError(key, "expected a table ([[controllers]])")
    ctype = _string(data.get("type", "euler_pd"), f"{key}.type", tuple(_CONTROLLER))
    t = _table(data, key, _CONTROLLER[ctype])
    output = _string(t.get("output", "torque"), f"{key}.output", ("torque", "acceleration"))
    if ctype == "euler_pd":
        if "preset" in t:
            if "kp" in t or "kd" in t:
                raise InputError(f"{key}.preset", "give either a preset or kp/kd, not both")
            preset = _string(t["preset"], f"{key}.preset")
            reading = _string(t.get("reading", "printed"), f"{key}.reading", ("printed", "reordered"))
            return paper_controller(preset, reading=reading, output=output, name=_string(t.get("name", preset), f"{key}.name"))
        if "kp" not in t or "kd" not in t:
            raise InputError(f"{key}.kp", "an euler_pd controller needs preset = 'K1'/'K2' or both kp and kd")
        if "reading" in t:
            raise InputError(f"{key}.reading", "only used with a preset")
        return EulerPD(_numbers(t["kp"], f"{key}.kp"), _numbers(t["kd"], f"{key}.kd"), output=output, name=_string(t.get("name", f"euler_pd_{i}"), f"{key}.name"))
    if "kR" not in t or "kW" not in t:
        raise InputError(f"{key}.kR", "a geometric_pd controller needs kR and kW")
    Jc = _numbers(t["J"], f"{key}.J") if "J" in t else J
    return GeometricPD(_numbers(t["kR"], f"{key}.kR"), _numbers(t["kW"], f"{key}.kW"), J=Jc if output == "torque" else None, output=output,
                       name=_string(t.get("name", f"geometric_pd_{i}"), f"{key}.name"))


def _settings(data: dict | None) -> EnvelopeSettings:
    t = _table(data or {}, "algorithm", _ALGORITHM)
    kw: dict[str, Any] = {}
    if "name" in t:
        kw["algorithm"] = _string(t["name"], "algorithm.name", ("direct", "paper"))
    if "backend" in t:
        kw["backend"] = _string(t["backend"], "algorithm.backend", BACKENDS)
    for k in ("slices", "max_boxes"):
        if k in t:
            if isinstance(t[k], bool) or not isinstance(t[k], int):
                raise InputError(f"algorithm.{k}", f"expected an integer, got {t[k]!r}")
            kw[k] = t[k]
    for k in ("delta", "v_max", "box_width", "theta_max"):
        if k in t:
            kw[k] = _number(t[k], f"algorithm.{k}")
    if "theta_max_deg" in t:
        if "theta_max" in t:
            raise InputError("algorithm.theta_max_deg", "give theta_max (rad) or theta_max_deg, not both")
        kw["theta_max"] = math.radians(_number(t["theta_max_deg"], "algorithm.theta_max_deg"))
    if "grid" in t:
        g = t["grid"]
        if not (isinstance(g, list) and len(g) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in g)):
            raise InputError("algorithm.grid", f"expected [theta_pieces, omega_pieces] (integers), got {g!r}")
        kw["grid"] = tuple(g)
    return EnvelopeSettings(**kw)


def _integer(value: Any, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InputError(key, f"expected an integer, got {value!r}")
    return value


def _initial_state(data: Any, i: int) -> InitialState:
    key = f"simulation.initial[{i}]"
    t = _table(data, key, _INITIAL, {"axis", "omega"})
    if ("theta" in t) == ("theta_deg" in t):
        raise InputError(f"{key}.theta", "give exactly one of theta (rad) or theta_deg")
    theta = _number(t["theta"], f"{key}.theta") if "theta" in t else math.radians(_number(t["theta_deg"], f"{key}.theta_deg"))
    try:
        return InitialState(theta, tuple(_numbers(t["axis"], f"{key}.axis")), tuple(_numbers(t["omega"], f"{key}.omega")))
    except InputError as err:
        raise InputError(err.field.replace("simulation.initial", key), err.problem, err.fix) from None


def _simulation(data: dict | None) -> SimulationSettings:
    t = _table(data or {}, "simulation", _SIMULATION)
    kw: dict[str, Any] = {}
    for k in ("duration", "dt", "hold", "band"):
        if k in t:
            kw[k] = _number(t[k], f"simulation.{k}")
    for k in ("seed", "monte_carlo", "keep"):
        if k in t:
            kw[k] = _integer(t[k], f"simulation.{k}")
    if "disturbance" in t:
        kw["disturbance"] = _string(t["disturbance"], "simulation.disturbance")
    if "initial" in t:
        if not isinstance(t["initial"], list):
            raise InputError("simulation.initial", "expected a list of tables ([[simulation.initial]])")
        kw["initial"] = tuple(_initial_state(s, i) for i, s in enumerate(t["initial"]))
    return SimulationSettings(**kw)


def _filter(data: dict | None, path: str | None) -> FilterSettings:
    t = _table(data or {}, "filter", _FILTER)
    kw: dict[str, Any] = {}
    if "torque_max" in t:
        kw["torque_max"] = tuple(_numbers(t["torque_max"], "filter.torque_max"))
    if "solver" in t:
        kw["solver"] = _string(t["solver"], "filter.solver")
    if "margin" in t:
        kw["margin"] = _number(t["margin"], "filter.margin")
    if "fallback" in t:
        kw["fallback"] = _string(t["fallback"], "filter.fallback")
    if "skip" in t:
        if not isinstance(t["skip"], bool):
            raise InputError("filter.skip", f"expected true or false, got {t['skip']!r}")
        kw["skip"] = t["skip"]
    if "envelope" in t:
        env = Path(_string(t["envelope"], "filter.envelope"))
        kw["envelope"] = str(env if env.is_absolute() or path is None else Path(path).parent / env)
    return FilterSettings(**kw)


def scenario_from_dict(data: dict, path: str | None = None) -> Scenario:
    """Validate a parsed scenario (the TOML's tables as dicts)."""
    t = _table(data, "scenario", _TOP, {"system", "controllers"})
    sysd = _table(t["system"], "system", _SYSTEM, {"J"})
    J = _numbers(sysd["J"], "system.J")
    system = AttitudeSystem(J, _uncertainty(sysd.get("uncertainty")))
    barriers = _barriers(t)
    barrier = barriers[0]
    ctrls = t["controllers"]
    if not isinstance(ctrls, list) or not ctrls:
        raise InputError("controllers", "expected at least one [[controllers]] table")
    controllers = [_controller(c, i, system.J) for i, c in enumerate(ctrls)]
    names = [c.name for c in controllers]
    if len(set(names)) != len(names):
        raise InputError("controllers", f"controller names must be unique, got {names}", "set name = '...' on each")
    name = _string(t.get("name", Path(path).stem if path else "scenario"), "name")
    if "description" in t:
        _string(t["description"], "description")
    note = _string(t["note"], "note").strip() if "note" in t else None
    if note is not None and (not note or "\n" in note):
        raise InputError("note", "expected one non-empty line of text", "gebc envelope prints it after its table")
    quad = None
    if "quadrotor" in t:
        from .quadrotor import quadrotor_from_dict

        if not isinstance(t["quadrotor"], dict):
            raise InputError("quadrotor", "expected a table ([quadrotor])")
        quad = quadrotor_from_dict(t["quadrotor"])
    filt = _filter(t.get("filter"), path)
    if quad is not None and filt.torque_max is None:  # the attitude filter flies the same actuators
        filt = replace(filt, torque_max=tuple(float(x) for x in quad.params.torque_max))
    return Scenario(name, system, barrier, controllers, _settings(t.get("algorithm")), data, path,
                    _simulation(t.get("simulation")), filt, quad, note, barriers)


def _barriers(t: dict) -> list:
    """[barrier] (the paper's cone) or [[barriers]] (families of gebc.barriers; several: the
    safe set is their intersection)."""
    from .barriers import AttitudeCone, barrier_from_dict, intersection_names

    if ("barrier" in t) == ("barriers" in t):
        raise InputError("barrier", "give exactly one of [barrier] (the paper's cone) or [[barriers]] (any family, several for an intersection)")
    if "barrier" in t:
        b = _table(t["barrier"], "barrier", _BARRIER, {"D", "lambda1", "lambda2"})
        return [Barrier(_number(b["D"], "barrier.D"), _number(b["lambda1"], "barrier.lambda1"), _number(b["lambda2"], "barrier.lambda2"),
                        _string(b.get("cap_mu1", "larger"), "barrier.cap_mu1", ("larger", "smaller", "paper")))]
    items = t["barriers"]
    if not isinstance(items, list) or not items:
        raise InputError("barriers", "expected at least one [[barriers]] table")
    barriers = [barrier_from_dict(b, i) for i, b in enumerate(items)]
    if len(barriers) > 1:  # the theta-sliced paper cone cannot be restricted to the others: use the family
        barriers = [AttitudeCone(b.D, b.lambda1, b.lambda2, b.cap_mu1, name=items[i].get("name", "attitude_cone")) if isinstance(b, Barrier) else b
                    for i, b in enumerate(barriers)]
        intersection_names(barriers)
    return barriers
