"""Fisheye cameras (OpenCV's Kannala–Brandt model) and lidar points inside a detection's frustum."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..data import DataError

MIN_DEPTH = 0.1  # m in front of the optical centre; points behind a camera are not projected


@dataclass(frozen=True)
class Camera:
    """A calibrated fisheye camera: intrinsics, distortion d = [k1, k2, k3, k4] and its pose on the vehicle.

    ``base_from_camera`` (4x4) maps optical-frame points (z forward, x right, y down) into base_link.
    """

    name: str
    K: np.ndarray
    D: np.ndarray
    width: int
    height: int
    base_from_camera: np.ndarray

    def __post_init__(self) -> None:
        if self.K.shape != (3, 3) or self.D.shape != (4,) or self.base_from_camera.shape != (4, 4):
            raise DataError(f"camera {self.name}: K must be 3x3, D 4 values, extrinsics 4x4; got "
                            f"{self.K.shape}, {self.D.shape}, {self.base_from_camera.shape}")
        if not (np.all(np.isfinite(self.K)) and np.all(np.isfinite(self.D)) and self.K[0, 0] > 0 and self.K[1, 1] > 0):
            raise DataError(f"camera {self.name}: calibration is not finite or has a non-positive focal length")

    @property
    def camera_from_base(self) -> np.ndarray:
        return np.linalg.inv(self.base_from_camera)


def to_camera(points: np.ndarray, camera: Camera) -> np.ndarray:
    """(N, 3) base_link points → (N, 3) optical-frame points."""
    T = camera.camera_from_base
    return points @ T[:3, :3].T + T[:3, 3]


def project(points: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) of base_link points and a mask of those in front of the camera and in the image."""
    cam = to_camera(points, camera)
    front = cam[:, 2] > MIN_DEPTH
    uv = np.full((len(points), 2), np.nan)
    if front.any():
        projected, _ = cv2.fisheye.projectPoints(cam[front][:, None, :].astype(np.float64), np.zeros(3), np.zeros(3),
                                                 camera.K.astype(np.float64), camera.D.astype(np.float64))
        uv[front] = projected[:, 0]
    inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    return uv, inside


def pixel_rays(uv: np.ndarray, camera: Camera) -> np.ndarray:
    """Unit rays (N, 3) in base_link through pixels (N, 2), by OpenCV's fisheye undistortion."""
    normalised = cv2.fisheye.undistortPoints(uv[:, None, :].astype(np.float64), camera.K.astype(np.float64),
                                             camera.D.astype(np.float64))[:, 0]
    rays = np.column_stack([normalised, np.ones(len(uv))]) @ camera.base_from_camera[:3, :3].T
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def ground_points(uv: np.ndarray, camera: Camera, ground_z: float = 0.0) -> np.ndarray:
    """Where the rays through pixels (N, 2) meet the ground plane z = ground_z in base_link; NaN above the horizon."""
    rays = pixel_rays(uv, camera)
    origin = camera.base_from_camera[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = (ground_z - origin[2]) / rays[:, 2]
    scale = np.where(scale > 0, scale, np.nan)
    return origin[:2] + scale[:, None] * rays[:, :2]


def in_boxes(uv: np.ndarray, visible: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(B, N) mask of the points whose pixels lie inside each box (B, 4) = centre x, centre y, width, height."""
    lo, hi = boxes[:, None, :2] - boxes[:, None, 2:] / 2, boxes[:, None, :2] + boxes[:, None, 2:] / 2
    with np.errstate(invalid="ignore"):
        inside = ((uv[None] >= lo) & (uv[None] <= hi)).all(-1)
    return inside & visible[None]
