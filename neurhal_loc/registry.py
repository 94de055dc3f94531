"""Registries of named parts (matchers/, estimators/): a name maps to a class, or to "module:Class", imported
only when it is first used, so that a part's extra is needed only where it runs."""

from __future__ import annotations

import importlib

from .errors import UsageError


def lookup(registry: dict[str, str | type], name: str, kind: str) -> type:
    """The class registered as ``name``; a UsageError naming the known ones for an unknown name."""
    if name not in registry:
        raise UsageError(f"unknown {kind} {name!r}; known: {', '.join(registry)}")
    target = registry[name]
    if isinstance(target, str):
        module, _, attribute = target.partition(":")
        target = getattr(importlib.import_module(module), attribute)
    return target
