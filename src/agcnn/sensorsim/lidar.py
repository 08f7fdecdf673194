"""A Velodyne VLP-16 model: 16 beams from −15° to +15° (2° apart), 0.2° azimuth steps, 10 Hz, ray-cast
against the world in one vectorised call per sweep.

Points are in the "velodyne" frame (x forward, y left, z up), azimuth-major as a driver packs them.
All rays of a sweep are cast from the pose at the sweep's stamp (no motion distortion).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .raycast import GROUND, KINDS, NONE, POLE, POSTER, WALL, Boards, Cylinders, Hits, cast

REFLECTIVITY = {GROUND: 0.08, POLE: 0.5, POSTER: 0.6, WALL: 0.3}  # others (pedestrians): 0.25


@dataclass(frozen=True)
class LidarConfig:
    beams: int = 16
    elevation_min_deg: float = -15.0
    elevation_max_deg: float = 15.0
    azimuth_step_deg: float = 0.2
    rate_hz: float = 10.0
    range_noise: float = 0.02  # σ of the range error (m)
    max_range: float = 100.0
    min_range: float = 0.4
    mount: tuple[float, float, float] = (0.0, 0.0, 1.9)  # velodyne origin in base_link (m), axes aligned
    nan_fraction: float = 0.0  # share of rays returned as NaN points (then is_dense is false)

    def __post_init__(self) -> None:
        if not 0.0 <= self.nan_fraction < 1.0:
            raise ValueError(f"lidar nan_fraction must be in [0, 1), got {self.nan_fraction}")
        if self.beams < 1 or self.azimuth_step_deg <= 0 or self.max_range <= self.min_range:
            raise ValueError("lidar: need beams ≥ 1, azimuth_step_deg > 0 and max_range > min_range")
        if abs(360.0 / self.azimuth_step_deg - round(360.0 / self.azimuth_step_deg)) > 1e-9:
            raise ValueError(f"lidar: azimuth_step_deg must divide 360, got {self.azimuth_step_deg}")


@dataclass
class Sweep:
    """One sweep's returns: points (N, 4) x, y, z, intensity in the velodyne frame, what each hit (N,) and index."""

    points: np.ndarray
    kind: np.ndarray
    index: np.ndarray


def ray_directions(config: LidarConfig) -> np.ndarray:
    """(azimuths × beams, 3) unit directions in the velodyne frame."""
    elevation = np.deg2rad(np.linspace(config.elevation_min_deg, config.elevation_max_deg, config.beams))
    azimuth = np.deg2rad(np.arange(0.0, 360.0, config.azimuth_step_deg))
    el, az = np.meshgrid(elevation, azimuth)  # (azimuths, beams)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)


def sensor_pose(config: LidarConfig, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """World origin (3,) and rotation (3, 3) of the velodyne frame for a vehicle pose."""
    c, s = np.cos(yaw), np.sin(yaw)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    origin = np.array([x, y, 0.0]) + rotation @ np.asarray(config.mount)
    return origin, rotation


def cylinder_pairs(config: LidarConfig, origin: np.ndarray, yaw: float, cylinders: Cylinders) -> tuple[np.ndarray, np.ndarray]:
    """(ray, cylinder) index pairs whose azimuths can meet: each cylinder's angular width, one step of margin.

    Rays are azimuth-major (``ray_directions``), so a cylinder's rays are a run of whole columns of beams.
    """
    step = np.deg2rad(config.azimuth_step_deg)
    columns = round(360.0 / config.azimuth_step_deg)
    rel = cylinders.xy - origin[:2]
    distance = np.hypot(rel[:, 0], rel[:, 1])
    half = np.arcsin(np.clip(cylinders.radius / np.maximum(distance, 1e-9), 0.0, 1.0))
    half = np.where(distance <= cylinders.radius, np.pi, half)  # the sensor inside a cylinder: every column
    centre = np.arctan2(rel[:, 1], rel[:, 0]) - yaw
    first = np.floor((centre - half) / step).astype(np.int64) - 1
    count = np.minimum(np.ceil((centre + half) / step).astype(np.int64) + 1 - first + 1, columns)
    count = np.where(distance - cylinders.radius > config.max_range, 0, count)
    cyl = np.repeat(np.arange(len(count)), count)
    column = (np.repeat(first, count) + np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)) % columns
    ray = (column[:, None] * config.beams + np.arange(config.beams)).reshape(-1)
    return ray, np.repeat(cyl, config.beams)


def sweep(config: LidarConfig, directions: np.ndarray, x: float, y: float, yaw: float,
          cylinders: Cylinders, boards: Boards, rng: np.random.Generator) -> Sweep:
    """Ray-cast one sweep from the vehicle pose; returns noisy points where a ray hit within range."""
    origin, rotation = sensor_pose(config, x, y, yaw)
    hits: Hits = cast(origin, directions @ rotation.T, cylinders, boards, config.max_range,
                      cylinder_pairs(config, origin, yaw, cylinders))
    keep = (hits.kind != NONE) & (hits.t >= config.min_range)
    t = hits.t[keep] + rng.normal(0.0, config.range_noise, keep.sum())
    kind, index = hits.kind[keep], hits.index[keep]
    reflectivity = np.array([REFLECTIVITY.get(k, 0.25) for k in range(len(KINDS))])[kind]
    intensity = np.clip(reflectivity + rng.normal(0.0, 0.02, len(t)), 0.0, 1.0)
    points = np.column_stack([directions[keep] * t[:, None], intensity]).astype(np.float32)
    if config.nan_fraction > 0:
        lost = rng.random(len(points)) < config.nan_fraction
        points[lost, :3] = np.nan
        kind, index = np.where(lost, NONE, kind), np.where(lost, -1, index)
    return Sweep(points=points, kind=kind, index=index)
