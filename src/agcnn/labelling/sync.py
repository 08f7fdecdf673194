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


MAX_STAMP_GAP_S = 600.0  # consecutive stamps of one sensor further apart: a clock not yet set, not a pause in a log


def check_gaps(times_ns: np.ndarray, topic: str, max_gap_s: float = MAX_STAMP_GAP_S) -> None:
    """Raise naming the topic and both times where consecutive increasing ``times_ns`` lie more than ``max_gap_s``
    apart: a message stamped by a node whose clock was not set yet (0, or another epoch) stretches the log's time
    (its frame numbers, its split into train / val / test) over years."""
    bad = np.nonzero(np.diff(times_ns) > max_gap_s * 1e9)[0]
    if len(bad):
        i = bad[0]
        raise DataError(f"{topic}: timestamps jump by {(int(times_ns[i + 1]) - int(times_ns[i])) * 1e-9:.4g} s at "
                        f"t={int(times_ns[i + 1])} ns, after t={int(times_ns[i])} ns (more than {max_gap_s:g} s: a "
                        "stamp from a clock that was not set yet? split the log there, or drop that message)")


def check_rate(times_ns: np.ndarray, rate_hz: float, topic: str) -> None:
    """Raise naming the topic when its median interval is under 3/4 of a label frame (1 / ``rate_hz``): two sweeps
    would then share one frame number and the labels come at uneven times."""
    if len(times_ns) < 3:
        return
    interval = float(np.median(np.diff(times_ns))) * 1e-9
    if interval < 0.75 / rate_hz:
        raise DataError(f"{topic}: the sweeps come every {1e3 * interval:.3g} ms ({1 / interval:.3g} Hz, median of the "
                        f"first {len(times_ns)}), but labels are made at {rate_hz:g} Hz from one sweep per frame; keep "
                        f"one sweep in {round(1 / (interval * rate_hz))} (e.g. drop the others when "
                        "converting the bag)")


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
