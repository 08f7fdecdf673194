import pytest
import torch

from agcnn import baselines
from agcnn.metrics import ade_fde, best_of_n_per_pedestrian, best_of_n_per_scene


def test_ade_fde_hand_case():
    truth = torch.zeros(1, 3, 1, 2)
    pred = torch.tensor([[[[3.0, 4.0]], [[0.0, 1.0]], [[0.0, 2.0]]]])  # errors 5, 1, 2
    ade, fde = ade_fde(pred, truth)
    assert float(ade) == pytest.approx(8 / 3) and float(fde) == pytest.approx(2.0)


def test_best_of_n_per_pedestrian_versus_per_scene():
    # 2 samples, 2 pedestrians, 1 step: sample 0 is perfect for ped 0, sample 1 for ped 1
    truth = torch.zeros(1, 1, 2, 2)
    samples = torch.tensor([[[[[0.0, 0.0], [3.0, 0.0]]]], [[[[2.0, 0.0], [0.0, 0.0]]]]])  # (K=2, B, T, N, 2)
    ade, fde = best_of_n_per_pedestrian(samples, truth)
    assert ade.tolist() == [[0.0, 0.0]] and fde.tolist() == [[0.0, 0.0]]
    scene_ade, scene_fde = best_of_n_per_scene(samples, truth, torch.tensor([[True, True]]))
    assert scene_ade.tolist() == [2.0] and scene_fde.tolist() == [2.0]  # sample 1: 2 + 0 beats 0 + 3
    masked_ade, _ = best_of_n_per_scene(samples, truth, torch.tensor([[True, False]]))
    assert masked_ade.tolist() == [0.0]


def test_linear_and_constant_velocity_extrapolate():
    t = torch.arange(8.0)
    obs = torch.stack([1.0 + 0.5 * t, 2.0 - 0.25 * t], -1)[None, None]  # straight line
    future_t = torch.arange(8.0, 20.0)
    expected = torch.stack([1.0 + 0.5 * future_t, 2.0 - 0.25 * future_t], -1)
    assert torch.allclose(baselines.linear(obs, 12)[0, :, 0], expected, atol=1e-5)
    assert torch.allclose(baselines.constant_velocity(obs, 12)[0, :, 0], expected, atol=1e-5)
    bent = obs.clone()
    bent[0, 0, -1] += torch.tensor([0.0, 1.0])  # last step turns: CV follows it, the fit does not
    cv = baselines.constant_velocity(bent, 12)[0, 0, 0]
    assert torch.allclose(cv, bent[0, 0, -1] + (bent[0, 0, -1] - bent[0, 0, -2]))
    samples = baselines.sampled_constant_velocity(obs, 12, 7, generator=torch.Generator().manual_seed(0))
    assert samples.shape == (7, 1, 12, 1, 2)


def test_windowed_constant_velocity_averages_the_last_displacements():
    x = torch.tensor([0.0, 1.0, 3.0, 4.0, 6.0, 7.0, 9.0, 10.0])  # steps alternate 1, 2, ..., 1
    obs = torch.stack([x, torch.zeros(8)], -1)[None, None]
    for window, speed in ((1, 1.0), (2, 1.5), (7, 10.0 / 7)):
        future = baselines.constant_velocity(obs, 12, window)[0, :, 0, 0]
        assert torch.allclose(future, 10.0 + speed * torch.arange(1.0, 13.0)), window
    for window in (0, 8):
        with pytest.raises(ValueError, match=r"window must be 1\.\.7"):
            baselines.constant_velocity(obs, 12, window)


def test_speed_spread_sampler_fans_out_by_the_observed_spread():
    t = torch.arange(8.0)
    steady = torch.stack([0.5 * t, torch.zeros(8)], -1)  # the same step every time: no spread, no fan
    wobbly = torch.stack([0.5 * t, 0.1 * (-1.0) ** t], -1)  # y steps alternate ±0.2: spread in y only
    obs = torch.stack([steady, wobbly])[None]  # (1, 2, 8, 2)
    samples = baselines.speed_spread_constant_velocity(obs, 12, 4000, scale=1.5,
                                                       generator=torch.Generator().manual_seed(0))
    cv = baselines.constant_velocity(obs, 12)
    assert torch.allclose(samples[:, 0, :, 0], cv[0, :, 0].expand(4000, -1, -1), atol=1e-5)
    spread_y = obs[0, 1].diff(dim=0)[:, 1].std()  # the y-steps' standard deviation, 0.2 · √(8/7)
    fan = samples[:, 0, -1, 1].std(dim=0)  # at step 12 the velocity noise is multiplied by 12
    assert float(fan[0]) == pytest.approx(0.0, abs=1e-5)  # x steps never varied
    assert float(fan[1]) == pytest.approx(12 * 1.5 * float(spread_y), rel=0.05)


def test_baseline_spread_is_chosen_on_the_given_scenes(data_root):
    from agcnn.data import load_split
    from agcnn.evaluate import fit_baseline_scale

    scenes = load_split(data_root, "zara1", "val")
    best, scores = fit_baseline_scale("cv-sampled", scenes, scales=(0.01, 0.5, 3.0))
    assert best == 0.5 and scores["0.5"] < min(scores["0.01"], scores["3"])  # neither no spread nor a huge one
    again, _ = fit_baseline_scale("cv-sampled", scenes, scales=(0.01, 0.5, 3.0))
    assert again == best  # the same noise for every candidate: reproducible


def test_coverage_of_a_known_gaussian():
    from agcnn.gaussian import mahalanobis_squared

    cov = torch.tensor([[0.5, 0.3], [0.3, 0.8]])
    draws = torch.distributions.MultivariateNormal(torch.zeros(2), cov).sample((200_000,),)
    maha2 = mahalanobis_squared(draws, cov.expand(200_000, 2, 2))
    assert float((maha2 <= 1).float().mean()) == pytest.approx(1 - torch.exp(torch.tensor(-0.5)).item(), abs=0.005)
    assert float((maha2 <= 4).float().mean()) == pytest.approx(0.8647, abs=0.005)


def _known_gaussian_forecaster(cov: torch.Tensor, error_cov: torch.Tensor | None = None):
    """Forecasts claiming covariance ``cov`` whose errors are drawn from N(0, error_cov): calibrated
    by construction when ``error_cov`` is ``cov`` (the default)."""
    from agcnn.evaluate import Forecast

    chol = torch.linalg.cholesky(cov if error_cov is None else error_cov)

    def forecast(batch, generator):
        truth = batch.future.transpose(1, 2)  # (B, T, N, 2)
        error = torch.randn(truth.shape, generator=generator) @ chol.T
        return Forecast(point=truth + error, position_cov=cov.expand(*truth.shape[:3], 2, 2))

    return forecast


def test_coverage_intervals_of_a_calibrated_forecaster_contain_the_nominal_level(data_root):
    from agcnn.data import load_split
    from agcnn.evaluate import coverage_intervals, evaluate

    scenes = load_split(data_root, "hotel", "test")
    cov = torch.tensor([[0.04, 0.01], [0.01, 0.09]])
    forecaster = _known_gaussian_forecaster(cov)
    metrics = evaluate(forecaster, scenes, seeds=(0,))
    intervals = coverage_intervals(forecaster, scenes, resamples=500)
    for t in (1, 12):
        for k, nominal in ((1, 0.3935), (2, 0.8647)):
            lo, hi = intervals[f"coverage_{k}sigma@{t}_ci"]
            assert lo <= metrics[f"coverage_{k}sigma@{t}"] <= hi
            assert lo < nominal < hi and hi - lo < 0.1
    # an overconfident forecaster (true σ twice the claimed one) is caught: its 2σ region covers
    # P(χ²₂ ≤ 1) = 39 %, and the interval is far from the nominal level
    overconfident = coverage_intervals(_known_gaussian_forecaster(cov, 4 * cov), scenes, resamples=500)
    for t in (1, 12):
        lo, hi = overconfident[f"coverage_2sigma@{t}_ci"]
        assert lo < 0.3935 < hi
