"""Property-based fuzzing: random files, histories and sensor frames end only in the documented errors
(``DataError``, ``InputError``, ``NonFiniteForecastError``) and never in a non-finite forecast."""

import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agcnn.data import DataError, load_files, read_trajectory_file
from agcnn.model import AttentionalGCNN, ModelConfig
from agcnn.predictor import InputError, NonFiniteForecastError, Predictor

FUZZ = settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
STREAM_FUZZ = settings(FUZZ, max_examples=25)  # each example is up to 80 frames

torch.manual_seed(0)
PREDICTOR = Predictor(AttentionalGCNN(ModelConfig(step_correlation=0.5)).eval(), num_samples=4, time_step=0.4)

NUMBER = st.one_of(st.integers(-10**6, 10**6).map(str), st.floats(allow_nan=True, allow_infinity=True).map(repr),
                   st.sampled_from(["1e400", "-0", "0x10", "1_0", "nan", "inf", ""]))
FIELD = st.one_of(NUMBER, NUMBER, NUMBER, st.sampled_from(["frame", "ped_id", "x", "y", "sample", "point", "ped",
                                                            "abc", "#", "# note", "\xff", "é", '"1"']))
LINE = st.tuples(st.lists(FIELD, min_size=0, max_size=6), st.sampled_from(["\t", " ", ",", ", ", "  "]))


def _forecast_is_finite(prediction) -> None:
    for array in (prediction.point, prediction.samples, prediction.raw, prediction.step_cov, prediction.position_cov):
        assert array is None or np.isfinite(array).all()


@FUZZ
@given(lines=st.lists(LINE, max_size=30), encoding=st.sampled_from(["utf-8", "latin-1"]),
       newline=st.sampled_from(["\n", "\r\n"]))
def test_reader_gives_finite_rows_or_a_data_error(tmp_path_factory, lines, encoding, newline):
    path = tmp_path_factory.mktemp("fuzz") / "scene.txt"
    path.write_bytes(newline.join(sep.join(fields) for fields, sep in lines).encode(encoding, errors="replace"))
    try:
        rows = read_trajectory_file(path)
    except DataError as error:
        assert str(path) in str(error)
        return
    assert rows.dtype == np.float64 and rows.ndim == 2 and rows.shape[1] == 4 and np.isfinite(rows).all()
    assert len(np.unique(rows[:, :2], axis=0)) == len(rows)  # no duplicate (frame, ped) rows


ROWS = arrays(np.float64, st.tuples(st.integers(1, 60), st.just(4)),
              elements=st.floats(-1e7, 1e7, allow_nan=False, width=64))


@FUZZ
@given(rows=ROWS, frames=st.lists(st.sampled_from([0.0, 10.0, 20.0, 30.0, 45.0, 60.0, 200.0]), min_size=1),
       strict=st.booleans())
def test_loading_random_rows_gives_consistent_scenes(tmp_path_factory, rows, frames, strict):
    rows[:, 0] = np.resize(np.cumsum(frames), len(rows))  # frame ids with holes and jitter
    rows[:, 1] = np.round(rows[:, 1]) % 4
    rows = rows[np.unique(rows[:, :2], axis=0, return_index=True)[1]]
    path = tmp_path_factory.mktemp("fuzz") / "rows.txt"
    path.write_text("".join(f"{f:.17g}\t{p:g}\t{x:.17g}\t{y:.17g}\n" for f, p, x, y in rows))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scenes = load_files([path], obs_len=2, pred_len=2, strict=strict)
    assert int(scenes.starts[-1]) == len(scenes.positions) and (scenes.sizes >= 2).all()
    assert torch.isfinite(scenes.positions).all()


SHAPE = st.tuples(st.integers(0, 5), st.just(8), st.just(2))
VALUE = st.one_of(st.floats(-2.0**40, 2.0**40, width=32), st.sampled_from([math.nan, math.inf, -math.inf, 2.0**100]))
HISTORY = st.one_of(
    arrays(st.sampled_from([np.float64, np.float32]), SHAPE, elements=VALUE),
    arrays(np.int64, SHAPE, elements=st.integers(-10**9, 10**9)),
    arrays(st.sampled_from([np.float64, np.bool_, np.complex128]),
           st.lists(st.integers(0, 9), min_size=1, max_size=4).map(tuple)),
)


@FUZZ
@given(history=HISTORY, walk=st.booleans())
def test_predict_gives_a_finite_forecast_or_a_documented_error(history, walk):
    if walk and history.shape[1:] == (8, 2) and history.dtype.kind == "f":
        history = history + 0.4 * np.arange(8)[None, :, None]  # also plausible walkers, not only noise
    try:
        prediction = PREDICTOR.predict(history)
    except (InputError, NonFiniteForecastError):
        return
    assert prediction.point.shape == (len(history), 12, 2)
    _forecast_is_finite(prediction)


TRACK = st.one_of(st.integers(0, 5), st.sampled_from(["a", "b", (1, 2), None, math.nan]))
GOOD = st.tuples(st.floats(-1e9, 1e9), st.floats(-1e9, 1e9))
BAD = st.one_of(st.tuples(st.floats(), st.floats()), st.lists(st.floats(-10, 10), max_size=3),
                st.sampled_from([(True, False), (1j, 0.0), "xy", None]))
POSITION = st.one_of(GOOD, GOOD, GOOD, GOOD, GOOD, GOOD, GOOD, BAD)  # a frame with one bad position is refused
SMALL = st.floats(0.2, 0.45)
STEP = st.one_of(SMALL, SMALL, SMALL, SMALL, SMALL, SMALL, st.floats(0.5, 3.0),
                 st.sampled_from([0.0, -0.1, math.nan, math.inf, True]))
FRAME = st.tuples(STEP, st.dictionaries(TRACK, POSITION, max_size=3))


@STREAM_FUZZ
@given(frames=st.lists(FRAME, min_size=30, max_size=80), walking=st.sampled_from([True, True, False]))
def test_update_gives_finite_forecasts_or_a_documented_error(frames, walking):
    PREDICTOR.reset()
    clock = 0.0
    for step, detections in frames:
        stamp = step if isinstance(step, bool) else clock + step  # mostly increasing, sometimes not
        if walking and math.isfinite(stamp):
            detections = {**detections, "walker": (1.0 * stamp, 0.0), "other": (1.0 * stamp, 2.0)}
        try:
            out = PREDICTOR.update(stamp, detections)
        except InputError:
            continue
        clock = stamp
        assert np.all(np.diff(out.timestamps) > 0) and out.timestamps[0] > stamp
        assert not set(out) & set(out.non_finite)
        for prediction in out.values():
            assert prediction.point.shape == (1, 12, 2)
            _forecast_is_finite(prediction)
    assert all(count <= 60 for count in PREDICTOR.tracks.values())


@pytest.mark.parametrize("backend", ["onnx"])
def test_onnx_backend_refuses_what_torch_refuses(backend):
    onnx = Predictor(PREDICTOR.model, num_samples=4, backend=backend)
    for bad in (np.zeros((2, 8, 2), dtype=bool), np.zeros((2, 8, 2)) + 1j, np.full((1, 8, 2), np.nan)):
        with pytest.raises(InputError):
            onnx.predict(bad)
    _forecast_is_finite(onnx.predict(np.stack([0.4 * np.arange(8), np.zeros(8)], -1)[None] + 1e6))
