"""The Neural Reprojection Error (NRE) pose estimator over correspondence maps.

From the NeurHal paper's appendix and the public NRE estimator's algorithm
(docs/reference-nre-and-formats.md), written anew here:

1. Initialisation: P3P inside an MSAC-style loop on the most peaked keypoints (top 20% by their
   lowest NLL), three per sample drawn with weights from the maps' negative entropy, 2D points at
   the maps' argmax, 3D points lifted from the reference depth. Every P3P solution is scored by
   the sum of truncated NRE over those keypoints (bilinear after the log; behind the camera or
   outside the plane costs ln|Omega|). There is no inlier threshold: the truncation is the
   robustness. The lowest cost wins.
2. Refinement: coarse graduated non-convexity over all keypoints. A keypoint's cost at its
   projection u is -sum_q N(q; u, sigma^2 I) (ln|Omega| - NRE(q)) over its non-truncated cells q,
   sigma (in map cells) annealed from 2.0 to 0.6; Levenberg-Marquardt-damped IRLS steps on SE(3)
   (R <- Exp(w) R, t <- t + v) with analytic Jacobians.

Everything works in map-cell coordinates: each keypoint projects with K' = K_C K_query.
Several references (one world frame) simply contribute their keypoints to one problem.

Local-feature matches may join the maps (pose/match_terms.py: a match is a narrow Gaussian map mixed
with a uniform floor, in the same nats): P3P samples are drawn from the matches too (their share of
the samples is their share of the candidates, so many matches come first), every hypothesis and the
final pose are scored over both, and the refinement sums both costs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import NamedTuple, Sequence

import cv2
import numpy as np

from ..geometry import make_pose
from .correspondences import world_points
from .match_terms import MatchTerms, match_nll, reward_moments

SIGMAS = (2.0, 1.0, 0.9, 0.8, 0.7, 0.6)  # the public estimator's schedule from 2.0 to 0.6
DEFAULT_P3P_ITERATIONS = 5000  # P3P-MSAC samples of the initialisation
DEFAULT_TOP_FRACTION = 0.2  # the share of keypoints, by peak, that P3P samples from
LAMBDA_MIN, LAMBDA_MAX, ETA = 1e-8, 1e7, 0.1
# A keypoint supports a pose when its NRE there is this far below ln|Omega| (e^3 = 20 times the
# uniform likelihood). At 1 nat, diffuse maps of wrong poses supported them as much as sharp maps of
# right ones; 3 nats separates right from wrong poses best (AUC 0.93 synthetic, 0.98 HoloLens).
SUPPORT_NATS = 3.0
# P3P-MSAC scores its hypotheses on at most this many matches (a fixed random sample): on 600 matches
# beside 1,200 maps it took the fused estimator from 1.8x to 1.2x the time of the maps alone
# (benchmarks/bench_fused.py).
MAX_SCORED_MATCHES = 150
# P3P-MSAC screens its hypotheses on the SCREEN_KEYPOINTS most peaked maps and scores the SCREEN_FINALISTS best of
# them on all its top keypoints: at 640x480 the top fifth is 740 keypoints, and scoring 15,000 hypotheses on all
# of them took 0.8 s of the initialisation's 1.1 s.
SCREEN_KEYPOINTS = 150
SCREEN_FINALISTS = 200
# A confident keypoint of a pose: its map peaks at this NLL or lower (a peak of probability e^-1 = 0.37 or
# more) and its NRE at the pose is at most CONFIDENT_FIT_NATS (the pose lands on that peak). Support as a
# share of all keypoints fails low-overlap queries, whose few visible keypoints are all a right pose has;
# confident keypoints that agree with the pose tell right from wrong poses there (model card, "Confident
# support"): on the re-checked HoloLens and TUM pairs, no wrong pose of 23 had more than 2 of them.
CONFIDENT_PEAK_NATS = 1.0
CONFIDENT_FIT_NATS = 2.0
# The confident share of a pose: of the peaked keypoints (CONFIDENT_PEAK_NATS), the share whose NRE at the pose
# is at most SHARE_FIT_NATS. A count of confident keypoints grows with the keypoints and the plane (at 640x480,
# 0 for 10 of 140 right TUM poses); a share does not. 3 nats, not 2: chosen on the HoloLens validation half
# at 544x360, where the share at 3 kept 82 of 83 right poses and failed all 8 wrong ones (model card).
SHARE_FIT_NATS = 3.0
# The maps' NLL beside the matches': with the stage 9 maps and XFeat's matches (no thresholds), 0.03 and 0.1
# tie on the HoloLens validation half (90.1 / 89.0% at (1.5 m, 20 deg) / (0.25 m, 5 deg); 0.3: 91.2 / 86.8),
# and on TUM 0.1 gives 92.8 / 89.2% against 0.03's 88.5 / 85.6 (0.3: 94.2 / 89.9): sharper maps than the
# stage 6 ones that chose 0.03 (docs/fused-estimator.md) carry more weight.
DEFAULT_MAP_WEIGHT = 0.1
# The weight of keypoints whose maps are not peaked (NREEstimator.hallucination_weight): 1 (all alike) unless the
# weights carry a calibrated value (localize_defaults), as the shipped file does (0.1).
DEFAULT_HALLUCINATION_WEIGHT = 1.0
# The refinement reads the cells within WINDOW_SIGMAS sigmas (+ WINDOW_SLACK cells) of their keypoint's
# projection (CellWindow): at 640x480, 3,800 keypoints keep 330,000-760,000 cells,
# most of them far from where the pose puts their keypoint.
WINDOW_SIGMAS = 6.0
WINDOW_SLACK = 4.0


@dataclass
class Correspondences:
    """Everything the estimator needs, flattened over the keypoints of all references of one query. The maps are
    kept as their stored cells only: at 640x480 a dense (N, H, W) copy is 290 MB a reference."""

    points3d: np.ndarray  # (N, 3) world
    Kp: np.ndarray  # (N, 4) fx, fy, cx, cy of K' = K_C K_query per keypoint (map cells)
    plane_size: tuple[int, int]  # (W, H) cells
    log_omega: float
    cell_kp: np.ndarray  # (M,) keypoint of each non-truncated cell, ascending
    cell_xy: np.ndarray  # (M, 2) its position (x, y) in cells
    cell_w: np.ndarray  # (M,) ln|Omega| - NLL > 0
    matches: MatchTerms | None = None  # local-feature matches on the same plane, or none

    @property
    def match_count(self) -> int:
        return 0 if self.matches is None else len(self.matches)

    @cached_property
    def _cell_keys(self) -> tuple[np.ndarray, np.ndarray]:
        """(sorted keypoint * H * W + flat cell of every cell, its NLL in float32): what lookups search."""
        W, H = self.plane_size
        keys = self.cell_kp.astype(np.int64) * (W * H) + (self.cell_xy[:, 1] * W + self.cell_xy[:, 0]).astype(np.int64)
        order = np.argsort(keys, kind="stable")
        # the NLL back in float32, as the store's: exact, the float64 difference is far inside float32's rounding
        return keys[order], (self.log_omega - self.cell_w[order]).astype(np.float32)

    def nll_at(self, keypoints: np.ndarray, flat_cells: np.ndarray) -> np.ndarray:
        """float32 NLL of keypoints' maps at flat plane cells (same shapes): ln|Omega| where no cell is stored."""
        W, H = self.plane_size
        keys, nll = self._cell_keys
        query = keypoints.astype(np.int64) * (W * H) + flat_cells
        if not len(keys):
            return np.full(query.shape, self.log_omega, np.float32)
        at = np.minimum(np.searchsorted(keys, query), len(keys) - 1)
        return np.where(keys[at] == query, nll[at], np.float32(self.log_omega))

    def _cells_of(self, keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The stored cells of ``keypoints`` (distinct): a mask over all cells, and each such cell's row in
        ``keypoints``."""
        row = np.full(len(self.points3d), -1)
        row[keypoints] = np.arange(len(keypoints))
        mine = row[self.cell_kp] >= 0
        return mine, row[self.cell_kp[mine]]

    def dense_rows(self, keypoints: np.ndarray) -> np.ndarray:
        """(n, H, W) float32 truncated NLL maps of ``keypoints`` (distinct): cells not stored read ln|Omega|."""
        W, H = self.plane_size
        out = np.full((len(keypoints), H * W), self.log_omega, np.float32)
        mine, rows = self._cells_of(keypoints)
        flat = (self.cell_xy[mine, 1] * W + self.cell_xy[mine, 0]).astype(np.int64)
        out[rows, flat] = (self.log_omega - self.cell_w[mine]).astype(np.float32)
        return out.reshape(len(keypoints), H, W)

    @cached_property
    def peak_nll(self) -> np.ndarray:
        """(N,) float32: each keypoint's lowest NLL (ln|Omega| without cells)."""
        best = np.zeros(len(self.points3d))
        np.maximum.at(best, self.cell_kp, self.cell_w)
        return (self.log_omega - best).astype(np.float32)

    def map_entropy(self, keypoints: np.ndarray) -> np.ndarray:
        """(n,) entropy (nats) of each of ``keypoints``' truncated maps renormalised over the plane, from its stored
        cells and the count of the others, which all read ln|Omega|: peaked maps have the least."""
        W, H = self.plane_size
        mine, kp = self._cells_of(keypoints)
        # a = NLL - the map's lowest NLL >= 0, in float32 as the maps are; each cell's unnormalised probability e^-a
        nll, lowest = (self.log_omega - self.cell_w[mine]).astype(np.float32), self.peak_nll[keypoints]
        a_cells = (nll - lowest[kp]).astype(np.float64)
        a_rest = (np.float32(self.log_omega) - lowest).astype(np.float64)  # the cells not stored read ln|Omega|
        rest = W * H - np.bincount(kp, minlength=len(keypoints))
        Z = np.bincount(kp, np.exp(-a_cells), minlength=len(keypoints)) + rest * np.exp(-a_rest)
        mean_a = (np.bincount(kp, a_cells * np.exp(-a_cells), minlength=len(keypoints)) + rest * a_rest * np.exp(-a_rest)) / Z
        return np.log(Z) + mean_a  # -sum p ln p with p = e^-a / Z

    @property
    def peaked(self) -> np.ndarray:
        """(N,) bool: the keypoints whose map peaks at CONFIDENT_PEAK_NATS or lower."""
        return self.peak_nll <= CONFIDENT_PEAK_NATS


def correspondences_from_dense(points3d: np.ndarray, Kp: np.ndarray, nll: np.ndarray, log_omega: float) -> Correspondences:
    """From in-memory dense NLL maps (N, H, W): every cell below ln|Omega| is kept."""
    nll = np.minimum(nll, log_omega).astype(np.float32)
    kp, y, x = np.nonzero(nll < log_omega)
    return Correspondences(points3d, Kp, (nll.shape[2], nll.shape[1]), log_omega, kp.astype(np.intp),
                           np.stack([x, y], 1).astype(np.float64), (log_omega - nll[kp, y, x]).astype(np.float64))


def build_correspondences(pair_maps: Sequence, references: Sequence, K_query: np.ndarray,
                          matches: MatchTerms | None = None) -> Correspondences:
    """From PairMaps (stores.maps) and their reference Frames, for a query with intrinsics K_query;
    ``matches`` (on the same plane) join them."""
    points3d = [world_points(pm.keypoints, pm.depth, ref) for pm, ref in zip(pair_maps, references)]
    return correspondences_of(pair_maps, points3d, K_query, matches)


def correspondences_of(pair_maps: Sequence, points3d: Sequence[np.ndarray], K_query: np.ndarray,
                       matches: MatchTerms | None = None) -> Correspondences:
    """build_correspondences with each pair's keypoints' 3D points (N, 3) given in one frame (the world)."""
    pts, Kps, kp_ids, xys, ws = [], [], [], [], []
    offset = 0
    log_omega = float(pair_maps[0].log_omega)
    for pm, X in zip(pair_maps, points3d):
        pts.append(np.asarray(X, np.float64))
        Kp = pm.K_C @ K_query
        Kps.append(np.tile([Kp[0, 0], Kp[1, 1], Kp[0, 2], Kp[1, 2]], (len(pm.keypoints), 1)))
        W = pm.plane_size[0]
        counts = [len(i) for i in pm.cells_index]
        if sum(counts):
            index = np.concatenate(pm.cells_index).astype(np.int64)
            kp_ids.append(offset + np.repeat(np.arange(len(counts)), counts))
            xys.append(np.stack([index % W, index // W], 1).astype(np.float64))
            ws.append(log_omega - np.concatenate(pm.cells_nll).astype(np.float64))
        offset += len(pm.keypoints)
    cat = lambda parts, shape: np.concatenate(parts) if parts else np.zeros(shape)  # noqa: E731
    return Correspondences(
        points3d=np.concatenate(pts),
        Kp=np.concatenate(Kps),
        plane_size=tuple(pair_maps[0].plane_size),
        log_omega=log_omega,
        cell_kp=cat(kp_ids, (0,)).astype(np.intp),
        cell_xy=cat(xys, (0, 2)),
        cell_w=np.maximum(cat(ws, (0,)), 0.0),
        matches=matches,
    )


def matches_only_correspondences(matches: MatchTerms, plane_size: tuple[int, int], log_omega: float) -> Correspondences:
    """A problem of matches alone (a query with no maps), on a plane of ``plane_size`` cells."""
    return Correspondences(np.zeros((0, 3)), np.zeros((0, 4)), tuple(plane_size), log_omega,
                           np.zeros(0, np.intp), np.zeros((0, 2)), np.zeros(0), matches)


class PoseScore(NamedTuple):
    cost: float  # truncated NRE summed over the maps (times the map weight) and the matches
    support: int  # keypoints whose NRE is at least SUPPORT_NATS below ln|Omega|
    match_support: int  # the same count over the matches
    match_cost: float  # the matches' share of the cost
    confident_support: int  # peaked keypoints whose NRE is at most CONFIDENT_FIT_NATS (CONFIDENT_PEAK_NATS)
    peaked: int  # keypoints whose map peaks at CONFIDENT_PEAK_NATS or lower
    peaked_agreeing: int  # of those, the ones whose NRE is at most SHARE_FIT_NATS


@dataclass
class NREResult:
    cam_from_world: np.ndarray | None
    cost: float  # final truncated NRE summed over all keypoints and matches
    support: int  # keypoints whose NRE at the pose is at least SUPPORT_NATS below ln|Omega|
    keypoints: int
    match_support: int = 0  # the same count over the matches
    matches: int = 0
    initial_cost: float = float("nan")
    timings: dict[str, float] = field(default_factory=dict)
    status: str = "ok"
    start: str = "p3p"  # which start the returned pose was refined from: "p3p", "given", "extra", or "extra-unrefined"
    confident_support: int = 0  # peaked keypoints (CONFIDENT_PEAK_NATS) whose NRE at the pose is at most CONFIDENT_FIT_NATS
    peaked: int = 0  # keypoints whose map peaks at CONFIDENT_PEAK_NATS or lower
    peaked_agreeing: int = 0  # of those, the ones whose NRE at the pose is at most SHARE_FIT_NATS

    @property
    def confident_share(self) -> float:
        """The share of the peaked keypoints that agree with the pose (0 without peaked keypoints)."""
        return self.peaked_agreeing / self.peaked if self.peaked else 0.0


def project_cells(R: np.ndarray, t: np.ndarray, X: np.ndarray, Kp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cells (..., N, 2) and depths (..., N) of world points under poses R (..., 3, 3), t (..., 3)."""
    Xc = np.matmul(X, np.swapaxes(R, -1, -2)) + t[..., None, :]
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = Xc[..., 0] / z * Kp[:, 0] + Kp[:, 2]
        v = Xc[..., 1] / z * Kp[:, 1] + Kp[:, 3]
    return np.stack([u, v], -1), z


def truncated_nre(read, kp: np.ndarray, cells: np.ndarray, z: np.ndarray, log_omega: float,
                  plane_size: tuple[int, int]) -> np.ndarray:
    """Bilinear NLL of keypoints ``kp``'s maps at ``cells`` (same leading shape as kp); ln|Omega| outside the plane
    or behind the camera. ``read(kp, flat_cells)`` gives the maps' NLL at flat plane cells."""
    W, H = plane_size
    x, y = cells[..., 0], cells[..., 1]
    with np.errstate(invalid="ignore"):
        ok = (z > 1e-4) & (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
    x = np.where(ok, x, 0.0)
    y = np.where(ok, y, 0.0)
    x0 = np.minimum(np.floor(x).astype(np.intp), W - 2)
    y0 = np.minimum(np.floor(y).astype(np.intp), H - 2)
    fx, fy = x - x0, y - y0
    base = y0 * W + x0
    val = (
        read(kp, base) * (1 - fx) * (1 - fy)
        + read(kp, base + 1) * fx * (1 - fy)
        + read(kp, base + W) * (1 - fx) * fy
        + read(kp, base + W + 1) * fx * fy
    )
    return np.where(ok, np.minimum(val, log_omega), log_omega)


def dense_reader(nll: np.ndarray):
    """truncated_nre's ``read`` over dense maps (n, H, W)."""
    flat = nll.reshape(len(nll), -1)
    return lambda kp, cells: flat[kp, cells]


def _rotation_matrices(w: np.ndarray) -> np.ndarray:
    """Rotation vectors (n, 3) -> matrices (n, 3, 3) (Rodrigues' formula, as cv2.Rodrigues, batched)."""
    theta = np.linalg.norm(w, axis=1)
    k = w / np.where(theta > 1e-12, theta, 1.0)[:, None]
    Kx = np.zeros((len(w), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx[:, 1, 0], Kx[:, 2, 0], Kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    return np.eye(3) + np.sin(theta)[:, None, None] * Kx + (1 - np.cos(theta))[:, None, None] * (Kx @ Kx)


def _rodrigues(w: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(w)
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx


class NREEstimator:
    def __init__(self, iterations: int = DEFAULT_P3P_ITERATIONS, top_fraction: float = DEFAULT_TOP_FRACTION,
                 sigmas: Sequence[float] = SIGMAS,
                 max_iters_per_sigma: int = 30, seed: int = 0, map_weight: float = DEFAULT_MAP_WEIGHT,
                 hallucination_weight: float = DEFAULT_HALLUCINATION_WEIGHT):
        self.iterations, self.top_fraction, self.sigmas = iterations, top_fraction, tuple(sigmas)
        self.max_iters_per_sigma, self.seed = max_iters_per_sigma, seed
        # With matches beside them, the maps' NLL is scaled by this: a network's errors are correlated
        # across the keypoints of one pair, so summed as if independent they outvote the matches.
        self.map_weight = map_weight
        # The NLL of keypoints whose map is not peaked (Correspondences.peaked: hidden or out of view, placed by
        # hallucination) is scaled by this: at 2-10% overlap over 99% of the keypoints (median, TUM and HoloLens),
        # and the errors of one pair's maps are correlated, so at full weight their broad maps outvote the few
        # sharp ones (model card, "The hallucination weight").
        self.hallucination_weight = hallucination_weight

    def _map_weight(self, c: Correspondences) -> float:
        return self.map_weight if c.match_count else 1.0

    def _keypoint_weights(self, c: Correspondences) -> float | np.ndarray:
        """Each keypoint's weight on its NLL (N,), or one float when all are alike (the common, faster case)."""
        if self.hallucination_weight == 1.0:
            return self._map_weight(c)
        return self._map_weight(c) * np.where(c.peaked, 1.0, self.hallucination_weight)

    # ------------------------------------------------------------------ initialisation

    def _top_keypoints(self, c: Correspondences) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(indices, sampling weights, argmax cells, dense maps (n, H, W)) of the most peaked maps; empty below 4
        keypoints. The hypotheses are scored on these maps alone: dense, their reads are the fastest."""
        N = len(c.points3d)
        if N < 4:
            return np.zeros(0, np.intp), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 1, 1), np.float32)
        n_top = max(4, int(round(N * self.top_fraction)))
        top = np.argsort(c.peak_nll, kind="stable")[: min(n_top, N)]
        rows = c.dense_rows(top)
        flat = rows.reshape(len(top), -1)
        weights = c.map_entropy(top)
        weights = weights.max() - weights + 1e-6
        W = c.plane_size[0]
        arg = flat.argmin(1)
        return top, weights / weights.sum(), np.stack([arg % W, arg // W], 1).astype(np.float64), rows

    def initialise(self, c: Correspondences) -> tuple[np.ndarray | None, float]:
        """P3P-MSAC over the maps' top keypoints and the matches: (cam_from_world, cost over both) or (None, inf)."""
        rng = np.random.default_rng(self.seed)
        top, top_weights, top_uv, top_maps = self._top_keypoints(c)
        K_matches = c.match_count if c.match_count >= 4 else 0
        if len(top) + K_matches == 0:
            return None, float("inf")
        # One candidate list: the top keypoints, then the matches; each sample is three of one source.
        X = np.concatenate([c.points3d[top], c.matches.points3d if K_matches else np.zeros((0, 3))]).astype(np.float64)
        Kp = np.concatenate([c.Kp[top], c.matches.Kp if K_matches else np.zeros((0, 4))])
        uv = np.concatenate([top_uv, c.matches.xy if K_matches else np.zeros((0, 2))])
        n_from_matches = int(round(self.iterations * K_matches / (K_matches + len(top))))
        samples = [_draw_triplets(rng, top_weights, self.iterations - n_from_matches)]
        if K_matches:
            samples.append(len(top) + _draw_triplets(rng, np.full(K_matches, 1.0 / K_matches), n_from_matches))
        # P3P takes one camera matrix: map every candidate's cells to the first one's K' through their rays
        K = np.array([[Kp[0, 0], 0, Kp[0, 2]], [0, Kp[0, 1], Kp[0, 3]], [0, 0, 1]])
        img_all = (uv - Kp[:, 2:]) / Kp[:, :2] * Kp[0, :2] + Kp[0, 2:]
        rvecs, tvecs = [], []
        for s in np.concatenate(samples):
            try:
                n_sol, rv, tv = cv2.solveP3P(X[s], img_all[s], K, None, cv2.SOLVEPNP_P3P)
            except cv2.error:
                continue
            rvecs += rv[:n_sol]
            tvecs += tv[:n_sol]
        rvecs, tvecs = np.reshape(rvecs, (-1, 3)), np.reshape(tvecs, (-1, 3))
        # degenerate samples give wild solutions
        sane = np.isfinite(rvecs).all(1) & np.isfinite(tvecs).all(1) & (np.abs(tvecs).max(1, initial=0.0) < 1e6)
        if not sane.any():
            return None, float("inf")
        # float32: scoring is the hot loop
        R, t = _rotation_matrices(rvecs[sane]).astype(np.float32), tvecs[sane].astype(np.float32)
        scored = c
        if c.match_count > MAX_SCORED_MATCHES:  # hypotheses are told apart by a sample; the final pose by all
            keep = np.sort(rng.choice(c.match_count, MAX_SCORED_MATCHES, replace=False))
            m = c.matches
            scored = replace(c, matches=replace(m, points3d=m.points3d[keep], Kp=m.Kp[keep], xy=m.xy[keep]))
        # Every hypothesis is scored on the most peaked of the top keypoints first, then the best of them on all:
        # the full score's winner is nearly always among the screen's best (of 91 HoloLens and 156 TUM queries at
        # their own size, one pose each moved, neither from right to wrong), with 150 of the ~740 top keypoints' reads.
        few = min(len(top), SCREEN_KEYPOINTS)
        costs = np.empty(len(R))
        for i in range(0, len(R), 2048):  # score in chunks: (C, n) reads
            costs[i : i + 2048] = self._costs(scored, R[i : i + 2048], t[i : i + 2048], top[:few], top_maps[:few])
        if few < len(top):
            finalists = np.argsort(costs, kind="stable")[:SCREEN_FINALISTS]
            costs = np.full(len(R), np.inf)
            costs[finalists] = self._costs(scored, R[finalists], t[finalists], top, top_maps)
        best = int(np.argmin(costs))
        return make_pose(R[best].astype(np.float64), t[best].astype(np.float64)), float(costs[best])

    def _costs(self, c: Correspondences, R: np.ndarray, t: np.ndarray, keypoints: np.ndarray, maps: np.ndarray) -> np.ndarray:
        """Truncated NRE of poses (C, 3, 3), (C, 3) summed over ``keypoints`` (their dense ``maps``) and all matches."""
        cost = np.zeros(len(R))
        if len(keypoints):
            cells, z = project_cells(R, t, c.points3d[keypoints].astype(R.dtype), c.Kp[keypoints].astype(R.dtype))
            rows = np.broadcast_to(np.arange(len(keypoints)), z.shape)
            nre = truncated_nre(dense_reader(maps), rows, cells, z, c.log_omega, c.plane_size)
            weights = self._keypoint_weights(c)
            cost += weights * nre.sum(1) if np.isscalar(weights) else nre @ weights[keypoints].astype(R.dtype)
        if c.match_count:
            m = c.matches
            cells, z = project_cells(R, t, m.points3d.astype(R.dtype), m.Kp.astype(R.dtype))
            cost += match_nll(cells, z, m, c.log_omega).sum(1)
        return cost

    # ------------------------------------------------------------------ refinement

    def _smoothed_terms(self, c: Correspondences, R, t, sigma, match_form, window: CellWindow,
                        keypoint_weights: float | np.ndarray) -> tuple[float, tuple, tuple]:
        """(cost, map terms, match terms) at one pose, over the cells of ``window``. Each terms is (Gaussian
        weight of each cell or match at its keypoint's projection (0 behind the camera), cell or match minus
        projection): what an IRLS step needs, so an accepted trial's terms serve the next step without a second
        pass. ``keypoint_weights``: _keypoint_weights(c)."""
        cells, z = project_cells(R, t, c.points3d, c.Kp)
        diff = window.xy - cells[window.kp]
        d2 = diff[:, 0] ** 2 + diff[:, 1] ** 2  # not .sum(1): numpy's reduce over 2 columns is slow
        d2 *= -0.5 / sigma**2
        gauss = np.exp(d2, out=d2)
        gauss *= (keypoint_weights if np.isscalar(keypoint_weights) else keypoint_weights[window.kp]) / (2 * np.pi * sigma**2)
        front = z > 1e-4
        if not front.all():
            behind = ~front[window.kp]
            gauss[behind] = 0.0
            diff[behind] = 0.0  # a point on the camera plane projects to inf: keep NaN out of the IRLS sums
        cost = -float(gauss @ window.w)
        match_terms = (np.zeros(0), np.zeros((0, 2)))
        if c.match_count:
            mass, variance = match_form
            m_cells, m_z = project_cells(R, t, c.matches.points3d, c.matches.Kp)
            m_diff = c.matches.xy - m_cells
            m_gauss = np.exp(-0.5 * (m_diff**2).sum(1) / variance) * (mass / (2 * np.pi * variance))
            m_behind = ~(m_z > 1e-4)
            m_gauss[m_behind] = 0.0
            m_diff[m_behind] = 0.0
            cost -= float(m_gauss.sum())
            match_terms = (m_gauss, m_diff)
        return cost, (gauss, diff), match_terms

    def refine(self, c: Correspondences, pose: np.ndarray, sigmas: Sequence[float] | None = None) -> np.ndarray:
        """Coarse GNC over all keypoints and matches: LM-damped IRLS at each sigma of the schedule
        (``sigmas``, default the estimator's)."""
        R, t = pose[:3, :3].copy(), pose[:3, 3].copy()
        N = len(c.points3d)
        boxes = CellBoxes(c)
        keypoint_weights = self._keypoint_weights(c)
        X, Kp = c.points3d, c.Kp
        if c.match_count:
            X, Kp = np.concatenate([X, c.matches.points3d]), np.concatenate([Kp, c.matches.Kp])
            mass, reward_var = reward_moments(c.matches.sigma, c.matches.outlier_share, c.log_omega)
        for sigma in self.sigmas if sigmas is None else sigmas:
            lam = LAMBDA_MIN
            # a match's reward is a bump of variance reward_var: smoothed by sigma, its variance adds
            match_form = (mass, sigma**2 + reward_var) if c.match_count else None
            window = CellWindow.around(boxes, c, R, t, sigma)
            cost, (gauss, diff), (m_gauss, m_diff) = self._smoothed_terms(c, R, t, sigma, match_form, window, keypoint_weights)
            for _ in range(self.max_iters_per_sigma):
                Xc = X @ R.T + t
                z = Xc[:, 2]
                zs = np.where(z > 1e-4, z, 1.0)
                # du/dX_cam (N, 2, 3) and dX_cam/d(w, v) = [-[R X]x | I] (N, 3, 6)
                Ju = np.zeros((len(X), 2, 3))
                Ju[:, 0, 0] = Kp[:, 0] / zs
                Ju[:, 0, 2] = -Kp[:, 0] * Xc[:, 0] / zs**2
                Ju[:, 1, 1] = Kp[:, 1] / zs
                Ju[:, 1, 2] = -Kp[:, 1] * Xc[:, 1] / zs**2
                RX = Xc - t
                skew = np.zeros((len(X), 3, 3))
                skew[:, 0, 1], skew[:, 0, 2] = -RX[:, 2], RX[:, 1]
                skew[:, 1, 0], skew[:, 1, 2] = RX[:, 2], -RX[:, 0]
                skew[:, 2, 0], skew[:, 2, 1] = -RX[:, 1], RX[:, 0]
                Jx = np.concatenate([-skew, np.broadcast_to(np.eye(3), (len(X), 3, 3))], 2)
                J = Ju @ Jx  # (N + K, 2, 6)
                tq = gauss * window.w / sigma**2  # zero behind the camera, as gauss
                wsum = np.bincount(window.kp, tq, minlength=N)
                wdiff = np.stack([np.bincount(window.kp, tq * diff[:, k], minlength=N) for k in range(2)], 1)
                if c.match_count:
                    tm = m_gauss / match_form[1]
                    wsum, wdiff = np.concatenate([wsum, tm]), np.concatenate([wdiff, tm[:, None] * m_diff])
                H0 = np.einsum("n,nki,nkj->ij", wsum, J, J)
                g = np.einsum("nki,nk->i", J, wdiff)
                if not np.any(wsum > 0):
                    break
                accepted = False
                while lam <= LAMBDA_MAX:
                    delta = np.linalg.solve(H0 + lam * np.eye(6), g)
                    R_new, t_new = _rodrigues(delta[:3]) @ R, t + delta[3:]
                    trial_window = window  # exact while no projection went past its slack; else the trial's own
                    if not window.covers(boxes, c, R_new, t_new):
                        trial_window = CellWindow.around(boxes, c, R_new, t_new, sigma)
                    cost_new, terms_new, m_terms_new = self._smoothed_terms(c, R_new, t_new, sigma, match_form, trial_window,
                                                                               keypoint_weights)
                    if cost_new < cost:
                        predicted = 0.5 * delta @ (lam * delta + g)
                        rho = (cost - cost_new) / max(predicted, 1e-30)
                        small = cost - cost_new < 1e-5 * max(1.0, abs(cost))
                        R, t, cost, window = R_new, t_new, cost_new, trial_window
                        (gauss, diff), (m_gauss, m_diff) = terms_new, m_terms_new
                        accepted = True
                        if rho <= ETA or small:
                            lam = LAMBDA_MAX * 2  # converged at this sigma: next one
                        else:
                            lam = max(LAMBDA_MIN, lam / 2)
                        break
                    lam *= 2
                if not accepted or lam > LAMBDA_MAX:
                    break
        return make_pose(R, t)

    # ------------------------------------------------------------------ both

    def evaluate(self, c: Correspondences, pose: np.ndarray) -> "PoseScore":
        """The truncated NRE at ``pose`` summed over maps (scaled by the map weight) and matches, and its support."""
        R, t = pose[:3, :3], pose[:3, 3]
        cells, z = project_cells(R, t, c.points3d, c.Kp)
        nre = truncated_nre(c.nll_at, np.arange(len(c.points3d)), cells, z, c.log_omega, c.plane_size)
        weights = self._keypoint_weights(c)
        map_cost = weights * float(nre.sum()) if np.isscalar(weights) else float(nre @ weights)
        support = int((nre <= c.log_omega - SUPPORT_NATS).sum())
        peaked = c.peaked
        confident = int((peaked & (nre <= CONFIDENT_FIT_NATS)).sum())
        agreeing = int((peaked & (nre <= SHARE_FIT_NATS)).sum())
        match_cost, match_support = 0.0, 0
        if c.match_count:
            m_cells, m_z = project_cells(R, t, c.matches.points3d, c.matches.Kp)
            m_nre = match_nll(m_cells, m_z, c.matches, c.log_omega)
            match_cost, match_support = float(m_nre.sum()), int((m_nre <= c.log_omega - SUPPORT_NATS).sum())
        return PoseScore(map_cost + match_cost, support, match_support, match_cost, confident, int(peaked.sum()), agreeing)

    def estimate(self, c: Correspondences, initial_pose: np.ndarray | None = None,
                 extra_starts: Sequence[np.ndarray] = ()) -> NREResult:
        """P3P-MSAC (or ``initial_pose``), then GNC. Each of ``extra_starts`` (e.g. the LO-RANSAC pose on
        the maps' argmax or on the matches) is refined too, and the pose of lowest final NRE wins: the
        objective picks."""
        timings = {}
        t0 = time.perf_counter()
        if initial_pose is None:
            pose, init_cost = self.initialise(c)
        else:
            pose, init_cost = initial_pose, float("nan")
        timings["init_s"] = time.perf_counter() - t0
        starts = ([pose] if pose is not None else []) + [p for p in extra_starts if p is not None]
        labels = ["p3p" if initial_pose is None else "given"] * (pose is not None)
        labels += ["extra"] * (len(starts) - len(labels))
        if not starts:
            return NREResult(None, float("inf"), 0, len(c.points3d), matches=c.match_count, status="p3p found no pose",
                             timings=timings)
        t1 = time.perf_counter()
        best = None
        for label, start in zip(labels, starts):
            # With matches, an extra start (their LO-RANSAC pose) also competes as it is: the coarse GNC may
            # carry it off a precise optimum of the matches into a basin of the maps.
            unrefined = label == "extra" and c.match_count > 0
            candidates = [(self.refine(c, start), label)] + [(start, "extra-unrefined")] * unrefined
            for pose, name in candidates:
                score = self.evaluate(c, pose)
                if best is None or score.cost < best[1].cost:
                    best = (pose, score, name)
        timings["refine_s"] = time.perf_counter() - t1
        timings["total_s"] = time.perf_counter() - t0
        pose, score, start = best
        return NREResult(pose, score.cost, score.support, len(c.points3d), score.match_support, c.match_count, init_cost,
                         timings, start=start, confident_support=score.confident_support, peaked=score.peaked,
                         peaked_agreeing=score.peaked_agreeing)


class CellBoxes:
    """Each keypoint's stored cells as one contiguous run of the Correspondences' cell arrays, and the box
    (x0, y0, x1, y1) that holds them: what a CellWindow is drawn from without reading every cell."""

    def __init__(self, c: Correspondences):
        N = len(c.points3d)
        order = np.argsort(c.cell_kp, kind="stable")  # already sorted as built: a no-op pass
        self.kp, self.xy, self.w = c.cell_kp[order], c.cell_xy[order], c.cell_w[order]
        self.start = np.searchsorted(self.kp, np.arange(N))
        self.count = np.searchsorted(self.kp, np.arange(N), side="right") - self.start
        self.box = np.full((N, 4), np.nan)
        has = self.count > 0
        if has.any():
            first = self.start[has]
            self.box[has, :2] = np.minimum.reduceat(self.xy, first)  # runs are contiguous: reduceat per keypoint
            self.box[has, 2:] = np.maximum.reduceat(self.xy, first)

    def near(self, cells: np.ndarray, reach: float) -> np.ndarray:
        """(N,) bool: keypoints whose box comes within ``reach`` cells of their projection ``cells`` (N, 2)
        (inf where behind the camera: never)."""
        with np.errstate(invalid="ignore"):
            dx = np.maximum(np.maximum(self.box[:, 0] - cells[:, 0], cells[:, 0] - self.box[:, 2]), 0.0)
            dy = np.maximum(np.maximum(self.box[:, 1] - cells[:, 1], cells[:, 1] - self.box[:, 3]), 0.0)
            return dx**2 + dy**2 <= reach**2


@dataclass
class CellWindow:
    """The map cells the refinement reads: those within WINDOW_SIGMAS * sigma + WINDOW_SLACK cells of their
    keypoint's projection when the window was drawn. A cell farther than WINDOW_SIGMAS * sigma from its
    projection weighs at most e^-18 of its NRE in the smoothed cost, so at any pose whose projections lie
    within WINDOW_SLACK cells of those the window was drawn around, the cost over the window is the whole
    cost; a pose farther away gets a window of its own (refine)."""

    kp: np.ndarray  # (m,) keypoint of each cell
    xy: np.ndarray  # (m, 2) its position
    w: np.ndarray  # (m,) ln|Omega| - NLL
    anchor: np.ndarray  # (N, 2) the projections it was drawn around (inf behind the camera)
    sigma: float

    @classmethod
    def around(cls, boxes: CellBoxes, c: Correspondences, R: np.ndarray, t: np.ndarray, sigma: float) -> "CellWindow":
        cells = _projections(c, R, t)
        reach = WINDOW_SIGMAS * sigma + WINDOW_SLACK
        chosen = np.flatnonzero(boxes.near(cells, reach))  # keypoints none of whose cells is in reach: skipped whole
        counts = boxes.count[chosen]
        # the chosen keypoints' runs of cells, concatenated, then the cells in reach among them
        index = np.repeat(boxes.start[chosen] - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        diff = boxes.xy[index] - cells[boxes.kp[index]]
        index = index[diff[:, 0] ** 2 + diff[:, 1] ** 2 <= reach**2]
        return cls(boxes.kp[index], boxes.xy[index], boxes.w[index], cells, sigma)

    def covers(self, boxes: CellBoxes, c: Correspondences, R: np.ndarray, t: np.ndarray) -> bool:
        """Whether the cost over the window is the whole cost at this pose: every keypoint that has cells within
        WINDOW_SIGMAS * sigma of its projection here has moved at most WINDOW_SLACK cells since the window was
        drawn (keypoints far from all their cells may fly off: they weigh nothing either way)."""
        cells = _projections(c, R, t)
        relevant = boxes.near(cells, WINDOW_SIGMAS * self.sigma)
        with np.errstate(invalid="ignore"):
            moved = np.abs(cells[relevant] - self.anchor[relevant]).max(1, initial=0.0)
        return bool(np.all(moved <= WINDOW_SLACK))  # an anchor behind the camera (inf) never covers


def _projections(c: Correspondences, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 2) cells of the keypoints under the pose, inf behind the camera."""
    cells, z = project_cells(R, t, c.points3d, c.Kp)
    return np.where((z > 1e-4)[:, None], cells, np.inf)


def _draw_triplets(rng: np.random.Generator, weights: np.ndarray, count: int) -> np.ndarray:
    """Up to ``count`` samples (S, 3) of three distinct candidates, drawn with ``weights`` (summing to 1)."""
    if count <= 0 or len(weights) < 3:
        return np.zeros((0, 3), np.intp)
    draws = np.searchsorted(np.cumsum(weights), rng.random((count * 2, 3)) * weights.sum())
    draws = np.minimum(draws, len(weights) - 1)
    distinct = (draws[:, 0] != draws[:, 1]) & (draws[:, 0] != draws[:, 2]) & (draws[:, 1] != draws[:, 2])
    return draws[distinct][:count]
