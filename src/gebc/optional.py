"""Optional dependencies: a missing one is ONE clear error naming what to install.

gebc's core needs numpy, scipy, sympy, mpmath, matplotlib, typer, tqdm and the QP solvers. The
independent checkers and backends, and Dask, are extras (``pyproject.toml``)::

    pip install 'gebc[backends]'      # python-flint (check-certificate), codac, z3, cvc5
    pip install 'gebc[distributed]'   # dask.distributed (--scheduler)

dReal is in no extra: its PyPI package needs the system IBEX library.

:func:`require` raises :class:`MissingDependency` (an :class:`~gebc.errors.InputError`, so the
command line prints it as one line and exits 2, and an ``ImportError``, so Python callers can
catch it as one). Availability is decided with :func:`importlib.util.find_spec`, which never
imports the module (importing codac switches the process's float rounding mode).
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass

from .errors import InputError

BACKENDS_EXTRA = "pip install 'gebc[backends]'"
DISTRIBUTED_EXTRA = "pip install 'gebc[distributed]'"


@dataclass(frozen=True)
class Dependency:
    modules: tuple[str, ...]   # every one of them must be importable
    package: str               # what pip installs
    purpose: str               # what needs it, for the message
    install: str               # the command that installs it


DEPENDENCIES: dict[str, Dependency] = {
    "flint": Dependency(("flint",), "python-flint", "re-checking a certificate (gebc check-certificate)", BACKENDS_EXTRA),
    "codac": Dependency(("codac",), "codac", "the codac backend", BACKENDS_EXTRA),
    "z3": Dependency(("z3",), "z3-solver", "the z3 backend", BACKENDS_EXTRA),
    "dreal": Dependency(("dreal",), "dreal", "the dReal backend",
                        "pip install dreal; it needs the system IBEX library and is in no gebc extra"),
    "dask": Dependency(("dask", "distributed"), "dask[distributed]", "running slices on a Dask cluster (--scheduler)", DISTRIBUTED_EXTRA),
}


class MissingDependency(InputError, ImportError):
    """An optional dependency is not installed; the message says what to install."""


def _found(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a parent package missing, or a module without a spec
        return False


def available(name: str) -> bool:
    """Whether the optional dependency ``name`` (a key of :data:`DEPENDENCIES`) can be imported,
    decided without importing it."""
    return all(_found(m) for m in DEPENDENCIES[name].modules)


def missing(name: str, field: str = "dependency") -> MissingDependency:
    """The error for the optional dependency ``name`` not being installed."""
    dep = DEPENDENCIES[name]
    return MissingDependency(field, f"{dep.purpose} needs {dep.package}, which is not installed", dep.install)


def require(name: str, field: str = "dependency") -> None:
    """Raise :func:`missing` unless the optional dependency ``name`` is available."""
    if not available(name):
        raise missing(name, field)
