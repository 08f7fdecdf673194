"""Time association: each lidar sweep to the nearest camera frame of every camera, within a bound."""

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


def nearest(query_ns: np.ndarray, reference_ns: np.ndarray, max_dt_ns: int) -> np.ndarray:
    """Index of the nearest reference time for every query time, -1 where it is more than ``max_dt_ns`` away.

    ``reference_ns`` must be strictly increasing (see ``check_increasing``). With 10 Hz sweeps as
    queries and a 30 Hz camera as reference, each sweep gets the closest of the camera's frames.
    """
    query_ns = np.asarray(query_ns, dtype=np.int64)
    if len(reference_ns) == 0:
        return np.full(len(query_ns), -1, dtype=np.int64)
    right = np.clip(np.searchsorted(reference_ns, query_ns), 0, len(reference_ns) - 1)
    left = np.clip(right - 1, 0, None)
    nearer_left = np.abs(query_ns - reference_ns[left]) <= np.abs(reference_ns[right] - query_ns)
    index = np.where(nearer_left, left, right)
    return np.where(np.abs(reference_ns[index] - query_ns) <= max_dt_ns, index, -1)
