"""A disk cache of compiled conditions: what the prover derives from a symbolic condition
(its quadratic form in Omega, common-subexpression-eliminated programs) costs 0.3-2 s of SymPy per
condition and is the same every time the same condition is proven.

Keys are SHA-256 hashes of the condition's full symbolic expression (``srepr``) together with the
source of the modules that turn an expression into programs (``prover.py``, ``evaluators.py``):
any change to the scenario, to the one symbolic definition or to the compiler gives a new key, so
a stale entry is never used (safe invalidation by construction). An unreadable entry is
recompiled. Location: ``$GEBC_CACHE_DIR``, else ``$XDG_CACHE_HOME/gebc`` or ``~/.cache/gebc``;
``GEBC_CACHE=0`` turns it off. Entries are pickles written by this user's own gebc (load only
caches you trust, as with any pickle).
"""

from __future__ import annotations

import hashlib
import os
import pickle
from pathlib import Path
from typing import Any, Callable

_SOURCES = ("prover.py", "evaluators.py")
_source_digest: str | None = None


def directory() -> Path | None:
    """The cache directory, or None when caching is off."""
    if os.environ.get("GEBC_CACHE", "1") == "0":
        return None
    root = os.environ.get("GEBC_CACHE_DIR") or os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "gebc")
    return Path(root) / "compiled"


def key(*parts: str) -> str:
    """Hash of ``parts`` and of the compiler's own source."""
    global _source_digest
    if _source_digest is None:
        h = hashlib.sha256()
        for name in _SOURCES:
            h.update((Path(__file__).parent / name).read_bytes())
        _source_digest = h.hexdigest()
    h = hashlib.sha256(_source_digest.encode())
    for p in parts:
        h.update(b"\0" + p.encode())
    return h.hexdigest()


def cached(key_: str, build: Callable[[], Any]) -> Any:
    """The object stored under ``key_``, or ``build()`` stored there (best effort: a read-only or
    full disk only costs the recompilation)."""
    folder = directory()
    if folder is None:
        return build()
    path = folder / f"{key_}.pickle"
    try:
        with open(path, "rb") as f:
            return pickle.load(f)
    except Exception:  # missing, truncated or from another Python: rebuild
        pass
    value = build()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            pickle.dump(value, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, path)
    except OSError:
        pass
    return value
