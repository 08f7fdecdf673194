"""Streaming ``Predictor.update`` with real sensor timing: rates, jitter, missed detections, failures."""

import numpy as np
import pytest
import torch

from agcnn.checkpoint import load_checkpoint
from agcnn.model import AttentionalGCNN, ModelConfig
from agcnn.predictor import GapWarning, InputError, Predictor, TrackJumpWarning, interpolate

OFFSETS = np.array([0.0, 2.0, -2.5, 4.0])  # lateral offsets (m) of four parallel 1 m/s walkers


@pytest.fixture(scope="module")
def shipped():
    return load_checkpoint("zara1-equivariant-probabilistic")


def _walkers(t: float) -> dict:
    return {f"w{i}": (1.0 * t, float(y)) for i, y in enumerate(OFFSETS)}  # 1 m/s east


def _ideal(predictor: Predictor, now: float) -> np.ndarray:
    """The same walkers sampled exactly on the model's 0.4 s grid ending at ``now``."""
    grid = now - 0.4 * np.arange(7, -1, -1)
    return np.stack([np.stack([grid, np.full(8, y)], -1) for y in OFFSETS])


@pytest.mark.parametrize("rate, jitter", [(10.0, 0.0), (30.0, 0.0), (10.0, 0.02)])
def test_walker_is_forecast_at_its_speed_at_any_sensor_rate(shipped, rate, jitter):
    model, meta = shipped
    assert meta["time_step"] == 0.4
    predictor = Predictor(model, meta, seed=0)
    times = np.arange(int(6 * rate)) / rate + np.random.default_rng(1).uniform(-jitter, jitter, int(6 * rate))
    for stamp in times:
        out = predictor.update(stamp, _walkers(stamp))
    now = times[-1]
    assert set(out) == {"w0", "w1", "w2", "w3"}
    assert np.allclose(out.timestamps, now + 0.4 * np.arange(1, 13))
    first = out["w0"]
    assert np.allclose(first.timestamps, out.timestamps) and not first.coasted
    speed = np.linalg.norm(first.point[0, 0] - [now, OFFSETS[0]]) / (first.timestamps[0] - now)
    assert speed == pytest.approx(1.0, rel=0.03)
    # the resampled history is the exact 2.5 Hz one: the forecast is the one-shot forecast of it
    reference = predictor.predict(_ideal(predictor, now)).point
    streamed = np.concatenate([out[f"w{i}"].point for i in range(4)])
    assert np.abs(streamed - reference).max() < 1e-4


def test_missed_detections_are_bridged_and_long_blackouts_reset(shipped):
    model, meta = shipped
    rng = np.random.default_rng(0)
    walkers = {f"p{i}": (rng.uniform(0, 20), rng.uniform(0, 20), rng.uniform(-1, 1), rng.uniform(-1, 1))
               for i in range(20)}
    plain, lossy = Predictor(model, meta, num_samples=1), Predictor(model, meta, num_samples=1)
    served = total = 0
    for frame in range(200):  # 20 s at 10 Hz, 5 % of the detections dropped
        stamp = frame / 10
        tracks = {k: (x + vx * stamp, y + vy * stamp) for k, (x, y, vx, vy) in walkers.items()}
        seen = {k: xy for k, xy in tracks.items() if rng.random() > 0.05}
        full, out = plain.update(stamp, tracks), lossy.update(stamp, seen)
        if stamp >= 3.0:  # warm-up: 2.8 s of history
            total += len(tracks)
            served += len(out)
            assert all(out[k].coasted == (k not in seen) for k in out)
            for k in set(out) & set(seen):  # a bridged gap of a straight walk interpolates exactly
                assert np.abs(out[k].point - full[k].point).max() < 1e-3
    assert served / total >= 0.99
    assert max(len(np.asarray(lossy._state.times)), 0) <= 10 * (2.8 + lossy.max_gap) + 1  # bounded memory
    with pytest.warns(GapWarning, match="further apart than max_gap"):  # said, not silent
        after = lossy.update(25.0, {"p0": (0.0, 0.0)})  # a 5 s blackout is not one step: everything restarts
    assert after == {} and lossy.tracks == {"p0": 1}


def test_a_sensor_slower_than_max_gap_is_said_and_a_larger_max_gap_forecasts_it(shipped):
    """Frames 1.1 s apart with max_gap 1 s: every frame is a blackout, so no track lives to be forecast. Before, this
    was silent; now it warns, and a max_gap above the frame interval forecasts the walkers at their speed."""
    model, meta = shipped
    times = 1.1 * np.arange(8)
    slow = Predictor(model, meta, max_gap=1.0)
    with pytest.warns(GapWarning, match="max_gap above its frame interval"):
        assert sum(len(slow.update(t, _walkers(t))) for t in times) == 0
    ample = Predictor(model, meta, max_gap=1.5)
    counts = [len(ample.update(t, _walkers(t))) for t in times]
    assert counts == [0, 0, 0, 4, 4, 4, 4, 4]  # from the first frame whose history covers 7 × 0.4 s
    out, now = ample.update(8.8, _walkers(8.8)), 8.8
    speed = np.linalg.norm(out["w0"].point[0, 0] - [now, OFFSETS[0]]) / 0.4
    assert speed == pytest.approx(1.0, rel=0.03)


def test_unix_time_stamps_are_ready_at_the_same_frame_as_small_ones(shipped):
    """Stamps near 1.7e9 s summed frame by frame (t += 0.1) fall a few ulps short of the 2.8 s span; a track is
    still forecast from the same frame as with stamps from 0 (before: one frame late)."""
    model, meta = shipped
    first = {}
    for base in (0.0, 1.7e9):
        predictor, stamp = Predictor(model, meta), base
        for frame in range(40):
            stamp = base if frame == 0 else stamp + 0.1
            if predictor.update(stamp, {"a": (0.1 * frame, 0.0), "b": (0.1 * frame, 3.0)}) and base not in first:
                first[base] = frame
    assert first == {0.0: 28, 1.7e9: 28}


def test_a_reused_track_id_restarts_instead_of_teleporting(shipped):
    """Track 5 leaves at x = 10 m and, 0.5 s later, the tracker gives id 5 to another person at (30, 5). Before, the
    two made one track: its forecast ran at about 35 m/s. Now the jump restarts the track, with a warning, and once
    the new person's history is long enough they are forecast at their own 1 m/s."""
    model, meta = shipped
    predictor = Predictor(model, meta, num_samples=1)
    for frame in range(101):  # 10 s at 10 Hz; a second walker keeps the scene going
        t = frame / 10
        assert predictor.update(t, {5: (t, 0.0), 7: (t, -3.0)}) is not None
    predictor.update(10.5, {7: (10.5, -3.0)})  # 5 missed for 0.5 s (under max_gap): still one track
    with pytest.warns(TrackJumpWarning, match=r"track\(s\) \[5\] moved faster than max_speed \(10 m/s\)"):
        out = predictor.update(10.6, {5: (30.0, 5.0), 7: (10.6, -3.0)})
    assert 5 not in out and predictor.tracks[5] == 1  # the new person's first detection only
    for frame in range(1, 29):
        t = 10.6 + frame / 10
        out = predictor.update(t, {5: (30.0 + frame / 10, 5.0), 7: (t, -3.0)})
    speed = np.linalg.norm(out[5].point[0, -1] - out[5].point[0, 0]) / (0.4 * 11)
    assert speed == pytest.approx(1.0, rel=0.15)


def test_detection_noise_at_a_high_rate_is_not_a_jump(shipped):
    """A 1.5 m/s walker seen at 100 Hz with 10 cm of detection noise moves up to ~30 m/s from frame to frame: the
    0.5 m slack keeps it one track."""
    model, meta = shipped
    predictor, rng = Predictor(model, meta, num_samples=1), np.random.default_rng(0)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", TrackJumpWarning)
        for frame in range(400):
            t = frame / 100
            out = predictor.update(t, {"a": (1.5 * t + rng.normal(0, 0.1), rng.normal(0, 0.1)), "b": (0.0, 3.0)})
    assert "a" in out and predictor.tracks["a"] > 300


def test_a_max_gap_of_exactly_the_frame_interval_bridges_every_frame(shipped):
    """max_gap 0.1 s at 10 Hz (stamps summed from a Unix time) or 0.4 s at 2.5 Hz: before, float rounding of the
    stamps dropped most tracks at most frames, and nothing was forecast."""
    model, meta = shipped
    for rate, base in ((10.0, 1.7e9), (10.0, 3.5), (2.5, 1.7e9)):
        predictor, stamp, forecast = Predictor(model, meta, max_gap=1 / rate), base, 0
        for frame in range(int(8 * rate)):
            stamp = base if frame == 0 else stamp + 1 / rate
            forecast += len(predictor.update(stamp, _walkers(stamp - base)))
        assert forecast == 4 * (int(8 * rate) - int(2.8 * rate)), (rate, base)
    for name, value in (("max_gap", 0.0), ("max_speed", 0.0), ("max_speed", float("inf"))):
        with pytest.raises(ValueError, match=f"{name} must be a positive finite number"):
            Predictor(model, meta, **{name: value})


def test_vanished_tracks_are_dropped_past_max_gap_and_young_ones_wait():
    predictor = Predictor(AttentionalGCNN(ModelConfig(head="deterministic")).eval(), time_step=0.4, max_gap=0.5)
    for frame in range(28):
        assert predictor.update(frame / 10, {"a": (frame / 10, 0.0)}) == {}  # 7 steps of 0.4 s not yet covered
    out = predictor.update(2.8, {"a": (2.8, 0.0), "young": (5.0, 5.0)})
    assert set(out) == {"a"} and set(predictor.tracks) == {"a", "young"}
    out = predictor.update(3.2, {"young": (5.0, 5.0)})  # a unseen for 0.4 s: bridged, coasted
    assert set(out) == {"a"} and out["a"].coasted and set(predictor.tracks) == {"a", "young"}
    predictor.update(3.4, {"young": (5.0, 5.0)})  # 0.6 s > max_gap: dropped
    assert set(predictor.tracks) == {"young"}


def test_a_failed_inference_changes_nothing_and_can_be_retried(shipped):
    model, meta = shipped
    flaky, twin = Predictor(model, meta, seed=5), Predictor(model, meta, seed=5)
    for frame in range(40):
        flaky.update(frame / 10, _walkers(frame / 10))
        twin.update(frame / 10, _walkers(frame / 10))
    before = (list(flaky._state.ids), flaky._state.times.copy(), flaky._state.xy.copy(), flaky.generator.get_state())
    network = flaky._end_to_end

    def fails_once(*args):
        flaky._end_to_end = network
        raise RuntimeError("inference failed")

    flaky._end_to_end = fails_once
    with pytest.raises(RuntimeError, match="inference failed"):
        flaky.update(4.0, _walkers(4.0))
    assert flaky._state.ids == before[0] and np.array_equal(flaky._state.times, before[1])
    assert np.array_equal(flaky._state.xy, before[2], equal_nan=True)
    assert torch.equal(flaky.generator.get_state(), before[3])
    retried, expected = flaky.update(4.0, _walkers(4.0)), twin.update(4.0, _walkers(4.0))  # not a "duplicate"
    assert set(retried) == set(expected)
    for k in expected:
        assert np.array_equal(retried[k].point, expected[k].point) and np.array_equal(retried[k].samples,
                                                                                       expected[k].samples)


def test_a_non_finite_track_is_flagged_not_returned(shipped):
    model, meta = shipped
    predictor = Predictor(model, meta, max_speed=1e9)  # the default would restart the jumping track
    for frame in range(30):
        tracks = _walkers(frame / 10)
        if frame == 29:
            tracks["w0"] = (tracks["w0"][0] + 1e5, 0.0)  # a 100 km jump: its covariance overflows
        out = predictor.update(frame / 10, tracks)
    assert "w0" in out.non_finite and "w0" not in out
    for prediction in out.values():
        for array in (prediction.point, prediction.samples, prediction.position_cov):
            assert np.isfinite(array).all()


def test_bad_frames_are_refused_and_change_nothing():
    predictor = Predictor(AttentionalGCNN(ModelConfig()).eval(), time_step=0.4)
    predictor.update(1.0, {1: (0.0, 0.0)})
    bad = [((1.0, {1: (0.1, 0.0)}), "not after the previous frame"), ((0.5, {1: (0.1, 0.0)}), "not after"),
           ((float("nan"), {}), "not finite"), ((True, {}), "real number"), ((2.0, [(0.0, 0.0)]), "mapping"),
           ((2.0, {1: (np.nan, 0.0)}), "track 1: position must be two finite real numbers"),
           ((2.0, {1: (1 + 2j, 0.0)}), "track 1"), ((2.0, {1: (True, False)}), "track 1"),
           ((2.0, {1: (0.0, 0.0, 0.0)}), "track 1"), ((2.0, {2: (0.0, 0.0), 1: "ab"}), "track 1"),
           ((2.0, {2: (0.0, 0.0), 1: (True, 1.0)}), "track 1: position must be"),  # numpy would make True 1.0
           ((2.0, {1: (np.True_, 2.0)}), "track 1: position must be"),
           ((2.0, {1: (np.float32(333_000.5), np.float32(6_250_000.5))}),
            r"track 1 came as float32: at 333000 m from the origin its numbers are 0\.0312 m apart"),
           ((2.0, {2: (333_000.0, 6_250_000.0), 1: (np.float32(333_000.5), np.float32(6_250_000.5))}),
            "track 1 came as float32"),  # numpy would promote the whole frame to float64 without a trace
           ((1_700_000_000_000_000_000, {}), r"not in seconds .* nanoseconds \(ROS stamps\) by 1e9"),
           ((1.7e15, {}), "not in seconds"), ((1.7e12, {}), "not in seconds"), ((9.6e11, {}), "not in seconds"),
           ((np.float32(1.7e9), {}), "came as float32, whose numbers there are 128 s apart")]
    for (stamp, frame), message in bad:
        with pytest.raises(InputError, match=message):
            predictor.update(stamp, frame)
    assert predictor.tracks == {1: 1}
    predictor.update(2.0, {1: (0.1, 0.0)})
    assert predictor.tracks == {1: 2}
    # float32 only where it has rounded by more than a centimetre: seconds since start for 5.5 hours, 20 km positions
    predictor.update(np.float32(20_000.0), {1: (np.float32(20_000.5), np.float32(-3.25))})
    assert predictor.tracks == {1: 1}  # the long gap reset the track; the frame was taken


def test_interpolate_is_linear_between_detections_and_nan_outside():
    times = np.array([0.0, 1.0, 2.0, 3.0])
    xy = np.array([[[0, 0], [np.nan, np.nan], [2, 4], [3, 6]], [[5, 5], [6, 5], [np.nan, np.nan], [np.nan, np.nan]]],
                  dtype=float)
    query = np.array([[0.5, 1.5, 3.0, 3.5], [-1.0, 0.25, 1.0, 1.5]])
    out = interpolate(times, xy, query)
    assert np.allclose(out[0, :3], [[0.5, 1.0], [1.5, 3.0], [3.0, 6.0]]) and np.isnan(out[0, 3]).all()
    assert np.isnan(out[1, 0]).all() and np.allclose(out[1, 1:3], [[5.25, 5.0], [6.0, 5.0]])
    assert np.isnan(out[1, 3]).all()


def test_shared_weight_histories_equal_the_per_track_interpolation_bit_for_bit():
    """``_histories`` interpolates every track detected around each grid time with shared weights and sends the
    rest (gaps, coasting, late starts) through ``_gap_histories``: on a jittered 10 Hz stream with random missed
    detections, tracks that start late and tracks that vanish, both give the same numbers exactly."""
    from agcnn.predictor import first_and_last

    model = AttentionalGCNN(ModelConfig()).eval()
    predictor = Predictor(model, {"time_step": 0.4}, max_gap=0.6)
    rng = np.random.default_rng(3)
    stamps = np.arange(120) / 10 + rng.uniform(-0.02, 0.02, 120)
    checked = mixed = 0
    for frame, stamp in enumerate(stamps):
        detections = {f"t{i}": (0.9 * stamp + i, 0.1 * i * stamp) for i in range(12)
                      if frame >= 5 * i and rng.random() > 0.15 and not (i == 3 and frame > 70)}
        state = predictor._advance(*predictor._parse_frame(stamp, detections))
        ready, values, coasted = predictor._histories(state, stamp)
        grid = stamp - 0.4 * np.arange(7, -1, -1)
        first, last = first_and_last(state.times, state.xy)
        general = predictor._gap_histories(state.times, state.xy[ready], first[ready], last[ready], grid)
        assert np.array_equal(values, general, equal_nan=True)
        assert np.array_equal(coasted, last[ready] < stamp)
        checked += len(ready)
        mixed += bool(coasted.any()) and not coasted.all()
        predictor._state = state
    assert checked > 500 and mixed > 10  # many tracks, and frames with coasted and detected ones together


def test_a_track_coasting_after_a_second_gap_is_forecast_until_max_gap_with_its_velocity():
    """On-vehicle models see 0.3 s of history and bridge 1 s: a walker seen to 2.0 s, missed to 2.4 s, seen once at
    2.5 s and then missed is coasted until 3.5 s at its walking velocity (before: the frames kept covered the history
    window alone, so from 3.4 s it had one detection left and no forecast, silently)."""
    model, meta = load_checkpoint("onvehicle-probabilistic")
    predictor = Predictor(model, meta, seed=0)
    start = 1.7e9
    coasted = {}
    for k in range(35):
        t = start + k / 10
        out = predictor.update(t, {"a": (500000.0 + (t - start), 5.5e6)} if k <= 20 or k == 25 else {})
        if k >= 30:
            coasted[k] = "a" in out and out["a"].coasted
    assert all(coasted.values()), coasted
    walked = out["a"].point.reshape(-1, 2)[0] - np.array([500000.0 + 2.5, 5.5e6])  # the first step, 0.9 s on
    assert walked[0] > 0.9 and abs(walked[1]) < 0.1  # on at about 1 m/s, eastwards
