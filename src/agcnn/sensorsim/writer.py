"""Writes one simulated log: ``<log>/bag/`` (ROS 2 bag) and ``<log>/truth/`` (ground truth), as the
labelling contract (notes/LABELLING_CONTRACT.md) specifies.

truth/pedestrians.csv  time_ns,ped_id,x,y,visible,lidar_points,camera_visibility   one row per pedestrian per sweep
truth/posters.csv      poster_id,x,y,yaw,width,height
truth/detections.csv   time_ns,camera,cx,cy,w,h,score,source,source_id   what caused each published box
truth/meta.json        source, time step, sensor config, seed, counts
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..labelling import rosio
from ..labelling.config import Topics
from .cameras import CameraConfig, Detections
from .lidar import LidarConfig
from .raycast import NONE, PERSON, POSTER
from .scene import Scene

LIDAR_FRAME, BASE_FRAME, WORLD_FRAME = "velodyne", "base_link", "map"
SOURCES = {PERSON: "person", POSTER: "poster", NONE: "clutter"}


class LogWriter:
    """Streams a log's messages into its bag and collects the ground truth, written on close."""

    def __init__(self, log: Path, topics: Topics, lidar: LidarConfig, camera: CameraConfig, storage: str = "sqlite3") -> None:
        self.log, self.topics, self.lidar, self.camera = log, topics, lidar, camera
        (log / "truth").mkdir(parents=True)
        self.bag = rosio.BagWriter(log / "bag", storage=storage)
        self.pedestrians: list[np.ndarray] = []
        self.detections: list[list[Any]] = []

    def __enter__(self) -> LogWriter:
        self.bag.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.bag.__exit__(*exc)

    def static(self, stamp: int) -> None:
        """/tf_static: base_link → velodyne and base_link → camera_i."""
        lidar = np.eye(4)
        lidar[:3, 3] = self.lidar.mount
        transforms = [(BASE_FRAME, LIDAR_FRAME, lidar)]
        transforms += [(BASE_FRAME, name, m) for name, m in zip(self.topics.cameras, self.camera.extrinsics())]
        self.bag.write(self.topics.tf_static, stamp, rosio.tf_message(stamp, transforms))

    def odometry(self, stamp: int, pose: np.ndarray, velocity: np.ndarray) -> None:
        """pose (x, y, yaw) in the world frame, velocity (vx, vy, yaw rate) in the world frame."""
        c, s = np.cos(pose[2]), np.sin(pose[2])
        vx, vy = c * velocity[0] + s * velocity[1], -s * velocity[0] + c * velocity[1]
        message = rosio.odometry(stamp, float(pose[0]), float(pose[1]), float(pose[2]), vx=vx, vy=vy,
                                 yaw_rate=velocity[2], frame_id=WORLD_FRAME, child_frame_id=BASE_FRAME)
        self.bag.write(self.topics.odom, stamp, message)

    def cloud(self, stamp: int, points: np.ndarray) -> None:
        self.bag.write(self.topics.lidar, stamp, rosio.pointcloud2(stamp, LIDAR_FRAME, points))

    def images(self, stamp: int, frames: list[Detections]) -> None:
        """CameraInfo and Detection2DArray of every camera for one image time."""
        cam = self.camera
        for index, (name, found) in enumerate(zip(self.topics.cameras, frames)):
            self.bag.write(self.topics.camera_info_topic(name), stamp,
                           rosio.camera_info(stamp, name, cam.k, cam.d, cam.width, cam.height))
            self.bag.write(self.topics.detections_topic(name), stamp,
                           rosio.detections(stamp, name, found.boxes, found.scores))
            self.detections.extend([stamp, index, *np.round(box, 2).tolist(), round(float(score), 4), SOURCES[int(kind)], int(i)]
                                   for box, score, kind, i in zip(found.boxes, found.scores, found.source, found.source_index))

    def pictures(self, stamp: int, jpegs: list[np.ndarray]) -> None:
        """One JPEG per camera as sensor_msgs/CompressedImage on its image topic."""
        for name, data in zip(self.topics.cameras, jpegs):
            self.bag.write(self.topics.image_topic(name), stamp, rosio.msg(
                "sensor_msgs/msg/CompressedImage", header=rosio.header(stamp, name), format="jpeg", data=data))

    def truth(self, stamp: int, scene: Scene, positions: np.ndarray, lidar_points: np.ndarray,
              camera_visibility: np.ndarray, visible: np.ndarray) -> None:
        """One sweep's pedestrians (P, 2) with NaN where absent; per-pedestrian counts and flags (P,)."""
        present = ~np.isnan(positions[:, 0])
        self.pedestrians.append(np.column_stack([np.full(present.sum(), stamp), scene.ped_ids[present], positions[present],
                                                 visible[present], lidar_points[present], camera_visibility[present]]))

    def finish(self, scene: Scene, meta: dict) -> None:
        """Write truth/*.csv and meta.json."""
        truth = self.log / "truth"
        with open(truth / "pedestrians.csv", "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["time_ns", "ped_id", "x", "y", "visible", "lidar_points", "camera_visibility"])
            rows = np.concatenate(self.pedestrians) if self.pedestrians else np.zeros((0, 7))
            writer.writerows([int(r[0]), int(r[1]), f"{r[2]:.4f}", f"{r[3]:.4f}", int(r[4]), int(r[5]), f"{r[6]:.3f}"]
                             for r in rows)
        with open(truth / "posters.csv", "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["poster_id", "x", "y", "yaw", "width", "height"])
            p = scene.posters
            writer.writerows([i, f"{p.xy[i, 0]:.4f}", f"{p.xy[i, 1]:.4f}", f"{p.yaw[i]:.5f}", p.width[i], p.z1[i] - p.z0[i]]
                             for i in range(len(p.xy)))
        with open(truth / "detections.csv", "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["time_ns", "camera", "cx", "cy", "w", "h", "score", "source", "source_id"])
            # a person's source_id is its ped_id, as in pedestrians.csv (the cameras count pedestrian columns)
            writer.writerows([*row[:-1], int(scene.ped_ids[row[-1]]) if row[-2] == SOURCES[PERSON] else row[-1]]
                             for row in self.detections)
        (truth / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")


def source_counts(detections: list[list[Any]]) -> dict[str, int]:
    """Published boxes per source kind."""
    kinds = [row[7] for row in detections]
    return {name: kinds.count(name) for name in SOURCES.values()}

