"""``XLA_FLAGS`` in one place: add flags to the environment variable without dropping the ones
already there (a caller's, a parent process's, a test's), before jax initializes its backend.

    add_xla_flags("--xla_cpu_multi_thread_eigen=false")   # os.environ["XLA_FLAGS"] grows by one

A flag whose name the variable already sets is left as the variable has it, so an explicit
setting from outside always wins.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping


def _name(flag: str) -> str:
    return flag.lstrip("-").split("=", 1)[0]


def merged_xla_flags(current: str | None, *flags: str) -> str:
    """``current`` (a space-separated ``XLA_FLAGS`` value, or None) plus each of ``flags`` whose
    name it does not set yet."""
    for f in flags:
        if not f.startswith("--"):  # XLA stops reading XLA_FLAGS at a word without "--": the rest is lost
            raise ValueError(f"XLA flag {f!r} must start with '--'")
    have = (current or "").split()
    names = {_name(f) for f in have}
    return " ".join(have + [f for f in flags if _name(f) not in names])


def add_xla_flags(*flags: str, environ: MutableMapping[str, str] = os.environ) -> str:
    """Merge ``flags`` into ``environ["XLA_FLAGS"]`` (`merged_xla_flags`); returns the new value."""
    environ["XLA_FLAGS"] = merged_xla_flags(environ.get("XLA_FLAGS"), *flags)
    return environ["XLA_FLAGS"]
