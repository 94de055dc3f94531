"""Pose estimators of the localize stage, by name.

An estimator is one file here with one class behind ``Estimator`` (estimators/base.py): what it needs (maps,
matches) checked before any data is read, and ``estimate`` turning one query's inputs into a pose and its
record. It is one line in ``ESTIMATORS``: its name and where its class lives. ``register_estimator`` adds one
from outside the package (the README's "Extending" section)."""

from __future__ import annotations

from ..registry import lookup
from .base import Estimator, QueryInputs

ESTIMATORS: dict[str, str | type] = {
    "nre": "neurhal_loc.estimators.nre:NeuralReprojectionEstimator",
    "auto": "neurhal_loc.estimators.auto:AutoEstimator",
    "lo-ransac": "neurhal_loc.estimators.lo_ransac:RansacEstimator",
    "identity": "neurhal_loc.estimators.identity:IdentityEstimator",
}
SHIPPED_ESTIMATORS = tuple(ESTIMATORS)  # as the CLI offers them


def register_estimator(name: str, estimator: str | type) -> None:
    """Adds an estimator by name: its class, or "module:Class" to import when it is first used."""
    ESTIMATORS[name] = estimator


def estimator_class(name: str) -> type[Estimator]:
    """The class registered as ``name``; a UsageError naming the known ones for an unknown name."""
    return lookup(ESTIMATORS, name, "estimator")


__all__ = ["ESTIMATORS", "SHIPPED_ESTIMATORS", "Estimator", "QueryInputs", "estimator_class", "register_estimator"]
