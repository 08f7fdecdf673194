import numpy as np
import pytest

from agcnn.vehicle import HIDDEN_REASONS, Platform, SensorConfig, build_tracks, resample, visibility

CLEAN = SensorConfig(dropout=0.0, noise_std=0.0, mount_offset=0.0)


def _reasons(points, config=CLEAN, heading=0.0):
    positions = np.asarray(points, dtype=float)[None]  # one frame
    platform = Platform(np.zeros(1), np.zeros(1), np.full(1, heading))
    codes = visibility(positions, platform, config, np.random.default_rng(0))[0]
    return [HIDDEN_REASONS[c] for c in codes]


def test_pedestrian_behind_another_is_hidden():
    assert _reasons([[5.0, 0.0], [10.0, 0.1], [10.0, 3.0]]) == ["visible", "pedestrian", "visible"]


def test_occlusion_is_the_share_of_the_width_a_nearer_pedestrian_covers():
    """Seen from the sensor, a walker at 10 m spans ±asin(0.25 / 10) = ±1.43°. A nearer one at 9 m, 0.25 m to the
    side, covers half of it (bearing 1.59°, half-width 1.59°): still seen; 0.1 m to the side, 83 %: hidden. One
    at 2 m but 10° off the line covers none of it (half-width 7.2°), however close to the line its disc comes."""
    assert _reasons([[9.0, 0.25], [10.0, 0.0]]) == ["visible", "visible"]
    assert _reasons([[9.0, 0.1], [10.0, 0.0]]) == ["visible", "pedestrian"]
    assert _reasons([[2 * np.cos(np.radians(10)), 2 * np.sin(np.radians(10))], [10.0, 0.0]]) == ["visible", "visible"]
    half = SensorConfig(dropout=0.0, noise_std=0.0, mount_offset=0.0, occluded_share=0.4)
    assert _reasons([[9.0, 0.25], [10.0, 0.0]], half) == ["visible", "pedestrian"]  # half covered, above 40 %


def test_outside_fov_or_range_is_hidden():
    # cameras cover ±95° (three 70° cameras at -60, 0, 60): straight behind is out of view
    assert _reasons([[-5.0, 0.0], [0.0, 5.0], [40.0, 0.0], [0.2, 0.0]]) == ["fov", "visible", "range", "range"]
    # turning the vehicle around brings the one behind into view
    assert _reasons([[-5.0, 0.0]], heading=np.pi) == ["visible"]


def test_vehicle_body_hides_what_is_behind_it():
    config = SensorConfig(dropout=0.0, noise_std=0.0, mount_offset=-2.0,  # sensor at the back, looking forward
                          camera_yaws_deg=(0.0,), camera_hfov_deg=120.0)
    assert _reasons([[5.0, 0.0], [5.0, 8.0]], config) == ["vehicle", "visible"]


def test_dropout_rate_and_absent_pedestrians():
    config = SensorConfig(dropout=0.3, noise_std=0.0, mount_offset=0.0)
    positions = np.tile(np.array([[[5.0, 0.5], [np.nan, np.nan]]]), (20000, 1, 1))
    platform = Platform(np.zeros(20000), np.zeros(20000), np.zeros(20000))
    codes = visibility(positions, platform, config, np.random.default_rng(1))
    assert (codes[:, 1] == -1).all()
    assert np.mean(codes[:, 0] == HIDDEN_REASONS.index("dropout")) == pytest.approx(0.3, abs=0.01)


def test_interpolation_fills_only_short_gaps():
    frames = 12
    positions = np.stack([np.arange(frames, dtype=float), np.zeros(frames)], -1)[:, None]
    visible = np.ones((frames, 1), dtype=bool)
    visible[3:5] = False  # gap of 2: filled
    visible[7:11] = False  # gap of 4: track breaks
    rows, interpolated, owners = build_tracks(positions, visible, max_gap=3)
    assert owners.tolist() == [0, 0] and interpolated == 2  # two tracks of the one pedestrian
    first = rows[rows[:, 1] == 1]
    assert first[:, 0].tolist() == [0, 1, 2, 3, 4, 5, 6]
    assert np.allclose(first[:, 2], np.arange(7))  # linear fill
    assert rows[rows[:, 1] == 2][:, 0].tolist() == [11]


def test_resample_to_10hz_is_linear_and_stays_inside_each_track():
    t = np.arange(0, 31) / 29.97  # ~1 s at 29.97 fps
    ids = np.ones_like(t)
    xy = np.stack([2.0 * t, -t], -1)
    peds, out, grid = resample(t, ids, xy, 10.0, 1 / 29.97)
    assert peds.tolist() == [1.0]
    assert np.allclose(grid, np.arange(11) / 10.0)
    assert np.allclose(out[:, 0, 0], 2.0 * grid) and np.allclose(out[:, 0, 1], -grid)
    later = np.concatenate([t, t + 2.0])
    peds, out, grid = resample(later, np.r_[ids, 2 * ids], np.r_[xy, xy], 10.0, 1 / 29.97)
    assert np.isnan(out[grid > 1.01, 0]).all() and not np.isnan(out[grid > 2.0, 1]).any()


def test_resample_leaves_a_hole_in_a_track_empty_and_names_a_too_short_file():
    from agcnn.data import DataError

    t = np.r_[0.0, 0.4, 8.0, 8.4]  # a 2.5 Hz track seen at 0-0.4 s and again from 8 s (a reused id, a lost track)
    _, out, grid = resample(t, np.ones(4), np.stack([t, 0 * t], -1), 10.0, 0.4)
    seen = ~np.isnan(out[:, 0, 0])
    assert np.allclose(grid[seen], np.r_[np.arange(5), np.arange(80, 85)] / 10.0)  # no invented walk in between
    assert np.allclose(out[seen, 0, 0], grid[seen])
    _, out, _ = resample(np.r_[0.0, 0.4, 1.2], np.ones(3), np.zeros((3, 2)), 10.0, 0.4)  # one missing sample: a hole
    assert np.isnan(out[5:12, 0, 0]).all() and not np.isnan(out[[0, 4, 12], 0, 0]).any()
    with pytest.raises(DataError, match=r"clip\.csv: spans 0\.0334 s, less than one 10 Hz frame"):
        resample(np.r_[313, 314] / 29.97, np.ones(2), np.zeros((2, 2)), 10.0, 1 / 29.97, "clip.csv")


def test_the_cart_track_is_read_in_time_order_and_a_repeated_frame_is_refused(tmp_path):
    from agcnn.data import DataError
    from agcnn.vehicle import SensorConfig, citr_clip

    frames = np.arange(0, 90)
    ped = tmp_path / "clip_traj_ped_filtered.csv"
    ped.write_text("id,frame,label,x_est,y_est\n" + "".join(f"1,{f},ped,{0.03 * f},0\n" for f in frames))
    rows = [f"{f},{0.05 * f},1.0,{0.01 * f},1.4\n" for f in frames]
    vehicle = tmp_path / "clip_traj_veh_filtered.csv"
    vehicle.write_text("frame,x_est,y_est,psi_est,vel_est\n" + "".join(rows))
    in_order = citr_clip(ped, SensorConfig())[2]
    shuffled = np.random.default_rng(0).permutation(len(rows))
    vehicle.write_text("frame,x_est,y_est,psi_est,vel_est\n" + "".join(rows[i] for i in shuffled))
    reordered = citr_clip(ped, SensorConfig())[2]
    for field in ("x", "y", "heading"):
        assert np.array_equal(getattr(reordered, field), getattr(in_order, field))
    vehicle.write_text("frame,x_est,y_est,psi_est,vel_est\n" + "".join(rows[:5] + [rows[3]] + rows[5:]))
    with pytest.raises(DataError, match=r"clip_traj_veh_filtered\.csv:7: frame 3 again"):
        citr_clip(ped, SensorConfig())


def test_synthetic_platform_patrols_the_scene():
    from agcnn.vehicle import synthetic_platform

    positions = np.zeros((600, 1, 2))
    positions[:, 0, 0] = np.linspace(0.0, 20.0, 600)
    platform = synthetic_platform(positions, speed=2.0)
    assert platform.x.min() == pytest.approx(-5.0) and platform.x.max() == pytest.approx(25.0, abs=0.21)
    assert np.allclose(platform.y, -4.0)
    assert set(np.round(platform.heading, 6)) == {0.0, round(np.pi, 6)}  # drives out and back


def _write_citr_clip(folder, name: str, frames: np.ndarray) -> None:
    lines = ["id,frame,label,x_est,y_est,vx_est,vy_est"]
    for pid, x0, y in ((1, 10, 0.3), (2, 13, 0.35), (3, 10, -3.0)):  # ped 2 walks behind ped 1 as seen from the cart
        lines += [f"{pid},{f},ped,{x0 + 0.02 * f:.4f},{y:.4f},0,0" for f in frames]
    (folder / f"{name}_traj_ped_filtered.csv").write_text("\n".join(lines) + "\n")
    vehicle = ["id,frame,label,x_est,y_est,psi_est,vel_est"]
    vehicle += [f"1,{f},veh,{0.02 * f:.4f},0.3,0.0,0.6" for f in frames]  # cart follows 10 m behind
    (folder / f"{name}_traj_veh_filtered.csv").write_text("\n".join(vehicle) + "\n")


def _frames_10hz(path) -> int:
    return len(np.unique(np.loadtxt(path)[:, 0])) if path.exists() else 0


def test_vehicle_view_cli_builds_split_datasets_from_citr_files(tmp_path):
    import json

    from agcnn.cli import main
    from agcnn.data import load_split

    scenario = tmp_path / "citr" / "scenario"
    scenario.mkdir(parents=True)
    for name in ("demo_01", "demo_02"):  # two 20 s clips of one session, recorded one after the other
        _write_citr_clip(scenario, name, np.arange(0, 600))
    with open(scenario / "demo_02_traj_ped_filtered.csv", "a") as file:  # two walkers who come later: 5-11 s, 13-19 s
        file.writelines(f"{pid},{f},ped,{5 + 0.02 * f:.4f},{y},0,0\n"
                        for pid, y, frames in ((4, 6.0, range(150, 331)), (5, -6.0, range(390, 571))) for f in frames)
    out = tmp_path / "onvehicle"
    assert main(["vehicle-view", "--citr", str(tmp_path / "citr"), "--out", str(out), "--dropout", "0"]) == 0
    summary = json.loads((out / "citr" / "summary.json").read_text())
    assert [c["platform"] for c in summary["clips"]] == ["citr-vehicle"] * 2
    assert summary["fractions"]["pedestrian"] > 0.2  # ped 2 hidden behind ped 1 much of the time
    hidden = (out / "citr" / "hidden.csv").read_text().splitlines()
    assert hidden[0] == "clip,frame,ped_id,reason" and any(row.endswith(",pedestrian") for row in hidden[1:])
    # 400 frames at 10 Hz split by time over the session: demo_01 is all train, demo_02 has
    # 40 train, 80 val and 80 test frames
    expected = {"demo_01": (200, 0, 0), "demo_02": (40, 80, 80)}
    for clip in summary["clips"]:
        assert tuple(clip["phase_frames"]) == expected[clip["clip"]]
    # every walk stays in the phase where it starts: the three session-long walkers in training only (their rows
    # past the cut dropped), walker 4 (5-11 s of demo_02) in validation, walker 5 (13-19 s) in test
    assert _frames_10hz(out / "citr-full" / "train" / "demo_02.txt") == pytest.approx(40, abs=1)
    for phase, walker, seconds in (("val", 4, (5.0, 11.0)), ("test", 5, (13.0, 19.0))):
        rows = np.loadtxt(out / "citr-full" / phase / "demo_02.txt")
        assert set(rows[:, 1]) == {walker}
        assert rows[:, 0].min() == pytest.approx(10 * seconds[0], abs=1)  # the clip's own 10 Hz frames
        assert rows[:, 0].max() == pytest.approx(10 * seconds[1], abs=1)
    for dataset in ("citr", "citr-full"):
        for clip in ("demo_01", "demo_02"):
            tracks = [set(np.loadtxt(path, ndmin=2)[:, 1]) for path in
                      (out / dataset / phase / f"{clip}.txt" for phase in ("train", "val", "test")) if path.exists()]
            assert all(not (a & b) for i, a in enumerate(tracks) for b in tracks[i + 1:]), (dataset, clip)
    for phase in ("train", "val", "test"):
        assert len(load_split(out, "citr-full", phase, obs_len=4, pred_len=12, min_peds=1)) > 0
    # rebuilt from demo_01 alone, it is all of its session again and nothing of demo_02 remains
    for path in scenario.glob("demo_02_*"):
        path.unlink()
    assert main(["vehicle-view", "--citr", str(tmp_path / "citr"), "--out", str(out), "--dropout", "0"]) == 0
    assert not list(out.glob("*/*/demo_02.txt"))
    assert _frames_10hz(out / "citr-full" / "train" / "demo_01.txt") == pytest.approx(120, abs=1)
    assert not (out / "citr-full" / "test" / "demo_01.txt").exists()  # its walkers started in training


def test_a_walk_that_crosses_a_cut_stays_in_the_phase_where_it_starts():
    from agcnn.onvehicle import track_phases

    phases = np.array([0, 0, 1, 1, 2, 1, 2, 2, 0])  # by time
    tracks = np.array([7, 7, 7, 8, 8, 9, 9, 3, 3])
    assert track_phases(phases, tracks).tolist() == [0, 0, -1, 1, -1, 1, -1, -1, 0]  # row order does not matter


def test_both_views_split_a_walk_where_it_first_appears_however_often_the_vehicle_lost_it():
    """The vehicle loses walker 5 (present from validation on) and finds it again after the test cut: its visible
    rows were two tracks, and the second went to test while the first sat in validation. Walker 6 is first seen
    by the vehicle in test but walks from validation: it must not be a test walk either."""
    from agcnn.onvehicle import start_phases, track_phases

    full_phases, full_walks = np.array([1, 1, 2, 2, 1, 2]), np.array([5, 5, 5, 5, 6, 6])
    starts = start_phases(full_phases, full_walks)
    assert [a.tolist() for a in starts] == [[5, 6], [1, 1]]
    visible_phases, visible_walks = np.array([1, 2, 2, 2]), np.array([5, 5, 5, 6])  # walk 5 as two tracks, 6 late
    assert track_phases(visible_phases, visible_walks).tolist() == [1, -1, -1, 2]  # alone, 6 would be a test walk
    assert track_phases(visible_phases, visible_walks, starts).tolist() == [1, -1, -1, -1]


def test_session_offsets_put_clips_one_after_another():
    from agcnn.onvehicle import session_offsets

    offsets, totals = session_offsets(["a", "a", "b", "a"], [10, 5, 7, 5])
    assert offsets == [0, 10, 0, 15] and totals == [20, 20, 7, 20]


def test_the_full_view_gives_each_unbroken_stretch_of_a_walk_its_own_track(tmp_path):
    """A walk with a hole in its annotation, alone in its file at the hole: under one id, the loader's windows had
    stepped across the hole (2.5 m in one "0.1 s" step)."""
    from agcnn.data import load_files
    from agcnn.onvehicle import _full_rows

    positions = np.full((60, 1, 2), np.nan)
    positions[:25, 0] = np.stack([0.1 * np.arange(25), np.zeros(25)], -1)
    positions[35:, 0] = np.stack([0.1 * np.arange(35, 60), np.zeros(25)], -1)
    rows, walks = _full_rows(positions, np.array([7.0]))
    assert rows[:, 1].tolist() == [1.0] * 25 + [2.0] * 25 and walks.tolist() == [7.0] * 50  # two tracks, one walk
    assert (np.diff(rows[:, 0]) >= 0).all()  # frame order, as the files were written
    path = tmp_path / "full.txt"
    np.savetxt(path, rows, fmt=["%d", "%d", "%.4f", "%.4f"], delimiter="\t")
    scenes = load_files([path], obs_len=4, pred_len=12, min_peds=1)
    steps = np.linalg.norm(np.diff(scenes.positions.numpy(), axis=1), axis=-1)
    assert len(scenes) == 2 * (25 - 16 + 1) and steps.max() == pytest.approx(0.1)  # no window spans the hole
