"""World frame: the vehicle pose interpolated to any time, and tracks made continuous across short gaps."""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import numpy as np
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation, Slerp

from ..data import DataError
from .sync import check_gaps, check_increasing

MAX_POSE_INTERVAL_S = 1.1  # the longest interval between two poses a sweep's pose is interpolated across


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
        if len(self.times_ns) == 1:  # a one-sweep log: its one pose serves a sweep within ``covers``'s hold
            self.times_ns = np.array([self.times_ns[0], self.times_ns[0] + 1])
            self.positions = np.repeat(self.positions, 2, axis=0)
            self.rotations = Rotation.concatenate([self.rotations, self.rotations])
        check_increasing(self.times_ns, self.topic)
        check_gaps(self.times_ns, self.topic)
        bad = ~np.isfinite(self.positions).all(1)
        if bad.any():
            raise DataError(f"{self.topic}: non-finite pose at t={int(self.times_ns[np.argmax(bad)])} ns")
        self._slerp = Slerp((self.times_ns - self.times_ns[0]) * 1e-9, self.rotations)
        self._median_step_ns = int(np.median(np.diff(self.times_ns)))  # the odometry's usual interval (``covers``)

    def covers(self, times_ns: np.ndarray, sweep_ns: int, hold_ns: int = 1_000_000) -> np.ndarray:
        """Mask of the times that ``at`` interpolates between measured poses: a pose within ``hold_ns`` (1 ms), or
        poses before and after them that lie no further apart than two sweeps (``sweep_ns``) or three of the
        odometry's median intervals, whichever is longer (so 5 Hz or 1 Hz odometry is interpolated, a hole in it
        is not), and never more than ``MAX_POSE_INTERVAL_S`` apart (slower odometry is not a pose track: a
        vehicle turning between two poses 1.5 s apart put labels up to 0.3 m off). Never past either end of the
        odometry, where ``at`` would hold the last pose."""
        before = np.searchsorted(self.times_ns, times_ns, side="right") - 1
        after = np.searchsorted(self.times_ns, times_ns, side="left")
        inside = (before >= 0) & (after < len(self.times_ns))
        previous, following = self.times_ns[before.clip(0)], self.times_ns[after.clip(max=len(self.times_ns) - 1)]
        nearest = np.minimum(np.abs(times_ns - previous), np.abs(following - times_ns))
        longest = min(max(2 * sweep_ns, 3 * self._median_step_ns), int(MAX_POSE_INTERVAL_S * 1e9))
        return (inside & (following - previous <= longest)) | (nearest <= hold_ns)

    def at(self, times_ns: np.ndarray) -> tuple[np.ndarray, Rotation]:
        """Positions (K, 3), linearly interpolated, and rotations by slerp at times inside the span (clamped)."""
        t = np.clip(times_ns, self.times_ns[0], self.times_ns[-1])
        position = np.stack([np.interp(t, self.times_ns, self.positions[:, a]) for a in range(3)], 1)
        return position, self._slerp((t - self.times_ns[0]) * 1e-9)


def to_world(points: np.ndarray, times_ns: np.ndarray, poses: PoseTrack) -> np.ndarray:
    """base_link points (K, 3) observed at times (K,) → world-frame points (K, 3)."""
    position, rotation = poses.at(times_ns)
    return rotation.apply(points) + position


def _segments(rows: np.ndarray, max_gap: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rows (frame, track id, x, y) sorted by track and frame, their frames (int), the track (from 1) of each row
    after a gap of more than ``max_gap`` frames splits a tracker's track, and where each new track starts."""
    ordered = rows[np.lexsort((rows[:, 0], rows[:, 1]))]
    frames = ordered[:, 0].astype(np.int64)
    starts = np.r_[True, (ordered[1:, 1] != ordered[:-1, 1]) | (np.diff(frames) > max_gap + 1)]
    return ordered, frames, np.cumsum(starts), starts


def fill_gaps(rows: np.ndarray, max_gap: int) -> tuple[np.ndarray, int, int]:
    """Rows (frame, track id, x, y) → the same tracks with gaps of up to ``max_gap`` frames interpolated
    linearly and longer gaps splitting a track. Returns rows (renumbered ids from 1, in the tracker's id order),
    interpolated, tracks. Memory and time linear in the rows (no frames × tracks grid: a long log has both)."""
    if len(rows) == 0:
        return np.zeros((0, 4)), 0, 0
    ordered, frames, track, starts = _segments(rows, max_gap)
    ends = np.r_[starts[1:], True]  # the last row of each track emits itself; the others every frame to the next
    emitted = np.where(ends, 1, np.r_[np.diff(frames), 1])
    source = np.repeat(np.arange(len(ordered)), emitted)
    offset = np.arange(emitted.sum()) - np.repeat(np.cumsum(emitted) - emitted, emitted)
    after = np.minimum(source + 1, len(ordered) - 1)
    slope = (ordered[after, 2:4] - ordered[source, 2:4]) / emitted[source, None]  # as np.interp: y0 + slope·Δ
    xy = slope * offset[:, None] + ordered[source, 2:4]
    filled = np.column_stack([frames[source] + offset, track[source], xy])
    return filled, int(emitted.sum() - len(ordered)), int(track[-1])


def label_track_ids(rows: np.ndarray, max_gap: int, frames: np.ndarray, tracker_ids: np.ndarray) -> np.ndarray:
    """The track id that ``fill_gaps(rows, max_gap)`` gives the row of each (frame, tracker id) query, 0 where
    ``rows`` has no such row (a detection no kept track took): joins the detections to the label files."""
    out = np.zeros(len(frames), dtype=np.int64)
    if len(rows) == 0 or len(frames) == 0:
        return out
    ordered, row_frames, track, _ = _segments(rows, max_gap)
    ids, row_id = np.unique(ordered[:, 1], return_inverse=True)
    width = int(max(row_frames.max(), np.max(frames)) + 1)
    keys = row_id * width + row_frames  # sorted: rows by (id, frame)
    which = np.searchsorted(ids, tracker_ids).clip(max=len(ids) - 1)
    query = which * width + frames.astype(np.int64)
    at = np.searchsorted(keys, query).clip(max=len(keys) - 1)
    found = (ids[which] == tracker_ids) & (keys[at] == query)
    out[found] = track[at[found]]
    return out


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
