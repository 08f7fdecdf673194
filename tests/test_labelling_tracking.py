"""Tracker on a hand-made crossing scene, gap interpolation, and the pose interpolated to any time."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from agcnn.data import DataError
from agcnn.labelling.tracking import Tracker, TrackerConfig
from agcnn.labelling.world import PoseTrack, fill_gaps, smooth, subsample, to_world


def run(tracker: Tracker, detections: list[np.ndarray], dt: float = 0.1) -> list[np.ndarray]:
    return [tracker.step(frame, frame * dt, z) for frame, z in enumerate(detections)]


def crossing(frames: int = 40, noise: float = 0.05, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Two pedestrians at 1.7 m/s on crossing paths (X shape), 0.5 m apart when they pass each other at frame 20."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None] * 0.1
    a = np.column_stack([-2.8 + 1.4 * t[:, 0], -2.0 + 1.0 * t[:, 0]])
    b = np.column_stack([-2.3 + 1.4 * t[:, 0], 2.0 - 1.0 * t[:, 0]])
    truth = np.stack([a, b], 1)
    return truth, truth + rng.normal(0, noise, truth.shape)


def test_crossing_pedestrians_keep_their_ids():
    truth, measured = crossing()
    # detections come in a shuffled order each frame
    order = [np.random.default_rng(f).permutation(2) for f in range(len(measured))]
    tracker = Tracker(TrackerConfig(n_init=3))
    ids = run(tracker, [measured[f][o] for f, o in enumerate(order)])
    per_person = np.stack([ids[f][np.argsort(o)] for f, o in enumerate(order)])  # (F, 2) track id of each person
    assert (per_person[:3] == [1, 2]).all()
    assert len(set(per_person[:, 0].tolist())) == 1 and len(set(per_person[:, 1].tolist())) == 1  # no ID switch
    rows = tracker.rows()
    assert len(rows) == 2 * len(measured)  # the tentative hits before confirmation are kept
    error = np.abs(rows[rows[:, 1] == 1][:, 2:4] - truth[:, 0]).max()
    assert error < 0.2


def test_tracks_are_born_after_n_hits_and_die_after_m_misses():
    tracker = Tracker(TrackerConfig(n_init=3, max_misses=2))
    point = np.array([[1.0, 1.0]])
    empty = np.zeros((0, 2))
    run(tracker, [point, point, empty])  # two hits then a miss: a tentative track dies
    assert len(tracker.rows()) == 0 and len(tracker.ids) == 0
    tracker = Tracker(TrackerConfig(n_init=3, max_misses=2))
    ids = run(tracker, [point, point, point, empty, empty, point])
    assert ids[5].tolist() == [1]  # two misses survived
    ids = run(tracker, [point, point, point, empty, empty, empty, point])
    assert ids[6].tolist() != [1]


def test_gate_rejects_a_far_detection_and_starts_a_new_track():
    tracker = Tracker(TrackerConfig(n_init=1))
    ids = run(tracker, [np.array([[0.0, 0.0]]), np.array([[0.1, 0.0]]), np.array([[5.0, 0.0]])])
    assert ids[1].tolist() == [1] and ids[2].tolist() == [2]


def test_appearance_separates_two_tracks_the_positions_cannot():
    tracker = Tracker(TrackerConfig(n_init=1, appearance_weight=0.9))
    emb = np.eye(2)
    tracker.step(0, 0.0, np.array([[0.0, 0.0], [0.3, 0.0]]), emb)
    ids = tracker.step(1, 0.1, np.array([[0.15, 0.0], [0.16, 0.0]]), emb[::-1])  # positions ambiguous, swapped
    assert ids.tolist() == [2, 1]


def test_fill_gaps_interpolates_short_gaps_and_splits_long_ones():
    rows = np.array([[0, 7, 0.0, 0.0], [1, 7, 1.0, 0.0], [4, 7, 4.0, 2.0],  # gap of 2 frames
                     [10, 7, 10.0, 0.0], [11, 7, 11.0, 0.0]])  # gap of 5 frames: a new track
    filled, interpolated, tracks = fill_gaps(rows, max_gap=3)
    assert tracks == 2 and interpolated == 2
    first = filled[filled[:, 1] == 1]
    np.testing.assert_allclose(first[:, 0], [0, 1, 2, 3, 4])
    np.testing.assert_allclose(first[2:4, 2:4], [[2.0, 2 / 3], [3.0, 4 / 3]])
    assert filled[filled[:, 1] == 2][:, 0].tolist() == [10, 11]
    assert subsample(filled, 4)[:, 0].tolist() == [0, 4]


def test_smoothing_keeps_a_quadratic_path_and_removes_noise():
    frames = np.arange(30.0)
    path = np.column_stack([0.14 * frames, 0.002 * frames**2])
    noisy = path + np.random.default_rng(0).normal(0, 0.03, path.shape)
    rows = np.concatenate([np.column_stack([frames, np.full(30, 2), noisy]),
                           np.column_stack([frames[:5], np.full(5, 1), path[:5]])])  # too short: unchanged
    out = smooth(rows, window=9)
    np.testing.assert_allclose(smooth(np.column_stack([frames, np.full(30, 2), path]), 9)[:, 2:4], path, atol=1e-9)
    long = out[out[:, 1] == 2]
    rms = lambda error: np.sqrt(np.mean(error**2))  # noqa: E731
    assert rms(long[:, 2:4] - path) < 0.7 * rms(noisy - path)
    np.testing.assert_allclose(out[out[:, 1] == 1][:, 2:4], path[:5])


def test_pose_interpolation_linear_position_and_slerp_yaw():
    times = np.array([0, 1_000_000_000])
    poses = PoseTrack(times, np.array([[0.0, 0, 0], [2.0, 0, 0]]), Rotation.from_euler("z", [[0.0], [90.0]], degrees=True))
    # half way: 1 m along x, heading 45°; a point 1 m ahead of the vehicle
    world = to_world(np.array([[1.0, 0.0, 0.0]]), np.array([500_000_000]), poses)
    np.testing.assert_allclose(world[0], [1 + np.sqrt(0.5), np.sqrt(0.5), 0.0], atol=1e-9)
    # yaw interpolation takes the short way across ±180°
    poses = PoseTrack(times, np.zeros((2, 3)), Rotation.from_euler("z", [[170.0], [-170.0]], degrees=True))
    world = to_world(np.array([[1.0, 0.0, 0.0]]), np.array([500_000_000]), poses)
    np.testing.assert_allclose(world[0], [-1.0, 0.0, 0.0], atol=1e-9)


def test_a_single_pose_is_held_for_a_one_sweep_log():
    ms = 1_000_000
    poses = PoseTrack(np.array([100 * ms]), np.array([[1.0, 2.0, 0.0]]), Rotation.from_euler("z", [[90.0]], degrees=True))
    assert poses.covers(np.array([100, 150, 300]) * ms, 100 * ms).tolist() == [True, False, False]  # none after 150
    np.testing.assert_allclose(to_world(np.array([[1.0, 0.0, 0.0]]), np.array([100 * ms]), poses)[0], [1.0, 3.0, 0.0],
                               atol=1e-9)


def test_covers_needs_a_measured_pose_close_on_both_sides():
    ms = 1_000_000
    poses = PoseTrack(np.array([100, 200, 300, 1300, 1400]) * ms, np.zeros((5, 3)), Rotation.identity(5))
    times = np.array([50, 99.5, 100, 150, 300, 350, 800, 1250, 1400, 1400.5, 1450]) * ms
    assert poses.covers(times.astype(np.int64), 100 * ms).tolist() == [
        False,  # before the first pose: no pose before it
        True, True, True, True,  # within 1 ms of a pose, or between two 0.1 s apart
        False, False, False,  # in the 1 s hole: the poses around it are further apart than 3 median intervals
        True, True,  # the last pose, and 0.5 ms past it
        False]  # past the last pose by 50 ms: held, not measured
    sweeps = np.arange(0, 10_000, 100) * ms  # 10 Hz sweeps over odometry of 20, 10, 6.7, 5 and 1 Hz
    for period in (50, 100, 150, 200, 1000):
        slow = PoseTrack(np.arange(0, 10_001, period) * ms, np.zeros((10_000 // period + 1, 3)),
                         Rotation.identity(10_000 // period + 1))
        assert slow.covers(sweeps, 100 * ms).all(), period  # a slow odometry is interpolated, not a hole
    sparse = PoseTrack(np.arange(0, 10_001, 1500) * ms, np.zeros((7, 3)), Rotation.identity(7))  # 0.67 Hz
    covered = sparse.covers(sweeps, 100 * ms)  # poses 1.5 s apart are not a pose track (MAX_POSE_INTERVAL_S 1.1)
    assert covered.sum() == 7 and (sweeps[covered] % (1500 * ms) == 0).all()  # the sweeps at a pose only


def test_fill_gaps_matches_the_grid_version_and_joins_tracker_ids_to_label_ids():
    from agcnn.labelling.world import label_track_ids
    from agcnn.vehicle import build_tracks

    rng = np.random.default_rng(0)
    frames, ids = np.arange(400), np.arange(1, 31) * 7  # 30 tracker ids, each seen at random frames
    seen = rng.random((len(frames), len(ids))) < 0.3
    positions = rng.normal(size=(len(frames), len(ids), 2)).cumsum(0)
    f, t = np.nonzero(seen)
    rows = np.column_stack([frames[f] + 5, ids[t], positions[f, t]])[rng.permutation(len(f))]
    filled, interpolated, tracks = fill_gaps(rows, max_gap=3)
    expected = build_tracks(positions, seen, 3, first_frame=5)  # the dense frames × tracks grid of before
    assert (interpolated, tracks) == (expected[1], len(expected[2])) and np.array_equal(filled, expected[0])
    label = label_track_ids(rows, 3, rows[:, 0], rows[:, 1])
    joined = {(int(a), int(b)) for a, b in zip(rows[:, 0], label, strict=True)}
    assert joined == {(int(a), int(b)) for a, b in filled[:, :2]} & joined and (label > 0).all()
    assert len(joined) == len(rows)  # one label row per detection, none shared
    assert label_track_ids(rows, 3, np.array([5.0, 5.0]), np.array([0.0, 999.0])).tolist() == [0, 0]  # no track


def test_pose_track_rejects_backwards_time():
    with pytest.raises(DataError, match=r"/odom.*backwards"):
        PoseTrack(np.array([0, 2, 1]), np.zeros((3, 3)), Rotation.identity(3))


def test_embeddings_in_some_steps_only_keep_one_appearance_row_per_track():
    for first, second in ((None, np.eye(2)), (np.eye(1), None)):  # before: IndexError a step later, either order
        tracker = Tracker(TrackerConfig(n_init=1, appearance_weight=0.5))
        tracker.step(0, 0.0, np.array([[0.0, 0.0]]), first)
        tracker.step(1, 0.1, np.array([[0.0, 0.0], [5.0, 5.0]]), second)
        width = 2 if first is None else 1
        assert tracker.embedding is not None and tracker.embedding.shape == (2, width)
        assert tracker.step(2, 0.2, np.array([[0.0, 0.0], [5.0, 5.0]]), np.ones((2, width))).tolist() == [1, 2]
    # a track born without an embedding takes the direction of its first matched one
    assert np.allclose(tracker.embedding[1] / np.linalg.norm(tracker.embedding[1]), [1.0])
