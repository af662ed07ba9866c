"""Errors gebc raises for bad input: each names the offending field and says how to fix it."""

from __future__ import annotations


class GebcError(Exception):
    """Base class of gebc's own errors."""


class InputError(GebcError, ValueError):
    """A model, region or configuration value is invalid.

    ``field`` names the offending input (``"barrier.D"``, ``"system.J"``, ...) so callers such as
    the TOML loader can point at the key in the file.
    """

    def __init__(self, field: str, problem: str, fix: str = ""):
        self.field, self.problem, self.fix = field, problem, fix
        text = f"{field}: {problem}"
        if fix:
            text += f" ({fix})"
        super().__init__(text)
