"""World frame: the vehicle pose interpolated to any time, and tracks made continuous across short gaps."""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import numpy as np
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation, Slerp

from ..data import DataError
from ..vehicle import build_tracks
from .sync import check_increasing


@dataclass
class PoseTrack:
    """Vehicle poses (base_link in the world frame) at increasing times: positions (N, 3), rotations (N,)."""

    times_ns: np.ndarray
    positions: np.ndarray
    rotations: Rotation
    topic: str = "/odom"

    def __post_init__(self) -> None:
        if len(self.times_ns) == 0:
            raise DataError(f"{self.topic}: no poses")
        if len(self.times_ns) == 1:  # a one-sweep log: the pose is held (``covers`` allows a tolerance)
            self.times_ns = np.array([self.times_ns[0], self.times_ns[0] + 1])
            self.positions = np.repeat(self.positions, 2, axis=0)
            self.rotations = Rotation.concatenate([self.rotations, self.rotations])
        check_increasing(self.times_ns, self.topic)
        bad = ~np.isfinite(self.positions).all(1)
        if bad.any():
            raise DataError(f"{self.topic}: non-finite pose at t={int(self.times_ns[np.argmax(bad)])} ns")
        self._slerp = Slerp((self.times_ns - self.times_ns[0]) * 1e-9, self.rotations)

    def covers(self, times_ns: np.ndarray, tolerance_ns: int = 0) -> np.ndarray:
        """Mask of the times inside the pose track's span (± tolerance)."""
        return (times_ns >= self.times_ns[0] - tolerance_ns) & (times_ns <= self.times_ns[-1] + tolerance_ns)

    def at(self, times_ns: np.ndarray) -> tuple[np.ndarray, Rotation]:
        """Positions (K, 3), linearly interpolated, and rotations by slerp at times inside the span (clamped)."""
        t = np.clip(times_ns, self.times_ns[0], self.times_ns[-1])
        position = np.stack([np.interp(t, self.times_ns, self.positions[:, a]) for a in range(3)], 1)
        return position, self._slerp((t - self.times_ns[0]) * 1e-9)


def to_world(points: np.ndarray, times_ns: np.ndarray, poses: PoseTrack) -> np.ndarray:
    """base_link points (K, 3) observed at times (K,) → world-frame points (K, 3)."""
    position, rotation = poses.at(times_ns)
    return rotation.apply(points) + position


def fill_gaps(rows: np.ndarray, max_gap: int) -> tuple[np.ndarray, int, int]:
    """Rows (frame, track id, x, y) → the same tracks with gaps of up to ``max_gap`` frames interpolated
    linearly and longer gaps splitting a track. Returns rows (renumbered ids from 1), interpolated, tracks."""
    if len(rows) == 0:
        return np.zeros((0, 4)), 0, 0
    first = int(rows[:, 0].min())
    span = int(rows[:, 0].max()) - first + 1
    _, track_index = np.unique(rows[:, 1], return_inverse=True)
    grid = np.full((span, track_index.max() + 1, 2), np.nan)
    visible = np.zeros(grid.shape[:2], dtype=bool)
    at = rows[:, 0].astype(np.int64) - first
    grid[at, track_index] = rows[:, 2:4]
    visible[at, track_index] = True
    return build_tracks(grid, visible, max_gap, first_frame=first)


def smooth(rows: np.ndarray, window: int, order: int = 2) -> np.ndarray:
    """Rows (frame, track id, x, y) of continuous tracks with each track's positions smoothed by a
    Savitzky–Golay filter (a local polynomial of ``order`` over ``window`` frames): offline, the frames
    after a position are known too. Tracks shorter than the window are kept as they are."""
    out = rows.copy()
    if window <= order:
        return out
    order_rows = np.lexsort((rows[:, 0], rows[:, 1]))
    out = out[order_rows]
    starts = np.flatnonzero(np.r_[True, np.diff(out[:, 1]) != 0, True])
    for begin, end in pairwise(starts):  # once per track, not per frame
        if end - begin >= window:
            out[begin:end, 2:4] = savgol_filter(out[begin:end, 2:4], window, order, axis=0)
    return out


def subsample(rows: np.ndarray, every: int) -> np.ndarray:
    """Rows at every ``every``-th frame (10 Hz → 2.5 Hz with 4), frame numbers kept."""
    return rows[rows[:, 0].astype(np.int64) % every == 0]
