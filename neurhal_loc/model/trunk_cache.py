"""Each image's trunk features, computed once and kept across the pairs that share the image.

Why: with retrieval pairs a query meets several references and a reference several queries, and the trunk
(XFeat's CNN, at the network size and at the rotation search's size with the query's four quarter turns) is
about a tenth of a pair at 640x480. Every image goes through the trunk alone (a batch of one), so its features
are the same whichever pairs it comes in and in whatever order: in float32 a batch shifts them by about 1e-6.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import TYPE_CHECKING, Callable, Hashable

if TYPE_CHECKING:  # match imports this before torch is needed
    import torch

# Images' features kept: at 640x480 an entry is 1.2 MB (64 x 60 x 80 float32), at the search's 384x288 0.4 MB.
TRUNK_CACHE_ENTRIES = 64


class TrunkCache:
    """The most recently used images' trunk features, by a key that names the image, its size, its quarter
    turns and its precision."""

    def __init__(self, entries: int = TRUNK_CACHE_ENTRIES):
        self.entries = entries
        self.features: OrderedDict[Hashable, torch.Tensor] = OrderedDict()
        self.hits = self.misses = 0

    def get(self, key: Hashable, compute: Callable[[], torch.Tensor]) -> torch.Tensor:
        """The features stored under ``key``, else ``compute()``'s, stored."""
        if key in self.features:
            self.features.move_to_end(key)
            self.hits += 1
            return self.features[key]
        self.misses += 1
        value = self.features[key] = compute()
        if len(self.features) > self.entries:
            self.features.popitem(last=False)  # recomputed if needed again: the trunk is deterministic
        return value
