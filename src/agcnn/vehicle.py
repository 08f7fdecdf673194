"""On-vehicle observability: what a car's sensors would see of a top-down crowd recording.

Pipeline (``agcnn vehicle-view``): top-down tracks and a platform track → resample to
the sensor rate → per frame, hide pedestrians outside the cameras' field of view or
the lidar's range, behind a nearer pedestrian (disc model) or behind the vehicle
body, or lost to detection dropout → add position noise → break tracks where a
pedestrian is unseen and linearly interpolate gaps of up to ``max_gap`` frames, as the
paper's labelling pipeline does. Everything is vectorised over pedestrians per frame.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .data import DataError, parse_number

HIDDEN_REASONS = ("visible", "fov", "range", "pedestrian", "vehicle", "dropout")


@dataclass(frozen=True)
class SensorConfig:
    """Sensor suite on the platform, defaults after the paper's EV: three front cameras and a VLP-16."""

    camera_yaws_deg: tuple[float, ...] = (-60.0, 0.0, 60.0)  # camera headings relative to the vehicle
    camera_hfov_deg: float = 70.0  # horizontal field of view of each camera
    max_range: float = 30.0  # lidar range at which pedestrians are still clustered and classified (m)
    min_range: float = 0.5
    mount_offset: float = 1.4  # sensor position ahead of the vehicle's centre (m): cameras at the front
    body_length: float = 2.6  # vehicle body rectangle around the reference point (m)
    body_width: float = 1.3
    pedestrian_radius: float = 0.25  # disc radius for pedestrian–pedestrian occlusion (m)
    # a pedestrian is hidden by a nearer one covering more than this share of its width as seen from the sensor
    # (the simulated detector of ``simulate-log`` still finds a person with a quarter of the body in view)
    occluded_share: float = 0.75
    dropout: float = 0.05  # probability a visible pedestrian is missed in a frame
    noise_std: float = 0.05  # position noise (m)
    max_gap: int = 3  # longest run of unseen frames filled by interpolation
    rate_hz: float = 10.0


@dataclass
class Platform:
    """Vehicle pose per output frame: x, y (m) and heading (rad), arrays of shape (F,)."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray


@dataclass
class VehicleView:
    """Result of the sensor model on F frames and P pedestrians."""

    rows: np.ndarray  # (R, 4) frame, track_id, x, y: the on-vehicle tracks (world frame)
    walks: np.ndarray  # (R,) the pedestrian id of each row's track (one walk may be several tracks)
    noisy: np.ndarray  # (F, P, 2) every pedestrian's position with the sensor noise, NaN where absent
    reason: np.ndarray  # (F, P) index into HIDDEN_REASONS, -1 where the pedestrian is not in the recording
    ped_ids: np.ndarray  # (P,)
    interpolated: int = 0
    tracks: int = 0
    summary: dict = field(default_factory=dict)


def resample(times: np.ndarray, ids: np.ndarray, xy: np.ndarray, rate_hz: float, source_step: float,
             source: str = "the recording") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linearly interpolate each pedestrian's track onto the grid t = k / rate_hz inside its own time span, but
    never across a hole in it: a grid time whose two neighbouring samples of the track lie more than 1.5
    ``source_step`` apart stays NaN (a track annotated at 0–0.4 s and again from 8 s is not 8 s of walking).

    Returns (ped_ids (P,), positions (F, P, 2) with NaN outside a track, frame times (F,)); ``source`` names the
    file in the error for a recording shorter than one output frame.
    """
    peds = np.unique(ids)
    start, stop = times.min(), times.max()
    grid = np.arange(math.ceil(start * rate_hz), math.floor(stop * rate_hz) + 1) / rate_hz
    if not len(grid):
        raise DataError(f"{source}: spans {stop - start:.3g} s, less than one {rate_hz:g} Hz frame")
    out = np.full((len(grid), len(peds), 2), np.nan)
    for p, ped in enumerate(peds):  # one interpolation per track (not per frame)
        sel = ids == ped
        t, order = times[sel], np.argsort(times[sel])
        t = t[order]
        inside = np.flatnonzero((grid >= t[0]) & (grid <= t[-1]))
        after = np.searchsorted(t, grid[inside])  # the first sample at or after each grid time
        bridged = (t[after] == grid[inside]) | (t[after] - t[np.maximum(after - 1, 0)] <= 1.5 * source_step)
        inside = inside[bridged]
        for axis in range(2):
            out[inside, p, axis] = np.interp(grid[inside], t, xy[sel][order, axis])
    return peds, out, grid


def _angle_wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def visibility(positions: np.ndarray, platform: Platform, config: SensorConfig, rng: np.random.Generator,
               chunk: int = 64) -> np.ndarray:
    """Reason code (F, P) for every pedestrian and frame; positions (F, P, 2) with NaN where absent.

    Frames are processed in chunks so the (frames, P, P) occlusion test fits in memory for long recordings.
    """
    dropped = rng.random(positions.shape[:2]) < config.dropout
    parts = []
    for begin in range(0, positions.shape[0], chunk):
        window = slice(begin, begin + chunk)
        part = Platform(platform.x[window], platform.y[window], platform.heading[window])
        parts.append(_visibility(positions[window], part, config, dropped[window]))
    return np.concatenate(parts)


def _visibility(positions: np.ndarray, platform: Platform, config: SensorConfig, dropped: np.ndarray) -> np.ndarray:
    peds = positions.shape[1]
    reason = np.where(np.isnan(positions[..., 0]), -1, 0)
    sensor = np.stack([platform.x + config.mount_offset * np.cos(platform.heading),
                       platform.y + config.mount_offset * np.sin(platform.heading)], -1)  # (F, 2)
    rel = positions - sensor[:, None]
    dist = np.hypot(rel[..., 0], rel[..., 1])
    bearing = _angle_wrap(np.arctan2(rel[..., 1], rel[..., 0]) - platform.heading[:, None])
    yaws = np.deg2rad(np.asarray(config.camera_yaws_deg))
    in_fov = (np.abs(_angle_wrap(bearing[..., None] - yaws)) <= np.deg2rad(config.camera_hfov_deg) / 2).any(-1)
    present = reason == 0
    reason[present & ~in_fov] = HIDDEN_REASONS.index("fov")
    out_of_range = (dist > config.max_range) | (dist < config.min_range)
    reason[(reason == 0) & out_of_range] = HIDDEN_REASONS.index("range")

    # pedestrian j occludes i when j is nearer and its disc covers more than ``occluded_share`` of i's angular
    # width as seen from the sensor: i spans ±a_i around its bearing and j ±a_j around a bearing θ away
    # (a = asin(r / d)); each nearer pedestrian counts on its own, not the union of what several cover
    unit = rel / np.where(dist > 0, dist, 1.0)[..., None]
    along = np.einsum("fid,fjd->fij", unit, rel)  # j's position along the sight line to i
    cross = np.abs(unit[..., :, None, 0] * rel[..., None, :, 1] - unit[..., :, None, 1] * rel[..., None, :, 0])
    apart = np.arctan2(cross, along)  # (F, i, j): angle between the bearings to i and to j
    half = np.arcsin(np.clip(config.pedestrian_radius / np.maximum(dist, 1e-9), 0.0, 1.0))  # (F, P)
    own, other = half[:, :, None], half[:, None, :]
    covered = np.clip(np.minimum(own, apart + other) - np.maximum(-own, apart - other), 0.0, None) / (2 * own)
    nearer = (dist[:, None, :] < dist[:, :, None]) & present[:, None, :]
    with np.errstate(invalid="ignore"):  # absent pedestrians (NaN) never occlude: ``present`` drops them
        blocked = (nearer & (covered > config.occluded_share) & ~np.eye(peds, dtype=bool)).any(-1)
    reason[(reason == 0) & blocked] = HIDDEN_REASONS.index("pedestrian")

    behind_body = _crosses_body(sensor, positions, platform, config)
    reason[(reason == 0) & behind_body] = HIDDEN_REASONS.index("vehicle")
    reason[(reason == 0) & dropped] = HIDDEN_REASONS.index("dropout")
    return reason


def _crosses_body(sensor: np.ndarray, positions: np.ndarray, platform: Platform, config: SensorConfig) -> np.ndarray:
    """(F, P): the sight line from the sensor to the pedestrian enters the vehicle's rectangle (slab test).

    A sensor inside the rectangle (roof mount) looks over the body: nothing is hidden by it.
    """
    cos, sin = np.cos(platform.heading)[:, None], np.sin(platform.heading)[:, None]

    def to_body(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dx, dy = points[..., 0] - platform.x[:, None], points[..., 1] - platform.y[:, None]
        return cos * dx + sin * dy, -sin * dx + cos * dy

    sx, sy = to_body(np.broadcast_to(sensor[:, None], positions.shape))
    px, py = to_body(positions)
    half = np.array([config.body_length / 2, config.body_width / 2])
    t_enter, t_exit = np.full(px.shape, 1e-6), np.ones(px.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        for start, end, h in ((sx, px, half[0]), (sy, py, half[1])):
            delta = end - start
            t1, t2 = (-h - start) / delta, (h - start) / delta
            lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
            parallel = delta == 0
            lo = np.where(parallel, np.where(np.abs(start) <= h, -np.inf, np.inf), lo)
            hi = np.where(parallel, np.where(np.abs(start) <= h, np.inf, -np.inf), hi)
            t_enter, t_exit = np.maximum(t_enter, lo), np.minimum(t_exit, hi)
    outside = (np.abs(sx) > half[0]) | (np.abs(sy) > half[1])
    return (t_enter < t_exit) & ~np.isnan(px) & outside


def build_tracks(positions: np.ndarray, visible: np.ndarray, max_gap: int, first_frame: int = 0
                 ) -> tuple[np.ndarray, int, np.ndarray]:
    """Split each pedestrian's visible frames into tracks, interpolating gaps of at most ``max_gap`` frames.

    Returns rows (frame, track_id, x, y), the number of interpolated points, and each track's pedestrian (the
    column of ``positions``; track k is ``owners[k - 1]``): a walk broken by a longer gap is several tracks.
    """
    rows, interpolated, owners = [], 0, []
    for p in range(positions.shape[1]):
        seen = np.nonzero(visible[:, p])[0]
        if len(seen) == 0:
            continue
        breaks = np.nonzero(np.diff(seen) > max_gap + 1)[0]
        for segment in np.split(seen, breaks + 1):
            owners.append(p)
            frames = np.arange(segment[0], segment[-1] + 1)
            xy = np.stack([np.interp(frames, segment, positions[segment, p, a]) for a in range(2)], -1)
            interpolated += len(frames) - len(segment)
            rows.append(np.column_stack([frames + first_frame, np.full(len(frames), len(owners)), xy]))
    return (np.concatenate(rows) if rows else np.zeros((0, 4))), interpolated, np.asarray(owners, dtype=np.int64)


def track_walks(rows: np.ndarray, owners: np.ndarray, ped_ids: np.ndarray) -> np.ndarray:
    """The pedestrian id (R,) of each row of ``build_tracks``: its track's owner's id."""
    return ped_ids[owners[rows[:, 1].astype(np.int64) - 1]] if len(rows) else np.zeros(0)


def vehicle_view(positions: np.ndarray, ped_ids: np.ndarray, platform: Platform, config: SensorConfig,
                 seed: int = 0) -> VehicleView:
    """Apply the sensor model to (F, P, 2) positions (NaN where absent) seen from ``platform``."""
    rng = np.random.default_rng(seed)
    reason = visibility(positions, platform, config, rng)
    noisy = positions + rng.normal(0.0, config.noise_std, positions.shape)
    rows, interpolated, owners = build_tracks(noisy, reason == 0, config.max_gap)
    present = reason >= 0
    summary = {name: float((reason == i).sum() / max(present.sum(), 1)) for i, name in enumerate(HIDDEN_REASONS)}
    walks = track_walks(rows, owners, ped_ids)
    return VehicleView(rows=rows, walks=walks, noisy=noisy, reason=reason, ped_ids=ped_ids,
                       interpolated=interpolated, tracks=len(owners), summary=summary)


# --- CITR --------------------------------------------------------------------------------------

CITR_FPS = 29.97


def read_citr(path: str | os.PathLike, columns: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Numeric columns of a CITR csv (``id,frame,label,x_est,...``) and the file line (R,) of each row, with errors
    naming file and line. A UTF-8 byte-order mark (an Excel save) and spaces around the header's names are taken."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as handle:
            reader = csv.DictReader(handle)
            names = [name.strip() for name in reader.fieldnames or []]
            missing = [c for c in columns if c not in names]
            if missing:
                raise DataError(f"{path}: missing column(s) {missing} (the header names {names})")
            reader.fieldnames = names
            rows, lines = [], []
            for record in reader:  # blank lines are skipped: line_num is the record's own line
                try:
                    values = [parse_number(record[c]) for c in columns]
                except (AttributeError, ValueError):  # a short row's missing fields are None
                    raise DataError(f"{path}:{reader.line_num}: not a number in {record}") from None
                if not all(math.isfinite(v) for v in values):
                    raise DataError(f"{path}:{reader.line_num}: non-finite value")
                rows.append(values)
                lines.append(reader.line_num)
    except UnicodeDecodeError as error:
        raise DataError(f"{path}: not UTF-8 text (byte 0x{error.object[error.start]:02x} at offset {error.start})") from None
    if not rows:
        raise DataError(f"{path}: no rows")
    return np.asarray(rows), np.asarray(lines)


def _refuse_repeats(path: Path, keys: np.ndarray, lines: np.ndarray, what: str) -> np.ndarray:
    """The row order sorting ``keys`` (R, K) (the last column fastest); a DataError naming both lines of a repeat."""
    order = np.lexsort(keys.T[::-1])
    repeated = np.flatnonzero((np.diff(keys[order], axis=0) == 0).all(axis=1))
    if len(repeated):
        first, again = order[repeated[0]], order[repeated[0] + 1]
        raise DataError(f"{path}:{lines[again]}: {what} {' '.join(f'{v:g}' for v in keys[again])} again "
                        f"(first at line {lines[first]})")
    return order


def synthetic_platform(positions: np.ndarray, speed: float = 2.0, rate_hz: float = 10.0) -> Platform:
    """A drive back and forth along the crowd's longer extent, 4 m beside it, at ``speed`` m/s, turning at the ends."""
    valid = positions[~np.isnan(positions[..., 0])]
    lo, hi = valid.min(0), valid.max(0)
    axis = int(np.argmax(hi - lo))
    start, length = lo[axis] - 5.0, hi[axis] - lo[axis] + 10.0
    travelled = speed * np.arange(positions.shape[0]) / rate_hz
    phase = np.mod(travelled, 2 * length)
    outbound = phase < length
    xy = np.zeros((positions.shape[0], 2))
    xy[:, axis] = start + np.where(outbound, phase, 2 * length - phase)
    xy[:, 1 - axis] = lo[1 - axis] - 4.0
    forward = 0.0 if axis == 0 else np.pi / 2
    return Platform(xy[:, 0], xy[:, 1], np.where(outbound, forward, forward + np.pi))


def citr_clip(ped_csv: Path, config: SensorConfig) -> tuple[np.ndarray, np.ndarray, Platform, str]:
    """Resampled pedestrians (ped_ids, (F, P, 2)) and the platform: the golf cart where the clip has one."""
    peds, lines = read_citr(ped_csv, ("id", "frame", "x_est", "y_est"))
    _refuse_repeats(ped_csv, peds[:, :2], lines, "pedestrian and frame")  # two positions at one time: a spike
    ped_ids, positions, grid = resample(peds[:, 1] / CITR_FPS, peds[:, 0], peds[:, 2:4], config.rate_hz,
                                        1 / CITR_FPS, str(ped_csv))
    vehicle_csv = ped_csv.with_name(ped_csv.name.replace("_traj_ped_filtered", "_traj_veh_filtered"))
    if not vehicle_csv.exists():
        return ped_ids, positions, synthetic_platform(positions, rate_hz=config.rate_hz), "synthetic"
    veh, lines = read_citr(vehicle_csv, ("frame", "x_est", "y_est", "psi_est"))
    # one cart pose per frame, in time order (the interpolation and the heading's unwrapping need it)
    veh = veh[_refuse_repeats(vehicle_csv, veh[:, :1], lines, "frame")]
    t = veh[:, 0] / CITR_FPS
    heading = np.unwrap(veh[:, 3])
    # outside the cart's recorded span it holds its first / last pose (np.interp clamps)
    platform = Platform(np.interp(grid, t, veh[:, 1]), np.interp(grid, t, veh[:, 2]), np.interp(grid, t, heading))
    return ped_ids, positions, platform, "citr-vehicle"
