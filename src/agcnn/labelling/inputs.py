"""A vehicle log's small topics in memory: calibrated cameras with their detections, the pose track and the
lidar's mounting; the lidar sweeps themselves are streamed by the pipeline. With ``from_images`` the
detections are not read: the pipeline runs a detector on the camera images it streams beside the sweeps."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from .config import Topics
from .detector import COMPRESSED_IMAGE, IMAGE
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
    """One camera: its calibration and, per image, the detections (boxes (n, 4), scores (n,), class ids);
    no images when they come from a detector on the streamed images (``topic`` is then the image topic)."""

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
    odometry_dropped: int = 0  # odometry messages with a non-finite pose or a zero quaternion, left out of the poses
    world_frame: str = "map"  # the odometry's frame (its header's frame_id): what the labels' x, y are in


def _calibration(info: Any) -> tuple:
    """What a CameraInfo says about the camera's projection, comparable between messages."""
    return (tuple(info.k), tuple(info.d), int(info.width), int(info.height), info.distortion_model,
            info.header.frame_id)


def _chain(tf: dict[str, tuple[str, np.ndarray]], frame: str, base: str, where: str) -> np.ndarray:
    """4x4 transform frame → base through the static transforms."""
    matrix, current, path = np.eye(4), frame, [frame]
    while current != base:
        if current not in tf:
            raise BagError(f"{where}: no static transform from {frame!r} to {base!r} (stuck at {current!r})")
        parent, step = tf[current]
        matrix, current = step @ matrix, parent
        path.append(current)
        if current in path[:-1]:  # a frame named as its own ancestor: the chain never reaches the base
            raise BagError(f"{where}: the static transforms form a loop {' → '.join(path)}, never reaching {base!r}")
    return matrix


def require_images(reader: BagReader, topic: str) -> None:
    """Raise a BagError unless ``topic`` is in the bag as Image or CompressedImage."""
    found = reader.topics.get(topic)
    if found not in (IMAGE, COMPRESSED_IMAGE):
        raise BagError(f"{reader.path}: topic {topic} ({IMAGE} or {COMPRESSED_IMAGE}) "
                       + (f"has type {found}" if found else f"not in the bag; it has {sorted(reader.topics)}"))


def read_inputs(reader: BagReader, topics: Topics, from_images: bool = False) -> LogInputs:
    """Everything but the lidar sweeps; raises a BagError naming the topic (and time) of what is missing or bad.
    With ``from_images`` every camera needs its image topic and its detections topic is not read."""
    needed = {topics.lidar: CLOUD, topics.odom: ODOMETRY, topics.tf_static: TF}
    for camera in topics.cameras:
        needed[topics.camera_info_topic(camera)] = CAMERA_INFO
        if not from_images:
            needed[topics.detections_topic(camera)] = DETECTIONS
        else:
            require_images(reader, topics.image_topic(camera))
    for topic, msgtype in needed.items():
        reader.require(topic, msgtype)
    infos: dict[str, tuple[int, object]] = {}
    detections: dict[str, list[tuple[int, tuple[np.ndarray, np.ndarray, list[str]]]]] = {
        t: [] for t in needed if needed[t] == DETECTIONS}
    odom: list[tuple[int, float, float, float, tuple[float, float, float, float], str, str]] = []
    tf: dict[str, tuple[str, np.ndarray]] = {}
    detection_frames: dict[str, tuple[int, str]] = {}  # topic → (time, header.frame_id) of its first named frame
    lidar_frame = None
    for topic, time_ns, message in reader.messages([t for t in needed if t != topics.lidar]):
        if needed[topic] == CAMERA_INFO:
            read_camera_info(message, f"{topic} at t={time_ns} ns")  # uncalibrated or unusable: said as such
            first = infos.setdefault(topic, (time_ns, message))[1]
            if _calibration(message) != _calibration(first):  # the boxes would be projected with the first one
                raise BagError(f"{topic} at t={time_ns} ns: the calibration (k, d, size, distortion model or frame) "
                               f"differs from the log's first camera_info at t={infos[topic][0]} ns; one log needs "
                               "one calibration per camera")
        elif needed[topic] == DETECTIONS:
            t = stamp_ns(message.header)  # parsed as it streams: only the arrays are kept, not the decoded message
            detections[topic].append((t, read_detections(message, f"{topic} at t={t} ns")))
            if message.header.frame_id:  # an empty frame_id says nothing; a named one must stay the same
                seen = detection_frames.setdefault(topic, (t, message.header.frame_id))
                if seen[1] != message.header.frame_id:
                    raise BagError(f"{topic} at t={t} ns: detections in frame {message.header.frame_id!r}, but "
                                   f"those at t={seen[0]} ns are in {seen[1]!r}")
        elif needed[topic] == ODOMETRY:
            p = message.pose.pose
            q = p.orientation
            odom.append((stamp_ns(message.header), p.position.x, p.position.y, p.position.z, (q.x, q.y, q.z, q.w),
                         message.child_frame_id, message.header.frame_id))
        else:
            tf.update(read_tf(message, f"{topic} at t={time_ns} ns"))
    for _, _, message in reader.messages([topics.lidar]):
        lidar_frame = message.header.frame_id
        break
    if not odom:
        raise BagError(f"{reader.path}: topic {topics.odom} has no messages")
    for o in odom:  # one pose track in one world frame: a switch (a relocalised map, GPS) would be mixed silently
        if o[5:] != odom[0][5:]:
            raise BagError(f"{topics.odom} at t={o[0]} ns: the pose of {o[5]!r} in {o[6]!r}, but the log's first "
                           f"message gives {odom[0][5]!r} in {odom[0][6]!r}; one log needs one pair of frames")
    # a NaN pose, or a zero quaternion (no rotation at all), is a lost message, not the log's end
    finite = [o for o in odom if np.isfinite([*o[1:4], *o[4]]).all() and np.linalg.norm(o[4]) > 1e-6]
    if not finite:
        raise BagError(f"{reader.path}: topic {topics.odom} has no finite pose (with a non-zero quaternion)")
    dropped, odom = len(odom) - len(finite), finite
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
        if from_images:
            det_topic, frames = topics.image_topic(camera), []
        else:
            det_topic = topics.detections_topic(camera)
            frames = detections[det_topic]
            named = detection_frames.get(det_topic)
            if named is not None and named[1] != model.frame_id:  # another camera's boxes (swapped topics)
                raise BagError(f"{det_topic} at t={named[0]} ns: detections in frame {named[1]!r}, but camera "
                               f"{camera}'s camera_info is in {model.frame_id!r}")
        frame_times = np.array([t for t, _ in frames], dtype=np.int64)
        check_increasing(frame_times, det_topic)
        parsed = [p for _, p in frames]
        streams.append(DetectionStream(Camera(camera, model.k, model.d, model.width, model.height, pose), det_topic,
                                       frame_times, [p[0] for p in parsed], [p[1] for p in parsed],
                                       [p[2] for p in parsed]))
    if lidar_frame is None:
        raise BagError(f"{reader.path}: topic {topics.lidar} has no messages")
    base_from_lidar = _chain(tf, lidar_frame, base, f"{topics.tf_static} (lidar)")
    return LogInputs(streams, poses, base_from_lidar, lidar_frame, reader.count(topics.lidar), dropped, odom[0][6])
