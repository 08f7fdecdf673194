import math

import pytest
import torch

from agcnn.anchors import load_social_stgcnn
from agcnn.data import load_split, make_batch
from agcnn.evaluate import evaluate, network_forecaster, with_calibration
from agcnn.forecast import run_network
from agcnn.graph import aggregate, build_graph, build_sparse_graph
from agcnn.model import AttentionalGCNN, MaskedBatchNorm, ModelConfig, count_parameters


def _trained_like(config: ModelConfig) -> AttentionalGCNN:
    """A model with non-trivial batch-norm statistics and PReLU slopes."""
    torch.manual_seed(1)
    model = AttentionalGCNN(config)
    for module in model.modules():
        if hasattr(module, "running_mean"):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
    return model.eval()


def test_parameter_counts():
    assert count_parameters(AttentionalGCNN(ModelConfig())) == 7563  # "7.6K", as the paper and the anchors
    assert count_parameters(AttentionalGCNN(ModelConfig(head="deterministic"))) == 7563
    assert count_parameters(load_social_stgcnn_config()) == 7563 - 1308 - 1  # TXP layer 4 never used


def load_social_stgcnn_config():
    from agcnn.anchors import ANCHOR_CONFIG

    return AttentionalGCNN(ANCHOR_CONFIG)


@pytest.mark.parametrize("config", [ModelConfig(), ModelConfig(head="deterministic", graph_kernel="stgcnn"),
                                    ModelConfig(equivariant=True, frame="heading")])
def test_scene_in_padded_batch_equals_scene_alone(data_root, config):
    """Also for the equivariant TXP-CNN, which re-zeros padded slots only at its output."""
    scenes = load_split(data_root, "zara1", "val")
    model = _trained_like(config)
    indices = torch.tensor([0, 5, 17, 40, 41])
    batch = make_batch(scenes, indices)
    assert batch.mask.sum(1).unique().numel() > 1  # really padded
    with torch.no_grad():
        together = run_network(model, batch.obs, batch.mask)
        # padded slots may hold anything, NaN and inf too (before: NaN × 0 made every real pedestrian NaN)
        junk = batch.obs.masked_fill(~batch.mask[:, :, None, None], math.nan)
        junk[..., 0, :] = junk[..., 0, :].masked_fill(~batch.mask[:, :, None], math.inf)
        assert torch.equal(run_network(model, junk, batch.mask), together)
        for row, index in enumerate(indices):
            alone = make_batch(scenes, [int(index)])
            single = run_network(model, alone.obs, alone.mask)
            n = int(alone.mask.sum())
            assert torch.allclose(together[row, :, :n], single[0], atol=1e-5)
            assert (together[row, :, n:] == 0).all()


def test_masked_batch_norm_ignores_padding_in_training():
    model = AttentionalGCNN(ModelConfig())
    model.train()
    gen = torch.Generator().manual_seed(0)
    pos = torch.randn(2, 3, 8, 2, generator=gen).cumsum(2)
    mask = torch.ones(2, 3, dtype=torch.bool)
    out = run_network(model, pos, mask)
    padded = torch.cat([pos, torch.full((2, 4, 8, 2), 50.0)], 1)
    out_padded = run_network(model, padded, torch.cat([mask, torch.zeros(2, 4, dtype=torch.bool)], 1))
    assert torch.allclose(out, out_padded[:, :, :3], atol=1e-5)


@pytest.mark.parametrize("padded", [False, True])
def test_masked_batch_norm_is_torch_batch_norm_of_the_real_entries(padded):
    """Output, gradients and running statistics against nn.BatchNorm2d fed only the real pedestrians' columns,
    with one channel whose mean is 100 standard deviations: a heading model's residual batch norm sees the walking
    speed, whose running mean is up to 54 standard deviations in the shipped models (a one-pass E[x²] − mean² in
    float32 then loses three or four digits of the variance)."""
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(3, 4, 8, 5, generator=gen) * torch.tensor([1.0, 0.1, 2.0, 0.01])[:, None, None]
    x[:, 3] += 1.0
    real = torch.tensor([[1, 1, 1, 1, 1], [1, 1, 0, 0, 0], [1, 1, 1, 1, 0]], dtype=torch.bool)
    if not padded:
        real = torch.ones_like(real)
    ours, reference = MaskedBatchNorm(4), torch.nn.BatchNorm2d(4)
    with torch.no_grad():
        for bn in (ours, reference):
            bn.weight.copy_(torch.tensor([0.5, 1.5, -1.0, 2.0]))
            bn.bias.copy_(torch.tensor([0.1, -0.2, 0.3, 0.0]))
    ours.train(), reference.train()
    x_ours, x_ref = x.clone().requires_grad_(), x.clone().requires_grad_()
    out = ours(x_ours, real[:, None, None, :].float() if padded else None)
    columns = x_ref.permute(0, 3, 1, 2)[real]  # (R, C, T): the real pedestrians' columns
    expected = reference(columns[..., None])[..., 0]
    assert torch.allclose(out.permute(0, 3, 1, 2)[real], expected, atol=1e-5)
    assert torch.allclose(ours.running_mean, reference.running_mean, atol=1e-6)
    assert torch.allclose(ours.running_var, reference.running_var, rtol=1e-5)
    assert ours.num_batches_tracked == reference.num_batches_tracked == 1
    upstream = torch.randn(out.shape, generator=gen) * real[:, None, None, :]  # the model zeros padded outputs
    (out * upstream).sum().backward()
    (expected * upstream.permute(0, 3, 1, 2)[real]).sum().backward()
    assert torch.allclose(x_ours.grad.permute(0, 3, 1, 2)[real], x_ref.grad.permute(0, 3, 1, 2)[real], atol=1e-4)
    assert torch.allclose(ours.weight.grad, reference.weight.grad, atol=1e-4)
    assert torch.allclose(ours.bias.grad, reference.bias.grad, atol=1e-4)


def test_a_batch_without_padding_trains_as_its_all_real_mask_does():
    """No mask (the fused batch norm, no re-zeroing) against a mask of ones (the masked path): same outputs,
    gradients and running statistics, for both TXP-CNN kinds."""
    gen = torch.Generator().manual_seed(0)
    pos = torch.randn(4, 5, 8, 2, generator=gen).cumsum(2)
    nodes = torch.cat([torch.zeros(4, 5, 1, 2), pos.diff(dim=2)], dim=2).permute(0, 3, 2, 1)
    adjacency = build_graph(pos, None, "npa", "laplacian")[1]
    for config in (ModelConfig(), ModelConfig(equivariant=True, frame="heading")):
        runs = []
        for mask in (None, torch.ones(4, 5, dtype=torch.bool)):
            torch.manual_seed(0)
            model = AttentionalGCNN(config).train()
            out = model(nodes, adjacency, mask)
            (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
            runs.append((out.detach(), [p.grad for p in model.parameters()], model.state_dict()))
        (out_a, grads_a, state_a), (out_b, grads_b, state_b) = runs
        assert torch.allclose(out_a, out_b, atol=1e-5)
        assert all(torch.allclose(a, b, atol=1e-4) for a, b in zip(grads_a, grads_b, strict=True))
        assert all(torch.allclose(state_a[k].double(), state_b[k].double(), atol=1e-6) for k in state_a)


def test_equivariant_variant_is_exactly_permutation_equivariant():
    model = _trained_like(ModelConfig(equivariant=True))
    pos = torch.randn(1, 6, 8, 2).cumsum(2)
    mask = torch.ones(1, 6, dtype=torch.bool)
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    with torch.no_grad():
        out = run_network(model, pos, mask)
        out_perm = run_network(model, pos[:, perm], mask)
    assert torch.allclose(out[:, :, perm], out_perm, atol=1e-5)
    faithful = _trained_like(ModelConfig())
    with torch.no_grad():
        diff = (run_network(faithful, pos, mask)[:, :, perm] - run_network(faithful, pos[:, perm], mask)).abs().max()
    assert diff > 1e-3  # the paper's TXP-CNN mixes neighbouring pedestrian indices


def test_official_social_stgcnn_weights_reproduce_reference(data_root, anchor_root):
    # reference implementation on this data: eth 0.72/1.20, hotel 0.41/0.67 (best of 20 per pedestrian)
    for split, (ade, fde) in {"eth": (0.72, 1.20), "hotel": (0.41, 0.67)}.items():
        model = load_social_stgcnn(anchor_root / split / "val_best.pth")
        result = evaluate(network_forecaster(model), load_split(data_root, split, "test"), seeds=(0, 1))
        assert result["bon_ped_ade"] == pytest.approx(ade, abs=0.015), split
        assert result["bon_ped_fde"] == pytest.approx(fde, abs=0.03), split


def test_velocity_prior_adds_the_last_displacement_to_the_mean_only():
    with_prior = _trained_like(ModelConfig(velocity_prior=True))
    without = _trained_like(ModelConfig(velocity_prior=False))
    without.load_state_dict(with_prior.state_dict())
    pos = torch.randn(2, 4, 8, 2).cumsum(2)
    mask = torch.ones(2, 4, dtype=torch.bool)
    with torch.no_grad():
        a, b = run_network(with_prior, pos, mask), run_network(without, pos, mask)
    last_step = (pos[:, :, -1] - pos[:, :, -2])[:, None]  # (B, 1, N, 2)
    assert torch.allclose(a[..., :2], b[..., :2] + last_step, atol=1e-5)
    assert torch.equal(a[..., 2:], b[..., 2:])


def test_coverage_scales_recalibrate_the_fitted_set(data_root):
    from agcnn.evaluate import coverage_scales

    scenes = load_split(data_root, "zara1", "val")
    model = _trained_like(ModelConfig())
    scales = coverage_scales(model, scenes)
    assert scales.shape == (12,) and (scales > 0).all()
    recalibrated = with_calibration(model, position_scale=tuple(scales.tolist()))
    result = evaluate(network_forecaster(recalibrated, num_samples=0), scenes, seeds=(0,))
    for step in range(1, 13):
        assert result[f"coverage_2sigma@{step}"] == pytest.approx(0.8647, abs=0.002)
    assert torch.allclose(coverage_scales(recalibrated, scenes), scales)  # relative to the unscaled model, not stacked


def test_rescaled_samples_spread_as_the_rescaled_covariance(data_root):
    scenes = load_split(data_root, "zara1", "test")
    batch = make_batch(scenes, list(range(4)))
    model = _trained_like(ModelConfig())
    scale = torch.linspace(0.25, 4.0, 12)
    plain = network_forecaster(model, num_samples=4000)(batch, torch.Generator().manual_seed(0))
    recalibrated = with_calibration(model, position_scale=tuple(scale.tolist()))
    scaled = network_forecaster(recalibrated, num_samples=4000)(batch, torch.Generator().manual_seed(0))
    assert torch.equal(plain.point, scaled.point)
    assert torch.allclose(scaled.position_cov, plain.position_cov * scale[None, :, None, None, None])
    deviation = scaled.samples - scaled.point  # the same draws, each step's spread scaled by √scale
    assert torch.allclose(deviation, scale.sqrt()[:, None, None] * (plain.samples - plain.point), atol=1e-5)
    variance = deviation.square().mean(dim=0)  # (B, T, N, 2) against the diagonal of the scaled covariance
    valid = batch.mask[:, None, :].expand(-1, 12, -1)
    assert torch.allclose(variance[valid], scaled.position_cov.diagonal(dim1=-2, dim2=-1)[valid], rtol=0.15)


def test_calibrated_checkpoint_round_trip(tmp_path):
    from agcnn.checkpoint import load_checkpoint, save_atomic, save_calibrated

    model = _trained_like(ModelConfig())
    save_atomic({"model_config": model.config.to_dict(), "model": model.state_dict(), "epoch": 7}, tmp_path / "best.pt")
    scale = tuple(float(s) for s in torch.linspace(0.5, 1.5, 12))
    save_calibrated(with_calibration(model, step_correlation=0.8, position_scale=scale), tmp_path / "best.pt",
                    tmp_path / "recalibrated.pt")
    loaded, meta = load_checkpoint(tmp_path / "recalibrated.pt")
    assert loaded.config.position_scale == scale and loaded.config.step_correlation == 0.8 and meta["epoch"] == 7
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), model.state_dict().values()))
    with pytest.raises(ValueError, match="only step_correlation, position_scale, sampler, sample_design, position_tail are"):
        with_calibration(model, head="deterministic")


@pytest.mark.parametrize("sparse", [False, True])
def test_graph_convolution_aggregates_inputs_then_maps_them(sparse):
    # Â (X W + b) = (Â X) W + (Â 1) b: the layer aggregates the 2 input channels; the result must equal the
    # textbook order (1×1 convolution first, then the graph), on a padded batch, dense and sparse graphs alike
    generator = torch.Generator().manual_seed(3)
    positions = (torch.randn(2, 6, 8, 2, generator=generator) * 0.4).cumsum(2) + \
        torch.rand(2, 6, 1, 2, generator=generator) * 5
    mask = torch.ones(2, 6, dtype=torch.bool)
    mask[1, 4:] = False
    build = (lambda p, m: build_sparse_graph(p, m, 3)) if sparse else (lambda p, m: build_graph(p, m))
    nodes, adjacency = build(positions, mask)
    layer = AttentionalGCNN(ModelConfig(width=8)).stgcnn
    with torch.no_grad():
        layer.graph_conv.bias.copy_(torch.randn(8, generator=generator))  # a bias that matters
    seen = []  # what the layer hands its first batch norm: the graph convolution's output
    layer.bn_in.register_forward_pre_hook(lambda module, args: seen.append(args[0]))
    with torch.no_grad():
        layer(nodes, adjacency, mask[:, None, None, :].float())
        textbook = aggregate(layer.graph_conv(nodes), adjacency)
    assert torch.allclose(seen[0], textbook, atol=1e-6)
    assert textbook.abs().max() > 0.1
