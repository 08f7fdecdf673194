"""The heavy position tail: (1 − ε) N(μ, Σ) + ε N(μ, k² Σ), fitted after training, in the density and its regions."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from agcnn.gaussian import gaussian_nll, region_probability, region_radius2, tail_mixture_nll
from agcnn.model import AttentionalGCNN, ModelConfig

HEADING = ModelConfig(equivariant=True, frame="heading", uncertainty="positions", sampler="quantized", width=8)


def test_mixture_nll_matches_the_hand_computed_density():
    cov = torch.tensor([[4.0, 0.0], [0.0, 1.0]], dtype=torch.float64)  # σx 2, σy 1: det 4
    residual = torch.tensor([2.0, 1.0], dtype=torch.float64)  # Mahalanobis² 1 + 1 = 2
    weight, scale = 0.2, 3.0
    core = math.exp(-1.0) / (2 * math.pi * 2.0)
    wide = math.exp(-1.0 / 9) / (2 * math.pi * 2.0 * 9)
    expected = -math.log((1 - weight) * core + weight * wide)
    assert float(tail_mixture_nll(residual, cov, (weight, scale))) == pytest.approx(expected, rel=1e-12)
    # a vanishing tail is the Gaussian, up to log(1 − ε)
    tiny = float(tail_mixture_nll(residual, cov, (1e-12, scale)))
    assert tiny == pytest.approx(float(gaussian_nll(residual, cov)), abs=1e-9)
    # far out the tail caps the penalty: 100 σ costs about 5000 nats as a Gaussian, a few dozen with the tail
    far = torch.tensor([200.0, 0.0], dtype=torch.float64)
    assert float(gaussian_nll(far, cov)) > 4000 and float(tail_mixture_nll(far, cov, (weight, scale))) < 600


def test_region_radius_inverts_the_mixture_radial_cdf():
    assert region_radius2(region_probability(2.0)) == pytest.approx(4.0)
    assert region_radius2(region_probability(1.0)) == pytest.approx(1.0)
    weight, scale = 0.05, 3.0
    for probability in (0.3935, 0.8647, 0.99):
        r2 = region_radius2(probability, (weight, scale))
        held = (1 - weight) * (1 - math.exp(-r2 / 2)) + weight * (1 - math.exp(-r2 / (2 * scale**2)))
        assert held == pytest.approx(probability, abs=1e-10)
        assert r2 > region_radius2(probability)  # a tail widens every region
    # Monte Carlo: the share of mixture draws inside the 86.5 % radius
    generator = torch.Generator().manual_seed(0)
    draws = torch.randn(200_000, 2, generator=generator)
    wide = torch.rand(200_000, generator=generator) < weight
    draws[wide] *= scale
    inside = float(((draws**2).sum(-1) <= region_radius2(0.8647, (weight, scale))).double().mean())
    assert inside == pytest.approx(0.8647, abs=0.003)
    with pytest.raises(ValueError, match="probability"):
        region_radius2(1.0)


def test_tail_config_is_validated_and_survives_a_checkpoint(tmp_path):
    from agcnn.checkpoint import load_checkpoint, save_atomic

    for bad in ((0.0, 3.0), (1.0, 3.0), (0.1, 1.0), (0.1, math.inf), (0.1, 1e200), (0.1,), "ab", (float("nan"), 2.0)):
        with pytest.raises(ValueError, match="position_tail"):
            replace(HEADING, position_tail=bad)
    with pytest.raises(ValueError, match="probabilistic head"):
        ModelConfig(head="deterministic", position_tail=(0.1, 3.0))
    model = AttentionalGCNN(replace(HEADING, position_tail=(0.04, 3.1)))
    save_atomic({"model_config": {**model.config.to_dict(), "position_tail": [0.04, 3.1]},
                 "model": model.state_dict()}, tmp_path / "t.pt")
    assert load_checkpoint(tmp_path / "t.pt")[0].config.position_tail == (0.04, 3.1)


def _planted_tail_model(config: ModelConfig) -> AttentionalGCNN:
    torch.manual_seed(0)
    return AttentionalGCNN(config).eval()


def test_fit_recovers_a_planted_tail_and_the_evaluator_uses_it(data_root, monkeypatch):
    """Residuals drawn from a known mixture around a frozen model's Gaussians: the fit finds its (ε, k); the
    evaluator's position NLL and coverage then follow the mixture, its samples do not move."""
    from agcnn import evaluate as evaluation
    from agcnn.data import load_split
    from agcnn.evaluate import evaluate, fit_position_tail, network_forecaster, with_calibration

    scenes = load_split(data_root, "zara1", "val")
    model = _planted_tail_model(HEADING)
    planted = (0.1, 4.0)
    real = evaluation.log_det_and_mahalanobis

    def mixture_draws(residual, cov):  # replace each true residual's Mahalanobis² by a seeded mixture draw
        log_det, maha2 = real(residual, cov)
        generator = torch.Generator().manual_seed(1)
        radius2 = (torch.randn(*maha2.shape, 2, generator=generator, dtype=torch.float64) ** 2).sum(-1)
        wide = torch.rand(maha2.shape, generator=generator, dtype=torch.float64) < planted[0]
        return log_det, torch.where(wide, radius2 * planted[1] ** 2, radius2)

    monkeypatch.setattr(evaluation, "log_det_and_mahalanobis", mixture_draws)
    tail, fit = fit_position_tail(model, scenes, steps=400, pedestrians=10**6)
    monkeypatch.undo()
    assert tail[0] == pytest.approx(planted[0], abs=0.02) and tail[1] == pytest.approx(planted[1], rel=0.08)
    assert fit["train_position_nll_after"] < fit["train_position_nll_before"]
    assert fit_position_tail(model, scenes, steps=50, pedestrians=500)[0] == \
        fit_position_tail(model, scenes, steps=50, pedestrians=500)[0]  # seeded

    tailed = with_calibration(model, position_tail=tail)
    plain_out = evaluate(network_forecaster(model), scenes, (0,))
    tail_out = evaluate(network_forecaster(tailed), scenes, (0,))
    assert tail_out["bon_ped_ade"] == plain_out["bon_ped_ade"] and tail_out["ade"] == plain_out["ade"]
    assert tail_out["position_nll"] != plain_out["position_nll"]
    # coverage counts the truths inside the mixture's 86.5 % region, a radius² above 4, at every step
    maha2, _, radii = evaluation._position_mahalanobis(network_forecaster(tailed, num_samples=0), scenes)
    assert radii[1] == pytest.approx(region_radius2(region_probability(2.0), tail)) and radii[1] > 4.0
    for step in range(1, 13):
        inside = float((maha2[:, step - 1] <= radii[1]).double().mean())
        assert tail_out[f"coverage_2sigma@{step}"] == pytest.approx(inside)
        assert plain_out[f"coverage_2sigma@{step}"] == pytest.approx(float((maha2[:, step - 1] <= 4.0).double().mean()))
    with pytest.raises(ValueError, match="position_scale"):
        fit_position_tail(with_calibration(model, position_scale=(2.0,) * 12), scenes)


def test_recalibrated_scales_follow_the_tail_region(data_root):
    """coverage_scales of a tailed model put the mixture's 86.5 % region, not the 2σ ellipse, at the quantile."""
    from agcnn.data import load_split
    from agcnn.evaluate import coverage_scales, evaluate, network_forecaster, with_calibration

    scenes = load_split(data_root, "zara1", "val")
    tailed = with_calibration(_planted_tail_model(HEADING), position_tail=(0.1, 4.0))
    scales = coverage_scales(tailed, scenes)
    recalibrated = evaluate(network_forecaster(with_calibration(tailed, position_scale=tuple(scales.tolist())),
                                               num_samples=0), scenes, (0,))
    for step in range(1, 13):  # fitted on these scenes: each step's region then holds its nominal share
        assert recalibrated[f"coverage_2sigma@{step}"] == pytest.approx(region_probability(2.0), abs=0.01)


def test_prediction_log_density_is_the_mixture_in_both_backends():
    from agcnn.predictor import Predictor

    model = _planted_tail_model(replace(HEADING, position_tail=(0.05, 3.0)))
    plain = _planted_tail_model(HEADING)
    generator = np.random.default_rng(0)
    history = 1e5 + np.cumsum(0.4 + 0.05 * generator.standard_normal((3, 8, 2)), axis=1)  # far from the origin
    out = Predictor(model, backend="torch").predict(history)
    onnx_out = Predictor(model, backend="onnx").predict(history)
    gauss = Predictor(plain, backend="torch").predict(history)
    truth = out.point + 0.3
    density = out.position_log_density(truth)
    assert density.shape == (3, 12)
    assert np.allclose(density, onnx_out.position_log_density(truth), atol=1e-3)
    cov = torch.from_numpy(out.position_cov)
    expected = -tail_mixture_nll(torch.from_numpy(truth - out.point), cov, (0.05, 3.0)).numpy()
    assert np.allclose(density, expected)
    assert np.allclose(gauss.position_log_density(truth), -gaussian_nll(torch.from_numpy(truth - gauss.point), cov).numpy())
    assert np.allclose(out.samples, gauss.samples)  # the samples are the core's
    assert np.allclose(out.track(1).position_log_density(truth[1:2]), density[1:2])
    assert out.region_radius2() == pytest.approx(region_radius2(region_probability(2.0), (0.05, 3.0)))
    assert gauss.region_radius2() == pytest.approx(4.0) and gauss.region_radius2(region_probability(1.0)) == 1.0
    with pytest.raises(ValueError, match="shape"):
        out.position_log_density(truth[:, :3])


def test_predict_writes_the_shipped_default_tail_beside_its_covariances(tmp_path):
    import json

    from agcnn.checkpoint import DEFAULT_MODEL, load_checkpoint
    from agcnn.cli import main

    assert main(["predict", "--out", str(tmp_path / "demo")]) == 0  # the built-in demo scene, the default model
    summary = json.loads((tmp_path / "demo.json").read_text())
    weight, scale = load_checkpoint(DEFAULT_MODEL)[0].config.position_tail
    assert summary["position_tail"] == {"weight": weight, "scale": scale}
    assert np.asarray(summary["position_cov"]).shape[-2:] == (2, 2)


def test_training_a_heading_model_fits_its_design_and_its_tail(tmp_path, data_root):
    from agcnn.checkpoint import load_checkpoint
    from agcnn.cli import main
    from agcnn.data import load_split
    from agcnn.evaluate import evaluate, network_forecaster

    runs = tmp_path / "runs"
    assert main(["train", "--data", str(data_root), "--splits", "zara1", "--head", "probabilistic", "--variant",
                 "heading", "--epochs", "1", "--limit-scenes", "48", "--out", str(runs)]) == 0
    model, blob = load_checkpoint(runs / "zara1-heading-probabilistic" / "final.pt")
    assert model.config.sampler == "design" and len(model.config.sample_design) == 20
    assert model.config.position_tail == tuple(blob["tail_fit"]["tail"])  # the fit, as recorded, is the model's
    assert blob["tail_fit"]["fit"]["pedestrians"] == 12000 and blob["design_fit"]["fit"]["pedestrians"] == 12000
    # the test metrics stored are the tailed model's: its position NLL under the mixture, recomputed here
    scenes = load_split(data_root, "zara1", "test")
    assert blob["test"]["position_nll"] == pytest.approx(evaluate(network_forecaster(model), scenes, (0,))["position_nll"])


def test_mixture_nll_without_a_tail_is_the_gaussian_nll():
    generator = torch.Generator().manual_seed(0)
    residual = torch.randn(7, 2, generator=generator, dtype=torch.float64)
    factor = torch.randn(7, 2, 2, generator=generator, dtype=torch.float64)
    cov = factor @ factor.transpose(-1, -2) + 0.1 * torch.eye(2, dtype=torch.float64)
    assert torch.equal(tail_mixture_nll(residual, cov, None), gaussian_nll(residual, cov))
