"""Topic names of a vehicle log, with the defaults of the simulated logs, loadable from a small TOML file.

Example ``topics.toml`` (every key optional; ``{camera}`` is replaced by each camera's name)::

    lidar = "/points_raw"
    cameras = ["front_left", "front", "front_right"]
    detections = "/{camera}/yolo/detections"
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, fields

from ..data import DataError


@dataclass(frozen=True)
class Topics:
    """ROS 2 topics of one log; per-camera topics are patterns over the camera names."""

    lidar: str = "/velodyne_points"  # sensor_msgs/msg/PointCloud2, one message per sweep
    cameras: tuple[str, ...] = ("camera_0", "camera_1", "camera_2")
    camera_info: str = "/{camera}/camera_info"  # sensor_msgs/msg/CameraInfo, equidistant model
    detections: str = "/{camera}/detections"  # vision_msgs/msg/Detection2DArray
    image: str = "/{camera}/image_raw"  # sensor_msgs/msg/Image or CompressedImage, read with --detector or a classifier
    # with an image branch (patches)
    odom: str = "/odom"  # nav_msgs/msg/Odometry, vehicle pose in the world frame
    tf_static: str = "/tf_static"  # tf2_msgs/msg/TFMessage, sensor extrinsics
    tracks: str = "/agcnn/tracks"  # visualization_msgs/msg/MarkerArray written by the labeller

    def __post_init__(self) -> None:
        for name in ("lidar", "odom", "tf_static", "tracks", "camera_info", "detections", "image"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value.startswith("/"):
                raise DataError(f"topics: {name} must be an absolute topic name, got {value!r}")
        for name in ("camera_info", "detections", "image"):
            pattern = getattr(self, name)
            if "{camera}" not in pattern:
                raise DataError(f"topics: {name} must contain '{{camera}}', got {pattern!r}")
            try:  # any other field ({model}) or a lone brace would fail only once the bag is being read
                pattern.format(camera="camera")
            except (KeyError, IndexError, ValueError) as error:
                raise DataError(f"topics: {name} {pattern!r} may use only {{camera}} (write a literal brace as "
                                f"{{{{ or }}}}): {type(error).__name__}: {error}") from None
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise DataError(f"topics: cameras must be distinct names, got {self.cameras!r}")

    def camera_info_topic(self, camera: str) -> str:
        return self.camera_info.format(camera=camera)

    def detections_topic(self, camera: str) -> str:
        return self.detections.format(camera=camera)

    def image_topic(self, camera: str) -> str:
        return self.image.format(camera=camera)


def load_topics(path: str | os.PathLike | None) -> Topics:
    """Topics from a TOML file (defaults for missing keys); ``None`` gives the defaults."""
    if path is None:
        return Topics()
    try:
        with open(path, "rb") as handle:
            table = tomllib.load(handle)
    except (OSError, tomllib.TOMLDecodeError) as error:
        raise DataError(f"{path}: cannot read topics file: {error}") from None
    known = {f.name for f in fields(Topics)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise DataError(f"{path}: unknown key(s) {unknown}; known: {sorted(known)}")
    if "cameras" in table:
        if not isinstance(table["cameras"], list) or not all(isinstance(c, str) for c in table["cameras"]):
            raise DataError(f"{path}: cameras must be a list of strings")
        table["cameras"] = tuple(table["cameras"])
    for key, value in table.items():
        if key != "cameras" and not isinstance(value, str):
            raise DataError(f"{path}: {key} must be a string, got {value!r}")
    try:
        return Topics(**table)
    except DataError as error:
        raise DataError(f"{path}: {error}") from None
