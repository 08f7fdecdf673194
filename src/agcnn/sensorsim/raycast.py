"""Vectorised ray casting against the world's primitives: the ground plane z = 0, vertical cylinders
(pedestrians, poles) with a top cap, and vertical rectangles (walls, poster boards).

Every ray is tested against every primitive at once with numpy broadcasting, (rays, objects);
the nearest hit wins, so occlusion follows from geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NONE, GROUND, PERSON, POLE, POSTER, WALL = range(6)
KINDS = ("none", "ground", "person", "pole", "poster", "wall")
EPS = 1e-6


@dataclass
class Cylinders:
    """Vertical cylinders standing on z0: centres (C, 2), radii, bottoms and tops (C,), kind and index (C,)."""

    xy: np.ndarray
    radius: np.ndarray
    z0: np.ndarray
    z1: np.ndarray
    kind: np.ndarray
    index: np.ndarray


@dataclass
class Boards:
    """Vertical rectangles: centres (B, 2), normal headings yaw (B,), widths, bottoms and tops, kind and index."""

    xy: np.ndarray
    yaw: np.ndarray
    width: np.ndarray
    z0: np.ndarray
    z1: np.ndarray
    kind: np.ndarray
    index: np.ndarray


@dataclass
class Hits:
    """Nearest hit of each ray: distance along the unit direction (inf where none), kind and index per ray."""

    t: np.ndarray
    kind: np.ndarray
    index: np.ndarray


def _cylinder_t(o: np.ndarray, d: np.ndarray, xy: np.ndarray, radius: np.ndarray, z0: np.ndarray,
                z1: np.ndarray) -> np.ndarray:
    """Distance along rays o, d (..., 3) to cylinders xy (..., 2), radius, z0, z1 (...) (broadcast), inf where missed."""
    ox, oy = o[..., 0] - xy[..., 0], o[..., 1] - xy[..., 1]
    dx, dy, dz, oz = d[..., 0], d[..., 1], d[..., 2], o[..., 2]
    a = dx * dx + dy * dy
    b = 2.0 * (dx * ox + dy * oy)
    cc = ox * ox + oy * oy - radius**2
    disc = b * b - 4.0 * a * cc
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(disc)) / (2.0 * a)
        z_side = oz + t_side * dz
        side = (disc >= 0) & (a > EPS) & (t_side > EPS) & (z_side >= z0) & (z_side <= z1)
        t_cap = (z1 - oz) / dz
        cx, cy = ox + t_cap * dx, oy + t_cap * dy
        cap = (dz < -EPS) & (oz > z1) & (t_cap > EPS) & (cx * cx + cy * cy <= radius**2)
    return np.minimum(np.where(side, t_side, np.inf), np.where(cap, t_cap, np.inf))


def _nearest_cylinder(o: np.ndarray, d: np.ndarray, c: Cylinders,
                      pairs: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
    """Per ray (R,): distance to the nearest cylinder (inf where none) and its position in ``c``.

    ``pairs`` (ray indices, cylinder indices) restricts the test to those pairs (a cull); None tests all.
    """
    if len(c.xy) == 0:
        return np.full(len(d), np.inf), np.zeros(len(d), dtype=np.int64)
    if pairs is None:
        t = _cylinder_t(o[:, None], d[:, None], c.xy[None], c.radius[None], c.z0[None], c.z1[None])
        best = np.argmin(t, axis=1)
        return t[np.arange(len(d)), best], best
    ray, cyl = pairs
    t_pair = _cylinder_t(o[ray], d[ray], c.xy[cyl], c.radius[cyl], c.z0[cyl], c.z1[cyl])
    order = np.lexsort((t_pair, ray))  # by ray, nearest first
    first = order[np.concatenate([[True], ray[order][1:] != ray[order][:-1]])] if len(order) else order
    t_out, best = np.full(len(d), np.inf), np.zeros(len(d), dtype=np.int64)
    t_out[ray[first]], best[ray[first]] = t_pair[first], cyl[first]
    return t_out, best


def _board_t(o: np.ndarray, d: np.ndarray, b: Boards) -> np.ndarray:
    """(R, B) distance to each (two-sided) rectangle, inf where missed."""
    nx, ny = np.cos(b.yaw), np.sin(b.yaw)
    denom = d[:, None, 0] * nx + d[:, None, 1] * ny
    with np.errstate(invalid="ignore", divide="ignore"):
        t = ((b.xy[:, 0] - o[:, None, 0]) * nx + (b.xy[:, 1] - o[:, None, 1]) * ny) / denom
        px, py = o[:, None, 0] + t * d[:, None, 0] - b.xy[:, 0], o[:, None, 1] + t * d[:, None, 1] - b.xy[:, 1]
        pz = o[:, None, 2] + t * d[:, None, 2]
        lateral = -px * ny + py * nx
        hit = (np.abs(denom) > EPS) & (t > EPS) & (np.abs(lateral) <= b.width / 2) & (pz >= b.z0) & (pz <= b.z1)
    return np.where(hit, t, np.inf)


def cast(origins: np.ndarray, directions: np.ndarray, cylinders: Cylinders, boards: Boards,
         max_range: float = np.inf, cylinder_pairs: tuple[np.ndarray, np.ndarray] | None = None) -> Hits:
    """Nearest hit of rays from origins (R, 3) or (3,) along unit directions (R, 3); misses beyond max_range.

    ``cylinder_pairs`` (ray, cylinder) index arrays: only these pairs can meet (see lidar.cylinder_pairs).
    """
    d = np.asarray(directions, dtype=np.float64)
    o = np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        t_ground = np.where(d[:, 2] < -EPS, -o[:, 2] / d[:, 2], np.inf)
    t_ground = np.where(t_ground > EPS, t_ground, np.inf)
    t_cylinder, cylinder = _nearest_cylinder(o, d, cylinders, cylinder_pairs)
    t_all = np.concatenate([t_ground[:, None], t_cylinder[:, None], _board_t(o, d, boards)], axis=1)
    best = np.argmin(t_all, axis=1)
    t = t_all[np.arange(len(d)), best]
    # column 0 the ground, 1 the nearest cylinder, 2.. the boards
    kind = np.full(len(d), GROUND, dtype=np.int64)
    index = np.zeros(len(d), dtype=np.int64)
    on_cylinder, on_board = best == 1, best >= 2
    kind[on_cylinder], index[on_cylinder] = cylinders.kind[cylinder[on_cylinder]], cylinders.index[cylinder[on_cylinder]]
    kind[on_board], index[on_board] = boards.kind[best[on_board] - 2], boards.index[best[on_board] - 2]
    missed = np.isinf(t) | (t > max_range)
    return Hits(t=np.where(missed, np.inf, t), kind=np.where(missed, NONE, kind), index=np.where(missed, -1, index))
