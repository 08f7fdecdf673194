"""The paper's camera rig, three front fisheye cameras (1928×1208, equidistant / Kannala–Brandt model,
70° apart, 30 Hz), and a 2D pedestrian detector model.

Detector model, per image: a box is the projection (``cv2.fisheye.projectPoints``) of the target's 3D
extent with pixel jitter. Its chance to fire falls with occlusion, the share of sight rays to points on
the body that reach it unblocked and inside the image, and with distance. Poster boards that show a
person fire with high confidence (the case the labeller's classifier exists for); random clutter boxes
fire with low confidence.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .raycast import NONE, PERSON, POSTER, Boards, Cylinders, cast
from .scene import Scene

# optical frame (x right, y down, z forward) in a body frame facing +x (x forward, y left, z up)
OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class CameraConfig:
    width: int = 1928
    height: int = 1208
    focal: float = 820.0  # px; with these coefficients about 133° of horizontal view per camera
    distortion: tuple[float, float, float, float] = (0.02, -0.01, 0.002, -0.0005)  # k1..k4
    yaws_deg: tuple[float, ...] = (70.0, 0.0, -70.0)  # camera_0, camera_1, camera_2 (left, front, right)
    mounts: tuple[tuple[float, float, float], ...] = ((0.45, 0.15, 1.6), (0.5, 0.0, 1.6), (0.45, -0.15, 1.6))
    rate_hz: float = 30.0

    def __post_init__(self) -> None:
        if len(self.mounts) != len(self.yaws_deg):
            raise ValueError("cameras: one mount per camera yaw")

    @property
    def k(self) -> np.ndarray:
        return np.array([[self.focal, 0.0, self.width / 2], [0.0, self.focal, self.height / 2], [0.0, 0.0, 1.0]])

    @property
    def d(self) -> np.ndarray:
        return np.asarray(self.distortion, dtype=np.float64)

    def extrinsics(self) -> list[np.ndarray]:
        """4x4 transform camera_i (optical frame) → base_link for each camera."""
        out = []
        for yaw, mount in zip(np.deg2rad(self.yaws_deg), self.mounts):
            matrix = np.eye(4)
            c, s = np.cos(yaw), np.sin(yaw)
            matrix[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ OPTICAL
            matrix[:3, 3] = mount
            out.append(matrix)
        return out


@dataclass(frozen=True)
class DetectorConfig:
    p_max: float = 0.97  # detection probability of a fully visible, near person
    visibility_low: float = 0.25  # below this visible share the detector never fires
    visibility_high: float = 0.6  # above it, occlusion no longer matters
    half_range: float = 40.0  # distance (m) at which the detection probability halves
    min_in_image: float = 0.6  # share of the box area inside the image needed to fire
    jitter_px: float = 1.5  # σ of the box centre (px), plus jitter_rel of the box size
    jitter_rel: float = 0.03
    size_jitter: float = 0.05  # relative σ of the box width and height
    poster_score: tuple[float, float] = (0.85, 0.05)  # mean, σ of a poster's confidence
    clutter_rate: float = 0.1  # mean clutter boxes per image
    clutter_score: tuple[float, float] = (0.15, 0.45)  # uniform range


@dataclass
class Detections:
    """One image's detections: boxes (D, 4) centre x, centre y, width, height (px), scores, and what fired."""

    boxes: np.ndarray
    scores: np.ndarray
    source: np.ndarray  # PERSON, POSTER or NONE (clutter)
    source_index: np.ndarray  # pedestrian / poster index, -1 for clutter
    visibility: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (P,) visible share of every pedestrian


def project(points: np.ndarray, k: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of camera-frame points (N, 3) with the equidistant model; NaN behind the camera (z ≤ 0)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros((0, 2))
    front = points[:, 2] > 0
    safe = np.where(front[:, None], points, [0.0, 0.0, 1.0])
    pixels, _ = cv2.fisheye.projectPoints(safe.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k, d)
    return np.where(front[:, None], pixels.reshape(-1, 2), np.nan)


def _ped_geometry(scene: Scene, positions: np.ndarray, present: np.ndarray,
                  eye: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outline points (T, 16, 3) of each present pedestrian's cylinder and sight samples (T, 15, 3) on its axial plane."""
    xy, r, h = positions[present], scene.radius[present], scene.height[present]
    angle = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ring = np.stack([np.cos(angle), np.sin(angle)], -1)  # (8, 2)
    outline_xy = xy[:, None] + r[:, None, None] * ring[None]  # (T, 8, 2)
    outline = np.concatenate([np.dstack([outline_xy, np.zeros((len(xy), 8))]),
                              np.dstack([outline_xy, np.repeat(h[:, None], 8, 1)])], axis=1)
    sight = xy - eye[:2]
    lateral = np.stack([-sight[:, 1], sight[:, 0]], -1) / np.maximum(np.linalg.norm(sight, axis=-1, keepdims=True), 1e-9)
    offsets = np.array([-0.6, 0.0, 0.6])[None, :, None] * r[:, None, None] * lateral[:, None]  # (T, 3, 2)
    heights = np.array([0.1, 0.3, 0.5, 0.7, 0.9])[None] * h[:, None]  # (T, 5)
    sample_xy = np.repeat(xy[:, None] + offsets, 5, axis=1)  # (T, 15, 2)
    sample_z = np.tile(heights, (1, 3))
    return outline, np.dstack([sample_xy, sample_z])


def _poster_geometry(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Corners (Q, 4, 3) of the printed figure on each poster and sight samples (Q, 15, 3) on it."""
    boards, cfg = scene.posters, scene.config
    lateral = np.stack([-np.sin(boards.yaw), np.cos(boards.yaw)], -1)  # (Q, 2)
    mid = (boards.z0 + boards.z1) / 2
    u = np.array([-0.5, 0.5, 0.5, -0.5]) * cfg.figure_width
    v = np.array([-0.5, -0.5, 0.5, 0.5]) * cfg.figure_height
    corners = np.dstack([boards.xy[:, None] + u[None, :, None] * lateral[:, None], mid[:, None] + v[None]])
    su = np.repeat(np.array([-0.4, 0.0, 0.4]), 5) * cfg.figure_width
    sv = np.tile(np.array([-0.4, -0.2, 0.0, 0.2, 0.4]), 3) * cfg.figure_height
    samples = np.dstack([boards.xy[:, None] + su[None, :, None] * lateral[:, None], mid[:, None] + sv[None]])
    return corners, samples


class Rig:
    """The camera rig and detector model on the vehicle."""

    def __init__(self, camera: CameraConfig, detector: DetectorConfig) -> None:
        self.camera, self.detector = camera, detector
        self.extrinsics = camera.extrinsics()
        self.k, self.d = camera.k, camera.d

    def _targets(self, outline: np.ndarray, samples: np.ndarray, eye: np.ndarray, rotation: np.ndarray,
                 kind: int, index: np.ndarray, cylinders: Cylinders,
                 boards: Boards) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Full-extent boxes (T, 4) x0 y0 x1 y1, whether each may fire, visible share and distance of T targets."""
        t, m, s = outline.shape[0], outline.shape[1], samples.shape[1]
        cam = self.camera
        outline_cam = (outline.reshape(-1, 3) - eye) @ rotation
        samples_cam = (samples.reshape(-1, 3) - eye) @ rotation
        pixels = project(np.concatenate([outline_cam, samples_cam]), self.k, self.d)
        box_px, sample_px = pixels[: t * m].reshape(t, m, 2), pixels[t * m:].reshape(t, s, 2)
        in_front = (outline_cam[:, 2].reshape(t, m) > 0.1).all(1)
        with np.errstate(invalid="ignore"):
            box = np.concatenate([box_px.min(1), box_px.max(1)], -1)
            clipped = np.clip(box, 0, [cam.width, cam.height, cam.width, cam.height])
            area = np.prod(box[:, 2:] - box[:, :2], -1)
            inside = np.prod(clipped[:, 2:] - clipped[:, :2], -1) / np.maximum(area, 1e-9)
            in_image = ((sample_px >= 0) & (sample_px < [cam.width, cam.height])).all(-1)
        directions = samples.reshape(-1, 3) - eye
        directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
        hits = cast(eye, directions, cylinders, boards)
        unblocked = ((hits.kind == kind) & (hits.index == np.repeat(index, s))).reshape(t, s)
        visibility = np.where(in_front, (unblocked & in_image).mean(1), 0.0)
        fires = in_front & (inside >= self.detector.min_in_image)
        distance = np.linalg.norm(samples.mean(1)[:, :2] - eye[:2], axis=-1)
        return box, fires, visibility, distance

    def _fire(self, visibility: np.ndarray, distance: np.ndarray, fires: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        det = self.detector
        share = np.clip((visibility - det.visibility_low) / (det.visibility_high - det.visibility_low), 0.0, 1.0)
        probability = det.p_max * share / (1.0 + (distance / det.half_range) ** 4)
        return fires & (rng.random(len(visibility)) < probability)

    def _jitter(self, box: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Jittered boxes (N, 4) centre x, y, width, height clipped to the image, and which stay ≥ 2 px."""
        det, cam = self.detector, self.camera
        centre, size = (box[:, :2] + box[:, 2:]) / 2, box[:, 2:] - box[:, :2]
        centre = centre + rng.normal(0.0, 1.0, centre.shape) * (det.jitter_px + det.jitter_rel * size)
        size = size * (1.0 + rng.normal(0.0, det.size_jitter, size.shape))
        lo = np.clip(centre - size / 2, 0, [cam.width, cam.height])
        hi = np.clip(centre + size / 2, 0, [cam.width, cam.height])
        out = np.concatenate([(lo + hi) / 2, hi - lo], -1)
        return out, np.asarray((out[:, 2:] >= 2.0).all(-1))

    def detect(self, scene: Scene, positions: np.ndarray, x: float, y: float, yaw: float,
               cylinders: Cylinders, boards: Boards, rng: np.random.Generator) -> list[Detections]:
        """Each camera's detections for the vehicle pose and pedestrian positions (P, 2), NaN where absent."""
        det, cam = self.detector, self.camera
        present = np.nonzero(~np.isnan(positions[:, 0]))[0]
        c, s = np.cos(yaw), np.sin(yaw)
        body = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        poster_outline, poster_samples = _poster_geometry(scene)
        normals = np.stack([np.cos(scene.posters.yaw), np.sin(scene.posters.yaw)], -1)
        out = []
        for extrinsic in self.extrinsics:  # three cameras
            eye = np.array([x, y, 0.0]) + body @ extrinsic[:3, 3]
            rotation = body @ extrinsic[:3, :3]
            ped_outline, ped_samples = _ped_geometry(scene, positions, present, eye)
            box_p, fires_p, vis_p, dist_p = self._targets(ped_outline, ped_samples, eye, rotation, PERSON, present,
                                                          cylinders, boards)
            box_q, fires_q, vis_q, dist_q = self._targets(poster_outline, poster_samples, eye, rotation, POSTER,
                                                          np.arange(len(normals)), cylinders, boards)
            facing = ((eye[:2] - scene.posters.xy) * normals).sum(-1) > 0  # the printed side faces the camera
            hit_p = self._fire(vis_p, dist_p, fires_p, rng)
            hit_q = self._fire(vis_q, dist_q, fires_q & facing, rng)
            clutter = rng.poisson(det.clutter_rate)
            ch = rng.uniform(40, 300, clutter)
            cc = np.column_stack([rng.uniform(0, cam.width, clutter), rng.uniform(0.3, 0.9, clutter) * cam.height])
            cw = ch * rng.uniform(0.3, 0.5, clutter)
            clutter_box = np.column_stack([cc[:, 0] - cw / 2, cc[:, 1] - ch / 2, cc[:, 0] + cw / 2, cc[:, 1] + ch / 2])
            boxes, keep = self._jitter(np.concatenate([box_p[hit_p], box_q[hit_q], clutter_box]), rng)
            n_p, n_q = hit_p.sum(), hit_q.sum()
            person_score = 0.5 + 0.45 * vis_p[hit_p] - 0.004 * dist_p[hit_p] + rng.normal(0, 0.05, n_p)
            poster_score = rng.normal(*det.poster_score, n_q)
            scores = np.concatenate([np.clip(person_score, 0.3, 0.99), np.clip(poster_score, 0.6, 0.99),
                                     rng.uniform(*det.clutter_score, clutter)])
            source = np.concatenate([np.full(n_p, PERSON), np.full(n_q, POSTER), np.full(clutter, NONE)])
            index = np.concatenate([present[hit_p], np.nonzero(hit_q)[0], np.full(clutter, -1)])
            visibility = np.zeros(len(positions))
            visibility[present] = vis_p
            out.append(Detections(boxes=boxes[keep], scores=scores[keep], source=source[keep], source_index=index[keep],
                                  visibility=visibility))
        return out
