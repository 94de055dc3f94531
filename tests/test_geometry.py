import numpy as np
import pytest

from neurhal_loc import geometry as g


def random_rotation(rng):
    q = rng.normal(size=4)
    return g.qvec_to_rotmat(q)


def test_quaternion_matches_colmap_order_and_round_trips():
    # 90 degrees about z, COLMAP order (w, x, y, z)
    q = [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]
    np.testing.assert_allclose(g.qvec_to_rotmat(q), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(50):
        R = random_rotation(rng)
        np.testing.assert_allclose(g.qvec_to_rotmat(g.rotmat_to_qvec(R)), R, atol=1e-10)
        assert g.rotmat_to_qvec(R)[0] >= 0


def test_pose_inverse_and_composition():
    rng = np.random.default_rng(1)
    A = g.make_pose(random_rotation(rng), rng.normal(size=3))
    B = g.make_pose(random_rotation(rng), rng.normal(size=3))
    np.testing.assert_allclose(g.compose(A, g.invert_pose(A)), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(g.compose(A, B), A @ B)
    x = rng.normal(size=3)
    # relative pose maps points from B's camera to A's camera
    x_b = g.transform_points(B, x)
    np.testing.assert_allclose(g.transform_points(g.relative_pose(A, B), x_b), g.transform_points(A, x), atol=1e-12)
    np.testing.assert_allclose(g.transform_points(A, g.camera_center(A)), 0, atol=1e-12)


def test_scale_intrinsics_uses_pixel_centres():
    K = g.intrinsics_matrix(500, 500, 319.5, 239.5)
    half = g.scale_intrinsics(K, (640, 480), (320, 240))
    np.testing.assert_allclose(half, g.intrinsics_matrix(250, 250, 159.5, 119.5))
    # a 3D point projects to x at full resolution and to (x + 0.5) / 2 - 0.5 at half resolution
    X = np.array([[0.3, -0.2, 2.0]])
    full_px, _ = g.project(X, K)
    half_px, _ = g.project(X, half)
    np.testing.assert_allclose(half_px, (full_px + 0.5) / 2 - 0.5)


def test_warp_is_lift_transform_project_and_identity_keeps_pixels():
    K = g.intrinsics_matrix(300, 310, 160, 120)
    pts = np.array([[10.0, 20.0], [160.0, 120.0], [300.0, 5.0]])
    depth = np.array([1.0, 2.5, 4.0])
    same, z = g.warp(pts, depth, K, K, np.eye(4))
    np.testing.assert_allclose(same, pts)
    np.testing.assert_allclose(z, depth)
    T = g.make_pose(g.qvec_to_rotmat([1, 0.05, -0.1, 0.02]), [0.2, -0.1, 0.3])
    uv, z = g.warp(pts, depth, K, K, T)
    X = g.transform_points(T, g.lift(pts, depth, K))
    np.testing.assert_allclose(z, X[:, 2])
    np.testing.assert_allclose(uv[:, 0], K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2])


def test_project_marks_points_behind_camera():
    K = g.intrinsics_matrix(100, 100, 50, 50)
    uv, z = g.project(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]), K)
    assert np.isnan(uv[0]).all() and np.allclose(uv[1], [50, 50])


def test_pose_errors_known_values():
    gt = g.make_pose(np.eye(3), [0, 0, 0])
    angle = np.radians(10)
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    est = g.make_pose(R, [0, 0, 0])
    est[:3, 3] = -R @ np.array([0.3, 0.0, 0.4])  # centre at (0.3, 0, 0.4): 0.5 m from the origin
    rot, trans = g.pose_errors(est, gt)
    assert rot == pytest.approx(10.0, abs=1e-9)
    assert trans == pytest.approx(0.5, abs=1e-12)


def test_relative_viewpoint_of_a_pure_yaw():
    a = np.eye(4)
    angle = np.radians(30)
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    b = g.make_pose(R, [0, 0, 0])
    K1 = g.intrinsics_matrix(500, 500, 0, 0)
    K2 = g.intrinsics_matrix(520, 520, 0, 0)
    stats = g.relative_viewpoint(a, b, K1, K2)
    assert stats["abs_dry_deg"] == pytest.approx(30)
    assert stats["abs_dtheta_deg"] == pytest.approx(30)
    assert stats["abs_drx_deg"] == pytest.approx(0, abs=1e-9) and stats["abs_drz_deg"] == pytest.approx(0, abs=1e-9)
    assert stats["abs_df_px"] == pytest.approx(20)
    assert g.viewpoint_summary([stats, stats])["abs_dtheta_deg"] == pytest.approx(30)


@pytest.mark.parametrize(
    "matrix, fragment",
    [
        (np.eye(3), "shape"),
        (np.eye(4) + np.array([[0, 0, 0, 0]] * 3 + [[0, 0, 0.5, 0]]), "last row"),
        (np.diag([1.0, 2.0, 1.0, 1.0]), "orthonormal"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "reflection"),
        (np.full((4, 4), np.inf), "inf"),
    ],
)
def test_rigidity_problems_are_named(matrix, fragment):
    assert fragment in g.rigidity_problem(matrix)


def test_rigid_pose_passes():
    assert g.rigidity_problem(g.make_pose(g.qvec_to_rotmat([0.3, 0.1, 0.2, 0.9]), [1, 2, 3])) is None


def test_the_default_network_size_is_the_weights_height_at_the_images_aspect():
    from neurhal_loc.geometry import default_network_size

    assert default_network_size((640, 480), (256, 192), 8) == (256, 192)  # the training height
    assert default_network_size((640, 480), (256, 192), 8, 288) == (384, 288)  # the checkpoint's own height
    assert default_network_size((1920, 1080), None, 8, 288) == (512, 288)  # widths rounded to the stride
    assert default_network_size((320, 240), (256, 192), 8, 288) == (320, 240)  # never above the image's own height
