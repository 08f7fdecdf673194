import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from agcnn.gaussian import StepGaussians, correlate_steps, position_covariance, position_nll, standard_normal
from agcnn.losses import cde_loss, gaussian_nll_loss, gaussian_position_nll_loss


def _gaussians(mx, my, sx, sy, rho):
    raw = torch.tensor([[mx, my, np.log(sx), np.log(sy), np.arctanh(rho)]], dtype=torch.float64)
    return StepGaussians.from_raw(raw)


@pytest.mark.parametrize("params", [(0.1, -0.2, 0.3, 0.5, 0.4), (1.0, 2.0, 0.05, 0.02, -0.9), (0, 0, 1, 1, 0)])
def test_nll_matches_scipy(params):
    mx, my, sx, sy, rho = params
    target = torch.tensor([[0.2, 0.1]], dtype=torch.float64)
    cov = [[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]]
    expected = -multivariate_normal(mean=[mx, my], cov=cov).logpdf([0.2, 0.1])
    assert float(_gaussians(*params).nll(target)) == pytest.approx(expected, rel=1e-9, abs=1e-9)


def test_nll_is_finite_for_tiny_sigma_and_extreme_rho():
    raw = torch.tensor([[0.0, 0.0, -12.0, -12.0, 30.0], [0.0, 0.0, 0.0, 0.0, -40.0]], requires_grad=True)
    target = torch.tensor([[1e-6, 1e-6], [0.5, -0.5]])
    nll = StepGaussians.from_raw(raw).nll(target)
    assert torch.isfinite(nll).all()
    nll.sum().backward()
    assert torch.isfinite(raw.grad).all()


def test_samples_have_the_model_covariance():
    g = _gaussians(0.5, -1.0, 0.3, 0.6, 0.7)
    samples = g.transform(standard_normal(200_000, tuple(g.mean.shape), generator=torch.Generator().manual_seed(0)))[:, 0]
    assert np.allclose(samples.mean(0).numpy(), [0.5, -1.0], atol=0.01)
    assert np.allclose(np.cov(samples.numpy().T), g.covariance()[0].numpy(), atol=0.01)


def test_qmc_draws_are_normal_and_reproducible():
    a = standard_normal(1024, (3, 4, 2), "qmc", torch.Generator().manual_seed(5))
    b = standard_normal(1024, (3, 4, 2), "qmc", torch.Generator().manual_seed(5))
    assert torch.equal(a, b)
    flat = a.reshape(1024, -1)
    assert flat.mean(0).abs().max() < 0.05  # scrambled Sobol: much tighter than MC's ~0.1 at 3σ
    assert (flat.std(0) - 1).abs().max() < 0.05
    with pytest.raises(ValueError, match="unknown sampler"):
        standard_normal(2, (1,), "lhs")


def test_losses_average_per_scene_then_over_scenes():
    mask = torch.tensor([[True, False], [True, True]])
    truth = torch.zeros(2, 1, 2, 2)
    pred = torch.zeros(2, 1, 2, 2)
    pred[0, 0, 0] = torch.tensor([3.0, 4.0])  # scene 0: one pedestrian, error 5
    pred[0, 0, 1] = torch.tensor([100.0, 0.0])  # padded: ignored
    pred[1, 0, 0] = torch.tensor([1.0, 0.0])  # scene 1: errors 1 and 0 -> mean 0.5
    assert float(cde_loss(pred, truth, mask, alpha=1.0)) == pytest.approx((5 + 0.5) / 2)
    raw = torch.zeros(2, 1, 2, 5)
    expected = float(np.log(2 * np.pi))  # standard normal at its mean
    assert float(gaussian_nll_loss(raw, truth, mask)) == pytest.approx(expected, rel=1e-6)


def test_position_nll_is_the_density_of_the_summed_steps():
    # two steps of one pedestrian: (T=2, N=1, 5)
    raw = torch.tensor([[[0.1, -0.2, np.log(0.3), np.log(0.5), np.arctanh(0.4)]],
                        [[0.3, 0.1, np.log(0.2), np.log(0.1), np.arctanh(-0.6)]]], dtype=torch.float64)
    g = StepGaussians.from_raw(raw)
    offsets = torch.tensor([[[0.2, 0.1]], [[0.9, -0.4]]], dtype=torch.float64)  # positions from the last observation
    cov = g.covariance()[:, 0].numpy()
    expected = [-multivariate_normal(mean=[0.1, -0.2], cov=cov[0]).logpdf([0.2, 0.1]),
                -multivariate_normal(mean=[0.4, -0.1], cov=cov[0] + cov[1]).logpdf([0.9, -0.4])]
    assert np.allclose(position_nll(g, offsets)[:, 0].numpy(), expected, rtol=1e-9)
    assert np.allclose(position_covariance(g)[1, 0].numpy(), cov[0] + cov[1])
    # the loss wrapper: one scene, mean over steps
    loss = gaussian_position_nll_loss(raw[None], offsets[None], torch.tensor([[True]]))
    assert float(loss) == pytest.approx(np.mean(expected), rel=1e-9)


def test_correlated_steps_keep_each_step_and_widen_the_positions():
    torch.manual_seed(0)
    raw = (torch.randn(12, 2, 5) * 0.3).double()  # (T, N, 5)
    g = StepGaussians.from_raw(raw)
    assert torch.allclose(g.cholesky() @ g.cholesky().transpose(-1, -2), g.covariance())
    assert torch.equal(position_covariance(g, 0.0), g.covariance().cumsum(0))
    correlation = 0.8
    normal = standard_normal(100_000, tuple(g.mean.shape), generator=torch.Generator().manual_seed(1))
    steps = g.transform(correlate_steps(normal, correlation))
    # every step keeps its own Gaussian ...
    for t in (0, 11):
        assert np.allclose(np.cov(steps[:, t, 1].numpy().T), g.covariance()[t, 1].numpy(), rtol=0.05, atol=1e-3)
    # ... adjacent steps' noise is correlated c ...
    z = torch.linalg.solve_triangular(g.cholesky()[None], (steps - g.mean)[..., None], upper=False)[..., 0]
    assert float(torch.corrcoef(torch.stack([z[:, 4, 0, 0], z[:, 5, 0, 0]]))[0, 1]) == pytest.approx(correlation, abs=0.01)
    # ... and the positions' covariance is the closed form, wider than with independent steps
    positions = steps.cumsum(1)
    closed = position_covariance(g, correlation)
    for t in (0, 5, 11):
        assert np.allclose(np.cov(positions[:, t, 0].numpy().T), closed[t, 0].numpy(), rtol=0.05, atol=1e-3)
    assert (torch.linalg.det(closed[-1]) > torch.linalg.det(position_covariance(g, 0.0)[-1])).all()


def test_region_probability_is_the_chi_square_2_cdf():
    from scipy.stats import chi2

    from agcnn.gaussian import region_probability

    for sigmas in (0.5, 1.0, 2.0, 3.0):
        assert region_probability(sigmas) == pytest.approx(chi2.cdf(sigmas**2, df=2), abs=1e-12)


def _steps(log_sigma: float, rho: float, steps: int = 12, peds: int = 2) -> torch.Tensor:
    """raw (T, N, 5) float32 with the same step Gaussian at every step, requiring grad."""
    raw = torch.zeros(steps, peds, 5)
    raw[..., 0], raw[..., 2:4], raw[..., 4] = 0.3, log_sigma, float(np.arctanh(rho)) if abs(rho) < 1 else 0.0
    return raw.requires_grad_()


@pytest.mark.parametrize("log_sigma, rho", [(np.log(1e-8), 0.0), (0.0, 1 - 1e-7), (-3.0, -(1 - 1e-7)),
                                            (np.log(1e-8), 1 - 1e-7)])
def test_position_nll_is_finite_with_finite_gradients_at_the_extremes(log_sigma, rho):
    raw = _steps(log_sigma, rho)
    g = StepGaussians.from_raw(raw)
    rng = np.random.default_rng(0)
    offsets = (g.mean.cumsum(0) + torch.from_numpy(rng.normal(0, 1e-2, (12, 2, 2))).float()).detach()
    nll = position_nll(g, offsets)
    assert nll.dtype == torch.float32 and torch.isfinite(nll).all()
    nll.sum().backward()
    assert torch.isfinite(raw.grad).all()
    # identical steps: the position after t steps is N(t μ, t Σ), so its NLL is the step NLL of μ + (o - tμ)/√t
    # plus log t, and the step NLL is exact at these extremes (test above); same float32 residual o - tμ
    t = torch.arange(1, 13, dtype=torch.float64)[:, None, None]
    residual = (offsets - g.mean.cumsum(0)).double()
    scaled = g.mean.double() + residual / t.sqrt()
    double = StepGaussians(g.mean.double(), g.log_sigma.double(), g.rho_raw.double())
    expected = double.nll(scaled) + t[..., 0].log()
    assert torch.allclose(nll.double(), expected, rtol=1e-5, atol=1e-4)


def test_an_inf_in_a_padded_slot_does_not_reach_the_losses_or_their_gradients():
    mask = torch.tensor([[True, False], [True, True]])
    raw = torch.randn(2, 12, 2, 5) * 0.1
    target = torch.randn(2, 12, 2, 2)
    reference = [loss(raw, target, mask) for loss in (gaussian_nll_loss, gaussian_position_nll_loss)]
    reference.append(cde_loss(raw[..., :2], target, mask, 0.5))
    bad_raw, bad_target = raw.clone(), target.clone()
    bad_raw[0, :, 1] = torch.inf
    bad_target[0, 3, 1] = torch.nan
    bad_raw.requires_grad_()
    losses = [gaussian_nll_loss(bad_raw, bad_target, mask), gaussian_position_nll_loss(bad_raw, bad_target, mask),
              cde_loss(bad_raw[..., :2], bad_target, mask, 0.5)]
    for value, expected in zip(losses, reference):
        assert torch.isfinite(value) and value.item() == pytest.approx(expected.item(), rel=1e-6)
    sum(losses).backward()
    assert torch.isfinite(bad_raw.grad).all() and (bad_raw.grad[0, :, 1] == 0).all()


def test_training_stops_on_a_non_finite_loss_naming_epoch_and_batch(tmp_path):
    from conftest import write_rows

    from agcnn.losses import NonFiniteLossError
    from agcnn.train import TrainConfig, train

    rows = [(10 * f, p, 0.4 * f, float(p)) for f in range(60) for p in (1, 2, 3)]  # 41 scenes of 3 walkers
    for phase in ("train", "val"):
        write_rows(tmp_path / "data" / "zara1" / phase / "walk.txt", rows)
    config = TrainConfig(split="zara1", epochs=1, batch_size=8, lr=1e30, clip_grad=None)
    with pytest.raises(NonFiniteLossError, match=r"epoch 0, batch [1-9]\d*: the training loss is (nan|inf)"):
        train(config, tmp_path / "data", tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "best.pt").exists()  # nothing trained on NaN was written


def test_correlated_steps_keep_the_draws_dtype():
    normal = torch.randn(4, 12, 3, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    mixed = correlate_steps(normal, 0.7)  # before: "expected scalar type Double but found Float"
    assert mixed.dtype == torch.float64 and torch.allclose(mixed.float(), correlate_steps(normal.float(), 0.7), atol=1e-5)
