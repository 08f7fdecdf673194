"""Time association, fisheye projection and the frustum's cluster: hand-computed cases and OpenCV round trips."""

import math

import cv2
import numpy as np
import pytest

from agcnn.data import DataError
from agcnn.labelling.clustering import ClusterConfig, best_cluster, cluster_labels
from agcnn.labelling.projection import Camera, ground_points, in_boxes, pixel_rays, project
from agcnn.labelling.sync import check_gaps, check_increasing, check_rate, nearest

K = np.array([[600.0, 0, 964], [0, 600.0, 604], [0, 0, 1]])
D = np.array([0.05, -0.01, 0.002, -0.0005])
OPTICAL = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # columns: optical x, y, z in base_link (right, down, fwd)


def camera(d: np.ndarray = D, height: float = 1.6) -> Camera:
    pose = np.eye(4)
    pose[:3, :3] = OPTICAL
    pose[:3, 3] = [0.0, 0.0, height]
    return Camera("front", K, d, 1928, 1208, pose)


def test_nearest_frame_and_bound():
    frames = np.array([0, 33, 67, 100, 133, 167, 300])  # a 30 Hz camera that drops frames after 167
    sweeps = np.array([-60, -10, 16, 17, 100, 240, 260, 400])
    assert nearest(sweeps, frames, 50).tolist() == [-1, 0, 0, 1, 3, -1, 6, -1]
    assert nearest(sweeps, np.zeros(0, dtype=np.int64), 50).tolist() == [-1] * len(sweeps)
    assert nearest(np.array([5]), np.array([0]), 50).tolist() == [0]


def test_backwards_time_names_topic_and_time():
    check_increasing(np.array([1, 2, 3]), "/velodyne_points")
    with pytest.raises(DataError, match=r"/velodyne_points.*t=2 ns"):
        check_increasing(np.array([1, 3, 2]), "/velodyne_points")


def test_a_stamp_from_an_unset_clock_or_a_too_fast_lidar_is_named():
    second = 1_000_000_000
    check_gaps(np.array([0, 600 * second]), "/odom")  # ten minutes: still one log
    with pytest.raises(DataError, match=r"/odom: timestamps jump by 1\.7e\+09 s at t=1700000000000000000 ns, after t=0"):
        check_gaps(np.array([0, 1_700_000_000 * second, 1_700_000_000 * second + 1]), "/odom")
    ten_hz = np.arange(21) * (second // 10)
    check_rate(ten_hz, 10.0, "/velodyne_points")
    check_rate(ten_hz[:2] // 4, 10.0, "/velodyne_points")  # two sweeps: no interval to judge by yet
    with pytest.raises(DataError, match=r"/velodyne_points: the sweeps come every 50 ms \(20 Hz.*one sweep in 2"):
        check_rate(ten_hz // 2, 10.0, "/velodyne_points")
    check_rate(ten_hz * 3 // 4 + 1, 10.0, "/velodyne_points")  # 13.3 Hz: every frame still gets its own sweep


def test_projection_matches_hand_computed_equidistant_model():
    # a point 1 m ahead, 1 m to the left and 0.5 m below the camera (base_link: x fwd, y left, z up)
    point = np.array([[1.0, 1.0, 1.1]])
    x, y, z = -1.0, 0.5, 1.0  # optical frame
    r = math.hypot(x, y)
    theta = math.atan2(r, z)
    theta_d = theta * (1 + D[0] * theta**2 + D[1] * theta**4 + D[2] * theta**6 + D[3] * theta**8)
    expected = [K[0, 0] * theta_d * x / r + K[0, 2], K[1, 1] * theta_d * y / r + K[1, 2]]
    uv, inside = project(point, camera())
    np.testing.assert_allclose(uv[0], expected, atol=1e-6)
    assert inside[0]
    # without distortion a point on the optical axis lands on the principal point, behind the camera nowhere
    uv, inside = project(np.array([[5.0, 0.0, 1.6], [-5.0, 0.0, 1.6]]), camera(np.zeros(4)))
    np.testing.assert_allclose(uv[0], K[:2, 2], atol=1e-9)
    assert inside.tolist() == [True, False]


def test_projection_round_trips_through_opencv_undistortion():
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(2, 30, 200), rng.uniform(-20, 20, 200), rng.uniform(0, 2, 200)])
    cam = camera()
    uv, inside = project(points, cam)
    rays = pixel_rays(uv[inside], cam)
    direction = points[inside] - cam.base_from_camera[:3, 3]
    np.testing.assert_allclose(rays, direction / np.linalg.norm(direction, axis=1, keepdims=True), atol=1e-5)
    normalised = cv2.fisheye.undistortPoints(uv[inside][:, None], K, D)[:, 0]
    cam_points = (points[inside] - cam.base_from_camera[:3, 3]) @ OPTICAL
    np.testing.assert_allclose(normalised, cam_points[:, :2] / cam_points[:, 2:], atol=1e-5)


def test_foot_pixel_meets_ground_under_the_point():
    cam = camera()
    feet = np.array([[8.0, 2.0, 0.0], [15.0, -4.0, 0.0]])
    uv, _ = project(feet, cam)
    np.testing.assert_allclose(ground_points(uv, cam), feet[:, :2], atol=1e-4)
    assert np.isnan(ground_points(np.array([[964.0, 100.0]]), cam)).all()  # above the horizon


def test_in_boxes():
    uv = np.array([[10.0, 10.0], [50.0, 50.0], [np.nan, np.nan]])
    boxes = np.array([[10.0, 10.0, 4.0, 4.0], [40.0, 40.0, 30.0, 30.0]])
    assert in_boxes(uv, np.array([True, True, False]), boxes).tolist() == [[True, False, False], [False, True, False]]


def body(rng: np.random.Generator, centre: tuple[float, float], count: int, radius: float = 0.2) -> np.ndarray:
    angle = rng.uniform(0, 2 * np.pi, count)
    return np.column_stack([centre[0] + radius * np.cos(angle), centre[1] + radius * np.sin(angle),
                            rng.uniform(0.2, 1.7, count)])


def test_dbscan_picks_the_pedestrian_not_the_wall_behind_or_the_pole_in_front():
    """A frustum holding a pole at 4 m, the pedestrian at 10 m and a wall at 14 m: the foot point picks 10 m."""
    rng = np.random.default_rng(1)
    person = body(rng, (10.0, 0.5), 60)
    pole = body(rng, (4.0, 0.3), 30, radius=0.05)
    wall = np.column_stack([np.full(200, 14.0), rng.uniform(-1.5, 1.5, 200), rng.uniform(0.2, 3, 200)])
    points = np.concatenate([pole, person, wall])
    config = ClusterConfig()
    labels = cluster_labels(points[:, :2], config)
    assert len(set(labels[30:90].tolist())) == 1 and labels[30] >= 0
    chosen, reason = best_cluster(points, labels, foot=np.array([9.5, 0.45]), sensor=np.zeros(2), config=config)
    assert reason == "" and chosen == labels[30]
    np.testing.assert_allclose(np.median(points[labels == chosen, :2], axis=0), [10.0, 0.5], atol=0.15)
    # nothing where the box stands: no cluster is accepted
    others = np.r_[0:30, 90:290]
    _, reason = best_cluster(points[others], labels[others], np.array([9.5, 0.45]), np.zeros(2), config)
    assert reason == "no_cluster_at_box"
    # the box's bottom out of the image: the cluster with most points (the wall)
    assert best_cluster(points, labels, np.full(2, np.nan), np.zeros(2), config)[0] == labels[100]
    assert best_cluster(np.zeros((0, 3)), np.zeros(0), np.array([9.5, 0.45]), np.zeros(2), config)[1] == "no_lidar_points"
