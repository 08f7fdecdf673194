"""``agcnn simulate-log``: real top-down crowds → synthetic vehicle logs (ROS 2 bag + ground truth).

Sources are the clips ``agcnn vehicle-view`` reads (CITR with the golf cart's own track, or the
synthetic back-and-forth drive; ETH/UCY raw files with the synthetic drive), resampled to the lidar's
10 Hz by the same code. Phases split each recording session by time exactly as vehicle-view does
(3/5 : 1/5 : 1/5), so ``--phase test`` gives the logs of the test part of every session: one log per
clip with frames in that phase. Camera frames (30 Hz) interpolate pedestrians and the vehicle linearly
between sweeps. With ``images`` each camera also publishes a rendered JPEG (``render.py``) at the lidar
rate, at the sweep's own camera frame (the one the labeller pairs with the sweep), as
``sensor_msgs/msg/CompressedImage`` on the topics' image topic.
"""

from __future__ import annotations

import json
import time
import zlib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..data import PHASES
from ..files import atomic_folder, check_output_folder
from ..labelling.config import Topics
from ..onvehicle import SPLIT_FRACTIONS, _clips, phase_of, session_offsets
from ..vehicle import Platform, SensorConfig
from .cameras import CameraConfig, DetectorConfig, Rig
from .lidar import LidarConfig, ray_directions, sweep
from .raycast import PERSON
from .render import RenderConfig, Renderer
from .scene import WorldConfig, build_scene
from .writer import LogWriter, source_counts

FRAMES_PER_SWEEP = 3  # 30 Hz cameras, 10 Hz lidar


@dataclass(frozen=True)
class SimConfig:
    lidar: LidarConfig = field(default_factory=LidarConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    min_points: int = 5  # a pedestrian hit by this many lidar points counts as visible (K of the contract)
    stamp_base_s: int = 1_700_000_000  # bag time of a session's first frame
    storage: str = "sqlite3"
    images: bool = False  # also render each camera's image at every sweep (CompressedImage JPEG)
    render: RenderConfig = field(default_factory=RenderConfig)

    def __post_init__(self) -> None:
        if self.min_points < 1:
            raise ValueError(f"min_points must be at least 1, got {self.min_points}")
        if self.lidar.rate_hz != SensorConfig().rate_hz or self.camera.rate_hz != FRAMES_PER_SWEEP * self.lidar.rate_hz:
            raise ValueError(f"simulate-log runs the lidar at {SensorConfig().rate_hz} Hz (the vehicle-view rate) "
                             f"and the cameras at {FRAMES_PER_SWEEP}× that")


@dataclass
class Source:
    """One clip's part in one phase: sweeps ``begin:end`` of its (F, P, 2) positions at 10 Hz."""

    dataset: str
    session: str
    clip: str
    ped_ids: np.ndarray
    positions: np.ndarray
    platform: Platform
    platform_kind: str
    offset: int  # the clip's first frame on its session's time axis
    session_frames: int  # the session's length, which the phases split by time
    phase: str
    begin: int
    end: int


def load_clips(citr: Path | None, eth_ucy: Path | None) -> list[Source]:
    """Every clip whole (phase "all"), read and resampled to 10 Hz by vehicle-view's readers."""
    dataset = "citr" if citr is not None else "eth_ucy"
    clips = list(_clips(citr, eth_ucy, SensorConfig()))
    if not clips:
        raise ValueError("no source clips found (CITR: <dir>/*/*_traj_ped_filtered.csv; ETH/UCY: <dir>/*.txt)")
    offsets, totals = session_offsets([c[0] for c in clips], [c[3].shape[0] for c in clips])
    return [Source(dataset, session, name, ped_ids, positions, platform, kind, offset, total, "all", 0, positions.shape[0])
            for (session, name, ped_ids, positions, platform, kind), offset, total in zip(clips, offsets, totals)]


def select(clips: list[Source], phase: str = "all", clip: str | None = None) -> list[Source]:
    """The clips (or one clip) cut to their frames in ``phase`` ("train", "val", "test" or "all")."""
    if clip is not None and clip not in [c.clip for c in clips]:
        raise ValueError(f"clip {clip!r} not found; clips: {', '.join(c.clip for c in clips)}")
    sources = []
    for source in clips:
        if clip is not None and source.clip != clip:
            continue
        frames = np.arange(source.begin, source.end)
        if phase != "all":
            frames = frames[phase_of(source.offset + frames, source.session_frames) == PHASES.index(phase)]
        if len(frames):
            sources.append(replace(source, phase=phase, begin=int(frames[0]), end=int(frames[-1]) + 1))
    if not sources:
        raise ValueError(f"no frames of {clip or 'any clip'} in phase {phase!r}")
    return sources


def find_sources(citr: Path | None, eth_ucy: Path | None, phase: str = "all", clip: str | None = None) -> list[Source]:
    """``select(load_clips(citr, eth_ucy), phase, clip)``."""
    return select(load_clips(citr, eth_ucy), phase, clip)


def _lerp(a: np.ndarray, b: np.ndarray, frac: float) -> np.ndarray:
    return a + frac * (b - a)


def simulate_log(source: Source, log: Path, config: SimConfig, seed: int, seconds: float | None = None,
                 topics: Topics | None = None, progress: bool = True) -> dict:
    """Simulate ``source`` into the new log folder ``log`` (bag/ + truth/); returns the log's summary."""
    topics = topics or Topics()
    if len(topics.cameras) != len(config.camera.yaws_deg):
        raise ValueError(f"{len(topics.cameras)} camera topics for {len(config.camera.yaws_deg)} cameras")
    if seconds is not None and seconds <= 0:
        raise ValueError(f"seconds must be positive, got {seconds}")
    end = source.end if seconds is None else min(source.end, source.begin + max(1, round(seconds * config.lidar.rate_hz)))
    frames = np.arange(source.begin, end)
    positions, platform = source.positions, source.platform
    pose = np.stack([platform.x, platform.y, np.unwrap(platform.heading)], -1)  # (F, 3)
    velocity = np.gradient(pose, 1.0 / config.lidar.rate_hz, axis=0) if len(pose) > 1 else np.zeros_like(pose)
    rng = np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(source.clip.encode())]))
    scene = build_scene(positions[frames], source.ped_ids, pose[frames, :2], config.world, rng)
    rig, directions = Rig(config.camera, config.detector), ray_directions(config.lidar)
    # appearance draws from its own generator: with or without images the lidar and the detections are the same
    renderer = (Renderer(config.camera, scene, np.random.default_rng(
        np.random.SeedSequence([seed, zlib.crc32(source.clip.encode()), 1])), config.render) if config.images else None)
    step_ns = round(1e9 / config.lidar.rate_hz)

    def stamp(frame: int, sub: int = 0) -> int:
        return (config.stamp_base_s * 1_000_000_000 + (source.offset + frame) * step_ns
                + round(sub * 1e9 / config.camera.rate_hz))

    sim_seconds = 0.0
    with LogWriter(log, topics, config.lidar, config.camera, storage=config.storage) as writer:
        writer.static(stamp(int(frames[0])))
        bar = tqdm(frames, desc=source.clip, unit="sweep", disable=not progress, leave=False)
        for k in bar:
            start = time.perf_counter()
            cylinders, boards = scene.objects(positions[k])
            x, y, yaw = pose[k].tolist()
            cloud = sweep(config.lidar, directions, x, y, yaw, cylinders, boards, rng)
            lidar_points = np.bincount(cloud.index[cloud.kind == PERSON], minlength=len(source.ped_ids))
            images = []
            for sub in range(FRAMES_PER_SWEEP if k + 1 < len(positions) else 1):
                frac = sub / FRAMES_PER_SWEEP
                ped = _lerp(positions[k], positions[k + 1], frac) if sub else positions[k]
                at = _lerp(pose[k], pose[k + 1], frac) if sub else pose[k]
                objects = scene.objects(ped) if sub else (cylinders, boards)
                images.append((sub, at, rig.detect(scene, ped, at[0], at[1], at[2], objects[0], objects[1], rng)))
            camera_visibility = np.max([d.visibility for d in images[0][2]], axis=0)
            pictures = [renderer.encode(renderer.render(i, x, y, yaw, positions[k], found))
                        for i, found in enumerate(images[0][2])] if renderer is not None else []
            visible = (lidar_points >= config.min_points) | (camera_visibility >= config.detector.visibility_low)
            sim_seconds += time.perf_counter() - start
            writer.cloud(stamp(k), cloud.points)
            for sub, at, found in images:
                writer.odometry(stamp(k, sub), at, velocity[k])
                writer.images(stamp(k, sub), found)
            if pictures:
                writer.pictures(stamp(k), pictures)
            writer.truth(stamp(k), scene, positions[k], lidar_points, camera_visibility, visible)
        meta = {"source": {"dataset": source.dataset, "session": source.session, "clip": source.clip,
                           "platform": source.platform_kind, "phase": source.phase,
                           "split_fractions": SPLIT_FRACTIONS, "frames": [int(frames[0]), int(frames[-1]) + 1],
                           "session_frame_offset": source.offset, "session_frames": source.session_frames},
                "time_step_s": 1.0 / config.lidar.rate_hz, "seed": seed, "sweeps": len(frames),
                "first_stamp_ns": stamp(int(frames[0])), "topics": asdict(topics),
                "config": asdict(config), "camera_k": config.camera.k.tolist(),
                "camera_extrinsics": [m.round(6).tolist() for m in config.camera.extrinsics()],
                "visible_rule": f"lidar_points >= {config.min_points} or camera_visibility >= "
                                f"{config.detector.visibility_low}",
                "posters": len(scene.posters.xy), "poles": len(scene.poles),
                "detections": source_counts(writer.detections),
                "simulation_seconds_per_sweep": sim_seconds / len(frames)}
        writer.finish(scene, meta)
    return meta


def write_logs(out: Path, sources: list[Source], config: SimConfig, seed: int, inputs: list[Path],
               seconds: float | None = None, force: bool = False, single: bool = False,
               topics: Topics | None = None, progress: bool = True) -> list[dict]:
    """Write one log at ``out`` (``single``) or one per source under ``out/<clip>/``, atomically."""
    check_output_folder(out, inputs, force, "simulate-log")
    with atomic_folder(out, "simulate-log") as temporary:
        summaries = []
        for source in tqdm(sources, desc="logs", unit="log", disable=not progress or single):
            log = temporary if single else temporary / source.clip
            summaries.append(simulate_log(source, log, config, seed, seconds, topics, progress))
        if not single:
            index = [{"log": s["source"]["clip"], **{k: s[k] for k in ("sweeps", "detections")},
                      "session": s["source"]["session"]} for s in summaries]
            (temporary / "index.json").write_text(json.dumps({"phase": sources[0].phase, "logs": index}, indent=1) + "\n")
    return summaries
