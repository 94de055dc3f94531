"""One pair through a local-feature matcher, in a worker: features described once per image (cached)
and sent to the writer once; picklable as a MatcherSpec, so Ray workers build their own matcher."""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from ..data.dataset import Dataset, check_pair_names
from ..geometry import Size, pixel_to_network
from . import MatcherSpec

# Features of this many images stay in a worker's memory (2,048 keypoints with 128-d descriptors are
# about 1 MB an image), so that pairs sharing an image describe it once.
FEATURE_CACHE_IMAGES = 512


@dataclass
class PairMatches:
    matches0: np.ndarray
    scores0: np.ndarray
    # (keypoints in the frame's own pixels, scores, descriptors, image size) the first time this
    # worker describes the image, else None (the writer has it already)
    query: tuple | None
    reference: tuple | None


class LocalMatchWorker:
    """Describes and matches one pair with a local-feature matcher; caches each image's features."""

    def __init__(self, references: Dataset, queries: Dataset, matcher, resize: Size | None):
        self.references, self.queries, self.resize = references, queries, resize
        self.spec = matcher if isinstance(matcher, MatcherSpec) else None
        self.matcher = None if self.spec else matcher
        self.cache: OrderedDict = OrderedDict()  # the most recently used images' features
        self.sent: set[str] = set()  # images whose features this worker has returned to the writer

    def factory(self) -> "LocalMatchWorker":
        return self

    def __getstate__(self) -> dict:
        if self.spec is None:
            raise TypeError("a ready matcher cannot be sent to other processes: give a MatcherSpec")
        return {**self.__dict__, "matcher": None}

    def describe(self, name: str, frame):
        """The features the matcher saw (cached) and what features.h5 stores of them (frame pixels)."""
        if self.matcher is None:
            self.matcher = self.spec.build()
        if name in self.cache:
            self.cache.move_to_end(name)
        else:
            self.cache[name] = self.matcher.extract(frame.load_color(self.resize))
            if len(self.cache) > FEATURE_CACHE_IMAGES:
                self.cache.popitem(last=False)  # extraction is deterministic: recomputed if needed again
        feats = self.cache[name]
        kps = feats.keypoints
        if self.resize:
            back = np.linalg.inv(pixel_to_network(frame.image_size, self.resize))
            kps = kps @ back[:2, :2].T + back[:2, 2]
        return feats, (kps, feats.scores, feats.descriptors, frame.image_size)

    def __call__(self, pair: tuple[str, str]) -> PairMatches:
        q, r = pair
        check_pair_names(self.references, self.queries, q, r)
        fq, stored_q = self.describe(q, self.queries[q])
        fr, stored_r = self.describe(r, self.references[r])
        matches0, scores0 = self.matcher.match(fq, fr)  # built by describe
        result = PairMatches(matches0, scores0, None if q in self.sent else stored_q, None if r in self.sent else stored_r)
        self.sent.update((q, r))  # only once returned: a pair that failed half-way sent nothing
        return result
