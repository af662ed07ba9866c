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
from typing import Any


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


sympy: Any = DeferredModule("sympy")
