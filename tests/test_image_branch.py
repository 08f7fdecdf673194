"""The classifier's image branch end to end: patches cut from hand-made images, a classifier with an image
branch refused on a log without images, train-classifier --image-branch on a tiny simulated clip with
rendered images, and the renderer drawing posters and pedestrians where the detector model puts their boxes."""

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from agcnn.cli import main
from agcnn.data import DataError
from agcnn.labelling import rosio
from agcnn.labelling.classifier import (
    PATCH,
    ClassifierConfig,
    ClusterNet,
    GeometricRule,
    load_classifier,
    pedestrian_probability,
    save_classifier,
)
from agcnn.labelling.patches import ImageBuffer, as_float, crop_patches
from agcnn.labelling.pipeline import DETECTION_COLUMNS, LabelConfig, label_bag
from agcnn.sensorsim.cameras import CameraConfig, DetectorConfig, Rig
from agcnn.sensorsim.raycast import PERSON, POSTER, WALL, Boards
from agcnn.sensorsim.render import FRAME, PAPER, Renderer, figures
from agcnn.sensorsim.scene import Scene, WorldConfig

CITR = Path(os.environ.get("AGCNN_CITR", "/work/shared/datasets/citr"))
needs_citr = pytest.mark.skipif(not CITR.is_dir(), reason="needs the CITR data (AGCNN_CITR)")


def test_patches_are_the_boxes_contents_resized_upright_and_in_rgb():
    image = np.zeros((120, 200, 3), np.uint8)
    image[20:50, 50:70] = (0, 0, 255)  # the box's upper half blue
    image[50:80, 50:70] = (255, 0, 0)  # its lower half red
    image[:, 190:] = (0, 255, 0)  # a green band at the right border
    boxes = np.array([[60.0, 50.0, 20.0, 60.0],  # exactly the blue-over-red rectangle
                      [200.0, 60.0, 20.0, 40.0]])  # crosses the right border: clipped to the green band
    patches = crop_patches(image, boxes)
    assert patches.shape == (2, 3, *PATCH) == (2, 3, 64, 32) and patches.dtype == np.uint8
    top, bottom = patches[0, :, :32], patches[0, :, 32:]
    assert (top[2] == 255).all() and (top[:2] == 0).all()  # RGB order: channel 2 is blue
    assert (bottom[0] == 255).all() and (bottom[1:] == 0).all()
    assert (patches[1, 1] == 255).all() and (patches[1, [0, 2]] == 0).all()
    floats = as_float(patches)
    assert floats.dtype == np.float32 and floats.max() == 1.0 and floats.min() == 0.0
    assert crop_patches(image, np.zeros((0, 4))).shape == (0, 3, 64, 32)


def test_image_buffer_finds_the_nearest_image_and_forgets_old_ones():
    def image(t: int, value: int):
        return rosio.msg("sensor_msgs/msg/Image", header=rosio.header(t, "camera_0"), height=4, width=4,
                         encoding="rgb8", is_bigendian=0, step=12, data=np.full(48, value, np.uint8))

    ms = 1_000_000
    buffer = ImageBuffer(["/camera_0/image_raw"], 50 * ms, 1000 * ms)
    for t in (0, 100, 200):
        buffer.add("/camera_0/image_raw", image(t * ms, t // 100))
    assert buffer.nearest(0, 40 * ms) == 0 and buffer.nearest(0, 60 * ms) == 1 and buffer.nearest(0, 260 * ms) == -1
    assert buffer.ready(140 * ms) and not buffer.ready(160 * ms)
    buffer.seen(1210 * ms)  # a sweep 1.21 s in: the camera is 1 s behind 160 ms + 50 ms, missing there
    assert buffer.ready(159 * ms) and not buffer.ready(161 * ms) and buffer.horizon(300 * ms) == 300 * ms
    assert buffer.horizon(100 * ms) == 210 * ms and buffer.size() == 3
    buffer.ended = True  # the bag is over: every sweep is ready
    assert buffer.ready(10**12)
    patch = buffer.patches(0, 190 * ms, np.array([[2.0, 2.0, 4.0, 4.0]]), 4, 4)
    assert (patch == 2).all()  # the image at 200 ms
    buffer.forget(160 * ms)  # later times are nearest to 100 ms (kept) or 200 ms
    assert list(buffer.stamps[0]) == [100 * ms, 200 * ms]
    with pytest.raises(DataError, match=r"/camera_0/image_raw: image timestamps go backwards .* at t=150000000 ns"):
        buffer.add("/camera_0/image_raw", image(150 * ms, 0))
    with pytest.raises(DataError, match=r"/camera_0/image_raw at t=200000000 ns: image is 4x4, its camera_info says 8x4"):
        buffer.patches(0, 200 * ms, np.array([[2.0, 2.0, 4.0, 4.0]]), 8, 4)


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    """The same 1.5 s CITR clip simulated without and with images."""
    if not CITR.is_dir():
        pytest.skip("needs the CITR data (AGCNN_CITR)")
    from agcnn.sensorsim.simulate import SimConfig, find_sources, simulate_log

    root = tmp_path_factory.mktemp("image_branch")
    source = find_sources(CITR, None, clip="front_interaction_01")[0]
    for name, images in (("plain", False), ("images", True)):
        simulate_log(source, root / name, SimConfig(images=images), seed=3, seconds=1.5, progress=False)
    return {"plain": root / "plain", "images": root / "images"}


def rewrite(source: Path, target: Path, keep=lambda topic, stamp: True, delay=lambda topic: 0) -> Path:
    """A copy of the bag ``source`` without the messages ``keep`` refuses, each logged ``delay(topic)`` ns late."""
    with rosio.BagReader(source) as reader, rosio.BagWriter(target) as writer:
        for topic, time_ns, message in reader.messages(reader.topics):
            if not hasattr(message, "header") or keep(topic, rosio.stamp_ns(message.header)):
                writer.write(topic, time_ns + delay(topic), message)
    return target


@needs_citr
def test_a_camera_that_stops_leaves_memory_bounded_and_its_later_boxes_without_image(logs, tmp_path):
    with rosio.BagReader(logs["images"] / "bag") as reader:
        sweeps = [rosio.stamp_ns(m.header) for _, _, m in reader.messages(["/velodyne_points"])]
    cut = sweeps[5]  # camera_1's images stop after the sixth sweep of 15
    bag = rewrite(logs["images"] / "bag", tmp_path / "cut",
                  keep=lambda topic, stamp: topic != "/camera_1/image_raw" or stamp <= cut)
    config = LabelConfig(classifier="none", surface_offset=0.0, image_wait_ms=150.0)
    full = label_bag(logs["images"] / "bag", config=config, keep_patches=True, progress=False)
    result = label_bag(bag, config=config, keep_patches=True, progress=False)
    assert result.counts["sweeps"] == 15  # labelled to the end
    # a sweep waits until the bag is 50 ms + 150 ms past it: with the sweep that ends the wait, four 10 Hz
    # sweeps held at most (before, camera_1's silence held all nine after the cut until the bag ended)
    assert full.counts["most_sweeps_waiting"] <= 4 and result.counts["most_sweeps_waiting"] <= 4
    assert result.counts["most_images_buffered"] <= 3 * 5
    col = DETECTION_COLUMNS.index
    after = lambda r: r.detections[:, col("sweep_offset_ns")] + r.first_ns > cut + 50_000_000  # noqa: E731
    used = (full.detections[:, col("camera")] == 1) & after(full)
    late = [r for r in result.rejected if r[1] == "camera_1" and r[0] > cut + 50_000_000]
    assert used.sum() > 0 and len(late) >= used.sum()  # each box the full log used is now rejected,
    assert {r[-1] for r in late} == {"no_image"}  # for want of its image
    assert not ((result.detections[:, col("camera")] == 1) & after(result)).any()
    before = result.detections[~after(result)]  # before the cut: the same labels
    assert np.array_equal(before, full.detections[~after(full)], equal_nan=True)


@needs_citr
def test_images_logged_after_their_sweeps_give_the_same_labels(logs, tmp_path):
    """Every image written 120 ms (more than a sweep) after its stamp: the sweeps come first in the bag and wait."""
    bag = rewrite(logs["images"] / "bag", tmp_path / "late", delay=lambda topic: 120_000_000 * topic.endswith("image_raw"))
    config = LabelConfig(classifier="none", surface_offset=0.0)
    full = label_bag(logs["images"] / "bag", config=config, keep_patches=True, progress=False)
    late = label_bag(bag, config=config, keep_patches=True, progress=False)
    assert late.counts["most_sweeps_waiting"] >= 2 and late.counts.get("rejected_no_image", 0) == 0
    assert np.array_equal(late.detections, full.detections, equal_nan=True) and np.array_equal(late.patches, full.patches)


@needs_citr
def test_images_are_jpegs_at_the_lidar_rate_and_change_nothing_else(logs):
    with rosio.BagReader(logs["images"] / "bag") as reader:
        assert reader.topics["/camera_1/image_raw"] == "sensor_msgs/msg/CompressedImage"
        assert reader.count("/camera_1/image_raw") == reader.count("/velodyne_points") == 15
        sweeps = [rosio.stamp_ns(m.header) for _, _, m in reader.messages(["/velodyne_points"])]
        images = [m for _, _, m in reader.messages(["/camera_1/image_raw"])]
        assert [rosio.stamp_ns(m.header) for m in images] == sweeps and {m.format for m in images} == {"jpeg"}
        assert max(len(m.data) for m in images) < 150_000  # small files
    for name in ("detections.csv", "pedestrians.csv"):  # the images draw from their own generator
        assert (logs["images"] / "truth" / name).read_text() == (logs["plain"] / "truth" / name).read_text()


@needs_citr
def test_a_classifier_with_an_image_branch_needs_the_image_topic(logs, tmp_path, capsys):
    weights = tmp_path / "branch.pt"
    save_classifier(ClusterNet(ClassifierConfig(image_branch=True)), GeometricRule(), weights, {"surface_offset": 0.2})
    with pytest.raises(DataError, match=r"topic /camera_0/image_raw .*not in the bag.*branch\.pt has an image branch"):
        label_bag(logs["plain"] / "bag", classifier=weights, progress=False)
    assert main(["label", str(logs["plain"]), "--out", str(tmp_path / "out"), "--weights", str(weights)]) == 2
    assert not (tmp_path / "out").exists()
    capsys.readouterr()
    assert main(["label", "train-classifier", str(logs["plain"]), "--image-branch", "--out", str(tmp_path / "c.pt"),
                 "--held-out", "0"]) == 2
    err = capsys.readouterr().err
    assert f"{logs['plain']}: the image branch needs camera images: " in err and "topic /camera_0/image_raw" in err
    assert not (tmp_path / "c.pt").exists()


@needs_citr
def test_train_classifier_with_the_image_branch_ships_a_model_that_reads_patches(logs, tmp_path):
    weights = tmp_path / "image.pt"
    assert main(["label", "train-classifier", str(logs["images"]), "--image-branch", "--epochs", "2",
                 "--out", str(weights), "--held-out", "0"]) == 0
    model, _, blob = load_classifier(weights)
    assert model.config.image_branch and model.image is not None and blob["training"]["image_branch"]
    saved = weights.read_bytes()
    again = ["label", "train-classifier", str(logs["images"]), "--image-branch", "--epochs", "1", "--out", str(weights),
             "--held-out", "0"]
    assert main(again) == 2 and weights.read_bytes() == saved  # an existing --out needs --force
    assert [p.name for p in tmp_path.iterdir()] == ["image.pt"]  # no temporary file left beside it
    # the patches the labeller cuts line up with its detections, and the model turns them into probabilities
    result = label_bag(logs["images"] / "bag", config=LabelConfig(classifier="none", surface_offset=0.0),
                       keep_voxels=True, keep_patches=True, progress=False)
    assert result.voxels is not None and result.patches is not None
    assert result.patches.shape == (len(result.detections), 3, *PATCH) == (len(result.voxels), 3, 64, 32)
    assert result.patches.std() > 10  # image content, not blank patches
    voxels, patches = result.voxels.float(), torch.from_numpy(as_float(result.patches))
    probability, embeddings = pedestrian_probability(model, voxels, patches)
    assert probability.shape == (len(result.detections),)
    blank, _ = pedestrian_probability(model, voxels, torch.zeros_like(patches))
    swapped, _ = pedestrian_probability(model, voxels, patches.flip(0))  # each cluster with another's patch
    assert np.abs(probability - blank).max() > 1e-3 and np.abs(probability - swapped).max() > 1e-3  # it reads them
    assert embeddings.shape[1] == model.head.in_features == 64
    labelled = label_bag(logs["images"] / "bag", classifier=weights, progress=False)  # the whole pipeline with it
    assert len(labelled.detections) == len(result.detections)
    assert labelled.counts.get("rejected_no_image", 0) == 0


@needs_citr
def test_collect_without_patches_is_cluster_set_and_the_split_holds_out_the_last_logs(logs):
    from agcnn.labelling.experiment import cluster_set
    from agcnn.labelling.image_branch import collect, held_out_split, surface_offset

    clips, config = [logs["images"], logs["images"]], LabelConfig()  # the same clip twice: two logs
    plain, with_patches = collect(clips, config, False, progress=False), collect(clips, config, True, progress=False)
    expected = cluster_set(clips, config, progress=False)
    assert torch.equal(collect(clips[:1], config, False, progress=False).clusters.voxels,
                       cluster_set([logs["plain"]], config, progress=False).voxels)  # images change nothing
    assert plain.patches is None and with_patches.patches is not None
    assert len(with_patches.patches) == len(with_patches.source) == len(expected.label) > 10
    for got in (plain.clusters, with_patches.clusters):
        assert torch.equal(got.voxels, expected.voxels)
        for name in ("shape", "label", "along_error", "logs"):
            np.testing.assert_array_equal(getattr(got, name), getattr(expected, name))
    assert ((plain.source == 0) == (expected.label == 1)).all()
    train, test = held_out_split(expected.logs, 2, 0, 10**6)  # --held-out 0: every cluster trains
    assert len(test) == 0 and sorted(train) == list(range(len(expected.label)))
    train, test = held_out_split(expected.logs, 1, 0, 5)
    assert len(train) == 5 and (expected.logs[train] == 0).all() and (expected.logs[test] == 1).all()
    assert len(test) == (expected.logs == 1).sum()
    rows = np.arange(len(expected.label))
    person = expected.label == 1
    assert surface_offset(expected, rows, "x") == np.median(expected.along_error[person])


def test_empty_cases_are_refused_naming_the_logs(tmp_path, capsys, monkeypatch):
    from agcnn.labelling import experiment
    from agcnn.labelling.experiment import ClusterSet
    from agcnn.labelling.image_branch import first_held_out, surface_offset

    posters = ClusterSet(torch.zeros(3, 1, 2, 2, 2), np.ones((3, 3)), np.zeros(3, np.int64), np.full(3, np.nan),
                         np.zeros(3, np.int64))
    with pytest.raises(ValueError, match=r"log_a, log_b: no pedestrian clusters to fit the surface offset on"):
        surface_offset(posters, np.arange(3), "log_a, log_b")  # was NaN, saved with only a warning
    monkeypatch.setattr(experiment, "cluster_set", lambda logs, config, progress=True: posters)
    with pytest.raises(ValueError, match="no pedestrian clusters to fit the surface offset on"):  # the 3D-only path
        experiment.train_from_logs([tmp_path / "a", tmp_path / "b"], tmp_path / "nan.pt", LabelConfig(), epochs=1,
                                   held_out=0.5, progress=False)
    assert not (tmp_path / "nan.pt").exists()  # before: trained and saved with a NaN surface offset
    monkeypatch.undo()
    logs = [tmp_path / "one", tmp_path / "two"]
    with pytest.raises(ValueError, match=r"holding out 0.2 of 2 logs \(.*one, .*two\) leaves 0 to score"):
        first_held_out(logs, 0.2)  # ceil(2 x 0.8) = 2: nothing would be scored
    assert first_held_out(logs, 0.5) == 1 and first_held_out(logs[:1], 0.0) == 1
    for folder in logs:
        (folder / "bag").mkdir(parents=True)
    assert main(["label", "train-classifier", str(logs[0]), "--out", str(tmp_path / "c.pt")]) == 2
    assert "of 1 logs" in capsys.readouterr().err and not (tmp_path / "c.pt").exists()


def test_figures_are_built_for_every_pedestrian_at_once():
    base = np.array([[0.0, 0.0, 0.0], [5.0, 2.0, 0.0]])
    lateral = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    colours = np.array([[[200, 100, 50], [10, 20, 31], [224, 172, 140]], [[1, 2, 3], [4, 5, 6], [7, 8, 9]]])
    both = figures(base, lateral, np.array([0.5, 0.6]), np.array([1.7, 1.8]), colours)
    assert [len(parts) for parts in both] == [8, 8]
    torso, colour, ellipse = both[0][5]  # by hand: u ±0.36 × 0.5, z 0.46 … 0.82 × 1.7
    np.testing.assert_allclose(torso, [[-0.18, 0, 0.782], [0.18, 0, 0.782], [0.18, 0, 1.394], [-0.18, 0, 1.394]])
    assert colour == (200, 100, 50) and not ellipse
    assert both[0][1][1] == (7, 14, 21)  # the left leg's shaded half: trousers × 0.7
    head, skin, ellipse = both[0][7]
    np.testing.assert_allclose(head, [[0, 0, 1.53], [0.065, 0, 1.53], [0, 0, 1.666]])
    assert skin == (224, 172, 140) and ellipse
    alone = figures(base[1:], lateral[1:], np.array([0.6]), np.array([1.8]), colours[1:])[0]
    for (a, ca, ea), (b, cb, eb) in zip(both[1], alone):
        assert np.array_equal(a, b) and ca == cb and ea == eb  # the second figure as if built alone
    np.testing.assert_allclose(both[1][5][0][0], [5.0, 2.0 - 0.36 * 0.6, 0.46 * 1.8])


def test_renderer_draws_the_poster_frame_and_the_pedestrian_inside_their_boxes():
    """Camera_1 looks along +x from the vehicle at the origin: a pedestrian 6 m ahead on the left, a poster
    facing the car on the right; exact (no jitter) detector boxes of both from the same rig."""
    positions = np.array([[6.0, 1.0]])
    posters = Boards(xy=np.array([[6.0, -1.5]]), yaw=np.array([np.pi]), width=np.array([1.0]), z0=np.array([0.3]),
                     z1=np.array([2.3]), kind=np.array([POSTER]), index=np.array([0]))
    walls = Boards(np.zeros((0, 2)), *(np.zeros(0) for _ in range(4)), np.full(0, WALL), np.zeros(0, int))
    scene = Scene(ped_ids=np.array([1]), radius=np.array([0.25]), height=np.array([1.7]), poles=np.zeros((0, 2)),
                  posters=posters, walls=walls, config=WorldConfig())
    camera = CameraConfig()
    rig = Rig(camera, DetectorConfig(p_max=1.0, clutter_rate=0.0, jitter_px=0.0, jitter_rel=0.0, size_jitter=0.0))
    found = rig.detect(scene, positions, 0.0, 0.0, 0.0, *scene.objects(positions), np.random.default_rng(0))[1]
    renderer = Renderer(camera, scene, np.random.default_rng(0))
    shirt, print_shirt = (250, 10, 10), (10, 250, 10)
    renderer.people[0, 0], renderer.prints[0, 0] = shirt, print_shirt
    image = renderer.render(1, 0.0, 0.0, 0.0, positions)

    def box_of(colour) -> np.ndarray:
        rows, cols = np.nonzero((image == colour).all(-1))
        assert len(rows) > 50, colour
        return np.array([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1])

    def corners(source: int) -> np.ndarray:
        cx, cy, w, h = found.boxes[found.source == source][0]
        return np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])

    person, poster = corners(PERSON), corners(POSTER)  # the poster's box is its printed figure (0.5 m x 1.6 m)
    torso, printed, frame, paper = box_of(shirt), box_of(print_shirt), box_of(FRAME), box_of(PAPER)
    inside = lambda inner, outer: (inner[:2] >= outer[:2] - 1).all() and (inner[2:] <= outer[2:] + 1).all()  # noqa: E731
    assert inside(torso, person) and inside(printed, poster)
    assert (torso[2] - torso[0]) > 0.3 * (person[2] - person[0])  # the torso's lit side: 0.44 of the width
    assert inside(poster, paper) and inside(paper, frame)  # the print on paper inside a frame around it
    assert not inside(frame, paper)  # the frame shows around the paper
    assert person[2] < printed[0] or printed[2] < person[0]  # left and right of the image centre, apart
    background = renderer.backgrounds[1]
    assert (image[:, : int(person[0]) - 2] == background[:, : int(person[0]) - 2]).all()  # nothing left of them


@needs_citr
def test_evaluate_image_branch_on_a_tiny_input_writes_everything_or_nothing(logs, tmp_path, capsys):
    import json

    from agcnn.labelling.image_branch import BEGIN, END, format_section

    root = tmp_path / "data"
    for part in ("train", "test"):  # the same clip trains and scores: a smoke run of the command
        (root / part).mkdir(parents=True)
        (root / part / "clip").symlink_to(logs["images"])
    readme, out, path = tmp_path / "README.md", tmp_path / "runs", tmp_path / "results.json"
    readme.write_text(f"a\n{BEGIN}\n{END}\nb\n")
    command = ["label", "evaluate-image-branch", str(root), "--out", str(out), "--epochs", "1", "--json", str(path),
               "--readme", str(readme)]
    assert main(command) == 0
    results = json.loads(path.read_text())
    assert results["train_logs"] == results["test_logs"] == ["clip"] and results["epochs"] == 1
    for name in ("3d", "3d+2d"):
        model, _, blob = load_classifier(out / f"classifier-{name}.pt")
        assert (model.image is not None) == (name == "3d+2d") and blob["training"]["test"] == results[name]
        assert results[name]["person_count"] == results["train_clusters"]["person_count"] > 0
        assert 0 <= results[name]["pedestrians_kept"] <= 1
    assert readme.read_text() == f"a\n{BEGIN}\n{format_section(results)}\n{END}\nb\n"
    written = {p: p.read_bytes() for p in [path, *out.iterdir()]}
    assert main(command) == 2 and "exists; pass --force" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in [path, *out.iterdir()]} == written  # refused: nothing touched
    assert main([*command, "--force"]) == 0 and json.loads(path.read_text()) == results  # seeded: the same numbers
    assert sorted(p.name for p in out.iterdir()) == ["classifier-3d+2d.pt", "classifier-3d.pt"]


def test_the_readme_block_is_filled_from_the_results(tmp_path):
    from agcnn.labelling.image_branch import BEGIN, END, write_section

    readme = tmp_path / "README.md"
    readme.write_text(f"before\n{BEGIN}\nold numbers\n{END}\nafter\n")
    model = {"person_count": 200, "poster_count": 50, "clutter_count": 4, "pedestrians_kept": 0.995,
             "posters_rejected": 0.98, "clutter_rejected": 1.0}
    results = {"train_logs": ["a", "b"], "test_logs": ["c"], "train_clusters": {"person_count": 70, "poster_count": 30,
               "clutter_count": 0}, "epochs": 3, "seed": 1, "3d": model, "3d+2d": {**model, "posters_rejected": 1.0}}
    write_section(readme, results)
    text = readme.read_text()
    assert text.startswith("before\n") and text.endswith("after\n") and "old numbers" not in text
    assert "2 train logs (100 clusters), 1 held-out test logs (200 pedestrian, 50 poster, 4 clutter boxes)" in text
    assert "| 3D CNN (occupancy grid only) | 98.0 % | 100.0 % | 99.5 % |" in text
    assert "| 3D CNN + 2D CNN on the image patch | 100.0 % | 100.0 % | 99.5 % |" in text
    del results["3d"]["pedestrians_kept"]  # test logs without pedestrians: a dash, not a KeyError
    write_section(readme, results)
    assert "| 3D CNN (occupancy grid only) | 98.0 % | 100.0 % | – |" in readme.read_text()
    (tmp_path / "other.md").write_text("no block here\n")
    with pytest.raises(ValueError, match=r"other\.md: no <!-- BEGIN labelling-image-branch -->"):
        write_section(tmp_path / "other.md", results)


@needs_citr
def test_with_the_detector_each_patch_is_cut_from_the_image_it_ran_on(logs, tmp_path):
    """The plain log with its detections replaced by one PNG per sweep and camera: black, the best box drawn
    white; a graph that boxes bright pixels finds it, and the labeller's patch of it is white."""
    import cv2
    from test_detector import rectangle_model

    from agcnn.labelling.detector import OnnxDetector

    bag = tmp_path / "bag"
    with rosio.BagReader(logs["plain"] / "bag") as reader, rosio.BagWriter(bag) as writer:
        sweeps = {rosio.stamp_ns(m.header) for _, _, m in reader.messages(["/velodyne_points"])}
        for topic, time_ns, message in reader.messages(reader.topics):
            if not topic.endswith("/detections"):
                writer.write(topic, time_ns, message)
            elif rosio.stamp_ns(message.header) in sweeps:
                boxes, scores, _ = rosio.read_detections(message)
                picture = np.zeros((1208, 1928, 3), np.uint8)
                if len(boxes):
                    cx, cy, w, h = boxes[np.argmax(scores)]
                    picture[max(0, round(cy - h / 2)):round(cy + h / 2), max(0, round(cx - w / 2)):round(cx + w / 2)] = 255
                writer.write(topic.replace("/detections", "/image_raw"), time_ns, rosio.msg(
                    "sensor_msgs/msg/CompressedImage", header=message.header, format="png",
                    data=cv2.imencode(".png", picture)[1].reshape(-1)))
    detector = OnnxDetector(rectangle_model(tmp_path / "rect.onnx"))
    result = label_bag(bag, config=LabelConfig(classifier="none", surface_offset=0.0), keep_patches=True,
                       detector=detector, progress=False)
    assert result.patches is not None and len(result.patches) == len(result.detections) >= 5
    assert result.patches.mean(axis=(1, 2, 3)).min() > 200  # every patch is the white box of its own image
