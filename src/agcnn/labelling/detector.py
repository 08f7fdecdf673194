"""A YOLO-family person detector on ONNX Runtime, for bags that carry camera images but no detections.

``OnnxDetector`` letterboxes an RGB image to the graph's input size, runs the model and decodes its
output in one of the layouts YOLO exports use (``DetectorConfig.layout``; ``"auto"`` tells them apart by shape):

* ``"v8"``, Ultralytics YOLOv8 / YOLO11: ``(1, 4 + C, A)``: per anchor cx, cy, w, h, then C class scores;
* ``"v5"``, YOLOv5: ``(1, A, 5 + C)``: per anchor cx, cy, w, h, objectness, then C class scores
  (score = objectness × class);
* ``"nms"``, end-to-end exports (YOLOv10, Ultralytics ``nms=True``): ``(1, N, 6)``: per box x1, y1, x2, y2,
  score, class. Its shape is also a one-class YOLOv5 output's, so ``"auto"`` refuses ``(1, N, 6)``.

An anchor whose best class is the person class and whose score passes the threshold becomes a box; the
letterbox is undone, boxes are clipped to the image and overlapping ones suppressed (``cv2.dnn.NMSBoxes``,
harmless after an end-to-end export's own). Scores outside [0, 1] are refused (a wrong layout or export).
``read_image`` turns ``sensor_msgs`` Image (rgb8, bgr8, mono8) and CompressedImage messages into RGB arrays.
"""

from __future__ import annotations

import io
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import onnxruntime as ort
import PIL.Image

from .rosio import BagError

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
ENCODINGS = {"rgb8": 3, "bgr8": 3, "mono8": 1}  # raw Image encodings read, with their channels
PAD = 114  # grey of the letterbox padding, as in Ultralytics
LAYOUTS = ("auto", "v8", "v5", "nms")


@dataclass(frozen=True)
class DetectorConfig:
    score: float = 0.25  # boxes scoring at most this are dropped
    iou: float = 0.45  # non-maximum suppression: a box overlapping a better one by more is dropped
    person_class: int = 0  # index of the person class in the model's classes (COCO: 0)
    input_size: int = 640  # the model's input height and width when the graph leaves them dynamic
    threads: int = 1  # ONNX Runtime intra-op threads
    layout: str = "auto"  # output layout: one of LAYOUTS ("auto": by shape, refusing the ambiguous (1, N, 6))

    def __post_init__(self) -> None:
        if self.layout not in LAYOUTS:
            raise ValueError(f"detector layout must be one of {LAYOUTS}, got {self.layout!r}")
        if not 0.0 <= self.score < 1.0 or not 0.0 < self.iou <= 1.0:
            raise ValueError(f"detector score must be in [0, 1) and iou in (0, 1], got {self.score}, {self.iou}")
        if self.person_class < 0 or self.input_size <= 0 or self.threads <= 0:
            raise ValueError("detector person_class must be >= 0, input_size and threads positive")


@dataclass
class PersonBoxes:
    """One image's boxes (n, 4) as centre x, centre y, width, height in image pixels, scores (n,), classes (n,)."""

    boxes: np.ndarray
    scores: np.ndarray
    classes: np.ndarray


@dataclass(frozen=True)
class Letterbox:
    """Model pixel = image pixel × scale + (left, top)."""

    scale: float
    left: int
    top: int


def letterbox(image: np.ndarray, height: int, width: int) -> tuple[np.ndarray, Letterbox]:
    """(H, W, 3) uint8 RGB → (1, 3, height, width) float32 in 0..1: resized keeping the aspect ratio, centred on grey."""
    h, w = image.shape[:2]
    scale = min(height / h, width / w)
    new_w, new_h = round(w * scale), round(h * scale)
    left, top = (width - new_w) // 2, (height - new_h) // 2
    canvas = np.full((height, width, 3), PAD, dtype=np.uint8)
    canvas[top:top + new_h, left:left + new_w] = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    return (canvas.transpose(2, 0, 1)[None].astype(np.float32) / 255.0), Letterbox(scale, left, top)


def output_layout(shape: tuple, where: str, layout: str = "auto") -> str:
    """The layout of an output of ``shape``: ``layout`` if the shape fits it; with ``"auto"``, ``"v8"`` for
    (1, 4 + C, A) and ``"v5"`` for (1, A, 5 + C) with C > 1 (a (1, N, 6) output is refused as ambiguous)."""
    if len(shape) == 3 and shape[0] == 1 and all(isinstance(n, int) for n in shape):
        rows, columns = shape[1], shape[2]
        fits = {"v8": 5 <= rows < columns, "v5": 6 <= columns < rows, "nms": columns == 6}
        if layout != "auto" and fits[layout]:
            return layout
        if layout == "auto" and columns == 6 and not fits["v8"]:
            raise BagError(f"{where}: output shape {tuple(shape)} is either YOLOv5 with one class or an end-to-end "
                           "(NMS) export's x1, y1, x2, y2, score, class: pass --detector-layout v5 or nms")
        if layout == "auto" and (fits["v8"] or fits["v5"]):
            return "v8" if fits["v8"] else "v5"
    expected = {"v8": "(1, 4 + classes, anchors)", "v5": "(1, anchors, 5 + classes)", "nms": "(1, boxes, 6)"}
    wanted = "; ".join(f"{expected[k]} ({k})" for k in (expected if layout == "auto" else [layout]))
    raise BagError(f"{where}: unknown YOLO output shape {tuple(shape)} for layout {layout!r}; expected {wanted}")


def decode(output: np.ndarray, layout: str, config: DetectorConfig,
           where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Person anchors above the score threshold: boxes (n, 4) x1, y1, x2, y2 in model pixels, scores, classes."""
    rows = output[0].T if layout == "v8" else output[0]  # (A, 4 + C), (A, 5 + C) or (N, 6)
    raw = {"v8": rows[:, 4:], "v5": rows[:, 4:], "nms": rows[:, 4:5]}[layout]
    if not (np.isfinite(raw) & (raw >= 0) & (raw <= 1)).all():
        raise BagError(f"{where}: {layout} scores outside [0, 1] (from {np.nanmin(raw):g} to {np.nanmax(raw):g}): "
                       "not a YOLO output with sigmoid scores in this layout (see --detector-layout)")
    if layout == "nms":
        classes, best = np.round(rows[:, 5]).astype(np.int64), rows[:, 4]
    else:
        scores = rows[:, 4:] if layout == "v8" else rows[:, 5:] * rows[:, 4:5]
        if config.person_class >= scores.shape[1]:
            raise BagError(f"{where}: person class {config.person_class} but the model has {scores.shape[1]} classes")
        classes = scores.argmax(1)
        best = scores[np.arange(len(rows)), classes]
    keep = (classes == config.person_class) & (best > config.score)
    if layout == "nms":
        return rows[keep, :4].astype(np.float64), best[keep].astype(np.float64), classes[keep]
    cx, cy, w, h = rows[keep, :4].T.astype(np.float64)
    return np.column_stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2]), best[keep].astype(np.float64), classes[keep]


class OnnxDetector:
    """A YOLO ONNX export run by ONNX Runtime (``config.threads`` threads); call it on an (H, W, 3) RGB image."""

    def __init__(self, path: str | os.PathLike, config: DetectorConfig | None = None) -> None:
        self.path, self.config = Path(path), config or DetectorConfig()
        options = ort.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = self.config.threads
        try:
            self.session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        except Exception as error:  # ORT raises its own types for a missing, truncated or invalid model
            raise BagError(f"{self.path}: not a readable ONNX model: {error}") from None
        graph_input = self.session.get_inputs()[0]
        shape = graph_input.shape
        if len(shape) != 4 or shape[1] not in (3, "3"):
            raise BagError(f"{self.path}: model input {graph_input.name} has shape {shape}, expected (1, 3, H, W)")
        if graph_input.type != "tensor(float)":
            raise BagError(f"{self.path}: model input {graph_input.name} is {graph_input.type}, expected tensor(float) "
                           "(float32; export without half precision)")
        self.input = graph_input.name
        size = self.config.input_size
        self.height, self.width = (int(n) if isinstance(n, int) else size for n in shape[2:])
        out_shape = self.session.get_outputs()[0].shape
        if all(isinstance(n, int) for n in out_shape):  # a static graph: refuse an unknown layout before any image
            output_layout(tuple(out_shape), str(self.path), self.config.layout)

    def __call__(self, image: np.ndarray) -> PersonBoxes:
        tensor, box = letterbox(image, self.height, self.width)
        output = np.asarray(self.session.run(None, {self.input: tensor})[0])
        layout = output_layout(output.shape, str(self.path), self.config.layout)
        corners, scores, classes = decode(output, layout, self.config, str(self.path))
        h, w = image.shape[:2]
        corners = (corners - [box.left, box.top, box.left, box.top]) / box.scale
        corners = np.clip(corners, 0.0, [w, h, w, h])
        sizes = corners[:, 2:] - corners[:, :2]
        keep = np.asarray(cv2.dnn.NMSBoxes(np.column_stack([corners[:, :2], sizes]).tolist(), scores.tolist(),
                                           self.config.score, self.config.iou), dtype=np.int64).reshape(-1)
        centres = (corners[keep, :2] + corners[keep, 2:]) / 2
        return PersonBoxes(np.column_stack([centres, sizes[keep]]).reshape(-1, 4), scores[keep], classes[keep])


MAX_IMAGE_PIXELS = 64 << 20  # 64 Mpixel (8192 × 8192): far above any vehicle camera, 192 MiB as RGB


def _compressed_size(data: np.ndarray, where: str, image_format: str) -> tuple[int, int]:
    """(width, height) a CompressedImage's header declares, read without decoding its pixels (Pillow)."""
    try:
        with warnings.catch_warnings():  # Pillow's own bomb warning: MAX_IMAGE_PIXELS below is the limit here
            warnings.simplefilter("ignore", PIL.Image.DecompressionBombWarning)
            with PIL.Image.open(io.BytesIO(data.tobytes())) as image:
                return image.size
    except (OSError, PIL.Image.DecompressionBombError) as error:  # UnidentifiedImageError is an OSError
        raise BagError(f"{where}: CompressedImage (format {image_format!r}) cannot be decoded: {error}") from None


def read_image(message: Any, where: str, size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an Image (rgb8, bgr8, mono8) or CompressedImage (PNG, JPEG, any format Pillow reads
    the header of and OpenCV decodes). ``size`` (width, height), its camera_info's, is checked before any pixel is
    decoded, as is ``MAX_IMAGE_PIXELS``: a few kilobytes of PNG can declare gigabytes of pixels."""
    compressed = message.__msgtype__ == COMPRESSED_IMAGE
    if compressed:
        data = np.asarray(message.data, dtype=np.uint8)
        width, height = _compressed_size(data, where, message.format)
    elif message.encoding not in ENCODINGS:
        raise BagError(f"{where}: image encoding {message.encoding!r} not supported; use one of {sorted(ENCODINGS)}")
    else:
        width, height = int(message.width), int(message.height)
    kind = "CompressedImage" if compressed else "image"
    if size is not None and (width, height) != size:
        raise BagError(f"{where}: {kind} is {width}x{height}, its camera_info says {size[0]}x{size[1]}")
    if width * height > MAX_IMAGE_PIXELS:
        raise BagError(f"{where}: {kind} is {width}x{height}, more than {MAX_IMAGE_PIXELS >> 20} Mpixel; not decoded")
    if compressed:  # the pixels as the calibrated sensor saw them: an EXIF orientation would turn them
        decoded = cv2.imdecode(data, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        if decoded is None:
            raise BagError(f"{where}: CompressedImage (format {message.format!r}) cannot be decoded")
        if decoded.shape[:2] != (height, width):
            raise BagError(f"{where}: CompressedImage decodes to {decoded.shape[1]}x{decoded.shape[0]}, its header "
                           f"says {width}x{height}")
        return cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB)
    channels, step = ENCODINGS[message.encoding], int(message.step)
    raw = np.asarray(message.data, dtype=np.uint8)
    if height <= 0 or width <= 0 or step < width * channels or len(raw) != step * height:
        raise BagError(f"{where}: image {width}x{height} {message.encoding} with step {step} has {len(raw)} bytes")
    pixels = raw.reshape(height, step)[:, : width * channels].reshape(height, width, channels)
    if message.encoding == "mono8":
        return np.repeat(pixels, 3, axis=2)
    return pixels[..., ::-1].copy() if message.encoding == "bgr8" else pixels
