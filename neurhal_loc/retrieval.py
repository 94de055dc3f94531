"""Image retrieval with no downloaded weights: VLAD over RootSIFT descriptors, with a k-means codebook
fitted on the references. Global descriptors are cached in an HDF5 file; similarities are computed
in chunks of references so that large maps do not exhaust memory."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import h5py
import numpy as np

from .data.frame import Frame
from .options import setting

DEFAULT_CLUSTERS = 64
MAX_SIDE = 640  # images are described at most this large
CHUNK = 4096  # references scored per chunk


def root_sift(rgb: np.ndarray, max_keypoints: int = 1000) -> np.ndarray:
    """RootSIFT descriptors (N, 128) of an image (L1-normalised, square-rooted SIFT)."""
    h, w = rgb.shape[:2]
    scale = min(1.0, MAX_SIDE / max(h, w))
    if scale < 1.0:
        rgb = cv2.resize(rgb, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    _, desc = cv2.SIFT_create(nfeatures=max_keypoints).detectAndCompute(gray, None)
    if desc is None:
        return np.zeros((0, 128), np.float32)
    desc = desc / np.maximum(desc.sum(1, keepdims=True), 1e-12)
    return np.sqrt(desc).astype(np.float32)


def fit_codebook(descriptors: Sequence[np.ndarray], clusters: int = DEFAULT_CLUSTERS, seed: int = 0,
                 max_samples: int = 100_000) -> np.ndarray:
    """k-means centres (K, 128) of a sample of the references' descriptors."""
    data = np.concatenate([d for d in descriptors if len(d)])
    rng = np.random.default_rng(seed)
    if len(data) > max_samples:
        data = data[rng.choice(len(data), max_samples, replace=False)]
    clusters = min(clusters, len(data))
    cv2.setRNGSeed(seed)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-4)
    _, _, centres = cv2.kmeans(data, clusters, None, criteria, 2, cv2.KMEANS_PP_CENTERS)
    return centres.astype(np.float32)


def vlad(descriptors: np.ndarray, codebook: np.ndarray) -> np.ndarray:
    """VLAD with intra-normalisation, signed square root and a final L2 norm: (K * 128,)."""
    K, D = codebook.shape
    out = np.zeros((K, D), np.float32)
    if len(descriptors):
        d2 = (descriptors**2).sum(1)[:, None] - 2 * descriptors @ codebook.T + (codebook**2).sum(1)[None]
        assign = d2.argmin(1)
        np.add.at(out, assign, descriptors - codebook[assign])
        out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
    out = np.sign(out) * np.sqrt(np.abs(out))
    flat = out.ravel()
    return flat / max(np.linalg.norm(flat), 1e-12)


class GlobalDescriptors:
    """VLAD vectors per image, optionally cached in ``cache`` (HDF5) under the codebook's hash."""

    def __init__(self, cache: str | Path | None, codebook: np.ndarray):
        self.codebook = codebook
        self.key = hashlib.sha1(codebook.tobytes()).hexdigest()[:12]
        self.cache = Path(cache) if cache else None
        self.memory: dict[str, np.ndarray] = {}

    def get(self, frames: Sequence[Frame]) -> np.ndarray:
        out = np.zeros((len(frames), self.codebook.size), np.float32)
        todo = []
        f = h5py.File(self.cache, "a") if self.cache else None
        try:
            group = f.require_group(f"vlad-{self.key}") if f is not None else None
            for i, frame in enumerate(frames):
                if frame.name in self.memory:
                    out[i] = self.memory[frame.name]
                elif group is not None and frame.name in group:
                    out[i] = group[frame.name][()]
                else:
                    todo.append(i)
            for i in todo:
                v = vlad(root_sift(frames[i].load_color()), self.codebook)
                out[i] = v
                if group is not None:
                    if frames[i].name in group:
                        del group[frames[i].name]
                    group.create_dataset(frames[i].name, data=v)
        finally:
            if f is not None:
                f.close()
        for frame, v in zip(frames, out):
            self.memory[frame.name] = v
        return out


def top_k(query_desc: np.ndarray, ref_desc_fn, n_refs: int, k: int, exclude: list[set[int]] | None = None) -> np.ndarray:
    """(Q, k) reference indices by cosine similarity, scoring references CHUNK at a time.

    ``ref_desc_fn(start, stop)`` returns the descriptors of references [start, stop).
    ``exclude[q]`` lists reference indices query q may not retrieve (itself).
    """
    Q = len(query_desc)
    k = min(k, n_refs)
    best_idx = np.zeros((Q, 0), np.int64)
    best_sim = np.zeros((Q, 0), np.float32)
    for start in range(0, n_refs, CHUNK):
        stop = min(n_refs, start + CHUNK)
        sim = query_desc @ ref_desc_fn(start, stop).T
        if exclude is not None:
            for q, ex in enumerate(exclude):
                for j in ex:
                    if start <= j < stop:
                        sim[q, j - start] = -np.inf
        idx = np.concatenate([best_idx, np.arange(start, stop)[None].repeat(Q, 0)], 1)
        allsim = np.concatenate([best_sim, sim], 1)
        keep = np.argsort(-allsim, axis=1, kind="stable")[:, :k]
        best_idx = np.take_along_axis(idx, keep, 1)
        best_sim = np.take_along_axis(allsim, keep, 1)
    return best_idx


@dataclass(frozen=True)
class RetrievalOptions:
    top_k: int = setting(5, "References per query.", low=1)
    clusters: int = setting(DEFAULT_CLUSTERS, "VLAD codebook size (fitted on the references).", low=1)
    cache: Path | None = setting(None, "HDF5 cache of codebook and global descriptors.", kind="path")
    seed: int = setting(0, "Random seed of the codebook.")


def retrieval_pairs(queries: Sequence[Frame], references: Sequence[Frame], k: int = 5, clusters: int = DEFAULT_CLUSTERS,
                    cache: str | Path | None = None, seed: int = 0) -> list[tuple[str, str]]:
    """Top-``k`` references of each query by VLAD similarity (a query never retrieves itself).

    With ``cache``, the codebook and the references' VLADs (one (R, D) dataset read in chunks) are
    kept per reference set, and queries' VLADs per image, so a rerun describes nothing twice.
    """
    refs_key = hashlib.sha1(("\n".join(r.name for r in references) + f"|{clusters}|{seed}").encode()).hexdigest()[:12]
    f = h5py.File(cache, "a") if cache else None
    try:
        if f is not None and f"refs-{refs_key}" in f:
            codebook = f[f"codebook-{refs_key}"][()]
        else:
            ref_local = [root_sift(r.load_color()) for r in references]
            codebook = fit_codebook(ref_local, clusters, seed)
            ref_vlad = np.stack([vlad(d, codebook) for d in ref_local])
            if f is not None:
                f.create_dataset(f"codebook-{refs_key}", data=codebook)
                f.create_dataset(f"refs-{refs_key}", data=ref_vlad, chunks=(min(len(ref_vlad), 256), ref_vlad.shape[1]))
        ref_source = f[f"refs-{refs_key}"] if f is not None else ref_vlad
        descriptors = GlobalDescriptors(None, codebook)
        index = {r.name: i for i, r in enumerate(references)}
        q_desc = np.stack([ref_source[index[q.name]] if q.name in index else descriptors.get([q])[0] for q in queries])
        exclude = [{index[q.name]} if q.name in index else set() for q in queries]
        top = top_k(q_desc, lambda a, b: np.asarray(ref_source[a:b]), len(references), k, exclude)
    finally:
        if f is not None:
            f.close()
    return [(q.name, references[j].name) for q, row in zip(queries, top) for j in row]


def recall_of_best_overlap(retrieved: dict[str, list[str]], overlaps: np.ndarray, queries: Sequence[str],
                           references: Sequence[str]) -> dict[int, float]:
    """Share of queries whose highest-overlap reference (not themselves) is in their top-k, for each k."""
    index = {n: j for j, n in enumerate(references)}
    hits: dict[int, list[bool]] = {}
    for i, q in enumerate(queries):
        row = overlaps[i].copy()
        if q in index:
            row[index[q]] = -1
        best = references[int(np.argmax(row))]
        got = retrieved.get(q, [])
        for k in range(1, len(got) + 1):
            hits.setdefault(k, []).append(best in got[:k])
    return {k: float(np.mean(v)) for k, v in hits.items()}
