import numpy as np
import pytest
import torch

from agcnn.data import load_split, make_batch
from agcnn.evaluate import network_forecaster
from agcnn.model import AttentionalGCNN, ModelConfig
from agcnn.predictor import InputError, NonFiniteForecastError, Predictor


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
        out = predictor.predict(scenes.scene(index)[:, :8].numpy())
        origin = batch.origin[0].numpy()  # the evaluator works in each scene's re-centred frame
        assert np.allclose(out.point, reference.point[0].transpose(0, 1).numpy() + origin, atol=1e-5)
        assert np.allclose(out.samples, reference.samples[:, 0].transpose(1, 2).numpy() + origin, atol=1e-5)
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
    torch_predictor = Predictor(model, seed=3, noise="numpy")  # the ONNX backend's draws (numpy by default)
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
    with pytest.raises(ValueError, match="position_scale needs 12 positive"):
        ModelConfig(position_scale=(1.0,) * 11)
    with pytest.raises(ValueError, match="position_scale needs 12 positive"):
        ModelConfig(position_scale=(1.0,) * 11 + (0.0,))


def test_deterministic_predictor_has_no_samples(scenes):
    out = Predictor(_model("deterministic")).predict(scenes.scene(0)[:, :8].numpy())
    assert out.samples is None and out.point.shape == (len(scenes.scene(0)), 12, 2)


def test_predict_rejects_bad_histories():
    predictor = Predictor(_model())
    with pytest.raises(InputError, match=r"must be \(N, 8, 2\)"):
        predictor.predict(np.zeros((3, 7, 2)))
    bad = np.zeros((2, 8, 2))
    bad[1, 3, 0] = np.inf
    with pytest.raises(InputError, match="non-finite"):
        predictor.predict(bad)
    walk = np.stack([0.4 * np.arange(8), np.zeros(8)], -1)[None]
    for value, dtype in ((walk + 1j, "complex128"), (walk > 1, "bool"), (walk.astype(str), "<U")):
        with pytest.raises(InputError, match=f"must hold real numbers, got dtype {dtype}"):
            predictor.predict(value)
    with pytest.raises(InputError, match="not an array of numbers"):
        predictor.predict([walk[0].tolist(), walk[0, :7].tolist()])  # ragged
    with pytest.raises(InputError, match="holds no pedestrian"):
        predictor.predict(np.zeros((0, 8, 2)))
    assert isinstance(InputError(), ValueError) and isinstance(NonFiniteForecastError(), ValueError)


UTM = np.array([333_000.0, 6_250_000.0])  # a UTM-like origin: float32 spacing there is 0.5 m


def test_float32_world_coordinates_are_refused_and_local_ones_taken():
    from agcnn.predictor import RoundedInputError

    predictor = Predictor(_model())
    walk = np.stack([0.4 * np.arange(8), np.zeros(8)], -1)[None]
    with pytest.raises(RoundedInputError, match=r"histories came as float32: at 6250000 m .* 0\.5 m apart.*pass float64"):
        predictor.predict((walk + UTM).astype(np.float32))  # forecasts 1.8 m off, before this check
    local = predictor.predict(walk.astype(np.float32))  # metres from a local origin: float32 holds them exactly enough
    assert np.allclose(local.point, predictor.predict(walk).point, atol=1e-6)
    predictor.predict((walk + [20_000.0, 0.0]).astype(np.float32))  # 2 mm apart at 20 km: taken
    with pytest.raises(RoundedInputError, match="histories came as float32"):  # one float32 scene among float64 ones
        predictor.predict([walk[0] + UTM, (walk[0] + UTM).astype(np.float32)])
    with pytest.raises(RoundedInputError, match="histories came as float32"):  # the same as torch tensors
        predictor.predict([torch.from_numpy(walk[0] + UTM), torch.from_numpy(walk[0] + UTM).float()])
    with pytest.raises(InputError, match="track 1: position must be two finite real numbers"):  # not 1.0, 0.0
        predictor.update(0.0, {1: torch.tensor([True, False]), 2: (1.5, 2.5)})
    with pytest.raises(RoundedInputError, match="came as float32"):  # one track a float32 tensor, 0.2 m off
        predictor.update(0.0, {1: torch.tensor([500123.37, 5400321.71], dtype=torch.float32), 2: (500123.37, 5.4e6)})
    with pytest.raises(InputError, match="histories is not an array of numbers"):  # before: a bare TypeError
        predictor.predict([torch.from_numpy(walk[0]).to(torch.bfloat16)])
    nested = walk[0].tolist()
    nested[3][0] = True  # numpy would read 1.0
    with pytest.raises(InputError, match="histories must hold real numbers, got a bool"):
        predictor.predict([nested])


@pytest.mark.parametrize("backend", ["torch", "onnx"])
def test_world_coordinates_give_the_origin_forecast_shifted(scenes, backend):
    model = _model(step_correlation=0.7)
    predictor = Predictor(model, seed=4, backend=backend)
    history = scenes.scene(100)[:, :8].numpy()
    near = predictor.predict(history)
    predictor.generator.manual_seed(4)
    near = predictor.predict(history)
    predictor.generator.manual_seed(4)
    far = predictor.predict(history + UTM)
    assert far.point.dtype == np.float64
    assert np.abs(far.point - UTM - near.point).max() < 1e-3
    assert np.abs(far.samples - UTM - near.samples).max() < 1e-3
    assert np.allclose(far.position_cov, near.position_cov, rtol=1e-5, atol=1e-6)
    walk = np.stack([UTM[0] + 0.4 * np.arange(8), np.full(8, UTM[1])], -1)[None]  # 1 m/s east: not standing still
    assert np.diff(predictor.predict(walk).point[0, :, 0]).mean() == pytest.approx(
        np.diff(predictor.predict(walk - UTM).point[0, :, 0]).mean(), abs=1e-4)


def _shipped():
    from agcnn.checkpoint import load_checkpoint

    return load_checkpoint("zara1-equivariant-probabilistic")


@pytest.mark.parametrize("backend", ["torch", "onnx"])
def test_absurd_jumps_and_broken_weights_never_give_non_finite_forecasts(backend):
    model, meta = _shipped()
    predictor = Predictor(model, meta, backend=backend)
    walk = np.stack([0.4 * np.arange(8), np.zeros(8)], -1)
    raised = []
    for jump in (200.0, 500.0, 5000.0, 1e6):
        history = np.stack([walk, walk + [0.0, 2.0]])
        history[0, -1, 0] += jump
        try:
            out = predictor.predict(history)
        except NonFiniteForecastError as error:
            assert "is not finite" in str(error)
            raised.append(jump)
            continue
        for array in (out.point, out.samples, out.raw, out.step_cov, out.position_cov):
            assert np.isfinite(array).all()
    assert 500.0 in raised  # its position_cov overflows float32 (it came back as inf before)
    broken = AttentionalGCNN(model.config)
    broken.load_state_dict({k: v.float().fill_(np.nan) if v.is_floating_point() else v
                            for k, v in model.state_dict().items()})
    with pytest.raises(NonFiniteForecastError, match=r"pedestrian\(s\) \[0, 1\] of 2"):
        Predictor(broken, backend=backend).predict(np.stack([walk, walk + 1.0]))


def test_default_predictor_is_the_shipped_heading_model_and_ignores_track_order(scenes):
    predictor = Predictor.from_checkpoint(num_samples=20)
    config = predictor.config
    assert config.equivariant and config.frame == "heading" and predictor.probabilistic
    assert config.sampler == "design" and config.position_tail is not None  # both fitted on zara1's training split
    assert predictor.metadata["data_fingerprint"]["test"] == scenes.fingerprint()  # trained for zara1, tested on it
    histories = scenes.scene(5)[:, :8].numpy()
    order = np.random.default_rng(0).permutation(len(histories))
    a, b = predictor.predict(histories), predictor.predict(histories[order])
    assert np.allclose(a.point[order], b.point, atol=1e-5)  # the tracker's order does not matter
    assert np.allclose(a.samples[:, order], b.samples, atol=1e-5)  # nor for the design's joint samples


def test_predict_cli_writes_nothing_for_a_non_finite_forecast(tmp_path, capsys):
    from conftest import write_rows

    from agcnn.cli import main

    rows = [(10 * f, p, 0.4 * f + (1e5 if (p == 1 and f == 7) else 0.0), float(p)) for f in range(8) for p in (1, 2)]
    scene = write_rows(tmp_path / "jump.txt", rows)  # a 100 km jump in the last observed frame
    assert main(["predict", "--input", str(scene), "--out", str(tmp_path / "out")]) == 2
    assert "agcnn predict: error: the forecast of pedestrian(s)" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["jump.txt"]  # no CSV, JSON or PNG with NaN in it


def test_one_neighbour_weighs_the_same_at_any_distance():
    """NPA's softmax runs over the other pedestrians only (the paper's definition, README "Near Pedestrian
    Attention"): one neighbour gets weight 1 at 3 m and at 40 m alike, and the lone walker's forecast moves."""
    predictor = Predictor.from_checkpoint("zara1-heading-probabilistic")
    walker = np.stack([0.4 * np.arange(8), np.zeros(8)], -1)[None]  # 1 m/s east
    alone = predictor.predict(walker).point[0, -1]
    ends = [predictor.predict(np.concatenate([walker, np.stack([np.zeros(8), np.full(8, d)], -1)[None]])).point[0, -1]
            for d in (3.0, 40.0)]
    assert np.abs(ends[0] - ends[1]).max() < 1e-4
    assert 0.3 < np.linalg.norm(ends[0] - alone) < 0.5


def test_the_errors_and_warnings_the_readme_names_import_from_the_package():
    import agcnn
    from agcnn import predictor

    for name in ("InputError", "RoundedInputError", "NonFiniteForecastError", "GapWarning", "TrackJumpWarning"):
        assert getattr(agcnn, name) is getattr(predictor, name) and name in agcnn.__all__
