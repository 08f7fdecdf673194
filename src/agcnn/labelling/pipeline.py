"""Bag → world-frame pedestrian tracks: per sweep, detections → frustum clusters → classifier → world → tracker.

``label_bag`` streams the lidar sweeps once (memory stays flat on long logs); every other topic is
read first (``inputs.read_inputs``). A detector, a classifier with an image branch (or ``keep_patches``)
streams the camera images beside the sweeps (``patches.ImageBuffer``): the detector runs only on the image
of each camera nearest to a sweep (once per image), and each box's patch is cut from the image nearest to
its detection. Everything a stage rejects is kept with its reason.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .classifier import (
    PATCH,
    SHIPPED,
    ClusterNet,
    GeometricRule,
    load_classifier,
    pedestrian_probability,
    shape_features,
    voxelise,
)
from .clustering import ClusterConfig, best_cluster, cluster_labels
from .config import Topics
from .detector import OnnxDetector, PersonBoxes
from .inputs import DetectionStream, LogInputs, read_inputs, require_images
from .patches import ImageBuffer, as_float
from .projection import ground_points, in_boxes, project
from .rosio import BagError, BagReader, read_pointcloud2, stamp_ns
from .sync import check_gaps, check_rate, nearest
from .tracking import Tracker, TrackerConfig
from .world import fill_gaps, label_track_ids, smooth, to_world

CLASSIFIERS = ("cnn", "geometric", "none")
RATE_SWEEPS = 21  # the lidar rate is checked on the median interval of the first sweeps (sync.check_rate)
SHARED_FRAME_SHARE = 0.05  # more of the sweeps sharing a frame number with the one before: a lidar too fast
MAX_BOX_SIZE = 2.0  # a box wider (taller) than this many image widths (heights) is a bad_box_size
# times are offsets from LabelResult.first_ns (exact in float64 for 100 days of log)
DETECTION_COLUMNS = ("sweep_offset_ns", "frame", "image_offset_ns", "camera", "cx", "cy", "w", "h", "score", "x", "y",
                     "sensor_x", "sensor_y", "probability", "thickness", "width", "height", "points", "pedestrian",
                     "tracker_id", "track_id")  # track_id: the label files' and tracks.csv's id, 0 for none
REJECTION_COLUMNS = ("time_ns", "camera", "cx", "cy", "w", "h", "score", "reason")


@dataclass(frozen=True)
class LabelConfig:
    max_dt_ms: float = 50.0  # largest gap between a sweep and the camera frame used with it
    image_wait_ms: float = 1000.0  # streamed images: how far past a sweep's window the bag may run before a
    # camera without an image there counts as missing for that sweep (bounds memory when a camera stops)
    min_score: float = 0.3  # detector confidence below which a box is not used
    person_class: str = "person"
    ground_clearance: float = 0.2  # lidar points lower than this above the ground plane are ground (m)
    max_height: float = 2.6  # and higher than this are not on a pedestrian (m)
    max_range: float = 40.0  # m from the lidar
    classifier: str = "cnn"  # "cnn", "geometric" (the PCA rule) or "none" (every cluster is a pedestrian)
    threshold: float = 0.5  # pedestrian probability of the CNN
    surface_offset: float | None = None  # m from the visible surface to the body centre; None: the classifier file's
    max_gap: int = 3  # longest gap of sweeps filled by linear interpolation (G)
    smooth_window: int = 9  # sweeps of the Savitzky–Golay smoothing of every track (0: off)
    lidar_search: float = 1.0  # m around a confirmed track with no box this sweep searched for its cluster (0: off)
    rate_hz: float = 10.0  # lidar rate: frame numbers are time × rate
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)

    def __post_init__(self) -> None:
        if self.classifier not in CLASSIFIERS:
            raise ValueError(f"classifier must be one of {CLASSIFIERS}, got {self.classifier!r}")


@dataclass
class LabelResult:
    rows: np.ndarray  # (R, 4) frame, track id, x, y after gap filling (world frame)
    detections: np.ndarray  # (D, len(DETECTION_COLUMNS)) every detection that got a cluster
    rejected: list[tuple]  # REJECTION_COLUMNS per rejected detection
    first_ns: int  # time of frame 0
    last_ns: int  # time of the last sweep
    counts: dict[str, int]
    seconds: float  # wall-clock time
    cpu_seconds: float  # CPU time of this process (one thread): the one-core cost on a shared machine
    voxels: torch.Tensor | None = None  # (D, 1, G, G, G) with keep_voxels (classifier training)
    patches: np.ndarray | None = None  # (D, 3, H, W) uint8 RGB with keep_patches (classifier training)
    world_frame: str = "map"  # the odometry's frame_id: the frame of the labels' positions (and of track markers)
    ground_height: float = 0.0  # the vehicle's median height in that frame (a GNSS altitude): where markers stand


@dataclass
class Sweep:
    """One sweep's candidates: camera, image time, box (4,), score and the cluster's point indices of each."""

    camera: list[int] = field(default_factory=list)
    image_ns: list[int] = field(default_factory=list)
    box: list[np.ndarray] = field(default_factory=list)
    score: list[float] = field(default_factory=list)
    members: list[np.ndarray] = field(default_factory=list)


class Labeller:
    """The per-sweep stages for one log; ``run`` feeds it every sweep."""

    def __init__(self, inputs: LogInputs, config: LabelConfig, model: ClusterNet | None, rule: GeometricRule | None,
                 surface_offset: float, keep_voxels: bool = False, images: ImageBuffer | None = None,
                 keep_patches: bool = False, detector: OnnxDetector | None = None) -> None:
        self.inputs, self.config, self.model, self.rule = inputs, config, model, rule
        self.detector = detector  # run on the streamed images instead of reading recorded detections
        self.detected: dict[int, tuple[int, PersonBoxes]] = {}  # camera → (image time, boxes) of its last run
        self.surface_offset = surface_offset
        self.keep_voxels, self.keep_patches = keep_voxels, keep_patches
        self.images = images  # the camera images, when patches are cut
        self.patches: list[np.ndarray] = []
        self.sensor = inputs.base_from_lidar[:2, 3]
        self.tracker = Tracker(config.tracker)
        self.rejected: list[tuple] = []
        self.detections: list[np.ndarray] = []
        self.voxels: list[torch.Tensor] = []
        self.counts = {"sweeps": 0, "sweeps_without_pose": 0, "odometry_dropped": inputs.odometry_dropped,
                       "points": 0, "nan_points": 0,
                       "camera_frames_missing": 0, "lidar_only_clusters": 0, "detector_runs": 0, "most_sweeps_waiting": 0,
                       "most_images_buffered": 0, "sweeps_sharing_a_frame": 0}
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self.last_frame: int | None = None
        self.first_shared_ns: int | None = None  # the first sweep whose frame number the sweep before had

    def points(self, cloud: np.ndarray) -> np.ndarray:
        """Finite, non-ground points below ``max_height`` and within range, in base_link (M, 3)."""
        finite = np.isfinite(cloud[:, :3]).all(1)
        self.counts["points"] += len(cloud)
        self.counts["nan_points"] += int((~finite).sum())
        T = self.inputs.base_from_lidar
        xyz = cloud[finite, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        c = self.config
        reach = np.hypot(xyz[:, 0] - self.sensor[0], xyz[:, 1] - self.sensor[1])
        return xyz[(xyz[:, 2] > c.ground_clearance) & (xyz[:, 2] < c.max_height) & (reach < c.max_range)]

    def reject(self, t: int, camera: int, boxes: np.ndarray, scores: np.ndarray, reason: str) -> None:
        """Record boxes of the image at time ``t`` (ns) as rejected for ``reason``."""
        self.rejected.extend((t, self.inputs.cameras[camera].camera.name, *b, s, reason)
                             for b, s in zip(boxes.tolist(), scores.tolist()))

    def frame(self, t: int, index: int, stream: DetectionStream) -> tuple[int, np.ndarray, np.ndarray, list[str]] | None:
        """Time, boxes, scores and classes of the camera's frame nearest the sweep (None if none within max_dt):
        recorded, or the detector's on that image (run once per image)."""
        if self.detector is None:
            i = int(nearest(np.array([t]), stream.times_ns, int(self.config.max_dt_ms * 1e6))[0])
            return None if i < 0 else (int(stream.times_ns[i]), stream.boxes[i], stream.scores[i], stream.classes[i])
        assert self.images is not None
        if not self.images.has(index, t):
            return None
        stamp, image = self.images.image(index, t, stream.camera.width, stream.camera.height)
        if index not in self.detected or self.detected[index][0] != stamp:
            self.counts["detector_runs"] += 1
            self.detected[index] = (stamp, self.detector(image))
        found = self.detected[index][1]
        return stamp, found.boxes, found.scores, [self.config.person_class] * len(found.scores)

    def boxes(self, t: int, index: int, stream: DetectionStream) -> tuple[np.ndarray, np.ndarray, int]:
        """The usable boxes and scores of the frame nearest the sweep and its time; the others are rejected."""
        frame = self.frame(t, index, stream)
        if frame is None:
            self.counts["camera_frames_missing"] += 1
            return np.zeros((0, 4)), np.zeros(0), -1
        t, boxes, scores, classes = frame
        cam = stream.camera
        checks = [  # (reason, mask of boxes that fail), in order
            ("non_finite", ~(np.isfinite(boxes).all(1) & np.isfinite(scores))),  # a broken detector output
            ("not_" + self.config.person_class, np.array([c != self.config.person_class for c in classes],
                                                          dtype=bool).reshape(-1)),
            ("bad_box_size", (boxes[:, 2] <= 0) | (boxes[:, 3] <= 0) | (boxes[:, 2] > MAX_BOX_SIZE * cam.width)
             | (boxes[:, 3] > MAX_BOX_SIZE * cam.height)),  # a box of no person: it would take the largest cluster
            ("outside_image", (boxes[:, 0] < 0) | (boxes[:, 0] >= cam.width) | (boxes[:, 1] < 0)
             | (boxes[:, 1] >= cam.height)),
            ("low_score", scores < self.config.min_score),
            ("no_image", np.full(len(boxes), self.images is not None and not self.images.has(index, t))),
        ]
        keep = np.ones(len(boxes), dtype=bool)
        for reason, bad in checks:
            self.reject(t, index, boxes[keep & bad], scores[keep & bad], reason)
            keep &= ~bad
        return boxes[keep], scores[keep], t

    def candidates(self, t: int, points: np.ndarray) -> Sweep:
        """Each usable box's cluster; a box whose cluster a higher-scoring box already holds is a duplicate
        (the same person in two cameras)."""
        views = []  # (camera index, image time, boxes, scores, frustum masks (B, N), foot points (B, 2))
        for index, stream in enumerate(self.inputs.cameras):
            boxes, scores, frame_ns = self.boxes(t, index, stream)
            if len(boxes) == 0:
                continue
            cam = stream.camera
            uv, visible = project(points, cam)
            bottom = boxes[:, 1] + boxes[:, 3] / 2
            feet = ground_points(np.column_stack([boxes[:, 0], np.minimum(bottom, cam.height - 1)]), cam)
            feet[bottom >= cam.height - 1] = np.nan  # cut off by the image border: the feet are not in view
            views.append((index, frame_ns, boxes, scores, in_boxes(uv, visible, boxes), feet))
        sweep = Sweep()
        if not views:
            return sweep
        union = np.nonzero(np.any([v[4].any(0) for v in views], axis=0))[0]
        labels = np.full(len(points), -1)
        labels[union] = cluster_labels(points[union, :2], self.config.cluster)
        chosen: list[tuple[float, int, int, np.ndarray, int]] = []  # (score, camera, image time, box, label)
        for index, frame_ns, boxes, scores, masks, feet in views:
            for box, score, mask, foot in zip(boxes, scores, masks, feet):
                label, reason = best_cluster(points[mask], labels[mask], foot, self.sensor, self.config.cluster)
                if label is None:
                    self.reject(frame_ns, index, box[None], np.array([score]), reason)
                else:
                    chosen.append((float(score), index, frame_ns, box, label))
        taken: set[int] = set()
        for score, index, frame_ns, box, label in sorted(chosen, key=lambda c: -c[0]):
            if label in taken:
                self.reject(frame_ns, index, box[None], np.array([score]), "duplicate")
                continue
            taken.add(label)
            sweep.image_ns.append(frame_ns)
            sweep.camera.append(index)
            sweep.box.append(box)
            sweep.score.append(score)
            sweep.members.append(np.nonzero(labels == label)[0])
        return sweep

    def describe(self, points: np.ndarray, members: list[np.ndarray]) -> tuple[np.ndarray, torch.Tensor, np.ndarray]:
        """Per cluster: the median of its points on the ground plane (K, 2), occupancy grid and shape features."""
        cluster = np.concatenate([np.full(len(m), i) for i, m in enumerate(members)])
        cloud_points = points[np.concatenate(members)]
        surface = np.stack([np.median(points[m, :2], axis=0) for m in members])
        return (surface, voxelise(cloud_points, cluster, surface, self.sensor),
                shape_features(cloud_points, cluster, len(members)))

    def crop(self, sweep: Sweep) -> np.ndarray:
        """uint8 patches (K, 3, H, W) of the sweep's boxes, each from the image nearest to its detection."""
        assert self.images is not None
        boxes, keys = np.stack(sweep.box), list(zip(sweep.camera, sweep.image_ns))
        out = np.zeros((len(boxes), 3, *PATCH), dtype=np.uint8)
        for camera, t in dict.fromkeys(keys):  # each image decoded once
            rows = [i for i, key in enumerate(keys) if key == (camera, t)]
            cam = self.inputs.cameras[camera].camera
            out[rows] = self.images.patches(camera, t, boxes[rows], cam.width, cam.height)
        return out

    def decide(self, voxels: torch.Tensor, shape: np.ndarray,
               patches: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """Pedestrian probability (NaN without the CNN), CNN embeddings and the decision of K clusters; a CNN with
        an image branch given no patches (lidar-only clusters: no box, so no image view) sees blank ones."""
        count = len(shape)
        if self.model is not None:
            image = None
            if self.model.image is not None:
                image = torch.from_numpy(as_float(patches) if patches is not None
                                         else np.zeros((count, 3, *PATCH), dtype=np.float32))
            probability, embeddings = pedestrian_probability(self.model, voxels, image)
            return probability, embeddings, probability >= self.config.threshold
        keep = self.rule(shape) if self.rule is not None else np.ones(count, dtype=bool)
        return np.full(count, np.nan), None, keep

    def centres(self, surface: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
        """World positions (K, 2) of body centres behind the visible surfaces (K, 2), and the lidar's (2,)."""
        ray = surface - self.sensor  # the lidar sees the near side: the centre lies further along the ray
        centres = surface + self.surface_offset * ray / np.linalg.norm(ray, axis=1, keepdims=True)
        count = len(surface)
        world = to_world(np.vstack([np.column_stack([centres, np.zeros(count)]), self.inputs.base_from_lidar[:3, 3]]),
                         np.full(count + 1, t), self.inputs.poses)[:, :2]
        return world[:-1], world[-1]

    def lidar_only(self, t: int, points: np.ndarray, used: np.ndarray,
                   seen: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Clusters near confirmed tracks that no camera box explains this sweep (world (L, 2), embeddings):
        a pedestrian that walks out of the cameras' view or is hidden in the images stays tracked by the lidar."""
        c = self.config
        predicted = self.tracker.predicted(t * 1e-9)
        if len(seen) and len(predicted):
            predicted = predicted[np.linalg.norm(predicted[:, None] - seen[None], axis=-1).min(1) > c.lidar_search]
        if len(predicted) == 0 or c.lidar_search <= 0:
            return np.zeros((0, 2)), None
        position, rotation = self.inputs.poses.at(np.array([t]))
        # the base_link ground points (x, y, 0) whose world (x, y) are the predicted ones, as ``centres`` maps them:
        # world xy = p_xy + R[:2, :2] (x, y). Inverting the whole pose at a world height of 0 would let the vehicle's
        # altitude leak into x and y through any pitch or roll (4.5 m at 300 m and 2°)
        plane = rotation.as_matrix()[0][:2, :2]
        local = np.linalg.solve(plane, (predicted - position[0, :2]).T).T
        near = ~used & (np.linalg.norm(points[:, None, :2] - local[None], axis=-1).min(1) < c.lidar_search)
        index = np.nonzero(near)[0]
        labels = cluster_labels(points[index, :2], c.cluster)
        ids, counts = np.unique(labels[labels >= 0], return_counts=True)
        members = [index[labels == i] for i in ids[counts >= c.cluster.min_points]]
        if not members:
            return np.zeros((0, 2)), None
        surface, voxels, shape = self.describe(points, members)
        _, embeddings, pedestrian = self.decide(voxels, shape)
        self.counts["lidar_only_clusters"] += int(pedestrian.sum())
        world, _ = self.centres(surface[pedestrian], t)
        return world, None if embeddings is None else embeddings[pedestrian]

    def step(self, t: int, cloud: np.ndarray) -> None:
        self.first_ns = t if self.first_ns is None else self.first_ns
        self.last_ns = t
        self.counts["sweeps"] += 1
        frame = round((t - self.first_ns) * 1e-9 * self.config.rate_hz)
        if frame == self.last_frame:  # the later sweep's rows replace the earlier's when the tracks are filled
            self.counts["sweeps_sharing_a_frame"] += 1
            if self.first_shared_ns is None:
                self.first_shared_ns = t
        self.last_frame = frame
        points = self.points(cloud)
        sweep = self.candidates(t, points)
        count = len(sweep.camera)
        used = np.zeros(len(points), dtype=bool)
        if count == 0:
            world, embeddings, pedestrian = np.zeros((0, 2)), None, np.zeros(0, dtype=bool)
        else:
            used[np.concatenate(sweep.members)] = True
            surface, voxels, shape = self.describe(points, sweep.members)
            patches = self.crop(sweep) if self.images is not None else None
            probability, embeddings, pedestrian = self.decide(voxels, shape, patches)
            world, sensor = self.centres(surface, t)
        lidar, lidar_embeddings = self.lidar_only(t, points, used, world[pedestrian])
        z = np.concatenate([world[pedestrian], lidar])
        if embeddings is not None and lidar_embeddings is not None:
            embeddings = np.concatenate([embeddings[pedestrian], lidar_embeddings])
        elif embeddings is not None:
            embeddings = embeddings[pedestrian]
        birth = np.arange(len(z)) < pedestrian.sum()
        ids = self.tracker.step(frame, t * 1e-9, z, embeddings if len(z) else None, birth)
        if count == 0:
            return
        track = np.zeros(count)
        track[pedestrian] = ids[: pedestrian.sum()]
        boxes = np.stack(sweep.box)
        self.detections.append(np.column_stack([np.full(count, t - self.first_ns), np.full(count, frame),
                                                np.asarray(sweep.image_ns) - self.first_ns, sweep.camera, boxes,
                                                sweep.score, world, np.tile(sensor, (count, 1)), probability, shape,
                                                [len(m) for m in sweep.members], pedestrian, track]))
        if self.keep_voxels:
            self.voxels.append(voxels.to(torch.bool))
        if self.keep_patches and patches is not None:
            self.patches.append(patches)
        for i in np.nonzero(~pedestrian)[0]:
            self.reject(sweep.image_ns[i], sweep.camera[i], boxes[i][None], np.array([sweep.score[i]]),
                        "classifier" if self.model is not None else "geometric_rule")

    def result(self, seconds: float, cpu_seconds: float) -> LabelResult:
        tracked = self.tracker.rows()
        rows, interpolated, tracks = fill_gaps(tracked[:, :4], self.config.max_gap)
        rows = smooth(rows, self.config.smooth_window)
        detections = np.concatenate(self.detections) if self.detections else np.zeros((0, len(DETECTION_COLUMNS) - 1))
        track_ids = label_track_ids(tracked[:, :4], self.config.max_gap, detections[:, 1], detections[:, -1])
        detections = np.column_stack([detections, track_ids])
        counts = {**self.counts, "detections_used": len(detections), "rejected": len(self.rejected),
                  "tracks": tracks, "interpolated_points": interpolated, "track_points": len(rows)}
        reasons: dict[str, int] = {}
        for row in self.rejected:
            reasons[row[-1]] = reasons.get(row[-1], 0) + 1
        counts.update({f"rejected_{k}": v for k, v in sorted(reasons.items())})
        return LabelResult(rows, detections, self.rejected, self.first_ns or 0, self.last_ns or 0, counts, seconds,
                           cpu_seconds, torch.cat(self.voxels) if self.voxels else None,
                           np.concatenate(self.patches) if self.patches else None, self.inputs.world_frame,
                           float(np.median(self.inputs.poses.positions[:, 2])))


def label_bag(bag: str | Path, topics: Topics | None = None, config: LabelConfig | None = None,
              classifier: str | Path | None = None, keep_voxels: bool = False, progress: bool = True,
              detector: OnnxDetector | None = None, keep_patches: bool = False) -> LabelResult:
    """Run every stage over the bag directory ``bag``; nothing is written. With ``detector`` the boxes come from
    running it on the camera images (``topics.image``) nearest to each sweep instead of the detections topics.
    The detector, a CNN with an image branch, or ``keep_patches``, needs every camera's image topic (a BagError
    names the missing one)."""
    start, start_cpu = time.perf_counter(), time.process_time()
    topics, config = topics or Topics(), config or LabelConfig()
    model, rule, offset = None, None, 0.0
    if config.classifier != "none" or config.surface_offset is None:
        net, fitted, blob = load_classifier(classifier)
        model = net if config.classifier == "cnn" else None
        rule = fitted if config.classifier == "geometric" else None
        offset = float(blob.get("surface_offset", 0.0))
    if config.surface_offset is not None:
        offset = config.surface_offset
    branch = model is not None and model.image is not None
    with BagReader(bag) as reader:
        images = None
        if branch or keep_patches or detector is not None:
            why = ("the detector runs on them" if detector is not None
                   else f"the classifier {classifier or SHIPPED} has an image branch" if branch
                   else "image patches were asked for (train-classifier --image-branch)")
            image_topics = [topics.image_topic(camera) for camera in topics.cameras]
            for topic in image_topics:
                try:
                    require_images(reader, topic)
                except BagError as error:
                    raise BagError(f"{error}; {why}, which needs every camera's images") from None
            images = ImageBuffer(image_topics, int(config.max_dt_ms * 1e6), int(config.image_wait_ms * 1e6))
        inputs = read_inputs(reader, topics, from_images=detector is not None)
        labeller = Labeller(inputs, config, model, rule, offset, keep_voxels, images, keep_patches, detector)
        bar = tqdm(total=inputs.sweeps, desc="sweeps", unit="sweep", disable=not progress)
        pending: deque[tuple[int, np.ndarray]] = deque()  # sweeps waiting for their images
        counts = labeller.counts
        previous = None
        first_stamps: list[int] = []  # the first RATE_SWEEPS sweeps' stamps: their rate is checked once
        for topic, _, message in reader.messages([topics.lidar, *(images.topics if images else [])]):
            if images is not None and topic != topics.lidar:
                images.add(topic, message)
            else:
                bar.update()
                t = stamp_ns(message.header)
                if previous is not None and t <= previous:
                    raise BagError(f"{topic}: sweep timestamps go backwards at t={t} ns, after t={previous} ns")
                if message.header.frame_id != inputs.lidar_frame:  # its extrinsics are the first sweep's frame's
                    raise BagError(f"{topic} at t={t} ns: a sweep in frame {message.header.frame_id!r}, but the "
                                   f"log's first sweep is in {inputs.lidar_frame!r}; one lidar topic needs one frame")
                if previous is not None:
                    check_gaps(np.array([previous, t]), topic)
                previous = t
                if len(first_stamps) < RATE_SWEEPS:
                    first_stamps.append(t)
                    if len(first_stamps) == RATE_SWEEPS:
                        check_rate(np.array(first_stamps), config.rate_hz, topic)
                if images is not None:
                    images.seen(t)
                if inputs.poses.covers(np.array([t]), int(1e9 / config.rate_hz))[0]:
                    pending.append((t, read_pointcloud2(message, f"{topic} at t={t} ns")))
                else:
                    counts["sweeps_without_pose"] += 1
            counts["most_sweeps_waiting"] = max(counts["most_sweeps_waiting"], len(pending))
            while pending and (images is None or images.ready(pending[0][0])):
                labeller.step(*pending.popleft())
            if images is not None:  # no later sweep is earlier than the horizon: older images can go
                counts["most_images_buffered"] = max(counts["most_images_buffered"], images.size())
                horizon = pending[0][0] if pending else images.horizon(previous)
                if horizon is not None:
                    images.forget(horizon)
        if len(first_stamps) < RATE_SWEEPS:  # a short log: the sweeps it has
            check_rate(np.array(first_stamps), config.rate_hz, topics.lidar)
        if images is not None:
            images.ended = True
        while pending:
            labeller.step(*pending.popleft())
        bar.close()
        _check_coverage(labeller, topics, first_stamps[0], previous)
    return labeller.result(time.perf_counter() - start, time.process_time() - start_cpu)


def loss_warnings(counts: dict[str, int], cameras: int) -> list[str]:
    """What cost a labelled log much of its data, each with what to check (``counts``: a LabelResult's)."""
    warnings = []
    sweeps = counts["sweeps"] + counts["sweeps_without_pose"]
    if counts["sweeps_without_pose"] > 0.1 * sweeps:
        warnings.append(f"{counts['sweeps_without_pose']} of {sweeps} sweeps have no measured pose "
                        "(sweeps_without_pose): check the odometry's rate and stamps against the lidar's")
    if counts["camera_frames_missing"] > 0.5 * counts["sweeps"] * cameras:
        warnings.append(f"{counts['camera_frames_missing']} of {counts['sweeps'] * cameras} camera frames a sweep "
                        "needed had no detections near it (camera_frames_missing): check the detection stamps")
    if counts["sweeps"] and counts["points"] == counts["nan_points"]:
        warnings.append(f"the {counts['sweeps']} sweeps with a pose hold no finite point ({counts['nan_points']} NaN "
                        "returns): check the lidar topic and its PointCloud2 fields")
        return warnings  # every box is then rejected as no_lidar_points: nothing to say about the boxes
    reasons = {k.removeprefix("rejected_"): v for k, v in counts.items() if k.startswith("rejected_")}
    if counts["detections_used"] == 0 and reasons:
        worst = max(reasons, key=lambda reason: reasons[reason])
        warnings.append(f"no detection was used: {reasons[worst]} of {counts['rejected']} were rejected as {worst} "
                        "(rejected.csv): are the boxes in pixels of the camera_info's image?")
    return warnings


def _check_coverage(labeller: Labeller, topics: Topics, first_ns: int, last_ns: int | None) -> None:
    """Raise where the log could not be labelled as a whole: no sweep with a measured pose (two clocks), or many
    sweeps sharing a frame number (a lidar faster than the label rate after its first sweeps)."""
    counts, poses = labeller.counts, labeller.inputs.poses
    if counts["sweeps"] == 0:
        raise BagError(f"{topics.lidar}: none of its {counts['sweeps_without_pose']} sweeps (t={first_ns} … "
                       f"{last_ns} ns) has a measured pose on {topics.odom} (t={int(poses.times_ns[0])} … "
                       f"{int(poses.times_ns[-1])} ns, {len(poses.times_ns)} poses); stamped by different clocks?")
    if counts["sweeps_sharing_a_frame"] > SHARED_FRAME_SHARE * counts["sweeps"]:
        raise BagError(f"{topics.lidar}: {counts['sweeps_sharing_a_frame']} of {counts['sweeps']} sweeps fall in the "
                       f"frame of the sweep before, from t={labeller.first_shared_ns} ns: the lidar comes faster "
                       f"than the label rate {labeller.config.rate_hz:g} Hz there")
