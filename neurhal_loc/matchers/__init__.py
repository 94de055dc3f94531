"""Local-feature matchers that run on the same pairs as NeurHal, by name.

A matcher is one file here with one class behind the ``Matcher`` protocol (matchers/base.py), and one line in
``MATCHERS``: its name and where the class lives, imported only when the matcher is built, so that a matcher's
extra is needed only where it runs. ``register_matcher`` adds one from outside the package (the README's
"Extending" section)."""

from __future__ import annotations

from dataclasses import dataclass

from ..registry import lookup
from .base import LocalFeatures, Matcher

MATCHERS: dict[str, str | type] = {
    "sift": "neurhal_loc.matchers.sift:SiftMatcher",
    "xfeat": "neurhal_loc.matchers.xfeat:XFeatMatcher",
    "disk-lightglue": "neurhal_loc.matchers.disk_lightglue:DiskLightGlueMatcher",
}
LOCAL_MATCHERS = tuple(MATCHERS)  # the shipped ones, as the CLI offers them


def register_matcher(name: str, matcher: str | type) -> None:
    """Adds a matcher by name: its class, or "module:Class" to import when it is first built."""
    MATCHERS[name] = matcher


def matcher_class(name: str) -> type:
    """The class registered as ``name``; a UsageError naming the known ones for an unknown name."""
    return lookup(MATCHERS, name, "matcher")


@dataclass(frozen=True)
class MatcherSpec:
    """A matcher by name: picklable, so each worker process builds its own (OpenCV and torch
    objects do not travel between processes)."""

    name: str
    max_keypoints: int = 2048

    def check_installed(self) -> None:
        """A UsageError naming the install step when this matcher's extra is missing, before any pair runs."""
        check = getattr(matcher_class(self.name), "check_installed", None)
        if check is not None:
            check()

    def build(self) -> Matcher:
        return matcher_class(self.name)(self.max_keypoints)


__all__ = ["LOCAL_MATCHERS", "MATCHERS", "LocalFeatures", "Matcher", "MatcherSpec", "matcher_class", "register_matcher"]
