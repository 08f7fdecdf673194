"""The ONNX Runtime YOLO detector on tiny synthetic graphs: decoding of both layouts against hand-computed
boxes, letterbox undo, NMS, class and score filtering, bad models and images, and `agcnn label --detector`."""

import csv
import io
import json
import os
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import onnx
import PIL.Image
import pytest
from onnx import TensorProto, helper, numpy_helper

from agcnn.cli import main
from agcnn.data import DataError
from agcnn.labelling import rosio
from agcnn.labelling.detector import DetectorConfig, OnnxDetector, PersonBoxes, letterbox, read_image
from agcnn.labelling.pipeline import DETECTION_COLUMNS, label_bag

CITR = Path(os.environ.get("AGCNN_CITR", "/work/shared/datasets/citr"))
WIDTH, HEIGHT = 1928, 1208  # the paper's cameras; into 640 × 640: scale 640 / 1928, 401 rows, 119 rows of pad on top
K = 1928 / 640  # image pixels per model pixel


def save(graph: onnx.GraphProto, path: Path) -> Path:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def constant_model(path: Path, output: np.ndarray, size: int = 640, dtype: int = TensorProto.FLOAT) -> Path:
    """A graph whose output is ``output`` whatever the image (input ``images`` (1, 3, size, size) of ``dtype``)."""
    images = helper.make_tensor_value_info("images", dtype, [1, 3, size, size])
    out = helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(output.shape))
    node = helper.make_node("Constant", [], ["output0"], value=numpy_helper.from_array(output.astype(np.float32)))
    return save(helper.make_graph([node], "constant", [images], [out]), path)


def rectangle_model(path: Path, size: int | str = 640) -> Path:
    """A one-box 'detector' computed from the image: the bounding box of the pixels brighter than 0.75 in the
    red channel, score = 1 when there are any, in the v8 layout with two classes (person, other = 0) and
    eight anchors (the other seven empty); a str ``size`` leaves the input's height and width dynamic."""
    images = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, size, size])
    out = helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 6, 8])
    constants = {"threshold": np.float32(0.75), "half": np.float32(0.5), "one": np.float32(1.0),
                 "zero": np.zeros((1, 1), np.float32), "first": np.array([0]), "second": np.array([1]),
                 "channels": np.array([1]), "last": np.array([2]),
                 "empty": np.zeros((1, 6, 7), np.float32)}
    nodes = [helper.make_node("Constant", [], [name], value=numpy_helper.from_array(np.asarray(value)))
             for name, value in constants.items()]
    nodes += [
        helper.make_node("Slice", ["images", "first", "second", "channels"], ["red"]),  # (1, 1, S, S)
        helper.make_node("Greater", ["red", "threshold"], ["bright"]),
        helper.make_node("Cast", ["bright"], ["mask"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMax", ["mask"], ["columns"], axes=[1, 2], keepdims=0),  # (1, S)
        helper.make_node("ReduceMax", ["mask"], ["rows"], axes=[1, 3], keepdims=0),
        helper.make_node("ReduceMax", ["mask"], ["any"], axes=[2, 3], keepdims=0),  # (1, 1)
        helper.make_node("Unsqueeze", ["any", "last"], ["score"]),  # (1, 1, 1)
    ]
    for axis, line in (("x", "columns"), ("y", "rows")):
        nodes += [
            helper.make_node("ArgMax", [line], [f"{axis}0i"], axis=1, keepdims=1),
            helper.make_node("ArgMax", [line], [f"{axis}1i"], axis=1, keepdims=1, select_last_index=1),
            helper.make_node("Cast", [f"{axis}0i"], [f"{axis}0"], to=TensorProto.FLOAT),
            helper.make_node("Cast", [f"{axis}1i"], [f"{axis}1"], to=TensorProto.FLOAT),
            helper.make_node("Sum", [f"{axis}0", f"{axis}1", "one"], [f"{axis}s"]),  # pixel edges: x0 .. x1 + 1
            helper.make_node("Mul", [f"{axis}s", "half"], [f"c{axis}"]),
            helper.make_node("Sub", [f"{axis}1", f"{axis}0"], [f"{axis}d"]),
            helper.make_node("Add", [f"{axis}d", "one"], [f"size_{axis}"]),
        ]
    nodes += [helper.make_node("Concat", ["cx", "cy", "size_x", "size_y"], ["box"], axis=1),  # (1, 4)
              helper.make_node("Unsqueeze", ["box", "last"], ["box3"]),
              helper.make_node("Unsqueeze", ["zero", "last"], ["other"]),
              helper.make_node("Concat", ["box3", "score", "other"], ["anchor"], axis=1),  # (1, 6, 1)
              helper.make_node("Concat", ["anchor", "empty"], ["output0"], axis=2)]  # 7 more anchors, all 0
    return save(helper.make_graph(nodes, "rectangle", [images], [out]), path)


# anchors in model pixels (cx, cy, w, h) and class scores (person, car)
ANCHORS = np.array([
    [100, 200, 30, 60, 0.90, 0.00],   # kept
    [102, 201, 30, 60, 0.80, 0.00],   # overlaps the first (IoU 1652 / 1948 = 0.85): suppressed
    [400, 300, 20, 40, 0.60, 0.10],   # far away: kept
    [250, 250, 20, 20, 0.50, 0.95],   # best class car: dropped
    [300, 400, 20, 40, 0.20, 0.00],   # below the score threshold
    [630, 300, 40, 40, 0.30, 0.00],   # crosses the right edge: clipped
    [0, 0, 0, 0, 0.0, 0.0],
    [0, 0, 0, 0, 0.0, 0.0],
])
# by hand: x = model x × 1928 / 640, y = (model y − 119) × 1928 / 640, in score order
EXPECTED = np.array([
    [301.25, 244.0125, 90.375, 180.75],   # x 85..115, y 170..230
    [1205.0, 545.2625, 60.25, 120.5],     # x 390..410, y 280..320
    [1882.8125, 545.2625, 90.375, 120.5],  # x 610..650 → 1837.625..1958.125, clipped at 1928
])


def image(color=(0, 0, 0)) -> np.ndarray:
    return np.full((HEIGHT, WIDTH, 3), color, dtype=np.uint8)


def test_letterbox_scales_keeps_the_aspect_ratio_and_pads_grey():
    tensor, box = letterbox(image((255, 0, 51)), 640, 640)
    assert tensor.shape == (1, 3, 640, 640) and tensor.dtype == np.float32
    assert (box.scale, box.left, box.top) == (640 / 1928, 0, 119)  # 1208 × 640 / 1928 = 400.996 → 401 rows
    np.testing.assert_allclose(tensor[0, :, 119:520, :], np.array([1.0, 0.0, 0.2])[:, None, None]
                               * np.ones((1, 401, 640)), atol=1e-6)  # RGB order, 0..1
    assert np.allclose(tensor[0, :, :119], 114 / 255) and np.allclose(tensor[0, :, 520:], 114 / 255)


def test_v8_layout_decodes_undoes_the_letterbox_suppresses_and_filters(tmp_path):
    detector = OnnxDetector(constant_model(tmp_path / "v8.onnx", ANCHORS.T[None]))  # (1, 4 + 2, 8)
    found = detector(image())
    np.testing.assert_allclose(found.boxes, EXPECTED, atol=1e-3)
    np.testing.assert_allclose(found.scores, [0.9, 0.6, 0.3], atol=1e-6)
    assert found.classes.tolist() == [0, 0, 0]
    strict = OnnxDetector(tmp_path / "v8.onnx", DetectorConfig(score=0.5))
    np.testing.assert_allclose(strict(image()).boxes, EXPECTED[:2], atol=1e-3)
    loose = OnnxDetector(tmp_path / "v8.onnx", DetectorConfig(iou=0.95))  # the overlap 0.85 is now allowed
    assert len(loose(image()).boxes) == 4
    cars = OnnxDetector(tmp_path / "v8.onnx", DetectorConfig(person_class=1))(image())
    np.testing.assert_allclose(cars.boxes, [[250 * K, (250 - 119) * K, 20 * K, 20 * K]], atol=1e-3)
    assert cars.classes.tolist() == [1]


def test_v5_layout_multiplies_objectness(tmp_path):
    objectness = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0])
    rows = np.column_stack([ANCHORS[:, :4], objectness, ANCHORS[:, 4:]])
    rows[2, 4] = 0.3  # 0.3 × 0.6 = 0.18: now below the threshold
    found = OnnxDetector(constant_model(tmp_path / "v5.onnx", rows[None]))(image())  # (1, 8, 5 + 2)
    np.testing.assert_allclose(found.boxes, EXPECTED[[0, 2]], atol=1e-3)
    np.testing.assert_allclose(found.scores, [0.9, 0.3], atol=1e-6)


def test_end_to_end_nms_layout_is_named_and_decoded_and_its_shape_is_not_guessed(tmp_path, capsys):
    """(1, N, 6) is an NMS export's x1, y1, x2, y2, score, class, or a one-class YOLOv5 output: auto refuses it."""
    cx, cy, w, h = ANCHORS[:, :4].T
    rows = np.column_stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2, ANCHORS[:, 4:].max(1),
                            ANCHORS[:, 4:].argmax(1)])  # the car row keeps class 1, the empty rows score 0
    path = constant_model(tmp_path / "e2e.onnx", rows[None])
    with pytest.raises(DataError, match=r"e2e\.onnx: output shape \(1, 8, 6\) is either YOLOv5 with one class or an "
                                        r"end-to-end .*pass --detector-layout v5 or nms"):
        OnnxDetector(path)
    found = OnnxDetector(path, DetectorConfig(layout="nms"))(image())
    np.testing.assert_allclose(found.boxes, EXPECTED, atol=1e-3)
    np.testing.assert_allclose(found.scores, [0.9, 0.6, 0.3], atol=1e-6)
    cars = OnnxDetector(path, DetectorConfig(layout="nms", person_class=1))(image())
    np.testing.assert_allclose(cars.boxes, [[250 * K, (250 - 119) * K, 20 * K, 20 * K]], atol=1e-3)
    assert cars.classes.tolist() == [1]
    one_class = np.column_stack([ANCHORS[:, :4], np.ones(8), ANCHORS[:, 4]])  # the same file read as YOLOv5
    v5 = OnnxDetector(constant_model(tmp_path / "v5one.onnx", one_class[None]), DetectorConfig(layout="v5"))(image())
    car = [250 * K, (250 - 119) * K, 20 * K, 20 * K]  # one class: the car row's 0.5 is now a person's score
    np.testing.assert_allclose(v5.boxes, np.insert(EXPECTED, 2, car, axis=0), atol=1e-3)
    np.testing.assert_allclose(v5.scores, [0.9, 0.6, 0.5, 0.3], atol=1e-6)
    with pytest.raises(DataError, match=r"v8\.onnx: unknown YOLO output shape \(1, 6, 8\) for layout 'nms'"):
        OnnxDetector(constant_model(tmp_path / "v8.onnx", ANCHORS.T[None]), DetectorConfig(layout="nms"))
    # the command line: auto refuses the file before reading any bag, --detector-layout nms gets past it
    out = tmp_path / "labels"
    assert main(["label", str(tmp_path / "no_log"), "--out", str(out), "--detector", str(path)]) == 2
    assert "pass --detector-layout v5 or nms" in capsys.readouterr().err
    assert main(["label", str(tmp_path / "no_log"), "--out", str(out), "--detector", str(path),
                 "--detector-layout", "nms"]) == 2
    assert "--detector-layout" not in capsys.readouterr().err and not out.exists()


def test_scores_outside_zero_one_are_refused(tmp_path):
    logits = ANCHORS.copy()
    logits[0, 4] = 3.5  # a raw logit: an export without the final sigmoid, or the wrong layout
    with pytest.raises(DataError, match=r"logits\.onnx: v8 scores outside \[0, 1\] \(from 0 to 3\.5\)"):
        OnnxDetector(constant_model(tmp_path / "logits.onnx", logits.T[None]))(image())
    rows = np.column_stack([ANCHORS[:, :4], np.full(8, -0.5), ANCHORS[:, 4:]])
    with pytest.raises(DataError, match=r"objectness\.onnx: v5 scores outside \[0, 1\] \(from -0\.5 to"):
        OnnxDetector(constant_model(tmp_path / "objectness.onnx", rows[None]))(image())


def test_a_detector_that_reads_the_image_finds_the_drawn_box(tmp_path):
    detector = OnnxDetector(rectangle_model(tmp_path / "rect.onnx"))
    picture = image()
    picture[300:700, 500:700] = 255  # x 500..700, y 300..700: centre (600, 500), 200 × 400
    found = detector(picture)
    np.testing.assert_allclose(found.boxes, [[600, 500, 200, 400]], atol=2 * K)  # one model pixel each edge
    assert found.scores.tolist() == [1.0]
    assert len(detector(image()).boxes) == 0  # nothing bright: score 0
    dynamic = OnnxDetector(rectangle_model(tmp_path / "dynamic.onnx", "side"), DetectorConfig(input_size=320))
    assert (dynamic.height, dynamic.width) == (320, 320)
    np.testing.assert_allclose(dynamic(picture).boxes, [[600, 500, 200, 400]], atol=2 * 1928 / 320)


def test_unknown_output_shape_and_bad_files_are_refused_naming_the_file(tmp_path):
    for shape in [(1, 84), (1, 7, 7), (2, 6, 100), (1, 4, 100)]:
        path = constant_model(tmp_path / f"bad{len(shape)}{shape[1]}.onnx", np.zeros(shape))
        with pytest.raises(DataError, match=rf"{path.name}.*unknown YOLO output shape \({shape[0]}, {shape[1]}"):
            OnnxDetector(path)
    with pytest.raises(DataError, match="person class 5 but the model has 2 classes"):
        OnnxDetector(constant_model(tmp_path / "v8.onnx", ANCHORS.T[None]), DetectorConfig(person_class=5))(image())
    half = constant_model(tmp_path / "half.onnx", ANCHORS.T[None], dtype=TensorProto.FLOAT16)
    with pytest.raises(DataError, match=r"half\.onnx: model input images is tensor\(float16\), expected tensor\(float\)"):
        OnnxDetector(half)
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(DataError, match=r"junk\.onnx: not a readable ONNX model"):
        OnnxDetector(tmp_path / "junk.onnx")


def raw_image(pixels: np.ndarray, encoding: str, step_pad: int = 0):
    height, width = pixels.shape[:2]
    rows = pixels.reshape(height, -1)
    data = np.hstack([rows, np.zeros((height, step_pad), np.uint8)]).reshape(-1)
    return rosio.msg("sensor_msgs/msg/Image", header=rosio.header(5, "camera_0"), height=height, width=width,
                     encoding=encoding, is_bigendian=0, step=rows.shape[1] + step_pad, data=data)


def test_read_image_encodings_and_refusals():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (4, 6, 3), dtype=np.uint8)
    np.testing.assert_array_equal(read_image(raw_image(rgb, "rgb8"), "x"), rgb)
    np.testing.assert_array_equal(read_image(raw_image(rgb[..., ::-1].copy(), "bgr8", step_pad=2), "x"), rgb)
    mono = rgb[..., :1].copy()
    np.testing.assert_array_equal(read_image(raw_image(mono, "mono8"), "x"), np.repeat(mono, 3, axis=2))
    _, png = cv2.imencode(".png", rgb[..., ::-1])
    compressed = rosio.msg("sensor_msgs/msg/CompressedImage", header=rosio.header(5, "camera_0"), format="png",
                           data=png.reshape(-1))
    np.testing.assert_array_equal(read_image(compressed, "x"), rgb)
    where = "/camera_0/image_raw at t=5 ns"
    with pytest.raises(DataError, match=rf"{where}: image encoding 'bayer_rggb8' not supported"):
        read_image(raw_image(mono, "bayer_rggb8"), where)
    short = raw_image(rgb, "rgb8")
    short.data = short.data[:-1]
    with pytest.raises(DataError, match=rf"{where}: image 6x4 rgb8 with step 18 has 71 bytes"):
        read_image(short, where)
    np.testing.assert_array_equal(read_image(compressed, "x", (6, 4)), rgb)  # the size its camera_info says
    with pytest.raises(DataError, match=rf"{where}: image is 6x4, its camera_info says 1928x1208"):
        read_image(raw_image(rgb, "rgb8"), where, (1928, 1208))
    # a JPEG whose EXIF says "rotate 90°": the pixels stay as the calibrated camera saw them (before: turned to 4x6)
    exif = PIL.Image.Exif()
    exif[0x0112] = 6  # Orientation
    jpeg = io.BytesIO()
    PIL.Image.fromarray(rgb).save(jpeg, "JPEG", exif=exif)
    turned = rosio.msg("sensor_msgs/msg/CompressedImage", header=rosio.header(5, "camera_0"), format="jpeg",
                       data=np.frombuffer(jpeg.getvalue(), np.uint8))
    assert read_image(turned, "x", (6, 4)).shape == (4, 6, 3)
    # a PNG declaring 12000 x 12000 pixels: refused from its header (before: OpenCV decoded every such image; one of
    # 30000 x 30000, 2.5 MiB of zeros, took 21 s and 5.2 GiB; Pillow itself refuses those above 179 Mpixel)
    bomb = bytearray(png.reshape(-1).tobytes())
    bomb[16:24] = struct.pack(">II", 12000, 12000)
    bomb[29:33] = struct.pack(">I", zlib.crc32(bytes(bomb[12:29])))  # the IHDR chunk's CRC over type and data
    compressed.data = np.frombuffer(bytes(bomb), np.uint8)
    with pytest.raises(DataError, match=rf"{where}: CompressedImage is 12000x12000, its camera_info says 6x4"):
        read_image(compressed, where, (6, 4))
    with pytest.raises(DataError, match=rf"{where}: CompressedImage is 12000x12000, more than 64 Mpixel"):
        read_image(compressed, where)
    compressed.data = compressed.data[:20]
    with pytest.raises(DataError, match=rf"{where}: CompressedImage \(format 'png'\) cannot be decoded"):
        read_image(compressed, where)


# --- agcnn label --detector on a simulated log whose cameras publish images -----------------------------------

@pytest.fixture(scope="module")
def imaged_log(tmp_path_factory) -> tuple[Path, dict]:
    """A 2 s simulated CITR log whose Detection2DArray topics are replaced by CompressedImage (PNG) topics:
    black images with the highest-scoring published box drawn white; returns the log and the drawn boxes."""
    if not CITR.is_dir():
        pytest.skip("needs the CITR data (AGCNN_CITR)")
    from agcnn.sensorsim.simulate import SimConfig, find_sources, simulate_log

    root = tmp_path_factory.mktemp("detector")
    source = find_sources(CITR, None, clip="front_interaction_01")[0]
    simulate_log(source, root / "sim", SimConfig(), seed=7, seconds=2.0, progress=False)
    drawn: dict[tuple[int, str], np.ndarray] = {}
    log = root / "clip"
    with rosio.BagReader(root / "sim" / "bag") as reader, rosio.BagWriter(log / "bag") as writer:
        for topic, time_ns, message in reader.messages(reader.topics):
            if not topic.endswith("/detections"):
                writer.write(topic, time_ns, message)
                continue
            camera = topic.split("/")[1]
            boxes, scores, _ = rosio.read_detections(message)
            inside = ((boxes[:, :2] - boxes[:, 2:] / 2 >= 0).all(1) & (boxes[:, 0] + boxes[:, 2] / 2 < WIDTH)
                      & (boxes[:, 1] + boxes[:, 3] / 2 < HEIGHT))
            picture = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
            if inside.any():
                cx, cy, w, h = boxes[inside][np.argmax(scores[inside])]
                x0, y0, x1, y1 = round(cx - w / 2), round(cy - h / 2), round(cx + w / 2), round(cy + h / 2)
                picture[y0:y1, x0:x1] = 255
                drawn[(rosio.stamp_ns(message.header), camera)] = np.array([x0 + x1, y0 + y1, 2 * (x1 - x0),
                                                                              2 * (y1 - y0)]) / 2
            png = cv2.imencode(".png", picture)[1].reshape(-1)
            writer.write(f"/{camera}/image_raw", time_ns, rosio.msg(
                "sensor_msgs/msg/CompressedImage", header=message.header, format="png", data=png))
    return log, drawn


def matches(drawn: dict, stamp: int, camera: str, box: np.ndarray) -> bool:
    return (stamp, camera) in drawn and np.abs(drawn[(stamp, camera)] - box).max() <= 2 * K


def test_label_with_the_detector_uses_the_images_boxes(imaged_log, tmp_path):
    log, drawn = imaged_log
    model = rectangle_model(tmp_path / "rect.onnx")
    out = tmp_path / "labels"
    assert main(["label", str(log), "--out", str(out), "--detector", str(model)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    with open(out / "detections.csv") as handle:
        used = list(csv.DictReader(handle))
    with open(out / "rejected.csv") as handle:
        rejected = list(csv.DictReader(handle))
    assert summary["counts"]["detections_used"] == len(used) >= 10 and summary["counts"]["tracks"] >= 1
    cameras = ["camera_0", "camera_1", "camera_2"]
    for row in used:
        box = np.array([float(row[k]) for k in ("cx", "cy", "w", "h")])
        assert matches(drawn, int(row["image_ns"]), cameras[int(float(row["camera"]))], box)
    for row in rejected:  # every box the pipeline dropped is one the detector found in an image
        box = np.array([float(row[k]) for k in ("cx", "cy", "w", "h")])
        assert matches(drawn, int(row["time_ns"]), row["camera"], box)


def test_detector_needs_the_image_topic_and_readable_images(imaged_log, tmp_path):
    log, _ = imaged_log
    detector = OnnxDetector(rectangle_model(tmp_path / "rect.onnx"))
    sim = log.parent / "sim" / "bag"  # the simulated log itself: detections, no images
    with pytest.raises(DataError, match=r"topic /camera_0/image_raw .*not in the bag"):
        label_bag(sim, detector=detector, progress=False)
    assert main(["label", str(sim), "--out", str(tmp_path / "out"), "--detector", str(tmp_path / "rect.onnx")]) == 2
    assert not (tmp_path / "out").exists()
    bad, stamps = tmp_path / "bad", []
    with rosio.BagReader(log / "bag") as reader, rosio.BagWriter(bad) as writer:
        for topic, time_ns, message in reader.messages(reader.topics):
            if topic == "/camera_1/image_raw":  # every image of camera_1 in an encoding the reader refuses
                stamps.append(rosio.stamp_ns(message.header))
                message = rosio.msg("sensor_msgs/msg/Image", header=message.header, height=2, width=2,
                                    encoding="yuv422", is_bigendian=0, step=4, data=np.zeros(8, np.uint8))
            writer.write(topic, time_ns, message)
    first = stamps[0]
    with pytest.raises(DataError, match=rf"/camera_1/image_raw at t={first} ns: image encoding 'yuv422'"):
        label_bag(bad, detector=detector, progress=False)


class CountingDetector(OnnxDetector):
    """The rectangle detector, counting the images it runs on."""

    runs = 0

    def __call__(self, image: np.ndarray) -> PersonBoxes:
        self.runs += 1
        return super().__call__(image)


def test_the_detector_runs_only_on_the_images_the_sweeps_use(imaged_log, tmp_path):
    """The cameras publish at 30 Hz and the lidar at 10 Hz: each sweep uses one image per camera, the detector runs
    on those alone (once each), and the labels are those of the images' boxes (the test above)."""
    log, drawn = imaged_log
    with rosio.BagReader(log / "bag") as reader:
        images = sum(reader.count(f"/camera_{i}/image_raw") for i in range(3))
        sweeps = reader.count("/velodyne_points")
    detector = CountingDetector(rectangle_model(tmp_path / "rect.onnx"))
    result = label_bag(log / "bag", detector=detector, progress=False)
    used = 3 * (result.counts["sweeps"] - result.counts["sweeps_without_pose"]) - result.counts["camera_frames_missing"]
    assert result.counts["sweeps"] == sweeps and images >= 2.5 * 3 * sweeps
    assert result.counts["detector_runs"] == detector.runs == used >= 3 * sweeps - 3
    cameras = ["camera_0", "camera_1", "camera_2"]
    col = {c: i for i, c in enumerate(DETECTION_COLUMNS)}
    assert len(result.detections) >= 10
    for row in result.detections:
        stamp = int(row[col["image_offset_ns"]]) + result.first_ns
        assert matches(drawn, stamp, cameras[int(row[col["camera"]])], row[[col[k] for k in ("cx", "cy", "w", "h")]])


def test_one_score_threshold_governs_with_the_detector():
    import argparse

    from agcnn.labelling.commands import add_label_parser, label_config

    parser = argparse.ArgumentParser()
    add_label_parser(parser.add_subparsers())
    parse = lambda *extra: label_config(parser.parse_args(["label", "log", "--out", "x", *extra]))  # noqa: E731
    assert parse().min_score == 0.3  # recorded detections: LabelConfig's default
    assert parse("--detector", "m.onnx").min_score == 0.25  # the detector's own threshold
    assert parse("--detector", "m.onnx", "--detector-score", "0.6").min_score == 0.6
    assert parse("--detector", "m.onnx", "--min-score", "0.5").min_score == 0.5  # asked for: kept
