"""A vehicle log's small topics in memory: calibrated cameras with their detections, the pose track and the
lidar's mounting; the lidar sweeps themselves are streamed by the pipeline. With an ``OnnxDetector`` the
detections come from running it on each camera's images instead of a Detection2DArray topic."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from .config import Topics
from .detector import COMPRESSED_IMAGE, IMAGE, OnnxDetector, read_image
from .projection import Camera
from .rosio import BagError, BagReader, read_camera_info, read_detections, read_tf, stamp_ns
from .sync import check_increasing
from .world import PoseTrack

CLOUD = "sensor_msgs/msg/PointCloud2"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
DETECTIONS = "vision_msgs/msg/Detection2DArray"
ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"


@dataclass
class DetectionStream:
    """One camera: its calibration and, per image, the detections (boxes (n, 4), scores (n,), class ids)."""

    camera: Camera
    topic: str
    times_ns: np.ndarray
    boxes: list[np.ndarray]
    scores: list[np.ndarray]
    classes: list[list[str]]


@dataclass
class LogInputs:
    cameras: list[DetectionStream]
    poses: PoseTrack
    base_from_lidar: np.ndarray  # 4x4
    lidar_frame: str
    sweeps: int


def _chain(tf: dict[str, tuple[str, np.ndarray]], frame: str, base: str, where: str) -> np.ndarray:
    """4x4 transform frame → base through the static transforms."""
    matrix, current = np.eye(4), frame
    while current != base:
        if current not in tf:
            raise BagError(f"{where}: no static transform from {frame!r} to {base!r} (stuck at {current!r})")
        parent, step = tf[current]
        matrix, current = step @ matrix, parent
    return matrix


def require_images(reader: BagReader, topic: str) -> None:
    """Raise a BagError unless ``topic`` is in the bag as Image or CompressedImage."""
    found = reader.topics.get(topic)
    if found not in (IMAGE, COMPRESSED_IMAGE):
        raise BagError(f"{reader.path}: topic {topic} ({IMAGE} or {COMPRESSED_IMAGE}) "
                       + (f"has type {found}" if found else f"not in the bag; it has {sorted(reader.topics)}"))


def detect(reader: BagReader, topic: str, detector: OnnxDetector, width: int, height: int, person: str,
           progress: bool) -> list[tuple[int, tuple[np.ndarray, np.ndarray, list[str]]]]:
    """(image time, (boxes, scores, classes)) of the detector on every image of ``topic``, with a progress bar."""
    frames = []
    bar = tqdm(reader.messages([topic]), total=reader.count(topic), desc=f"detector {topic}", unit="image",
               disable=not progress)
    for _, _, message in bar:
        t = stamp_ns(message.header)
        image = read_image(message, f"{topic} at t={t} ns")
        if image.shape[:2] != (height, width):
            raise BagError(f"{topic} at t={t} ns: image is {image.shape[1]}x{image.shape[0]}, "
                           f"its camera_info says {width}x{height}")
        found = detector(image)
        frames.append((t, (found.boxes, found.scores, [person] * len(found.scores))))
    return frames


def read_inputs(reader: BagReader, topics: Topics, detector: OnnxDetector | None = None, person: str = "person",
                progress: bool = False) -> LogInputs:
    """Everything but the lidar sweeps; raises a BagError naming the topic (and time) of what is missing or bad.
    With ``detector`` each camera's boxes come from its image topic (class ``person``), not its detections."""
    needed = {topics.lidar: CLOUD, topics.odom: ODOMETRY, topics.tf_static: TF}
    for camera in topics.cameras:
        needed[topics.camera_info_topic(camera)] = CAMERA_INFO
        if detector is None:
            needed[topics.detections_topic(camera)] = DETECTIONS
        else:
            require_images(reader, topics.image_topic(camera))
    for topic, msgtype in needed.items():
        reader.require(topic, msgtype)
    infos: dict[str, tuple[int, object]] = {}
    detections: dict[str, list[tuple[int, object]]] = {t: [] for t in needed if needed[t] == DETECTIONS}
    odom: list[tuple[int, float, float, float, tuple[float, float, float, float], str]] = []
    tf: dict[str, tuple[str, np.ndarray]] = {}
    lidar_frame = None
    for topic, time_ns, message in reader.messages([t for t in needed if t != topics.lidar]):
        if needed[topic] == CAMERA_INFO:
            infos.setdefault(topic, (time_ns, message))
        elif needed[topic] == DETECTIONS:
            detections[topic].append((stamp_ns(message.header), message))
        elif needed[topic] == ODOMETRY:
            p = message.pose.pose
            q = p.orientation
            odom.append((stamp_ns(message.header), p.position.x, p.position.y, p.position.z, (q.x, q.y, q.z, q.w),
                         message.child_frame_id))
        else:
            tf.update(read_tf(message))
    for _, _, message in reader.messages([topics.lidar]):
        lidar_frame = message.header.frame_id
        break
    if not odom:
        raise BagError(f"{reader.path}: topic {topics.odom} has no messages")
    base = odom[0][5]
    times = np.array([o[0] for o in odom], dtype=np.int64)
    poses = PoseTrack(times, np.array([o[1:4] for o in odom]), Rotation.from_quat([o[4] for o in odom]), topics.odom)
    streams = []
    for camera in topics.cameras:
        info_topic = topics.camera_info_topic(camera)
        if info_topic not in infos:
            raise BagError(f"{reader.path}: camera {camera} has no calibration: {info_topic} has no messages")
        time_ns, info = infos[info_topic]
        model = read_camera_info(info, f"{info_topic} at t={time_ns} ns")
        pose = _chain(tf, model.frame_id, base, f"{topics.tf_static} (camera {camera})")
        if detector is None:
            det_topic = topics.detections_topic(camera)
            frames = [(t, read_detections(m, f"{det_topic} at t={t} ns")) for t, m in detections[det_topic]]
        else:
            det_topic = topics.image_topic(camera)
            frames = detect(reader, det_topic, detector, model.width, model.height, person, progress)
        frame_times = np.array([t for t, _ in frames], dtype=np.int64)
        check_increasing(frame_times, det_topic)
        parsed = [p for _, p in frames]
        streams.append(DetectionStream(Camera(camera, model.k, model.d, model.width, model.height, pose), det_topic,
                                       frame_times, [p[0] for p in parsed], [p[1] for p in parsed],
                                       [p[2] for p in parsed]))
    if lidar_frame is None:
        raise BagError(f"{reader.path}: topic {topics.lidar} has no messages")
    base_from_lidar = _chain(tf, lidar_frame, base, f"{topics.tf_static} (lidar)")
    return LogInputs(streams, poses, base_from_lidar, lidar_frame, reader.count(topics.lidar))
