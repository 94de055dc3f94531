"""Camera geometry of the paper, in the project's conventions.

- Poses are ``cam_from_world`` 4x4 float64 matrices: x_cam = R x_world + t.
- Pixels follow OpenCV: integer coordinates are pixel centres (COLMAP's +0.5 is added only at
  the pycolmap boundary).
- Depth is the z coordinate in the camera frame, in metres; NaN is invalid.
- Image sizes are ``(width, height)``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

Size = tuple[int, int]


# ---------------------------------------------------------------------------------------------
# Poses


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 pose from a 3x3 rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (exact, without a general matrix inverse)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T, dtype=np.float64)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def compose(*poses: np.ndarray) -> np.ndarray:
    """compose(A, B, C) = A @ B @ C, i.e. apply C first."""
    out = np.eye(4)
    for T in poses:
        out = out @ T
    return out


def relative_pose(target_from_world: np.ndarray, source_from_world: np.ndarray) -> np.ndarray:
    """target_from_source = target_from_world @ world_from_source (R_TS, t_TS of the paper)."""
    return target_from_world @ invert_pose(source_from_world)


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    """Camera centre in world coordinates: -R^T t."""
    R, t = cam_from_world[..., :3, :3], cam_from_world[..., :3, 3]
    return -np.einsum("...ji,...j->...i", R, t)


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """Closest rotation matrix (Frobenius norm) to a 3x3 matrix, via SVD."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rigidity_problem(T: np.ndarray, tol: float = 1e-3) -> str | None:
    """Why a matrix is not a rigid 4x4 transform, or None if it is one (within ``tol``)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        return f"pose has shape {T.shape}, expected 4x4"
    if not np.all(np.isfinite(T)):
        return "pose contains inf or NaN"
    if not np.allclose(T[3], [0, 0, 0, 1], atol=tol):
        return f"pose last row is {T[3].tolist()}, expected [0, 0, 0, 1]"
    R = T[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tol:
        return f"pose rotation is not orthonormal (max |R^T R - I| = {err:.3g})"
    if np.linalg.det(R) < 0:
        return "pose rotation has determinant -1 (a reflection, not a rotation)"
    return None


# ---------------------------------------------------------------------------------------------
# Quaternions, COLMAP order (qw, qx, qy, qz)


def qvec_to_rotmat(q: Sequence[float]) -> np.ndarray:
    """Rotation matrix of a quaternion (w, x, y, z); the quaternion need not be normalised."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) with w >= 0 of a rotation matrix (numerically stable branch)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


# ---------------------------------------------------------------------------------------------
# Intrinsics


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def scale_intrinsics(K: np.ndarray, from_size: Size, to_size: Size) -> np.ndarray:
    """Intrinsics of an image resized from ``from_size`` to ``to_size`` (width, height).

    Pixel-centre convention: x' = s (x + 0.5) - 0.5, so K' = T K with
    T = [[sx, 0, (sx - 1)/2], [0, sy, (sy - 1)/2], [0, 0, 1]].
    """
    sx = to_size[0] / from_size[0]
    sy = to_size[1] / from_size[1]
    T = np.array([[sx, 0.0, (sx - 1) / 2], [0.0, sy, (sy - 1) / 2], [0.0, 0.0, 1.0]])
    return T @ np.asarray(K, dtype=np.float64)


# ---------------------------------------------------------------------------------------------
# Lifting, projection, warping


def lift(points: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """3D camera-frame points (N, 3) from pixels (N, 2) and their depths (N,)."""
    points = np.asarray(points, dtype=np.float64)
    rays = (points - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
    z = np.asarray(depth, dtype=np.float64)[..., None]
    return np.concatenate([rays * z, z], axis=-1)


def lift_depth_map(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame 3D point of every pixel (H, W, 3); NaN where depth is invalid."""
    h, w = depth.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return lift(np.stack([xs, ys], -1), depth, K)


def transform_points(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to points (..., 3)."""
    return X @ T[:3, :3].T + T[:3, 3]


def project(X: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (..., 2) and depths (...,) of camera-frame points; pixels are NaN behind the camera."""
    z = X[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = X[..., :2] / z[..., None]
    uv = uv * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    uv[z <= 1e-9] = np.nan
    return uv, z


def warp(
    points: np.ndarray,
    depth: np.ndarray,
    K_source: np.ndarray,
    K_target: np.ndarray,
    target_from_source: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The warp omega of eq. (1): p_T = K_T pi(d_S R_TS K_S^-1 p_S + t_TS).

    Returns the target pixels (N, 2) and the depth of each point in the target camera (N,).
    """
    X_target = transform_points(target_from_source, lift(points, depth, K_source))
    return project(X_target, K_target)


def in_image(points: np.ndarray, size: Size, margin: float = 0.0) -> np.ndarray:
    """Whether pixels fall inside an image of ``size``; pixel areas span [-0.5, w - 0.5)."""
    w, h = size
    x, y = points[..., 0], points[..., 1]
    with np.errstate(invalid="ignore"):
        return (x >= -0.5 - margin) & (x < w - 0.5 + margin) & (y >= -0.5 - margin) & (y < h - 0.5 + margin)


# ---------------------------------------------------------------------------------------------
# Pose errors and viewpoint statistics


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle of R_gt^T R_est in degrees (as hloc)."""
    cos = (np.trace(R_gt.T @ R_est) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def pose_errors(cam_from_world_est: np.ndarray, cam_from_world_gt: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres between camera centres)."""
    rot = rotation_error_deg(cam_from_world_est[:3, :3], cam_from_world_gt[:3, :3])
    trans = float(np.linalg.norm(camera_center(cam_from_world_est) - camera_center(cam_from_world_gt)))
    return rot, trans


def euler_xyz_deg(R: np.ndarray) -> np.ndarray:
    """Angles (rx, ry, rz) in degrees with R = Rz(rz) Ry(ry) Rx(rx)."""
    ry = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    rx = np.arctan2(R[2, 1], R[2, 2])
    rz = np.arctan2(R[1, 0], R[0, 0])
    return np.degrees([rx, ry, rz])


def relative_viewpoint(
    cam_from_world_a: np.ndarray,
    cam_from_world_b: np.ndarray,
    K_a: np.ndarray | None = None,
    K_b: np.ndarray | None = None,
) -> dict[str, float]:
    """Relative viewpoint statistics of a pair (the paper's Fig. 13b).

    |drx|, |dry|, |drz|: absolute Euler angles of the relative rotation (camera axes, degrees);
    |dtheta|: its angle; baseline: distance between centres (m); |df|: focal length difference
    in pixels (the paper gives mm; pixels are what the intrinsics here hold).
    """
    b_from_a = relative_pose(cam_from_world_b, cam_from_world_a)
    rx, ry, rz = np.abs(euler_xyz_deg(b_from_a[:3, :3]))
    stats = {
        "abs_drx_deg": float(rx),
        "abs_dry_deg": float(ry),
        "abs_drz_deg": float(rz),
        "abs_dtheta_deg": rotation_error_deg(b_from_a[:3, :3], np.eye(3)),
        "baseline_m": float(np.linalg.norm(camera_center(cam_from_world_a) - camera_center(cam_from_world_b))),
    }
    if K_a is not None and K_b is not None:
        f_a = (K_a[0, 0] + K_a[1, 1]) / 2
        f_b = (K_b[0, 0] + K_b[1, 1]) / 2
        stats["abs_df_px"] = float(abs(f_a - f_b))
    return stats


def viewpoint_summary(stats: list[dict[str, float]]) -> dict[str, float]:
    """Median of each relative-viewpoint statistic over pairs (as the paper reports them)."""
    if not stats:
        return {}
    return {key: float(np.median([s[key] for s in stats])) for key in stats[0]}


def pixel_to_network(image_size: Size, network_size: Size) -> np.ndarray:
    """3x3 affine from image pixels to network-input pixels (pixel-centre convention)."""
    return scale_intrinsics(np.eye(3), image_size, network_size)


def default_network_size(image_size: Size, trained_size: Size | None, stride: int, height: int | None = None) -> Size:
    """``height`` (the weights' own network height, when their checkpoint names one), else the training
    height, at the image's aspect ratio, both sides multiples of the stride; never above the image's own
    height (upsampling adds cost, not detail)."""
    w, h = image_size
    height = min(height or (trained_size or (256, 192))[1], max(stride, h // stride * stride))
    return int(round(w * height / h / stride)) * stride, height
