"""Tracking metrics of ``experiment labelling`` (py-motmetrics and TrackEval's HOTA) on hand-made tracks."""

import numpy as np
import pytest

from agcnn.labelling.experiment import Truth, accumulate, tracking_metrics

pytest.importorskip("trackeval")

RATE = 10.0  # Hz: frame f is at f * 1e8 ns


def two_walkers(frames: int = 4, hidden_frame: int | None = None) -> Truth:
    """Pedestrians 1 and 2, 3 m apart, walking along x at 1 m/s; optionally 2 is invisible at one frame."""
    rows = []
    for f in range(frames):
        for ped, y in ((1, 0.0), (2, 3.0)):
            rows.append([f * 1e8, ped, 0.1 * f, y, 0 if (ped == 2 and f == hidden_frame) else 1])
    return Truth(np.array(rows, dtype=float), {})


def tracks(truth: Truth, ids: dict[tuple[int, int], int], offset: float = 0.0) -> np.ndarray:
    """Track rows (frame, id, x, y) on every truth row: ``ids[(frame, ped)]`` names the track, x shifted."""
    p = truth.pedestrians
    frame = np.round(p[:, 0] * 1e-9 * RATE).astype(int)
    return np.array([[f, ids[f, int(ped)], x + offset, y] for f, ped, x, y in zip(frame, p[:, 1], p[:, 2], p[:, 3])])


def test_perfect_tracks_score_one():
    truth = two_walkers()
    m = tracking_metrics([accumulate(tracks(truth, {(f, p): 10 + p for f in range(4) for p in (1, 2)}), truth, RATE)],
                         ["log"])
    assert m["mota"] == pytest.approx(1.0) and m["idf1"] == pytest.approx(1.0)
    assert m["hota"] == pytest.approx(1.0) and m["assa"] == pytest.approx(1.0) and m["loca"] == pytest.approx(1.0)
    assert m["position_error_median_m"] == pytest.approx(0.0)


def test_an_id_swap_halfway_costs_association_not_detection():
    """Tracks a and b exchange pedestrians after frame 1: every pair is a true positive (DetA 1), but each
    track-truth pair shares only 2 of the 6 frames either one has (AssA 1/3), so HOTA = sqrt(1/3)."""
    truth = two_walkers()
    ids = {(f, p): (p if f < 2 else 3 - p) for f in range(4) for p in (1, 2)}
    m = tracking_metrics([accumulate(tracks(truth, ids), truth, RATE)], ["log"])
    assert m["deta"] == pytest.approx(1.0)
    assert m["assa"] == pytest.approx(1 / 3)
    assert m["hota"] == pytest.approx(np.sqrt(1 / 3))
    assert m["num_switches"] == 2


def test_a_constant_offset_fails_the_tight_thresholds():
    """0.12 m off: similarity 1 - 0.12 / 0.5 = 0.76, a match for the 15 thresholds α ≤ 0.75 of 19."""
    truth = two_walkers()
    m = tracking_metrics([accumulate(tracks(truth, {(f, p): p for f in range(4) for p in (1, 2)}, offset=0.12),
                                     truth, RATE)], ["log"])
    assert m["hota"] == pytest.approx(15 / 19)
    assert m["loca"] == pytest.approx((15 * 0.76 + 4 * 1.0) / 19)  # TrackEval: LocA 1 at a threshold with no match
    assert m["mota"] == pytest.approx(1.0)  # motmetrics matches within 0.5 m
    assert m["position_error_median_m"] == pytest.approx(0.12)


def test_a_track_on_an_invisible_pedestrian_is_neither_hit_nor_false_positive():
    truth = two_walkers(hidden_frame=2)
    m = tracking_metrics([accumulate(tracks(truth, {(f, p): p for f in range(4) for p in (1, 2)}), truth, RATE)],
                         ["log"])
    assert m["num_objects"] == 7 and m["num_false_positives"] == 0
    assert m["hota"] == pytest.approx(1.0)


def test_frames_with_only_tracks_or_only_truth_count_as_false_positives_and_misses():
    """Frame 4: a track but no visible pedestrian; frame 5: a pedestrian but no track."""
    truth = two_walkers()
    rows = tracks(truth, {(f, p): p for f in range(4) for p in (1, 2)})
    extra_truth = np.array([[5e8, 1, 0.5, 0.0, 1]])
    truth = Truth(np.concatenate([truth.pedestrians, [[4e8, 1, 0.4, 0.0, 0]], extra_truth]), {})
    rows = np.concatenate([rows, [[4, 9, 10.0, 10.0]]])
    m = tracking_metrics([accumulate(rows, truth, RATE)], ["log"])
    assert m["num_false_positives"] == 1 and m["num_misses"] == 1 and m["num_objects"] == 9
    # DetA = TP / (TP + FN + FP) at every threshold: 8 / (8 + 1 + 1)
    assert m["deta"] == pytest.approx(0.8)


def test_a_missing_trackeval_is_reported_before_any_labelling(tmp_path, monkeypatch):
    import sys

    from agcnn.labelling import experiment

    monkeypatch.setitem(sys.modules, "trackeval", None)  # import trackeval now raises ImportError
    monkeypatch.setitem(sys.modules, "trackeval.metrics", None)
    monkeypatch.setattr(experiment, "log_folders", lambda root: pytest.fail("labelled before checking TrackEval"))
    with pytest.raises(ImportError, match="pip install --no-deps trackeval"):
        experiment.run_experiment(tmp_path, tmp_path / "out", part="tracking", progress=False)


def test_classifier_shares_pool_counts_so_a_log_without_posters_does_not_make_them_nan():
    from agcnn.labelling.experiment import pool_classifier_rows

    def row(posters, rejected, pedestrians, kept):
        return {"cnn": {"posters_rejected": rejected, "pedestrians_kept": kept, "posters": posters,
                        "pedestrians": pedestrians}}

    pooled = pool_classifier_rows([row(0, 0, 10, 9), row(4, 3, 6, 6)])["cnn"]  # before: the first log's NaN share
    assert pooled == {"poster_rejected": 0.75, "pedestrians_kept": 15 / 16, "posters": 4, "pedestrians": 16}
    assert pool_classifier_rows([row(0, 0, 0, 0)])["cnn"]["poster_rejected"] is None


def test_a_track_where_nobody_is_counts_as_a_false_positive():
    # pedestrian 1 in frames 0-3, then nobody; a phantom track (a poster) in frames 4-7 is 4 false positives, as
    # the same phantom beside the pedestrian is (before: frames without truth were never visited, MOTA 1.0)
    truth = Truth(np.array([[f * 1e8, 1, 0.1 * f, 0.0, 1] for f in range(4)], float), {})
    walker = [[f, 1, 0.1 * f, 0.0] for f in range(4)]
    after = tracking_metrics([accumulate(np.array(walker + [[f, 9, 10.0, 10.0] for f in range(4, 8)], float),
                                         truth, RATE)], ["log"])
    beside = tracking_metrics([accumulate(np.array(walker + [[f, 9, 10.0, 10.0] for f in range(4)], float),
                                          truth, RATE)], ["log"])
    for m in (after, beside):
        assert m["num_false_positives"] == 4 and m["mota"] == pytest.approx(0.0) and m["precision"] == 0.5
    assert after["hota"] == pytest.approx(beside["hota"])
