"""The simulated world around a real crowd: pedestrians as upright cylinders of body size, the ground,
poles, two long walls and poster boards that show people (the labeller's false-positive case).

Static objects are placed, from a seed, where no pedestrian walks and the vehicle does not drive:
at least ``clearance`` metres from every recorded pedestrian position and vehicle position.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .raycast import PERSON, POLE, POSTER, WALL, Boards, Cylinders


@dataclass(frozen=True)
class WorldConfig:
    radius: tuple[float, float] = (0.22, 0.28)  # pedestrian body radius range (m)
    height: tuple[float, float] = (1.5, 1.9)  # pedestrian height range (m)
    poles: int = 6
    pole_radius: float = 0.08
    pole_height: float = 3.5
    posters: int = 4
    poster_width: float = 1.0
    poster_bottom: float = 0.3
    poster_top: float = 2.3
    figure_width: float = 0.5  # the printed person on each poster, centred on the board
    figure_height: float = 1.6
    wall_height: float = 2.5
    wall_margin: float = 4.0  # walls this far outside the area that pedestrians and the vehicle use
    clearance: float = 1.2  # static objects keep this far from every pedestrian and vehicle position (m)


@dataclass
class Scene:
    """Per-pedestrian body sizes and the static objects (world frame "map", z up)."""

    ped_ids: np.ndarray  # (P,)
    radius: np.ndarray  # (P,)
    height: np.ndarray  # (P,)
    poles: np.ndarray  # (N, 2) pole centres
    posters: Boards  # kind POSTER; yaw = heading of the printed side's normal
    walls: Boards  # kind WALL
    config: WorldConfig

    def objects(self, positions: np.ndarray) -> tuple[Cylinders, Boards]:
        """Primitives at one instant; positions (P, 2) with NaN for pedestrians not in the scene."""
        present = ~np.isnan(positions[:, 0])
        n = len(self.poles)
        cylinders = Cylinders(
            xy=np.concatenate([positions[present], self.poles]),
            radius=np.concatenate([self.radius[present], np.full(n, self.config.pole_radius)]),
            z0=np.zeros(present.sum() + n),
            z1=np.concatenate([self.height[present], np.full(n, self.config.pole_height)]),
            kind=np.concatenate([np.full(present.sum(), PERSON), np.full(n, POLE)]),
            index=np.concatenate([np.nonzero(present)[0], np.arange(n)]))
        boards = Boards(*(np.concatenate([getattr(self.posters, f), getattr(self.walls, f)])
                          for f in ("xy", "yaw", "width", "z0", "z1", "kind", "index")))
        return cylinders, boards


def _free_spots(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, occupied: np.ndarray, count: int,
                clearance: float, tries: int = 2000) -> np.ndarray:
    """Up to ``count`` random points in the box [lo, hi], each ≥ clearance from occupied points and each other."""
    candidates = rng.uniform(lo, hi, size=(tries, 2))
    # a k-d tree, not a (tries, points) distance matrix: a whole ETH/UCY recording walks ~10⁵ points (gigabytes)
    near = cKDTree(occupied).query(candidates, distance_upper_bound=clearance)[0] < clearance
    chosen: list[np.ndarray] = []
    for point in candidates[~near]:  # greedy spacing over at most `tries` candidates, not a hot path
        if len(chosen) == count:
            break
        if all(np.linalg.norm(point - c) >= 2 * clearance for c in chosen):
            chosen.append(point)
    return np.array(chosen).reshape(-1, 2)


def build_scene(positions: np.ndarray, ped_ids: np.ndarray, vehicle_xy: np.ndarray, config: WorldConfig,
                rng: np.random.Generator) -> Scene:
    """World for (F, P, 2) pedestrian positions (NaN where absent) and the vehicle path (F, 2)."""
    peds = positions.shape[1]
    walked = positions[~np.isnan(positions[..., 0])]
    # the vehicle's body sweeps ~1 m to each side of its path: keep it free as well
    occupied = np.concatenate([walked, vehicle_xy])
    lo, hi = occupied.min(0), occupied.max(0)
    axis = int(np.argmax(hi - lo))  # walls run along the longer extent of the used area

    spots = _free_spots(rng, lo - 2.0, hi + 2.0, occupied, config.poles + config.posters, config.clearance)
    poster_xy, pole_xy = spots[: config.posters], spots[config.posters:]
    # each poster faces the nearest point of the vehicle path, so its print is in view of the cameras
    nearest = vehicle_xy[np.argmin(np.linalg.norm(poster_xy[:, None] - vehicle_xy[None], axis=-1), axis=1)] \
        if len(poster_xy) else np.zeros((0, 2))
    facing = np.arctan2(nearest[:, 1] - poster_xy[:, 1], nearest[:, 0] - poster_xy[:, 0])
    q = len(poster_xy)
    posters = Boards(xy=poster_xy, yaw=facing, width=np.full(q, config.poster_width), z0=np.full(q, config.poster_bottom),
                     z1=np.full(q, config.poster_top), kind=np.full(q, POSTER), index=np.arange(q))

    centre = (lo + hi) / 2
    length = hi[axis] - lo[axis] + 2 * config.wall_margin + 20.0
    wall_xy = np.tile(centre, (2, 1))
    wall_xy[0, 1 - axis] = lo[1 - axis] - config.wall_margin
    wall_xy[1, 1 - axis] = hi[1 - axis] + config.wall_margin
    normal = np.pi / 2 if axis == 0 else 0.0
    walls = Boards(xy=wall_xy, yaw=np.array([normal, normal + np.pi]), width=np.full(2, length), z0=np.zeros(2),
                   z1=np.full(2, config.wall_height), kind=np.full(2, WALL), index=np.arange(2))
    radius = np.asarray(rng.uniform(config.radius[0], config.radius[1], size=peds))
    height = np.asarray(rng.uniform(config.height[0], config.height[1], size=peds))
    return Scene(ped_ids=ped_ids, radius=radius, height=height,
                 poles=pole_xy, posters=posters, walls=walls, config=config)
