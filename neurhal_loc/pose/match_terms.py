"""Local-feature matches as correspondence maps, so that NRE sums them with NeurHal's maps.

A match (reference keypoint with depth -> query pixel m) says where the keypoint lands, up to the
matcher's noise, or is an outlier. As a map on NeurHal's plane (map cells, the same reference measure
as the maps' per-cell probabilities) it is the mixture

    p(u) = (1 - e) N(u; m, s^2 I) + e / |Omega|,      NLL(u) = -ln p(u), truncated at ln|Omega|

with s the matcher's noise in cells (s_px times the plane's cells per pixel) and e its outlier share.
Both were measured (scripts/measure_match_noise.py): XFeat + LighterGlue on the 93 check-poses-consistent
pairs of the HoloLens walk's second half scatter around the ground-truth warp with s = 2.81 px and
e = 0.036 (30,732 matches; on the 141 checked pairs of the README's table 2.85 px and 0.046; DISK +
LightGlue there 2.26 px and 0.054; on the TUM desk 5.87 px and 0.008, whose images are not undistorted).
Being a density, p(u) can exceed 1 per cell where s is under a cell: a precise match weighs more than the
sharpest map, as it should.

For the GNC refinement (pose/nre.py) a match enters as one term in the maps' form: the keypoint's reward
r(v) = ln|Omega| - NLL(v) > 0, smoothed by the refinement's Gaussian of width sigma, is taken as
A N(u; m, (sigma^2 + b^2) I), where A and b^2 are the reward's mass and per-axis variance (reward_moments).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Measured as above (XFeat + LighterGlue, HoloLens, checked pairs); localize's --match-sigma-px.
DEFAULT_MATCH_SIGMA_PX = 2.8
DEFAULT_MATCH_OUTLIER_SHARE = 0.04


@dataclass
class MatchTerms:
    """The matches of one query, flattened over its references, on the query's map plane."""

    points3d: np.ndarray  # (K, 3) world points of the matched reference keypoints
    Kp: np.ndarray  # (K, 4) fx, fy, cx, cy of K' = K_C K_query (map cells)
    xy: np.ndarray  # (K, 2) matched query pixels, in cells
    sigma: float  # matcher noise in cells
    outlier_share: float

    def __len__(self) -> int:
        return len(self.points3d)


def match_nll(cells: np.ndarray, z: np.ndarray, terms: MatchTerms, log_omega: float) -> np.ndarray:
    """Truncated NLL (..., K) of each match's map at projections ``cells`` (..., K, 2) of depth ``z``
    (..., K); ln|Omega| behind the camera, as for the maps."""
    d2 = ((cells - terms.xy) ** 2).sum(-1)
    s2 = terms.sigma**2
    with np.errstate(invalid="ignore", over="ignore"):
        density = (1 - terms.outlier_share) * np.exp(-0.5 * d2 / s2) / (2 * np.pi * s2)
        nll = -np.log(density + terms.outlier_share * np.exp(-log_omega))
        out = np.where(z > 1e-4, np.minimum(nll, log_omega), log_omega)
    return np.where(np.isfinite(out), out, log_omega)


def support_radius(sigma: float, outlier_share: float, log_omega: float, nats: float) -> float:
    """Distance (cells) from the match within which its NLL is at least ``nats`` below ln|Omega|, 0 if nowhere."""
    # (1 - e) N(r) + e/|O| = e^nats / |O|  <=>  exp(-r^2 / 2s^2) = (e^nats - e) 2 pi s^2 / ((1 - e) |O|)
    ratio = (np.exp(nats) - outlier_share) * 2 * np.pi * sigma**2 / ((1 - outlier_share) * np.exp(log_omega))
    return float(np.sqrt(-2 * sigma**2 * np.log(ratio))) if ratio < 1 else 0.0


def reward_moments(sigma: float, outlier_share: float, log_omega: float) -> tuple[float, float]:
    """(mass A, per-axis variance b^2) of the reward r(v) = ln|Omega| - NLL(v) where positive, for a
    match of noise ``sigma`` cells: radial quadrature, r depends on |v - m| only."""
    radius = support_radius(sigma, outlier_share, log_omega, 0.0)
    if radius == 0.0:
        return 0.0, 0.0
    rho = np.linspace(0.0, radius, 2001)
    density = (1 - outlier_share) * np.exp(-0.5 * rho**2 / sigma**2) / (2 * np.pi * sigma**2)
    reward = np.maximum(np.log(density + outlier_share * np.exp(-log_omega)) + log_omega, 0.0)
    mass = float(np.trapezoid(reward * 2 * np.pi * rho, rho))
    variance = float(np.trapezoid(reward * np.pi * rho**3, rho)) / mass  # E[x^2] = E[rho^2] / 2
    return mass, variance
