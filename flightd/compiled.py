"""The choice between an optional compiled extension and its pure Python reference. Runs where
the object that uses one is built (any thread); no I/O but reading the environment."""

from __future__ import annotations

import importlib
import os
from types import ModuleType


def optional_extension(module: str, api: int) -> ModuleType | None:
    """The compiled extension ``module`` (a dotted name) where it is built and says it has
    interface ``api`` (its ``API`` attribute), else None: not built (no C compiler at install)
    or built from another source (a stale build), and the caller's Python form runs."""
    try:
        ext = importlib.import_module(module)
    except ImportError:
        return None
    return ext if getattr(ext, "API", None) == api else None


def use_compiled(choice: str, built: bool, *, name: str, what: str, pure_env: str) -> bool:
    """Whether to run the compiled form: ``choice`` ``"auto"`` (the compiled one where it is
    ``built``, unless the environment variable ``pure_env`` is ``"1"``), ``"c"`` (the compiled
    one; ValueError where it is not built) or ``"python"``. ``name``: the argument's name and
    ``what``: the extension, both for the errors."""
    if choice not in ("auto", "c", "python"):
        raise ValueError(f"{name} must be 'auto', 'c' or 'python' (got {choice!r})")
    if choice == "c" and not built:
        raise ValueError(f"the compiled {what} is not built in this install")
    if choice == "auto":
        return built and os.environ.get(pure_env, "") != "1"
    return choice == "c"
