"""The lidar cluster that explains a 2D detection: DBSCAN on the frustums' points, matched to the box's foot point.

One DBSCAN per sweep runs on the ground-plane positions of every point inside any box's frustum;
each box then picks among the clusters its own frustum holds.

A pedestrian stands on the ground, so the ray through the bottom centre of its box meets the
ground plane near its feet. That foot point is precise in bearing and loose in range (a few
pixels at the bottom of a far box move it metres), so clusters are compared with it in polar
coordinates around the sensor: lateral offset in metres and range offset relative to the range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.cluster import DBSCAN


@dataclass(frozen=True)
class ClusterConfig:
    eps: float = 0.3  # DBSCAN neighbourhood on the ground plane (m)
    min_samples: int = 3
    cell: float = 0.05  # m, ground-plane resolution of the clustering
    min_points: int = 4  # smaller clusters cannot be classified
    lateral_tolerance: float = 0.5  # m, sideways offset of a cluster from the foot point at one σ
    range_tolerance: float = 0.15  # fraction of the range, at one σ
    gate: float = 9.0  # largest accepted normalised squared offset


def cluster_labels(xy: np.ndarray, config: ClusterConfig) -> np.ndarray:
    """DBSCAN labels (M,) of ground-plane points (M, 2); -1 is noise.

    A lidar's beams stack on a vertical surface, so many points share a ground-plane spot: DBSCAN runs
    on the occupied ``cell``-sized squares, each weighted by its number of points.
    """
    if len(xy) < config.min_samples:
        return np.full(len(xy), -1)
    cells = np.floor(xy / config.cell).astype(np.int64)
    keys, inverse, counts = np.unique(cells[:, 0] * (1 << 32) + cells[:, 1] + (1 << 31), return_inverse=True,
                                      return_counts=True)
    centres = (np.column_stack([keys >> 32, (keys & 0xFFFFFFFF) - (1 << 31)]) + 0.5) * config.cell
    labels = DBSCAN(eps=config.eps, min_samples=config.min_samples).fit_predict(centres, sample_weight=counts)
    return labels[inverse.reshape(-1)]


def foot_cost(centres: np.ndarray, foot: np.ndarray, sensor: np.ndarray, config: ClusterConfig) -> np.ndarray:
    """Normalised squared offset (C,) of cluster centres (C, 2) from the foot point (2,), polar about ``sensor``."""
    ray = foot - sensor
    distance = np.linalg.norm(ray)
    unit = ray / distance
    rel = centres - sensor
    along = rel @ unit
    lateral = rel[:, 0] * unit[1] - rel[:, 1] * unit[0]
    return (lateral / config.lateral_tolerance) ** 2 + ((along - distance) / (config.range_tolerance * distance)) ** 2


def best_cluster(points: np.ndarray, labels: np.ndarray, foot: np.ndarray, sensor: np.ndarray,
                 config: ClusterConfig) -> tuple[int | None, str]:
    """The DBSCAN label of the cluster that best explains a box, from the frustum's points (M, 3) and their
    labels (M,), or None and the reason. Without a foot point (the box's bottom not in the image) the
    cluster with the most points in the frustum is taken."""
    if len(points) == 0:
        return None, "no_lidar_points"
    ids, counts = np.unique(labels[labels >= 0], return_counts=True)
    ids, counts = ids[counts >= config.min_points], counts[counts >= config.min_points]
    if len(ids) == 0:
        return None, "no_cluster"
    if not np.all(np.isfinite(foot)):
        return int(ids[np.argmax(counts)]), ""
    centres = np.stack([np.median(points[labels == i, :2], axis=0) for i in ids])
    cost = foot_cost(centres, foot, sensor, config)
    best = int(np.argmin(cost))
    if cost[best] > config.gate:
        return None, "no_cluster_at_box"
    return int(ids[best]), ""
