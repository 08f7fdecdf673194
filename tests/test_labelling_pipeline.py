"""End to end on a simulated clip: simulate-log → label → train, the outputs, and bad input."""

import csv
import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from agcnn.cli import main
from agcnn.data import DataError
from agcnn.labelling import rosio
from agcnn.labelling.pipeline import LabelConfig, label_bag, loss_warnings

CITR = Path(os.environ.get("AGCNN_CITR", "/work/shared/datasets/citr"))
pytestmark = pytest.mark.skipif(not CITR.is_dir(), reason="needs the CITR data (AGCNN_CITR)")


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    from agcnn.sensorsim.lidar import LidarConfig
    from agcnn.sensorsim.simulate import SimConfig, find_sources, simulate_log

    path = tmp_path_factory.mktemp("sim") / "clip"
    source = find_sources(CITR, None, clip="front_interaction_01")[0]
    simulate_log(source, path, SimConfig(lidar=LidarConfig(nan_fraction=0.01)), seed=7, seconds=3.0, progress=False)
    return path


def digest(folder: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(folder.rglob("*")):
        if f.is_file():
            h.update(f.name.encode() + f.read_bytes())
    return h.hexdigest()


def test_label_writes_dataset_tracks_rejections_and_a_marker_bag_then_trains(log, tmp_path, capsys):
    before = digest(log)
    out = tmp_path / "labels"
    assert main(["label", str(log), "--out", str(out)]) == 0
    warned = capsys.readouterr().err
    assert digest(log) == before  # the input is never touched
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"]["nan_points"] > 0  # NaN returns are counted, not fatal
    assert summary["counts"]["tracks"] >= 1
    # detections.csv joins the label files: each detection a kept track took names that track's id and frame
    labelled = np.concatenate([np.loadtxt(out / "labels" / phase / "clip.txt", ndmin=2) for phase in
                               ("train", "val", "test") if (out / "labels" / phase / "clip.txt").is_file()])
    with open(out / "detections.csv", newline="") as handle:
        detections = list(csv.DictReader(handle))
    taken = {(int(float(d["frame"])), int(float(d["track_id"]))) for d in detections if float(d["track_id"]) > 0}
    rows = {(int(f), int(i)) for f, i in labelled[:, :2]}
    last_labelled = {int(i): int(labelled[labelled[:, 1] == i, 0].max()) for i in np.unique(labelled[:, 1])}
    # a track that crosses a cut between phases keeps only its rows in the phase where it starts
    assert taken and all(pair in rows or pair[0] > last_labelled[pair[1]] for pair in taken)
    with open(out / "tracks.csv", newline="") as handle:
        assert {i for _, i in taken} <= {int(float(row["track_id"])) for row in csv.DictReader(handle)}
    train = np.loadtxt(out / "labels" / "train" / "clip.txt", ndmin=2)
    assert train.shape[1] == 4 and np.isfinite(train).all()
    slow = np.loadtxt(out / "labels-2.5hz" / "train" / "clip.txt", ndmin=2)
    assert (slow[:, 0] % 4 == 0).all() and len(slow) < len(train)
    reasons = {line.rsplit(",", 1)[1].strip() for line in (out / "rejected.csv").read_text().splitlines()[1:]}
    assert reasons <= {"low_score", "duplicate", "classifier", "no_cluster", "no_cluster_at_box", "no_lidar_points",
                       "outside_image", "bad_box_size", "not_person"}
    # the labels train the on-vehicle model (agcnn's training loop, 1 epoch)
    from agcnn.model import ModelConfig
    from agcnn.train import TrainConfig, train

    # the walks of the 3 s clip start in its training part, where they stay (a track the tracker begins later can
    # start in another part): the label run said which parts got none, and the 1-epoch smoke training validates
    # on a copy of the training part
    empty = [phase for phase, count in summary["phase_rows"].items() if not count]
    assert summary["phase_rows"]["train"] > 0 and "val" in empty
    assert f"no walk starts in the {' or '.join(empty)} part of this log" in warned
    smoke = tmp_path / "smoke"  # a copy: the label output's manifest would refuse the next --force for an added file
    shutil.copytree(out / "labels", smoke / "labels")
    (smoke / "labels" / "val").mkdir(exist_ok=True)
    shutil.copy(smoke / "labels" / "train" / "clip.txt", smoke / "labels" / "val" / "clip.txt")
    config = TrainConfig(split="labels", model=ModelConfig(obs_len=2, pred_len=3, velocity_prior=False), epochs=1,
                         min_peds=1)
    model = train(config, smoke, tmp_path / "run", progress=False)
    # tracks and that model's forecasts as MarkerArray in a copy of the bag
    assert main(["label", str(log), "--out", str(out), "--force", "--bag", "--forecast-model", str(model)]) == 0
    assert digest(log) == before
    with rosio.BagReader(out / "bag") as reader:
        assert reader.topics["/agcnn/tracks"] == "visualization_msgs/msg/MarkerArray"
        arrays = [m for _, _, m in reader.messages(["/agcnn/tracks"])]
        assert reader.count("/velodyne_points") == 30
    assert {m.ns for a in arrays for m in a.markers} == {"tracks", "history", "forecast"}
    assert {m.header.frame_id for a in arrays for m in a.markers} == {"map"}  # the odometry's frame (below: odom)
    assert main(["label", str(log), "--out", str(out)]) == 2  # exists: refused without --force


def rewrite(log: Path, target: Path, edit) -> Path:
    """A copy of the log's bag with each (topic, time, message) passed through ``edit``: a message, None (dropped)
    or a list of (topic, time, message) written in its place."""
    with rosio.BagReader(log / "bag") as reader, rosio.BagWriter(target) as writer:
        for topic, time_ns, message in reader.messages(reader.topics):
            edited = edit(topic, time_ns, message)
            for written in edited if isinstance(edited, list) else [] if edited is None else [(topic, time_ns, edited)]:
                writer.write(*written)
    return target


def fails(bag: Path, tmp_path: Path, *patterns: str) -> None:
    out = tmp_path / "out"
    with pytest.raises(DataError) as error:
        label_bag(bag, progress=False)
    for pattern in patterns:
        assert pattern in str(error.value)
    assert main(["label", str(bag), "--out", str(out)]) == 2
    assert not out.exists() and not list(tmp_path.glob(".out*"))  # nothing half-written


def test_missing_topic_names_it(log, tmp_path):
    bag = rewrite(log, tmp_path / "bag", lambda topic, t, m: None if topic == "/odom" else m)
    fails(bag, tmp_path, "/odom")


def test_camera_without_calibration_names_topic_and_time(log, tmp_path):
    def edit(topic, t, m):
        if topic == "/camera_1/camera_info":
            m.k = np.zeros(9)
        return m

    fails(rewrite(log, tmp_path / "bag", edit), tmp_path, "/camera_1/camera_info", "not calibrated")

    def nan(topic, t, m):  # before: "differs from the log's first camera_info", NaN being unequal to itself
        if topic == "/camera_1/camera_info":
            m.k = np.full(9, np.nan)
        return m

    fails(rewrite(log, tmp_path / "nan", nan), tmp_path, "/camera_1/camera_info", "not calibrated")


def test_a_binned_or_cropped_camera_is_refused_not_projected_with_the_full_k(log, tmp_path):
    def binned(topic, t, m):  # before: every box missed its lidar points, and nothing said why
        if topic == "/camera_1/camera_info":
            m.binning_x = m.binning_y = 2
        return m

    fails(rewrite(log, tmp_path / "binned", binned), tmp_path, "/camera_1/camera_info", "binning 2x2",
          "not in the pixels of its k")

    def cropped(topic, t, m):
        if topic == "/camera_1/camera_info":
            m.roi.x_offset, m.roi.width, m.roi.height = 100, 640, 480
        return m

    fails(rewrite(log, tmp_path / "cropped", cropped), tmp_path, "region of interest (100, 0, 640x480)")


def test_lidar_time_going_backwards_names_topic_and_time(log, tmp_path):
    state = {"count": 0}

    def edit(topic, t, m):
        if topic == "/velodyne_points":
            state["count"] += 1
            if state["count"] == 10:
                m.header.stamp.sec -= 5
        return m

    fails(rewrite(log, tmp_path / "bag", edit), tmp_path, "/velodyne_points", "backwards")


def test_wrong_message_type_on_a_needed_topic(log, tmp_path):
    with rosio.BagReader(log / "bag") as reader, rosio.BagWriter(tmp_path / "bag") as writer:
        for topic, time_ns, message in reader.messages(reader.topics):
            writer.write("/odom" if topic == "/tf_static" else ("/other" if topic == "/odom" else topic), time_ns,
                         message)
    fails(tmp_path / "bag", tmp_path, "/odom", "tf2_msgs/msg/TFMessage")


def test_detection_outside_the_image_is_a_counted_skip(log, tmp_path):
    def edit(topic, t, m):
        if topic == "/camera_1/detections":
            m.detections = [*m.detections,
                            rosio.detections(t, "camera_1", np.array([[-40.0, 600.0, 20.0, 60.0]]), [0.9]).detections[0]]
        return m

    result = label_bag(rewrite(log, tmp_path / "bag", edit), config=LabelConfig(), progress=False)
    assert result.counts["rejected_outside_image"] == 30  # one per sweep (the nearest camera frame)


def test_a_nan_detection_or_pose_is_rejected_not_fatal(log, tmp_path):
    """A broken detector output or one lost odometry pose costs that detection or pose, not the whole log."""
    broken = tmp_path / "broken"
    broken.mkdir()
    changed = {"x": 0, "score": 0, "odom": 0}
    with rosio.BagReader(log / "bag") as reader, rosio.BagWriter(broken / "bag") as writer:
        start = min(t for _, t, _ in reader.messages(["/velodyne_points"]))
        for topic, t, message in reader.messages(list(reader.topics)):
            if topic.endswith("/detections") and message.detections and changed["x"] < 2:
                changed["x"] += 1
                message.detections[0].bbox.center.position.x = float("nan")
            elif topic.endswith("/detections") and message.detections and changed["score"] < 1:
                changed["score"] += 1
                message.detections[0].results[0].hypothesis.score = float("inf")
            elif topic == "/odom" and changed["odom"] < 1 and t > start + 3e8:  # poses on either side remain
                changed["odom"] += 1
                message.pose.pose.position.x = float("nan")
            elif topic == "/odom" and changed["odom"] == 1 and t > start + 6e8:  # a zero quaternion: no rotation
                changed["odom"] += 1
                orientation = message.pose.pose.orientation
                orientation.x = orientation.y = orientation.z = orientation.w = 0.0
            writer.write(topic, t, message)
    assert changed == {"x": 2, "score": 1, "odom": 2}
    out = tmp_path / "labels"
    assert main(["label", str(broken), "--out", str(out)]) == 0  # before: "Found zero norm quaternions", the log lost
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"]["rejected_non_finite"] == 3 and summary["counts"]["odometry_dropped"] == 2
    assert summary["counts"]["sweeps_without_pose"] == 0  # poses 1/30 s apart: one lost leaves 1/15 s
    assert summary["counts"]["tracks"] >= 1


def test_sweeps_without_measured_poses_on_both_sides_are_counted_not_invented(log, tmp_path):
    """Odometry that starts 0.15 s late and a 1 s hole in it: those sweeps get no pose held or interpolated across
    the hole (before: counted as covered, labels 0.35 m off); the rest label as before, in the odometry's frame."""
    with rosio.BagReader(log / "bag") as reader:
        start = min(t for _, t, _ in reader.messages(["/velodyne_points"]))

    def edit(topic, t, m):
        if topic == "/odom":
            if t - start < 150_000_000 or 1_000_000_000 <= t - start < 2_000_000_000:
                return None
            m.header.frame_id = "odom"
        return m

    bag = rewrite(log, tmp_path / "bag", edit)
    result = label_bag(bag, config=LabelConfig(), progress=False)
    # sweeps every 0.1 s, poses every 1/30 s: the sweeps at 0 and 0.1 s have no pose before them, those at
    # 1.0 ... 1.9 s none within 0.1 s after (or before) them
    assert result.counts["sweeps_without_pose"] == 2 + 10
    assert result.world_frame == "odom"
    out = tmp_path / "labels"
    assert main(["label", str(bag), "--out", str(out), "--bag"]) == 0
    with rosio.BagReader(out / "bag") as reader:
        assert {m.header.frame_id for _, _, a in reader.messages(["/agcnn/tracks"]) for m in a.markers} == {"odom"}


def test_label_dot_names_the_files_after_the_folder(log, tmp_path, monkeypatch):
    monkeypatch.chdir(log)
    assert main(["label", ".", "--out", str(tmp_path / "out")]) == 0  # before: labels/train/.txt, "log": ""
    assert (tmp_path / "out" / "labels" / "train" / "clip.txt").is_file()


def test_a_loop_in_the_static_transforms_names_it(log, tmp_path):
    def edit(topic, t, m):
        if topic == "/tf_static":  # velodyne → rack → velodyne: before, the chain walked forever
            lidar = next(x for x in m.transforms if x.child_frame_id == "velodyne")
            lidar.header.frame_id = "rack"
            m.transforms.append(rosio.tf_message(t, [("velodyne", "rack", np.eye(4))]).transforms[0])
        return m

    fails(rewrite(log, tmp_path / "bag", edit), tmp_path, "/tf_static (lidar)", "loop velodyne → rack → velodyne")


def test_a_non_finite_static_transform_names_topic_and_frames(log, tmp_path):
    def edit(topic, t, m):
        if topic == "/tf_static":
            next(x for x in m.transforms if x.child_frame_id == "velodyne").transform.translation.x = float("inf")
        return m

    fails(rewrite(log, tmp_path / "bag", edit), tmp_path, "/tf_static at t=", "velodyne → base_link", "not finite")


def test_odometry_or_lidar_switching_frames_mid_log_is_refused(log, tmp_path):
    with rosio.BagReader(log / "bag") as reader:
        start = min(t for _, t, _ in reader.messages(["/velodyne_points"]))

    def relocalised(topic, t, m):  # a second world frame half-way: poses in two frames would be mixed
        if topic == "/odom" and t > start + 1_500_000_000:
            m.header.frame_id = "gps"
        return m

    fails(rewrite(log, tmp_path / "odom.bag", relocalised), tmp_path, "/odom at t=", "'base_link' in 'gps'",
          "one log needs one pair of frames")
    sweeps = {"count": 0}

    def other_lidar(topic, t, m):  # whose extrinsics the log does not hold
        if topic == "/velodyne_points":
            sweeps["count"] += 1
            if sweeps["count"] == 10:
                m.header.frame_id = "velodyne_rear"
        return m

    fails(rewrite(log, tmp_path / "lidar.bag", other_lidar), tmp_path, "/velodyne_points at t=",
          "'velodyne_rear'", "first sweep is in 'velodyne'")


def test_a_stamp_from_an_unset_clock_is_refused_not_a_year_long_log(log, tmp_path):
    state = {"odom": 0, "sweeps": 0}

    def unset_odometry(topic, t, m):
        if topic == "/odom" and state["odom"] == 0:  # the first pose, stamped before the node's clock was set
            state["odom"] += 1
            m.header.stamp.sec, m.header.stamp.nanosec = 0, 0
        return m

    fails(rewrite(log, tmp_path / "odom.bag", unset_odometry), tmp_path, "/odom: timestamps jump", "after t=0 ns")

    def late_sweep(topic, t, m):
        if topic == "/velodyne_points":
            state["sweeps"] += 1
            if state["sweeps"] == 30:  # the last sweep, an hour late
                m.header.stamp.sec += 3600
        return m

    fails(rewrite(log, tmp_path / "lidar.bag", late_sweep), tmp_path, "/velodyne_points: timestamps jump by 3600")


def test_labels_at_a_rate_the_lidar_does_not_reach_every_frame_are_refused(log, tmp_path):
    with pytest.raises(DataError, match=r"/velodyne_points: the sweeps come every 100 ms \(10 Hz.*labels are made at 5 Hz"):
        label_bag(log / "bag", config=LabelConfig(rate_hz=5.0), progress=False)


def test_a_calibration_changing_mid_log_or_swapped_detection_topics_are_refused(log, tmp_path):
    with rosio.BagReader(log / "bag") as reader:
        start = min(t for _, t, _ in reader.messages(["/velodyne_points"]))

    def recalibrated(topic, t, m):  # before: every box projected with the first calibration, labels 2 m off
        if topic == "/camera_1/camera_info":
            later = rosio.camera_info(rosio.stamp_ns(m.header), m.header.frame_id, np.asarray(m.k).reshape(3, 3) / 2,
                                      np.asarray(m.d), m.width // 2, m.height // 2)
            later.k[8] = 1.0
            return [(topic, t, m), (topic, start + 1_500_000_000, later)]
        return m

    fails(rewrite(log, tmp_path / "info.bag", recalibrated), tmp_path, "/camera_1/camera_info at t=",
          "differs from the log's first camera_info")
    other = {"/camera_0/detections": "/camera_1/detections", "/camera_1/detections": "/camera_0/detections"}
    swapped = rewrite(log, tmp_path / "swapped.bag", lambda topic, t, m: [(other.get(topic, topic), t, m)])
    fails(swapped, tmp_path, "/camera_0/detections at t=", "detections in frame 'camera_1', but camera camera_0's "
          "camera_info is in 'camera_0'")


def test_odometry_on_another_clock_is_refused_and_sparse_odometry_is_not_interpolated(log, tmp_path):
    def later_clock(topic, t, m):
        if topic == "/odom":
            m.header.stamp.sec += 3600
        return m

    fails(rewrite(log, tmp_path / "clock.bag", later_clock), tmp_path, "/velodyne_points: none of its 30 sweeps",
          "has a measured pose on /odom", "90 poses")
    with rosio.BagReader(log / "bag") as reader:
        start = min(t for _, t, _ in reader.messages(["/velodyne_points"]))
    # poses 1.5 s apart (0.67 Hz): before, every sweep between them was interpolated (labels up to 0.3 m off)
    sparse = rewrite(log, tmp_path / "sparse.bag", lambda topic, t, m: m if topic != "/odom" or (
        rosio.stamp_ns(m.header) - start) % 1_500_000_000 == 0 else None)
    result = label_bag(sparse, config=LabelConfig(), progress=False)
    assert result.counts["sweeps"] == 2 and result.counts["sweeps_without_pose"] == 28  # at 0 and 1.5 s only
    assert loss_warnings(result.counts, 3)[0].startswith("28 of 30 sweeps have no measured pose")


def test_a_lidar_doubling_its_rate_mid_log_is_refused(log, tmp_path):
    state = {"sweeps": 0}

    def doubled(topic, t, m):  # after the 21 sweeps whose rate is checked first
        if topic != "/velodyne_points":
            return m
        state["sweeps"] += 1
        if state["sweeps"] <= 21:
            return m
        copy = rosio.pointcloud2(rosio.stamp_ns(m.header) + 50_000_000, m.header.frame_id, rosio.read_pointcloud2(m))
        return [(topic, t, m), (topic, t + 50_000_000, copy)]

    fails(rewrite(log, tmp_path / "bag", doubled), tmp_path, "8 of 39 sweeps fall in the frame of the sweep before",
          "from t=", "faster than the label rate 10 Hz")


def test_boxes_before_suppression_or_larger_than_the_image(log, tmp_path):
    def unsuppressed(topic, t, m):
        if topic == "/camera_0/detections" and m.detections:
            m.detections = m.detections * 1001
        return m

    fails(rewrite(log, tmp_path / "many.bag", unsuppressed), tmp_path, "/camera_0/detections at t=",
          "detections in one frame, more than 1000")
    changed = {"boxes": 0}

    def huge(topic, t, m):  # before: such a box took the largest cluster in view and made a track of it
        if topic == "/camera_0/detections" and m.detections:
            changed["boxes"] += 1
            m.detections[0].bbox.size_x = 1e9
        return m

    result = label_bag(rewrite(log, tmp_path / "huge.bag", huge), config=LabelConfig(), progress=False)
    assert result.counts["rejected_bad_box_size"] == 30 < changed["boxes"]  # one per sweep: its nearest frame


def test_loss_warnings_name_what_lost_the_data():
    counts = {"sweeps": 30, "sweeps_without_pose": 0, "camera_frames_missing": 0, "points": 1000, "nan_points": 10,
              "detections_used": 50, "rejected": 5, "rejected_low_score": 5}
    assert loss_warnings(counts, 3) == []
    assert loss_warnings({**counts, "sweeps_without_pose": 4}, 3) == [
        "4 of 34 sweeps have no measured pose (sweeps_without_pose): check the odometry's rate and stamps against "
        "the lidar's"]
    assert "46 of 90 camera frames" in loss_warnings({**counts, "camera_frames_missing": 46}, 3)[0]
    assert loss_warnings({**counts, "camera_frames_missing": 45}, 3) == []
    unused = {**counts, "detections_used": 0, "rejected": 9, "rejected_no_lidar_points": 6, "rejected_low_score": 3}
    assert loss_warnings(unused, 3) == ["no detection was used: 6 of 9 were rejected as no_lidar_points "
                                        "(rejected.csv): are the boxes in pixels of the camera_info's image?"]
    assert loss_warnings({**unused, "nan_points": 1000}, 3) == [  # no point at all: the boxes are not the cause
        "the 30 sweeps with a pose hold no finite point (1000 NaN returns): check the lidar topic and its "
        "PointCloud2 fields"]


def test_both_label_rates_put_a_walk_in_the_phase_where_it_starts(tmp_path):
    from agcnn.labelling.output import write_dataset

    # frames 0-59: train is frames 0-35. A walk over 35-59 starts in train; its first 2.5 Hz row (frame 36) is in
    # val, which had put the 2.5 Hz walk in val while the 10 Hz one is in train
    walk = np.array([[f, 1, 0.1 * f, 0.0] for f in range(35, 60)])
    other = np.array([[f, 2, 0.1 * f, 1.0] for f in range(40, 60)])  # starts in val at both rates
    write_dataset(tmp_path, "labels", "log", np.vstack([walk, other]), frames=60)
    def ids(folder):
        path = tmp_path / folder / "log.txt"
        return set(np.loadtxt(path, ndmin=2)[:, 1].tolist()) if path.exists() else set()
    for name in ("labels", "labels-2.5hz"):
        assert 1.0 not in ids(f"{name}/val") and 1.0 not in ids(f"{name}/test")  # only where it starts
        assert 2.0 in ids(f"{name}/val") and 2.0 not in ids(f"{name}/train")
    assert ids("labels/train") == {1.0}


def test_the_vehicles_altitude_under_pitch_does_not_move_the_lidar_search(log, tmp_path):
    from scipy.spatial.transform import Rotation

    pitch = Rotation.from_euler("y", 2.0, degrees=True)

    def pitched(height):
        def edit(topic, t, m):
            if topic == "/odom":
                p = m.pose.pose
                q = Rotation.from_quat([p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]) * pitch
                p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = map(float, q.as_quat())
                p.position.z += height
            return m
        return label_bag(rewrite(log, tmp_path / f"z{height}.bag", edit), progress=False)

    ground, high = pitched(0.0), pitched(300.0)  # a GNSS altitude: before, the search circle moved by z sin(pitch)
    assert ground.counts["lidar_only_clusters"] > 0
    assert high.counts == ground.counts
    assert np.abs(high.rows - ground.rows).max() < 1e-6
    # the --bag markers stand at the vehicle's height (before: at 0, 300 m below it in RViz)
    from agcnn.labelling.output import track_markers

    assert high.ground_height == pytest.approx(ground.ground_height + 300.0)
    _, markers = track_markers(high.rows, high.first_ns, 10.0, high.world_frame, ground=high.ground_height)[0]
    cylinder = next(m for m in markers.markers if m.ns == "tracks")
    assert cylinder.pose.position.z == pytest.approx(high.ground_height + 0.9)
