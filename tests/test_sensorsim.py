"""The log simulator: ray casting against hand-placed objects, occlusion, the fisheye model, the detector,
and a short `agcnn simulate-log` run on a real CITR clip read back from its bag."""

import csv
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from agcnn.cli import main
from agcnn.labelling import rosio
from agcnn.sensorsim.cameras import CameraConfig, DetectorConfig, Rig, project
from agcnn.sensorsim.lidar import LidarConfig, cylinder_pairs, ray_directions, sensor_pose, sweep
from agcnn.sensorsim.raycast import GROUND, NONE, PERSON, POLE, POSTER, WALL, Boards, Cylinders, cast
from agcnn.sensorsim.scene import Scene, WorldConfig
from agcnn.sensorsim.simulate import find_sources, load_clips, select

CITR = Path(os.environ.get("AGCNN_CITR", "/work/shared/datasets/citr"))


def _cylinders(xy, radius, height, kind=PERSON):
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = len(xy)
    return Cylinders(xy=xy, radius=np.full(n, radius), z0=np.zeros(n), z1=np.broadcast_to(np.asarray(height, float), n),
                     kind=np.full(n, kind), index=np.arange(n))


def _boards(xy=(), yaw=(), width=1.0, z0=0.0, z1=2.0, kind=POSTER):
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = len(xy)
    return Boards(xy=xy, yaw=np.asarray(yaw, float), width=np.full(n, width), z0=np.full(n, z0), z1=np.full(n, z1),
                  kind=np.full(n, kind), index=np.arange(n))


def test_cast_hand_placed_objects():
    """Known hit ranges: cylinder side and cap, board, ground, a board edge missed, the sky."""
    cylinders = _cylinders([[5.0, 0.0]], 0.5, 1.8)
    boards = _boards([[-3.0, 0.0]], [0.0], width=2.0)
    s = np.sqrt(0.5)
    origins = np.array([[0, 0, 1.0], [0, 0, 1.0], [0, 0, 1.0], [5, 0, 3.0], [0, 0, 1.0], [0, 0, 1.0]])
    directions = np.array([[1, 0, 0], [-1, 0, 0], [0, s, -s], [0, 0, -1], [-3, 1.2, 0] / np.hypot(3, 1.2), [0, 0, 1]])
    hits = cast(origins, directions, cylinders, boards)
    np.testing.assert_allclose(hits.t[:4], [4.5, 3.0, np.sqrt(2.0), 1.2])
    assert hits.kind.tolist() == [PERSON, POSTER, GROUND, PERSON, NONE, NONE]
    assert np.isinf(hits.t[4:]).all() and hits.index[4:].tolist() == [-1, -1]
    # the same rays with a 4 m range: the person at 4.5 m is out of range, the board at 3 m is not
    short = cast(origins, directions, cylinders, boards, max_range=4.0)
    assert short.kind.tolist()[:2] == [NONE, POSTER]


def test_cast_oblique_cylinder_hit():
    """A ray offset by 0.3 from the centre line of a radius-0.5 cylinder enters at x = 5 − 0.4."""
    hits = cast(np.array([0.0, 0.3, 1.0]), np.array([[1.0, 0.0, 0.0]]), _cylinders([[5.0, 0.0]], 0.5, 1.8),
                _boards())
    np.testing.assert_allclose(hits.t, [4.6])


def _walls_only() -> Boards:
    return _boards([[0.0, 30.0]], [-np.pi / 2], width=200.0, z1=2.5, kind=WALL)


def test_lidar_occlusion_from_geometry():
    """A shorter person straight behind another gets no lidar points; alone, it gets many on its surface."""
    config = LidarConfig(range_noise=0.0)
    directions = ray_directions(config)
    assert directions.shape == (1800 * 16, 3)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0)
    rng = np.random.default_rng(0)
    both = sweep(config, directions, 0.0, 0.0, 0.0, _cylinders([[5.0, 0.0], [9.0, 0.0]], 0.25, [1.85, 1.6]), _walls_only(), rng)
    person = both.kind == PERSON
    assert (both.index[person] == 0).sum() > 20 and (both.index[person] == 1).sum() == 0
    alone = sweep(config, directions, 0.0, 0.0, 0.0, _cylinders([[9.0, 0.0]], 0.25, 1.8), _walls_only(), rng)
    hit = alone.points[alone.kind == PERSON]
    assert len(hit) > 10
    # velodyne frame: 1.9 m above the ground; every point on the cylinder's surface (radius 0.25 about x = 9)
    np.testing.assert_allclose(np.hypot(hit[:, 0] - 9.0, hit[:, 1]), 0.25, atol=1e-4)
    assert ((hit[:, 2] + 1.9 >= 0) & (hit[:, 2] + 1.9 <= 1.8 + 1e-4)).all()
    ground = alone.points[alone.kind == GROUND]
    np.testing.assert_allclose(ground[:, 2], -1.9, atol=1e-4)


def test_lidar_nan_returns():
    config = LidarConfig(nan_fraction=0.1)
    out = sweep(config, ray_directions(config), 0.0, 0.0, 0.0, _cylinders([[5.0, 0.0]], 0.25, 1.8, POLE),
                _walls_only(), np.random.default_rng(0))
    lost = np.isnan(out.points[:, 0])
    assert 0.05 < lost.mean() < 0.15 and (out.kind[lost] == NONE).all()
    assert not rosio.pointcloud2(0, "velodyne", out.points).is_dense


def test_fisheye_projection_matches_equidistant_formula():
    k = np.array([[800.0, 0, 960], [0, 810.0, 600], [0, 0, 1]])
    d = np.array([0.05, -0.02, 0.004, -0.001])
    point = np.array([1.2, -0.7, 2.0])
    r = np.hypot(point[0], point[1])
    theta = np.arctan2(r, point[2])
    theta_d = theta * (1 + d[0] * theta**2 + d[1] * theta**4 + d[2] * theta**6 + d[3] * theta**8)
    expected = [800.0 * theta_d * point[0] / r + 960, 810.0 * theta_d * point[1] / r + 600]
    pixels = project(np.array([point, [0.0, 0.0, 3.0], [0.1, 0.2, -1.0]]), k, d)
    np.testing.assert_allclose(pixels[0], expected, rtol=1e-9)
    np.testing.assert_allclose(pixels[1], [960, 600])  # the optical axis
    assert np.isnan(pixels[2]).all()  # behind the camera


def _scene(positions, posters_xy=(), posters_yaw=()) -> Scene:
    n = len(positions)
    return Scene(ped_ids=np.arange(1, n + 1), radius=np.full(n, 0.25), height=np.full(n, 1.7),
                 poles=np.zeros((0, 2)), posters=_boards(posters_xy, posters_yaw, width=1.0, z0=0.3, z1=2.3),
                 walls=_boards(kind=WALL), config=WorldConfig())


def test_detector_sees_front_person_and_poster_not_the_hidden_one():
    """Camera_1 looks along +x: a person 8 m ahead is detected around its projection; one straight behind
    it has visibility 0 and no box; a poster facing the car fires with high confidence."""
    positions = np.array([[8.0, 0.0], [12.0, 0.0]])
    scene = _scene(positions, [[10.0, 4.0]], [np.pi])
    rig = Rig(CameraConfig(), DetectorConfig(p_max=1.0, clutter_rate=0.0))
    cylinders, boards = scene.objects(positions)
    frames = rig.detect(scene, positions, 0.0, 0.0, 0.0, cylinders, boards, np.random.default_rng(0))
    front = frames[1]
    assert front.visibility.tolist() == [1.0, 0.0]
    people = front.source == PERSON
    assert front.source_index[people].tolist() == [0]
    # camera_1 sits at (0.5, 0, 1.6) in base_link, the vehicle at the origin facing +x: optical (x, y, z) = (−y, 1.6 − z, x − 0.5)
    foot, head, middle = project(np.array([[0.0, 1.6, 7.5], [0.0, 1.6 - 1.7, 7.5], [0.0, 1.6 - 0.85, 7.5]]), rig.k, rig.d)
    cx, cy, w, h = front.boxes[people][0]
    assert abs(cx - middle[0]) < w / 2 and abs(cy - middle[1]) < h / 2  # the body's centre is inside its box
    assert h == pytest.approx(foot[1] - head[1], rel=0.15) and w == pytest.approx(0.5 / 7.5 * 820, rel=0.3)
    posters = np.concatenate([f.scores[f.source == POSTER] for f in frames])
    assert len(posters) >= 1 and (posters >= 0.6).all()
    assert (front.boxes[:, 0] >= 0).all() and (front.boxes[:, 0] <= 1928).all()


def test_phases_partition_each_clip():
    if not CITR.exists():
        pytest.skip(f"CITR data not at {CITR} (set AGCNN_CITR)")
    clips = load_clips(CITR, None)
    whole = select(clips, "all", "front_interaction_01")[0]
    parts = [select(clips, phase) for phase in ("train", "val", "test")]
    spans = [(s.begin, s.end) for p in parts for s in p if s.clip == "front_interaction_01"]
    assert sum(e - b for b, e in spans) == whole.end - whole.begin
    # vehicle-view's split: each session's last fifth is test, so every session has a test log
    assert {s.session for s in parts[2]} == {s.session for s in parts[0]}


def _read_csv(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def test_simulate_log_citr_clip(tmp_path):
    """Two seconds of a real CITR clip: a readable bag and ground truth that agrees with it."""
    if not CITR.exists():
        pytest.skip(f"CITR data not at {CITR} (set AGCNN_CITR)")
    out = tmp_path / "log"
    args = ["simulate-log", "--citr", str(CITR), "--clip", "front_interaction_02", "--seconds", "2", "--out", str(out)]
    assert main(args) == 0
    assert main(args) == 2  # refuses to overwrite
    assert main([*args[:-1], str(CITR / "log")]) == 2  # never inside its input
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log"]  # no temporary left beside it
    meta = json.loads((out / "truth" / "meta.json").read_text())
    assert meta["sweeps"] == 20 and meta["source"]["platform"] == "citr-vehicle"
    with rosio.BagReader(out / "bag") as reader:
        assert reader.topics["/camera_2/detections"] == "vision_msgs/msg/Detection2DArray"
        assert [reader.count(t) for t in ("/velodyne_points", "/odom", "/tf_static", "/camera_0/camera_info")] \
            == [20, 60, 1, 60]  # 3 images per sweep (the clip goes on after 2 s)
        clouds, poses, boxes = {}, {}, 0
        for topic, t, message in reader.messages(reader.topics):
            if topic == "/velodyne_points":
                assert message.header.frame_id == "velodyne" and rosio.stamp_ns(message.header) == t
                clouds[t] = rosio.read_pointcloud2(message)
            elif topic == "/odom":
                poses[t] = rosio.read_odometry(message)
            elif topic.endswith("/detections"):
                found, scores, _ = rosio.read_detections(message)
                boxes += len(found)
                assert ((scores > 0) & (scores <= 1)).all()
                assert ((found[:, :2] >= 0) & (found[:, :2] <= [1928, 1208])).all()
            elif topic == "/tf_static":
                frames = rosio.read_tf(message)
                assert sorted(frames) == ["camera_0", "camera_1", "camera_2", "velodyne"]
                mount = frames["velodyne"][1][:3, 3]
    rows = _read_csv(out / "truth" / "pedestrians.csv")
    assert {int(r["time_ns"]) for r in rows} == set(clouds)
    assert boxes == len(_read_csv(out / "truth" / "detections.csv"))
    assert {r["source"] for r in _read_csv(out / "truth" / "detections.csv")} <= {"person", "poster", "clutter"}
    # a person box names its pedestrian by ped_id, as pedestrians.csv does (before: the column index, one less)
    people = {int(r["source_id"]) for r in _read_csv(out / "truth" / "detections.csv") if r["source"] == "person"}
    assert people and people <= {int(r["ped_id"]) for r in rows if r["visible"] == "1"}
    checked, found_near, total = 0, 0, 0
    for row in rows:
        points, visible = int(row["lidar_points"]), row["visible"] == "1"
        assert visible == (points >= 5 or float(row["camera_visibility"]) >= 0.25)
        if points < 5:
            continue
        # the pedestrian's lidar points, taken to the world frame with /odom, lie on its body
        x, y, yaw = poses[int(row["time_ns"])]
        cloud = clouds[int(row["time_ns"])]
        c, s = np.cos(yaw), np.sin(yaw)
        wx = x + c * (cloud[:, 0] + mount[0]) - s * (cloud[:, 1] + mount[1])
        wy = y + s * (cloud[:, 0] + mount[0]) + c * (cloud[:, 1] + mount[1])
        # above the ground's noise band (a 2 cm range error moves a ground return < 0.6 cm in z): that drops
        # only a beam that grazes a pedestrian's feet
        near = (np.hypot(wx - float(row["x"]), wy - float(row["y"])) < 0.35) & (cloud[:, 2] + mount[2] > 0.02)
        assert near.sum() >= 0.6 * points
        found_near, total = found_near + near.sum(), total + points
        checked += 1
    assert checked > 20 and found_near >= 0.9 * total


def test_lidar_azimuth_cull_matches_brute_force():
    """The per-cylinder azimuth cull gives exactly the hits of testing every ray against every cylinder."""
    config = LidarConfig()
    rng = np.random.default_rng(3)
    xy = np.concatenate([rng.uniform(-15, 15, (40, 2)), [[0.1, 0.05], [0.0, -0.35]]])  # two about the sensor
    cylinders = _cylinders(xy, 0.25, rng.uniform(1.5, 2.2, len(xy)))
    origin, rotation = sensor_pose(config, 0.3, -0.2, 2.9)
    directions = ray_directions(config) @ rotation.T
    culled = cast(origin, directions, cylinders, _walls_only(), config.max_range,
                  cylinder_pairs(config, origin, 2.9, cylinders))
    full = cast(origin, directions, cylinders, _walls_only(), config.max_range)
    assert (culled.kind == PERSON).sum() > 1000
    np.testing.assert_array_equal(culled.kind, full.kind)
    np.testing.assert_array_equal(culled.index, full.index)
    np.testing.assert_array_equal(culled.t, full.t)


def test_simulate_log_eth_ucy_test_phase_set(tmp_path, data_root):
    """Without --clip: one log per ETH/UCY file of the test phase (its last fifth in time), with an index."""
    raw = tmp_path / "raw"
    raw.mkdir()
    for name in ("biwi_hotel.txt", "crowds_zara01.txt"):  # two of the eight files keep the test short
        shutil.copy(data_root / "raw" / "all_data" / name, raw / name)
    out = tmp_path / "logs"
    assert main(["simulate-log", "--eth-ucy", str(raw), "--phase", "test", "--seconds", "0.3", "--out", str(out),
                 "--storage", "mcap", "--nan-fraction", "0.01"]) == 0
    index = json.loads((out / "index.json").read_text())
    assert index["phase"] == "test" and sorted(entry["log"] for entry in index["logs"]) == ["biwi_hotel", "crowds_zara01"]
    meta = json.loads((out / "crowds_zara01" / "truth" / "meta.json").read_text())
    whole = find_sources(None, raw, "all", "crowds_zara01")[0]
    assert meta["sweeps"] == 3 and meta["source"]["platform"] == "synthetic"
    assert meta["source"]["frames"][0] == pytest.approx(0.8 * whole.end, abs=1)  # the test part starts at 4/5
    with rosio.BagReader(out / "crowds_zara01" / "bag") as reader:
        clouds = [m for _, _, m in reader.messages(["/velodyne_points"])]
    assert len(clouds) == 3 and not any(c.is_dense for c in clouds)
    assert np.isnan(rosio.read_pointcloud2(clouds[0])[:, 0]).any()


def test_free_spots_keep_their_clearance_from_a_whole_recording():
    """Poles and posters are placed clear of every walked point (here 50,000, a recording's worth) and of each other."""
    from agcnn.sensorsim.scene import _free_spots

    occupied = np.random.default_rng(0).uniform(0, 60, (50_000, 2))
    spots = _free_spots(np.random.default_rng(1), occupied.min(0), occupied.max(0), occupied, 6, clearance=0.3)
    assert len(spots) == 6
    to_walked = np.linalg.norm(spots[:, None] - occupied[None], axis=-1).min(axis=1)
    between = np.linalg.norm(spots[:, None] - spots[None], axis=-1)[np.triu_indices(6, 1)]
    assert (to_walked >= 0.3).all() and (between >= 0.6).all()
