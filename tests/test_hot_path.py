"""The per-call path of ``Predictor`` on ONNX Runtime: numpy standard normals with the distributions of
``gaussian.standard_normal``, no PyTorch per call, cheap but exact validation, results built when read."""

import math
import os
import sys

import numpy as np
import pytest
import torch

from agcnn.gaussian import quantizer, standard_normal
from agcnn.model import AttentionalGCNN, ModelConfig
from agcnn.predictor import InputError, NonFiniteForecastError, NumpyGenerator, Prediction, Predictor, all_finite, numpy_normal

HEADING = ModelConfig(equivariant=True, frame="heading", uncertainty="positions", sampler="quantized", width=8)
WALKERS = np.stack([np.stack([0.4 * np.arange(8) + x, np.full(8, y)], -1) for x, y in ((0, 0), (1, 2), (-3, 1))])


def _model(config: ModelConfig | None = None) -> AttentionalGCNN:
    torch.manual_seed(4)
    return AttentionalGCNN(config or ModelConfig()).eval()


def test_numpy_mc_draws_are_pcg64_standard_normals():
    draws = numpy_normal(NumpyGenerator(5).rng, 4000, (12, 3, 2), "mc")
    assert draws.dtype == np.float32 and draws.shape == (4000, 12, 3, 2)
    assert np.array_equal(draws, np.random.Generator(np.random.PCG64(5)).standard_normal(draws.shape, np.float32))
    flat = draws.reshape(-1, 2).astype(np.float64)
    assert np.abs(flat.mean(0)).max() < 5 / math.sqrt(len(flat))  # 5 σ of the mean
    assert np.abs(np.cov(flat.T) - np.eye(2)).max() < 5 * math.sqrt(2 / len(flat))
    assert abs(float(np.mean(flat**4)) - 3.0) < 0.05  # the normal's fourth moment, not just any unit variance


def test_numpy_generator_seeds_and_restores_like_torch_generator():
    generator = NumpyGenerator(1)
    state = generator.get_state()
    first = generator.rng.standard_normal(5)
    assert not np.array_equal(first, generator.rng.standard_normal(5))
    assert np.array_equal(generator.set_state(state).rng.standard_normal(5), first)
    assert np.array_equal(generator.manual_seed(1).rng.standard_normal(5), first)


def test_numpy_quantized_draws_are_the_torch_design_turned_by_one_angle():
    design = quantizer(20).double().numpy()
    rng = NumpyGenerator(0).rng
    angles = []
    for _ in range(200):
        draws = numpy_normal(rng, 20, (12, 4, 2), "quantized", design)
        assert draws.shape == (20, 1, 1, 2)  # one design for every step and pedestrian: EndToEnd broadcasts it
        points = draws[:, 0, 0].astype(np.float64)
        angle = math.atan2(points[0, 1], points[0, 0]) - math.atan2(design[0, 1], design[0, 0])
        turn = np.array([[math.cos(angle), math.sin(angle)], [-math.sin(angle), math.cos(angle)]])
        assert np.abs(points - design @ turn).max() < 1e-6  # every point turned by that one angle
        angles.append(angle)
    assert abs(np.mean(np.cos(angles))) < 0.25 and abs(np.mean(np.sin(angles))) < 0.25  # uniform: 1/√200 ≈ 0.07
    torch_points = standard_normal(20, (12, 4, 2), "quantized", torch.Generator().manual_seed(0))[:, 0, 0].double()
    radii = np.sort(np.linalg.norm(points, axis=-1))
    assert np.allclose(radii, np.sort(torch_points.norm(dim=-1).numpy()), atol=1e-6)  # the same design points
    with pytest.raises(ValueError, match=r"needs its \(20, 2\) design"):
        numpy_normal(rng, 20, (12, 4, 2), "quantized")


def _torch_calls(fn) -> list[str]:
    """The PyTorch functions (Python or C) that ``fn()`` calls."""
    seen = []

    def profile(frame, event, arg):
        if event == "call" and f"{os.sep}torch{os.sep}" in frame.f_code.co_filename:
            seen.append(frame.f_code.co_name)
        elif event == "c_call":
            owner = getattr(arg, "__self__", None)
            names = (getattr(arg, "__module__", None) or "", type(owner).__module__, getattr(owner, "__name__", ""))
            if any(str(name).startswith("torch") for name in names):
                seen.append(repr(arg))

    sys.setprofile(profile)
    try:
        fn()
    finally:
        sys.setprofile(None)
    return seen


@pytest.mark.parametrize("config", [ModelConfig(), ModelConfig(step_correlation=0.5), HEADING,
                                    ModelConfig(head="deterministic")], ids=["mc", "ar1", "quantized", "deterministic"])
def test_onnx_predict_and_update_call_no_pytorch(config):
    predictor = Predictor(_model(config), backend="onnx", time_step=0.4)
    predictor.predict(WALKERS)  # warm: first calls may import or cache
    assert _torch_calls(lambda: predictor.predict(WALKERS)) == []
    assert _torch_calls(lambda: predictor.predict(WALKERS.astype(np.float32).tolist())) == []
    for frame in range(8):
        detections = {f"w{i}": tuple(WALKERS[i, frame]) for i in range(3)}
        calls = _torch_calls(lambda d=detections, f=frame: [p.point for p in predictor.update(0.4 * f, d).values()])
        assert calls == []
    assert set(predictor.update(3.2, {"w0": (3.2, 0.0)})) == {"w0", "w1", "w2"}  # the others coasted


@pytest.mark.parametrize("config", [ModelConfig(step_correlation=0.7), HEADING, ModelConfig(uncertainty="positions"),
                                    ModelConfig(step_correlation=0.7, sampler="quantized")],
                         ids=["ar1", "quantized", "positions-mc", "ar1-quantized"])
def test_onnx_samples_from_broadcast_normals_match_torch(config):
    """(K, 1, N, 2) and (K, 1, 1, 2) normals go through the ONNX file as through PyTorch."""
    model = _model(config)
    onnx, eager = Predictor(model, seed=2, backend="onnx"), Predictor(model, seed=2, noise="numpy")
    for count in (1, 3):
        a, b = onnx.predict(WALKERS[:count] + 100.0), eager.predict(WALKERS[:count] + 100.0)
        assert np.abs(a.samples - b.samples).max() < 1e-4 and np.abs(a.point - b.point).max() < 1e-4  # float32


def test_quantized_samples_are_the_design_in_each_position_gaussian():
    """Whitened by a pedestrian's position Gaussian, its K samples are the design turned by the scene's angle."""
    predictor = Predictor(_model(HEADING), backend="onnx", seed=3)
    out = predictor.predict(WALKERS)
    cov, mean = out.position_cov, out.point  # (N, T, 2, 2), (N, T, 2)
    factor = np.linalg.cholesky(cov)
    white = np.linalg.solve(factor[None], (out.samples - mean[None])[..., None])[..., 0]  # (K, N, T, 2)
    assert np.abs(white - white[:, :1, :1]).max() < 1e-3  # one latent for every pedestrian and step
    radii = np.sort(np.linalg.norm(white[:, 0, 0], axis=-1))
    assert np.allclose(radii, np.sort(np.linalg.norm(quantizer(20).numpy(), axis=-1)), atol=1e-3)


def test_qmc_keeps_torch_noise_and_numpy_noise_refuses_it():
    predictor = Predictor(_model(), sampler="qmc", backend="onnx")
    assert predictor.noise == "torch" and isinstance(predictor.generator, torch.Generator)
    assert predictor.predict(WALKERS).samples.shape == (20, 3, 12, 2)
    with pytest.raises(ValueError, match="qmc sampler draws with PyTorch"):
        Predictor(_model(), sampler="qmc", noise="numpy")
    with pytest.raises(ValueError, match="unknown noise"):
        Predictor(_model(), noise="cupy")


def test_same_seed_same_forecast_and_reseeding_repeats_it():
    a, b = Predictor(_model(), backend="onnx", seed=9), Predictor(_model(), backend="onnx", seed=9)
    first = a.predict(WALKERS)
    assert np.array_equal(first.samples, b.predict(WALKERS).samples)
    assert not np.array_equal(first.samples, a.predict(WALKERS).samples)
    a.generator.manual_seed(9)
    assert np.array_equal(first.samples, a.predict(WALKERS).samples)


def test_input_is_read_not_copied_or_written():
    predictor = Predictor(_model(), backend="onnx")
    history = WALKERS.copy()
    history.flags.writeable = False  # a caller's read-only buffer (both backends take it)
    expected = predictor.predict(WALKERS).point
    for backend in ("onnx", "torch"):
        out = Predictor(_model(), backend=backend).predict(history)
        assert np.abs(out.point - expected).max() < 1e-5
    assert np.array_equal(history, WALKERS)
    strided = np.ascontiguousarray(WALKERS.transpose(1, 0, 2)).transpose(1, 0, 2)  # not C-contiguous
    assert np.abs(predictor.predict(strided).point - expected).max() < 1e-5


def test_all_finite_is_exact_where_the_sum_overflows():
    assert all_finite(np.full((3, 8, 2), 1e308))  # the sum is inf, every number finite
    assert not all_finite(np.array([1.0, np.nan])) and not all_finite(np.array([1e308, 1e308, -np.inf]))


def test_finite_flags_exactly_the_pedestrians_past_the_bounds():
    raw = np.zeros((12, 3, 5), dtype=np.float32)
    point = np.full((3, 12, 2), 1e308)  # finite world coordinates whose sum overflows
    assert Prediction(point=point, raw=raw).finite().tolist() == [True, True, True]
    raw[:, 1, 2] = 40.0  # σx = e^40 at every step: (12 e^40)² ≈ 8e36 < COVARIANCE_LIMIT (1e37)
    assert Prediction(point=point, raw=raw).finite().tolist() == [True, True, True]
    raw[:, 1, 2] = 41.0  # (12 e^41)² ≈ 5.4e37: counts as not finite, that pedestrian only
    assert Prediction(point=point, raw=raw).finite().tolist() == [True, False, True]
    samples = np.zeros((20, 3, 12, 2))
    samples[4, 2, 7, 1] = np.nan
    raw[:, 1, 2] = 0.0
    assert Prediction(point=point, samples=samples, raw=raw).finite().tolist() == [True, True, False]


def test_forecasts_are_the_scene_rows_built_on_reading():
    predictor = Predictor(_model(), backend="onnx", time_step=0.4)
    for frame in range(8):
        out = predictor.update(0.4 * frame, {f"w{i}": tuple(WALKERS[i, frame]) for i in (2, 0, 1)})
    assert list(out) == ["w2", "w0", "w1"] and len(out) == 3 and "w0" in out and "w9" not in out
    assert out.scene is not None and out.scene.point.shape == (3, 12, 2)
    track = out["w0"]
    assert track is out["w0"] and np.array_equal(track.point, out.scene.point[1:2])
    assert "position_cov" not in out.scene.__dict__  # nothing computed before it is read
    assert np.array_equal(track.position_cov, out.scene.position_cov[1:2])  # the scene's, computed once
    assert np.array_equal(out["w1"].samples, out.scene.samples[:, 2:3]) and out == dict(out.items())
    with pytest.raises(KeyError):
        out["w9"]


def test_the_graph_check_is_the_sum_of_every_number_and_old_files_without_it_still_work(tmp_path):
    from agcnn.export import EndToEnd, OnnxForecaster, _describe, _export, export_onnx

    model = _model(ModelConfig(step_correlation=0.5))
    normal = np.random.default_rng(0).standard_normal((20, 12, 3, 2)).astype(np.float32)
    session = OnnxForecaster(export_onnx(model, tmp_path / "new.onnx"))
    (path, samples, raw), check = session.run_checked(WALKERS, normal)
    spread = np.exp(raw[..., 2:4].astype(np.float64)).max(axis=(1, 2)).sum()  # Σ_t max σ_t
    expected = WALKERS.sum() + path.sum() + samples.sum() + raw.astype(np.float64).sum() + math.log(1e37**0.5 - spread)
    assert session.checked and check == pytest.approx(expected, rel=1e-9, abs=1e-6)
    jump = WALKERS.copy()
    jump[0, -1, 0] += 1e5  # its covariance overflows: the bound makes the check infinite
    assert not math.isfinite(session.run_checked(jump, normal)[1])
    axes = {"positions": {0: "N"}, "normal": {0: "K", 2: "N"}, "path": {0: "N"}, "samples": {0: "K", 1: "N"},
            "raw": {1: "N"}}  # a file exported before the check
    old = _describe(_export(EndToEnd(model), (torch.from_numpy(WALKERS), torch.from_numpy(normal)),
                            tmp_path / "old.onnx", ["positions", "normal"], ["path", "samples", "raw"], axes),
                    model, False, None)  # its metadata, as every file agcnn export wrote since has
    predictor = Predictor(model, backend="onnx", onnx_path=old)
    assert not predictor._onnx.checked and predictor.predict(WALKERS).samples.shape == (20, 3, 12, 2)
    with pytest.raises(InputError, match="non-finite"):
        predictor.predict(np.where(WALKERS > 2, np.nan, WALKERS))
    with pytest.raises(NonFiniteForecastError, match="of 3 is not finite"):
        predictor.predict(jump)


def test_reversed_and_strided_views_are_forecast_as_their_copies():
    """numpy views with negative or odd strides (``h[::-1]``, ``np.flip``) are valid input (before: a ValueError
    from torch.from_numpy on the PyTorch backend)."""
    predictor = Predictor(AttentionalGCNN(ModelConfig(head="deterministic")).eval())
    wide = np.concatenate([WALKERS, WALKERS + 5.0], axis=2)[..., ::2]  # every other column: a strided view
    for view in (WALKERS[::-1], np.flip(WALKERS, axis=1), wide):
        assert np.array_equal(predictor.predict(view).point, predictor.predict(view.copy()).point)


def test_an_onnx_file_of_another_model_is_refused(tmp_path):
    """A file exported from other weights or another config would forecast for that model, silently (before: a
    zara1 Predictor handed eth's file gave eth's forecast, 0.2-0.5 m away)."""
    from agcnn.export import export_onnx

    torch.manual_seed(0)
    model = AttentionalGCNN(ModelConfig()).eval()
    torch.manual_seed(1)
    other_weights = AttentionalGCNN(ModelConfig()).eval()
    path = export_onnx(model, tmp_path / "model.onnx")
    assert Predictor(model, backend="onnx", onnx_path=path).predict(WALKERS).samples.shape == (20, 3, 12, 2)
    with pytest.raises(ValueError, match="holds other weights than this model"):
        Predictor(other_weights, backend="onnx", onnx_path=path)
    other_config = AttentionalGCNN(ModelConfig(step_correlation=0.5)).eval()
    other_config.load_state_dict(model.state_dict())
    with pytest.raises(ValueError, match="exported from another model: its agcnn\\.model_config differs "
                                         "in step_correlation"):
        Predictor(other_config, backend="onnx", onnx_path=path)


def test_an_onnx_file_whose_graph_is_not_the_models_is_refused(tmp_path):
    """Metadata can be removed, or copied onto altered weights or a forged check (a reviewer's files: another
    model's file without metadata gave a path 0.60 m off, a weight times 1.5 under the real metadata 0.57 m off, a
    NaN weight with a constant check a NaN forecast; each was accepted)."""
    import onnx
    from onnx import numpy_helper

    from agcnn.export import export_onnx

    model = _model()
    path = export_onnx(model, tmp_path / "model.onnx")
    proto = onnx.load(str(path))
    del proto.metadata_props[:]
    onnx.save(proto, str(tmp_path / "bare.onnx"))
    with pytest.raises(ValueError, match=r"bare\.onnx lacks agcnn's metadata"):
        Predictor(model, backend="onnx", onnx_path=tmp_path / "bare.onnx")

    def altered(name, change):
        proto = onnx.load(str(path))
        largest = max(proto.graph.initializer, key=lambda t: numpy_helper.to_array(t).size)
        largest.CopyFrom(numpy_helper.from_array(change(numpy_helper.to_array(largest).copy()), largest.name))
        onnx.save(proto, str(tmp_path / name))
        return tmp_path / name

    with pytest.raises(ValueError, match=r"scaled.onnx does not compute this model's forecast: on a probe scene its "
                                         r"path differs by"):
        Predictor(model, backend="onnx", onnx_path=altered("scaled.onnx", lambda w: 1.5 * w))
    with pytest.raises(ValueError, match=r"nan\.onnx does not compute this model's forecast"):
        Predictor(model, backend="onnx", onnx_path=altered("nan.onnx", lambda w: np.where(
            np.arange(w.size).reshape(w.shape) == 0, np.nan, w)))
    forged = onnx.load(str(path))  # the model's own weights, its check replaced by a constant: always finite
    for node in forged.graph.node:
        node.output[:] = ["unused_check" if o == "check" else o for o in node.output]
    forged.graph.node.append(onnx.helper.make_node("Constant", [], ["check"], value=onnx.helper.make_tensor(
        "forged", onnx.TensorProto.DOUBLE, [], [0.0])))
    onnx.save(forged, str(tmp_path / "forged.onnx"))
    with pytest.raises(ValueError, match=r"forged\.onnx: its check output is finite for a non-finite input"):
        Predictor(model, backend="onnx", onnx_path=tmp_path / "forged.onnx")
    Predictor(model, backend="onnx", onnx_path=path).predict(WALKERS)  # its own file is taken


def test_onnx_backend_switches_to_the_sparse_pytorch_graph_for_large_crowds():
    """Above ``SPARSE_ABOVE`` pedestrians the exported (dense) graph is not run: the forecast is the PyTorch
    backend's sparse one for the same numpy normals, and ONNX Runtime is not called; small scenes stay on ORT."""
    from agcnn.benchmarks.scaling import crowd
    from agcnn.graph import SPARSE_ABOVE

    model = _model()
    onnx = Predictor(model, backend="onnx", time_step=0.4, seed=3)
    torch_backend = Predictor(model, backend="torch", time_step=0.4, seed=3, noise="numpy")
    runs = []
    original = onnx._onnx.run_checked
    onnx._onnx.run_checked = lambda *a: runs.append(len(a[0])) or original(*a)
    large = crowd(SPARSE_ABOVE + 6)
    got, want = onnx.predict(large), torch_backend.predict(large)
    assert runs == [] and np.array_equal(got.point, want.point) and np.array_equal(got.samples, want.samples)
    assert _torch_calls(lambda: onnx.predict(WALKERS)) == [] and runs == [len(WALKERS)]


def test_runtime_floor_times_both_runtimes_and_the_report_states_it():
    from agcnn.benchmarks.latency import format_benchmark, runtime_floor

    floor = runtime_floor(repeats=5)
    assert set(floor) == {"onnxruntime_one_node", "numpy_one_op"}
    for timing in floor.values():
        assert 0 < timing["median_ms"] < 1e3 and 0 < timing["interleaved"]["median_ms"] < 1e3
    text = format_benchmark({"models": {}, "peak_rss_mib": 1.0, "runtime_floor": floor})
    one_node = floor["onnxruntime_one_node"]
    assert (f"takes {one_node['median_ms']:.3f} ms in the tight loop and "
            f"{one_node['interleaved']['median_ms']:.3f} ms interleaved") in text


def test_optimised_node_count_is_what_onnx_runtime_runs(tmp_path):
    import onnx

    from agcnn.benchmarks.latency import optimised_nodes
    from agcnn.export import export_onnx

    path = export_onnx(_model(ModelConfig(head="deterministic")), tmp_path / "model.onnx", 20)
    exported = onnx.load(str(path)).graph.node
    count = optimised_nodes(path)
    convs = sum(node.op_type == "Conv" for node in exported)  # ST-GCNN's and TXP-CNN's: none folds away
    assert convs >= 7 and convs <= count < len(exported)  # fusions and folding remove nodes
    assert [p.name for p in tmp_path.iterdir()] == ["model.onnx"]  # nothing written beside the model


def test_exporting_the_default_design_model_traces_without_warnings(tmp_path):
    import warnings

    from agcnn.checkpoint import DEFAULT_MODEL, load_checkpoint
    from agcnn.export import export_onnx

    model, _ = load_checkpoint(DEFAULT_MODEL)
    with warnings.catch_warnings():
        warnings.simplefilter("error", torch.jit.TracerWarning)  # a user reads one as a broken export
        export_onnx(model, tmp_path / "model.onnx", 20)


def test_the_exported_file_describes_itself_well_enough_to_run_without_agcnn(tmp_path, capsys):
    import json

    import onnxruntime as ort

    from agcnn.cli import main

    assert main(["export", "--format", "onnx", "--out", str(tmp_path / "model.onnx")]) == 0
    session = ort.InferenceSession(str(tmp_path / "model.onnx"), providers=["CPUExecutionProvider"],
                                   disabled_optimizers=["NchwcTransformer"])  # the README's snippet
    meta = session.get_modelmeta().custom_metadata_map
    assert float(meta["agcnn.time_step"]) == 0.4 and "design points (K, 1, 1, 2) float32" in meta["agcnn.interface"]
    # every fixed size is a number in the file's shape information (the exporter had left samples' as names)
    assert [o.shape for o in session.get_outputs()] == [["N", 12, 2], ["K", "N", 12, 2], [12, "N", 5], []]
    design = np.asarray(json.loads(meta["agcnn.model_config"])["sample_design"], np.float32)[:, None, None, :]
    histories = WALKERS + np.array([333_000.0, 6_250_000.0])  # UTM-sized: the file takes float64
    path, samples, raw, check = session.run(None, {"positions": histories, "normal": design})
    want = Predictor.from_checkpoint(backend="onnx", num_samples=len(design)).predict(histories)
    assert np.isfinite(check) and np.array_equal(path, want.point) and np.array_equal(samples, want.samples)
    # raw, read as the interface says for this model (each position's Gaussian, position_scale 1 here), gives
    # Predictor's position covariances
    assert "each future position's Gaussian" in meta["agcnn.interface"] and "N >= 1" in meta["agcnn.interface"]
    sx, sy, rho = np.exp(raw[..., 2]), np.exp(raw[..., 3]), np.tanh(raw[..., 4])  # (T, N)
    cov = np.stack([np.stack([sx * sx, rho * sx * sy], -1), np.stack([rho * sx * sy, sy * sy], -1)], -2)
    scale = json.loads(meta["agcnn.model_config"]).get("position_scale")
    cov = cov * (1.0 if scale is None else np.asarray(scale)[:, None, None, None])
    assert np.allclose(cov.transpose(1, 0, 2, 3), want.position_cov, rtol=1e-4, atol=1e-7)
    default = ort.InferenceSession(str(tmp_path / "model.onnx"), providers=["CPUExecutionProvider"])
    other_path, other_samples, _, _ = default.run(None, {"positions": histories, "normal": design})
    assert np.abs(other_path - want.point).max() < 1e-5 and np.abs(other_samples - want.samples).max() < 1e-5
    # exported for another count than the design's points, the file reads standard normals, and says so (before: its
    # config's design points were all it named, and fed to it they gave samples up to 86 m from Predictor's)
    assert main(["export", "--format", "onnx", "--samples", "12", "--out", str(tmp_path / "twelve.onnx")]) == 0
    assert "drawing 12 samples from the quantized design" in capsys.readouterr().err
    twelve = ort.InferenceSession(str(tmp_path / "twelve.onnx"), providers=["CPUExecutionProvider"])
    interface = twelve.get_modelmeta().custom_metadata_map["agcnn.interface"]
    assert "standard normals (K, T_pred, N, 2)" in interface and "not agcnn.model_config's sample_design" in interface


def test_predictor_sessions_run_without_the_nchwc_layout(tmp_path):
    """ONNX Runtime ignores an unknown name in disabled_optimizers: check the graph it runs has no NCHWc reorders."""
    import onnx

    from agcnn.checkpoint import DEFAULT_MODEL, load_checkpoint
    from agcnn.export import export_onnx, open_session

    model, _ = load_checkpoint(DEFAULT_MODEL)
    path = export_onnx(model, tmp_path / "model.onnx", 20)
    open_session(path, optimised_copy=tmp_path / "ours.onnx")
    ours = {node.op_type for node in onnx.load(str(tmp_path / "ours.onnx")).graph.node}
    assert "Conv" in ours and not {"ReorderInput", "ReorderOutput"} & ours


def test_a_deterministic_export_describes_its_single_output(tmp_path):
    import onnxruntime as ort

    from agcnn.export import export_onnx

    export_onnx(_model(ModelConfig(head="deterministic")), tmp_path / "model.onnx")
    meta = ort.InferenceSession(str(tmp_path / "model.onnx"), providers=["CPUExecutionProvider"]).get_modelmeta()
    assert meta.custom_metadata_map["agcnn.interface"].startswith("positions (N, T_obs, 2) float64 world positions -> path")
    assert "agcnn.time_step" not in meta.custom_metadata_map  # a bare model knows no time step


def test_a_quantized_export_says_how_predictor_draws_for_it(tmp_path):
    import onnxruntime as ort

    from agcnn.export import export_onnx

    export_onnx(_model(HEADING), tmp_path / "model.onnx")
    meta = ort.InferenceSession(str(tmp_path / "model.onnx"), providers=["CPUExecutionProvider"]).get_modelmeta()
    assert ("for this sampler 'quantized' agcnn's Predictor feeds it the K k-means centres"
            in meta.custom_metadata_map["agcnn.interface"])
