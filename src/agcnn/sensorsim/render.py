"""Cheap synthetic camera images for ``agcnn simulate-log --images``: flat polygons drawn with OpenCV at
the fisheye projection (``cameras.project``) of each object's 3D extent, far objects first.

* background: sky above the horizon, ground below, shaded by the direction of each pixel's ray
  (computed once per camera: the rig is rigid and the vehicle stays level);
* a pedestrian: a person-like figure facing the camera (legs, torso with arms, head), its clothing
  colours drawn at random per pedestrian, the far half of each part shaded darker;
* a poster board: printed side towards the camera, a dark frame around light paper with a printed
  person figure (the paper's hard case); seen from behind, a plain grey board;
* poles: grey bars; clutter boxes of the detector model: random coloured blobs inside them.

Appearance comes from its own random generator, so images leave the lidar and detections unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .cameras import CameraConfig, Detections, project
from .raycast import NONE
from .scene import Scene

SKY, GROUND = np.array([170.0, 195.0, 225.0]), np.array([120.0, 116.0, 108.0])
FRAME, PAPER, BACK, POLE = (35, 35, 40), (232, 228, 215), (95, 95, 100), (150, 150, 155)
SKIN = ((224, 172, 140), (176, 120, 88), (120, 80, 56))
SHADE = 0.7  # brightness of a part's far half
Part = tuple[np.ndarray, tuple[int, ...], bool]  # corners (4, 3) or ellipse points (3, 3), RGB colour, is-ellipse


@dataclass(frozen=True)
class RenderConfig:
    quality: int = 70  # JPEG quality of the written images
    frame: float = 0.06  # poster frame width (m)


def _ground_rays(camera: CameraConfig, extrinsic: np.ndarray, step: int = 8) -> np.ndarray:
    """(H, W) up-component of the unit ray of every pixel in the body frame, from a grid every ``step`` pixels."""
    u, v = np.meshgrid(np.arange(0, camera.width + step, step), np.arange(0, camera.height + step, step))
    pixels = np.stack([u, v], -1).reshape(-1, 1, 2).astype(np.float64)
    normal = cv2.fisheye.undistortPoints(pixels, camera.k, camera.d).reshape(-1, 2)
    rays = np.column_stack([normal, np.ones(len(normal))])
    up = (rays @ extrinsic[:3, :3].T)[:, 2] / np.linalg.norm(rays, axis=1)
    grid = up.reshape(u.shape).astype(np.float32)
    return cv2.resize(grid, (camera.width + step, camera.height + step))[: camera.height, : camera.width]


def background(camera: CameraConfig, extrinsic: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB: sky above the horizon, lighter towards it; ground below, darker nearer the car."""
    up = _ground_rays(camera, extrinsic)[..., None]
    sky = SKY * (1.0 - 0.25 * np.clip(up, 0, 1))
    ground = GROUND * (0.75 + 0.25 * np.clip(1 + 2 * up, 0, 1))
    return np.where(up >= 0, sky, ground).clip(0, 255).astype(np.uint8)


def upright(base: np.ndarray, lateral: np.ndarray, u0: float, u1: float, z0: float, z1: float) -> np.ndarray:
    """Corners (4, 3) of the vertical rectangle from ``base`` + u0..u1 along ``lateral`` and z0..z1 up."""
    u, z = np.array([u0, u1, u1, u0]), np.array([z0, z0, z1, z1])
    return base + u[:, None] * lateral + z[:, None] * np.array([0.0, 0.0, 1.0])


# a figure's quads, drawn in order: (u0, u1, z0, z1) as shares of its width and height, and colour index
# (0 trousers, 1 shaded trousers, 2 shirt, 3 shaded shirt): legs, each with its shaded half, arms, torso, its shade
QUADS = np.array([[-0.04, -0.24, 0.0, 0.48], [-0.14, -0.24, 0.0, 0.48], [0.04, 0.24, 0.0, 0.48],
                  [0.14, 0.24, 0.0, 0.48], [-0.5, 0.5, 0.46, 0.8], [-0.36, 0.36, 0.46, 0.82], [0.08, 0.36, 0.46, 0.82]])
QUAD_COLOURS = (0, 1, 0, 1, 3, 2, 3)
UP = np.array([0.0, 0.0, 1.0])


def figures(base: np.ndarray, lateral: np.ndarray, width: np.ndarray, height: np.ndarray,
            colours: np.ndarray) -> list[list[Part]]:
    """Person-like figures standing on ``base`` (P, 3), each in the vertical plane spanned by its ``lateral`` (P, 3)
    and up, ``width`` and ``height`` (P,): per figure its parts (corners (4, 3) or an ellipse's centre, side and
    top points (3, 3), colour, is-ellipse), drawn in order. ``colours`` (P, 3, 3): shirt, trousers, skin."""
    width, height = np.asarray(width, dtype=np.float64), np.asarray(height, dtype=np.float64)
    u = QUADS[None, :, [0, 1, 1, 0]] * width[:, None, None]  # (P, Q, 4) corners along lateral, then up
    z = QUADS[None, :, [2, 2, 3, 3]] * height[:, None, None]
    corners = base[:, None, None] + u[..., None] * lateral[:, None, None] + z[..., None] * UP  # (P, Q, 4, 3)
    head = base + (0.9 * height)[:, None] * UP
    heads = np.stack([head, head + (0.13 * width)[:, None] * lateral, head + (0.08 * height)[:, None] * UP], 1)
    shirt, trousers, skin = colours[:, 0], colours[:, 1], colours[:, 2]
    palette = np.stack([trousers, (trousers * SHADE).astype(int), shirt, (shirt * SHADE).astype(int)], 1)
    return [[(corners[i, q], tuple(int(c) for c in palette[i, k]), False) for q, k in enumerate(QUAD_COLOURS)]
            + [(heads[i], tuple(int(c) for c in skin[i]), True)] for i in range(len(base))]


class Renderer:
    """Draws one camera image of a scene; ``appearance`` draws the pedestrians' and posters' colours once."""

    def __init__(self, camera: CameraConfig, scene: Scene, appearance: np.random.Generator,
                 config: RenderConfig | None = None) -> None:
        self.camera, self.scene, self.config = camera, scene, config or RenderConfig()
        self.rng = appearance
        self.extrinsics = camera.extrinsics()
        self.backgrounds = [background(camera, m) for m in self.extrinsics]
        self.people = self._colours(len(scene.ped_ids))
        self.prints = self._colours(len(scene.posters.xy))

    def _colours(self, count: int) -> np.ndarray:
        """(count, 3, 3) shirt, trousers and skin RGB."""
        clothes = self.rng.integers(20, 236, size=(count, 2, 3))
        skin = np.asarray(SKIN)[self.rng.integers(0, len(SKIN), size=count)][:, None]
        return np.concatenate([clothes, skin], 1)

    def _objects(self, eye: np.ndarray, positions: np.ndarray) -> list[tuple[float, list[Part]]]:
        """(distance from the eye, parts) of every pedestrian, poster and pole."""
        scene, frame = self.scene, self.config.frame
        here = np.nonzero(~np.isnan(positions[:, 0]))[0]
        sight = positions[here] - eye[:2]
        distance = np.linalg.norm(sight, axis=1)
        lateral = np.column_stack([-sight[:, 1], sight[:, 0], np.zeros(len(here))]) / np.maximum(distance, 1e-9)[:, None]
        people = figures(np.column_stack([positions[here], np.zeros(len(here))]), lateral,  # arm to arm the body's
                         2.0 * scene.radius[here], scene.height[here], self.people[here])  # diameter: inside its box
        objects = list(zip(distance.tolist(), people))
        boards = scene.posters
        for q in range(len(boards.xy)):
            normal = np.array([np.cos(boards.yaw[q]), np.sin(boards.yaw[q])])
            lateral = np.array([-normal[1], normal[0], 0.0])
            centre = np.array([*boards.xy[q], 0.0])
            half, z0, z1 = boards.width[q] / 2, boards.z0[q], boards.z1[q]
            board = upright(centre, lateral, -half, half, z0, z1)
            if ((eye[:2] - boards.xy[q]) @ normal) > 0:  # the printed side faces the camera
                paper = upright(centre, lateral, frame - half, half - frame, z0 + frame, z1 - frame)
                parts: list[Part] = [(board, FRAME, False), (paper, PAPER, False)]
                cfg = scene.config
                bottom = (z0 + z1) / 2 - cfg.figure_height / 2
                parts += figures((centre + [0.0, 0.0, bottom])[None], lateral[None], np.array([cfg.figure_width]),
                                 np.array([cfg.figure_height]), self.prints[q][None])[0]
            else:
                parts = [(board, BACK, False)]
            objects.append((float(np.linalg.norm(boards.xy[q] - eye[:2])), parts))
        for pole in scene.poles:
            sight = pole - eye[:2]
            lateral = np.array([-sight[1], sight[0], 0.0]) / max(float(np.linalg.norm(sight)), 1e-9)
            r = scene.config.pole_radius
            corners = upright(np.array([*pole, 0.0]), lateral, -r, r, 0.0, scene.config.pole_height)
            objects.append((float(np.linalg.norm(sight)), [(corners, POLE, False)]))
        return objects

    def render(self, index: int, x: float, y: float, yaw: float, positions: np.ndarray,
               detections: Detections | None = None) -> np.ndarray:
        """(H, W, 3) uint8 RGB of camera ``index`` with the vehicle at (x, y, yaw) and pedestrians (P, 2), NaN
        where absent; ``detections`` of that image place the clutter blobs."""
        c, s = np.cos(yaw), np.sin(yaw)
        body = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        extrinsic = self.extrinsics[index]
        eye, rotation = np.array([x, y, 0.0]) + body @ extrinsic[:3, 3], body @ extrinsic[:3, :3]
        image = self.backgrounds[index].copy()
        objects = sorted(self._objects(eye, positions), key=lambda o: -o[0])  # far first
        parts = [part for _, object_parts in objects for part in object_parts]
        if parts:
            points = np.concatenate([p[0] for p in parts])
            cam = (points - eye) @ rotation
            pixels = np.where((cam[:, 2] > 0.1)[:, None], project(cam, self.camera.k, self.camera.d), np.nan)
            start = 0
            for corners, colour, ellipse in parts:
                px = pixels[start:start + len(corners)]
                start += len(corners)
                if np.isnan(px).any():  # partly behind the camera
                    continue
                if ellipse:
                    axes = (max(1, round(np.linalg.norm(px[1] - px[0]))), max(1, round(np.linalg.norm(px[2] - px[0]))))
                    cv2.ellipse(image, (round(px[0, 0]), round(px[0, 1])), axes, 0, 0, 360, colour, -1, cv2.LINE_AA)
                else:
                    cv2.fillPoly(image, [np.round(px).astype(np.int32)], colour, cv2.LINE_AA)
        if detections is not None:
            for cx, cy, w, h in detections.boxes[detections.source == NONE]:
                for _ in range(int(self.rng.integers(2, 5))):  # clutter: a few random blobs in the box
                    centre = (round(cx + self.rng.uniform(-0.3, 0.3) * w), round(cy + self.rng.uniform(-0.3, 0.3) * h))
                    axes = (max(1, round(self.rng.uniform(0.1, 0.4) * w)), max(1, round(self.rng.uniform(0.1, 0.4) * h)))
                    colour = tuple(int(v) for v in self.rng.integers(0, 256, 3))
                    cv2.ellipse(image, centre, axes, float(self.rng.uniform(0, 180)), 0, 360, colour, -1, cv2.LINE_AA)
        return image

    def encode(self, image: np.ndarray) -> np.ndarray:
        """JPEG bytes (uint8 array) of an RGB image."""
        ok, data = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                                [cv2.IMWRITE_JPEG_QUALITY, self.config.quality])
        if not ok:
            raise RuntimeError("OpenCV could not encode a JPEG image")
        return data.reshape(-1)
