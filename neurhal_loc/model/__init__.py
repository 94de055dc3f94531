"""NeurHal's networks by name.

``ARCHITECTURES`` maps a name to its class (a ``MapNetwork``, model/network.py) with one small frozen conf of its
own (``Class.Conf``): a checkpoint stores the name and the conf, and is built from them (``network_from_stored``).
Checkpoints from before the registry stored one config for every network; they load when they use none of the
options that left it (the commit that still loads those is named when one is refused)."""

from __future__ import annotations

import dataclasses
from functools import lru_cache
from pathlib import Path

from typing import TYPE_CHECKING

from ..errors import DatasetError
from ..registry import lookup

if TYPE_CHECKING:
    from .network import MapNetwork

ARCHITECTURES: dict[str, str | type] = {
    "paper": "neurhal_loc.model.paper:PaperNeurHal",  # the paper's network: Inception trunk, gated attention
    "xfeat-lighterglue": "neurhal_loc.model.xfeat_lighterglue:XFeatLighterGlue",  # the shipped network
}
# The last commit whose single network config held the options that lost (docs/model-history.md): it loads a
# checkpoint built with any of them.
LAST_COMMIT_WITH_EVERY_OPTION = "4a1f4b7"
SHIPPED = Path(__file__).resolve().parents[1] / "weights" / "neurhal-cpu.pt"


def architecture_class(name: str) -> type:
    """The network class registered as ``name``; a UsageError naming the known ones for an unknown name."""
    return lookup(ARCHITECTURES, name, "architecture")


def build_conf(architecture: str, values: dict, where: str | Path) -> object:
    """The architecture's conf from stored or configured ``values``; a DatasetError naming ``where`` for a key it
    lacks or a value it refuses."""
    conf_class = architecture_class(architecture).Conf
    names = {f.name for f in dataclasses.fields(conf_class)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise DatasetError(where, f"architecture {architecture!r} has no option {', '.join(unknown)}; its options: "
                           f"{', '.join(sorted(names))}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    conf = conf_class(**values)
    if conf.problem():
        raise DatasetError(where, f"model ({architecture}): {conf.problem()}")
    return conf


def network_from_stored(architecture: str | None, stored: dict, where: str | Path) -> "MapNetwork":
    """The network a checkpoint describes (its "architecture" and "model_config"), untrained; a checkpoint from
    before the registry (no architecture) through ``legacy_conf``."""
    if architecture is None:
        architecture, values = legacy_conf(stored, where)
    else:
        values = stored
    cls = architecture_class(architecture)
    return cls(build_conf(architecture, values, where))


def legacy_conf(stored: dict, where: str | Path) -> tuple[str, dict]:
    """(architecture, its conf's values) of a checkpoint from before the registry, whose one config held every
    network's options: its "head" names the architecture; an option the architecture lacks is dropped where
    it is another architecture's or is as the shipped file (which predates the registry and used none of the
    options that left) has it, else the checkpoint is refused, naming the commit that loads it."""
    stored = dict(stored)
    architecture = "xfeat-lighterglue" if stored.pop("head", "attention") == "lighterglue" else "paper"
    own = {f.name for f in dataclasses.fields(architecture_class(architecture).Conf)}
    others = {f.name for name in ARCHITECTURES if name != architecture
              for f in dataclasses.fields(architecture_class(name).Conf)} - own
    reference = _shipped_legacy_config()
    for key in sorted(set(stored) - own):
        value = stored.pop(key)
        if key in others and key != "trunk" or _same(value, reference.get(key, object())):
            continue
        raise DatasetError(where, f"its network was built with {key} = {value!r}, an option this version no longer "
                           f"has; commit {LAST_COMMIT_WITH_EVERY_OPTION} loads it (git checkout {LAST_COMMIT_WITH_EVERY_OPTION})")
    return architecture, stored


def _same(a: object, b: object) -> bool:
    return (tuple(a) if isinstance(a, list) else a) == (tuple(b) if isinstance(b, list) else b)


@lru_cache(maxsize=1)
def _shipped_legacy_config() -> dict:
    import torch

    return dict(torch.load(SHIPPED, map_location="cpu", weights_only=True)["model_config"])
