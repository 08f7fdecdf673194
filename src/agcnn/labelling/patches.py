"""Image patches of camera boxes for the classifier's 2D branch.

``crop_patches`` cuts boxes out of one RGB image and resizes them to ``PATCH`` (``cv2.resize``).
``ImageBuffer`` holds the recent images of every camera as they arrive in the bag's time order (raw
messages, decoded only when a patch is cut), so the labeller streams the images beside the sweeps
with flat memory: a sweep is labelled once every camera has an image later than the sweep's window, or
once the bag has moved ``wait_ns`` past that window on any streamed topic (a camera whose stream stopped,
or whose images come later in the bag than ``wait_ns``, counts as missing for that sweep: ``no_image``).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import cv2
import numpy as np

from .classifier import PATCH
from .detector import read_image
from .rosio import BagError, stamp_ns
from .sync import nearest


def crop_patches(image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(K, 3, H, W) uint8 RGB patches (H, W = PATCH) of boxes (K, 4) centre x, centre y, width, height (px)
    in the (rows, columns, 3) RGB image; each box is clipped to the image and keeps at least one pixel."""
    height, width = image.shape[:2]
    out = np.zeros((len(boxes), 3, *PATCH), dtype=np.uint8)
    if len(boxes) == 0:
        return out
    boxes = np.asarray(boxes, dtype=np.float64)
    x0 = np.clip(np.floor(boxes[:, 0] - boxes[:, 2] / 2), 0, width - 1).astype(int)
    y0 = np.clip(np.floor(boxes[:, 1] - boxes[:, 3] / 2), 0, height - 1).astype(int)
    x1 = np.maximum(np.clip(np.ceil(boxes[:, 0] + boxes[:, 2] / 2), 0, width).astype(int), x0 + 1)
    y1 = np.maximum(np.clip(np.ceil(boxes[:, 1] + boxes[:, 3] / 2), 0, height).astype(int), y0 + 1)
    for k in range(len(boxes)):  # one cv2.resize per box (boxes differ in size)
        patch = cv2.resize(image[y0[k]:y1[k], x0[k]:x1[k]], (PATCH[1], PATCH[0]), interpolation=cv2.INTER_AREA)
        out[k] = patch.transpose(2, 0, 1)
    return out


def as_float(patches: np.ndarray) -> np.ndarray:
    """uint8 patches → float32 in 0..1."""
    return patches.astype(np.float32) / 255.0


class ImageBuffer:
    """The latest images of each camera's image topic, fed in bag order; patches of the nearest image to a time."""

    def __init__(self, topics: list[str], max_dt_ns: int, wait_ns: int) -> None:
        self.topics, self.max_dt_ns, self.wait_ns = topics, max_dt_ns, wait_ns
        self.latest: int | None = None  # the latest stamp of any streamed message (images and sweeps)
        self.camera = {topic: i for i, topic in enumerate(topics)}
        self.stamps: list[deque[int]] = [deque() for _ in topics]
        self.messages: list[deque[Any]] = [deque() for _ in topics]
        self.ended = False  # the bag has no more messages: every sweep can be labelled
        # camera → ((stamp, width, height), image) of its last decode: read_image checks the camera_info size
        self.decoded: dict[int, tuple[tuple[int, int, int], np.ndarray]] = {}

    def add(self, topic: str, message: Any) -> None:
        camera, t = self.camera[topic], stamp_ns(message.header)
        if self.stamps[camera] and t <= self.stamps[camera][-1]:
            raise BagError(f"{topic}: image timestamps go backwards (or repeat) at t={t} ns, "
                           f"after t={self.stamps[camera][-1]} ns")
        self.stamps[camera].append(t)
        self.messages[camera].append(message)
        self.seen(t)

    def seen(self, t: int) -> None:
        """The bag has reached stamp ``t`` (ns) on some streamed topic."""
        self.latest = t if self.latest is None else max(self.latest, t)

    def ready(self, t: int) -> bool:
        """Whether every camera's image nearest to any time within max_dt of ``t`` has arrived, or the bag is
        ``wait_ns`` past that window (the cameras still short of it are missing for ``t``)."""
        late = self.latest is not None and self.latest > t + self.max_dt_ns + self.wait_ns
        return self.ended or late or all(s and s[-1] > t + self.max_dt_ns for s in self.stamps)

    def horizon(self, last_sweep: int | None) -> int | None:
        """A time no later sweep precedes: after ``last_sweep`` (sweeps increase) and, as in ``ready``, no more
        than ``wait_ns`` before the latest stamp; None before anything arrived."""
        times = [t for t in (last_sweep, None if self.latest is None else self.latest - self.wait_ns) if t is not None]
        return max(times) if times else None

    def size(self) -> int:
        """Images held, all cameras together."""
        return sum(len(s) for s in self.stamps)

    def forget(self, t: int) -> None:
        """Drop the images no time at or after ``t`` − max_dt can be nearest to (the last one before is kept)."""
        for stamps, messages in zip(self.stamps, self.messages):
            while len(stamps) > 1 and stamps[1] <= t - self.max_dt_ns:
                stamps.popleft()
                messages.popleft()

    def nearest(self, camera: int, t: int) -> int:
        """Index into the buffered images of ``camera`` nearest to ``t`` (ns), -1 if none within max_dt."""
        stamps = np.fromiter(self.stamps[camera], dtype=np.int64, count=len(self.stamps[camera]))
        return int(nearest(np.array([t]), stamps, self.max_dt_ns)[0])

    def has(self, camera: int, t: int) -> bool:
        return self.nearest(camera, t) >= 0

    def image(self, camera: int, t: int, width: int, height: int) -> tuple[int, np.ndarray]:
        """Stamp and (rows, columns, 3) RGB of the image of ``camera`` nearest to ``t``, which must exist (``has``)
        and be ``width`` × ``height`` (its camera_info); each image is decoded once."""
        i = self.nearest(camera, t)
        stamp = self.stamps[camera][i]
        where = f"{self.topics[camera]} at t={stamp} ns"
        key = (stamp, width, height)
        if self.decoded.get(camera, (None,))[0] != key:
            self.decoded[camera] = (key, read_image(self.messages[camera][i], where, (width, height)))
        return stamp, self.decoded[camera][1]

    def patches(self, camera: int, t: int, boxes: np.ndarray, width: int, height: int) -> np.ndarray:
        """uint8 patches (K, 3, H, W) of ``boxes`` in the image of ``camera`` nearest to ``t`` (see ``image``)."""
        return crop_patches(self.image(camera, t, width, height)[1], boxes)
