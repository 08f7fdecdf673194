import numpy as np
import pytest
import torch

from agcnn.data import load_split, make_batch
from agcnn.evaluate import network_forecaster
from agcnn.model import AttentionalGCNN, ModelConfig
from agcnn.predictor import Predictor


@pytest.fixture(scope="module")
def scenes(data_root):
    return load_split(data_root, "zara1", "test")


CALIBRATIONS = [{}, {"step_correlation": 0.7},  # independent steps, AR(1) steps, AR(1) steps recalibrated
                {"step_correlation": 0.7, "position_scale": tuple(np.linspace(0.5, 2.0, 12))}]


def _model(head="probabilistic", **config):
    torch.manual_seed(2)
    return AttentionalGCNN(ModelConfig(head=head, **config)).eval()


@pytest.mark.parametrize("calibration", CALIBRATIONS)
def test_predictor_matches_evaluator(scenes, calibration):
    model = _model(**calibration)
    predictor = Predictor(model, num_samples=20, seed=7)
    for index in (0, 10, 100):
        batch = make_batch(scenes, [index])
        reference = network_forecaster(model, num_samples=20)(batch, torch.Generator().manual_seed(7))
        predictor.generator.manual_seed(7)
        out = predictor.predict(batch.obs[0].numpy())
        assert np.allclose(out.point, reference.point[0].transpose(0, 1).numpy(), atol=1e-5)
        assert np.allclose(out.samples, reference.samples[:, 0].transpose(1, 2).numpy(), atol=1e-5)
        assert np.allclose(out.position_cov, reference.position_cov[0].transpose(0, 1).numpy(), atol=1e-5)


def test_position_covariance_is_running_sum_and_matches_samples(scenes):
    predictor = Predictor(_model(), num_samples=20000, seed=0)
    out = predictor.predict(scenes.scene(3)[:, :8].numpy())
    assert np.allclose(out.position_cov, np.cumsum(out.step_cov, axis=1), atol=1e-6)
    empirical = np.cov(out.samples[:, 0, -1].T)
    scale = np.trace(out.position_cov[0, -1])
    assert np.abs(empirical - out.position_cov[0, -1]).max() < 0.03 * scale  # ~5 sampling σ at K = 20000


@pytest.mark.parametrize("calibration", CALIBRATIONS)
def test_onnx_backend_matches_torch(scenes, tmp_path, calibration):
    model = _model(**calibration)
    torch_predictor = Predictor(model, seed=3)
    onnx_predictor = Predictor(model, seed=3, backend="onnx", onnx_path=None)
    for index in (0, 50, 300):  # different numbers of pedestrians through one dynamic-N file
        history = scenes.scene(index)[:, :8].numpy()
        a, b = torch_predictor.predict(history), onnx_predictor.predict(history)
        for x, y in ((a.point, b.point), (a.samples, b.samples), (a.raw, b.raw)):
            assert np.abs(x - y).max() < 1e-5
    det = _model("deterministic")
    one = np.array([[[0.4 * t, 0.0] for t in range(8)]])  # a single pedestrian: the graph's edge case
    assert np.abs(Predictor(det).predict(one).point - Predictor(det, backend="onnx").predict(one).point).max() < 1e-5


def test_recalibrated_prediction_scales_covariances_and_spread(scenes):
    history = scenes.scene(3)[:, :8].numpy()
    scale = np.linspace(0.5, 2.0, 12)
    plain = Predictor(_model(), seed=1).predict(history)
    scaled = Predictor(_model(position_scale=tuple(scale)), seed=1).predict(history)
    assert np.allclose(scaled.point, plain.point)
    assert np.allclose(scaled.position_cov, plain.position_cov * scale[:, None, None], atol=1e-6)
    assert np.allclose(scaled.samples - scaled.point, np.sqrt(scale)[:, None] * (plain.samples - plain.point), atol=1e-5)
    assert scaled.track(1).position_scale == scaled.position_scale
    with pytest.raises(ValueError, match="position_scale needs 12 positive factors"):
        ModelConfig(position_scale=(1.0,) * 11)
    with pytest.raises(ValueError, match="position_scale needs 12 positive factors"):
        ModelConfig(position_scale=(1.0,) * 11 + (0.0,))


def test_deterministic_predictor_has_no_samples(scenes):
    out = Predictor(_model("deterministic")).predict(scenes.scene(0)[:, :8].numpy())
    assert out.samples is None and out.point.shape == (len(scenes.scene(0)), 12, 2)


def test_predict_rejects_bad_histories():
    predictor = Predictor(_model())
    with pytest.raises(ValueError, match=r"must be \(N, 8, 2\)"):
        predictor.predict(np.zeros((3, 7, 2)))
    bad = np.zeros((2, 8, 2))
    bad[1, 3, 0] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        predictor.predict(bad)


def test_streaming_bookkeeping():
    predictor = Predictor(_model("deterministic"))
    walk = lambda i, t: (0.4 * t, float(i))  # noqa: E731
    for t in range(7):
        assert predictor.update(t * 0.4, {"a": walk(0, t), "b": walk(1, t)}) == {}  # short tracks: no prediction
    out = predictor.update(7 * 0.4, {"a": walk(0, 7), "b": walk(1, 7), "c": (5.0, 5.0)})
    assert set(out) == {"a", "b"}  # c appeared: kept, not predicted yet
    assert out["a"].point.shape == (1, 12, 2)
    expected = predictor.predict(np.array([[walk(0, t) for t in range(8)], [walk(1, t) for t in range(8)]]))
    assert np.allclose(out["a"].point[0], expected.point[0], atol=1e-6)
    out = predictor.update(8 * 0.4, {"a": walk(0, 8), "c": (5.0, 5.0)})  # b vanished
    assert set(out) == {"a"}
    out = predictor.update(9 * 0.4, {"a": walk(0, 9), "b": walk(1, 9)})  # b back: starts again, c gone
    assert set(out) == {"a"}
    assert len(predictor._tracks["b"]) == 1 and "c" not in predictor._tracks
    assert all(len(h) <= 8 for h in predictor._tracks.values())  # bounded history


def test_streaming_rejects_bad_frames():
    predictor = Predictor(_model())
    predictor.update(1.0, {1: (0.0, 0.0)})
    with pytest.raises(ValueError, match="not after the previous frame"):
        predictor.update(1.0, {1: (0.0, 0.0)})
    with pytest.raises(ValueError, match="not after the previous frame"):
        predictor.update(0.5, {1: (0.0, 0.0)})
    with pytest.raises(ValueError, match="track 1: position must be two finite numbers"):
        predictor.update(2.0, {1: (float("nan"), 0.0)})
    predictor.update(2.0, {1: (0.1, 0.0)})  # a rejected frame changes nothing
    assert len(predictor._tracks[1]) == 2


def test_default_predictor_is_the_shipped_equivariant_model(scenes):
    predictor = Predictor.from_checkpoint(num_samples=20)
    assert predictor.config.equivariant and predictor.probabilistic
    assert predictor.metadata["data_fingerprint"]["test"] == scenes.fingerprint()  # trained for zara1, tested on it
    histories = scenes.scene(5)[:, :8].numpy()
    order = np.random.default_rng(0).permutation(len(histories))
    a, b = predictor.predict(histories), predictor.predict(histories[order])
    assert np.allclose(a.point[order], b.point, atol=1e-5)  # the tracker's order does not matter
