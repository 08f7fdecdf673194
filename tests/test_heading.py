"""The heading-frame variant: per-pedestrian frames, position Gaussians with one latent, quantized sampling."""

import math

import numpy as np
import pytest
import torch

from agcnn.export import EndToEnd
from agcnn.forecast import position_moments, run_network, sample_forecast, sample_offsets
from agcnn.gaussian import quantizer, standard_normal
from agcnn.model import AttentionalGCNN, ModelConfig, gaussian_to_world, heading, observed_velocity

HEADING = ModelConfig(equivariant=True, frame="heading", uncertainty="positions", sampler="quantized", width=8)


def _trained_like(config: ModelConfig) -> AttentionalGCNN:
    torch.manual_seed(3)
    model = AttentionalGCNN(config)
    with torch.no_grad():
        for module in model.modules():
            if hasattr(module, "running_mean"):
                module.running_mean.uniform_(-0.3, 0.3)
                module.running_var.uniform_(0.5, 2.0)
        for parameter in model.parameters():
            parameter.add_(0.05 * torch.randn_like(parameter))
    return model.eval()


def _scene(count: int = 5, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    start = 4 * torch.rand(count, 1, 2, generator=generator)
    velocity = 0.4 * torch.randn(count, 1, 2, generator=generator)
    wobble = 0.03 * torch.randn(count, 8, 2, generator=generator)
    return (start + velocity * torch.arange(8.0)[None, :, None] + wobble)[None]  # (1, N, 8, 2)


def _rotation(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s], [s, c]])


def test_least_squares_velocity_is_the_slope_of_the_positions():
    t = torch.arange(8.0)
    positions = torch.stack([1.0 + 0.5 * t, -2.0 + 0.25 * t], -1) + torch.tensor([[0.1, -0.1], [-0.1, 0.1]]).repeat(4, 1)
    steps = torch.cat([torch.zeros(1, 2), positions.diff(dim=0)])
    nodes = steps.T[None, :, :, None]  # (1, 2, T, 1)
    slope = np.polyfit(t.numpy(), positions.numpy(), 1)[0]
    assert observed_velocity(nodes, "lsq")[0, 0].numpy() == pytest.approx(slope, abs=1e-6)
    assert observed_velocity(nodes, "last")[0, 0].tolist() == pytest.approx(steps[-1].tolist())


def test_heading_of_a_standing_pedestrian_is_the_world_frame():
    cos, sin = heading(torch.tensor([[[0.0, 0.0], [0.0, -2.0]]]))
    assert cos.tolist() == [[1.0, 0.0]] and sin.tolist() == [[0.0, -1.0]]


def test_the_velocity_prior_of_a_walker_standing_still_is_its_own_velocity():
    """Below the heading threshold the frame is the world's, so the prior is v itself (before: (|v|, 0), the
    reversed direction for v = (−9e-5, 0))."""
    torch.manual_seed(0)
    with_prior, without = (AttentionalGCNN(ModelConfig(equivariant=True, frame="heading", velocity_prior=prior)).eval()
                           for prior in (True, False))
    without.load_state_dict(with_prior.state_dict())
    for velocity in ((0.0, 9e-5), (-9e-5, 0.0), (0.3, -0.4)):
        steps = torch.tensor(velocity).repeat(8, 1)
        obs = (torch.tensor([[1.0, 2.0]]) + steps.cumsum(0))[None, None]  # (1, 1, 8, 2)
        with torch.no_grad():
            prior = run_network(with_prior, obs, None) - run_network(without, obs, None)
        assert torch.allclose(prior[..., :2], torch.tensor(velocity).expand_as(prior[..., :2]), atol=1e-6)


def test_a_nearly_degenerate_gaussian_keeps_its_determinant_in_the_world_frame():
    """1 − ρ² comes from the determinant, which the rotation keeps (before: ρ clamped to 1 − 1e-6, atanh ρ at most
    7.25, so at atanh ρ = 8 the world Gaussian's log det was −14.12 against −15.61)."""
    from agcnn.gaussian import StepGaussians

    for rho_raw, angle in ((8.0, 0.0), (10.0, 0.7), (-9.0, 2.0), (0.6, 0.3), (0.1, 1.0)):
        raw = torch.tensor([[[[0.0, 0.0, 0.0, -0.5, rho_raw]]]], dtype=torch.float64)
        cos, sin = torch.tensor([[math.cos(angle)]], dtype=torch.float64), torch.tensor([[math.sin(angle)]], dtype=torch.float64)
        world = StepGaussians.from_raw(gaussian_to_world(raw, cos, sin)).covariance()[0, 0, 0]
        assert torch.logdet(world).item() == pytest.approx(-1.0 - 2 * math.log(math.cosh(rho_raw)), abs=1e-6)


def test_gaussian_to_world_is_the_rotated_covariance():
    raw = torch.tensor([[[[0.3, -0.2, math.log(0.5), math.log(0.1), 0.4]]]])  # (1, 1, 1, 5)
    angle = 0.7
    world = gaussian_to_world(raw, torch.tensor([[math.cos(angle)]]), torch.tensor([[math.sin(angle)]]))[0, 0, 0]
    sx, sy, rho = 0.5, 0.1, math.tanh(0.4)
    own = torch.tensor([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    rotation = _rotation(angle)
    expected = rotation @ own @ rotation.T
    wsx, wsy, wrho = world[2].exp(), world[3].exp(), torch.tanh(world[4])
    got = torch.tensor([[wsx * wsx, wrho * wsx * wsy], [wrho * wsx * wsy, wsy * wsy]])
    assert torch.allclose(got, expected, atol=1e-6)
    assert torch.allclose(world[:2], rotation @ raw[0, 0, 0, :2], atol=1e-6)


@pytest.mark.parametrize("head", ["probabilistic", "deterministic"])
def test_heading_frame_model_is_rotation_equivariant(head):
    """Rotating (and translating) the whole scene rotates the forecast: means and covariances."""
    model = _trained_like(ModelConfig(**{**HEADING.to_dict(), "head": head}))
    obs = _scene()
    rotation = _rotation(1.1)
    moved = obs @ rotation.T + torch.tensor([3.0, -7.0])
    with torch.inference_mode():
        raw, raw_moved = run_network(model, obs, None), run_network(model, moved, None)
    mean, cov = position_moments(raw, model.config)
    mean_moved, cov_moved = position_moments(raw_moved, model.config)
    assert torch.allclose(mean_moved, mean @ rotation.T, atol=1e-5)
    if head == "probabilistic":
        assert torch.allclose(cov_moved, rotation @ cov @ rotation.T, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("head", ["probabilistic", "deterministic"])
def test_heading_frame_model_is_permutation_equivariant(head):
    """The deployment default's network: reordering the pedestrians reorders their forecasts, and nothing else."""
    model = _trained_like(ModelConfig(**{**HEADING.to_dict(), "head": head}))
    obs, order = _scene(6), torch.tensor([3, 0, 5, 1, 4, 2])
    with torch.inference_mode():
        raw, raw_reordered = run_network(model, obs, None), run_network(model, obs[:, order], None)
    mean, cov = position_moments(raw, model.config)
    mean_reordered, cov_reordered = position_moments(raw_reordered, model.config)
    assert torch.allclose(mean[:, :, order], mean_reordered, atol=1e-5)
    if head == "probabilistic":
        assert torch.allclose(cov[:, :, order], cov_reordered, atol=1e-5)


def test_world_frame_model_is_not_rotation_equivariant():
    model = _trained_like(ModelConfig(equivariant=True))
    obs, rotation = _scene(), _rotation(1.1)
    with torch.inference_mode():
        mean = position_moments(run_network(model, obs, None), model.config)[0]
        mean_moved = position_moments(run_network(model, obs @ rotation.T, None), model.config)[0]
    assert not torch.allclose(mean_moved, mean @ rotation.T, atol=1e-3)


def test_position_samples_have_the_position_covariance_at_every_step():
    """One latent per pedestrian, shared by the steps: each step's samples are exactly its position Gaussian."""
    model = _trained_like(HEADING)
    obs = _scene(3)
    with torch.inference_mode():
        raw = run_network(model, obs, None)
        samples = sample_forecast(raw, obs, 100_000, model.config, "mc", torch.Generator().manual_seed(0))
    mean, cov = position_moments(raw, model.config)
    offsets = samples - obs[:, :, -1][:, None]  # (K, 1, T, N, 2)
    assert torch.allclose(offsets.mean(0), mean, atol=0.01 * float(cov.diagonal(dim1=-2, dim2=-1).sqrt().max()))
    centred = offsets - offsets.mean(0)
    empirical = torch.einsum("kbtni,kbtnj->btnij", centred, centred) / offsets.shape[0]
    scale = cov.diagonal(dim1=-2, dim2=-1).sqrt()  # compare as correlation-normalised matrices
    normalise = lambda m: m / (scale[..., :, None] * scale[..., None, :])  # noqa: E731
    assert torch.allclose(normalise(empirical), normalise(cov), atol=0.02)
    # the steps move together: whitened by each step's own Cholesky factor, every step shows the same latent
    whitened = torch.linalg.solve_triangular(torch.linalg.cholesky(cov.double()),
                                             (offsets[:200] - mean).double()[..., None], upper=False)[..., 0]
    assert torch.allclose(whitened[:, :, 0], whitened[:, :, -1], atol=1e-3)


def test_quantizer_is_a_centred_symmetric_design_inside_the_normal():
    points = quantizer(20)
    assert points.shape == (20, 2)
    assert points.mean(0).abs().max() < 1e-6
    assert float(torch.cdist(points, points).add(torch.eye(20) * 9).min()) > 0.3  # spread out, no duplicates
    # what it is for: a draw lies much closer to the nearest of its 20 points than to the nearest of 20 random draws
    draws = torch.randn(20_000, 2, generator=torch.Generator().manual_seed(5))
    random_sets = torch.randn(50, 20, 2, generator=torch.Generator().manual_seed(6))
    design_error = torch.cdist(draws, points).min(dim=1).values.mean()
    random_error = torch.cdist(draws[None].expand(50, -1, -1), random_sets).min(dim=2).values.mean()
    assert float(design_error) < 0.8 * float(random_error)
    # and closer, in distance (what best-of-N scores), than the k-means centres it starts from
    from sklearn.cluster import KMeans

    centres = torch.from_numpy(KMeans(20, n_init=4, random_state=0).fit(draws.numpy()).cluster_centers_).float()
    assert float(design_error) < float(torch.cdist(draws, centres).min(dim=1).values.mean())


def test_quantized_draws_share_one_turned_design_per_scene():
    draws = standard_normal(20, (3, 12, 4, 2), "quantized", torch.Generator().manual_seed(0))  # 3 scenes
    assert draws.shape == (20, 3, 12, 4, 2)
    assert torch.equal(draws[:, :, :1].expand_as(draws), draws)  # same for every step
    assert torch.equal(draws[..., :1, :].expand_as(draws), draws)  # and every pedestrian of a scene
    design = quantizer(20)
    for scene in range(3):  # each scene's points are the design turned by one angle: same radii
        radii = draws[:, scene, 0, 0].norm(dim=-1).sort().values
        assert torch.allclose(radii, design.norm(dim=-1).sort().values, atol=1e-5)
    assert not torch.allclose(draws[:, 0, 0, 0], draws[:, 1, 0, 0])


def test_sample_offsets_spread_with_the_recalibration():
    model = _trained_like(HEADING)
    obs = _scene(2)
    with torch.inference_mode():
        raw = run_network(model, obs, None)
    normal = torch.randn(50, 1, 12, 2, 2, generator=torch.Generator().manual_seed(1))
    scale = tuple(float(s) for s in torch.linspace(0.5, 2.0, 12))
    scaled = ModelConfig(**{**HEADING.to_dict(), "position_scale": scale})
    mean = position_moments(raw, model.config)[0]
    plain, wide = sample_offsets(raw, model.config, normal), sample_offsets(raw, scaled, normal)
    ratio = (wide - mean) / (plain - mean)
    assert torch.allclose(ratio, torch.tensor(scale).sqrt()[:, None, None].expand_as(ratio), rtol=1e-4)


def test_end_to_end_path_samples_and_evaluator_agree_for_the_heading_variant():
    model = _trained_like(HEADING)
    obs = _scene(4)[0].double() + 1000.0
    normal = standard_normal(20, (12, 4, 2), "quantized", torch.Generator().manual_seed(2))
    with torch.inference_mode():
        path, samples, _ = EndToEnd(model)(obs, normal)
        local = (obs - obs[:, -1].mean(0)).float()[None]
        raw = run_network(model, local, None)
        offsets = sample_offsets(raw, model.config, normal[:, None])[:, 0]  # (K, T, N, 2)
    expected = (local[0, :, -1][None, None] + offsets).transpose(1, 2).double() + obs[:, -1].mean(0)
    assert torch.allclose(samples, expected, atol=1e-4)
    assert torch.allclose(path, samples.mean(0), atol=0.5)  # the design is centred on the μ path


@pytest.mark.parametrize("head", ["probabilistic", "deterministic"])
def test_speed_units_make_a_lone_walker_scale_equivariant(head):
    """With speed_floor, a walker twice as fast (above the floor) gets exactly twice the forecast; without, not."""
    t = torch.arange(8.0)[:, None]
    wobble = 0.03 * torch.randn(8, 2, generator=torch.Generator().manual_seed(4))
    obs = (torch.tensor([1.0, -2.0]) + torch.tensor([0.5, 0.2]) * t + wobble)[None, None]  # one walker: no graph
    assert float((obs[0, 0, -1] - obs[0, 0, -2]).norm()) > 0.2
    for floor, equivariant in ((0.2, True), (None, False)):
        model = _trained_like(ModelConfig(**{**HEADING.to_dict(), "head": head, "speed_floor": floor}))
        with torch.inference_mode():
            mean, cov = position_moments(run_network(model, obs, None), model.config)
            mean2, cov2 = position_moments(run_network(model, 2 * obs, None), model.config)
        same = torch.allclose(mean2, 2 * mean, rtol=1e-4, atol=1e-5)
        if head == "probabilistic":
            same = same and torch.allclose(cov2, 4 * cov, rtol=1e-3, atol=1e-6)
        assert same == equivariant, floor


def _raw_with_heading_covariance(angles: list[float], along: float, cross: float) -> torch.Tensor:
    """World-frame raw Gaussians (1, T=2, N, 5) with zero means whose covariance is diag(along², cross²) in a
    frame turned by each pedestrian's angle."""
    rows = []
    for angle in angles:
        rotation = _rotation(angle)
        cov = rotation @ torch.diag(torch.tensor([along**2, cross**2])) @ rotation.T
        sx, sy = cov[0, 0].sqrt(), cov[1, 1].sqrt()
        rho = (cov[0, 1] / (sx * sy)).clamp(-0.999999, 0.999999)
        rows.append(torch.stack([torch.tensor(0.0), torch.tensor(0.0), sx.log(), sy.log(), torch.atanh(rho)]))
    return torch.stack(rows)[None, None].expand(1, 2, len(angles), 5).contiguous()


def test_heading_frame_offsets_read_the_design_along_and_across_each_heading():
    from agcnn.forecast import heading_frame_offsets

    angles = [0.0, math.pi / 2, 2.0]
    raw = _raw_with_heading_covariance(angles, along=2.0, cross=0.5)
    cos, sin = torch.tensor([[math.cos(a) for a in angles]]), torch.tensor([[math.sin(a) for a in angles]])
    design = torch.tensor([[1.0, 0.0], [0.0, 1.0]]).view(2, 1, 1, 1, 2).expand(2, 1, 2, 3, 2)
    offsets = heading_frame_offsets(raw, cos, sin, design)  # (2, 1, T, N, 2)
    for n, angle in enumerate(angles):  # z = (1, 0): 2 m along the heading; z = (0, 1): 0.5 m to its left
        assert torch.allclose(offsets[0, 0, 1, n], 2.0 * torch.tensor([math.cos(angle), math.sin(angle)]), atol=1e-4)
        assert torch.allclose(offsets[1, 0, 1, n], 0.5 * torch.tensor([-math.sin(angle), math.cos(angle)]), atol=1e-4)
    draws = torch.randn(200_000, 1, 1, 3, 2, generator=torch.Generator().manual_seed(0)).expand(-1, 1, 2, 3, 2)
    samples = heading_frame_offsets(raw, cos, sin, draws)[:, 0, 0]  # (K, N, 2)
    for n, angle in enumerate(angles):  # random draws: exactly the Gaussian, whatever frame reads them
        rotation = _rotation(angle)
        expected = rotation @ torch.diag(torch.tensor([4.0, 0.25])) @ rotation.T
        assert torch.allclose(torch.cov(samples[:, n].T), expected, atol=0.03)


def test_design_config_is_validated_and_survives_a_checkpoint(tmp_path):
    from dataclasses import replace

    from agcnn.checkpoint import load_checkpoint, save_atomic

    design = tuple((float(k), -float(k)) for k in range(20))
    with pytest.raises(ValueError, match="needs a fitted sample_design"):
        replace(HEADING, sampler="design")
    with pytest.raises(ValueError, match="frame 'heading'"):
        ModelConfig(sample_design=design)
    with pytest.raises(ValueError, match="finite"):
        replace(HEADING, sample_design=((0.0, float("nan")),))
    with pytest.raises(ValueError, match="list of"):
        replace(HEADING, sample_design=(1.0, 2.0))
    model = AttentionalGCNN(replace(HEADING, sampler="design", sample_design=design))
    save_atomic({"model_config": {**model.config.to_dict(), "sample_design": [list(p) for p in design]},
                 "model": model.state_dict()}, tmp_path / "d.pt")
    assert load_checkpoint(tmp_path / "d.pt")[0].config.sample_design == design


def test_fitted_design_lowers_the_training_objective_reproducibly(data_root):
    from dataclasses import replace

    from agcnn.data import load_split
    from agcnn.evaluate import evaluate, fit_sample_design, network_forecaster, with_calibration

    model = _trained_like(HEADING)
    scenes = load_split(data_root, "zara1", "val")
    # the fit's objective is the evaluator's best of 20 per pedestrian, for the design it starts from
    start = tuple(map(tuple, quantizer(20).tolist()))
    _, whole = fit_sample_design(model, scenes, steps=0, pedestrians=10**6)
    scored = evaluate(network_forecaster(with_calibration(model, sampler="design", sample_design=start)), scenes, (0,))
    assert whole["train_bon_ped_ade_before"] == pytest.approx(scored["bon_ped_ade"], rel=1e-5)
    with pytest.raises(ValueError, match="position_scale"):
        fit_sample_design(AttentionalGCNN(replace(HEADING, position_scale=(2.0,) * 12)).eval(), scenes)
    design, fit = fit_sample_design(model, scenes, steps=40, pedestrians=600)
    assert len(design) == 20 and fit["pedestrians"] == 600
    assert fit["train_bon_ped_ade_after"] < fit["train_bon_ped_ade_before"] - 1e-4
    assert fit_sample_design(model, scenes, steps=40, pedestrians=600)[0] == design
    with pytest.raises(ValueError, match="heading-frame"):
        fit_sample_design(AttentionalGCNN(ModelConfig()).eval(), scenes)


def test_design_samples_agree_across_backends_and_need_their_count():
    from dataclasses import replace

    from agcnn.predictor import Predictor

    design = tuple((0.3 * math.cos(k), 0.2 * k - 2.0) for k in range(20))
    model = _trained_like(HEADING)
    fitted = AttentionalGCNN(replace(HEADING, sampler="design", sample_design=design))
    fitted.load_state_dict(model.state_dict())
    fitted.eval()
    history = (_scene(4)[0].double() + 500.0).numpy()
    torch_out = Predictor(fitted, num_samples=20, backend="torch").predict(history)
    onnx_out = Predictor(fitted, num_samples=20, backend="onnx").predict(history)
    assert np.allclose(torch_out.samples, onnx_out.samples, atol=1e-4)  # the design is no draw: same numbers
    again = Predictor(fitted, num_samples=20, backend="onnx", seed=7).predict(history)
    assert np.allclose(again.samples, onnx_out.samples)  # nor does the seed change them
    # the evaluator's batched path (padded, several scenes) draws the same samples for that scene
    padded = torch.cat([torch.from_numpy(history).float()[None], torch.zeros(1, 4, 8, 2)])
    with torch.inference_mode():
        raw = run_network(fitted, padded - padded[:1, :, -1:].mean(1, keepdim=True), torch.ones(2, 4, dtype=torch.bool))
        batched = sample_forecast(raw, padded - padded[:1, :, -1:].mean(1, keepdim=True), 20, fitted.config, "design")
    origin = history[:, -1].mean(0)
    assert np.allclose(batched[:, 0].transpose(1, 2).numpy() + origin, torch_out.samples, atol=1e-3)
    with pytest.warns(UserWarning, match="quantized design instead"):  # another count: the quantized design
        assert Predictor(fitted, num_samples=10).sampler == "quantized"
    with pytest.raises(ValueError, match="fitted design of 10 points"):
        Predictor(fitted, num_samples=10, sampler="design")
    with pytest.raises(ValueError, match="it has none"):
        Predictor(model, num_samples=20, sampler="design")


def test_recalibrated_design_model_agrees_across_backends_and_with_the_evaluator():
    """The deployment graph of a design model (samples as one matrix product, world outputs from the factors) with a
    recalibration ``position_scale``: same samples, path and Gaussians as the evaluator's batched path, in both
    backends; and it takes the scene's design points only, never per-pedestrian draws (an error, not a guess)."""
    from dataclasses import replace

    from agcnn.predictor import Predictor

    design = tuple((0.3 * math.cos(k), 0.2 * k - 2.0) for k in range(20))
    scale = tuple(float(x) for x in np.linspace(0.5, 2.0, 12))
    model = _trained_like(HEADING)
    fitted = AttentionalGCNN(replace(HEADING, sampler="design", sample_design=design, position_scale=scale))
    fitted.load_state_dict(model.state_dict())
    fitted.eval()
    history = (_scene(4)[0].double() + 500.0).numpy()
    origin = history[:, -1].mean(0)
    local = torch.from_numpy(history - origin).float()[None]
    with torch.inference_mode():
        raw = run_network(fitted, local, None)
        samples = sample_forecast(raw, local, 20, fitted.config, "design")[:, 0].transpose(1, 2).double().numpy()
    for backend in ("torch", "onnx"):
        out = Predictor(fitted, num_samples=20, backend=backend).predict(history)
        assert np.allclose(out.samples, samples + origin, atol=1e-4), backend
        assert np.allclose(out.raw, raw[0].numpy(), atol=1e-5), backend
        assert np.allclose(out.point, (local[0, :, -1:] + raw[0, ..., :2].cumsum(0).transpose(0, 1)).numpy() + origin,
                           atol=1e-5), backend
    with torch.inference_mode(), pytest.raises(RuntimeError, match="invalid"):
        EndToEnd(fitted)(torch.from_numpy(history), torch.randn(20, 1, 4, 2))


def test_design_models_check_and_file_refuse_what_they_cannot_read(tmp_path):
    """The design graph's ``check`` (on the factors and the design, not every sample) is finite for a finite forecast
    and not for a non-finite design point; its ONNX file takes the scene's design only, and a Predictor whose sampler
    draws per pedestrian refuses it by name instead of an ONNX Runtime shape error."""
    from dataclasses import replace

    from agcnn.export import OnnxForecaster, export_onnx
    from agcnn.predictor import Predictor

    design = tuple((0.3 * math.cos(k), 0.2 * k - 2.0) for k in range(20))
    fitted = AttentionalGCNN(replace(HEADING, sampler="design", sample_design=design))
    fitted.load_state_dict(_trained_like(HEADING).state_dict())
    fitted.eval()
    history = torch.from_numpy((_scene(4)[0].double() + 500.0).numpy())
    points = torch.tensor(design, dtype=torch.float32).view(20, 1, 1, 2)
    with torch.inference_mode():
        *_, check = EndToEnd(fitted, checked=True)(history, points)
        broken = points.clone()
        broken[3, 0, 0, 1] = math.inf
        *_, broken_check = EndToEnd(fitted, checked=True)(history, broken)
    assert math.isfinite(float(check)) and not math.isfinite(float(broken_check))
    path = export_onnx(fitted, tmp_path / "design.onnx", 20)
    assert OnnxForecaster(path).scene_design
    out = Predictor(fitted, num_samples=20, backend="onnx", onnx_path=path).predict(history.numpy())
    assert out.samples.shape == (20, 4, 12, 2)
    for sampler in ("mc", "quantized"):  # both draw in the world frame: the file would misread them
        with pytest.raises(ValueError, match="reads a fitted design"):
            Predictor(fitted, num_samples=20, sampler=sampler, backend="onnx", onnx_path=path)
    with pytest.warns(UserWarning, match="quantized"):  # another count than the design's: exported as Predictor
        ten = export_onnx(fitted, tmp_path / "ten.onnx", 10)  # draws it (agcnn export --samples 10)
        assert Predictor(fitted, num_samples=10, backend="onnx", onnx_path=ten).predict(history.numpy()).samples.shape \
            == (10, 4, 12, 2)
    world = export_onnx(fitted, tmp_path / "mc.onnx", 20, heading_frame=False)
    assert not OnnxForecaster(world).scene_design
    with pytest.raises(ValueError, match="reads standard normals in the world frame; the 'design' sampler"):
        Predictor(fitted, num_samples=20, backend="onnx", onnx_path=world)  # before: samples 1.2 m off, silently


def test_samples_from_the_heading_frame_outputs_equal_the_round_trip_through_the_world():
    from agcnn.forecast import heading_frame_offsets, heading_frame_samples, heading_of, scene_graph

    model = _trained_like(HEADING)
    obs = _scene(6, seed=2)
    with torch.inference_mode():
        in_frame, (cos, sin) = model.forward_in_frame(*scene_graph(model, obs, None))
        world = model.to_world(in_frame, (cos, sin))
        assert torch.allclose(world, run_network(model, obs, None))  # forward is forward_in_frame, then to_world
        assert torch.allclose(torch.stack(heading_of(obs, model.config)), torch.stack([cos, sin]))
        normal = torch.randn(20, 1, 1, 1, 2, generator=torch.Generator().manual_seed(0))
        direct = heading_frame_samples(in_frame, cos[:, None], sin[:, None], normal)
        round_trip = heading_frame_offsets(world, cos, sin, normal)
    assert direct.shape == (20, 1, 12, 6, 2)
    assert torch.allclose(direct, round_trip, atol=1e-5)


def test_heading_frame_factor_is_the_rotated_cholesky_factor_of_a_correlated_gaussian():
    """F = R Lₕ for heading-frame Gaussians with ρ ≠ 0 there: against torch's Cholesky, and F Fᵀ against the
    world covariance of the same outputs rotated to the world."""
    from agcnn.forecast import (
        heading_frame_factor,
        heading_frame_forecast,
        heading_frame_offsets,
        heading_frame_samples,
        position_gaussians,
    )
    from agcnn.model import gaussian_to_world

    generator = torch.Generator().manual_seed(5)
    in_frame = torch.randn(2, 12, 4, 5, generator=generator, dtype=torch.float64)
    in_frame[..., 4] = torch.tensor([-1.2, -0.4, 0.5, 1.5], dtype=torch.float64)  # ρ from −0.83 to 0.91
    angle = torch.rand(2, 4, generator=generator, dtype=torch.float64) * 2 * math.pi
    cos, sin = angle.cos(), angle.sin()
    mean, factor = heading_frame_factor(in_frame, cos[:, None], sin[:, None])
    own = position_gaussians(in_frame)
    rotation = torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)[:, None]  # (2, 1, 4, 2, 2)
    assert torch.allclose(factor, rotation @ torch.linalg.cholesky(own.covariance()), atol=1e-12)
    world = gaussian_to_world(in_frame, cos, sin)
    assert torch.allclose(factor @ factor.transpose(-1, -2), position_gaussians(world).covariance(), rtol=1e-5, atol=1e-9)
    assert torch.allclose(mean, position_gaussians(world).mean, atol=1e-12)
    draws = torch.randn(20, 1, 1, 1, 2, generator=generator, dtype=torch.float64)
    samples = heading_frame_samples(in_frame, cos[:, None], sin[:, None], draws)
    assert torch.allclose(samples, mean + (factor @ draws[..., None])[..., 0], atol=1e-12)
    assert torch.allclose(heading_frame_offsets(world, cos, sin, draws), samples, atol=1e-5)  # the world-frame entry
    # the deployment graph's world outputs, from the same factors (F Fᵀ), are to_world's
    forecast = heading_frame_forecast(in_frame, cos[:, None], sin[:, None])
    assert torch.allclose(forecast.raw, world, atol=1e-9)
    assert torch.allclose(forecast.mean, mean)
    assert torch.equal(forecast.factor[0], factor[..., 0]) and torch.equal(forecast.factor[1], factor[..., 1])
    path = forecast.mean[0].transpose(0, 1) + 100.0  # one scene (N, T, 2) around a far origin
    design = draws[:, 0, 0, 0]  # (K, 2)
    spread = torch.linspace(0.5, 2.0, 12, dtype=torch.float64)[:, None]
    one = heading_frame_forecast(in_frame[0], cos[:1], sin[:1])
    by_product, matrix = one.design_samples(design, path, spread)
    expected = path + spread * (factor[0] @ design[:, None, None, :, None])[..., 0].transpose(1, 2)
    assert by_product.shape == (20, 4, 12, 2) and matrix.shape == (2, 4 * 12 * 2)
    assert torch.allclose(by_product, expected, atol=1e-12)
    with pytest.raises(ValueError, match="one scene"):  # a batch would come out scrambled: refused
        forecast.design_samples(design, path, spread)
    with pytest.raises(ValueError, match=r"\(T, 1\)"):
        one.design_samples(design, path, spread[:, 0])
    with pytest.raises(ValueError, match=r"\(B, T, N, 5\)"):
        heading_frame_offsets(world[0], cos, sin, draws)
