"""Bag I/O: a write → read round trip of every message type a vehicle log uses, and malformed input."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from agcnn.labelling import rosio
from agcnn.labelling.config import Topics, load_topics


def _roundtrip(tmp_path, storage):
    points = np.array([[1.0, 2.0, 3.0, 0.5], [np.nan, np.nan, np.nan, 0.0], [-4.0, 5.5, -1.9, 1.0]], np.float32)
    k = np.array([[600.0, 0, 964], [0, 600.0, 604], [0, 0, 1]])
    d = np.array([0.1, -0.02, 0.003, -0.0004])
    boxes, scores = np.array([[100.5, 200.0, 30.0, 80.0], [1500.0, 700.0, 40.0, 100.0]]), np.array([0.9, 0.35])
    camera = np.eye(4)
    camera[:3, :3] = Rotation.from_euler("xyz", [-90, 0, -90], degrees=True).as_matrix()
    camera[:3, 3] = [0.5, 0.1, 1.6]
    bag = tmp_path / "bag"
    with rosio.BagWriter(bag, storage=storage) as writer:
        writer.write("/velodyne_points", 100, rosio.pointcloud2(100, "velodyne", points))
        writer.write("/camera_0/camera_info", 120, rosio.camera_info(120, "camera_0", k, d, 1928, 1208))
        writer.write("/camera_0/detections", 120, rosio.detections(120, "camera_0", boxes, scores))
        writer.write("/odom", 3_000_000_007, rosio.odometry(3_000_000_007, 1.5, -2.0, 2.5, vx=1.0))
        writer.write("/tf_static", 0, rosio.tf_message(0, [("base_link", "camera_0", camera)]))
    with rosio.BagReader(bag) as reader:
        assert reader.topics["/camera_0/detections"] == "vision_msgs/msg/Detection2DArray"
        assert reader.count("/odom") == 1
        got = {topic: (t, m) for topic, t, m in reader.messages(reader.topics)}
    cloud = got["/velodyne_points"][1]
    assert not cloud.is_dense and cloud.header.frame_id == "velodyne" and rosio.stamp_ns(cloud.header) == 100
    np.testing.assert_array_equal(rosio.read_pointcloud2(cloud), points)
    model = rosio.read_camera_info(got["/camera_0/camera_info"][1])
    np.testing.assert_array_equal(model.k, k)
    np.testing.assert_array_equal(model.d, d)
    assert (model.width, model.height, model.frame_id) == (1928, 1208, "camera_0")
    got_boxes, got_scores, classes = rosio.read_detections(got["/camera_0/detections"][1])
    np.testing.assert_array_equal(got_boxes, boxes)
    np.testing.assert_array_equal(got_scores, scores)
    assert classes == ["person", "person"]
    t, odom = got["/odom"]
    assert t == 3_000_000_007 and rosio.stamp_ns(odom.header) == t and odom.child_frame_id == "base_link"
    np.testing.assert_allclose(rosio.read_odometry(odom), (1.5, -2.0, 2.5))
    parent, matrix = rosio.read_tf(got["/tf_static"][1])["camera_0"]
    assert parent == "base_link"
    np.testing.assert_allclose(matrix, camera, atol=1e-12)


def test_roundtrip_sqlite3(tmp_path):
    _roundtrip(tmp_path, "sqlite3")


def test_roundtrip_mcap(tmp_path):
    _roundtrip(tmp_path, "mcap")


def test_pointcloud_other_layout():
    """A cloud with extra fields and a 32-byte point step (as real Velodyne drivers write: ring, time)."""
    cloud = rosio.pointcloud2(0, "velodyne", np.arange(8, dtype=np.float32).reshape(2, 4))
    raw = np.zeros((2, 32), np.uint8)
    raw[:, :16] = np.asarray(cloud.data).reshape(2, 16)
    cloud.point_step, cloud.row_step, cloud.data = 32, 64, raw.reshape(-1)
    np.testing.assert_array_equal(rosio.read_pointcloud2(cloud), np.arange(8).reshape(2, 4))
    cloud.fields[1].offset = 2  # y overlapping x: numbers made of two fields' bytes
    with pytest.raises(rosio.BagError, match="field x at offset 0 overlaps field y at offset 2"):
        rosio.read_pointcloud2(cloud, "/velodyne_points")
    cloud.fields[1].offset, cloud.fields[3].offset = 4, 30  # intensity running past the 32-byte point
    with pytest.raises(rosio.BagError, match="field intensity at offset 30 does not fit point_step 32"):
        rosio.read_pointcloud2(cloud, "/velodyne_points")
    cloud.fields[3].offset = 12
    cloud.fields = cloud.fields[:3]
    with pytest.raises(rosio.BagError, match="intensity"):
        rosio.read_pointcloud2(cloud, "/velodyne_points")


def test_bad_input(tmp_path):
    info = rosio.camera_info(0, "camera_0", np.eye(3), np.zeros(4), 1928, 1208)
    info.distortion_model = "plumb_bob"
    with pytest.raises(rosio.BagError, match=r"/camera_0/camera_info.*plumb_bob"):
        rosio.read_camera_info(info, "/camera_0/camera_info")
    uncalibrated = rosio.camera_info(0, "camera_0", np.zeros((3, 3)), np.zeros(4), 1928, 1208)
    with pytest.raises(rosio.BagError, match="not calibrated"):
        rosio.read_camera_info(uncalibrated)
    good = np.array([[900.0, 0, 960], [0, 900, 600], [0, 0, 1]])
    assert rosio.read_camera_info(rosio.camera_info(0, "camera_0", good, np.zeros(4), 1928, 1208)).k[0, 0] == 900
    skewed, scaled = good.copy(), 2 * good  # a skew OpenCV's fisheye model would drop; a homogeneous scale of 2
    skewed[0, 1] = 5.0
    for k in (skewed, scaled):
        with pytest.raises(rosio.BagError, match=r"is not \[fx, 0, cx, 0, fy, cy, 0, 0, 1\]"):
            rosio.read_camera_info(rosio.camera_info(0, "camera_0", k, np.zeros(4), 1928, 1208))
    tiny = good.copy()
    tiny[0, 0] = 1e-300  # before: overflow warnings and every box projected to infinity
    with pytest.raises(rosio.BagError, match=r"fx = 1e-300, fy = 900 px are outside \[1, 1e\+06\]"):
        rosio.read_camera_info(rosio.camera_info(0, "camera_0", tiny, np.zeros(4), 1928, 1208))
    with rosio.BagWriter(tmp_path / "bag") as writer:
        writer.write("/odom", 1, rosio.odometry(1, 0, 0, 0))
    with rosio.BagReader(tmp_path / "bag") as reader:
        with pytest.raises(rosio.BagError, match=r"/velodyne_points.*not in the bag"):
            reader.require("/velodyne_points", "sensor_msgs/msg/PointCloud2")
        with pytest.raises(rosio.BagError, match="/odom has type nav_msgs/msg/Odometry"):
            reader.require("/odom", "sensor_msgs/msg/PointCloud2")
    with pytest.raises(rosio.BagError, match="not a readable ROS 2 bag"):
        rosio.BagReader(tmp_path / "missing")


def test_topics_toml(tmp_path):
    path = tmp_path / "topics.toml"
    path.write_text('lidar = "/points_raw"\ncameras = ["left", "right"]\n')
    topics = load_topics(path)
    assert topics.lidar == "/points_raw" and topics.odom == Topics().odom
    assert topics.detections_topic("left") == "/left/detections"
    path.write_text('lidr = "/points_raw"\n')
    with pytest.raises(ValueError, match=r"unknown key.*lidr"):
        load_topics(path)
    path.write_text('detections = "/detections"\n')
    with pytest.raises(ValueError, match="detections must contain"):
        load_topics(path)
    path.write_text('image = "/{camera}/{model}/image"\n')  # before: a KeyError once the bag was being read
    with pytest.raises(ValueError, match=r"image '/\{camera\}/\{model\}/image' may use only \{camera\}.*KeyError"):
        load_topics(path)


def test_a_transform_that_is_not_finite_or_has_no_rotation_names_the_frames():
    message = rosio.tf_message(5, [("base_link", "velodyne", np.eye(4))])
    transform = message.transforms[0].transform
    np.testing.assert_array_equal(rosio.read_tf(message)["velodyne"][1], np.eye(4))
    transform.translation.z = float("nan")
    with pytest.raises(rosio.BagError, match=r"/tf_static at t=5 ns, velodyne → base_link: the transform is not finite"):
        rosio.read_tf(message, "/tf_static at t=5 ns")
    transform.translation.z = 0.0
    transform.rotation.x = transform.rotation.y = transform.rotation.z = transform.rotation.w = 0.0
    with pytest.raises(rosio.BagError, match="zero quaternion"):  # before: scipy's "zero norm quaternions"
        rosio.read_tf(message)
