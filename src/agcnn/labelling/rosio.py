"""ROS 2 bag I/O with ``rosbags`` (no ROS install): the typestore, message builders and readers.

The ROS 2 Humble typestore lacks ``vision_msgs``; ``typestore()`` registers its 4.x
definitions. Builders take plain numbers / numpy arrays and return message objects; readers
turn messages back into numpy, checking what a labeller relies on (field layout, distortion
model, finite values) and naming the topic and time of anything malformed.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore
from scipy.spatial.transform import Rotation

from ..data import DataError

VISION_MSGS = {  # ROS 2 Humble vision_msgs 4.x
    "vision_msgs/msg/Point2D": "float64 x\nfloat64 y\n",
    "vision_msgs/msg/Pose2D": "vision_msgs/Point2D position\nfloat64 theta\n",
    "vision_msgs/msg/BoundingBox2D": "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose":
        "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/Detection2D":
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox2D bbox\nstring id\n",
    "vision_msgs/msg/Detection2DArray": "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n",
}

FLOAT32 = 7  # sensor_msgs/msg/PointField datatype
CLOUD_FIELDS = ("x", "y", "z", "intensity")


class BagError(DataError):
    """A bag that cannot be read as a vehicle log; the message names the bag, topic and time."""


@cache
def typestore() -> Typestore:
    """The ROS 2 Humble typestore with vision_msgs registered."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name, text in VISION_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def msg(msgtype: str, /, **values: Any) -> Any:
    """A message object of type ``msgtype`` (e.g. ``"std_msgs/msg/Header"``)."""
    return typestore().types[msgtype](**values)


# --- builders ------------------------------------------------------------------------------------

def header(stamp_ns: int, frame_id: str) -> Any:
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return msg("std_msgs/msg/Header", stamp=msg("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec),
               frame_id=frame_id)


def stamp_ns(message_header: Any) -> int:
    """Nanoseconds of a header's stamp."""
    return int(message_header.stamp.sec) * 1_000_000_000 + int(message_header.stamp.nanosec)


def pointcloud2(stamp: int, frame_id: str, points: np.ndarray) -> Any:
    """PointCloud2 of (N, 4) x, y, z, intensity as FLOAT32, point_step 16; is_dense false when any NaN."""
    data = np.ascontiguousarray(points, dtype="<f4")
    if data.ndim != 2 or data.shape[1] != 4:
        raise ValueError(f"points must be (N, 4), got {points.shape}")
    field_msgs = [msg("sensor_msgs/msg/PointField", name=n, offset=4 * i, datatype=FLOAT32, count=1)
                  for i, n in enumerate(CLOUD_FIELDS)]
    return msg("sensor_msgs/msg/PointCloud2", header=header(stamp, frame_id), height=1, width=len(data),
               fields=field_msgs, is_bigendian=False, point_step=16, row_step=16 * len(data),
               data=data.view(np.uint8).reshape(-1), is_dense=bool(np.isfinite(data).all()))


def camera_info(stamp: int, frame_id: str, k: np.ndarray, d: np.ndarray, width: int, height: int) -> Any:
    """CameraInfo with the equidistant (Kannala–Brandt) model: k 3x3, d = [k1, k2, k3, k4]."""
    k = np.asarray(k, dtype=np.float64).reshape(3, 3)
    p = np.hstack([k, np.zeros((3, 1))])
    roi = msg("sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return msg("sensor_msgs/msg/CameraInfo", header=header(stamp, frame_id), height=int(height), width=int(width),
               distortion_model="equidistant", d=np.asarray(d, dtype=np.float64).reshape(4),
               k=k.reshape(9), r=np.eye(3).reshape(9), p=p.reshape(12), binning_x=0, binning_y=0, roi=roi)


def detections(stamp: int, frame_id: str, boxes: np.ndarray, scores: np.ndarray, class_id: str = "person") -> Any:
    """Detection2DArray from (N, 4) boxes (centre x, centre y, width, height in pixels) and (N,) scores."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    zero_pose = msg("geometry_msgs/msg/PoseWithCovariance", pose=pose(0.0, 0.0, 0.0, 0.0), covariance=np.zeros(36))
    items = []
    for (cx, cy, w, h), score in zip(boxes.tolist(), np.asarray(scores, dtype=np.float64).tolist()):
        hypothesis = msg("vision_msgs/msg/ObjectHypothesisWithPose",
                         hypothesis=msg("vision_msgs/msg/ObjectHypothesis", class_id=class_id, score=score),
                         pose=zero_pose)
        bbox = msg("vision_msgs/msg/BoundingBox2D", size_x=w, size_y=h,
                   center=msg("vision_msgs/msg/Pose2D", position=msg("vision_msgs/msg/Point2D", x=cx, y=cy), theta=0.0))
        items.append(msg("vision_msgs/msg/Detection2D", header=header(stamp, frame_id), results=[hypothesis],
                         bbox=bbox, id=""))
    return msg("vision_msgs/msg/Detection2DArray", header=header(stamp, frame_id), detections=items)


def quaternion(rotation: np.ndarray) -> Any:
    """geometry_msgs Quaternion of a 3x3 rotation matrix."""
    x, y, z, w = Rotation.from_matrix(rotation).as_quat()
    return msg("geometry_msgs/msg/Quaternion", x=float(x), y=float(y), z=float(z), w=float(w))


def pose(x: float, y: float, z: float, yaw: float) -> Any:
    position = msg("geometry_msgs/msg/Point", x=float(x), y=float(y), z=float(z))
    return msg("geometry_msgs/msg/Pose", position=position,
               orientation=quaternion(Rotation.from_euler("z", yaw).as_matrix()))


def odometry(stamp: int, x: float, y: float, yaw: float, vx: float = 0.0, vy: float = 0.0, yaw_rate: float = 0.0,
             frame_id: str = "map", child_frame_id: str = "base_link") -> Any:
    """Odometry of a planar vehicle pose (z = 0) with its velocity in the child (body) frame."""
    covariance = np.diag([0.01, 0.01, 1e-6, 1e-6, 1e-6, 1e-4]).reshape(36)
    twist = msg("geometry_msgs/msg/Twist", linear=msg("geometry_msgs/msg/Vector3", x=float(vx), y=float(vy), z=0.0),
                angular=msg("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=float(yaw_rate)))
    return msg("nav_msgs/msg/Odometry", header=header(stamp, frame_id), child_frame_id=child_frame_id,
               pose=msg("geometry_msgs/msg/PoseWithCovariance", pose=pose(x, y, 0.0, yaw), covariance=covariance),
               twist=msg("geometry_msgs/msg/TwistWithCovariance", twist=twist, covariance=covariance))


def tf_message(stamp: int, transforms: Iterable[tuple[str, str, np.ndarray]]) -> Any:
    """TFMessage from (parent, child, 4x4 transform child → parent) triples."""
    items = []
    for parent, child, matrix in transforms:
        matrix = np.asarray(matrix, dtype=np.float64)
        translation = msg("geometry_msgs/msg/Vector3", x=float(matrix[0, 3]), y=float(matrix[1, 3]), z=float(matrix[2, 3]))
        transform = msg("geometry_msgs/msg/Transform", translation=translation, rotation=quaternion(matrix[:3, :3]))
        items.append(msg("geometry_msgs/msg/TransformStamped", header=header(stamp, parent), child_frame_id=child,
                         transform=transform))
    return msg("tf2_msgs/msg/TFMessage", transforms=items)


# --- readers -------------------------------------------------------------------------------------

def read_pointcloud2(message: Any, where: str = "") -> np.ndarray:
    """(N, 4) float32 x, y, z, intensity of a PointCloud2 with FLOAT32 fields at any offsets / point_step."""
    offsets = {f.name: (f.offset, f.datatype) for f in message.fields}
    missing = [n for n in CLOUD_FIELDS if n not in offsets]
    if missing:
        raise BagError(f"{where}: PointCloud2 lacks field(s) {missing} (has {sorted(offsets)})")
    if any(offsets[n][1] != FLOAT32 for n in CLOUD_FIELDS):
        raise BagError(f"{where}: PointCloud2 fields x, y, z, intensity must be FLOAT32")
    count = int(message.width) * int(message.height)
    step = int(message.point_step)
    spans = sorted((offsets[n][0], n) for n in CLOUD_FIELDS)  # each FLOAT32 field: 4 bytes from its offset
    for (start, name), (following, other) in zip(spans, [*spans[1:], (step, "the point's end")], strict=True):
        if start < 0 or start + 4 > following:
            why = (f"does not fit point_step {step}" if other == "the point's end"
                   else f"overlaps field {other} at offset {following}")
            raise BagError(f"{where}: PointCloud2 field {name} at offset {start} {why}")
    raw = np.asarray(message.data, dtype=np.uint8)
    if message.row_step * message.height != len(raw) or count * step > len(raw):
        raise BagError(f"{where}: PointCloud2 data has {len(raw)} bytes, expected {count} points × {step}")
    order = ">" if message.is_bigendian else "<"
    dtype = np.dtype({"names": list(CLOUD_FIELDS), "formats": [order + "f4"] * 4,
                      "offsets": [offsets[n][0] for n in CLOUD_FIELDS], "itemsize": step})
    rows = raw.reshape(int(message.height), int(message.row_step))[:, : int(message.width) * step]
    records = np.frombuffer(np.ascontiguousarray(rows).tobytes(), dtype=dtype)
    return np.stack([records[n].astype(np.float32) for n in CLOUD_FIELDS], -1)


@dataclass(frozen=True)
class CameraModel:
    """A fisheye camera's calibration from CameraInfo."""

    k: np.ndarray  # (3, 3)
    d: np.ndarray  # (4,) k1..k4 of the equidistant model
    width: int
    height: int
    frame_id: str


FOCAL_RANGE = (1.0, 1e6)  # focal lengths in pixels a camera_info may give


def read_camera_info(message: Any, where: str = "") -> CameraModel:
    if message.distortion_model != "equidistant":
        raise BagError(f"{where}: distortion_model {message.distortion_model!r}, expected 'equidistant'")
    k, d = np.asarray(message.k, dtype=np.float64).reshape(3, 3), np.asarray(message.d, dtype=np.float64)
    if len(d) != 4:
        raise BagError(f"{where}: equidistant model needs 4 distortion coefficients, got {len(d)}")
    if not (np.isfinite(k).all() and np.isfinite(d).all()) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise BagError(f"{where}: camera not calibrated (k = {k.reshape(-1).tolist()})")
    if k[0, 1] != 0 or k[1, 0] != 0 or k[2, 0] != 0 or k[2, 1] != 0 or k[2, 2] != 1:  # OpenCV's fisheye reads none
        raise BagError(f"{where}: k = {k.reshape(-1).tolist()} is not [fx, 0, cx, 0, fy, cy, 0, 0, 1]: a skew or a "
                       "scaled last row would be ignored by the projection")
    if not (FOCAL_RANGE[0] <= k[0, 0] <= FOCAL_RANGE[1] and FOCAL_RANGE[0] <= k[1, 1] <= FOCAL_RANGE[1]):
        raise BagError(f"{where}: focal lengths fx = {k[0, 0]:.6g}, fy = {k[1, 1]:.6g} px are outside "
                       f"[{FOCAL_RANGE[0]:g}, {FOCAL_RANGE[1]:g}]: k is not in pixels")
    if message.width <= 0 or message.height <= 0:
        raise BagError(f"{where}: image size {message.width}x{message.height}")
    # k and the size describe the full-resolution sensor: binned or cropped images and their boxes are in other pixels
    roi = message.roi
    full = (roi.x_offset, roi.y_offset) == (0, 0) and (roi.width, roi.height) in ((0, 0), (message.width, message.height))
    if message.binning_x > 1 or message.binning_y > 1 or not full:
        raise BagError(f"{where}: binning {message.binning_x}x{message.binning_y}, region of interest "
                       f"({roi.x_offset}, {roi.y_offset}, {roi.width}x{roi.height}): images and boxes of a binned or "
                       "cropped camera are not in the pixels of its k; record the full-resolution camera_info and "
                       "images, or rescale k")
    return CameraModel(k=k, d=d, width=int(message.width), height=int(message.height), frame_id=message.header.frame_id)


MAX_DETECTIONS = 1000  # boxes in one camera frame; more is a detector's output before non-maximum suppression


def read_detections(message: Any, where: str = "") -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(N, 4) boxes (centre x, centre y, width, height), (N,) scores of each first hypothesis, and class ids; a
    non-finite box or score comes through as it is (the pipeline rejects that detection, not the log). More than
    ``MAX_DETECTIONS`` boxes is a BagError: each box costs a frustum mask over the sweep."""
    if len(message.detections) > MAX_DETECTIONS:
        raise BagError(f"{where}: {len(message.detections)} detections in one frame, more than {MAX_DETECTIONS}: "
                       "boxes before non-maximum suppression? label from the detector's filtered output")
    boxes = np.array([[d.bbox.center.position.x, d.bbox.center.position.y, d.bbox.size_x, d.bbox.size_y]
                      for d in message.detections], dtype=np.float64).reshape(-1, 4)
    if any(not d.results for d in message.detections):
        raise BagError(f"{where}: a Detection2D without results (no class / score)")
    scores = np.array([d.results[0].hypothesis.score for d in message.detections], dtype=np.float64)
    classes = [d.results[0].hypothesis.class_id for d in message.detections]
    return boxes, scores, classes


def yaw_of(q: Any) -> float:
    return float(np.arctan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z)))


def read_odometry(message: Any) -> tuple[float, float, float]:
    """x, y and yaw of an Odometry's pose."""
    p = message.pose.pose
    return float(p.position.x), float(p.position.y), yaw_of(p.orientation)


def transform_matrix(transform: Any, where: str = "") -> np.ndarray:
    """4x4 matrix of a geometry_msgs Transform; a non-finite number or a zero quaternion is a BagError."""
    q, t = transform.rotation, transform.translation
    quaternion, translation = [q.x, q.y, q.z, q.w], [t.x, t.y, t.z]
    if not np.isfinite([*quaternion, *translation]).all():
        raise BagError(f"{where}: the transform is not finite (translation {translation}, rotation {quaternion})")
    if np.linalg.norm(quaternion) < 1e-6:
        raise BagError(f"{where}: the transform's rotation is a zero quaternion {quaternion} (no rotation at all)")
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_quat(quaternion).as_matrix()
    matrix[:3, 3] = translation
    return matrix


def read_tf(message: Any, where: str = "") -> dict[str, tuple[str, np.ndarray]]:
    """child frame → (parent frame, 4x4 transform child → parent) of a TFMessage (``where``: its topic and time)."""
    return {t.child_frame_id: (t.header.frame_id,
                               transform_matrix(t.transform, f"{where}, {t.child_frame_id} → {t.header.frame_id}"))
            for t in message.transforms}


# --- bags ----------------------------------------------------------------------------------------

class BagWriter:
    """Writes messages to a new ROS 2 bag directory (sqlite3 or mcap), adding each topic on first use."""

    def __init__(self, path: str | os.PathLike, storage: str = "sqlite3") -> None:
        plugins = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}
        if storage not in plugins:
            raise ValueError(f"storage must be one of {sorted(plugins)}, got {storage!r}")
        self._writer = Writer(Path(path), version=8, storage_plugin=plugins[storage])
        self._connections: dict[str, Any] = {}

    def __enter__(self) -> BagWriter:
        self._writer.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self._writer.close()

    def write(self, topic: str, time_ns: int, message: Any) -> None:
        if topic not in self._connections:
            self._connections[topic] = self._writer.add_connection(topic, message.__msgtype__, typestore=typestore())
        self._writer.write(self._connections[topic], int(time_ns), typestore().serialize_cdr(message, message.__msgtype__))


class BagReader:
    """Reads a ROS 2 bag directory; ``messages`` yields (topic, log time ns, message) in log-time order."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        try:
            self._reader = Reader(self.path)
        except Exception as error:  # rosbags raises several types for a missing / malformed bag
            if (self.path / "index.json").is_file():  # what simulate-log writes for several logs
                raise BagError(f"{self.path}: a folder of logs (its index.json lists them), not one log: label each "
                               "<log>/ in it") from None
            raise BagError(f"{self.path}: not a readable ROS 2 bag: {error}") from None

    def __enter__(self) -> BagReader:
        self._reader.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self._reader.close()

    @property
    def topics(self) -> dict[str, str]:
        """topic → message type."""
        return {c.topic: c.msgtype for c in self._reader.connections}

    def count(self, topic: str) -> int:
        return sum(c.msgcount for c in self._reader.connections if c.topic == topic)

    def require(self, topic: str, msgtype: str) -> None:
        """Raise a BagError unless ``topic`` is in the bag with type ``msgtype``."""
        found = self.topics.get(topic)
        if found is None:
            raise BagError(f"{self.path}: topic {topic} ({msgtype}) not in the bag; it has {sorted(self.topics)}")
        if found != msgtype:
            raise BagError(f"{self.path}: topic {topic} has type {found}, expected {msgtype}")

    def messages(self, topics: Iterable[str]) -> Iterator[tuple[str, int, Any]]:
        wanted = set(topics)
        connections = [c for c in self._reader.connections if c.topic in wanted]
        store = typestore()
        for connection in connections:
            if connection.msgtype not in store.types:
                raise BagError(f"{self.path}: topic {connection.topic} has unknown message type {connection.msgtype}")
        for connection, time_ns, raw in self._reader.messages(connections=connections):
            try:
                message = store.deserialize_cdr(raw, connection.msgtype)
            except Exception as error:  # a truncated or mistyped payload
                raise BagError(f"{self.path}: topic {connection.topic} at t={time_ns} ns: cannot decode: {error}") from None
            yield connection.topic, time_ns, message
