"""Deferred imports: a module object that imports the real module on first attribute access.

SymPy takes 0.35-0.45 s to import, more than a cached quick query takes to prove. The modules a
proof runs through (model, controllers, conditions, evaluators, prover, safety filter) refer to
it as ``sp`` from here, so a command whose compiled conditions come from the disk cache
(:mod:`gebc.cache`) -- ``gebc verify`` on a scenario it has seen -- never imports it, and every
other use imports it at its first ``sp.`` exactly as an ``import sympy as sp`` would.
"""

from __future__ import annotations

import importlib
import types
from typing import Any, Callable, Collection, Mapping


class DeferredModule(types.ModuleType):
    """Stands for the module ``name``; its first attribute access imports it (the import lock
    makes that thread-safe) and copies its namespace in, so later accesses cost nothing extra."""

    def __getattr__(self, attribute: str) -> Any:
        module = importlib.import_module(self.__name__)
        self.__dict__.update((k, v) for k, v in vars(module).items() if k not in ("__name__", "__spec__", "__loader__"))
        return getattr(module, attribute)

    def __reduce__(self) -> tuple:  # a pickled function that refers to it (cloudpickle) gets a deferred module again
        return DeferredModule, (self.__name__,)

    def __repr__(self) -> str:
        return f"<deferred module {self.__name__!r}>"


def deferred_attributes(module: str, names: Collection[str], table: Callable[[], Mapping[str, Any]]) -> Callable[[str], Any]:
    """A module ``__getattr__`` (PEP 562) serving ``names`` from ``table()``, built at the first
    such access (module-level SymPy symbols that importing the module must not create); any other
    name raises AttributeError without building it."""

    def __getattr__(name: str) -> Any:
        if name in names:
            return table()[name]
        raise AttributeError(f"module {module!r} has no attribute {name!r}")

    return __getattr__


sympy: Any = DeferredModule("sympy")
