"""Time association: each camera frame to the nearest lidar sweep, within a bound."""

from __future__ import annotations

import numpy as np

from ..data import DataError


def check_increasing(times_ns: np.ndarray, topic: str) -> None:
    """Raise naming the topic and the first time at which ``times_ns`` does not increase."""
    bad = np.nonzero(np.diff(times_ns) <= 0)[0]
    if len(bad):
        i = bad[0]
        raise DataError(f"{topic}: timestamps go backwards (or repeat) at t={int(times_ns[i + 1])} ns, "
                             f"after t={int(times_ns[i])} ns")


def nearest_sweep(frame_ns: np.ndarray, sweep_ns: np.ndarray, max_dt_ns: int) -> np.ndarray:
    """Index of the nearest sweep for every camera frame, -1 where it is more than ``max_dt_ns`` away.

    ``sweep_ns`` must be strictly increasing (see ``check_increasing``).
    """
    frame_ns = np.asarray(frame_ns, dtype=np.int64)
    if len(sweep_ns) == 0:
        return np.full(len(frame_ns), -1, dtype=np.int64)
    right = np.clip(np.searchsorted(sweep_ns, frame_ns), 1, max(len(sweep_ns) - 1, 1))
    left = right - 1
    if len(sweep_ns) == 1:
        right = left = np.zeros_like(frame_ns)
    nearer_left = np.abs(frame_ns - sweep_ns[left]) <= np.abs(sweep_ns[right] - frame_ns)
    index = np.where(nearer_left, left, right)
    return np.where(np.abs(sweep_ns[index] - frame_ns) <= max_dt_ns, index, -1)


def frame_per_sweep(frame_ns: np.ndarray, sweep_ns: np.ndarray, max_dt_ns: int) -> np.ndarray:
    """For every sweep, the index of the camera frame nearest to it in time (-1 if none within the bound).

    Frames are first associated to their nearest sweep; of the (usually three) frames a 30 Hz
    camera gives one 10 Hz sweep, the closest in time is kept.
    """
    frame_ns = np.asarray(frame_ns, dtype=np.int64)
    sweep = nearest_sweep(frame_ns, sweep_ns, max_dt_ns)
    out = np.full(len(sweep_ns), -1, dtype=np.int64)
    frames = np.nonzero(sweep >= 0)[0]
    dt = np.abs(frame_ns[frames] - sweep_ns[sweep[frames]])
    order = np.lexsort((-dt, sweep[frames]))  # per sweep, farthest first: the nearest frame is written last
    out[sweep[frames][order]] = frames[order]
    return out
