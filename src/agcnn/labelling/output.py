"""What ``agcnn label`` writes: the 4-column dataset split by time, a per-track summary, every rejected
detection with its reason, a summary, and on request a copy of the bag with the tracks as MarkerArray.

Everything is written into a temporary folder beside the output, which replaces the output only once
complete: an interrupted run leaves nothing half-written, and the input is only ever read.
"""

from __future__ import annotations

import contextlib
import csv
import json
from collections.abc import Iterator
from pathlib import Path
from typing import cast

import numpy as np
from rosbags.interfaces import ConnectionExtRosbag2
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from .. import files
from ..data import PHASES
from ..onvehicle import phase_of, start_phases, track_phases
from . import rosio
from .pipeline import DETECTION_COLUMNS, REJECTION_COLUMNS, LabelResult
from .world import subsample

RATES = {"": 1, "-2.5hz": 4}  # dataset name suffix → every n-th 10 Hz frame


@contextlib.contextmanager
def atomic_folder(out: Path, inputs: list[Path], force: bool = False) -> Iterator[Path]:
    """A temporary folder that replaces ``out`` when the block completes, and is removed if it fails
    (``files.atomic_folder``), after ``files.check_output_folder``'s checks."""
    files.check_output_folder(out, inputs, force, "label")
    with files.atomic_folder(out, "label") as temporary:
        yield temporary


def write_rows(path: Path, rows: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, rows, fmt=["%d", "%d", "%.4f", "%.4f"], delimiter="\t")


def write_dataset(out: Path, name: str, log: str, rows: np.ndarray, phase: str | None = None,
                  frames: int | None = None) -> dict[str, int]:
    """``<out>/<name>{,-2.5hz}/<phase>/<log>.txt``: the whole log in ``phase``, or split by time over ``frames``
    3/5 : 1/5 : 1/5, each track in the phase where it starts (``onvehicle.track_phases``). Returns the rows each
    phase got at the full rate."""
    written = {folder: 0 for folder in PHASES}
    total = frames if frames is not None else int(rows[:, 0].max()) + 1 if len(rows) else 0
    # where each walk starts at the full rate: every rate puts it in that phase (a subsampled walk's first row
    # may lie past the cut its full-rate first row is before)
    starts = start_phases(phase_of(rows[:, 0], total), rows[:, 1]) if phase is None and len(rows) else None
    for suffix, every in RATES.items():
        part = subsample(rows, every)
        if phase is not None:
            if len(part):
                write_rows(out / f"{name}{suffix}" / phase / f"{log}.txt", part)
            if every == 1:
                written[phase] = len(part)
            continue
        phases = track_phases(phase_of(part[:, 0], total), part[:, 1], starts)
        for index, folder in enumerate(PHASES):
            if (phases == index).any():
                write_rows(out / f"{name}{suffix}" / folder / f"{log}.txt", part[phases == index])
            if every == 1:
                written[folder] = int((phases == index).sum())
    return written


def track_summary(rows: np.ndarray, rate_hz: float) -> list[dict]:
    """Per track: first and last frame, points, path length (m) and mean speed (m/s)."""
    out = []
    for track in np.unique(rows[:, 1]):
        part = rows[rows[:, 1] == track]
        length = float(np.linalg.norm(np.diff(part[:, 2:4], axis=0), axis=1).sum())
        duration = (part[-1, 0] - part[0, 0]) / rate_hz
        out.append({"track_id": int(track), "first_frame": int(part[0, 0]), "last_frame": int(part[-1, 0]),
                    "points": len(part), "length_m": round(length, 3),
                    "mean_speed_mps": round(length / duration, 3) if duration > 0 else 0.0})
    return out


def write_csv(path: Path, header: tuple[str, ...] | list[str], rows: list) -> None:
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        writer.writerows(rows)


def write_result(folder: Path, log: str, result: LabelResult, rate_hz: float, name: str = "labels",
                 phase: str | None = None, extra: dict | None = None) -> dict:
    """Every output of one labelled log into ``folder``; returns the summary written to summary.json."""
    frames = round((result.last_ns - result.first_ns) * 1e-9 * rate_hz) + 1
    phase_rows = write_dataset(folder, name, log, result.rows, phase, frames)
    tracks = track_summary(result.rows, rate_hz)
    write_csv(folder / "tracks.csv", list(tracks[0]) if tracks else ["track_id"], [list(t.values()) for t in tracks])
    write_csv(folder / "rejected.csv", REJECTION_COLUMNS, result.rejected)
    detections = result.detections.copy()
    columns = list(DETECTION_COLUMNS)
    table = [[int(r[0]) + result.first_ns, int(r[1]), int(r[2]) + result.first_ns, *r[3:].tolist()] for r in detections]
    write_csv(folder / "detections.csv", ["time_ns", "frame", "image_ns", *columns[3:]], table)
    summary = {"log": log, "first_stamp_ns": result.first_ns, "frames": frames, "rate_hz": rate_hz,
               "seconds": round(result.seconds, 3), "cpu_seconds": round(result.cpu_seconds, 3),
               "sweeps_per_cpu_second": round(result.counts["sweeps"] / result.cpu_seconds, 2),
               "counts": result.counts, "phase_rows": phase_rows, **(extra or {})}
    (folder / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


# --- tracks (and forecasts) in a copy of the bag -----------------------------------------------------

def _marker(stamp: int, frame_id: str, ns: str, marker_id: int, kind: int, points: np.ndarray,
            colour: tuple[float, float, float, float], scale: float, lifetime_ns: int, text: str = "",
            ground: float = 0.0) -> object:
    m = rosio.msg
    centre = points[-1] if kind != 4 else np.zeros(2)  # 4: LINE_STRIP, whose points carry the positions
    sec, nanosec = divmod(lifetime_ns, 1_000_000_000)
    return m("visualization_msgs/msg/Marker", header=rosio.header(stamp, frame_id), ns=ns, id=marker_id, type=kind,
             action=0, pose=rosio.pose(float(centre[0]), float(centre[1]), ground + 0.9 if kind == 3 else ground, 0.0),
             scale=m("geometry_msgs/msg/Vector3", x=scale, y=scale, z=1.8 if kind == 3 else scale),
             color=m("std_msgs/msg/ColorRGBA", r=colour[0], g=colour[1], b=colour[2], a=colour[3]),
             lifetime=m("builtin_interfaces/msg/Duration", sec=sec, nanosec=nanosec), frame_locked=False,
             points=[m("geometry_msgs/msg/Point", x=float(x), y=float(y), z=0.05) for x, y in points] if kind == 4 else [],
             # a line's points are relative to its pose, which stands at the ground height
             colors=[], texture_resource="",
             texture=m("sensor_msgs/msg/CompressedImage", header=rosio.header(stamp, frame_id), format="",
                       data=np.zeros(0, np.uint8)),
             uv_coordinates=[], text=text, mesh_resource="",
             mesh_file=m("visualization_msgs/msg/MeshFile", filename="", data=np.zeros(0, np.uint8)),
             mesh_use_embedded_materials=False)


def track_markers(rows: np.ndarray, first_ns: int, rate_hz: float, frame_id: str = "map", history: int = 20,
                  forecasts: dict[int, dict[int, np.ndarray]] | None = None,
                  ground: float = 0.0) -> list[tuple[int, object]]:
    """(time, MarkerArray) per frame: a cylinder per track, its last ``history`` positions as a line and,
    where given, the forecast path of the track (``forecasts[frame][track]`` (T, 2)), standing at ``ground``
    (the height of the ground in ``frame_id``: a GNSS odometry's altitude)."""
    step = round(1e9 / rate_hz)
    out = []
    # rows by (track, frame) once: a track's last ``history`` positions are then one slice (no scan per frame)
    ordered = rows[np.lexsort((rows[:, 0], rows[:, 1]))]
    frames, tracks = ordered[:, 0].astype(np.int64), ordered[:, 1].astype(np.int64)
    width = int(frames.max()) + history + 1 if len(frames) else 1
    keys = tracks * width + frames  # sorted
    starts = np.searchsorted(keys, tracks * width + np.maximum(frames - history + 1, 0))
    by_frame = np.argsort(frames, kind="stable")
    for group in np.split(by_frame, np.flatnonzero(np.diff(frames[by_frame])) + 1) if len(frames) else []:
        frame = int(frames[group[0]])
        stamp = first_ns + frame * step
        markers = []
        for row in group:
            track, path = int(tracks[row]), ordered[starts[row]: row + 1, 2:4]
            hue = ((track * 0.618) % 1.0, 0.6, 1.0 - (track * 0.618) % 1.0, 0.9)
            markers.append(_marker(stamp, frame_id, "tracks", int(track), 3, path, hue, 0.5, 2 * step, str(track),
                                   ground))
            if len(path) > 1:
                markers.append(_marker(stamp, frame_id, "history", int(track), 4, path, hue, 0.05, 2 * step,
                                       ground=ground))
            if forecasts is not None and track in forecasts.get(int(frame), {}):
                future = np.vstack([path[-1:], forecasts[int(frame)][int(track)]])
                markers.append(_marker(stamp, frame_id, "forecast", int(track), 4, future, (1.0, 0.2, 0.2, 0.9),
                                       0.08, 2 * step, ground=ground))
        out.append((stamp, rosio.msg("visualization_msgs/msg/MarkerArray", markers=markers)))
    return out


def forecast_tracks(rows: np.ndarray, rate_hz: float, model: str) -> dict[int, dict[int, np.ndarray]]:
    """Forecast (T, 2) of every track at every frame where it is ready, by the streaming ``Predictor``
    of a trained model (e.g. the shipped ``onvehicle-probabilistic``): ``{frame: {track: path}}``."""
    from ..predictor import Predictor

    predictor = Predictor.from_checkpoint(model)
    out = {}
    for frame in np.unique(rows[:, 0].astype(np.int64)):  # the streaming API takes one frame at a time
        here = rows[rows[:, 0] == frame]
        forecasts = predictor.update(frame / rate_hz, {int(t): (x, y) for _, t, x, y in here.tolist()})
        out[int(frame)] = {cast(int, track): forecasts[track].point[0] for track in forecasts}  # the ids given above
    return out


def copy_bag_with_markers(source: Path, target: Path, topic: str, markers: list[tuple[int, object]]) -> None:
    """A new bag at ``target``: every message of ``source`` unchanged, plus the MarkerArrays on ``topic``."""
    store = rosio.typestore()
    with Reader(source) as reader:
        if topic in {c.topic for c in reader.connections}:
            raise ValueError(f"{source}: already has a topic {topic}; choose another with --topics")
        storage = StoragePlugin.MCAP if any(source.glob("*.mcap")) else StoragePlugin.SQLITE3
        with Writer(target, version=8, storage_plugin=storage) as writer:
            connections = {}
            for c in reader.connections:
                ext = c.ext
                assert isinstance(ext, ConnectionExtRosbag2)  # a rosbag2 reader's connections
                connections[c.id] = writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, rihs01=c.digest,
                                                          serialization_format=ext.serialization_format,
                                                          offered_qos_profiles=ext.offered_qos_profiles)
            out = writer.add_connection(topic, "visualization_msgs/msg/MarkerArray", typestore=store)
            pending = iter(markers)
            upcoming = next(pending, None)
            for connection, time_ns, raw in reader.messages():
                while upcoming is not None and upcoming[0] <= time_ns:
                    writer.write(out, upcoming[0], store.serialize_cdr(upcoming[1], "visualization_msgs/msg/MarkerArray"))
                    upcoming = next(pending, None)
                writer.write(connections[connection.id], time_ns, raw)
            while upcoming is not None:
                writer.write(out, upcoming[0], store.serialize_cdr(upcoming[1], "visualization_msgs/msg/MarkerArray"))
                upcoming = next(pending, None)
